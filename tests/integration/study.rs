//! `icemelt study`: the runner on small sweeps, shards and their merge, refused input, and
//! the errors of the reference problems falling as their resolution is refined.

use std::path::Path;

use crate::common::*;
use icemelt::study::{self, Metric, Study};

fn study_file(dir: &Path, text: &str) -> std::path::PathBuf {
    let p = dir.join("s.ron");
    std::fs::write(&p, text).unwrap();
    p
}

/// The cube-in-air reference at three coarse resolutions, 30 frames.
fn tiny(dir: &Path) -> std::path::PathBuf {
    let scene = root().join("configs/studies/references/cube_in_air.ron");
    study_file(
        dir,
        &format!(
            r#"(name: "tiny", scene: "{}", metric: CubeInAir, frames: Some(30),
                knobs: [(name: "cell", key: "stages.Voxelize.cell", values: ["Size(0.005)", "Size(0.004)", "Size(0.0025)"])])"#,
            scene.display()
        ),
    )
}

/// Runs the study file `s` into `out` quietly, with `extra` options, and expects success.
fn study_into(s: &Path, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "study",
        s.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

/// The tiny sweep's file, and the directory of its whole (unsharded) results.
fn tiny_whole(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
    let s = tiny(dir);
    let whole = dir.join("whole");
    study_into(&s, &whole, &[]);
    (s, whole)
}

/// The errors of a study result, in point order.
fn errors(v: serde_json::Value) -> Vec<f64> {
    v["results"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["error"].as_f64().unwrap())
        .collect()
}

fn results(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("study.json")).unwrap()).unwrap()
}

#[test]
fn a_tiny_sweep_writes_its_table_plot_and_json_with_the_pareto_front() {
    let d = tempfile::tempdir().unwrap();
    let s = tiny(d.path());
    let out = d.path().join("out");
    study_into(&s, &out, &["--jobs", "2"]);
    for f in ["study.json", "study.csv", "study.md", "study.png"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let v = results(&out);
    let r = v["results"].as_array().unwrap();
    assert_eq!(r.len(), 3);
    let errors: Vec<f64> = r.iter().map(|p| p["error"].as_f64().unwrap()).collect();
    assert!(
        errors.iter().all(|e| e.is_finite() && *e > 0.0),
        "{errors:?}"
    );
    // Each Pareto mark agrees with its definition.
    for (i, p) in r.iter().enumerate() {
        let (t, e) = (p["ms_per_frame"].as_f64().unwrap(), errors[i]);
        let dominated = r.iter().enumerate().any(|(j, q)| {
            let (tj, ej) = (q["ms_per_frame"].as_f64().unwrap(), errors[j]);
            j != i && tj <= t && ej <= e && (tj < t || ej < e)
        });
        assert_eq!(p["pareto"].as_bool().unwrap(), !dominated, "{p}");
    }
    let csv = std::fs::read_to_string(out.join("study.csv")).unwrap();
    assert_eq!(csv.lines().count(), 4, "{csv}");
    assert!(csv.starts_with("cell,error,ms_per_frame"), "{csv}");
}

#[test]
fn shards_merge_into_the_whole_studys_errors() {
    let d = tempfile::tempdir().unwrap();
    let (s, whole) = tiny_whole(d.path());
    let mut files = vec![];
    for i in 0..2 {
        let dir = d.path().join(format!("shard{i}"));
        let shard = format!("{i}/2");
        study_into(&s, &dir, &["--shard", &shard]);
        assert!(!dir.join("study.png").exists(), "a shard draws no plot");
        files.push(dir.join("study.json"));
    }
    // Points 0 and 2 in shard 0, point 1 in shard 1.
    assert_eq!(
        results(&d.path().join("shard0"))["results"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    let merged = d.path().join("merged");
    let o = run(&[
        "study",
        "--merge",
        files[0].to_str().unwrap(),
        files[1].to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert_eq!(errors(results(&whole)), errors(results(&merged)));
    assert!(merged.join("study.png").is_file());
    // One shard alone is refused, naming the missing point.
    let o = run(&[
        "study",
        "--merge",
        files[1].to_str().unwrap(),
        "--out",
        merged.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("[0, 2] are in no shard"),
        "{}",
        stderr(&o)
    );
    // The same shard twice too.
    let o = run(&[
        "study",
        "--merge",
        files[0].to_str().unwrap(),
        files[0].to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("in two shards"), "{}", stderr(&o));
}

#[test]
fn the_gnu_parallel_example_shards_and_merges_into_the_whole_study() {
    if !gnu_parallel_available() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let (s, whole) = tiny_whole(d.path());
    let out = d.path().join("parallel");
    let o = std::process::Command::new("bash")
        .arg(root().join("scripts/study_parallel.sh"))
        .args([
            s.to_str().unwrap(),
            "3",
            out.to_str().unwrap(),
            "--",
            "-j",
            "2",
        ])
        .env("ICEMELT", env!("CARGO_BIN_EXE_icemelt"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    for i in 0..3 {
        assert!(out.join(format!("shard_{i}/study.json")).is_file());
    }
    assert_eq!(errors(results(&whole)), errors(results(&out)));
    assert!(out.join("study.png").is_file() && out.join("study.csv").is_file());
    // A failing shard fails the script.
    let o = std::process::Command::new("bash")
        .arg(root().join("scripts/study_parallel.sh"))
        .args([
            "/nonexistent.ron",
            "2",
            d.path().join("bad").to_str().unwrap(),
        ])
        .env("ICEMELT", env!("CARGO_BIN_EXE_icemelt"))
        .output()
        .unwrap();
    assert!(!o.status.success());
}

#[test]
fn bad_studies_are_refused_with_the_file_and_what_is_wrong() {
    let d = tempfile::tempdir().unwrap();
    let s = study_file(
        d.path(),
        "(name: \"x\", scene: \"a.ron\", metric: Cubic, knobs: [])",
    );
    let o = run(&["study", s.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    let e = stderr(&o);
    assert!(e.contains("s.ron:1:") && e.contains("Cubic"), "{e}");
    let s = tiny(d.path());
    for shard in ["3/2", "x", "1/0"] {
        let o = run(&["study", s.to_str().unwrap(), "--shard", shard]);
        assert_eq!(o.status.code(), Some(2), "{shard}");
        assert!(stderr(&o).contains("--shard"), "{}", stderr(&o));
    }
    let s = study_file(
        d.path(),
        "(name: \"x\", scene: \"a.ron\", metric: CubeInAir, knobs: [])",
    );
    let o = run(&["study", s.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("at least one knob"), "{}", stderr(&o));
    let s = study_file(
        d.path(),
        r#"(name: "x", scene: "a.ron", metric: CubeInAir,
            knobs: [(name: "k", key: "x", values: ["1", "2"], labels: ["one"])])"#,
    );
    let o = run(&["study", s.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("knob 'k': 1 labels for 2 values"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn the_dam_break_study_puts_the_incompressible_front_on_martin_and_moyce() {
    // Two points of configs/studies/water_front.ron: the weakly compressible law at the
    // baseline's 1 m/s, and the pressure solver at its default tolerance.
    let d = tempfile::tempdir().unwrap();
    let scene = root().join("configs/studies/references/dam_break.ron");
    let s = study_file(
        d.path(),
        &format!(
            r#"(name: "front", scene: "{}", metric: DamBreakFront,
                knobs: [(name: "model", key: "set", values: [
                    "stages.SphFluid.pressure=WeaklyCompressible; stages.SphFluid.sound_speed=1",
                    "stages.SphFluid.pressure=DivergenceFree(())",
                ], labels: ["WCSPH 1 m/s", "DFSPH"])])"#,
            scene.display()
        ),
    );
    let out = d.path().join("out");
    study_into(&s, &out, &[]);
    let e = errors(results(&out));
    // RMS of Z / Z_experiment - 1 over T = 0.83 .. 3.35: measured 0.24 and 0.04.
    assert!(
        e[1] < 0.1,
        "the DFSPH front is off the experiment by {}",
        e[1]
    );
    assert!(e[0] > 2.0 * e[1], "{e:?}");
    let md = std::fs::read_to_string(out.join("study.md")).unwrap();
    assert!(
        md.contains("| WCSPH 1 m/s |") && md.contains("| DFSPH |"),
        "{md}"
    );
}

#[test]
fn shards_partition_the_points() {
    let s: Study = ron::from_str(
        r#"(name: "p", scene: "x.ron", metric: EnergyBalance,
            knobs: [(name: "a", key: "x", values: ["1", "2", "3"]), (name: "b", key: "y", values: ["u", "v"])])"#,
    )
    .unwrap();
    let all = study::points(&s);
    assert_eq!(all.len(), 6);
    assert_eq!(
        all[1].values,
        vec![("a".into(), "1".into()), ("b".into(), "v".into())]
    );
    for n in 1..=7 {
        let mut seen: Vec<usize> = (0..n)
            .flat_map(|i| study::shard(all.clone(), (i, n)))
            .map(|p| p.index)
            .collect();
        seen.sort();
        assert_eq!(seen, (0..6).collect::<Vec<_>>(), "n = {n}");
    }
    assert_eq!(s.metric, Metric::EnergyBalance);
}

/// Errors of a study file's sweep with its knobs' values replaced (in knob order).
fn sweep_values(file: &str, frames: Option<u32>, values: &[&[&str]]) -> Vec<f64> {
    let path = root().join(file);
    let mut s = study::load(&path).unwrap();
    s.frames = frames.or(s.frames);
    for (k, v) in s.knobs.iter_mut().zip(values) {
        k.values = v.iter().map(|x| x.to_string()).collect();
    }
    let points = study::points(&s);
    let r = study::run(&s, path.parent().unwrap(), &points, 1, 2, &|_, _| {}).unwrap();
    r.iter().map(|p| p.error).collect()
}

/// Observed orders of convergence between successive errors of a sweep refined by 2 a point.
fn orders(e: &[f64]) -> Vec<f64> {
    e.windows(2).map(|w| (w[0] / w[1]).log2()).collect()
}

#[test]
fn the_cube_in_air_error_falls_as_the_lattice_is_refined() {
    let e = sweep_values(
        "configs/studies/cube_resolution.ron",
        None,
        &[&["Implicit"]],
    );
    assert_eq!(e.len(), 5);
    assert!(e.windows(2).all(|w| w[1] < w[0]), "{e:?}");
    assert!(e[4] < 0.01, "{e:?}");
}

#[test]
fn the_sphere_conduction_error_falls_as_space_and_time_are_refined_together() {
    // dt ~ dx^2. The whole study (docs/conduction.md), implicit: with the air on the sphere's
    // true surface 3.54e-2, 1.17e-2, 5.67e-3, 3.24e-3 at 2, 1, 0.67, 0.5 mm (and 2.08e-3,
    // 1.43e-3 at 0.4, 0.33 mm: orders 1.98, 2.05); on the voxel faces 3.91e-2, 1.26e-2,
    // 5.27e-3, 4.38e-3 (the staircase surface holds it below second order).
    let e = sweep_values(
        "configs/studies/sphere_conduction.ron",
        None,
        &[
            &["Surface", "Face"],
            &["Implicit"],
            &[
                "stages.Voxelize.cell=Size(0.00066667); substeps=9",
                "stages.Voxelize.cell=Size(0.0005); substeps=16",
            ],
        ],
    );
    let order = |a: f64, b: f64| (a / b).ln() / (4.0f64 / 3.0).ln();
    assert!(order(e[0], e[1]) >= 1.8, "surface: {e:?}");
    assert!(order(e[2], e[3]) < 1.0, "faces: {e:?}");
    assert!(e[1] < 0.8 * e[3], "{e:?}");
}

#[test]
fn the_stefan_front_of_the_implicit_melt_layer_converges_faster_than_the_plain_enthalpy_method() {
    // The convergence run (`icemelt study configs/studies/stefan.ron`, docs/conduction.md),
    // space and time refined together: the plain enthalpy method (the explicit path) 6.42e-2,
    // 3.21e-2, 1.63e-2, 8.19e-3 at 2, 1, 0.5, 0.25 mm, first order (its front sits at the
    // melting cell's centre); the implicit step's sub-cell front with its water layer 3.95e-3,
    // 9.31e-4, 3.01e-4, 8.07e-5 (orders 2.09, 1.63, 1.90; with a straight-line layer 3.98e-3,
    // 9.07e-4, 3.21e-4, 9.60e-5, without a layer 5.54e-3, 1.98e-3, 6.47e-4, 1.88e-4). Here the
    // first three of each.
    let e = sweep_values(
        "configs/studies/stefan.ron",
        None,
        &[
            &["Implicit", "Explicit"],
            &[
                "stages.Voxelize.cell=Size(0.002); substeps=1",
                "stages.Voxelize.cell=Size(0.001); substeps=4",
                "stages.Voxelize.cell=Size(0.0005); substeps=16",
            ],
        ],
    );
    let (implicit, explicit) = (&e[..3], &e[3..]);
    for o in orders(explicit) {
        assert!((o - 1.0).abs() < 0.15, "explicit order {o}: {e:?}");
    }
    for (i, x) in implicit.iter().zip(explicit) {
        assert!(*i < 0.07 * x, "{e:?}");
    }
    let o = orders(implicit);
    assert!(o.iter().all(|&o| o > 1.3), "implicit orders {o:?}: {e:?}");
    // From 2 to 0.5 mm as a whole: at least 1.7 (1.86 measured).
    let whole = (implicit[0] / implicit[2]).log2() / 2.0;
    assert!(
        whole > 1.7,
        "implicit order from 2 to 0.5 mm {whole}: {e:?}"
    );
}

#[test]
fn the_stefan_fronts_error_in_space_is_a_few_hundred_thousandths_of_its_depth() {
    // The same reference with the time step converged (1,024 substeps a frame of 60 s), so
    // that what is left is the error in space: 5.3e-5 at 2 mm and 4.4e-5 at 1 mm. With the
    // water layer a straight line and the melt's first cells as plain cells it was 8.6e-4
    // and 3.15e-4 (docs/conduction.md, "The Stefan front in space").
    let e = sweep_values(
        "configs/studies/stefan.ron",
        None,
        &[
            &["Implicit"],
            &[
                "stages.Voxelize.cell=Size(0.002); substeps=1024",
                "stages.Voxelize.cell=Size(0.001); substeps=1024",
            ],
        ],
    );
    assert!(e[0] < 8e-5 && e[1] < 6e-5, "{e:?}");
    assert!(e[1] < e[0], "{e:?}");
}

#[test]
fn the_slab_conduction_converges_at_second_order_when_space_and_time_are_refined_together() {
    // The cube with held faces (three slabs): 2 mm with 1 substep, 1 mm with 4, 0.5 mm with 16
    // (parabolic refinement), the held faces acting on the voxel faces. Measured 2.82e-2,
    // 9.10e-3, 2.48e-3 (orders 1.63 from 10 to 20 cells across, 1.88 from 20 to 40); the
    // explicit path, whose air exchange is split from the conduction, 1.49, 1.25.
    let e = sweep_values(
        "configs/studies/cube_conduction.ron",
        None,
        &[
            &["Implicit"],
            &[
                "stages.Voxelize.cell=Size(0.002); substeps=1",
                "stages.Voxelize.cell=Size(0.001); substeps=4",
                "stages.Voxelize.cell=Size(0.0005); substeps=16",
            ],
        ],
    );
    let o = orders(&e);
    assert!(o[0] > 1.5, "{o:?}: {e:?}");
    assert!(o[1] >= 1.8, "{o:?}: {e:?}");
}

#[test]
fn the_surface_volume_error_falls_as_the_lattice_and_the_surface_grid_are_refined() {
    // `surface.ron` (README "What accuracy costs"): at 2, 1, 0.5 mm the calibrated f gives
    // 0.124, 0.052, 0.018 and the exact f 0.167, 0.116, 0.076; here the first two of each.
    let e = sweep_values(
        "configs/studies/surface.ron",
        None,
        &[&["Exact", "Calibrated"], &["Size(0.002)", "Size(0.001)"]],
    );
    let (exact, calibrated) = (&e[..2], &e[2..]);
    assert!(
        exact[1] < exact[0] && calibrated[1] < calibrated[0],
        "{e:?}"
    );
    assert!(calibrated[1] < 0.6 * exact[1], "{e:?}");
    assert!(calibrated[1] < 0.06, "{e:?}");
    // At 1 mm the surface grid's refinement converges too (0.074, 0.052, 0.039 at 1, 2, 4
    // cells per voxel).
    let e = sweep_values(
        "configs/studies/surface_refine.ron",
        None,
        &[&["Calibrated"], &["1", "2", "4"]],
    );
    assert!(e.windows(2).all(|w| w[1] < w[0]), "{e:?}");
}

#[test]
fn the_photon_noise_falls_as_the_photon_count_grows() {
    // Against 64,000 photons per step, 6 frames: each 4x more photons should halve the
    // Monte Carlo error (N^-1/2); measured 4.3e-2, 1.4e-2, 5.3e-3 (ratios 3.0, 2.7). The
    // reference's own noise is 1/4 of the 4,000-photon point's.
    let e = sweep_values(
        "configs/studies/photons.ron",
        Some(6),
        &[&["250", "1000", "4000", "64000"]],
    );
    assert_eq!(e[3], 0.0, "{e:?}");
    for w in e[..3].windows(2) {
        assert!(w[1] < w[0] / 1.5, "{e:?}");
    }
}

#[test]
fn the_sphere_in_air_error_falls_as_the_lattice_is_refined() {
    // 5, 10, 15, 20 voxels across the radius: 3.60e-2, 2.58e-2, 1.64e-2, 1.61e-2 (the ice is
    // at its melting point: both schemes alike).
    let e = sweep_values("configs/studies/sphere_in_air.ron", None, &[&["Implicit"]]);
    assert_eq!(e.len(), 4);
    assert!(e.windows(2).all(|w| w[1] < w[0]), "{e:?}");
    assert!(e[3] < 0.02, "{e:?}");
}

#[test]
fn mass_and_energy_are_conserved_to_round_off_in_every_method_and_source() {
    let mass = sweep_values(
        "configs/studies/conservation.ron",
        Some(30),
        &[&["../default.ron", "../cube_iudn10.ron"]],
    );
    assert!(mass.iter().all(|&e| e < 1e-12), "{mass:?}");
    let energy = sweep_values(
        "configs/studies/energy.ron",
        Some(30),
        &[&["references/cube_panel.ron", "references/stefan.ron"]],
    );
    assert!(energy.iter().all(|&e| e < 1e-6), "{energy:?}");
}

#[test]
fn the_method_study_runs_all_three_strategies_and_virtual_water_is_the_most_accurate() {
    // Each point's `set` value swaps the scene (`scene=`) and sets that strategy's own
    // resolution knob. Measured (docs/studies.md): [IUDN10] 2.97e-1, 1.69e-1, 9.17e-2; virtual
    // water 3.15e-2, 7.27e-3, 2.39e-3; MPM 8.69e-2, 1.24e-1, 1.15e-1 at 4, 2, 1 mm.
    let path = root().join("configs/studies/method.ron");
    let s = study::load(&path).unwrap();
    let points = study::points(&s);
    assert_eq!(points.len(), 9);
    let r = study::run(&s, path.parent().unwrap(), &points, 1, 2, &|_, _| {}).unwrap();
    let e: Vec<f64> = r.iter().map(|p| p.error).collect();
    let n: Vec<usize> = r.iter().map(|p| p.particles).collect();
    // The same particle counts in every strategy: 125, 1,000, 8,000.
    assert_eq!(
        n,
        [125, 1000, 8000, 125, 1000, 8000, 125, 1000, 8000],
        "{n:?}"
    );
    let (iudn10, vw, mpm) = (&e[0..3], &e[3..6], &e[6..9]);
    assert!(vw.windows(2).all(|w| w[1] < w[0] / 2.0), "{vw:?}");
    assert!(iudn10.windows(2).all(|w| w[1] < w[0]), "{iudn10:?}");
    for i in 0..3 {
        assert!(vw[i] < iudn10[i] / 5.0 && vw[i] < mpm[i], "{e:?}");
    }
    // MPM's heat-only melt stays on the ice and holds the first surface, so it does not
    // converge to this curve; it stays within 15% of the volume (docs/mpm.md).
    assert!(mpm.iter().all(|&x| x.is_finite() && x < 0.15), "{mpm:?}");
    // The MPM points ran the MPM heat stage: their scene was swapped.
    assert!(
        r[6..9]
            .iter()
            .all(|p| p.stage_ms.iter().any(|(s, _)| s == "MpmHeat")),
        "the MPM points did not run MpmHeat"
    );
}
