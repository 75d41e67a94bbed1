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
        (type: "AirHeat"), (type: "Conduction"), (type: "PhaseTransition"),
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
