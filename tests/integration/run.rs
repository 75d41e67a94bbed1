//! Whole runs: the run directory, VTK read back by an independent reader, conservation,
//! skips, determinism across thread counts.

use crate::common::*;

use std::path::Path;

fn run_small(dir: &Path, text: &str, extra: &[&str]) -> std::path::PathBuf {
    let p = dir.join("scene.ron");
    std::fs::write(&p, text).unwrap();
    let out = dir.join("run");
    let mut args = vec!["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = run(&args);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    out
}

/// `icemelt run SCENE --out OUT -q`, which must succeed.
fn run_quietly(scene: &Path, out: &Path) {
    let o = run(&[
        "run",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "-q",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
}

#[test]
fn the_run_directory_explains_itself() {
    let d = tempfile::tempdir().unwrap();
    let out = run_small(d.path(), SMALL, &["-q"]);
    for f in [
        "scene.ron",
        "manifest.json",
        "diagnostics.csv",
        "timings.json",
        "particles.pvd",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["seed"], 3);
    assert_eq!(m["scene_sha256"].as_str().unwrap().len(), 64);
    // The resolved scene is itself a valid scene that resolves to the same text.
    let o = run(&["check", out.join("scene.ron").to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("timings.json")).unwrap()).unwrap();
    let names: Vec<&str> = t["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(
        names,
        [
            "Voxelize",
            "AirHeat",
            "PhaseTransition",
            "Diagnostics",
            "VtkParticles"
        ]
    );
    // Frames 0, 4, 8, 12 are output frames.
    let pvd = std::fs::read_to_string(out.join("particles.pvd")).unwrap();
    assert_eq!(pvd.matches("<DataSet").count(), 4, "{pvd}");
    assert!(out.join("particles/particles_00012.vtp").is_file());
}

#[test]
fn mass_is_conserved_and_the_energy_balance_closes() {
    let d = tempfile::tempdir().unwrap();
    let out = run_small(
        d.path(),
        &SMALL.replace("frames: 12", "frames: 60"),
        &["-q"],
    );
    let t = diagnostics(&out);
    let mass = column(&t, "total_mass_kg");
    let ice = column(&t, "ice_particles");
    assert!(ice.last().unwrap() < &ice[0], "the cube must melt: {ice:?}");
    // Totals are f64 sums of f32 particle data: a water particle's f32 mass rounds by up to
    // 6e-8 of itself when the last ice of a piece turns into water particles.
    for m in &mass {
        assert!(
            ((m - mass[0]) / mass[0]).abs() < 1e-7,
            "mass {m} vs {}",
            mass[0]
        );
    }
    let absorbed = column(&t, "energy_absorbed_J");
    let stored = column(&t, "energy_stored_J");
    let a = *absorbed.last().unwrap();
    assert!(a > 100.0, "warm air heats the ice: {a} J");
    for (a, s) in absorbed.iter().zip(&stored) {
        assert!(
            (a - s).abs() <= 1e-5 * a.abs().max(1.0),
            "absorbed {a} J vs stored {s} J"
        );
    }
}

#[test]
fn with_no_heat_nothing_changes_and_stages_are_skipped() {
    let d = tempfile::tempdir().unwrap();
    let text = SMALL.replace(
        "temperature: 303.15, coefficient: 25.0",
        "temperature: 268.15, coefficient: 0.0",
    );
    let out = run_small(d.path(), &text, &["-q"]);
    let t = diagnostics(&out);
    for c in [
        "total_mass_kg",
        "ice_volume_m3",
        "temperature_min_K",
        "temperature_max_K",
        "ice_particles",
    ] {
        let v = column(&t, c);
        assert!(v.iter().all(|x| *x == v[0]), "{c} changed: {v:?}");
    }
    let timings: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("timings.json")).unwrap()).unwrap();
    let air = timings["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["name"] == "AirHeat")
        .unwrap();
    assert_eq!(air["skipped"], 24, "12 frames x 2 substeps skipped: {air}");
    assert_eq!(air["runs"], 0);
}

#[test]
fn air_at_the_ice_temperature_changes_nothing() {
    let d = tempfile::tempdir().unwrap();
    let text = SMALL
        .replace(
            "temperature: 303.15, coefficient: 25.0",
            "temperature: 268.15, coefficient: 25.0",
        )
        .replace(
            "effects: [\"air\", \"melting\"]",
            "effects: [\"air\", \"conduction\", \"melting\"]",
        )
        .replace(
            "(type: \"AirHeat\"),",
            "(type: \"AirHeat\"), (type: \"Conduction\"),",
        );
    assert!(text.contains("Conduction"));
    let out = run_small(d.path(), &text, &["-q"]);
    let t = diagnostics(&out);
    for c in [
        "total_mass_kg",
        "ice_volume_m3",
        "temperature_min_K",
        "temperature_max_K",
        "energy_absorbed_J",
    ] {
        let v = column(&t, c);
        assert!(v.iter().all(|x| *x == v[0]), "{c} changed: {v:?}");
    }
}

#[test]
fn one_and_two_threads_give_identical_outputs() {
    let d1 = tempfile::tempdir().unwrap();
    let d2 = tempfile::tempdir().unwrap();
    let a = run_small(d1.path(), SMALL, &["-q", "--threads", "1"]);
    let b = run_small(d2.path(), SMALL, &["-q", "--threads", "2"]);
    for f in [
        "diagnostics.csv",
        "scene.ron",
        "particles/particles_00012.vtp",
        "particles.pvd",
    ] {
        assert_eq!(
            std::fs::read(a.join(f)).unwrap(),
            std::fs::read(b.join(f)).unwrap(),
            "{f} differs"
        );
    }
}

#[test]
fn vtk_files_open_in_an_independent_reader_with_the_right_counts_and_fields() {
    if !vtk_reader_available() {
        return;
    }
    let d = tempfile::tempdir().unwrap();
    let out = run_small(d.path(), SMALL, &["-q"]);
    let files = [
        out.join("particles/particles_00000.vtp"),
        out.join("particles/particles_00012.vtp"),
    ];
    let o = std::process::Command::new("python3")
        .arg(root().join("tests/vtk_read.py"))
        .args(&files)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let t = diagnostics(&out);
    let particles = column(&t, "particles");
    for (k, frame) in [(0usize, 0usize), (1, 12)] {
        let f = &v[k];
        let n = particles[frame] as u64;
        assert_eq!(f["points"], n, "{f}");
        assert_eq!(f["verts"], n, "{f}");
        let arrays = f["arrays"].as_array().unwrap();
        let get = |name: &str| {
            arrays
                .iter()
                .find(|a| a["name"] == name)
                .unwrap_or_else(|| panic!("no {name} in {f}"))
        };
        for name in [
            "temperature",
            "ice_volume",
            "virtual_water",
            "mass",
            "phase",
            "latent_heat",
            "air_faces",
            "id",
        ] {
            assert_eq!(get(name)["tuples"], n, "{name}");
            assert_eq!(get(name)["components"], 1, "{name}");
        }
        assert_eq!(get("velocity")["components"], 3);
        assert_eq!(get("position")["components"], 3);
        // The cube spans 0 .. 0.02 m in y.
        let b = f["bounds"].as_array().unwrap();
        assert!(
            b[2].as_f64().unwrap() > 0.0 && b[3].as_f64().unwrap() < 0.02,
            "{f}"
        );
    }
    let t0 = v[0]["arrays"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["name"] == "temperature")
        .unwrap()
        .clone();
    assert!((t0["min"].as_f64().unwrap() - 268.15).abs() < 1e-3, "{t0}");
}

#[test]
fn default_scene_runs_with_no_arguments_and_says_where_its_output_went() {
    let d = tempfile::tempdir().unwrap();
    let o = icemelt()
        .current_dir(d.path())
        .args(["run", "--frames", "3", "-q"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    // The absolute path, so it can be pasted from any directory.
    let abs = std::fs::canonicalize(d.path().join("out/default")).unwrap();
    assert!(
        stdout(&o).contains(&format!("output written to {}", abs.display())),
        "{}",
        stdout(&o)
    );
    assert!(d.path().join("out/default/diagnostics.csv").is_file());
}

#[test]
fn a_triangle_mesh_opens_in_the_independent_reader() {
    use icemelt::framework::glam::Vec3;
    use icemelt::framework::mesh::TriangleMesh;
    if !vtk_reader_available() {
        return;
    }
    // A tetrahedron, wound outward.
    let p = [Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::Z];
    let mesh = TriangleMesh {
        positions: p.to_vec(),
        normals: p
            .iter()
            .map(|v| (*v - Vec3::splat(0.25)).normalize())
            .collect(),
        triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    };
    assert!((mesh.signed_volume() - 1.0 / 6.0).abs() < 1e-9);
    let d = tempfile::tempdir().unwrap();
    let f = d.path().join("tet.vtp");
    icemelt::framework::exporters::write_mesh_vtp(&f, &mesh).unwrap();
    let o = std::process::Command::new("python3")
        .arg(root().join("tests/vtk_read.py"))
        .arg(&f)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v[0]["points"], 4);
    assert_eq!(v[0]["polys"], 4);
    assert_eq!(v[0]["arrays"][0]["name"], "normal");
    assert_eq!(v[0]["arrays"][0]["components"], 3);
}

#[test]
fn scenes_round_trip_through_their_resolved_form() {
    let reg = icemelt::registry();
    for name in ["default.ron", "cube.ron", "sphere.ron", "bunny.ron"] {
        let path = root().join("configs").join(name);
        let a = icemelt::framework::scene::load_scene(&path, &[], &reg)
            .unwrap_or_else(|e| panic!("{name}: {e}"));
        let text = a.resolved_ron();
        let b = icemelt::framework::scene::load_text(&text, name, root(), &[], &reg).unwrap();
        assert_eq!(text, b.resolved_ron(), "{name} does not round-trip");
    }
}

#[test]
fn the_printed_summary_has_the_table_2_layout() {
    let d = tempfile::tempdir().unwrap();
    let p = d.path().join("scene.ron");
    std::fs::write(&p, SMALL).unwrap();
    let o = run(&[
        "run",
        p.to_str().unwrap(),
        "--out",
        d.path().join("r").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("| scene | # ice_particles | # water_particles | heat transfer (ms) | phase transition (ms) | total (ms) |"), "{s}");
    let header = s
        .lines()
        .find(|l| l.starts_with("| stage |"))
        .expect("per-stage table");
    let row = s
        .lines()
        .find(|l| l.starts_with("| AirHeat |"))
        .expect("AirHeat row");
    assert_eq!(
        header.matches('|').count(),
        row.matches('|').count(),
        "{header}\n{row}"
    );
}

/// A small cube that sheds water within a few frames, with the surface and the POV-Ray export.
const POV_SCENE: &str = r#"(
    name: "pov", frames: 30, frame_time: 0.0333333, substeps: 2, thermal_speedup: 800.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 272.15)],
    planes: [(height: 0.0)],
    air: (temperature: 313.15, coefficient: 25.0),
    effects: ["air", "melting", "surface_water", "drops", "surface"],
    outputs: ["povray", "surface_vtk", "surface_obj"], output_every: 30,
    stages: [
        (type: "Voxelize", params: (cell: Cells(16))), (type: "AirHeat"), (type: "PhaseTransition"),
        (type: "VirtualWaterTransfer"), (type: "WaterEmission", params: (volume_fraction: 0.2, outlets: Anywhere)),
        (type: "SphFluid"), (type: "DensityField"), (type: "MarchingCubes"), (type: "Diagnostics"),
    ],
)"#;

/// The number after `keyword {` in a POV-Ray file, and the lines of that block.
fn pov_block(text: &str, keyword: &str) -> (usize, usize) {
    let start = text.find(&format!("{keyword} {{ ")).expect(keyword) + keyword.len() + 3;
    let rest = &text[start..];
    let n: usize = rest[..rest.find(',').unwrap()].trim().parse().unwrap();
    let end = rest.find('}').unwrap();
    let entries = rest[..end]
        .lines()
        .filter(|l| l.trim_start().starts_with('<'))
        .count();
    (n, entries)
}

#[test]
fn the_povray_and_obj_exports_hold_the_surface_mesh_and_the_water_blob() {
    let (dir, scene) = scene_file(POV_SCENE);
    let out = dir.path().join("run");
    run_quietly(&scene, &out);
    let text = std::fs::read_to_string(out.join("povray/frame_00030.pov")).unwrap();
    assert!(text.contains("camera {") && text.contains("light_source {"));
    let (verts, vlines) = pov_block(&text, "vertex_vectors");
    let (normals, nlines) = pov_block(&text, "normal_vectors");
    let (faces, flines) = pov_block(&text, "face_indices");
    assert!(
        verts > 100 && faces > 100,
        "{verts} vertices, {faces} faces"
    );
    assert_eq!((vlines, nlines, flines), (verts, normals, faces));
    assert_eq!(normals, verts);
    // Every face index names a vertex.
    let block = &text[text.find("face_indices").unwrap()..];
    let max_index = block[..block.find('}').unwrap()]
        .lines()
        .filter(|l| l.trim_start().starts_with('<'))
        .flat_map(|l| {
            l.trim()
                .trim_matches(|c| c == '<' || c == '>')
                .split(',')
                .map(|x| x.parse::<usize>().unwrap())
                .collect::<Vec<_>>()
        })
        .max()
        .unwrap();
    assert!(max_index < verts);
    // One blob component per water particle of that frame.
    let (header, rows) = diagnostics(&out);
    let col = header.iter().position(|h| h == "water_particles").unwrap();
    let water = rows.last().unwrap()[col] as usize;
    assert!(water > 0, "the scene should have shed water");
    assert_eq!(text.matches("  sphere {").count(), water);
    // The same mesh went to VTK and to OBJ; tobj reads the OBJ back with the same counts.
    assert!(out.join("surface/surface_00030.vtp").is_file());
    let (models, _) = tobj::load_obj(
        out.join("surface_obj/surface_00030.obj"),
        &tobj::LoadOptions {
            triangulate: true,
            ..Default::default()
        },
    )
    .expect("tobj reads the OBJ");
    let m = &models[0].mesh;
    assert_eq!(m.positions.len() / 3, verts);
    assert_eq!(m.indices.len() / 3, faces);
    assert_eq!(m.normals.len() / 3, verts);
}

#[test]
fn the_icicles_stay_frozen_to_the_ceiling() {
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let o = run(&[
        "run",
        "configs/icicles.ron",
        "--frames",
        "3",
        "--out",
        out.to_str().unwrap(),
        "--set",
        "outputs=[]",
        "-q",
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let (h, rows) = diagnostics(&out);
    if let Some(k) = h.iter().position(|c| c == "ice_settled_voxels") {
        assert!(rows.iter().all(|r| r[k] == 0.0), "an icicle fell: {rows:?}");
    }
}

#[test]
fn a_resting_column_stands_on_its_pressure_not_on_the_guard() {
    // configs/studies/references/water_column.ron: 1,600 particles of 1 cm laid at rest in a
    // tank, 1.5 s. Once settled, the walls' pressure carries the water's weight and the
    // collision guard none of it (a guard of a quarter spacing carried 5.5%).
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    run_quietly(
        &root().join("configs/studies/references/water_column.ron"),
        &out,
    );
    let t = diagnostics(&out);
    let pressure = column(&t, "sph_pressure_support");
    let guard = column(&t, "sph_guard_support");
    assert_eq!(pressure.len(), 31, "frames 0..=30");
    for (p, g) in pressure.iter().zip(&guard).skip(20) {
        assert!(
            (p - 1.0).abs() < 3e-3,
            "the walls' pressure carries {p} of the weight"
        );
        assert!(g.abs() < 1e-3, "the guard carries {g} of the weight");
    }
}
