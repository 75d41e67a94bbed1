//! An ice cube at the melting point in warm air (docs/method.md, Cases with known answers): the ice volume falls at
//! `dV/dt = -h A (T_air - T_m) / (rho_ice L)`, A the exposed area; with every face exposed the
//! edge shrinks at twice `v = h dT / (rho_ice L)`, so `V(t) = (L0 - 2 v t)^3`.

use icemelt_framework::scene::load_text;
use icemelt_framework::Simulation;
use icemelt_stages::setup::exposure::staircase_factor;

const H: f64 = 10.0;
const DT_AIR: f64 = 20.0;
const RHO: f64 = 917.0;
const L: f64 = 333.5e3;

fn scene(area: &str) -> String {
    format!(
        r#"(
        frames: 1, frame_time: 200.0, substeps: 1,
        domain: (min: (-0.02, -0.02, -0.02), max: (0.02, 0.02, 0.02)),
        objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.0, 0.0), temperature: 273.15)],
        air: (temperature: 293.15, coefficient: 10.0),
        effects: ["air", "melting"],
        stages: [(type: "Voxelize", params: (cell: Cells(32))), (type: "AirHeat", params: (area: {area})),
                 (type: "PhaseTransition"), (type: "Diagnostics")],
    )"#
    )
}

fn sim(area: &str) -> Simulation {
    let reg = icemelt_stages::registry();
    let loaded = load_text(&scene(area), "melt.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    s
}

/// Exposed area the air stage sees, m^2.
fn exposed_area(s: &Simulation, normal: bool) -> f64 {
    let lat = s.store.lattice().unwrap();
    let faces = s.store.read::<u32>("air_faces").unwrap();
    let face = (lat.spacing as f64).powi(2);
    (0..s.store.len())
        .map(|p| {
            let f = if normal && faces[p] > 0 {
                staircase_factor(lat, s.store.cell_of(p).unwrap())
            } else {
                1.0
            };
            faces[p] as f64 * face * f
        })
        .sum()
}

/// Frame by frame, the volume lost so far matches h A dT / (rho L) for the area exposed at its start.
#[test]
fn volume_loss_follows_the_exposed_area() {
    for (area, normal) in [("Faces", false), ("Normal", true)] {
        let mut s = sim(area);
        // Cumulative: heat beyond a vanishing particle's latent heat is passed to its
        // neighbours and melts them in the next step, so single frames lag a little.
        let v0 = 0.02f64.powi(3);
        let mut expect = 0.0;
        for frame in 0..40 {
            let a = exposed_area(&s, normal);
            let vol = s.step().unwrap().get("ice_volume_m3").unwrap();
            expect += H * a * DT_AIR / (RHO * L) * 200.0;
            let lost = v0 - vol;
            assert!(
                ((lost - expect) / expect).abs() < 0.05,
                "{area}, frame {frame}: lost {lost} m^3, expected {expect}"
            );
        }
    }
}

/// With the staircase correction the cube follows the smooth-cube curve within 5% until half
/// of it has melted (the face count alone over-counts the area of the rounding edges: -11%).
#[test]
fn the_cube_follows_the_analytic_curve() {
    let mut s = sim("Normal");
    let v = H * DT_AIR / (RHO * L);
    let (l0, mut t, mut worst) = (0.02f64, 0.0, 0.0f64);
    loop {
        let vol = s.step().unwrap().get("ice_volume_m3").unwrap();
        t += 200.0;
        let analytic = (l0 - 2.0 * v * t).powi(3);
        worst = worst.max(((vol - analytic) / analytic).abs());
        if vol < 0.5 * l0.powi(3) {
            break;
        }
    }
    assert!(
        worst < 0.05,
        "ice volume off the analytic curve by {:.1}%",
        worst * 100.0
    );
}

/// The staircase factor's normal comes from an isotropic 5x5x5 weight, so the area it gives a
/// voxelised sphere converges to the sphere's (measured: +0.3% at 10 voxels across the radius;
/// the face count alone gives +51%).
#[test]
fn the_normal_area_of_a_voxelised_sphere_is_the_spheres() {
    let text = r#"(
        frames: 1, frame_time: 1.0, substeps: 1,
        domain: (min: (-0.012, -0.012, -0.012), max: (0.012, 0.012, 0.012)),
        objects: [(shape: Sphere(radius: 0.01), center: (0.0, 0.0, 0.0), temperature: 273.15)],
        air: (temperature: 293.15, coefficient: 10.0),
        effects: ["air"],
        stages: [(type: "Voxelize", params: (cell: Size(0.001))), (type: "AirHeat")],
    )"#;
    let reg = icemelt_stages::registry();
    let loaded = load_text(text, "sphere.ron", ".".into(), &[], &reg).unwrap();
    let mut s = Simulation::new(loaded, &reg, "models".into()).unwrap();
    s.init().unwrap();
    let sphere = 4.0 * std::f64::consts::PI * 0.01f64.powi(2);
    let (normal, faces) = (
        exposed_area(&s, true) / sphere,
        exposed_area(&s, false) / sphere,
    );
    assert!((normal - 1.0).abs() < 0.01, "normal area / sphere {normal}");
    assert!(faces > 1.4, "face area / sphere {faces}");
}

/// The incremental normals AirHeat keeps give exactly the direct factor after cells empty.
#[test]
fn staircase_normals_kept_up_to_date_equal_the_direct_factor() {
    use icemelt_framework::glam::{IVec3, Vec3};
    use icemelt_framework::{Lattice, Store, Value};
    use icemelt_stages::setup::exposure::StaircaseNormals;
    use icemelt_stages::support::fields::PHASE;
    let lattice_of = |keep: &dyn Fn(IVec3) -> bool| {
        let mut s = Store::new();
        s.register(PHASE.spec()).unwrap();
        s.set_lattice(Lattice::new([12, 12, 12], Vec3::ZERO, 0.01));
        for k in 0..12 {
            for j in 0..12 {
                for i in 0..12 {
                    let c = IVec3::new(i, j, k);
                    if (c - IVec3::splat(6)).as_vec3().length() < 5.0 && keep(c) {
                        s.push(&[("phase", Value::U32(0))], Some(c)).unwrap();
                    }
                }
            }
        }
        s
    };
    let full = lattice_of(&|_| true);
    // A pseudo-random third of the cells gone, and a whole slice.
    let part = lattice_of(&|c| (c.x * 7 + c.y * 13 + c.z * 29) % 3 != 0 && c.y != 4);
    // Half the cells' sums formed on the full lattice and kept up to date through the change,
    // the other half formed only after it.
    let all: Vec<u32> = (0..12 * 12 * 12).collect();
    let mut n = StaircaseNormals::default();
    n.update(full.lattice().unwrap());
    n.prepare(full.lattice().unwrap(), &all[..all.len() / 2]);
    n.update(part.lattice().unwrap());
    n.prepare(part.lattice().unwrap(), &all);
    let lat = part.lattice().unwrap();
    for k in 0..12 {
        for j in 0..12 {
            for i in 0..12 {
                let c = IVec3::new(i, j, k);
                assert_eq!(n.factor(c), staircase_factor(lat, c), "{c}");
            }
        }
    }
}
