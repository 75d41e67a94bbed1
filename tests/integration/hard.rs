//! The stability suite (issue 8): every scene in `configs/hard/` runs to its end with no NaN or
//! infinity in the store, mass conserved to 1e-6 relative, the energy balance closed, every
//! particle inside the domain with no negative ice volume or virtual water, and water speeds
//! under a stated bound; the adaptive substeps are counted in the report. A case that cannot
//! be made stable declares `// expect: error <text>` and must stop with that error, naming
//! the parameter. `// expect: unchanged` also asks that the store stays bit for bit the same.
//! `// then: KEY OP VALUE` lines (OP one of `=`, `<`, `>`) check the last frame's report, so
//! that each case shows what it claims (everything melted, water formed, ...).

use std::path::PathBuf;

use icemelt::framework::field::FieldKind;
use icemelt::framework::glam::Vec3;
use icemelt::SceneSource;

/// Mass drift allowed over a run, relative.
const MASS_TOLERANCE: f64 = 1e-6;
/// Energy balance allowed, relative to the larger of the heat absorbed and the heat stored.
const ENERGY_TOLERANCE: f64 = 1e-6;
/// Gravity, m/s^2.
const G: f64 = 9.81;

fn hard(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(format!("configs/hard/{name}.ron"))
}

/// A stage parameter of the planned scene, as JSON (`None` if the stage is not planned).
fn param(sim: &icemelt::framework::Simulation, stage: &str, key: &str) -> Option<f64> {
    sim.plan
        .stages
        .iter()
        .find(|p| p.name == stage)
        .and_then(|p| {
            let v = serde_json::to_value(&*p.stage).ok()?;
            v["params"][key].as_f64()
        })
}

/// What the case must show.
enum Expect {
    Ok,
    Unchanged,
    Error(String),
}

fn expectation(text: &str) -> Expect {
    let line = text
        .lines()
        .find_map(|l| l.strip_prefix("// expect: "))
        .expect("a hard case states `// expect: ...`");
    match line.trim() {
        "ok" => Expect::Ok,
        "unchanged" => Expect::Unchanged,
        e => Expect::Error(
            e.strip_prefix("error ")
                .expect("ok, unchanged or error <text>")
                .into(),
        ),
    }
}

fn check(name: &str) {
    let path = hard(name);
    let text = std::fs::read_to_string(&path).unwrap();
    let expect = expectation(&text);
    let registry = icemelt::registry();
    let mut sim = match icemelt::prepare(&SceneSource::File(path.clone()), &[], &registry) {
        Ok(s) => s,
        Err(e) => match &expect {
            Expect::Error(want) if e.to_string().contains(want.as_str()) => return,
            _ => panic!("{name}: {e}"),
        },
    };
    let before = sim.store.image();
    let domain = sim.scene.domain.clone();
    // Free fall over the domain height, plus the launch speed of new water, plus twice the
    // numerical sound speed (weakly compressible SPH keeps pressure-driven speeds near c_s).
    let height = (domain.max.y - domain.min.y) as f64;
    let launch = param(&sim, "WaterEmission", "speed").unwrap_or(0.0);
    let sound = param(&sim, "SphFluid", "sound_speed").unwrap_or(0.0);
    let bound = (2.0 * G * height).sqrt() + launch + 2.0 * sound;
    let (mut fastest, mut sph, mut conduction, mut water_max) = (0.0f64, 0.0, 0.0, 0.0f64);
    let frames = sim.scene.frames;
    for _ in 0..frames {
        let r = match sim.step() {
            Ok(r) => r.clone(),
            Err(e) => match &expect {
                Expect::Error(want) => {
                    let msg = e.to_string();
                    assert!(
                        msg.contains(want.as_str()),
                        "{name}: expected '{want}', got: {msg}"
                    );
                    assert!(
                        e.is_bad_input(),
                        "{name}: a parameter error is bad input: {msg}"
                    );
                    return;
                }
                _ => panic!("{name}: frame {}: {e}", sim.frame() + 1),
            },
        };
        let f = sim.frame();
        let get = |k: &str| r.get(k).unwrap_or(0.0);
        let drift = get("mass_drift_rel");
        assert!(
            drift.abs() <= MASS_TOLERANCE,
            "{name}: frame {f}: mass drift {drift:e}"
        );
        let (absorbed, stored) = (get("energy_absorbed_J"), get("energy_stored_J"));
        let balance = get("energy_balance_J");
        // The heat involved: absorbed from sources, stored, or moved inside and spent on
        // melting (a reservoir object heating the ice absorbs nothing from outside).
        let latent = get("latent_converted_J");
        let scale = absorbed.abs().max(stored.abs()).max(latent).max(1e-9);
        assert!(
            balance.abs() <= ENERGY_TOLERANCE * scale,
            "{name}: frame {f}: energy balance {balance:e} J of {scale:e} J"
        );
        let v = get("water_speed_max_m_s");
        assert!(
            v <= bound,
            "{name}: frame {f}: water at {v} m/s, bound {bound:.3} m/s"
        );
        fastest = fastest.max(v);
        sph += get("sph_substeps");
        conduction += get("conduction_substeps");
        water_max = water_max.max(get("water_particles"));
        sim.sync_host().unwrap();
        let s = &sim.store;
        assert_eq!(s.first_non_finite(), None, "{name}: frame {f}");
        let pos = s.read::<Vec3>("position").unwrap();
        for (i, p) in pos.iter().enumerate() {
            let inside = p.cmpge(domain.min - 1e-6).all() && p.cmple(domain.max + 1e-6).all();
            assert!(
                inside,
                "{name}: frame {f}: particle {i} at {p} left the domain"
            );
        }
        for field in ["ice_volume", "virtual_water"] {
            if s.has_field(field) {
                let col = s.read::<f32>(field).unwrap();
                assert!(
                    col.iter().all(|&x| x >= 0.0),
                    "{name}: frame {f}: negative {field}"
                );
            }
        }
    }
    let last = sim.record().clone();
    for line in text.lines().filter_map(|l| l.strip_prefix("// then: ")) {
        let w: Vec<&str> = line.split_whitespace().collect();
        let [key, op, value] = w[..] else {
            panic!("{name}: bad then line '{line}'")
        };
        let (got, want): (f64, f64) = (last.get(key).unwrap_or(0.0), value.parse().unwrap());
        let ok = match op {
            "=" => got == want,
            "<" => got < want,
            ">" => got > want,
            _ => panic!("{name}: bad operator in '{line}'"),
        };
        assert!(ok, "{name}: at the end {key} = {got}, expected {op} {want}");
    }
    match expect {
        Expect::Error(want) => panic!("{name}: ran to the end, expected an error '{want}'"),
        Expect::Unchanged => {
            let after = sim.store.image();
            for ((n, k, a), (_, _, b)) in before.columns.iter().zip(&after.columns) {
                assert!(
                    a == b || *k == FieldKind::U32 && n == "age",
                    "{name}: field '{n}' changed with no heat"
                );
            }
            assert_eq!(before.ids, after.ids, "{name}: particles changed");
        }
        Expect::Ok => {}
    }
    sim.finish().unwrap();
    eprintln!(
        "{name}: {frames} frames, max water {water_max}, fastest {fastest:.3} m/s (bound {bound:.3}), SPH substeps {sph}, conduction substeps {conduction}"
    );
}

macro_rules! cases {
    ($($name:ident),* $(,)?) => {
        $(
            #[test]
            fn $name() {
                check(stringify!($name));
            }
        )*

        /// Every scene in configs/hard/ has a test here (and the suite has at least 12).
        #[test]
        fn every_hard_scene_is_tested() {
            let listed = [$(stringify!($name)),*];
            let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/hard");
            let mut found: Vec<String> = std::fs::read_dir(dir)
                .unwrap()
                .filter_map(|e| {
                    let p = e.unwrap().path();
                    (p.extension()? == "ron").then(|| p.file_stem().unwrap().to_string_lossy().into_owned())
                })
                .collect();
            found.sort();
            let mut l: Vec<String> = listed.iter().map(|s| s.to_string()).collect();
            l.sort();
            assert_eq!(found, l);
            assert!(l.len() >= 12);
        }
    };
}

cases!(
    all_melted,
    big_lattice,
    fast_transfer,
    hot_panel,
    hot_point,
    huge_vwp,
    incompressible_puddle,
    long_frame,
    melt_layer,
    no_heat,
    single_particle,
    stiff_water,
    thin_icicle,
    tiny_vwp,
    walls,
    water_on_cold_ice,
);
