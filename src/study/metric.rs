//! What a study measures: the error of a run against an analytic answer (docs/method.md, Cases with known answers)
//! or against the finest point of the sweep, computed from the run's per-frame report.

use serde::{Deserialize, Serialize};

use crate::framework::report::FrameRecord;
use crate::framework::scene::{Scene, Shape};

/// A study's error measure. Every variant is dimensionless: smaller is better, 0 is exact.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Metric {
    /// A cube of ice at its melting point in warm air with a uniform coefficient h (no floor,
    /// nothing else): each face recedes at `h dT / (rho L)`, so the edge is
    /// `a(t) = a0 - 2 h dT t / (rho L)`. RMS over the frames of `|V - a^3| / a0^3` while
    /// `a^3 > 0.05 a0^3`.
    CubeInAir,
    /// The same for a sphere, `R(t) = R0 - h dT t / (rho L)`.
    SphereInAir,
    /// A sphere below the melting point whose surface is held at the air's temperature (a
    /// very large h): the centre follows `theta = 2 sum (-1)^(n+1) exp(-n^2 pi^2 alpha t / R^2)`.
    /// Largest `|theta_run - theta|` over the frames while `theta > 0.01`; the centre is the
    /// coldest (warming) or warmest (cooling) particle.
    SphereCentre,
    /// Conduction in a slab, by way of a cube whose faces are held at the air's temperature:
    /// separation of variables makes the cube's centre the product of three slabs' (edge l),
    /// `theta = [4/pi sum (-1)^n / (2n+1) exp(-(2n+1)^2 pi^2 alpha t / l^2)]^3`; measured as
    /// `SphereCentre` (largest departure while `theta > 0.01`).
    CubeCentre,
    /// RMS over the frames of the relative difference of a report column from the finest
    /// point of the sweep (the last value of every knob), scaled by the finest run's largest
    /// magnitude: e.g. `ice_volume_m3` for a melt curve without an analytic answer. Frames
    /// compare at the same motion time (the finest run interpolated), so frame time can be a
    /// knob.
    Finest(String),
    /// Largest magnitude of a report column over the run, e.g. `mass_drift_rel`.
    MaxAbs(String),
    /// RMS of a report column over the second half of the frames: an error measured once a
    /// scene has come to rest, e.g. `water_hydrostatic_error` of a column let settle.
    Settled(String),
    /// A dam break (a column of water twice as high as wide released at frame 0, the
    /// `WaterProbe` stage's `water_front_m`) against Martin & Moyce (1952), a = 2.25 in: the
    /// front `Z = z / a` against `T = t sqrt(2 g / a)`, with `a` the front at frame 0. RMS of
    /// `Z / Z_experiment - 1` over the frames within the experiment's range, T 0.83 .. 3.35
    /// (the fourth width).
    DamBreakFront,
    /// Largest `|energy_balance_J|` over the run divided by the largest heat absorbed or latent
    /// heat spent (`latent_converted_J`: heat a reservoir object moves inside the scene is
    /// absorbed from nowhere outside).
    EnergyBalance,
    /// The one-phase Stefan problem: `objects[0]` a Box of ice at its melting point whose
    /// melt stays and conducts (`PhaseTransition.retain_melt`, `Conduction.melt_layer`),
    /// `objects[1]` a reservoir below it held at `T_L`. The melted depth
    /// `s = (V(0) - V(t)) / A` (A the box's x-z cross-section) against
    /// `s = 2 lambda sqrt(alpha t)`, `lambda e^(lambda^2) erf(lambda) = St / sqrt(pi)`,
    /// `St = c_w (T_L - T_m) / L`, `alpha = k_w / (rho_ice c_w)` (the melt keeps the ice's mass
    /// in its voxel). RMS over the frames of `|s_run - s| / s(t_end)` while `s` is below 90% of
    /// the box's height.
    StefanFront,
    /// Volume preservation of the surface (Eq. 4, Appendix): RMS over the frames with a
    /// surface of `|V_mesh - (sum V + sum Z)| / (sum V + sum Z)`, the enclosed volume of the
    /// marching-cubes mesh against the ice and virtual water it is built from.
    SurfaceVolume,
}

/// A run's report: one record per frame, frame 0 (the initial state) first.
pub type Series = [FrameRecord];

fn col(s: &Series, key: &str) -> Vec<f64> {
    s.iter().map(|r| r.get(key).unwrap_or(0.0)).collect()
}

/// Thermal time of each frame, s (motion time times the thermal speed-up).
fn thermal_times(scene: &Scene, s: &Series) -> Vec<f64> {
    col(s, "time_s")
        .iter()
        .map(|t| t * scene.thermal_speedup)
        .collect()
}

/// Receding speed of a surface at the melting point in air, m/s: `h dT / (rho L)`.
pub fn recession_speed(h: f64, dt: f64, rho: f64, latent: f64) -> f64 {
    h * dt / (rho * latent)
}

/// Centre temperature ratio of a sphere with its surface held fixed (Dirichlet).
pub fn sphere_centre(alpha: f64, radius: f64, t: f64) -> f64 {
    if t <= 0.0 {
        return 1.0;
    }
    let x = std::f64::consts::PI.powi(2) * alpha * t / (radius * radius);
    (1..=200)
        .map(|n| {
            let sign = if n % 2 == 1 { 1.0 } else { -1.0 };
            2.0 * sign * (-(n * n) as f64 * x).exp()
        })
        .sum()
}

/// Centre temperature ratio of a slab of thickness `thickness` with both faces held fixed.
pub fn slab_centre(alpha: f64, thickness: f64, t: f64) -> f64 {
    if t <= 0.0 {
        return 1.0;
    }
    let x = std::f64::consts::PI.powi(2) * alpha * t / (thickness * thickness);
    (0..200)
        .map(|n| {
            let (k, sign) = ((2 * n + 1) as f64, if n % 2 == 0 { 1.0 } else { -1.0 });
            4.0 / std::f64::consts::PI * sign / k * (-k * k * x).exp()
        })
        .sum()
}

/// The error function, by its Taylor series (|x| <= 3; beyond, +-1 to 2e-5).
pub fn erf(x: f64) -> f64 {
    if x.abs() > 3.0 {
        return x.signum();
    }
    let (mut term, mut sum) = (x, x);
    for n in 1..200 {
        term *= -x * x / n as f64;
        let add = term / (2 * n + 1) as f64;
        sum += add;
        if add.abs() < 1e-17 * sum.abs() {
            break;
        }
    }
    2.0 / std::f64::consts::PI.sqrt() * sum
}

/// The root of `lambda e^(lambda^2) erf(lambda) = St / sqrt(pi)` for Stefan number `st`.
pub fn stefan_lambda(st: f64) -> f64 {
    let f = |l: f64| l * (l * l).exp() * erf(l) - st / std::f64::consts::PI.sqrt();
    let (mut lo, mut hi) = (0.0, 2.0);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        if f(mid) < 0.0 {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// `y(t)` by linear interpolation in the increasing times `ts` (exact at a listed time);
/// `None` outside them.
fn interpolate(ts: &[f64], ys: &[f64], t: f64) -> Option<f64> {
    let i = ts.partition_point(|&x| x < t);
    if i < ts.len() && ts[i] == t {
        return Some(ys[i]);
    }
    if i == 0 || i == ts.len() {
        return None;
    }
    let w = (t - ts[i - 1]) / (ts[i] - ts[i - 1]);
    Some(ys[i - 1] + w * (ys[i] - ys[i - 1]))
}

/// Root mean square (0 for no data).
fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    if n == 0 {
        0.0
    } else {
        (s / n as f64).sqrt()
    }
}

/// What a metric needs from the scene, or why it does not fit.
fn single_object(scene: &Scene) -> Result<&crate::framework::scene::Object, String> {
    match scene.objects.as_slice() {
        [o] => Ok(o),
        _ => Err(format!(
            "the metric needs exactly one object; the scene has {}",
            scene.objects.len()
        )),
    }
}

impl Metric {
    /// Whether the metric needs the surface (the runner then asks for a surface output).
    pub fn needs_surface(&self) -> bool {
        matches!(self, Metric::SurfaceVolume)
    }

    /// Whether the metric needs the finest point's series.
    pub fn needs_finest(&self) -> bool {
        matches!(self, Metric::Finest(_))
    }

    /// The error of run `s` of `scene` (`finest`: the finest point's series, for
    /// [`Metric::Finest`]). An error names what in the scene does not fit the metric.
    pub fn error(&self, scene: &Scene, s: &Series, finest: Option<&Series>) -> Result<f64, String> {
        match self {
            Metric::CubeInAir | Metric::SphereInAir => {
                let o = single_object(scene)?;
                let m = &o.material;
                let r = recession_speed(
                    scene.air.coefficient as f64,
                    (scene.air.temperature - m.melting_point) as f64,
                    m.density as f64,
                    m.latent_heat as f64,
                );
                let volume: Box<dyn Fn(f64) -> f64> = match (&o.shape, self) {
                    (Shape::Box { size }, Metric::CubeInAir) => {
                        let a0 = size.x as f64;
                        Box::new(move |t| (a0 - 2.0 * r * t).max(0.0).powi(3))
                    }
                    (Shape::Sphere { radius }, Metric::SphereInAir) => {
                        let r0 = *radius as f64;
                        Box::new(move |t| {
                            4.0 / 3.0 * std::f64::consts::PI * (r0 - r * t).max(0.0).powi(3)
                        })
                    }
                    _ => return Err("CubeInAir needs a Box object, SphereInAir a Sphere".into()),
                };
                let v0 = volume(0.0);
                let t = thermal_times(scene, s);
                let v = col(s, "ice_volume_m3");
                Ok(rms(t.iter().zip(&v).filter_map(|(&t, &v)| {
                    let va = volume(t);
                    (va > 0.05 * v0).then(|| (v - va).abs() / v0)
                })))
            }
            Metric::SphereCentre | Metric::CubeCentre => {
                let o = single_object(scene)?;
                let series: Box<dyn Fn(f64, f64) -> f64> = match (&o.shape, self) {
                    (Shape::Sphere { radius }, Metric::SphereCentre) => {
                        let r = *radius as f64;
                        Box::new(move |alpha, t| sphere_centre(alpha, r, t))
                    }
                    (Shape::Box { size }, Metric::CubeCentre)
                        if size.x == size.y && size.y == size.z =>
                    {
                        let l = size.x as f64;
                        Box::new(move |alpha, t| slab_centre(alpha, l, t).powi(3))
                    }
                    _ => {
                        return Err(
                            "SphereCentre needs a Sphere object, CubeCentre a cubic Box".into()
                        )
                    }
                };
                let m = &o.material;
                let alpha = m.conductivity as f64 / (m.density as f64 * m.specific_heat as f64);
                let (t0, ts) = (o.temperature as f64, scene.air.temperature as f64);
                if (t0 - ts).abs() < 1e-9 {
                    return Err(
                        "SphereCentre and CubeCentre need the air at another temperature".into(),
                    );
                }
                let centre = col(
                    s,
                    if ts > t0 {
                        "temperature_min_K"
                    } else {
                        "temperature_max_K"
                    },
                );
                let t = thermal_times(scene, s);
                Ok(t.iter()
                    .zip(&centre)
                    .filter_map(|(&t, &tc)| {
                        let theta = series(alpha, t);
                        (theta > 0.01).then(|| ((tc - ts) / (t0 - ts) - theta).abs())
                    })
                    .fold(0.0, f64::max))
            }
            Metric::Finest(key) => {
                let f = finest.ok_or("Finest needs the finest point")?;
                let (a, b) = (col(s, key), col(f, key));
                let (ta, tb) = (col(s, "time_s"), col(f, "time_s"));
                let scale = b.iter().fold(0.0f64, |m, x| m.max(x.abs())).max(1e-300);
                // At the same times (frames of another length compare by time, the finest run
                // interpolated linearly; beyond its last frame, not at all).
                Ok(rms(ta.iter().zip(&a).filter_map(|(&t, &x)| {
                    Some((x - interpolate(&tb, &b, t)?).abs() / scale)
                })))
            }
            Metric::StefanFront => {
                let (ice, plate) = match scene.objects.as_slice() {
                    [ice, plate] => (ice, plate),
                    _ => {
                        return Err(
                            "StefanFront needs two objects: the ice, then the reservoir".into()
                        )
                    }
                };
                let Shape::Box { size } = ice.shape else {
                    return Err("StefanFront needs objects[0] to be a Box".into());
                };
                let m = &ice.material;
                let dt = (plate.temperature - m.melting_point) as f64;
                if dt <= 0.0 || (ice.temperature - m.melting_point).abs() > 1e-3 {
                    return Err(
                        "StefanFront needs the ice at its melting point and the reservoir above it"
                            .into(),
                    );
                }
                use crate::stages::support::constants::{C_WATER, K_WATER};
                let lambda = stefan_lambda(C_WATER * dt / m.latent_heat as f64);
                let alpha = K_WATER / (m.density as f64 * C_WATER);
                let front = |t: f64| 2.0 * lambda * (alpha * t.max(0.0)).sqrt();
                let area = size.x as f64 * size.z as f64;
                let v = col(s, "ice_volume_m3");
                let t = thermal_times(scene, s);
                let (v0, t_end) = (v[0], t.last().copied().unwrap_or(0.0));
                let scale = front(t_end).max(1e-300);
                let height = size.y as f64;
                Ok(rms(t
                    .iter()
                    .zip(&v)
                    .skip(1)
                    .filter(|&(&t, _)| front(t) < 0.9 * height)
                    .map(|(&t, &v)| {
                        ((v0 - v) / area - front(t)).abs() / scale
                    })))
            }
            Metric::MaxAbs(key) => Ok(col(s, key).iter().fold(0.0f64, |m, x| m.max(x.abs()))),
            Metric::Settled(key) => {
                let late: Vec<f64> = s[s.len() / 2..].iter().filter_map(|r| r.get(key)).collect();
                if late.is_empty() {
                    return Err(format!("no frame of the second half has a '{key}' column"));
                }
                Ok(rms(late.into_iter()))
            }
            Metric::DamBreakFront => {
                use crate::stages::measure::water_probe::{interpolate, MARTIN_MOYCE_225};
                let front: Vec<Option<f64>> = s.iter().map(|r| r.get("water_front_m")).collect();
                let a = front
                    .first()
                    .copied()
                    .flatten()
                    .filter(|&a| a > 0.0)
                    .ok_or(
                        "DamBreakFront needs the WaterProbe stage's water_front_m from frame 0",
                    )?;
                let g = scene.gravity.length() as f64;
                let scale = (2.0 * g / a).sqrt();
                let errs: Vec<f64> = col(s, "time_s")
                    .iter()
                    .zip(&front)
                    .filter_map(|(&t, z)| {
                        let want = interpolate(&MARTIN_MOYCE_225, t * scale)?;
                        Some((*z)? / a / want - 1.0)
                    })
                    .collect();
                if errs.is_empty() {
                    return Err(format!(
                        "DamBreakFront: no frame lies within T = 0.83 .. 3.35 (t = {:.3} .. {:.3} s for a = {a:.4} m); run more frames",
                        MARTIN_MOYCE_225[0].0 / scale,
                        MARTIN_MOYCE_225[4].0 / scale
                    ));
                }
                Ok(rms(errs.into_iter()))
            }
            Metric::SurfaceVolume => {
                let rho_w = crate::stages::support::constants::RHO_WATER;
                let errs: Vec<f64> = s
                    .iter()
                    .filter_map(|r| {
                        let mesh = r.get("surface_volume_m3")?;
                        let x = r.get("ice_volume_m3")? + r.get("virtual_water_mass_kg")? / rho_w;
                        (x > 0.0).then(|| (mesh - x).abs() / x)
                    })
                    .collect();
                if errs.is_empty() {
                    return Err("no frame had a surface: SurfaceVolume needs the surface effect and DensityField/MarchingCubes stages".into());
                }
                Ok(rms(errs.into_iter()))
            }
            Metric::EnergyBalance => {
                let b = col(s, "energy_balance_J");
                let (a, l) = (col(s, "energy_absorbed_J"), col(s, "latent_converted_J"));
                let scale = a
                    .iter()
                    .chain(&l)
                    .fold(0.0f64, |m, x| m.max(x.abs()))
                    .max(1e-300);
                Ok(b.iter().fold(0.0f64, |m, x| m.max(x.abs())) / scale)
            }
        }
    }
}

#[cfg(test)]
mod tests {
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
        assert!((erf(0.5) - 0.520_499_877_813_046_5).abs() < 1e-15);
        assert!((erf(2.0) - 0.995_322_265_018_952_7).abs() < 1e-14);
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
        let rows = |bump: f64| centre_rows(60, 10, bump, |t| sphere_centre(alpha, 0.01, t));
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
    fn the_slab_series_decays_with_the_slowest_modes_time_constant_and_the_cube_metric_uses_its_cube(
    ) {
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
        let rows = |bump: f64| centre_rows(30, 5, bump, |t| slab_centre(alpha, 0.02, t).powi(3));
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
}
