//! The whole virtual-water pipeline on a small melting cube: conservation and sanity.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

const SCENE: &str = r#"(
    frames: 60, frame_time: 0.0333333, substeps: 2, thermal_speedup: 3000.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 268.15)],
    planes: [(height: 0.0)],
    air: (temperature: 303.15, coefficient: 25.0),
    effects: ["air", "conduction", "melting", "surface_water", "drops"],
    stages: [
        (type: "Voxelize", params: (cell: Cells(16))),
        (type: "AirHeat"), (type: "Conduction"), (type: "IceWaterConduction"), (type: "PhaseTransition"),
        (type: "VirtualWaterTransfer"), (type: "WaterEmission", params: (volume_fraction: 1.0)),
        (type: "IceWaterAttraction"), (type: "SphFluid"), (type: "WaterAbsorption"),
        (type: "Diagnostics"),
    ],
)"#;

#[test]
fn melting_cube_conserves_mass_and_energy_and_stays_sane() {
    let reg = icemelt_stages::registry();
    let loaded = load_text(SCENE, "water.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    let mut first = None;
    let mut water_seen = 0.0f64;
    for _ in 0..60 {
        let r = s.step().unwrap().clone();
        let m = r.get("total_mass_kg").unwrap();
        let m0 = *first.get_or_insert(m);
        assert!(((m - m0) / m0).abs() < 1e-9, "mass drift {}", (m - m0) / m0);
        let a = r.get("energy_absorbed_J").unwrap();
        let b = r.get("energy_balance_J").unwrap();
        assert!(
            b.abs() <= 1e-6 * a.abs().max(1.0),
            "energy balance {b} J of {a} J"
        );
        water_seen = water_seen.max(r.get("water_particles").unwrap());
        let pos = s.store.read::<Vec3>("position").unwrap();
        let vel = s.store.read::<Vec3>("velocity").unwrap();
        let z = s.store.read::<f32>("virtual_water").unwrap();
        let d = &s.scene.domain;
        for p in 0..pos.len() {
            assert!(
                pos[p].is_finite() && vel[p].is_finite(),
                "NaN at particle {p}"
            );
            assert!(
                d.contains(pos[p]),
                "particle {p} left the domain: {}",
                pos[p]
            );
            assert!(pos[p].y >= 0.0, "particle {p} below the floor");
            assert!(vel[p].length() < 5.0, "particle {p} too fast: {}", vel[p]);
            assert!(z[p] >= 0.0);
        }
    }
    assert!(
        water_seen > 10.0,
        "the cube should shed water particles: {water_seen}"
    );
}

/// Water poured onto cold ice: the ice warms, the water cools to 273.15 K and freezes
/// (its latent field goes negative), and the heat balance still closes.
#[test]
fn water_on_cold_ice_gives_up_heat_and_freezes() {
    use icemelt_framework::Value;
    let text = r#"(
        frames: 1, frame_time: 0.02, substeps: 1, thermal_speedup: 500.0,
        domain: (min: (-0.01, 0.0, -0.01), max: (0.01, 0.02, 0.01)),
        objects: [(shape: Box(size: (0.02, 0.005, 0.02)), center: (0.0, 0.0025, 0.0), temperature: 250.0)],
        planes: [(height: 0.0)],
        effects: ["conduction", "melting", "drops"],
        stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "IceWaterConduction"),
                 (type: "PhaseTransition"), (type: "SphFluid"), (type: "Diagnostics")],
    )"#;
    let reg = icemelt_stages::registry();
    let loaded = load_text(text, "cold.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    // Water first (no cell), then the ice lattice and the frame-0 report in init.
    for i in 0..16 {
        let x = -0.008 + 0.001 * i as f32;
        s.store
            .push(
                &[
                    ("position", Value::Vec3(Vec3::new(x, 0.0058, 0.0))),
                    ("mass", Value::F32(1.0e-6)),
                    ("phase", Value::U32(1)),
                    ("temperature", Value::F32(283.15)),
                ],
                None,
            )
            .unwrap();
    }
    s.init().unwrap();
    for _ in 0..20 {
        let r = s.step().unwrap();
        let b = r.get("energy_balance_J").unwrap();
        // 16 drops carry ~0.7 J above the melting point; f32 latent fields round at ~1e-8 J.
        assert!(b.abs() < 1e-6, "energy balance {b} J");
    }
    let phase = s.store.read::<u32>("phase").unwrap();
    let t = s.store.read::<f32>("temperature").unwrap();
    let e = s.store.read::<f32>("latent_heat").unwrap();
    let water: Vec<usize> = (0..phase.len()).filter(|&p| phase[p] == 1).collect();
    assert_eq!(water.len(), 16);
    assert!(
        water.iter().all(|&w| t[w] <= 273.151),
        "water cooled to the melting point"
    );
    assert!(water.iter().any(|&w| e[w] < 0.0), "some water froze");
    assert!(
        (0..phase.len()).any(|p| phase[p] == 0 && t[p] > 250.5),
        "the ice warmed"
    );
}
