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
    /// coldest (warming) or warmest (cooling) particle, and `theta` is taken where that
    /// particle is (half a cell off the centre in each axis when the centre is a lattice
    /// corner).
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

/// `sin(u) / u`, 1 at 0: a sphere's radial mode shape.
fn sinc(u: f64) -> f64 {
    if u.abs() < 1e-12 {
        1.0
    } else {
        u.sin() / u
    }
}

/// Centre temperature ratio of a sphere with its surface held fixed (Dirichlet).
pub fn sphere_centre(alpha: f64, radius: f64, t: f64) -> f64 {
    sphere_at(alpha, radius, 0.0, t)
}

/// Temperature ratio at distance `r` from the centre of a sphere of radius `radius` whose
/// surface is held fixed: `theta = 2 sum (-1)^(n+1) sin(n pi r / R) / (n pi r / R)
/// exp(-n^2 pi^2 alpha t / R^2)`.
pub fn sphere_at(alpha: f64, radius: f64, r: f64, t: f64) -> f64 {
    if t <= 0.0 {
        return 1.0;
    }
    let x = std::f64::consts::PI.powi(2) * alpha * t / (radius * radius);
    (1..=200)
        .map(|n| {
            let sign = if n % 2 == 1 { 1.0 } else { -1.0 };
            let u = n as f64 * std::f64::consts::PI * r / radius;
            let shape = sinc(u);
            2.0 * sign * shape * (-(n * n) as f64 * x).exp()
        })
        .sum()
}

/// Centre temperature ratio of a slab of thickness `thickness` with both faces held fixed.
pub fn slab_centre(alpha: f64, thickness: f64, t: f64) -> f64 {
    slab_at(alpha, thickness, 0.0, t)
}

/// Temperature ratio at `x` from the mid-plane of a slab of thickness `thickness` whose faces
/// are held fixed: `theta = 4/pi sum (-1)^n / (2n+1) cos((2n+1) pi x / l)
/// exp(-(2n+1)^2 pi^2 alpha t / l^2)`.
pub fn slab_at(alpha: f64, thickness: f64, x: f64, t: f64) -> f64 {
    if t <= 0.0 {
        return 1.0;
    }
    let e = std::f64::consts::PI.powi(2) * alpha * t / (thickness * thickness);
    (0..200)
        .map(|n| {
            let (k, sign) = ((2 * n + 1) as f64, if n % 2 == 0 { 1.0 } else { -1.0 });
            let shape = (k * std::f64::consts::PI * x / thickness).cos();
            4.0 / std::f64::consts::PI * sign / k * shape * (-k * k * e).exp()
        })
        .sum()
}

/// The root of `f` in `(lo, hi)` where it changes sign, by bisection to rounding.
fn bisect(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64) -> f64 {
    let flo = f(lo);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if (f(mid) > 0.0) == (flo > 0.0) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    0.5 * (lo + hi)
}

/// Temperature ratio at `x` from the mid-plane of a slab of thickness `thickness` cooled or
/// warmed through a film: Biot number `bi = h (l / 2) / k` (infinite: the faces held). With
/// `L = l / 2`: `theta = sum C_n cos(z_n x / L) exp(-z_n^2 alpha t / L^2)`,
/// `z_n tan z_n = Bi`, `C_n = 4 sin z_n / (2 z_n + sin 2 z_n)` (Carslaw & Jaeger 3.11).
pub fn slab_robin(alpha: f64, thickness: f64, bi: f64, x: f64, t: f64) -> f64 {
    use std::f64::consts::PI;
    if !bi.is_finite() || bi > 1e12 {
        return slab_at(alpha, thickness, x, t);
    }
    if t <= 0.0 {
        return 1.0;
    }
    let half = thickness / 2.0;
    (0..200)
        .map(|n| {
            let lo = n as f64 * PI;
            let z = bisect(
                |z| z * z.sin() - bi * z.cos(),
                lo + 1e-15,
                lo + PI / 2.0 - 1e-15,
            );
            let c = 4.0 * z.sin() / (2.0 * z + (2.0 * z).sin());
            c * (z * x / half).cos() * (-z * z * alpha * t / (half * half)).exp()
        })
        .sum()
}

/// The same for a sphere of radius `radius`, `bi = h R / k`:
/// `theta = sum C_n sin(z_n r / R) / (z_n r / R) exp(-z_n^2 alpha t / R^2)`,
/// `1 - z_n cot z_n = Bi`, `C_n = 4 (sin z_n - z_n cos z_n) / (2 z_n - sin 2 z_n)`.
pub fn sphere_robin(alpha: f64, radius: f64, bi: f64, r: f64, t: f64) -> f64 {
    use std::f64::consts::PI;
    if !bi.is_finite() || bi > 1e12 {
        return sphere_at(alpha, radius, r, t);
    }
    if t <= 0.0 {
        return 1.0;
    }
    (1..=200)
        .map(|n| {
            let hi = n as f64 * PI;
            // z cos z + (Bi - 1) sin z = 0 has one root in ((n - 1/2) pi, n pi) when Bi > 1,
            // and in ((n - 1) pi, n pi) otherwise.
            let lo = if bi > 1.0 { hi - PI / 2.0 } else { hi - PI };
            let z = bisect(
                |z| z * z.cos() + (bi - 1.0) * z.sin(),
                lo + 1e-12,
                hi - 1e-12,
            );
            let c = 4.0 * (z.sin() - z * z.cos()) / (2.0 * z - (2.0 * z).sin());
            let u = z * r / radius;
            let shape = sinc(u);
            c * shape * (-z * z * alpha * t / (radius * radius)).exp()
        })
        .sum()
}

/// Where the coldest (or warmest) particle of a body centred on a lattice corner or cell
/// lies: `m` cells across it (`m` even: the centre is a corner, and the eight particles
/// around it sit half a cell off it in each axis), as the offset per axis, m.
fn centre_offset(m: f64, dx: f64) -> f64 {
    if (m.round() as i64) % 2 == 0 {
        dx / 2.0
    } else {
        0.0
    }
}

/// The root of `lambda e^(lambda^2) erf(lambda) = St / sqrt(pi)` for Stefan number `st`
/// ([`icemelt_stages::heat::neumann::lambda`]).
pub fn stefan_lambda(st: f64) -> f64 {
    icemelt_stages::heat::neumann::lambda(st)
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
                // The analytic value at the measured particle, not at the centre: on a
                // lattice with an even number of cells across, the coldest particles are half
                // a cell off the centre in each axis (an O(dx^2) offset that would otherwise
                // add to, or cancel, the scheme's own error). The cell from the particle
                // count at frame 0 (exact for a box, to O(dx^2) for a sphere).
                // The film's Biot number: the reference scenes hold the surface with a large h,
                // whose small film resistance is a lasting error against a held face.
                let n0 = col(s, "ice_particles")
                    .first()
                    .copied()
                    .unwrap_or(0.0)
                    .max(1.0);
                let (h, k) = (scene.air.coefficient as f64, o.material.conductivity as f64);
                let series: Box<dyn Fn(f64, f64) -> f64> = match (&o.shape, self) {
                    (Shape::Sphere { radius }, Metric::SphereCentre) => {
                        let r = *radius as f64;
                        let dx = (4.0 / 3.0 * std::f64::consts::PI * r.powi(3) / n0).cbrt();
                        let at = 3f64.sqrt() * centre_offset(2.0 * r / dx, dx);
                        let bi = h * r / k;
                        Box::new(move |alpha, t| sphere_robin(alpha, r, bi, at, t))
                    }
                    (Shape::Box { size }, Metric::CubeCentre)
                        if size.x == size.y && size.y == size.z =>
                    {
                        let l = size.x as f64;
                        let m = n0.cbrt();
                        let at = centre_offset(m, l / m.round());
                        let bi = h * l / 2.0 / k;
                        Box::new(move |alpha, t| slab_robin(alpha, l, bi, at, t).powi(3))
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
mod tests;
