//! Photon tracing (Eq. 1): the energy budget closes every step, only external particles are
//! hit, and the result does not depend on the thread count.

use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

const SCENE: &str = r#"(
    frames: 3, frame_time: 1.0, substeps: 2,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [(shape: Box(size: (0.016, 0.016, 0.016)), center: (0.0, 0.008, 0.0), temperature: 263.15)],
    sources: [
        (shape: Panel(center: (0.0, 0.035, 0.0), normal: (0.0, -1.0, 0.0), size: (0.03, 0.03)), temperature: 800.0, emissivity: 0.9),
        (shape: Point(position: (0.018, 0.01, 0.0), power: 5.0)),
    ],
    effects: ["radiation"],
    stages: [(type: "Voxelize", params: (cell: Cells(20))), (type: "PanelRadiation", params: (photons: 30000)),
             (type: "PointRadiation", params: (photons: 10000)), (type: "Diagnostics")],
)"#;

fn run(threads: usize) -> (Simulation, Vec<f64>) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let reg = icemelt_stages::registry();
        let loaded = load_text(SCENE, "rad.ron", ".".into(), &[], &reg).unwrap();
        let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
        s.init().unwrap();
        let mut emitted_per_frame = vec![];
        for _ in 0..3 {
            s.step().unwrap();
            emitted_per_frame.push(s.ledger.get("radiation_emitted_J"));
        }
        (s, emitted_per_frame)
    })
}

#[test]
fn absorbed_plus_escaped_is_what_the_sources_emit() {
    let (s, emitted) = run(2);
    // Panel: eps sigma T^4 A dt; point: P dt; 2 substeps of 0.5 s per frame.
    let panel = 0.9 * 5.67e-8 * 800f64.powi(4) * (0.03f64 * 0.03f32 as f64) * 1.0;
    let expect = panel + 5.0 * 1.0;
    for (f, e) in emitted.iter().enumerate() {
        let want = expect * (f + 1) as f64;
        assert!(
            ((e - want) / want).abs() < 1e-5,
            "frame {f}: emitted {e} J, expected {want} J"
        );
    }
    let absorbed = s.ledger.get("energy_absorbed_J");
    let escaped = s.ledger.get("radiation_escaped_J");
    let total = s.ledger.get("radiation_emitted_J");
    assert!(
        absorbed > 0.1 * total && escaped > 0.0,
        "absorbed {absorbed}, escaped {escaped}"
    );
    assert!(
        ((absorbed + escaped) - total).abs() <= 1e-12 * total,
        "{absorbed} + {escaped} != {total}"
    );
    // Only external particles warmed: interior particles are still at their initial temperature.
    let t = s.store.read::<f32>("temperature").unwrap();
    let open = s.store.read::<u32>("open_faces").unwrap();
    for p in 0..t.len() {
        if open[p] == 0 {
            assert_eq!(t[p], 263.15, "interior particle {p} was hit");
        }
    }
    assert!((0..t.len()).any(|p| open[p] > 0 && t[p] > 263.2));
}

#[test]
fn same_seed_same_result_on_any_thread_count() {
    let (a, _) = run(1);
    let (b, _) = run(2);
    assert_eq!(
        &*a.store.read::<f32>("temperature").unwrap(),
        &*b.store.read::<f32>("temperature").unwrap()
    );
    assert_eq!(
        a.ledger.get("radiation_escaped_J"),
        b.ledger.get("radiation_escaped_J")
    );
}
