//! Dynamic stage plugins: the example plugin built apart, loaded, used in a scene and checked
//! for its physical effect; every refusal with its exact message.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use crate::common::{run, scene_file, stderr};
use icemelt::framework::glam::Vec3;
use icemelt::SceneSource;

/// Builds the plugin crates once (`cargo test` does not build a cdylib member by itself), in
/// the workspace's target directory; returns the directory of the libraries.
///
/// It builds the whole workspace's libraries and tests, not just the plugins: cargo unifies
/// features over the packages and targets it is asked for, so only this selection resolves
/// the framework and the stages exactly as `cargo test --workspace` did. Everything but the
/// plugin libraries is then already fresh (seconds); `-p` with the plugins alone would
/// compile the framework and the stages a second time (minutes on two cores).
fn plugin_dir() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let root = crate::common::root();
        let target = root.join("target");
        let status = Command::new(env!("CARGO"))
            .current_dir(&root)
            .args([
                "build",
                "--quiet",
                "--workspace",
                "--lib",
                "--tests",
                "--target-dir",
            ])
            .arg(&target)
            .status()
            .expect("cargo runs");
        assert!(status.success(), "building the plugins failed");
        target.join("debug")
    })
}

/// The path of the plugin library `name` (file stem without the platform prefix), built once.
pub(crate) fn lib(name: &str) -> PathBuf {
    plugin_dir().join(format!(
        "{}{name}{}",
        std::env::consts::DLL_PREFIX,
        std::env::consts::DLL_SUFFIX
    ))
}

/// A 2 cm ice cube (8^3 voxels) in still air at its own temperature, a dryer on the +x axis.
const DRYER_SCENE: &str = r#"(
    name: "dryer", frames: 2, frame_time: 0.0333333, substeps: 1, thermal_speedup: 30.0,
    domain: (min: (-0.04, 0.0, -0.04), max: (0.04, 0.08, 0.04)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 263.15)],
    planes: [(height: 0.0)],
    air: (temperature: 263.15, coefficient: 0.0),
    effects: ["air", "conduction", "melting"],
    stages: [
        (type: "Voxelize", params: (cell: Size(0.0025))),
        (type: "AirHeat"),
        (type: "HairDryer", params: (nozzle: (0.1, 0.01, 0.0), direction: (-1.0, 0.0, 0.0),
            temperature: 333.15, coefficient: 80.0, falloff: 0.2, half_angle_deg: 25.0)),
        (type: "Conduction"),
        (type: "PhaseTransition"),
        (type: "Diagnostics"),
    ],
)"#;

#[test]
fn the_example_plugin_heats_the_faces_that_face_it_by_its_formula() {
    let hair_dryer = lib("icemelt_plugin_hair_dryer");
    icemelt::load_plugins(&[hair_dryer.to_str().unwrap().to_string()]).unwrap();
    let registry = icemelt::registry();
    let origin = registry
        .get("HairDryer")
        .expect("registered")
        .origin
        .to_string();
    assert!(origin.starts_with("plugin hair-dryer ("), "{origin}");
    let (_dir, scene) = scene_file(DRYER_SCENE);
    let mut sim = icemelt::prepare(&SceneSource::File(scene), &[], &registry).unwrap();
    let (t0, pos0) = (
        sim.store.read::<f32>("temperature").unwrap().to_vec(),
        sim.store.read::<Vec3>("position").unwrap().to_vec(),
    );
    let record = sim.step().unwrap().clone();
    // The +x face (the one facing the nozzle) warmed; the -x face did not get heat from the jet
    // (no air exchange, so AirHeat adds nothing; conduction only spreads).
    let temp = sim.store.read::<f32>("temperature").unwrap().to_vec();
    let spacing = 0.0025f32;
    let face = |x: f32| -> f64 {
        let idx: Vec<usize> = (0..pos0.len())
            .filter(|&p| (pos0[p].x - x).abs() < 1e-4)
            .collect();
        idx.iter().map(|&p| (temp[p] - t0[p]) as f64).sum::<f64>() / idx.len() as f64
    };
    let (hot, cold) = (face(0.01 - 0.5 * spacing), face(-0.01 + 0.5 * spacing));
    assert!(hot > 0.05, "the face towards the dryer warmed by {hot} K");
    assert!(cold.abs() < 1e-3 * hot, "the far face warmed by {cold} K");
    // The heat of the first step, from the plugin's formula summed by hand over the 64 faces
    // that face the nozzle: h0 exp(-r / L) (n . u) A (T_jet - T) dt.
    let dt = 0.0333333 * 30.0;
    let area = (spacing as f64).powi(2);
    let nozzle = Vec3::new(0.1, 0.01, 0.0);
    let mut expected = 0.0;
    for (p, x) in pos0.iter().enumerate() {
        if (x.x - (0.01 - 0.5 * spacing)).abs() > 1e-4 {
            continue;
        }
        let to = nozzle - *x;
        let r = to.length() as f64;
        let cos = (to.x / to.length()) as f64;
        expected += 80.0 * (-r / 0.2).exp() * cos * area * (333.15 - t0[p] as f64) * dt;
    }
    let absorbed = record.get("energy_absorbed_J").unwrap();
    assert!(
        (absorbed / expected - 1.0).abs() < 1e-3,
        "absorbed {absorbed} J, expected {expected} J"
    );
    let balance = record.get("energy_balance_J").unwrap();
    assert!(
        balance.abs() < 1e-6 * absorbed,
        "energy balance {balance} J"
    );
}

#[test]
fn stages_lists_plugin_stages_with_their_origin_and_names_resolve_on_the_search_path() {
    let hair_dryer = lib("icemelt_plugin_hair_dryer");
    let o = run(&["stages", "--plugin", hair_dryer.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        out.contains(&format!(
            "HairDryer (plugin hair-dryer ({}); effect air; every substep)",
            hair_dryer.display()
        )),
        "{out}"
    );
    let o = crate::common::icemelt()
        .args(["stages", "--plugin", "icemelt_plugin_hair_dryer"])
        .env("ICEMELT_PLUGIN_PATH", plugin_dir())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("HairDryer (plugin hair-dryer"));
    // Without --plugin, a scene naming a plugin stage is an unknown stage (a scene cannot load
    // a library by itself).
    let (_d, scene) = scene_file(DRYER_SCENE);
    let o = run(&["check", scene.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("unknown stage 'HairDryer'")
            && stderr(&o).contains("(a plugin stage needs --plugin)"),
        "{}",
        stderr(&o)
    );
}

fn refused(plugin: &str) -> String {
    let o = run(&["stages", "--plugin", plugin]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    stderr(&o)
}

#[test]
fn every_refusal_says_what_is_wrong() {
    assert_eq!(
        refused("/nonexistent/libnothing.so"),
        "error: plugin /nonexistent/libnothing.so: no such file\n"
    );
    let not = lib("icemelt_fixture_not_a_plugin");
    assert_eq!(
        refused(not.to_str().unwrap()),
        format!(
            "error: {} is not an icemelt plugin: it exports no ICEMELT_PLUGIN (a plugin calls icemelt_framework::export_plugin!)\n",
            not.display()
        )
    );
    // The fixture's registration pointer aborts the process if called: exit 2 with this
    // message proves it was refused from the version number alone.
    let wrong = lib("icemelt_fixture_wrong_interface");
    assert_eq!(
        refused(wrong.to_str().unwrap()),
        format!(
            "error: plugin {} was built for plugin interface 999, this icemelt has interface {}; rebuild it against icemelt-framework {}\n",
            wrong.display(),
            icemelt::framework::plugin::INTERFACE_VERSION,
            icemelt::framework::plugin::FRAMEWORK_VERSION
        )
    );
    // Its first four bytes are this icemelt's interface version, the rest zero: a host that
    // trusted them would follow null string pointers.
    let plain = lib("icemelt_fixture_plain_integer");
    assert_eq!(
        refused(plain.to_str().unwrap()),
        format!(
            "error: {}: its ICEMELT_PLUGIN is not an icemelt plugin declaration (no magic number); a plugin exports it with icemelt_framework::export_plugin!\n",
            plain.display()
        )
    );
    let dir = tempfile::tempdir().unwrap();
    let junk = dir.path().join("libjunk.so");
    std::fs::write(&junk, "not a library").unwrap();
    let msg = refused(junk.to_str().unwrap());
    assert!(
        msg.starts_with(&format!(
            "error: plugin {}: cannot be loaded: ",
            junk.display()
        )),
        "{msg}"
    );
    let hair_dryer = lib("icemelt_plugin_hair_dryer");
    let h = hair_dryer.to_str().unwrap();
    let o = run(&["stages", "--plugin", h, "--plugin", h]);
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        format!(
            "error: plugin {h}: two stages are named 'HairDryer': one from plugin hair-dryer ({h}), one from plugin hair-dryer ({h})\n"
        )
    );
    let o = crate::common::icemelt()
        .args(["stages", "--plugin", "nosuch"])
        .env("ICEMELT_PLUGIN_PATH", dir.path())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(2));
    assert_eq!(
        stderr(&o),
        format!(
            "error: plugin 'nosuch': not found as {}; give a path or add its directory to ICEMELT_PLUGIN_PATH\n",
            dir.path().join("libnosuch.so").display()
        )
    );
}

#[test]
fn a_panicking_plugin_stage_stops_the_run_naming_it_and_keeps_earlier_outputs() {
    let panicking = lib("icemelt_fixture_panicking");
    let (dir, scene) = scene_file(
        r#"(
        name: "boom", frames: 6,
        objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0))],
        planes: [(height: 0.0)],
        effects: ["melting"], outputs: ["particles_vtk"],
        stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "PanicAt", params: (frame: 3)), (type: "Diagnostics")],
    )"#,
    );
    let out = dir.path().join("run");
    let o = run(&[
        "run",
        scene.to_str().unwrap(),
        "--plugin",
        panicking.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    // The plugin's panic hook reports the panic first; the run's error is the last line.
    let err = stderr(&o);
    assert_eq!(
        err.lines().last().unwrap_or(""),
        format!(
            "error: stage 'PanicAt (plugin panicking-fixture ({}))' failed: panicked: deliberate failure in frame 3",
            panicking.display()
        ),
        "{err}"
    );
    // Frames 0 to 2 are on disk, whole.
    let (_, rows) = crate::common::diagnostics(&out);
    assert_eq!(rows.len(), 3, "diagnostics rows of frames 0, 1, 2");
    for f in 0..3 {
        let p = out.join(format!("particles/particles_{f:05}.vtp"));
        let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(
            text.trim_end().ends_with("</VTKFile>"),
            "{} is cut short",
            p.display()
        );
    }
    assert!(!out.join("particles/particles_00003.vtp").exists());
}

/// Runs `scene` with `plugin` into `out`, checkpointing every frame, and stops it with SIGINT
/// once its first checkpoint is on disk (it must exit 130, the checkpoint kept).
fn interrupted_after_a_checkpoint(scene: &Path, plugin: &str, out: &Path) {
    let mut child = crate::common::icemelt()
        .args(["run", scene.to_str().unwrap(), "--plugin", plugin, "-q"])
        .args(["--checkpoint-every", "1", "--out", out.to_str().unwrap()])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = std::time::Instant::now();
    while !out.join("checkpoint.bin").is_file() {
        assert!(child.try_wait().unwrap().is_none(), "the run ended");
        assert!(t0.elapsed() < std::time::Duration::from_secs(120));
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert_eq!(child.wait().unwrap().code(), Some(130));
}

/// A scene with `PanicAt` set to panic in `method`.
fn panic_scene(method: &str, frames: u32) -> (tempfile::TempDir, PathBuf) {
    scene_file(&format!(
        r#"(
        name: "boom", frames: {frames},
        objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0))],
        planes: [(height: 0.0)],
        effects: ["melting"], outputs: ["particles_vtk"],
        stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "PanicAt", params: (method: "{method}")), (type: "Diagnostics")],
    )"#
    ))
}

#[test]
fn a_panic_in_any_method_of_a_plugin_stage_is_an_error_naming_the_stage_and_the_method() {
    let panicking = lib("icemelt_fixture_panicking");
    let label = format!(
        "PanicAt (plugin panicking-fixture ({}))",
        panicking.display()
    );
    // The scene's parameters are checked before anything runs: a panic there is the scene's
    // stage entry refused (exit 2); everywhere else the run fails (exit 1).
    for (method, code, want) in [
        ("validate", 2, "stages[1] (PanicAt).(validate): panicked in validate: deliberate failure in validate".to_string()),
        ("info", 1, format!("stage '{label}' failed: panicked in info: deliberate failure in info")),
        ("setup_plan", 1, format!("stage '{label}' failed: panicked in setup_plan: deliberate failure in setup_plan")),
        ("bytes_per_cell", 1, format!("stage '{label}' failed: panicked in bytes_per_cell: deliberate failure in bytes_per_cell")),
        ("init", 1, format!("stage '{label}' failed: panicked in init: deliberate failure in init")),
        ("activity", 1, format!("stage '{label}' failed: panicked in activity: deliberate failure in activity")),
        ("finish", 1, format!("stage '{label}' failed: panicked in finish: deliberate failure in finish")),
        ("save_state", 1, format!("stage '{label}' failed: panicked in save_state: deliberate failure in save_state")),
    ] {
        let (dir, scene) = panic_scene(method, 3);
        let out = dir.path().join("run");
        let o = run(&[
            "run",
            scene.to_str().unwrap(),
            "--plugin",
            panicking.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--checkpoint-every",
            "1",
            "-q",
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(code), "{method}: {err}");
        let last = err.lines().last().unwrap_or("");
        assert!(
            last.starts_with("error: ") && last.ends_with(&want),
            "{method}: wanted ...{want}\ngot: {err}"
        );
    }
}

#[test]
fn a_plugin_whose_registration_panics_is_refused_naming_it() {
    let panicking = lib("icemelt_fixture_panicking");
    let (dir, scene) = panic_scene("run", 3);
    let o = crate::common::icemelt()
        .env("ICEMELT_FIXTURE_PANIC_REGISTER", "1")
        .args(["run", scene.to_str().unwrap(), "--plugin"])
        .arg(&panicking)
        .arg("--out")
        .arg(dir.path().join("run"))
        .arg("-q")
        .output()
        .unwrap();
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert_eq!(
        err.lines().last().unwrap_or(""),
        format!(
            "error: plugin {p}: the registration of plugin panicking-fixture ({p}) panicked: deliberate failure in register",
            p = panicking.display()
        ),
        "{err}"
    );
}

#[test]
fn a_plugin_stage_that_panics_restoring_its_state_stops_the_resume_naming_it() {
    let panicking = lib("icemelt_fixture_panicking");
    let p = panicking.to_str().unwrap();
    let (dir, scene) = panic_scene("load_state", 100000);
    let out = dir.path().join("run");
    interrupted_after_a_checkpoint(&scene, p, &out);
    let o = run(&[
        "run",
        "--resume",
        out.to_str().unwrap(),
        "--plugin",
        p,
        "-q",
    ]);
    let err = stderr(&o);
    // A panic is the stage's failure (exit 1), as in a run; not the checkpoint's.
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert_eq!(
        err.lines().last().unwrap_or(""),
        format!(
            "error: stage 'PanicAt (plugin panicking-fixture ({p}))' failed: panicked in load_state: deliberate failure in load_state"
        ),
        "{err}"
    );
}

#[test]
fn a_plugin_run_resumed_without_its_plugin_is_refused_naming_the_plugin() {
    let hair_dryer = lib("icemelt_plugin_hair_dryer");
    let h = hair_dryer.to_str().unwrap();
    let (dir, scene) = scene_file(&DRYER_SCENE.replace("frames: 2", "frames: 100000"));
    let out = dir.path().join("run");
    interrupted_after_a_checkpoint(&scene, h, &out);
    let manifest = std::fs::read_to_string(out.join("manifest.json")).unwrap();
    assert!(manifest.contains("\"name\": \"hair-dryer\""), "{manifest}");
    let o = run(&["run", "--resume", out.to_str().unwrap(), "-q"]);
    let err = stderr(&o);
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(
        err.contains("the run used plugin 'hair-dryer'") && err.contains(&format!("--plugin {h}")),
        "{err}"
    );
    // With it, the resume goes on (stopped again here: the scene is long).
    let mut child = crate::common::icemelt()
        .args([
            "run",
            "--resume",
            out.to_str().unwrap(),
            "--plugin",
            h,
            "-q",
        ])
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    std::thread::sleep(std::time::Duration::from_millis(1500));
    assert!(child.try_wait().unwrap().is_none(), "the resume stopped");
    Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert_eq!(child.wait().unwrap().code(), Some(130));
}
