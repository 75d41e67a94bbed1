//! Ice settling: pieces that rest on nothing drop onto the floor or onto other ice; pieces on
//! the floor or frozen to a ceiling stay; the lattice, positions and exposure stay consistent.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;
use icemelt_stages::setup::exposure::classify;

/// Objects in a 4 cm box on 2.5 mm cells: a slab on the floor, a cube hovering over it, a cube
/// hovering beside it, and a cube frozen to the ceiling.
const SCENE: &str = r#"(
    frames: 2, frame_time: 0.0333333, substeps: 1,
    domain: (min: (-0.02, 0.0, -0.02), max: (0.02, 0.04, 0.02)),
    objects: [
        (name: "slab", shape: Box(size: (0.01, 0.005, 0.01)), center: (0.0, 0.0025, 0.0), temperature: 263.15),
        (name: "over", shape: Box(size: (0.005, 0.005, 0.005)), center: (0.0, 0.0225, 0.0), temperature: 263.15),
        (name: "beside", shape: Box(size: (0.005, 0.005, 0.005)), center: (0.0125, 0.0225, 0.0125), temperature: 263.15),
        (name: "hanging", shape: Box(size: (0.005, 0.005, 0.005)), center: (-0.0125, 0.03745, -0.0125), temperature: 263.15),
    ],
    planes: [(name: "floor", height: 0.0), (name: "ceiling", height: 0.04, facing: Down)],
    effects: ["settling"],
    stages: [(type: "Voxelize", params: (cell: Size(0.0025))), (type: "IceSettling"), (type: "Diagnostics")],
)"#;

fn heights(s: &Simulation) -> Vec<(f32, f32)> {
    let pos = s.store.read::<Vec3>("position").unwrap();
    let obj = s.store.read::<u32>("object").unwrap();
    (0..4)
        .map(|k| {
            let ys = (0..pos.len()).filter(|&p| obj[p] == k).map(|p| pos[p].y);
            ys.fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), y| {
                (a.min(y), b.max(y))
            })
        })
        .collect()
}

#[test]
fn unsupported_pieces_drop_and_everything_stays_consistent() {
    let reg = icemelt_stages::registry();
    let loaded = load_text(SCENE, "settling.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    let before = heights(&s);
    let n = s.store.len();
    let m0: f64 = s
        .store
        .read::<f32>("mass")
        .unwrap()
        .iter()
        .map(|&m| m as f64)
        .sum();
    s.step().unwrap();
    let after = heights(&s);
    let h = 0.0025;
    let near = |a: f32, b: f32| (a - b).abs() < 1e-5;
    // The slab and the hanging cube stay; the cube over the slab lands on it (its lowest
    // centre one cell above the slab's top); the one beside it lands on the floor.
    assert_eq!(after[0], before[0]);
    assert_eq!(after[3], before[3]);
    assert!(near(after[1].0, before[0].1 + h), "{:?}", after[1]);
    assert!(near(after[2].0, 0.5 * h), "{:?}", after[2]);
    assert!(near(after[1].1 - after[1].0, before[1].1 - before[1].0));
    // Nothing is lost; positions are the cell centres; exposure matches a fresh classification.
    assert_eq!(s.store.len(), n);
    assert!(s.store.lattice_consistent());
    let m1: f64 = s
        .store
        .read::<f32>("mass")
        .unwrap()
        .iter()
        .map(|&m| m as f64)
        .sum();
    assert_eq!(m0, m1);
    let lat = s.store.lattice().unwrap();
    let pos = s.store.read::<Vec3>("position").unwrap();
    let open = s.store.read::<u32>("open_faces").unwrap();
    let air = s.store.read::<u32>("air_faces").unwrap();
    for p in 0..n {
        let c = s.store.cell_of(p).unwrap();
        assert!(pos[p].distance(lat.centre(c)) < 1e-6, "particle {p}");
        let fresh = classify(lat, c, &s.scene.planes, |_| false);
        assert_eq!((open[p], air[p]), fresh, "particle {p} at {c}");
    }
    // The cube over the slab covers 4 of the slab's top faces; the landed cubes touch floor or ice.
    let obj = s.store.read::<u32>("object").unwrap();
    let air_of = |k: u32| (0..n).filter(|&p| obj[p] == k).map(|p| air[p]).sum::<u32>();
    assert_eq!(air_of(0), 16 + 4 * 2 * 4 - 4);
    assert_eq!(air_of(1), 24 - 4);
    assert_eq!(air_of(2), 24 - 4);
    assert_eq!(air_of(3), 24 - 4);
    // A second step finds nothing to do and skips.
    drop((pos, open, air, obj));
    s.step().unwrap();
    assert_eq!(heights(&s), after);
}
