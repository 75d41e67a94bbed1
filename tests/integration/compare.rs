//! The [IUDN10] baseline against the paper's method: the twin scenes, `icemelt compare`, and
//! the paper's Fig. 6 claims as numbers.

use std::path::{Path, PathBuf};

use icemelt::compare::{compare, CompareOptions, Comparison};
use icemelt::SceneSource;
use serde_json::Value as Json;

/// Stages of the virtual-water method that the baseline replaces.
const VIRTUAL_WATER_STAGES: [&str; 4] = [
    "PhaseTransition",
    "VirtualWaterTransfer",
    "WaterEmission",
    "WaterAbsorption",
];
/// The baseline's own phase stage and IUDN10's ice-water springs.
const BASELINE_STAGES: [&str; 2] = ["DirectConversion", "IceWaterAttraction"];

/// A scene as JSON with every default filled in (the loader's resolved form).
fn resolved(file: &str) -> Json {
    let loaded = icemelt::load(
        &SceneSource::File(crate::common::root().join("configs").join(file)),
        &[],
        &icemelt::registry(),
    )
    .unwrap_or_else(|e| panic!("{file}: {e}"));
    serde_json::to_value(&loaded.scene).expect("scene serialises")
}

/// Removes the `stages` entries whose type is in `drop`; returns the types removed.
fn take_stages(scene: &mut Json, drop: &[&str]) -> Vec<String> {
    let stages = scene["stages"].as_array_mut().expect("stages list");
    let mut removed = vec![];
    stages.retain(|s| {
        let t = s["type"].as_str().expect("stage type").to_string();
        let keep = !drop.contains(&t.as_str());
        if !keep {
            removed.push(t);
        }
        keep
    });
    removed
}

#[test]
fn each_baseline_twin_differs_only_in_the_phase_transfer_and_water_stages() {
    for name in ["cube", "sphere", "bunny", "five_cubes"] {
        let mut ours = resolved(&format!("{name}.ron"));
        let mut base = resolved(&format!("{name}_iudn10.ron"));
        assert_eq!(base["name"], format!("{name}_iudn10"));
        for s in [&mut ours, &mut base] {
            s.as_object_mut().unwrap().remove("name");
        }
        let removed = take_stages(&mut ours, &VIRTUAL_WATER_STAGES);
        assert!(
            removed.iter().any(|s| s == "PhaseTransition"),
            "{name}.ron: {removed:?}"
        );
        assert_eq!(
            take_stages(&mut base, &BASELINE_STAGES),
            ["DirectConversion", "IceWaterAttraction"],
            "{name}_iudn10.ron"
        );
        // The water: the baseline's weakly compressible SPH, ours the incompressible default.
        let pressure = |s: &mut Json| -> Json {
            let sph = s["stages"]
                .as_array_mut()
                .unwrap()
                .iter_mut()
                .find(|t| t["type"] == "SphFluid")
                .expect("SphFluid");
            std::mem::take(&mut sph["params"]["pressure"])
        };
        assert_eq!(
            pressure(&mut base),
            "WeaklyCompressible",
            "{name}_iudn10.ron"
        );
        assert!(
            pressure(&mut ours).get("DivergenceFree").is_some(),
            "{name}.ron"
        );
        let leftover = take_stages(&mut base.clone(), &VIRTUAL_WATER_STAGES);
        assert!(
            leftover.is_empty(),
            "{name}_iudn10.ron keeps virtual-water stages {leftover:?}"
        );
        assert_eq!(
            ours, base,
            "{name}.ron and {name}_iudn10.ron differ beyond the phase and transfer stages"
        );
    }
}

/// The cube twins at 16 cells across the domain (1,728 ice particles, 1 cm voxels) with heat
/// 2x faster than the shipped scenes, so that both methods make water within 200 frames.
fn small_cube_overrides(frames: u32) -> Vec<String> {
    vec![
        "stages.Voxelize.cell=Cells(16)".into(),
        "thermal_speedup=3000.0".into(),
        format!("frames={frames}"),
        "outputs=[]".into(),
    ]
}

fn run_compare(
    scenes: &[&str],
    overrides: Vec<String>,
    seed: Option<u64>,
    out: &Path,
) -> Comparison {
    let configs = crate::common::root().join("configs");
    let opts = CompareOptions {
        overrides,
        seed,
        out_dir: out.to_path_buf(),
        threads: 1,
    };
    let files: Vec<PathBuf> = scenes.iter().map(|f| configs.join(f)).collect();
    compare(&files, &opts, &mut |_, _, _| {}).unwrap_or_else(|e| panic!("compare {scenes:?}: {e}"))
}

#[test]
fn on_the_floor_virtual_water_appears_at_the_ring_and_the_baseline_on_the_faces() {
    let dir = tempfile::tempdir().unwrap();
    let cmp = run_compare(
        &["cube.ron", "cube_iudn10.ron"],
        small_cube_overrides(200),
        None,
        dir.path(),
    );
    let (vw, base) = (&cmp.sides[0].physics, &cmp.sides[1].physics);
    // Calibration (200 frames, these overrides): virtual water 100% of ~900 births at the
    // floor ring, the baseline 2% of ~600. The virtual water's Drip outlets only let water
    // leave where the voxel's bottom is open or on the floor, so on a cube resting on the
    // floor every birth is in the bottom layer; 0.9 leaves room for a changed outlet rule
    // that still lets most water out at the floor. The baseline converts whole voxels where
    // they melt: corners, edges and the top first; if it melted the exposed surface evenly,
    // the bottom layer (1 of 12) would hold about 8% of the births, so 0.25 is 3x that.
    assert!(
        vw.water_born > 100.0 && base.water_born > 100.0,
        "both must make water: {} and {}",
        vw.water_born,
        base.water_born
    );
    assert!(
        vw.share_born_at_floor > 0.9,
        "virtual water born at the floor: {}",
        vw.share_born_at_floor
    );
    assert!(
        base.share_born_at_floor < 0.25,
        "baseline water born at the floor: {}",
        base.share_born_at_floor
    );
    // The ice shrinks smoothly with virtual water and in voxel-sized bursts without: measured
    // largest one-frame losses 0.12% vs 1.4% of the volume (11x); 3x is the claim's margin.
    assert!(
        base.largest_frame_loss > 3.0 * vw.largest_frame_loss,
        "largest one-frame loss: virtual water {}, baseline {}",
        vw.largest_frame_loss,
        base.largest_frame_loss
    );
    assert!(vw.frames_losing_ice > 2 * base.frames_losing_ice);
    // Conservation in both: mass to 1e-6 relative; heat absorbed = heat stored. The baseline
    // holds up to m L of latent heat per particle in f32 before converting, so its balance
    // closes to ~1e-6 (measured 1.1e-6), the virtual-water run to ~1e-8.
    for (name, p) in [("virtual water", vw), ("baseline", base)] {
        assert!(
            p.mass_drift_max < 1e-6,
            "{name}: mass drift {}",
            p.mass_drift_max
        );
        assert!(
            p.energy_balance_max < 1e-5,
            "{name}: energy balance {}",
            p.energy_balance_max
        );
        assert!(
            p.energy_absorbed_j > 1e4,
            "{name}: heat absorbed {}",
            p.energy_absorbed_j
        );
    }
    // The report files, and the baseline's run directory is a full run directory.
    for f in ["compare.md", "compare.json", "compare.png"] {
        assert!(dir.path().join(f).is_file(), "{f} missing");
    }
    let md = std::fs::read_to_string(dir.path().join("compare.md")).unwrap();
    assert!(md.contains("born within one voxel of the floor"), "{md}");
    assert!(!md.contains("NaN"), "{md}");
    assert!(
        md.contains("| DirectConversion | phase transition | - |"),
        "{md}"
    );
    let png = std::fs::read(dir.path().join("compare.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    for run in ["cube", "cube_iudn10"] {
        let d: PathBuf = dir.path().join(run);
        for f in [
            "diagnostics.csv",
            "timings.json",
            "manifest.json",
            "scene.ron",
        ] {
            assert!(d.join(f).is_file(), "{run}/{f} missing");
        }
    }
    let json: Json =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("compare.json")).unwrap())
            .unwrap();
    assert_eq!(json["sides"][1]["physics"]["water_born"], base.water_born);
    assert_eq!(json["sides"][0]["series"].as_array().unwrap().len(), 201);
}

/// The five cubes under a radiant panel (photons drawn from the seed), coarsened to 5 mm.
fn five_cubes_overrides() -> Vec<String> {
    vec![
        "stages.Voxelize.cell=Size(0.005)".into(),
        "frames=40".into(),
        "thermal_speedup=2000.0".into(),
        "outputs=[]".into(),
    ]
}

#[test]
fn the_same_seed_gives_the_same_report_and_another_seed_another() {
    let (d1, d2, d3) = (
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
        tempfile::tempdir().unwrap(),
    );
    let scenes = ["five_cubes.ron", "five_cubes_iudn10.ron"];
    let one = run_compare(&scenes, five_cubes_overrides(), Some(7), d1.path());
    let two = run_compare(&scenes, five_cubes_overrides(), Some(7), d2.path());
    let other = run_compare(&scenes, five_cubes_overrides(), Some(8), d3.path());
    for (x, y) in one.sides.iter().zip(&two.sides) {
        assert_eq!(x.seed, 7);
        assert_eq!(
            x.physics, y.physics,
            "{}: same seed, other physics",
            x.scene
        );
        assert_eq!(x.series, y.series, "{}: same seed, other series", x.scene);
    }
    assert!(one.sides[0].physics.energy_absorbed_j > 0.0);
    assert_ne!(
        one.sides[0].series, other.sides[0].series,
        "the photons should depend on the seed"
    );
}

#[test]
fn compare_on_the_command_line_writes_the_report_and_refuses_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cmp");
    let o = crate::common::run(&[
        "compare",
        "configs/cube.ron",
        "configs/cube_iudn10.ron",
        "--frames",
        "5",
        "--set",
        "stages.Voxelize.cell=Cells(8)",
        "--set",
        "outputs=[]",
        "--threads",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("compare.md"));
    for f in ["compare.md", "compare.json", "compare.png"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    // Three scenes, the third the MPM strategy: one report, a column and a run each.
    let out3 = dir.path().join("cmp3");
    let o = crate::common::run(&[
        "compare",
        "configs/cube.ron",
        "configs/cube_iudn10.ron",
        "configs/mpm/cube.ron",
        "--frames",
        "2",
        "--set",
        "outputs=[]",
        "--threads",
        "1",
        "--out",
        out3.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", crate::common::stderr(&o));
    let md = std::fs::read_to_string(out3.join("compare.md")).unwrap();
    assert!(
        md.contains("| | A: cube | B: cube_iudn10 | C: mpm_cube |"),
        "{md}"
    );
    assert!(md.contains("| B / A | C / A |"), "{md}");
    assert!(md.contains("| MpmMotion | "), "{md}");
    let json: Json =
        serde_json::from_str(&std::fs::read_to_string(out3.join("compare.json")).unwrap()).unwrap();
    let sides = json["sides"].as_array().unwrap();
    assert_eq!(sides.len(), 3);
    for (side, run) in sides.iter().zip(["cube", "cube_iudn10", "mpm_cube"]) {
        assert_eq!(side["scene"], run);
        assert_eq!(side["series"].as_array().unwrap().len(), 3);
        assert!(out3.join(run).join("diagnostics.csv").is_file(), "{run}");
    }
    // One scene is not a comparison: exit 2, saying how many it takes.
    let o = crate::common::run(&["compare", "configs/cube.ron"]);
    assert_eq!(o.status.code(), Some(2), "{}", crate::common::stderr(&o));
    assert!(
        crate::common::stderr(&o).contains("<SCENE> <SCENE>..."),
        "{}",
        crate::common::stderr(&o)
    );
    // A bad second scene: exit 2, its name in the message, nothing written.
    let (_d, bad) =
        crate::common::scene_file("(name: \"x\", frames: 10, stages: [(type: \"Nope\")])");
    let out2 = dir.path().join("cmp2");
    let o = crate::common::run(&[
        "compare",
        "configs/cube.ron",
        bad.to_str().unwrap(),
        "--out",
        out2.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", crate::common::stderr(&o));
    assert!(
        crate::common::stderr(&o).contains("Nope"),
        "{}",
        crate::common::stderr(&o)
    );
    assert!(
        crate::common::is_empty_dir(&out2),
        "a failed compare wrote files"
    );
}
