//! Tests of the study metrics against their exact cases.

use super::*;

#[test]
fn a_two_centimetre_cube_in_twenty_kelvin_air_lasts_15291_seconds() {
    // docs/method.md, Cases with known answers: h = 10, dT = 20 K.
    let r = recession_speed(10.0, 20.0, 917.0, 333.5e3);
    let life = 0.02 / (2.0 * r);
    assert!((life - 15_291.0).abs() < 1.0, "{life}");
}

#[test]
fn the_sphere_centre_series_gives_the_tabulated_values() {
    // docs/method.md, Cases with known answers: ice, R = 1 cm: 0.626, 0.068, 0.0023 at 10, 30, 60 s.
    let alpha = 2.2 / (917.0 * 2100.0);
    for (t, want) in [(10.0, 0.626), (30.0, 0.068), (60.0, 0.0023)] {
        let got = sphere_centre(alpha, 0.01, t);
        assert!((got - want).abs() < 0.02 * want, "t = {t}: {got} vs {want}");
    }
    assert_eq!(sphere_centre(alpha, 0.01, 0.0), 1.0);
}

fn series(values: &[(f64, f64)], key: &str) -> Vec<FrameRecord> {
    values
        .iter()
        .map(|&(t, v)| {
            let mut r = FrameRecord::default();
            r.set("time_s", t, false);
            r.set(key, v, false);
            r
        })
        .collect()
}

fn cube_scene(speedup: f64) -> Scene {
    let text = format!(
        r#"(name: "c", thermal_speedup: {speedup}, domain: (min: (-0.1, -0.1, -0.1), max: (0.1, 0.1, 0.1)),
           objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.0, 0.0), temperature: 273.15)],
           air: (temperature: 293.15, coefficient: 10.0), effects: [], outputs: [], stages: [])"#
    );
    ron::from_str(&text).unwrap()
}

#[test]
fn the_exact_melt_curve_has_zero_error_and_a_shifted_one_its_shift() {
    let scene = cube_scene(100.0);
    let r = recession_speed(10.0, 20.0, 917.0, 333.5e3);
    let exact: Vec<(f64, f64)> = (0..100)
        .map(|i| {
            let t = i as f64; // motion s; thermal = 100 t
            (t, (0.02 - 2.0 * r * 100.0 * t).max(0.0).powi(3))
        })
        .collect();
    let s = series(&exact, "ice_volume_m3");
    // The scene's values are f32: 293.15 - 273.15 is 20 to 1e-6.
    let e = Metric::CubeInAir.error(&scene, &s, None).unwrap();
    assert!(e < 1e-6, "{e}");
    let off: Vec<(f64, f64)> = exact.iter().map(|&(t, v)| (t, v + 0.01 * 8e-6)).collect();
    let e = Metric::CubeInAir
        .error(&scene, &series(&off, "ice_volume_m3"), None)
        .unwrap();
    assert!((e - 0.01).abs() < 1e-6, "{e}");
    assert!(Metric::SphereInAir.error(&scene, &s, None).is_err());
}

#[test]
fn the_stefan_root_and_fronts_match_the_method() {
    // docs/method.md, Cases with known answers: dT = 10 K, lambda = 0.2455; with rho_water in alpha, 4.40 mm at
    // 600 s and 10.78 mm at 3600 s.
    let l = stefan_lambda(4186.0 * 10.0 / 333.5e3);
    assert!((l - 0.2455).abs() < 1e-4, "{l}");
    let alpha: f64 = 0.56 / (1000.0 * 4186.0);
    for (t, mm) in [(600.0, 4.40), (3600.0, 10.78)] {
        let s = 2.0 * l * (alpha * t).sqrt() * 1e3;
        assert!((s - mm).abs() < 0.005, "{t}: {s}");
    }
}

fn stefan_scene() -> Scene {
    let text = r#"(name: "s", thermal_speedup: 100.0, domain: (min: (0.0, -0.002, 0.0), max: (0.002, 0.016, 0.002)),
           objects: [(shape: Box(size: (0.002, 0.016, 0.002)), center: (0.001, 0.008, 0.001), temperature: 273.15),
                     (shape: Box(size: (0.002, 0.002, 0.002)), center: (0.001, -0.001, 0.001), temperature: 283.15)],
           effects: [], outputs: [], stages: [])"#;
    ron::from_str(text).unwrap()
}

#[test]
fn the_exact_stefan_front_has_zero_error_and_a_shifted_one_its_shift() {
    let scene = stefan_scene();
    let l = stefan_lambda(4186.0 * (283.15f32 - 273.15f32) as f64 / 333.5e3);
    let alpha = 0.56 / (917.0 * 4186.0);
    let (v0, area) = (0.002 * 0.016 * 0.002 + 8e-9, 4e-6);
    let front = |t: f64| 2.0 * l * (alpha * t).sqrt();
    let curve = |shift: f64| -> Vec<(f64, f64)> {
        (0..=36)
            .map(|i| {
                let t = i as f64; // thermal = 100 t: 0 .. 3600 s
                let s = if i == 0 {
                    0.0
                } else {
                    front(100.0 * t) + shift
                };
                (t, v0 - s * area)
            })
            .collect()
    };
    let e = Metric::StefanFront
        .error(&scene, &series(&curve(0.0), "ice_volume_m3"), None)
        .unwrap();
    // The scene's values are f32 (its box and temperatures), the curve's f64.
    assert!(e < 1e-6, "{e}");
    // A front 0.1 mm ahead at every frame: 0.1 mm over the final front.
    let e = Metric::StefanFront
        .error(&scene, &series(&curve(1e-4), "ice_volume_m3"), None)
        .unwrap();
    assert!((e - 1e-4 / front(3600.0)).abs() < 1e-6, "{e}");
    assert!(Metric::StefanFront
        .error(&cube_scene(1.0), &[], None)
        .is_err());
}

fn records(rows: &[&[(&str, f64)]]) -> Vec<FrameRecord> {
    rows.iter()
        .map(|row| {
            let mut r = FrameRecord::default();
            for &(k, v) in row.iter() {
                r.set(k, v, false);
            }
            r
        })
        .collect()
}

/// One record per second 0..=`last` of a body warming from 253.15 K in 263.15 K air as
/// `theta(t)` says, `bump` (in theta) added at second `at`.
fn centre_rows(last: u32, at: u32, bump: f64, theta: impl Fn(f64) -> f64) -> Vec<FrameRecord> {
    (0..=last)
        .map(|i| {
            let t = i as f64;
            let th = theta(t) + if i == at { bump } else { 0.0 };
            let mut r = FrameRecord::default();
            r.set("time_s", t, false);
            r.set("temperature_min_K", 263.15 - 10.0 * th, false);
            r
        })
        .collect()
}

#[test]
fn the_exact_sphere_melt_curve_has_zero_error() {
    let text = r#"(name: "s", thermal_speedup: 100.0, domain: (min: (-0.1, -0.1, -0.1), max: (0.1, 0.1, 0.1)),
           objects: [(shape: Sphere(radius: 0.01), center: (0.0, 0.0, 0.0), temperature: 273.15)],
           air: (temperature: 293.15, coefficient: 10.0), effects: [], outputs: [], stages: [])"#;
    let scene: Scene = ron::from_str(text).unwrap();
    let r = recession_speed(10.0, 20.0, 917.0, 333.5e3);
    let v = |t: f64| 4.0 / 3.0 * std::f64::consts::PI * (0.01 - r * t).max(0.0).powi(3);
    let exact: Vec<(f64, f64)> = (0..50).map(|i| (i as f64, v(100.0 * i as f64))).collect();
    let e = Metric::SphereInAir
        .error(&scene, &series(&exact, "ice_volume_m3"), None)
        .unwrap();
    assert!(e < 1e-6, "{e}");
    // 2% of the initial volume too much at every frame: 2%.
    let v0 = v(0.0);
    let off: Vec<(f64, f64)> = exact.iter().map(|&(t, x)| (t, x + 0.02 * v0)).collect();
    let e = Metric::SphereInAir
        .error(&scene, &series(&off, "ice_volume_m3"), None)
        .unwrap();
    assert!((e - 0.02).abs() < 1e-6, "{e}");
}

#[test]
fn the_sphere_centre_metric_is_the_largest_departure_from_the_series() {
    let text = r#"(name: "s", thermal_speedup: 1.0, domain: (min: (-0.012, -0.012, -0.012), max: (0.012, 0.012, 0.012)),
           objects: [(shape: Sphere(radius: 0.01), center: (0.0, 0.0, 0.0), temperature: 253.15)],
           air: (temperature: 263.15, coefficient: 100000.0), effects: [], outputs: [], stages: [])"#;
    let scene: Scene = ron::from_str(text).unwrap();
    let alpha = 2.2 / (917.0 * 2100.0);
    // The centre warming exactly as the series says, then 0.05 (in theta) too cold at 10 s.
    // The series of the scene's film: Bi = h R / k = 454.5.
    let bi = 1e5 * 0.01 / 2.2;
    let rows = |bump: f64| centre_rows(60, 10, bump, |t| sphere_robin(alpha, 0.01, bi, 0.0, t));
    let e = Metric::SphereCentre
        .error(&scene, &rows(0.0), None)
        .unwrap();
    assert!(e < 1e-5, "{e}");
    let e = Metric::SphereCentre
        .error(&scene, &rows(0.05), None)
        .unwrap();
    assert!((e - 0.05).abs() < 1e-5, "{e}");
}

#[test]
fn the_film_series_have_the_textbook_roots_and_tend_to_the_held_ones() {
    // Slab, Bi = 1: the first root of z tan z = 1 is 0.8603 (Carslaw & Jaeger, Table 3.11.1),
    // so late on theta ~ C1 exp(-0.7401 alpha t / L^2), C1 = 4 sin z / (2 z + sin 2z) = 1.1191.
    let (alpha, l) = (1e-6, 0.02);
    let half: f64 = l / 2.0;
    let t = 200.0;
    let late = slab_robin(alpha, l, 1.0, 0.0, t);
    let z: f64 = 0.860_333_6;
    let c1 = 4.0 * z.sin() / (2.0 * z + (2.0 * z).sin());
    assert!(
        (late / (c1 * (-z * z * alpha * t / (half * half)).exp()) - 1.0).abs() < 1e-3,
        "{late}"
    );
    // Sphere, Bi = 1: 1 - z cot z = 1 at z = pi / 2, C1 = 4 (1 - 0) / pi.
    let r: f64 = 0.01;
    let z = std::f64::consts::FRAC_PI_2;
    let late = sphere_robin(alpha, r, 1.0, 0.0, t);
    let c1 = 4.0 / std::f64::consts::PI;
    assert!(
        (late / (c1 * (-z * z * alpha * t / (r * r)).exp()) - 1.0).abs() < 1e-3,
        "{late}"
    );
    // Large Biot numbers approach the held faces; the shape factors off the centre too.
    for t in [5.0, 20.0, 60.0] {
        let (a, b) = (
            slab_robin(alpha, l, 1e7, 0.003, t),
            slab_at(alpha, l, 0.003, t),
        );
        assert!((a - b).abs() < 1e-5, "{a} {b}");
        let (a, b) = (
            sphere_robin(alpha, r, 1e7, 0.004, t),
            sphere_at(alpha, r, 0.004, t),
        );
        assert!((a - b).abs() < 1e-5, "{a} {b}");
    }
    assert!(slab_at(alpha, l, 0.0, 60.0) > slab_at(alpha, l, 0.005, 60.0));
}

#[test]
fn the_slab_series_decays_with_the_slowest_modes_time_constant_and_the_cube_metric_uses_its_cube() {
    // docs/method.md, Cases with known answers: ice, l = 2 cm: the slowest mode decays with l^2 / (pi^2 alpha) =
    // 35.5 s; late on the series is that mode alone, 4/pi exp(-t / tau).
    let alpha = 2.2 / (917.0 * 2100.0);
    let tau = 0.02f64.powi(2) / (std::f64::consts::PI.powi(2) * alpha);
    assert!((tau - 35.5).abs() < 0.1, "{tau}");
    let late = slab_centre(alpha, 0.02, 60.0);
    assert!((late / (4.0 / std::f64::consts::PI * (-60.0 / tau).exp()) - 1.0).abs() < 1e-3);
    // Before the heat reaches the centre (diffusion length 0.75 mm of 10 mm at 0.5 s).
    assert!((slab_centre(alpha, 0.02, 0.5) - 1.0).abs() < 1e-9);
    let text = r#"(name: "c", thermal_speedup: 1.0, domain: (min: (-0.012, -0.012, -0.012), max: (0.012, 0.012, 0.012)),
           objects: [(shape: Box(size: (0.02, 0.02, 0.02)), center: (0.0, 0.0, 0.0), temperature: 253.15)],
           air: (temperature: 263.15, coefficient: 100000.0), effects: [], outputs: [], stages: [])"#;
    let scene: Scene = ron::from_str(text).unwrap();
    let bi = 1e5 * 0.01 / 2.2;
    let rows =
        |bump: f64| centre_rows(30, 5, bump, |t| slab_robin(alpha, 0.02, bi, 0.0, t).powi(3));
    assert!(Metric::CubeCentre.error(&scene, &rows(0.0), None).unwrap() < 1e-5);
    let e = Metric::CubeCentre.error(&scene, &rows(0.03), None).unwrap();
    assert!((e - 0.03).abs() < 1e-5, "{e}");
    assert!(Metric::SphereCentre
        .error(&scene, &rows(0.0), None)
        .is_err());
}

#[test]
fn energy_balance_and_surface_volume_measure_what_they_say() {
    let scene = cube_scene(1.0);
    // Largest |balance| 3 J over the largest heat absorbed, 300 J.
    let s = records(&[
        &[("energy_balance_J", 0.0), ("energy_absorbed_J", 0.0)],
        &[("energy_balance_J", -3.0), ("energy_absorbed_J", 150.0)],
        &[("energy_balance_J", 1.0), ("energy_absorbed_J", 300.0)],
    ]);
    let e = Metric::EnergyBalance.error(&scene, &s, None).unwrap();
    assert!((e - 0.01).abs() < 1e-15, "{e}");
    // Nothing absorbed from outside (a reservoir heats the ice): scaled by the latent heat.
    let s = records(&[
        &[("energy_balance_J", 0.0), ("latent_converted_J", 0.0)],
        &[("energy_balance_J", 2.0), ("latent_converted_J", 400.0)],
    ]);
    let e = Metric::EnergyBalance.error(&scene, &s, None).unwrap();
    assert!((e - 0.005).abs() < 1e-15, "{e}");
    // Mesh volumes 10% over and 10% under sum V + Z (Z as kg of water): RMS 10%; frames
    // without a surface do not count, and none at all is refused.
    let s = records(&[
        &[("ice_volume_m3", 1e-6), ("virtual_water_mass_kg", 1e-3)],
        &[
            ("surface_volume_m3", 2.2e-6),
            ("ice_volume_m3", 1e-6),
            ("virtual_water_mass_kg", 1e-3),
        ],
        &[
            ("surface_volume_m3", 0.9e-6),
            ("ice_volume_m3", 0.5e-6),
            ("virtual_water_mass_kg", 0.5e-3),
        ],
    ]);
    let e = Metric::SurfaceVolume.error(&scene, &s, None).unwrap();
    assert!((e - 0.1).abs() < 1e-9, "{e}");
    assert!(Metric::SurfaceVolume.error(&scene, &s[..1], None).is_err());
}

#[test]
fn finest_and_max_abs_measure_what_they_say() {
    let scene = cube_scene(1.0);
    let a = series(&[(0.0, 1.0), (1.0, 2.0)], "x");
    let b = series(&[(0.0, 1.0), (1.0, 4.0)], "x");
    let e = Metric::Finest("x".into())
        .error(&scene, &a, Some(&b))
        .unwrap();
    // Differences 0 and 2, scaled by 4: RMS of (0, 0.5).
    assert!((e - (0.125f64).sqrt()).abs() < 1e-12, "{e}");
    // A run with half the frame time compares with the finest interpolated in time:
    // the finest goes 1 -> 4 over 0..1 s, the run has 1, 2.5, 4 at 0, 0.5, 1 s: no error.
    let half = series(&[(0.0, 1.0), (0.5, 2.5), (1.0, 4.0), (1.5, 9.0)], "x");
    let e = Metric::Finest("x".into())
        .error(&scene, &half, Some(&b))
        .unwrap();
    assert!(e < 1e-15, "{e}");
    let m = series(&[(0.0, 0.0), (1.0, -3e-7), (2.0, 1e-7)], "mass_drift_rel");
    let e = Metric::MaxAbs("mass_drift_rel".into())
        .error(&scene, &m, None)
        .unwrap();
    assert_eq!(e, 3e-7);
}

#[test]
fn a_front_on_the_experiment_has_no_error_and_one_ahead_its_lead() {
    use crate::stages::measure::water_probe::{interpolate, MARTIN_MOYCE_225};
    let scene = cube_scene(1.0); // gravity 9.81 m/s^2 down (f32: 1e-7 relative)
    let a = 0.05715f64;
    let scale = (2.0 * 9.81 / a).sqrt();
    // Frames every 0.2 of T from 0 to 4: the front on the experiment's curve where it has
    // one (its first value before), and 5% ahead of it.
    let run = |lead: f64| -> Vec<FrameRecord> {
        (0..=20)
            .map(|k| {
                let tt = 0.2 * k as f64;
                let z = interpolate(&MARTIN_MOYCE_225, tt).unwrap_or(1.0);
                let mut r = FrameRecord::default();
                r.set("time_s", tt / scale, false);
                r.set(
                    "water_front_m",
                    if k == 0 { a } else { lead * z * a },
                    false,
                );
                r
            })
            .collect()
    };
    let e = Metric::DamBreakFront
        .error(&scene, &run(1.0), None)
        .unwrap();
    assert!(e < 1e-6, "{e}");
    let e = Metric::DamBreakFront
        .error(&scene, &run(1.05), None)
        .unwrap();
    assert!((e - 0.05).abs() < 1e-6, "{e}");
    // Without the probe's column, or with no frame in the experiment's range: an error.
    let none = series(&[(0.0, 1.0), (1.0, 2.0)], "x");
    assert!(Metric::DamBreakFront.error(&scene, &none, None).is_err());
    let short = run(1.0)[..3].to_vec();
    let msg = Metric::DamBreakFront
        .error(&scene, &short, None)
        .unwrap_err();
    assert!(msg.contains("run more frames"), "{msg}");
}

#[test]
fn settled_is_the_rms_of_the_second_half() {
    let scene = cube_scene(1.0);
    let s = series(&[(0.0, 9.0), (1.0, 9.0), (2.0, 3.0), (3.0, -4.0)], "e");
    let e = Metric::Settled("e".into()).error(&scene, &s, None).unwrap();
    assert!((e - (12.5f64).sqrt()).abs() < 1e-12, "{e}");
    assert!(Metric::Settled("f".into()).error(&scene, &s, None).is_err());
}
