//! Checkpoint and resume: a run killed with SIGKILL and resumed from its last checkpoint ends
//! byte for byte where an uninterrupted run does (issue 8).

use std::path::Path;
use std::time::{Duration, Instant};

use crate::common::*;

/// Every stage kind that carries state between frames (diagnostics' initial totals, settling,
/// the VTK collections, water particles and the surface), small enough for a debug build.
const SCENE: &str = r#"(
    name: "resume", seed: 7, frames: 120, frame_time: 0.0333333, substeps: 2,
    thermal_speedup: 6000.0,
    domain: (min: (-0.04, 0.0, -0.04), max: (0.04, 0.08, 0.04)),
    objects: [(shape: Box(size: (0.04, 0.04, 0.04)), center: (0.0, 0.02, 0.0), temperature: 268.15)],
    planes: [(name: "floor", height: 0.0)],
    air: (temperature: 293.15, coefficient: 10.0),
    effects: ["air", "conduction", "melting", "settling", "surface_water", "drops", "surface"],
    outputs: ["particles_vtk", "surface_vtk"],
    output_every: 10,
    stages: [
        (type: "Voxelize", params: (cell: Cells(20))),
        (type: "AirHeat"), (type: "Conduction"), (type: "IceWaterConduction"),
        (type: "PhaseTransition"), (type: "IceSettling"), (type: "VirtualWaterTransfer"),
        (type: "WaterEmission", params: (volume_fraction: 1.0)),
        (type: "SphFluid"), (type: "WaterAbsorption"),
        (type: "DensityField"), (type: "MarchingCubes"), (type: "Diagnostics"),
    ],
)"#;

fn rows(dir: &Path) -> usize {
    std::fs::read_to_string(dir.join("diagnostics.csv"))
        .map(|t| t.lines().count().saturating_sub(1))
        .unwrap_or(0)
}

#[test]
fn a_run_killed_and_resumed_ends_byte_for_byte_where_an_uninterrupted_one_does() {
    let d = tempfile::tempdir().unwrap();
    let scene = d.path().join("resume.ron");
    std::fs::write(&scene, SCENE).unwrap();
    let (whole, killed) = (d.path().join("whole"), d.path().join("killed"));
    let args = |out: &Path| {
        vec![
            "run".to_string(),
            scene.to_string_lossy().into_owned(),
            "--out".into(),
            out.to_string_lossy().into_owned(),
            "--checkpoint-every".into(),
            "15".into(),
            "--threads".into(),
            "2".into(),
            "-q".into(),
        ]
    };
    let o = icemelt().args(args(&whole)).output().unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        !whole.join("checkpoint.bin").exists(),
        "a finished run keeps no checkpoint"
    );

    // The same run, killed with SIGKILL once it is past its third checkpoint (frame 45).
    let mut child = icemelt()
        .args(args(&killed))
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while rows(&killed) < 52 {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before it was killed"
        );
        assert!(
            t0.elapsed() < Duration::from_secs(600),
            "the run made no progress"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    let done = rows(&killed) - 1;
    assert!(done < 120, "killed mid-way, not after frame {done}");
    assert!(killed.join("checkpoint.bin").exists());

    // Resumed on one thread: determinism holds on any thread count.
    let o = icemelt()
        .args([
            "run",
            "--resume",
            killed.to_str().unwrap(),
            "--threads",
            "1",
        ])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("resuming 'resume' at frame 45/120"),
        "{}",
        stderr(&o)
    );

    let names = files(&whole);
    assert_eq!(names, files(&killed), "the same files");
    assert!(names.iter().any(|f| f.starts_with("surface/")), "{names:?}");
    for f in &names {
        // Wall-clock times differ between any two runs; the file lists name each process's
        // temporary files.
        if f == "timings.json" || f == ".icemelt-files" {
            continue;
        }
        assert!(
            std::fs::read(whole.join(f)).unwrap() == std::fs::read(killed.join(f)).unwrap(),
            "{f} differs between the uninterrupted and the resumed run"
        );
    }
    let (h, r) = diagnostics(&whole);
    let w = h.iter().position(|c| c == "water_particles").unwrap();
    assert!(r.last().unwrap()[w] > 0.0, "water particles formed");
    // The report covers the whole run, not only the resumed part.
    let t: serde_json::Value =
        serde_json::from_slice(&std::fs::read(killed.join("timings.json")).unwrap()).unwrap();
    assert_eq!(t["frames"], 120, "{t}");
}

#[test]
fn resume_refuses_what_it_cannot_continue() {
    let d = tempfile::tempdir().unwrap();
    // No checkpoint: names the file and says what is accepted.
    let o = run(&["run", "--resume", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(
        e.contains("checkpoint.bin") && e.contains("--checkpoint-every"),
        "{e}"
    );
    // A damaged checkpoint.
    std::fs::write(
        d.path().join("checkpoint.bin"),
        b"icemelt-ckpt-v2\n\x01\x02",
    )
    .unwrap();
    let o = run(&["run", "--resume", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("damaged checkpoint"), "{}", stderr(&o));
    // Not a checkpoint at all.
    std::fs::write(d.path().join("checkpoint.bin"), b"hello").unwrap();
    let o = run(&["run", "--resume", d.path().to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("not an icemelt checkpoint"),
        "{}",
        stderr(&o)
    );
    // An interval of zero.
    let o = run(&["run", "--checkpoint-every", "0", "-q"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--checkpoint-every"), "{}", stderr(&o));
    // A resume names no scene of its own.
    let o = run(&["run", "configs/cube.ron", "--resume", "x"]);
    assert_eq!(o.status.code(), Some(2));
}
