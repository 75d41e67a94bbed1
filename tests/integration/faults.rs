//! The fault suite (issue 21): each class of fault adversarial testing found, with its own
//! inputs. A run never deletes a file it did not write, refuses a directory another run is
//! using, never resumes from a damaged checkpoint or an edited scene, writes empty frames VTK
//! can read, refuses a scene too large for the memory before allocating it, bounds its thread
//! count, and on SIGINT finishes its frame, leaves every file whole and exits 130. Bad plugin
//! descriptors are in `tests/integration/plugins.rs` (they need the fixture libraries built), bad scene
//! files in `tests/bad_inputs/`.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use crate::common::*;

fn run_small(scene: &Path, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "run",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ];
    args.extend_from_slice(extra);
    run(&args)
}

/// A scene long enough to be caught mid-run: SMALL with many frames, a file every frame.
fn long_scene(dir: &Path) -> PathBuf {
    let p = dir.join("long.ron");
    std::fs::write(
        &p,
        SMALL
            .replace("frames: 12", "frames: 100000")
            .replace("output_every: 4", "output_every: 1"),
    )
    .unwrap();
    p
}

fn small_scene(dir: &Path) -> PathBuf {
    let p = dir.join("small.ron");
    std::fs::write(&p, SMALL).unwrap();
    p
}

fn spawn(args: &[&str]) -> Child {
    icemelt()
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("icemelt starts")
}

/// Waits until `diagnostics.csv` in `out` has at least `rows` frames after frame 0.
fn wait_for_rows(out: &Path, rows: usize, child: &mut Child) {
    let t0 = Instant::now();
    loop {
        let n = std::fs::read_to_string(out.join("diagnostics.csv"))
            .map(|t| t.lines().count().saturating_sub(2))
            .unwrap_or(0);
        if n >= rows {
            return;
        }
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the run ended early ({status})");
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "no progress");
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn signal(child: &Child, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig}");
}

#[test]
fn a_directory_of_foreign_files_is_refused_and_left_exactly_as_it_was() {
    let d = tempfile::tempdir().unwrap();
    let scene = small_scene(d.path());
    // A web project that merely holds a file named manifest.json.
    let web = d.path().join("web");
    std::fs::create_dir_all(web.join(".git")).unwrap();
    std::fs::create_dir_all(web.join("src")).unwrap();
    std::fs::write(web.join(".git/HEAD"), "ref: refs/heads/main\n").unwrap();
    std::fs::write(web.join("src/app.js"), "let x = 1;\n").unwrap();
    std::fs::write(web.join("index.html"), "<html></html>\n").unwrap();
    std::fs::write(web.join("manifest.json"), "{}\n").unwrap();
    let before = files(&web);
    let o = run_small(&scene, &web, &[]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(err.contains(&web.display().to_string()), "{err}");
    assert!(
        err.contains("icemelt deletes only files it can prove it wrote"),
        "{err}"
    );
    assert_eq!(files(&web), before, "the directory was changed");
    assert_eq!(
        std::fs::read_to_string(web.join("index.html")).unwrap(),
        "<html></html>\n"
    );
}

#[test]
fn a_rerun_deletes_exactly_the_earlier_runs_files_and_refuses_anything_added_or_edited() {
    let d = tempfile::tempdir().unwrap();
    let scene = small_scene(d.path());
    let out = d.path().join("run");
    // A first run with more frames: a rerun must not leave its later frames behind.
    let o = run_small(&scene, &out, &["--frames", "12"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(out.join("particles/particles_00012.vtp").is_file());
    let o = run_small(&scene, &out, &["--frames", "4"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(!out.join("particles/particles_00012.vtp").exists());
    assert!(out.join("particles/particles_00004.vtp").is_file());
    assert!(
        !out.join(".icemelt-lock").exists(),
        "the lock outlived the run"
    );
    // A note the user added, a directory of theirs, an edited result: each refused, nothing
    // deleted.
    for (what, add, undo) in [
        (
            "notes.txt",
            Box::new(|o: &Path| std::fs::write(o.join("notes.txt"), "mine").unwrap())
                as Box<dyn Fn(&Path)>,
            Box::new(|o: &Path| std::fs::remove_file(o.join("notes.txt")).unwrap())
                as Box<dyn Fn(&Path)>,
        ),
        (
            "figures/",
            Box::new(|o: &Path| std::fs::create_dir(o.join("figures")).unwrap()),
            Box::new(|o: &Path| std::fs::remove_dir(o.join("figures")).unwrap()),
        ),
        (
            "diagnostics.csv (changed since icemelt wrote it)",
            Box::new(|o: &Path| {
                let p = o.join("diagnostics.csv");
                let mut t = std::fs::read_to_string(&p).unwrap();
                t.push_str("# my note\n");
                std::fs::write(p, t).unwrap();
            }),
            Box::new(|o: &Path| {
                let p = o.join("diagnostics.csv");
                let t = std::fs::read_to_string(&p).unwrap();
                std::fs::write(p, t.trim_end_matches("# my note\n")).unwrap();
            }),
        ),
    ] {
        add(&out);
        let before = files(&out);
        let o = run_small(&scene, &out, &["--frames", "4"]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{what}: {err}");
        assert!(err.contains(&format!("'{what}'")), "{what}: {err}");
        assert_eq!(files(&out), before, "{what}: the directory was changed");
        undo(&out);
    }
    // Restored to what icemelt wrote, the directory is reusable again.
    let o = run_small(&scene, &out, &["--frames", "4"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn a_second_run_into_a_live_run_directory_is_refused_and_a_killed_runs_lock_is_taken_over() {
    let d = tempfile::tempdir().unwrap();
    let scene = long_scene(d.path());
    let out = d.path().join("live");
    let args = [
        "run",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ];
    let mut first = spawn(&args);
    wait_for_rows(&out, 3, &mut first);
    let o = run(&args);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("another icemelt run (pid {})", first.id())),
        "{err}"
    );
    // The first run is untouched: its collection lists only files that exist.
    wait_for_rows(&out, 6, &mut first);
    signal(&first, "-KILL");
    first.wait().unwrap();
    let pvd = std::fs::read_to_string(out.join("particles.pvd")).unwrap();
    for line in pvd.lines().filter(|l| l.contains("file=\"")) {
        let f = line
            .split("file=\"")
            .nth(1)
            .unwrap()
            .split('"')
            .next()
            .unwrap();
        assert!(out.join(f).is_file(), "{f} is listed but missing");
    }
    // SIGKILL left the lock file behind; its lock died with the process.
    assert!(out.join(".icemelt-lock").is_file());
    let o = run_small(&small_scene(d.path()), &out, &["--frames", "2"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// A run interrupted with SIGINT after its first checkpoints: (run directory, frames done).
fn interrupted_run(d: &Path) -> (PathBuf, usize) {
    let scene = long_scene(d);
    let out = d.join("ckpt");
    let mut child = spawn(&[
        "run",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
        "--checkpoint-every",
        "2",
    ]);
    wait_for_rows(&out, 5, &mut child);
    signal(&child, "-INT");
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted after frame"), "{err}");
    assert!(err.contains("icemelt run --resume"), "{err}");
    let rows = std::fs::read_to_string(out.join("diagnostics.csv"))
        .unwrap()
        .lines()
        .count()
        - 2;
    (out, rows)
}

#[test]
fn sigint_finishes_the_frame_leaves_every_file_whole_and_exits_130() {
    let d = tempfile::tempdir().unwrap();
    let (out, frames) = interrupted_run(d.path());
    // timings.json for the frames done, a checkpoint at the last one, every listed frame there.
    let timings: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("timings.json")).unwrap()).unwrap();
    assert_eq!(timings["frames"], frames as u64, "{timings}");
    assert!(out.join("checkpoint.bin").is_file());
    let pvd = std::fs::read_to_string(out.join("particles.pvd")).unwrap();
    let listed: Vec<&str> = pvd
        .lines()
        .filter_map(|l| l.split("file=\"").nth(1))
        .map(|f| f.split('"').next().unwrap())
        .collect();
    assert_eq!(listed.len(), frames + 1, "{pvd}");
    for f in &listed {
        let text = std::fs::read_to_string(out.join(f)).unwrap();
        assert!(text.trim_end().ends_with("</VTKFile>"), "{f} is cut short");
    }
    assert!(
        !files(&out).iter().any(|f| f.ends_with(".tmp")),
        "{:?}",
        files(&out)
    );
    assert!(!out.join(".icemelt-lock").exists());
}

#[test]
fn a_damaged_checkpoint_or_an_edited_scene_is_refused_before_anything_is_restored() {
    let d = tempfile::tempdir().unwrap();
    let (out, _) = interrupted_run(d.path());
    let ckpt = std::fs::read(out.join("checkpoint.bin")).unwrap();
    let csv = std::fs::read(out.join("diagnostics.csv")).unwrap();
    let resume = || run(&["run", "--resume", out.to_str().unwrap(), "-q"]);
    // One flipped bit in the header, in the particles (the body's first half) and in the
    // report rows and stage states (its last bytes).
    for (what, at) in [
        ("header", 3),
        ("checksum", 20),
        ("particles", ckpt.len() / 3),
        ("rows", ckpt.len() - 40),
    ] {
        let mut bad = ckpt.clone();
        bad[at] ^= 0x10;
        std::fs::write(out.join("checkpoint.bin"), &bad).unwrap();
        let o = resume();
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{what}: {err}");
        assert!(err.contains("checkpoint.bin"), "{what}: {err}");
        assert!(
            err.contains("damaged checkpoint") || err.contains("not an icemelt checkpoint"),
            "{what}: {err}"
        );
        assert_eq!(
            std::fs::read(out.join("diagnostics.csv")).unwrap(),
            csv,
            "{what}: the history was rewritten"
        );
    }
    std::fs::write(out.join("checkpoint.bin"), &ckpt).unwrap();
    // scene.ron edited after the checkpoint.
    let scene = std::fs::read_to_string(out.join("scene.ron")).unwrap();
    std::fs::write(out.join("scene.ron"), scene.replace("seed: 3", "seed: 4")).unwrap();
    let o = resume();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("scene.ron: changed after the checkpoint"),
        "{err}"
    );
    std::fs::write(out.join("scene.ron"), &scene).unwrap();
    // The manifest's record of the run edited.
    let manifest = std::fs::read_to_string(out.join("manifest.json")).unwrap();
    std::fs::write(
        out.join("manifest.json"),
        manifest.replace(
            "\"plugins\": []",
            "\"plugins\": [{\"name\": \"x\", \"path\": \"/x.so\", \"sha256\": \"00\"}]",
        ),
    )
    .unwrap();
    let o = resume();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.contains("manifest.json"), "{err}");
    std::fs::write(out.join("manifest.json"), &manifest).unwrap();
    // Untouched, it resumes (and is stopped again by its 100000 frames only in a test with
    // time: here the resume is started and interrupted once more).
    let mut child = spawn(&["run", "--resume", out.to_str().unwrap(), "-q"]);
    let rows_before = csv.iter().filter(|&&b| b == b'\n').count();
    let t0 = Instant::now();
    loop {
        let n = std::fs::read_to_string(out.join("diagnostics.csv"))
            .map(|t| t.lines().count())
            .unwrap_or(0);
        if n > rows_before + 1 {
            break;
        }
        assert!(child.try_wait().unwrap().is_none(), "the resume ended");
        assert!(t0.elapsed() < Duration::from_secs(120));
        std::thread::sleep(Duration::from_millis(20));
    }
    signal(&child, "-INT");
    let o = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(130), "{}", stderr(&o));
}

#[test]
fn a_fully_melted_surface_is_an_empty_frame_that_vtk_reads() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("melted");
    let o = run(&[
        "run",
        "configs/default.ron",
        "--frames",
        "40",
        "--set",
        "thermal_speedup=40000",
        "--set",
        "output_every=40",
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let t = diagnostics(&out);
    assert_eq!(*column(&t, "ice_particles").last().unwrap(), 0.0);
    let last = out.join("surface/surface_00040.vtp");
    let text = std::fs::read_to_string(&last).unwrap();
    assert!(text.contains("NumberOfPoints=\"0\""), "{text}");
    if !vtk_reader_available() {
        return;
    }
    let o = Command::new("python3")
        .arg(root().join("tests/vtk_read.py"))
        .arg(&last)
        .arg(out.join("particles/particles_00040.vtp"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v[0]["points"], 0, "{v}");
    assert_eq!(v[0]["polys"], 0, "{v}");
}

/// SMALL with its 2 cm cube shrunk to 1 mm at `Cells(1024)` (10^9 lattice cells, 26^3 ice
/// particles), or filling the domain.
fn fine_domain(cube: f32) -> String {
    SMALL
        .replace("Cells(16)", "Cells(1024)")
        .replace(
            "size: (0.02, 0.02, 0.02)",
            &format!("size: ({cube}, {cube}, {cube})"),
        )
        .replace(
            "center: (0.0, 0.01, 0.0)",
            &format!("center: (0.0, {}, 0.0)", cube / 2.0 + 0.0001),
        )
}

#[test]
fn a_lattice_too_large_for_the_memory_is_refused_before_it_is_allocated() {
    // Ice over the whole of a 1024^3 lattice.
    let (_d, scene) = scene_file(&fine_domain(0.0398));
    let t0 = Instant::now();
    let o = run(&["check", scene.to_str().unwrap(), "--max-memory", "2GiB"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains(&format!("{}: the scene needs about", scene.display())),
        "{err}"
    );
    assert!(err.contains("1073741824 lattice cells"), "{err}");
    assert!(err.contains("2.00 GiB may be used (--max-memory)"), "{err}");
    assert!(err.contains("Voxelize.cell"), "{err}");
    assert!(
        !err.contains("panicked") && !err.contains("memory allocation"),
        "{err}"
    );
    // Refused from the estimate, not after allocating the lattice.
    assert!(t0.elapsed() < Duration::from_secs(20));
    // The same scene at a sane resolution fits.
    let (_d2, ok) = scene_file(SMALL);
    let o = run(&["check", ok.to_str().unwrap(), "--max-memory", "2GiB"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    for bad in ["0", "lots", "3XB"] {
        let o = run(&["check", ok.to_str().unwrap(), "--max-memory", bad]);
        assert_eq!(o.status.code(), Some(2), "{bad}");
        assert!(stderr(&o).contains("--max-memory"), "{}", stderr(&o));
    }
}

#[test]
fn a_small_object_in_a_fine_domain_pays_for_its_ice_not_for_the_domain() {
    // The dense map asked 4 GiB for this lattice; the bricked one holds the cube's bricks.
    let (d, scene) = scene_file(&fine_domain(0.001).replace("frames: 12", "frames: 2"));
    let o = run(&["check", scene.to_str().unwrap(), "--max-memory", "256MiB"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = d.path().join("out");
    let o = run_small(&scene, &out, &[]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("timings.json")).unwrap()).unwrap();
    let peak = t["peak_resident_bytes"].as_u64().expect("peak memory read");
    assert!(peak < 256 << 20, "peak resident memory {peak} bytes");
    let ice = column(&diagnostics(&out), "ice_particles");
    assert!(ice[0] > 16_000.0, "{ice:?}");
}

#[test]
fn absurd_thread_counts_are_refused_naming_the_limit() {
    let (_d, scene) = scene_file(SMALL);
    let cores = std::thread::available_parallelism().unwrap().get();
    for n in ["0", "3000", "100000"] {
        let t0 = Instant::now();
        let o = run(&["run", scene.to_str().unwrap(), "--threads", n, "-q"]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{n}: {err}");
        assert!(
            err.contains(&format!(
                "--threads: must be between 1 and {} (4 per core",
                4 * cores
            )),
            "{n}: {err}"
        );
        assert!(err.contains(&format!("got {n}")), "{err}");
        assert!(t0.elapsed() < Duration::from_secs(10));
    }
}

#[test]
fn bad_overrides_name_the_real_problem() {
    let (_d, scene) = scene_file(SMALL);
    let s = scene.to_str().unwrap();
    for (set, want) in [
        (
            "domain.min=(NaN,0,0)",
            "--set domain.min=(NaN,0,0): every value must be a finite number; got NaN",
        ),
        (
            "air.temperature=(300",
            "--set air.temperature=(300: the value '(300' is not valid RON",
        ),
        (
            "air.temperature=inf",
            "every value must be a finite number; got inf",
        ),
    ] {
        let o = run(&["check", s, "--set", set]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(2), "{set}: {err}");
        assert!(err.contains(want), "{set}: {err}");
        assert!(!err.contains("null"), "{set}: {err}");
    }
}

#[test]
fn a_scene_with_a_byte_order_mark_loads_and_the_output_path_printed_is_absolute() {
    let d = tempfile::tempdir().unwrap();
    let scene = d.path().join("bom.ron");
    let mut bytes = vec![0xef, 0xbb, 0xbf];
    bytes.extend(SMALL.replace("frames: 12", "frames: 2").as_bytes());
    std::fs::write(&scene, bytes).unwrap();
    let o = icemelt()
        .current_dir(d.path())
        .args(["run", "bom.ron", "--out", "rel", "-q"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let abs = std::fs::canonicalize(d.path().join("rel")).unwrap();
    assert!(
        stdout(&o).contains(&format!("output written to {}", abs.display())),
        "{}",
        stdout(&o)
    );
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(abs.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["plugins"], serde_json::json!([]), "{manifest}");
}
