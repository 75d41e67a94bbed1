//! Unit tests of the MPM transfers, the polar decomposition and the latent buffer.

use super::heat::{deposit, Heat, Props};
use super::*;
use crate::support::constants::C_WATER;
use crate::support::fields::WATER;
use icemelt_framework::glam::{Mat3, Quat, Vec3};

#[test]
fn the_stencil_weights_sum_to_one_and_reproduce_linear_fields() {
    let g = Grid::over(Vec3::ZERO, Vec3::splat(0.1), 0.01);
    for x in [Vec3::new(0.0123, 0.05, 0.0999), Vec3::new(0.0, 0.031, 0.07)] {
        let s = g.stencil(x);
        let (mut sum, mut first) = (0.0f32, Vec3::ZERO);
        for c in 0..3 {
            for b in 0..3 {
                for a in 0..3 {
                    let w = s.weight(a, b, c);
                    sum += w;
                    first += g.node(s.base[0] + a, s.base[1] + b, s.base[2] + c) * w;
                }
            }
        }
        assert!((sum - 1.0).abs() < 1e-6, "{sum}");
        // The quadratic B-spline is a partition of unity that reproduces x.
        assert!((first - x).length() < 1e-6, "{first} vs {x}");
    }
}

#[test]
fn the_gather_gives_every_node_the_sum_of_its_particles_weights() {
    let g = Grid::over(Vec3::ZERO, Vec3::splat(0.05), 0.01);
    let x: Vec<Vec3> = (0..200)
        .map(|i| {
            let f = i as f32;
            Vec3::new((f * 0.37).fract(), (f * 0.61).fract(), (f * 0.83).fract()) * 0.05
        })
        .collect();
    let st: Vec<Stencil> = x.iter().map(|&p| g.stencil(p)).collect();
    let bins = Bins::build(&g, &st);
    let mass = bins.gather(&g, &st, 0.0f64, |a, _, w, _| *a += w as f64);
    let total: f64 = mass.iter().sum();
    assert!((total - 200.0).abs() < 1e-4, "{total}");
    // Each node by brute force.
    for (l, &[i, j, k]) in bins.nodes().iter().enumerate().step_by(7) {
        let mut want = 0.0f64;
        for s in &st {
            let (a, b, c) = (
                i as i64 - s.base[0] as i64,
                j as i64 - s.base[1] as i64,
                k as i64 - s.base[2] as i64,
            );
            if (0..3).contains(&a) && (0..3).contains(&b) && (0..3).contains(&c) {
                want += s.weight(a as usize, b as usize, c as usize) as f64;
            }
        }
        assert!((mass[l] - want).abs() < 1e-12);
        assert_eq!(bins.local(i, j, k), l);
    }
}

#[test]
fn the_polar_rotation_of_a_rotated_stretch_is_the_rotation() {
    let r = Mat3::from_quat(Quat::from_euler(
        icemelt_framework::glam::EulerRot::XYZ,
        0.3,
        -0.7,
        1.1,
    ));
    let s = Mat3::from_cols(
        Vec3::new(1.1, 0.05, 0.0),
        Vec3::new(0.05, 0.9, 0.02),
        Vec3::new(0.0, 0.02, 1.05),
    );
    let got = polar_rotation(r * s);
    let d = got - r;
    let err = d.x_axis.length() + d.y_axis.length() + d.z_axis.length();
    assert!(err < 1e-5, "{got:?} vs {r:?}");
}

fn props() -> Props {
    Props {
        c_ice: 2100.0,
        k_ice: 2.2,
        tm: 273.15,
        latent: 333.5e3,
    }
}

/// The enthalpy the diagnostics count (ice: below the melting point sensible, at it the
/// buffer; water: the buffer and sensible above it; melted water also holds `m L`).
fn enthalpy(h: Heat, m: f64, p: &Props) -> f64 {
    if h.phase == ICE {
        h.e + m * p.c_ice * (h.t - p.tm)
    } else {
        m * p.latent + h.e + m * C_WATER * (h.t - p.tm)
    }
}

#[test]
fn ice_warms_then_stores_latent_heat_then_melts_with_the_heat_it_should() {
    let (m, p) = (1e-3, props());
    let mut h = Heat {
        phase: ICE,
        t: 263.15,
        e: 0.0,
    };
    let start = enthalpy(h, m, &p);
    let mut melted = 0.0;
    let q = 5.0; // J per deposit
    let mut given = 0.0;
    while h.phase == ICE {
        let (next, c) = deposit(h, m, q, &p);
        h = next;
        melted += c;
        given += q;
        assert!(h.t <= p.tm + 1e-9 || h.phase == WATER);
    }
    assert!((melted - m * p.latent).abs() < 1e-9, "{melted}");
    // Exactly the heat given: 10 K of ice, the latent heat, the rest warms the water.
    assert!((enthalpy(h, m, &p) - start - given).abs() < 1e-9);
    assert!(given >= m * (p.c_ice * 10.0 + p.latent));
    assert!(given < m * (p.c_ice * 10.0 + p.latent) + q);
}

#[test]
fn water_cooled_below_the_melting_point_freezes_and_releases_its_latent_heat() {
    let (m, p) = (1e-3, props());
    let h = Heat {
        phase: WATER,
        t: 275.15,
        e: 0.0,
    };
    // Take 2 K of water, the latent heat and 1 K of ice in one deposit.
    let q = -(m * C_WATER * 2.0 + m * p.latent + m * p.c_ice * 1.0);
    let (after, converted) = deposit(h, m, q, &p);
    assert_eq!(after.phase, ICE);
    assert!((after.t - (p.tm - 1.0)).abs() < 1e-9, "{}", after.t);
    assert!((converted + m * p.latent).abs() < 1e-9, "{converted}");
    // The heat released is what was taken: enthalpy change plus converted latent heat.
    let released = enthalpy(h, m, &p) - enthalpy(after, m, &p);
    assert!((released + q).abs() < 1e-9, "{released} vs {q}");
    // Partially frozen water keeps a negative buffer at the melting point.
    let (half, c) = deposit(h, m, -(m * C_WATER * 2.0 + 0.5 * m * p.latent), &p);
    assert_eq!((half.phase, c), (WATER, 0.0));
    assert!((half.t - p.tm).abs() < 1e-12 && (half.e + 0.5 * m * p.latent).abs() < 1e-9);
}

#[test]
fn the_svd_rebuilds_f_with_rotations_and_ordered_singular_values() {
    let q = Quat::from_axis_angle(Vec3::new(1.0, 2.0, 0.5).normalize(), 0.7);
    let p = Quat::from_axis_angle(Vec3::new(-0.3, 0.2, 1.0).normalize(), 1.9);
    let cases = [
        Mat3::IDENTITY,
        Mat3::from_quat(q),
        Mat3::from_quat(q) * Mat3::from_diagonal(Vec3::new(1.1, 0.95, 0.9)) * Mat3::from_quat(p),
        // A reflection: its sign goes into the smallest singular value.
        Mat3::from_diagonal(Vec3::new(1.0, 1.0, -0.8)) * Mat3::from_quat(p),
        // Two equal singular values, and a flattened one.
        Mat3::from_quat(p) * Mat3::from_diagonal(Vec3::new(1.2, 1.2, 0.01)),
        Mat3::from_cols(
            Vec3::new(1.0, 0.3, 0.0),
            Vec3::new(0.1, 0.9, 0.2),
            Vec3::new(0.0, -0.2, 1.05),
        ),
    ];
    for f in cases {
        let (u, s, v) = svd3(f);
        let back = u * Mat3::from_diagonal(s) * v.transpose();
        assert!(frob(back - f) < 1e-5 * frob(f).max(1.0), "{f} -> {back}");
        assert!((u.determinant() - 1.0).abs() < 1e-5 && (v.determinant() - 1.0).abs() < 1e-5);
        assert!(s.x >= s.y && s.y >= s.z.abs() - 1e-6, "{s}");
        assert!(
            (s.x * s.y * s.z - f.determinant()).abs() < 1e-5,
            "{s} vs det {}",
            f.determinant()
        );
    }
}

#[test]
fn the_snow_return_mapping_clamps_the_elastic_part_and_keeps_the_whole_deformation() {
    use super::motion::Snow;
    let snow = Snow::default();
    let q = Quat::from_axis_angle(Vec3::new(0.2, 1.0, -0.4).normalize(), 0.9);
    // Within the elastic range: unchanged.
    let small = Mat3::from_quat(q) * Mat3::from_diagonal(Vec3::new(1.005, 0.99, 0.98));
    assert_eq!(snow.project(small, 1.0), (small, 1.0));
    // Stretched 10% and squeezed 10%: the elastic part is clamped to [0.975, 1.0075] and
    // J_P takes the rest, so det F_E J_P = det F.
    let f = Mat3::from_quat(q) * Mat3::from_diagonal(Vec3::new(1.1, 0.9, 1.0));
    let (fe, jp) = snow.project(f, 1.0);
    let (_, s, _) = svd3(fe);
    assert!(
        s.max_element() <= 1.0075 + 1e-5 && s.min_element() >= 0.975 - 1e-5,
        "{s}"
    );
    assert!((fe.determinant() * jp - f.determinant()).abs() < 1e-5);
    assert!((jp - 0.99 / (1.0075 * 0.975)).abs() < 1e-4, "J_P {jp}");
    // Compacted ice (J_P < 1) is stiffer, stretched softer.
    assert!(snow.hardening_factor(0.95) > 1.6 && snow.hardening_factor(1.05) < 0.61);
}
