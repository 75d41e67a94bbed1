//! The surface: the density field of Eq. 4 and marching cubes (docs/method.md, Surface).

use std::collections::HashMap;

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::mesh::TriangleMesh;
use icemelt_framework::{Lattice, Store, Value};
use icemelt_stages::support::fields::*;
use icemelt_stages::surface::density_field::{DensityField, VolumeFunction};
use icemelt_stages::surface::marching_cubes::polygonise;
use icemelt_stages::surface::sparse_grid::SparseGrid;
use proptest::prelude::*;

/// Every directed edge once and its reverse once: a closed, consistently wound 2-manifold.
fn assert_closed_and_oriented(mesh: &TriangleMesh) {
    let mut directed: HashMap<(u32, u32), u32> = HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            *directed.entry((t[k], t[(k + 1) % 3])).or_default() += 1;
        }
    }
    for (&(a, b), &n) in &directed {
        assert_eq!(n, 1, "edge {a}->{b} used {n} times");
        assert_eq!(directed.get(&(b, a)), Some(&1), "edge {a}->{b} has no twin");
    }
}

/// A grid over all cubes of `[0, n)^3` with values from `f` at the grid points.
fn full_grid(n: i32, spacing: f32, iso: f32, f: impl Fn(IVec3) -> f32) -> SparseGrid {
    let mut cubes = vec![];
    let mut values = vec![];
    for k in 0..=n {
        for j in 0..=n {
            for i in 0..=n {
                let g = IVec3::new(i, j, k);
                values.push((g, f(g)));
                if i < n && j < n && k < n {
                    cubes.push(g);
                }
            }
        }
    }
    SparseGrid::from_samples(Vec3::ZERO, spacing, iso, cubes, &values)
}

#[test]
fn marching_cubes_on_a_sphere_field_is_closed_and_keeps_the_volume() {
    let (n, r) = (24, 0.4f32);
    let s = 1.0 / n as f32;
    let grid = full_grid(n, s, 0.0, |g| {
        r - (g.as_vec3() * s - Vec3::splat(0.5)).length()
    });
    let mesh = polygonise(&grid);
    assert_closed_and_oriented(&mesh);
    let v = mesh.signed_volume();
    let exact = 4.0 / 3.0 * std::f64::consts::PI * (r as f64).powi(3);
    assert!(
        (v / exact - 1.0).abs() < 0.02,
        "volume {v} vs {exact} ({:+.2}%)",
        100.0 * (v / exact - 1.0)
    );
    // Normals point outward, along the radius.
    for (p, nrm) in mesh.positions.iter().zip(&mesh.normals) {
        let radial = (*p - Vec3::splat(0.5)).normalize();
        assert!(nrm.dot(radial) > 0.95, "normal {nrm} at {p}");
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    /// Random values inside a 5^3 grid (outside on its boundary): whatever the pattern,
    /// ambiguous faces included, the mesh is closed and wound outward.
    #[test]
    fn any_field_gives_a_closed_outward_mesh(vals in proptest::collection::vec(-1.0f32..1.0, 216)) {
        let grid = full_grid(5, 1.0, 0.0, |g| {
            if g.min_element() == 0 || g.max_element() == 5 {
                -1.0
            } else {
                let v = vals[(g.x + 6 * (g.y + 6 * g.z)) as usize];
                if v == 0.0 { 0.5 } else { v }
            }
        });
        let mesh = polygonise(&grid);
        assert_closed_and_oriented(&mesh);
        let inside = grid.samples().any(|(_, v)| v > 0.0);
        prop_assert_eq!(mesh.triangles.is_empty(), !inside);
        if inside {
            prop_assert!(mesh.signed_volume() > 0.0);
        }
    }
}

const SPACING: f32 = 0.01;

/// A store with the fields the density field reads and an n^3 lattice of 1 cm cells.
fn store_of(n: u32) -> Store {
    let mut s = Store::new();
    for f in [
        PHASE.spec(),
        POSITION.spec(),
        ICE_VOLUME.spec(),
        VIRTUAL_WATER.spec(),
        OPEN_FACES.spec(),
    ] {
        s.register(f).unwrap();
    }
    s.set_lattice(Lattice::new([n, n, n], Vec3::ZERO, SPACING));
    s
}

fn store() -> Store {
    store_of(9)
}

fn add_ice(s: &mut Store, c: IVec3, x_ratio: f32, open: u32) {
    let lat = s.lattice().unwrap();
    let (centre, v0) = (lat.centre(c), lat.cell_volume());
    s.push(
        &[
            ("phase", Value::U32(ICE)),
            ("position", Value::Vec3(centre)),
            ("ice_volume", Value::F32(v0.min(x_ratio * v0))),
            ("virtual_water", Value::F32((x_ratio - 1.0).max(0.0) * v0)),
            ("open_faces", Value::U32(open)),
        ],
        Some(c),
    )
    .unwrap();
}

fn surface(s: &Store, field: &DensityField) -> TriangleMesh {
    let grid = field.sample(
        s.lattice().unwrap(),
        &s.read::<u32>("phase").unwrap(),
        &s.read::<Vec3>("position").unwrap(),
        &s.read::<f32>("ice_volume").unwrap(),
        &s.read::<f32>("virtual_water").unwrap(),
        &s.read::<u32>("open_faces").unwrap(),
    );
    polygonise(&grid)
}

#[test]
fn a_lone_particles_surface_encloses_a_volume_proportional_to_x_with_the_exact_f() {
    let field = DensityField {
        radius: 2.0,
        refine: 10.0,
        ..DensityField::default()
    };
    let vol = |x: f32| {
        let mut s = store();
        add_ice(&mut s, IVec3::splat(4), x, 6);
        let m = surface(&s, &field);
        assert_closed_and_oriented(&m);
        m.signed_volume()
    };
    let v1 = vol(1.0);
    for x in [0.3f32, 0.6, 1.5, 2.0] {
        let ratio = vol(x) / v1;
        assert!(
            (ratio / x as f64 - 1.0).abs() < 0.01,
            "X = {x} V_init: volume ratio {ratio}"
        );
    }
    // The paper's cube root is off for large X (docs/method.md, Surface).
    let shortcut = DensityField {
        volume_function: VolumeFunction::CubeRoot,
        ..field.clone()
    };
    let vol_cr = |x: f32| {
        let mut s = store();
        add_ice(&mut s, IVec3::splat(4), x, 6);
        surface(&s, &shortcut).signed_volume()
    };
    let r = vol_cr(2.0) / vol_cr(1.0);
    assert!(r < 1.9, "cube root at X = 2 V_init: ratio {r}");
}

#[test]
fn a_fresh_voxel_cube_keeps_its_volume_and_melting_shrinks_it() {
    let mut s = store_of(14);
    let n = 10;
    for k in 2..2 + n {
        for j in 2..2 + n {
            for i in 2..2 + n {
                let c = IVec3::new(i, j, k);
                let edge = [i, j, k].iter().any(|&v| v == 2 || v == 1 + n);
                add_ice(&mut s, c, 1.0, if edge { 1 } else { 0 });
            }
        }
    }
    let field = DensityField::default();
    let m = surface(&s, &field);
    assert_closed_and_oriented(&m);
    let solid = (n as f64 * SPACING as f64).powi(3);
    let v = m.signed_volume();
    assert!(
        (v / solid - 1.0).abs() < 0.03,
        "mesh {v} vs voxels {solid} ({:+.2}%)",
        100.0 * (v / solid - 1.0)
    );
    // Half the ice of the top layer gone (melted and drained): the mesh shrinks. Measured: by
    // 0.14 of a layer, not 0.5: f(X) is volume-exact for a lone particle only; in a layer the
    // surface moves by about (1 - theta / f) h, 0.11 voxel for f = 0.83 (X = V_init / 2).
    {
        let mut vol = s.write::<f32>("ice_volume").unwrap();
        let pos = s.read::<Vec3>("position").unwrap();
        for p in 0..vol.len() {
            if pos[p].y > (1 + n) as f32 * SPACING {
                vol[p] *= 0.5;
            }
        }
    }
    let shrunk = surface(&s, &field).signed_volume();
    let layer = solid / n as f64;
    assert!(
        shrunk < v - 0.08 * layer && shrunk > v - 0.6 * layer,
        "after melting half the top layer: {shrunk} (from {v}, layer {layer})"
    );
}

/// A cube of n^3 voxels whose outer shell holds `x` of a voxel each.
fn thinned_cube(n: i32, x: f32) -> (Store, f64) {
    let mut s = store_of(n as u32 + 4);
    let mut sum = 0.0;
    for k in 2..2 + n {
        for j in 2..2 + n {
            for i in 2..2 + n {
                let c = IVec3::new(i, j, k);
                let open = [i, j, k].iter().filter(|&&v| v == 2 || v == 1 + n).count();
                let xr = if open > 0 { x } else { 1.0 };
                sum += xr as f64;
                add_ice(&mut s, c, xr, open as u32);
            }
        }
    }
    (s, sum * (SPACING as f64).powi(3))
}

#[test]
fn the_calibrated_f_keeps_the_volume_of_a_cube_whose_outer_layer_thins() {
    // 10^3 voxels, the outer shell (488 particles: faces, edges, corners) at X each, 4 grid
    // cells per voxel. Measured: calibrated -0.3%, -1.1%, -4.4%, -4.3% for X = 1, 0.75, 0.5,
    // 0.25 (the edges and corners thin together here, while each was calibrated with the
    // particles behind it full); the lone-particle exact f +10.6%, +23.7%, +37.0% from X = 0.75.
    for x in [1.0f32, 0.75, 0.5, 0.25] {
        let (s, want) = thinned_cube(10, x);
        let err = |vf: VolumeFunction| {
            let field = DensityField {
                volume_function: vf,
                refine: 4.0,
                ..DensityField::default()
            };
            let m = surface(&s, &field);
            assert_closed_and_oriented(&m);
            m.signed_volume() / want - 1.0
        };
        let (calibrated, exact) = (err(VolumeFunction::Calibrated), err(VolumeFunction::Exact));
        assert!(
            calibrated.abs() < 0.06,
            "X = {x}: calibrated {calibrated:+.4}"
        );
        if x < 1.0 {
            assert!(exact > 0.09, "X = {x}: exact {exact:+.4}");
        }
    }
}
