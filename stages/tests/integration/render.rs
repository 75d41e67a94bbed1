//! The ray tracer's geometry: BVH against brute force, metaball roots against fine marching,
//! and the silhouette of analytic spheres (no golden images).

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::mesh::TriangleMesh;
use icemelt_framework::scene::{Camera, Domain, Facing, Plane, View};
use icemelt_stages::render::bvh::{hit_triangle, Aabb, Bvh};
use icemelt_stages::render::metaballs::{support_radius, Metaballs};
use icemelt_stages::render::ray_tracer::{Projection, Surface, Tracer};
use icemelt_stages::surface::marching_cubes::polygonise;
use icemelt_stages::surface::sparse_grid::SparseGrid;
use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64;

fn unit(rng: &mut Pcg64) -> Vec3 {
    loop {
        let v = Vec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if let Some(n) = v.try_normalize() {
            return n;
        }
    }
}

#[test]
fn the_bvh_finds_the_same_nearest_triangle_as_brute_force() {
    let mut rng = Pcg64::seed_from_u64(11);
    for scene in 0..20 {
        let n = rng.random_range(1..400);
        let tris: Vec<[Vec3; 3]> = (0..n)
            .map(|_| {
                let c = Vec3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                let s = rng.random_range(0.01..0.3);
                [
                    c + unit(&mut rng) * s,
                    c + unit(&mut rng) * s,
                    c + unit(&mut rng) * s,
                ]
            })
            .collect();
        let boxes: Vec<Aabb> = tris
            .iter()
            .map(|t| Aabb {
                min: t[0].min(t[1]).min(t[2]),
                max: t[0].max(t[1]).max(t[2]),
            })
            .collect();
        let bvh = Bvh::build(&boxes);
        for _ in 0..200 {
            let o = unit(&mut rng) * 2.0;
            let d = (unit(&mut rng) * 0.5 - o).normalize();
            let brute = tris
                .iter()
                .enumerate()
                .filter_map(|(i, t)| {
                    hit_triangle(o, d, t[0], t[1], t[2], 0.0, 10.0).map(|h| (h, i))
                })
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let mut found: Option<(f32, usize)> = None;
            bvh.traverse(o, d, 0.0, 10.0, |i, tm| {
                let t = &tris[i as usize];
                let h = hit_triangle(o, d, t[0], t[1], t[2], 0.0, tm)?;
                found = Some((h, i as usize));
                Some(h)
            });
            assert_eq!(found.map(|f| f.1), brute.map(|b| b.1), "scene {scene}");
            // The shadow rays' any-hit query: the first triangle found ends the traversal
            // (a `t_max` below `t0` fails every box left on the stack).
            let mut any = false;
            bvh.traverse(o, d, 1e-6, 10.0, |i, tm| {
                let t = &tris[i as usize];
                hit_triangle(o, d, t[0], t[1], t[2], 1e-6, tm)?;
                any = true;
                Some(0.5e-6)
            });
            let blocked = tris
                .iter()
                .any(|t| hit_triangle(o, d, t[0], t[1], t[2], 1e-6, 10.0).is_some());
            assert_eq!(any, blocked, "scene {scene}: any-hit");
        }
    }
}

#[test]
fn metaball_roots_match_fine_marching_along_random_rays() {
    let mut rng = Pcg64::seed_from_u64(5);
    let t = 0.5;
    let centres: Vec<Vec3> = (0..60)
        .map(|_| unit(&mut rng) * rng.random_range(0.0f32..0.5))
        .collect();
    let radii: Vec<f32> = (0..60)
        .map(|_| support_radius(rng.random_range(0.01..0.08), t))
        .collect();
    let balls = Metaballs::new(centres, radii, t);
    let mut hits = 0;
    for _ in 0..200 {
        let o = unit(&mut rng) * 1.5;
        let d = (unit(&mut rng) * 0.4 - o).normalize();
        // March in steps of 50 um: fine against the smallest ball (radius 1 cm).
        let step = 5e-5f32;
        let mut marched = None;
        let inside0 = balls.field(o) > t;
        let mut s = step;
        while s < 3.0 {
            if (balls.field(o + d * s) > t) != inside0 {
                marched = Some(s);
                break;
            }
            s += step;
        }
        let root = balls.first_hit(o, d, 0.0, 3.0).map(|h| h.0);
        match (marched, root) {
            (Some(m), Some(r)) => {
                hits += 1;
                assert!((m - r).abs() <= 2.0 * step, "marched {m}, root {r}");
            }
            (None, None) => {}
            other => panic!("marching and root disagree: {other:?}"),
        }
    }
    assert!(hits > 20, "too few rays hit the balls: {hits}");
}

/// A camera on the z axis looking at the origin; the image-plane radius of a sphere of radius
/// `r` at the origin is `tan(asin(r / D)) / tan(fov / 2) * h / 2` pixels.
fn axis_view(distance: f32, size: u32) -> View {
    View {
        camera: Some(Camera {
            position: Vec3::new(0.0, 0.0, distance),
            look_at: Vec3::ZERO,
            fov_deg: 30.0,
        }),
        lights: vec![],
        size: Some((size, size)),
    }
}

fn silhouette(tracer: &Tracer<'_>, view: &View, what: Surface) -> f64 {
    let p = Projection::new(view, &Domain::default());
    let mut n = 0u64;
    for y in 0..p.height {
        for x in 0..p.width {
            let (o, d) = p.ray(x as f32 + 0.5, y as f32 + 0.5);
            if tracer
                .intersect(o, d, f32::INFINITY)
                .is_some_and(|h| h.what == what)
            {
                n += 1;
            }
        }
    }
    n as f64
}

fn expected_area(r: f32, distance: f32, size: u32) -> f64 {
    let rho = ((r / distance).asin().tan() / 15f32.to_radians().tan()) as f64 * size as f64 / 2.0;
    std::f64::consts::PI * rho * rho
}

#[test]
fn a_metaball_sphere_has_the_expected_silhouette_area() {
    let (r, dist, size) = (0.1f32, 0.6f32, 400);
    let empty = TriangleMesh::default();
    let tracer = Tracer::new(
        &empty,
        (vec![Vec3::ZERO], vec![support_radius(r, 0.5)], 0.5),
        &[],
        vec![],
        true,
        0,
        0.0,
    );
    let area = silhouette(&tracer, &axis_view(dist, size), Surface::Water);
    let want = expected_area(r, dist, size);
    assert!((area / want - 1.0).abs() < 0.01, "{area} px vs {want}");
}

/// A sphere of radius `r` at the origin by marching cubes on an `n`^3 grid over 2.4 r.
fn meshed_sphere(r: f32, n: i32) -> TriangleMesh {
    let s = 2.4 * r / n as f32;
    let origin = Vec3::splat(-1.2 * r);
    let mut values = vec![];
    let mut cubes = vec![];
    for k in 0..=n {
        for j in 0..=n {
            for i in 0..=n {
                let g = IVec3::new(i, j, k);
                values.push((g, r - (origin + g.as_vec3() * s).length()));
                if i < n && j < n && k < n {
                    cubes.push(g);
                }
            }
        }
    }
    polygonise(&SparseGrid::from_samples(origin, s, 0.0, cubes, &values))
}

#[test]
fn a_meshed_sphere_has_the_expected_silhouette_area() {
    // The sphere's surface by marching cubes at 1/40 of its radius.
    let (r, dist, size) = (0.1f32, 0.6f32, 400);
    let mesh = meshed_sphere(r, 100);
    let tracer = Tracer::new(&mesh, (vec![], vec![], 0.5), &[], vec![], true, 0, 0.0);
    let area = silhouette(&tracer, &axis_view(dist, size), Surface::Ice);
    let want = expected_area(r, dist, size);
    assert!((area / want - 1.0).abs() < 0.01, "{area} px vs {want}");
}

#[test]
fn adaptive_depth_control_changes_a_frame_by_well_under_one_level() {
    // An ice sphere over a floor, lit, traced to depth 6 with and without pruning.
    let mesh = meshed_sphere(0.1, 40);
    let floor = [Plane {
        name: "floor".into(),
        height: -0.1,
        facing: Facing::Up,
        rect: None,
        temperature: None,
        contact_coefficient: 50.0,
        schedule: vec![],
    }];
    let view = View {
        camera: Some(Camera {
            position: Vec3::new(0.0, 0.2, 0.6),
            look_at: Vec3::ZERO,
            fov_deg: 40.0,
        }),
        lights: vec![],
        size: Some((96, 96)),
    };
    let frame = |min_weight: f32| {
        let lights = vec![(Vec3::new(0.4, 0.8, 0.5), 1.0)];
        let tracer = Tracer::new(
            &mesh,
            (vec![], vec![], 0.5),
            &floor,
            lights,
            false,
            6,
            min_weight,
        );
        tracer.render(&Projection::new(&view, &Domain::default()), 1)
    };
    let full = frame(0.0);
    let diff = |other: &[u8]| {
        let d: Vec<f64> = full
            .iter()
            .zip(other)
            .map(|(&a, &b)| (a as f64 - b as f64).abs())
            .collect();
        (
            d.iter().sum::<f64>() / d.len() as f64,
            d.iter().cloned().fold(0.0, f64::max),
        )
    };
    let (mean, max) = diff(&frame(0.01));
    assert!(
        mean < 0.05 && max <= 4.0,
        "1% pruning: mean {mean}, max {max} levels"
    );
    // Pruning half the pixel away is visible: the knob does prune.
    let (coarse, _) = diff(&frame(0.5));
    assert!(
        coarse > 4.0 * mean.max(0.05),
        "50% pruning: mean {coarse} levels against {mean}"
    );
}

#[test]
fn a_particle_surface_of_the_water_is_traced_as_water_with_its_silhouette() {
    use icemelt_stages::surface::particle_surface::Reconstruction;
    // A ball of 5 mm particles within 10 cm of the origin, reconstructed as the
    // ParticleSurface stage does and handed to the tracer as the water's mesh.
    let s = 0.005f32;
    let k = (0.1 / s) as i32;
    let mut x = vec![];
    for i in -k..=k {
        for j in -k..=k {
            for l in -k..=k {
                let p = Vec3::new(i as f32, j as f32, l as f32) * s;
                if p.length() <= 0.1 {
                    x.push(p);
                }
            }
        }
    }
    let m = vec![1000.0 * s * s * s; x.len()];
    let r = Reconstruction {
        radius: 0.5 * s,
        smoothing_length: 2.0,
        cube_size: 0.5,
        threshold: 0.6,
    };
    let water = r.mesh(&x, &m).unwrap();
    // The sphere of the particles' volume.
    let radius = (3.0 * x.len() as f64 * (s as f64).powi(3) / (4.0 * std::f64::consts::PI)).cbrt();
    let empty = TriangleMesh::default();
    let tracer = Tracer::new(&empty, (vec![], vec![], 0.5), &[], vec![], true, 0, 0.0)
        .with_water_mesh(&water);
    let (dist, size) = (0.6f32, 200);
    let area = silhouette(&tracer, &axis_view(dist, size), Surface::Water);
    let want = expected_area(radius as f32, dist, size);
    assert!((area / want - 1.0).abs() < 0.03, "{area} px vs {want}");
    assert_eq!(
        silhouette(&tracer, &axis_view(dist, size), Surface::Ice),
        0.0
    );
    // A ray through the centre enters at the surface and leaves on the far side.
    let h = tracer
        .intersect(Vec3::new(0.0, 0.0, 1.0), -Vec3::Z, f32::INFINITY)
        .unwrap();
    assert_eq!(h.what, Surface::Water);
    assert!(
        (h.t as f64 - (1.0 - radius)).abs() < s as f64,
        "entered at {} m",
        h.t
    );
    assert!(h.normal.z > 0.99, "outward normal {}", h.normal);
}
