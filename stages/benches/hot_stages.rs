//! Criterion benchmarks of the hot stages, each on a small scene whose graph is that stage
//! (after `Voxelize`, which runs once at init) or that stage and what feeds it. One sample is
//! one frame from the same warm state (the scene is rebuilt and warmed outside the timing).
//! `cargo bench -p icemelt-stages --bench hot_stages`; the per-column table of the paper's
//! scenes is `icemelt bench`.

use criterion::{criterion_group, criterion_main, BatchSize, Criterion};
use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;

/// A scene of `stages` over a 2 cm `shape` at 1 mm cells (8,000 voxels for the cube, 4,224
/// for the sphere).
fn scene(shape: &str, temperature: f32, air: (f32, f32), effects: &str, stages: &str) -> String {
    format!(
        r#"(
        frames: 1000, frame_time: 0.0333333, substeps: 2, thermal_speedup: 600.0,
        domain: (min: (-0.03, 0.0, -0.03), max: (0.03, 0.06, 0.03)),
        objects: [(shape: {shape}, center: (0.0, 0.0105, 0.0), temperature: {temperature})],
        planes: [(height: 0.0)],
        sources: [(shape: Panel(center: (0.0, 0.05, 0.0), normal: (0.0, -1.0, 0.0), size: (0.04, 0.04)), temperature: 600.0)],
        air: (temperature: {}, coefficient: {}),
        effects: [{effects}],
        outputs: [], output_every: 1,
        stages: [(type: "Voxelize", params: (cell: Size(0.001))), {stages}],
    )"#,
        air.0, air.1
    )
}

const CUBE: &str = "Box(size: (0.02, 0.02, 0.02))";
const SPHERE: &str = "Sphere(radius: 0.01)";

/// The scene built, initialised and stepped `warm` frames.
fn warmed(text: &str, warm: u32) -> Simulation {
    let reg = icemelt_stages::registry();
    let loaded = load_text(text, "bench.ron", ".".into(), &[], &reg).expect("bench scene");
    let mut s = Simulation::new(loaded, &reg, "models".into()).expect("bench scene");
    s.init().expect("init");
    for _ in 0..warm {
        s.step().expect("warm-up frame");
    }
    s
}

fn bench(c: &mut Criterion, name: &str, text: String, warm: u32) {
    c.bench_function(name, |b| {
        b.iter_batched(
            || warmed(&text, warm),
            |mut s| {
                s.step().expect("frame");
                s
            },
            BatchSize::PerIteration,
        )
    });
}

fn hot_stages(c: &mut Criterion) {
    // Heat transfer: Newton exchange on the exposed faces (staircase normals), explicit
    // conduction substeps over the whole lattice.
    bench(
        c,
        "air_heat/sphere_4224",
        scene(
            SPHERE,
            263.15,
            (293.15, 10.0),
            r#""air""#,
            r#"(type: "AirHeat")"#,
        ),
        1,
    );
    bench(
        c,
        "conduction/cube_8000",
        scene(
            CUBE,
            253.15,
            (293.15, 10.0),
            r#""air", "conduction""#,
            r#"(type: "AirHeat"), (type: "Conduction")"#,
        ),
        1,
    );
    // Photon tracing from the panel (20,000 photons per step).
    bench(
        c,
        "photons/cube_8000",
        scene(
            CUBE,
            253.15,
            (293.15, 0.0),
            r#""radiation""#,
            r#"(type: "PanelRadiation")"#,
        ),
        1,
    );
    // Latent heat into virtual water, settling, and the water's flow over the surface, on a
    // cube melting in hot air (its surface voxels half melted after the warm-up).
    let melting = |stages: &str| {
        scene(
            CUBE,
            273.15,
            (373.15, 20.0),
            r#""air", "melting", "settling", "surface_water""#,
            stages,
        )
    };
    bench(
        c,
        "phase_transition/cube_8000",
        melting(r#"(type: "AirHeat"), (type: "PhaseTransition"), (type: "IceSettling")"#),
        8,
    );
    bench(
        c,
        "virtual_water_transfer/cube_8000",
        melting(r#"(type: "AirHeat"), (type: "PhaseTransition"), (type: "VirtualWaterTransfer")"#),
        8,
    );
    // The surface: Eq. 4's field and marching cubes, every frame.
    bench(
        c,
        "surface/sphere_4224",
        scene(
            SPHERE,
            263.15,
            (293.15, 0.0),
            r#""surface""#,
            r#"(type: "DensityField"), (type: "MarchingCubes")"#,
        )
        .replace("outputs: []", r#"outputs: ["surface_stats"]"#),
        0,
    );
    // Motion of particles: 8,000 water particles ([IUDN10] conversion of the whole cube in
    // the first frames), falling onto the floor: SPH and the water-water pull.
    bench(
        c,
        "sph/water_8000",
        scene(
            CUBE,
            273.15,
            (373.15, 1.0e6),
            r#""air", "melting", "drops""#,
            r#"(type: "AirHeat"), (type: "DirectConversion", params: (particles_per_voxel: 1)), (type: "IceWaterAttraction"), (type: "SphFluid")"#,
        ),
        8,
    );
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(10).warm_up_time(std::time::Duration::from_secs(1));
    targets = hot_stages
}
criterion_main!(benches);
