//! The command line: exit codes, and the message of every bad-input path.

use crate::common::*;

/// Runs `check` on a scene text; returns (exit code, stderr).
fn check(text: &str, extra: &[&str]) -> (i32, String) {
    let (_d, p) = scene_file(text);
    let mut args = vec!["check", p.to_str().unwrap()];
    args.extend_from_slice(extra);
    let o = run(&args);
    (o.status.code().unwrap_or(-1), stderr(&o))
}

const STAGES: &str = r#"stages: [(type: "Voxelize"), (type: "AirHeat"), (type: "Diagnostics")]"#;

#[test]
fn a_good_scene_checks_with_exit_0_and_prints_the_graph() {
    let (_d, p) = scene_file(SMALL);
    let o = run(&["check", p.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("stages in execution order"), "{out}");
    assert!(out.contains("AirHeat [effect air"), "{out}");
    assert!(out.contains("reads:  <particles>, air_faces"), "{out}");
}

#[test]
fn ron_syntax_error_names_file_line_and_column() {
    let (code, err) = check(
        "(\n effects: [\"air\"],\n stages: [(type: \"AirHeat\" params: ())],\n)",
        &[],
    );
    assert_eq!(code, 2);
    assert!(err.contains("scene.ron:3:"), "{err}");
    assert!(err.contains("Expected comma"), "{err}");
}

#[test]
fn unknown_stage_names_the_closest_known_ones() {
    let (code, err) = check(r#"(effects: [], stages: [(type: "AirHaet")])"#, &[]);
    assert_eq!(code, 2);
    assert!(
        err.contains("unknown stage 'AirHaet'; did you mean 'AirHeat'?"),
        "{err}"
    );
    assert!(err.contains("scene.ron:1:"), "{err}");
}

#[test]
fn unknown_keys_are_errors() {
    let (code, err) = check(r#"(effects: [], colour: 3, stages: [])"#, &[]);
    assert_eq!(code, 2);
    assert!(err.contains("Unexpected field named `colour`"), "{err}");
    let (code, err) = check(
        r#"(effects: ["air"], stages: [(type: "AirHeat", params: (coefficent: 3.0))])"#,
        &[],
    );
    assert_eq!(code, 2);
    assert!(
        err.contains(
            "stage 'AirHeat': Unexpected field named `coefficent`, expected one of `coefficient`"
        ),
        "{err}"
    );
}

#[test]
fn out_of_range_and_non_finite_values_name_the_field_and_the_range() {
    let (code, err) = check(
        r#"(effects: ["air"], stages: [(type: "AirHeat", params: (coefficient: -3.0))])"#,
        &[],
    );
    assert_eq!(code, 2);
    assert!(err.contains("stages[0] (AirHeat).coefficient: must be a finite number in [0, 1000000] W/(m^2 K); got -3"), "{err}");
    let (code, err) = check(
        &format!("(effects: [\"air\"], air: (temperature: NaN), {STAGES})"),
        &[],
    );
    assert_eq!(code, 2);
    assert!(
        err.contains("air.temperature: must be a finite number in [1, 10000] K; got NaN"),
        "{err}"
    );
    let (code, err) = check(&format!("(effects: [], frame_time: inf, {STAGES})"), &[]);
    assert_eq!(code, 2);
    assert!(
        err.contains("frame_time: must be a finite number greater than 0 s; got inf"),
        "{err}"
    );
}

#[test]
fn an_object_outside_the_domain_is_named() {
    let (code, err) =
        check(&format!("(effects: [], objects: [(shape: Sphere(radius: 1.0), center: (0.0, 0.0, 0.0))], {STAGES})"), &[]);
    assert_eq!(code, 2);
    assert!(err.contains("objects[0]: object spans"), "{err}");
    assert!(err.contains("outside the domain"), "{err}");
}

#[test]
fn a_missing_mesh_names_the_paths_it_tried() {
    let (code, err) = check(
        &format!("(effects: [], objects: [(shape: Mesh(path: \"nope.obj\", fit: Height(0.05)), center: (0.0, 0.05, 0.0))], {STAGES})"),
        &[],
    );
    assert_eq!(code, 2);
    assert!(
        err.contains("objects[0].shape.path: file 'nope.obj' not found; tried"),
        "{err}"
    );
    assert!(err.contains("models/nope.obj"), "{err}");
}

#[test]
fn unknown_effects_empty_and_missing_files_are_bad_input() {
    let (code, err) = check(r#"(effects: ["radiaton"], stages: [])"#, &[]);
    assert_eq!(code, 2);
    assert!(err.contains("unknown effect 'radiaton'"), "{err}");
    let (code, err) = check("", &[]);
    assert_eq!(code, 2);
    assert!(err.contains("scene.ron:1:1: the scene is empty"), "{err}");
    let o = run(&["check", "/no/such/scene.ron"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("/no/such/scene.ron: cannot read scene"),
        "{}",
        stderr(&o)
    );
    let (code, err) = check(r#"(stages: [])"#, &[]);
    assert_eq!(code, 2);
    assert!(
        err.contains("missing field named `effects`") || err.contains("`effects`"),
        "{err}"
    );
}

#[test]
fn set_overrides_apply_and_bad_ones_are_named() {
    let (code, err) = check(
        SMALL,
        &[
            "--set",
            "stages.AirHeat.coefficient=5",
            "--set",
            "air.temperature=280",
        ],
    );
    assert_eq!(code, 0, "{err}");
    let (code, err) = check(SMALL, &["--set", "air.temprature=5"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("no key 'temprature' under 'air' (did you mean 'temperature'?)"),
        "{err}"
    );
    let (code, err) = check(SMALL, &["--set", "air.temperature=NaN"]);
    assert_eq!(code, 2);
    assert!(err.contains("must be a finite number"), "{err}");
    let (code, err) = check(SMALL, &["--set", "frames=0"]);
    assert_eq!(code, 2);
    assert!(
        err.contains("frames: must be a finite number in [1, 10000000] frames; got 0"),
        "{err}"
    );
}

#[test]
fn a_failed_validation_writes_nothing() {
    let (d, p) = scene_file(&SMALL.replace("frames: 12", "frames: 0"));
    let out = d.path().join("run");
    let o = run(&["run", p.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        !out.exists(),
        "nothing may be written for a scene that fails validation"
    );
}

#[test]
fn an_unwritable_or_foreign_output_directory_is_refused() {
    let (d, p) = scene_file(SMALL);
    let blocker = d.path().join("file");
    std::fs::write(&blocker, "x").unwrap();
    let o = run(&[
        "run",
        p.to_str().unwrap(),
        "-q",
        "--out",
        blocker.join("sub").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("cannot create the run directory"),
        "{}",
        stderr(&o)
    );
    let foreign = d.path().join("mine");
    std::fs::create_dir(&foreign).unwrap();
    std::fs::write(foreign.join("thesis.tex"), "precious").unwrap();
    let o = run(&[
        "run",
        p.to_str().unwrap(),
        "-q",
        "--out",
        foreign.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("holds no icemelt run"),
        "{}",
        stderr(&o)
    );
    assert_eq!(
        std::fs::read_to_string(foreign.join("thesis.tex")).unwrap(),
        "precious"
    );
}

#[test]
fn usage_errors_exit_2_and_stages_lists_parameters() {
    assert_eq!(run(&["frobnicate"]).status.code(), Some(2));
    let o = run(&["stages"]);
    assert_eq!(o.status.code(), Some(0));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        s.contains("AirHeat (built-in; effect air; every substep)"),
        "{s}"
    );
    assert!(s.contains("- coefficient = None  [W/(m^2 K)]"), "{s}");
    assert!(s.contains("- cell = Cells(32)"), "{s}");
    assert!(
        s.contains("VtkParticles (framework; output particles_vtk"),
        "{s}"
    );
}

#[test]
fn every_shipped_scene_checks() {
    let models = std::env::var_os("ICEMELT_MODELS")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| root().join("../shared/models"));
    let mut n = 0;
    let entries = ["configs", "configs/mpm"]
        .iter()
        .flat_map(|d| std::fs::read_dir(root().join(d)).unwrap());
    for entry in entries {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "ron") {
            let text = std::fs::read_to_string(&p).unwrap();
            if text.contains("Mesh(") && !models.is_dir() {
                let _ = std::io::Write::write_fmt(
                    &mut std::io::stderr(),
                    format_args!(
                    "SKIPPED {}: it needs the Stanford meshes; set ICEMELT_MODELS (none at {})\n",
                    p.display(),
                    models.display()
                ),
                );
                continue;
            }
            let o = icemelt()
                .args(["check", p.to_str().unwrap()])
                .env("ICEMELT_MODELS", &models)
                .output()
                .unwrap();
            assert_eq!(o.status.code(), Some(0), "{}: {}", p.display(), stderr(&o));
            n += 1;
        }
    }
    assert!(n >= 2, "configs/ holds the shipped scenes");
}

#[test]
fn the_surface_and_the_renderers_are_built_only_when_an_output_asks_for_them() {
    let check = |outputs: &str| {
        let o = run(&[
            "check",
            "configs/cube.ron",
            "--set",
            &format!("outputs={outputs}"),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        String::from_utf8_lossy(&o.stdout).into_owned()
    };
    let order = |text: &str| text.split("dropped:").next().unwrap_or("").to_string();
    let none = check("[]");
    let kept = order(&none);
    assert!(
        !kept.contains("DensityField") && !kept.contains("MarchingCubes"),
        "{none}"
    );
    assert!(
        !none.contains("RayTracer") && !none.contains("PovrayExport"),
        "{none}"
    );
    let mesh = order(&check("[\"surface_vtk\"]"));
    assert!(
        mesh.contains("MarchingCubes") && !mesh.contains("RayTracer"),
        "{mesh}"
    );
    let images = order(&check("[\"images\"]"));
    assert!(
        images.contains("DensityField") && images.contains("RayTracer"),
        "{images}"
    );
    assert!(!images.contains("PovrayExport"), "{images}");
    let pov = order(&check("[\"povray\"]"));
    assert!(
        pov.contains("PovrayExport") && !pov.contains("RayTracer"),
        "{pov}"
    );
}

#[test]
fn backend_gpu_runs_a_whole_scene_on_an_adapter_or_says_there_is_none() {
    let dir = tempfile::tempdir().unwrap();
    let scene = |backend: &str, out: &std::path::Path| {
        run(&[
            "run",
            "--frames",
            "40",
            "--backend",
            backend,
            "--set",
            "thermal_speedup=6000.0",
            "--set",
            "outputs=[]",
            "--out",
            out.to_str().unwrap(),
            "-q",
        ])
    };
    let out = dir.path().join("run");
    let o = scene("gpu", &out);
    let err = stderr(&o);
    if o.status.success() {
        assert!(err.contains("icemelt: GPU adapter "), "{err}");
        // The heat stages ran on the device, the copies were counted, mass was conserved.
        let timings: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("timings.json")).unwrap())
                .unwrap();
        let side = |name: &str| {
            timings["stages"]
                .as_array()
                .unwrap()
                .iter()
                .find(|s| s["name"] == name)
                .map(|s| s["side"].as_str().unwrap().to_string())
        };
        assert_eq!(side("AirHeat").as_deref(), Some("device"));
        // The implicit conduction solve has no device path (docs/gpu.md); the explicit one
        // does (stages/tests/integration/gpu.rs).
        assert_eq!(side("Conduction").as_deref(), Some("host"));
        assert_eq!(side("SphFluid").as_deref(), Some("device"));
        assert_eq!(side("PhaseTransition").as_deref(), Some("host"));
        assert!(timings["gpu_transfers"]["upload_bytes"].as_u64().unwrap() > 0);
        let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
        let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
        let col = |k: &str| head.iter().position(|h| *h == k).unwrap();
        let (drift, water) = (col("mass_drift_rel"), col("water_particles"));
        let last_row = |csv: &str| -> Vec<f64> {
            csv.lines()
                .last()
                .unwrap()
                .split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        };
        let last = last_row(&csv);
        assert!(last[drift].abs() < 1e-6, "mass drift {}", last[drift]);
        assert!(
            last[water] > 0.0,
            "the GPU run should melt into water particles"
        );
        // The same scene on the CPU: the same melt and the same water (the default
        // divergence-free solver on both), to a few particles.
        let cpu = dir.path().join("cpu");
        assert!(scene("cpu", &cpu).status.success());
        let csv = std::fs::read_to_string(cpu.join("diagnostics.csv")).unwrap();
        let ice = col("ice_particles");
        let on_cpu = last_row(&csv);
        for k in [water, ice] {
            assert!(
                (last[k] - on_cpu[k]).abs() <= 0.02 * on_cpu[k].max(100.0),
                "{}: {} on the GPU, {} on the CPU",
                head[k],
                last[k],
                on_cpu[k]
            );
        }
        // The air on the sphere's true surface (`boundary: Surface`) runs on the host, with
        // the explicit conduction on the device: the heat taken is the CPU's.
        let sphere = |backend: &str, out: &std::path::Path| {
            let o = run(&[
                "run",
                "configs/studies/references/sphere_conduction.ron",
                "--set",
                "frames=10",
                "--set",
                "stages.Conduction.scheme=Explicit",
                "--backend",
                backend,
                "--out",
                out.to_str().unwrap(),
                "-q",
            ]);
            assert!(o.status.success(), "{}", stderr(&o));
            let csv = std::fs::read_to_string(out.join("diagnostics.csv")).unwrap();
            let head: Vec<String> = csv
                .lines()
                .next()
                .unwrap()
                .split(',')
                .map(String::from)
                .collect();
            let k = head.iter().position(|h| h == "energy_absorbed_J").unwrap();
            last_row(&csv)[k]
        };
        let (on_gpu, on_cpu) = (
            sphere("gpu", &dir.path().join("sg")),
            sphere("cpu", &dir.path().join("sc")),
        );
        assert!(
            (on_gpu - on_cpu).abs() <= 1e-6 * on_cpu,
            "{on_gpu} J, {on_cpu} J"
        );
        let t: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(dir.path().join("sg/timings.json")).unwrap(),
        )
        .unwrap();
        let air = t["stages"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["name"] == "AirHeat");
        assert_eq!(air.unwrap()["side"], "host");
        let o = run(&["check", "configs/cube.ron", "--backend", "gpu"]);
        let text = stdout(&o);
        assert!(
            text.contains("on the device: AirHeat, SphFluid")
                && text.contains("copies in a steady-state frame")
                && text.contains("download before Conduction"),
            "{text}"
        );
    } else {
        assert!(
            std::env::var_os("ICEMELT_REQUIRE_GPU").is_none(),
            "ICEMELT_REQUIRE_GPU is set but --backend gpu failed: {err}"
        );
        assert_eq!(o.status.code(), Some(2), "{err}");
        assert!(err.contains("--backend gpu: no GPU adapter found"), "{err}");
        let _ = std::io::Write::write_fmt(
            &mut std::io::stderr(),
            format_args!("SKIPPED the GPU run: no adapter here\n"),
        );
    }
    let o = run(&["check", "configs/cube.ron", "--backend", "quantum"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("unknown backend 'quantum' (accepted: auto, cpu, gpu)"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bench_refuses_an_unknown_benchmark_naming_those_it_accepts() {
    let o = run(&["bench", "--only", "cube,dragon", "--frames", "1"]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("unknown benchmark 'dragon' (accepted here: cube, sphere, bunny, armadillo, mpm_cube, mpm_sphere)"),
        "{}",
        stderr(&o)
    );
    // The device comparison has no MPM rows (no device path).
    let o = run(&[
        "bench",
        "--cpu-vs-gpu",
        "--only",
        "mpm_cube",
        "--frames",
        "1",
    ]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("unknown benchmark 'mpm_cube'"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bench_scaling_prints_time_and_memory_per_particle_for_each_grid() {
    let d = tempfile::tempdir().unwrap();
    let json = d.path().join("scaling.json");
    let o = run(&[
        "bench",
        "--scaling",
        "--grids",
        "8,12",
        "--frames",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(out.contains("| 8^3 |") && out.contains("| 12^3 |"), "{out}");
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    assert_eq!(rows.len(), 2);
    // The cube fills 3/4 of the domain's side: more cells, more particles.
    let n: Vec<u64> = rows
        .iter()
        .map(|r| r["particles"].as_u64().unwrap())
        .collect();
    assert!(n[1] > 2 * n[0], "{n:?}");
    for r in rows {
        assert!(r["ms_per_frame"].as_f64().unwrap() > 0.0);
        // The MC construction column is there: the surface ran on every frame.
        let groups = r["groups_ms"].as_array().unwrap();
        assert!(
            groups.iter().any(|g| g[0] == "MC construction"),
            "{groups:?}"
        );
    }
}

#[test]
fn surface_reconstructs_a_runs_particles_and_refuses_what_it_cannot_do() {
    // A resting column of 1,600 water particles of 1 cm, one frame, as a run writes it.
    let d = tempfile::tempdir().unwrap();
    let out = d.path().join("run");
    let o = run(&[
        "run",
        "configs/studies/references/water_column.ron",
        "--frames",
        "1",
        "--set",
        "outputs=[\"particles_vtk\"]",
        "--set",
        "output_every=1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let vtp = out.join("particles/particles_00001.vtp");
    let (xyz, obj) = (d.path().join("water.xyz"), d.path().join("water.obj"));
    let args = |extra: &[&str]| {
        let mut a = vec!["surface", vtp.to_str().unwrap(), "--repeat", "2"];
        a.extend_from_slice(extra);
        run(&a)
    };
    let o = args(&[
        "--xyz",
        xyz.to_str().unwrap(),
        "--out",
        obj.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let text = stdout(&o);
    assert!(text.contains("1600 particles, radius 0.005 m"), "{text}");
    assert!(text.contains("median"), "{text}");
    // splashsurf's input: three little-endian f32 per particle.
    assert_eq!(std::fs::metadata(&xyz).unwrap().len(), 1600 * 12);
    let mesh = std::fs::read_to_string(&obj).unwrap();
    assert!(mesh.lines().filter(|l| l.starts_with("f ")).count() > 1000);
    // The enclosed volume: the particles' 1.6 L within 10% (the iso-surface of a flat
    // lattice face stands a little over half a spacing off its outer particles: 1.70 L).
    let volume: f64 = text
        .split("volume ")
        .nth(1)
        .and_then(|v| v.split(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("{text}"));
    assert!((volume / 1.6e-3 - 1.0).abs() < 0.1, "{volume} m^3");
    // It does not replace a file, and it names what is missing.
    let again = args(&["--xyz", xyz.to_str().unwrap()]);
    assert_eq!(again.status.code(), Some(2));
    assert!(
        stderr(&again).contains("--xyz") && stderr(&again).contains("exists"),
        "{}",
        stderr(&again)
    );
    let ice = args(&["--phase", "ice"]);
    assert_eq!(ice.status.code(), Some(2));
    assert!(
        stderr(&ice).contains("no particles of phase 0"),
        "{}",
        stderr(&ice)
    );
    let missing = run(&["surface", d.path().join("none.vtp").to_str().unwrap()]);
    assert_eq!(missing.status.code(), Some(2));
    assert!(
        stderr(&missing).contains("none.vtp"),
        "{}",
        stderr(&missing)
    );
    let range = args(&["--cube-size", "0.01"]);
    assert_eq!(range.status.code(), Some(2));
    assert!(stderr(&range).contains("cube_size"), "{}", stderr(&range));
}

/// The relative links of a Markdown text: `[text](target)` and `src="target"`, without
/// web and mail links.
fn relative_links(text: &str) -> Vec<String> {
    let mut out = vec![];
    for (open, close) in [("](", ')'), ("src=\"", '"')] {
        let mut rest = text;
        while let Some(i) = rest.find(open) {
            rest = &rest[i + open.len()..];
            let Some(j) = rest.find(close) else { break };
            let target = rest[..j].trim();
            if !target.is_empty()
                && !target.contains("://")
                && !target.starts_with("mailto:")
                && !target.contains(' ')
            {
                out.push(target.to_string());
            }
        }
    }
    out
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces as hyphens.
fn anchor(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || *c == ' ' || *c == '-' || *c == '_')
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

#[test]
fn every_relative_link_of_the_readme_and_the_docs_resolves() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pages = vec![root.join("README.md"), root.join("CHANGELOG.md")];
    for e in std::fs::read_dir(root.join("docs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "md") {
            pages.push(p);
        }
    }
    let mut broken = vec![];
    let mut checked = 0;
    for page in &pages {
        let text = std::fs::read_to_string(page).unwrap();
        for link in relative_links(&text) {
            let (file, frag) = match link.split_once('#') {
                Some((f, a)) => (f, Some(a)),
                None => (link.as_str(), None),
            };
            let target = if file.is_empty() {
                page.clone()
            } else {
                page.parent().unwrap().join(file)
            };
            checked += 1;
            if !target.exists() {
                broken.push(format!("{}: {link} (no such file)", page.display()));
                continue;
            }
            if let Some(frag) = frag {
                let body = std::fs::read_to_string(&target).unwrap_or_default();
                let found = body
                    .lines()
                    .filter(|l| l.starts_with('#'))
                    .any(|l| anchor(l.trim_start_matches('#')) == frag);
                if !found {
                    broken.push(format!("{}: {link} (no such heading)", page.display()));
                }
            }
        }
    }
    assert!(checked > 50, "only {checked} links found");
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
    // The front door stays short: depth goes in docs/.
    let readme = std::fs::read_to_string(root.join("README.md")).unwrap();
    let n = readme.lines().count();
    assert!(n <= 300, "README.md has {n} lines (at most 300)");
}

#[test]
fn the_committed_stage_reference_is_what_the_binary_writes() {
    let o = run(&["stages", "--markdown"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let now = String::from_utf8(o.stdout).unwrap();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/stage-reference.md");
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        now.contains("## SphFluid") && now.contains("| `pressure` |"),
        "{now}"
    );
    assert!(
        committed == now,
        "docs/stage-reference.md is not the binary's stage reference: run `cargo run --release -- stages --markdown > docs/stage-reference.md`"
    );
}
