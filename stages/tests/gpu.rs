//! GPU stages against their CPU twins (wgpu; on a machine without a GPU, Mesa's lavapipe).
//! Without an adapter the tests say so and pass, unless ICEMELT_REQUIRE_GPU is set (CI sets it
//! after installing lavapipe), in which case they fail.

use std::sync::Arc;

use icemelt_framework::gpu::{Backend, Gpu};
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

fn gpu() -> Option<Arc<Gpu>> {
    match Gpu::open(Backend::Auto) {
        Ok(Some(g)) => Some(Arc::new(g)),
        other => {
            let why = match other {
                Err(e) => e.to_string(),
                _ => "no adapter".into(),
            };
            assert!(
                std::env::var_os("ICEMELT_REQUIRE_GPU").is_none(),
                "ICEMELT_REQUIRE_GPU is set but no GPU adapter opened: {why}"
            );
            eprintln!("SKIPPED: no GPU adapter ({why}); install mesa-vulkan-drivers for lavapipe");
            None
        }
    }
}

/// A 16-cell ice cube at -5 C in warm air, melting.
const SCENE: &str = r#"(
    frames: 20, frame_time: 0.0333333, substeps: 2, thermal_speedup: 3000.0,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.01, 0.0), temperature: 268.15)],
    planes: [(height: 0.0)],
    air: (temperature: 303.15, coefficient: 25.0),
    effects: ["air", "conduction", "melting"],
    stages: [(type: "Voxelize", params: (cell: Cells(16))), (type: "AirHeat"), (type: "Conduction"),
             (type: "PhaseTransition"), (type: "Diagnostics")],
)"#;

fn run(gpu: Option<Arc<Gpu>>) -> (Vec<f32>, Vec<f64>, Vec<f64>) {
    let reg = icemelt_stages::registry();
    let loaded = load_text(SCENE, "gpu.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.set_gpu(gpu);
    s.init().unwrap();
    let (mut absorbed, mut drift) = (vec![], vec![]);
    for _ in 0..20 {
        let r = s.step().unwrap();
        absorbed.push(r.get("energy_absorbed_J").unwrap());
        drift.push(r.get("mass_drift_rel").unwrap());
    }
    let t = s.store.read::<f32>("temperature").unwrap().to_vec();
    (t, absorbed, drift)
}

#[test]
fn air_heat_on_the_gpu_matches_the_cpu_and_conserves_mass() {
    let Some(g) = gpu() else { return };
    let adapter = g.adapter.clone();
    let (t_cpu, e_cpu, _) = run(None);
    let (t_gpu, e_gpu, drift) = run(Some(g));
    assert_eq!(t_cpu.len(), t_gpu.len());
    // f32 on the GPU against f64 on the CPU: temperatures within 1 mK, heat within 1e-4.
    let worst = t_cpu
        .iter()
        .zip(&t_gpu)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-3,
        "{adapter}: temperatures differ by up to {worst} K"
    );
    for (a, b) in e_cpu.iter().zip(&e_gpu) {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "{adapter}: heat {a} J (CPU) vs {b} J (GPU)"
        );
    }
    assert!(e_gpu.last().unwrap() > &100.0, "the cube should take heat");
    for d in drift {
        assert!(d.abs() < 1e-6, "{adapter}: mass drift {d}");
    }
}
