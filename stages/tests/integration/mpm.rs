//! The MPM strategy (`stages/src/mpm/`): floating ice (Archimedes), water at rest, heat and
//! its bookkeeping, determinism.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

fn sim(text: &str) -> Simulation {
    let reg = icemelt_stages::registry();
    let loaded = load_text(text, "mpm.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    s
}

/// A 2 cm ice cube at its melting point dropped 2 mm onto 3 cm of water in a 5 cm tank, 2 mm
/// particles (4 mm cells), motion only, 2 s.
const FLOAT: &str = r#"(
    frames: 60, frame_time: 0.0333333, substeps: 1,
    domain: (min: (0.0, 0.0, 0.0), max: (0.05, 0.06, 0.05)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.025, 0.042, 0.025), temperature: 273.15)],
    effects: ["mpm_motion", "drops"],
    stages: [
        (type: "MpmSeed", params: (spacing: 0.002)),
        (type: "WaterBlock", params: (min: (0.0, 0.0, 0.0), max: (0.05, 0.03, 0.05), spacing: 0.002, temperature: 273.15)),
        (type: "MpmMotion"),
        (type: "Diagnostics"),
    ],
)"#;

struct Particles {
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    phase: Vec<u32>,
    rho: Vec<f32>,
    mass: Vec<f32>,
}

fn particles(s: &Simulation) -> Particles {
    Particles {
        x: s.store.read::<Vec3>("position").unwrap().to_vec(),
        v: s.store.read::<Vec3>("velocity").unwrap().to_vec(),
        phase: s.store.read::<u32>("phase").unwrap().to_vec(),
        rho: s.store.read::<f32>("density").unwrap().to_vec(),
        mass: s.store.read::<f32>("mass").unwrap().to_vec(),
    }
}

/// The submerged fraction of the cube: its bottom and top faces are its lowest and highest
/// particles half a spacing out, its cross-section `(top - bottom)^2`, and the water's surface
/// the level at which the water at rest density (`N s^3`) and the submerged part fill the tank
/// (`A h = N s^3 + a^2 (h - bottom)`). Also the surface read from the water's top particles
/// away from the cube (the mean column top, plus half a spacing), for comparison.
fn submerged(p: &Particles, s: f32, tank: f32) -> (f32, f32, f32, f32, f32) {
    let ice: Vec<Vec3> = (0..p.x.len())
        .filter(|&i| p.phase[i] == 0)
        .map(|i| p.x[i])
        .collect();
    let bottom = ice.iter().fold(f32::MAX, |a, x| a.min(x.y)) - 0.5 * s;
    let top = ice.iter().fold(f32::MIN, |a, x| a.max(x.y)) + 0.5 * s;
    let c = ice.iter().fold(Vec3::ZERO, |a, &x| a + x) / ice.len() as f32;
    let water = (0..p.x.len()).filter(|&i| p.phase[i] == 1).count() as f32 * s.powi(3);
    let a2 = (top - bottom).powi(2);
    let level = (water - a2 * bottom) / (tank * tank - a2);
    let mut tops = std::collections::BTreeMap::new();
    for i in (0..p.x.len()).filter(|&i| p.phase[i] == 1) {
        let x = p.x[i];
        if (x.x - c.x).abs().max((x.z - c.z).abs()) < 0.015 {
            continue;
        }
        let key = ((x.x / s) as i32, (x.z / s) as i32);
        let e = tops.entry(key).or_insert(f32::MIN);
        *e = e.max(x.y);
    }
    let surface = tops.values().sum::<f32>() / tops.len() as f32 + 0.5 * s;
    (
        (level - bottom) / (top - bottom),
        level,
        surface,
        bottom,
        top,
    )
}

#[test]
fn a_floating_ice_cube_sinks_to_the_fraction_archimedes_gives() {
    let mut s = sim(FLOAT);
    let mut trace = vec![];
    for f in 1..=60 {
        let r = s.step().unwrap();
        let subs = r.get("mpm_substeps").unwrap();
        if f % 5 == 0 {
            let p = particles(&s);
            let (frac, level, surface, bottom, top) = submerged(&p, 0.002, 0.05);
            let ke: f64 = (0..p.x.len())
                .map(|i| 0.5 * p.mass[i] as f64 * p.v[i].length_squared() as f64)
                .sum();
            eprintln!("frame {f}: {subs} substeps, submerged {frac:.4} (level {level:.5}, top particles {surface:.5}, cube {bottom:.5} .. {top:.5}), ke {ke:.2e} J");
            trace.push(frac);
        }
    }
    let p = particles(&s);
    // Settled (1.5 s after the drop): the mean of the last four samples (0.5 s) is
    // rho_ice / rho_water within 2% (measured 0.932, +1.6%; the cube still bobs by 1%).
    let last = trace[trace.len() - 4..].iter().sum::<f32>() / 4.0;
    let want = 917.0 / 1000.0;
    assert!(
        (last / want - 1.0).abs() < 0.02,
        "submerged fraction {last}, Archimedes {want}"
    );
    // The water's density: p95 within 1% of rho_0.
    let mut rho: Vec<f32> = (0..p.x.len())
        .filter(|&i| p.phase[i] == 1)
        .map(|i| p.rho[i] / 1000.0)
        .collect();
    rho.sort_by(f32::total_cmp);
    let p95 = rho[rho.len() * 95 / 100];
    eprintln!("water density median {} p95 {p95}", rho[rho.len() / 2]);
    assert!(p95 <= 1.01, "density p95 {p95} rho_0");
}

#[test]
fn a_resting_water_column_keeps_its_height_and_density() {
    let text = FLOAT
        .replace(
            "objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.025, 0.042, 0.025), temperature: 273.15)],",
            "objects: [],",
        )
        .replace("(type: \"MpmSeed\", params: (spacing: 0.002)),", "");
    let mut s = sim(&text);
    for f in 1..=30 {
        s.step().unwrap();
        if f % 10 == 0 {
            let p = particles(&s);
            let top = p.x.iter().fold(0.0f32, |a, x| a.max(x.y));
            let mut ys: Vec<f32> = p.x.iter().map(|x| x.y).collect();
            ys.sort_by(f32::total_cmp);
            let mut rho: Vec<f32> = p.rho.clone();
            rho.sort_by(f32::total_cmp);
            let ke: f64 = (0..p.x.len())
                .map(|i| 0.5 * p.mass[i] as f64 * p.v[i].length_squared() as f64)
                .sum();
            eprintln!("frame {f}: top {top:.5}, y q99 {:.5}, lowest {:.5}, density median {:.4} p95 {:.4} max {:.4}, ke {ke:.2e}", ys[ys.len() * 99 / 100], ys[0], rho[rho.len() / 2], rho[rho.len() * 95 / 100], rho[rho.len() - 1]);
            // Compressed by at most 1% (p95), as the SPH water; the column's top layer (q99
            // of the heights; 29 mm at rest) within 2.5 mm: measured 31.2 mm, a looser top
            // (docs/mpm.md).
            assert!(
                rho[rho.len() * 95 / 100] <= 1010.0,
                "density p95 {}",
                rho[rho.len() * 95 / 100]
            );
            assert!(
                (ys[ys.len() * 99 / 100] - 0.029).abs() < 0.0025,
                "top layer at {}",
                ys[ys.len() * 99 / 100]
            );
            assert!(
                ys[0] >= 0.0 && top < 0.045,
                "water left the column: {} .. {top}",
                ys[0]
            );
        }
    }
}

/// A 2 cm ice cube at its melting point in 20 K warmer air (h = 10 W/(m^2 K)), heat only (the
/// particles stay where they are; the melt stays on the ice as water), 2 mm particles.
const CUBE_IN_AIR: &str = r#"(
    frames: 20, frame_time: 0.0333333, substeps: 2, thermal_speedup: 3600.0,
    domain: (min: (-0.02, -0.02, -0.02), max: (0.02, 0.02, 0.02)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.0, 0.0), temperature: 273.15)],
    air: (temperature: 293.15, coefficient: 10.0),
    effects: ["mpm_motion", "mpm_heat"],
    stages: [(type: "MpmSeed", params: (spacing: 0.002)), (type: "MpmHeat"), (type: "Diagnostics")],
)"#;

#[test]
fn the_heat_the_air_gives_melts_the_cube_and_the_energy_balance_closes() {
    let mut s = sim(CUBE_IN_AIR);
    let (mut absorbed, mut balance, mut drift, mut volume) = (0.0, 0.0, 0.0, 0.0);
    let mut area = 0.0;
    for _ in 0..20 {
        let r = s.step().unwrap();
        absorbed = r.get("energy_absorbed_J").unwrap();
        balance = r.get("energy_balance_J").unwrap();
        drift = r.get("mass_drift_rel").unwrap();
        volume = r.get("ice_volume_m3").unwrap();
        area = r.get("mpm_exposed_area_m2").unwrap();
    }
    let t = 20.0 * 0.0333333 * 3600.0;
    let rate = 10.0 * 20.0 / (917.0 * 333.5e3);
    let analytic = (0.02f64 - 2.0 * rate * t).powi(3);
    eprintln!(
        "after {t} s: absorbed {absorbed:.3} J, balance {balance:.3e} J, mass drift {drift:.1e}, ice {volume:.4e} m^3 (analytic with the melt removed {analytic:.4e}), exposed area {area:.4e} m^2"
    );
    // The six faces of the cube.
    assert!(
        (area - 6.0 * 0.02 * 0.02).abs() < 1e-9,
        "exposed area {area}"
    );
    assert!(drift.abs() < 1e-12, "mass drift {drift}");
    assert!(
        balance.abs() <= 1e-6 * absorbed,
        "energy balance {balance} J of {absorbed} J"
    );
    // The heat the air gives at 20 K over the surface is h A dT t at most.
    assert!(absorbed > 0.0 && absorbed <= 10.0 * 6.0 * 4e-4 * 20.0 * t);
    // The melt stays on the ice (no motion), so the air keeps the first surface's area: the
    // ice melts at least as fast as the shrinking cube of the analytic curve, and by no more
    // than the heat the fixed area lets in.
    let most = 8e-6 - (10.0 * 6.0 * 4e-4 * 20.0 * t) / (917.0 * 333.5e3);
    assert!(
        volume <= analytic * 1.02 && volume >= most,
        "ice {volume} m^3"
    );
}

/// The same floating cube on one and on two threads: the same positions, bit for bit.
#[test]
fn a_run_is_the_same_on_one_and_two_threads() {
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| {
                let text = FLOAT
                    .replace(
                        "frames: 60, frame_time: 0.0333333, substeps: 1,",
                        "frames: 3, frame_time: 0.0333333, substeps: 1,",
                    )
                    .replace(
                        "(type: \"MpmMotion\"),",
                        "(type: \"MpmMotion\"), (type: \"MpmHeat\"),",
                    )
                    .replace(
                        "effects: [\"mpm_motion\", \"drops\"]",
                        "effects: [\"mpm_motion\", \"drops\", \"mpm_heat\"]",
                    )
                    .replace("temperature: 273.15)),", "temperature: 293.15)),");
                assert!(
                    text.contains("frames: 3,") && text.contains("(type: \"MpmHeat\")"),
                    "the scene was not edited"
                );
                let mut s = sim(&text);
                for _ in 0..3 {
                    s.step().unwrap();
                }
                let p = particles(&s);
                let t = s.store.read::<f32>("temperature").unwrap().to_vec();
                (p.x, t)
            })
    };
    let (a, b) = (run(1), run(2));
    assert!(a == b, "one and two threads differ");
}

/// A 7.5 mm layer of 5 C water on a plate at -20 C (contact 200 W/(m^2 K)), 2.5 mm particles,
/// 800 s of heat.
const REFREEZE: &str = r#"(
    frames: 50, frame_time: 0.0333333, substeps: 1, thermal_speedup: 480.0,
    domain: (min: (0.0, 0.0, 0.0), max: (0.03, 0.02, 0.03)),
    objects: [],
    planes: [(height: 0.0, temperature: Some(253.15), contact_coefficient: 200.0)],
    air: (temperature: 278.15, coefficient: 10.0),
    effects: ["mpm_motion", "mpm_heat", "drops"],
    stages: [
        (type: "WaterBlock", params: (min: (0.0, 0.0, 0.0), max: (0.03, 0.0075, 0.03), spacing: 0.0025, temperature: 278.15)),
        (type: "MpmHeat"),
        (type: "MpmMotion"),
        (type: "Diagnostics"),
    ],
)"#;

#[test]
fn water_on_a_cold_plate_freezes_and_releases_the_latent_heat_it_should() {
    let mut s = sim(REFREEZE);
    let (mut absorbed, mut balance, mut converted) = (0.0, 0.0, 0.0);
    let (mut ice, mut contact) = (0.0, 0.0);
    for _ in 0..50 {
        let r = s.step().unwrap();
        absorbed = r.get("energy_absorbed_J").unwrap();
        balance = r.get("energy_balance_J").unwrap();
        converted = r.get("latent_converted_J").unwrap();
        ice = r.get("ice_particles").unwrap();
        contact = r.get("mpm_contact_area_m2").unwrap();
    }
    let m = 1000.0f64 * 0.0025f64.powi(3);
    let p = particles(&s);
    let n = p.x.len() as f64;
    eprintln!(
        "{ice} of {n} particles frozen, latent {converted:.3} J, absorbed {absorbed:.3} J, balance {balance:.2e} J, contact area {contact:.3e} m^2"
    );
    // The plate's contact is its area under the water (the nodes at the walls by their fill).
    assert!(
        (contact / (0.03 * 0.03) - 1.0).abs() < 0.05,
        "contact area {contact}"
    );
    // Part of the layer froze, from the plate up.
    assert!(ice > 0.1 * n && ice < n, "{ice} of {n} frozen");
    // Frozen from the plate up: the ice lies lower than the water on average (the layer is
    // 1.5 cells thick, so the front is not resolved within it).
    let mean_y = |phase: u32| {
        let ys: Vec<f32> = (0..p.x.len())
            .filter(|&i| p.phase[i] == phase)
            .map(|i| p.x[i].y)
            .collect();
        ys.iter().sum::<f32>() / ys.len() as f32
    };
    let (ice_y, water_y) = (mean_y(0), mean_y(1));
    eprintln!("mean height: ice {ice_y} m, water {water_y} m");
    assert!(ice_y < water_y, "ice at {ice_y} m, water at {water_y} m");
    // Each frozen particle released m L, booked as converted latent heat; the heat drawn out
    // (negative absorbed) is the water's sensible heat and that latent heat; the balance closes.
    assert!(
        (converted + ice * m * 333.5e3).abs() < 1e-6 * converted.abs(),
        "converted {converted} J for {ice} frozen particles"
    );
    assert!(
        absorbed < converted,
        "absorbed {absorbed} J, latent {converted} J"
    );
    assert!(
        balance.abs() <= 1e-6 * absorbed.abs(),
        "balance {balance} of {absorbed} J"
    );
}

#[test]
fn ice_frozen_on_a_plate_melts_again_when_the_plate_warms_and_returns_its_latent_heat() {
    // The freezing scene above, whose plate warms from -20 C to 30 C between 800 and 900 s of
    // heat (frames 50 to 56), then holds: 144 particles freeze by frame 40, the ice (cooled
    // towards the plate) warms back until frame 91, and all of it has melted by frame 110.
    let text = REFREEZE.replace(
        "temperature: Some(253.15),",
        "temperature: Some(253.15), schedule: [(800.0, 253.15), (900.0, 303.15)],",
    );
    let mut s = sim(&text);
    let m = 1000.0f64 * 0.0025f64.powi(3);
    let (mut peak, mut peak_latent, mut first_melt) = (0.0f64, 0.0f64, None);
    let (mut ice, mut converted, mut balance, mut absorbed) = (0.0, 0.0, 0.0, 0.0);
    let mut moved = 0.0f64;
    for f in 1..=120 {
        let r = s.step().unwrap();
        ice = r.get("ice_particles").unwrap();
        converted = r.get("latent_converted_J").unwrap();
        balance = r.get("energy_balance_J").unwrap();
        let now = r.get("energy_absorbed_J").unwrap();
        moved += (now - absorbed).abs();
        absorbed = now;
        if ice > peak {
            (peak, peak_latent) = (ice, converted);
        }
        if f > 50 && ice < peak && first_melt.is_none() {
            first_melt = Some(f);
        }
        if f % 10 == 0 {
            eprintln!("frame {f}: {ice} ice particles, latent {converted:.2} J, absorbed {absorbed:.2} J, balance {balance:.2e} J");
        }
    }
    eprintln!("peak {peak} frozen (latent {peak_latent:.2} J), first melt at frame {first_melt:?}, end {ice} ice, latent {converted:.3e} J; heat moved {moved:.1} J, balance {balance:.2e} J");
    // It froze while the plate was cold, and only melted after it warmed.
    assert!(peak > 50.0, "only {peak} particles froze");
    assert!(
        first_melt.is_some_and(|f| f > 50),
        "melting began at {first_melt:?}"
    );
    // All of it melted again, and the latent heat freezing released came back: the booked
    // latent heat is that of the ice left (none).
    assert_eq!(ice, 0.0, "{ice} particles still frozen");
    assert!(
        (peak_latent + peak * m * 333.5e3).abs() < 1e-6 * peak_latent.abs(),
        "latent {peak_latent} J for {peak} frozen"
    );
    assert!(
        converted.abs() < 1e-6 * peak_latent.abs(),
        "latent {converted} J left with no ice"
    );
    // The ledger closes over the heat moved both ways.
    assert!(
        balance.abs() <= 1e-6 * moved,
        "balance {balance} J of {moved} J moved"
    );
}

/// A 2 cm cube at its melting point dropped from 3 cm onto the floor (0.77 m/s), motion only,
/// 2.5 mm particles, ice of 3e4 Pa (a wave speed of 6.6 m/s: the impact squeezes it 12%).
const DROP: &str = r#"(
    frames: 30, frame_time: 0.0333333, substeps: 1,
    domain: (min: (0.0, 0.0, 0.0), max: (0.05, 0.08, 0.05)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.025, 0.04, 0.025), temperature: 273.15)],
    effects: ["mpm_motion"],
    stages: [
        (type: "MpmSeed", params: (spacing: 0.0025)),
        (type: "MpmMotion", params: (youngs_modulus: 3e4PLASTICITY)),
        (type: "Diagnostics"),
    ],
)"#;

#[test]
fn snow_plasticity_keeps_the_dent_of_a_drop_that_elastic_ice_springs_back_from() {
    let run = |plasticity: &str| {
        let mut s = sim(&DROP.replace("PLASTICITY", plasticity));
        for _ in 0..30 {
            s.step().unwrap();
        }
        let p = particles(&s);
        let (lo, hi) =
            p.x.iter()
                .fold((f32::MAX, f32::MIN), |(a, b), x| (a.min(x.y), b.max(x.y)));
        let ke: f64 = (0..p.x.len())
            .map(|i| 0.5 * p.mass[i] as f64 * p.v[i].length_squared() as f64)
            .sum();
        let jp = s
            .store
            .read::<f32>("mpm_jp")
            .map(|j| j.to_vec())
            .unwrap_or_default();
        (hi - lo + 0.0025, ke, jp)
    };
    let (elastic, ke_e, none) = run("");
    let (snow, ke_s, jp) = run(", plasticity: Snow(())");
    let lowest = jp.iter().copied().fold(f32::MAX, f32::min);
    let flowed = jp.iter().filter(|&&j| (j - 1.0).abs() > 1e-3).count();
    eprintln!("height elastic {elastic:.5} m (ke {ke_e:.2e} J), snow {snow:.5} m (ke {ke_s:.2e} J); J_P lowest {lowest}, {flowed} of {} flowed", jp.len());
    assert!(none.is_empty(), "mpm_jp is declared only with plasticity");
    // Elastic ice springs back to its 2 cm (measured 19.98 mm, the particles' extent) and
    // still rings; the snow-plastic cube flows where the floor stopped it (J_P down to 0.76),
    // keeps a dent (18.49 mm) and is at rest (the flow took the impact's energy).
    assert!(
        (elastic - 0.02).abs() < 0.02 * 0.02,
        "elastic height {elastic}"
    );
    assert!(
        flowed > 0 && lowest < 0.99,
        "no plastic flow: J_P lowest {lowest}"
    );
    assert!(
        snow < elastic - 0.01 * 0.02,
        "snow height {snow} against {elastic}"
    );
    assert!(
        ke_s < 1e-2 * ke_e,
        "snow kinetic energy {ke_s} J against {ke_e} J"
    );
}
