//! What the water is against what water should be, per frame, for the run report: how far
//! the SPH density strays from the rest density, where the front of a spreading flow is
//! (a dam break against Martin & Moyce 1952), and, for a resting column that fills the
//! domain's floor, how far its pressure is from the hydrostatic `p = rho_0 g (H - y)`.
//! The water-solver study (`configs/studies/water_*.ron`) measures its errors from these
//! columns.

use icemelt_framework::glam::Vec3;
use icemelt_framework::report::OUTPUT_GROUP;
use icemelt_framework::{Key, ParamDoc, Stage, StageCtx, StageError, StageInfo, StageType};
use serde::{Deserialize, Serialize};

use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Martin & Moyce (1952), Fig. 3, n^2 = 2 (a column twice as high as wide, a = 2.25 in):
/// front `Z = z / a` against `T = t sqrt(2 g / a)`, as tabulated by PySPH's
/// `db_exp_data.py`, up to the fourth width.
pub const MARTIN_MOYCE_225: [(f64, f64); 5] = [
    (0.832, 1.217),
    (1.219, 1.474),
    (1.997, 2.292),
    (2.547, 2.995),
    (3.345, 4.134),
];

/// The same for a = 1.125 in: with [`MARTIN_MOYCE_225`], the experiment's scatter.
pub const MARTIN_MOYCE_1125: [(f64, f64); 5] = [
    (0.849, 1.245),
    (1.212, 1.443),
    (1.602, 1.884),
    (2.283, 2.689),
    (2.950, 3.728),
];

/// Linear interpolation in a table of `(T, Z)`; `None` outside it.
pub fn interpolate(data: &[(f64, f64)], t: f64) -> Option<f64> {
    data.windows(2)
        .find(|w| w[0].0 <= t && t <= w[1].0)
        .map(|w| {
            let f = (t - w[0].0) / (w[1].0 - w[0].0);
            w[0].1 + f * (w[1].1 - w[0].1)
        })
}

/// Per-frame water measurements.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaterProbe {
    /// The water is a resting column filling the domain's floor (x-z): also record its
    /// departure from hydrostatic pressure.
    pub column: bool,
}

impl StageType for WaterProbe {
    const NAME: &'static str = "WaterProbe";
    const SUMMARY: &'static str =
        "water density percentiles, flow front and (column: true) hydrostatic pressure error per frame, for the report";
    const PARAMS: &'static [ParamDoc] = &[ParamDoc::new("column", "-", "true: the water is a resting column over the whole domain floor; record water_hydrostatic_error")];
}

/// One frame's measurements.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gauges {
    /// Median and 95th percentile of `rho / rho_0` over the water particles.
    pub density_median: f64,
    pub density_p95: f64,
    /// The largest x of the water's particles' far faces above the domain's lower x, m.
    pub front_m: f64,
    /// RMS of `(p - rho_0 g (H - y)) / (rho_0 g H)` over the column's inner particles, with
    /// `H` the water's volume at rest density over the floor's area (`None` without
    /// `column` or without inner particles).
    pub hydrostatic_error: Option<f64>,
    /// `|b / (-rho_0 g) - 1|` for the least-squares line `p = p_0 + b y` through the same
    /// particles: whether the column carries its weight, whatever its surface's height and
    /// its pressure's noise.
    pub hydrostatic_slope_error: Option<f64>,
}

/// Measures the water of a state. `x`, `mass` (kg), `rho` (kg/m^3) and `p` (Pa) are the
/// water particles'; the domain is `[lo, hi]`, gravity `g` (m/s^2) along -y.
pub fn gauges(
    x: &[Vec3],
    mass: &[f32],
    rho: &[f32],
    p: &[f32],
    (lo, hi): (Vec3, Vec3),
    g: f64,
    column: bool,
) -> Option<Gauges> {
    if x.is_empty() {
        return None;
    }
    let mut r: Vec<f64> = rho.iter().map(|&r| r as f64 / RHO_WATER).collect();
    r.sort_by(f64::total_cmp);
    let at = |q: f64| r[((r.len() - 1) as f64 * q).round() as usize];
    let spacing = water_spacing(mass.iter().copied()) as f64;
    let front = x.iter().fold(f64::MIN, |a, p| a.max(p.x as f64)) - lo.x as f64 + 0.5 * spacing;
    let (mut hydrostatic_error, mut hydrostatic_slope_error) = (None, None);
    if column {
        let area = ((hi.x - lo.x) as f64) * ((hi.z - lo.z) as f64);
        let height = mass.iter().map(|&m| m as f64).sum::<f64>() / RHO_WATER / area;
        let scale = RHO_WATER * g * height;
        let margin = 2.5 * spacing;
        let inner: Vec<(f64, f64)> = x
            .iter()
            .zip(p)
            .map(|(xi, &pi)| ((xi.y - lo.y) as f64, pi as f64, xi))
            .filter(|&(y, _, xi)| {
                let side = ((xi.x - lo.x) as f64)
                    .min((hi.x - xi.x) as f64)
                    .min((xi.z - lo.z) as f64)
                    .min((hi.z - xi.z) as f64);
                side > margin && y > 2.0 * spacing && y < height - 2.0 * spacing
            })
            .map(|(y, p, _)| (y, p))
            .collect();
        if !inner.is_empty() {
            let k = inner.len() as f64;
            let sq: f64 = inner
                .iter()
                .map(|&(y, p)| ((p - RHO_WATER * g * (height - y)) / scale).powi(2))
                .sum();
            hydrostatic_error = Some((sq / k).sqrt());
            let (my, mp) = (
                inner.iter().map(|q| q.0).sum::<f64>() / k,
                inner.iter().map(|q| q.1).sum::<f64>() / k,
            );
            let syy: f64 = inner.iter().map(|q| (q.0 - my).powi(2)).sum();
            if syy > 0.0 {
                let b = inner.iter().map(|q| (q.0 - my) * (q.1 - mp)).sum::<f64>() / syy;
                hydrostatic_slope_error = Some((b / (-RHO_WATER * g) - 1.0).abs());
            }
        }
    }
    Some(Gauges {
        density_median: at(0.5),
        density_p95: at(0.95),
        front_m: front,
        hydrostatic_error,
        hydrostatic_slope_error,
    })
}

#[typetag::serde]
impl Stage for WaterProbe {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .output("report")
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS, &DENSITY, &PRESSURE])
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let g = {
            let phase = ctx.read(&PHASE)?;
            let (pos, mass, rho, p) = (
                ctx.read(&POSITION)?,
                ctx.read(&MASS)?,
                ctx.read(&DENSITY)?,
                ctx.read(&PRESSURE)?,
            );
            let w = water_indices(&phase);
            let pick = |c: &[f32]| w.iter().map(|&i| c[i as usize]).collect::<Vec<f32>>();
            let x: Vec<Vec3> = w.iter().map(|&i| pos[i as usize]).collect();
            let scene = ctx.world();
            gauges(
                &x,
                &pick(&mass),
                &pick(&rho),
                &pick(&p),
                (scene.domain.min, scene.domain.max),
                scene.gravity.length() as f64,
                self.column,
            )
        };
        if let Some(g) = g {
            ctx.record("water_density_median", g.density_median);
            ctx.record("water_density_p95", g.density_p95);
            ctx.record("water_compression_p95", g.density_p95 - 1.0);
            ctx.record("water_front_m", g.front_m);
            if let Some(e) = g.hydrostatic_error {
                ctx.record("water_hydrostatic_error", e);
            }
            if let Some(e) = g.hydrostatic_slope_error {
                ctx.record("water_hydrostatic_slope_error", e);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w x 10 x w` column of 1 cm particles filling a `w` cm square floor (H = 10 cm), at
    /// exactly hydrostatic pressure.
    /// Positions, masses, densities, pressures and the domain.
    type Column = (Vec<Vec3>, Vec<f32>, Vec<f32>, Vec<f32>, (Vec3, Vec3));

    fn column(w: usize) -> Column {
        let s = 0.01f32;
        let (mut x, mut p) = (vec![], vec![]);
        for j in 0..10 {
            for k in 0..w {
                for i in 0..w {
                    let c = Vec3::new(i as f32 + 0.5, j as f32 + 0.5, k as f32 + 0.5) * s;
                    x.push(c);
                    p.push((1000.0 * 9.81 * (0.1 - c.y as f64)) as f32);
                }
            }
        }
        let n = x.len();
        let side = w as f32 * s;
        let dom = (Vec3::ZERO, Vec3::new(side, 0.2, side));
        (x, vec![1000.0 * s * s * s; n], vec![1000.0f32; n], p, dom)
    }

    #[test]
    fn an_exactly_hydrostatic_column_has_no_error_and_a_squeezed_one_has_its_share() {
        // 4 cells across leave no particle 2.5 spacings from the sides: nothing to measure.
        let (x, m, r, p, dom) = column(4);
        let g = gauges(&x, &m, &r, &p, dom, 9.81, true).unwrap();
        assert_eq!(g.hydrostatic_error, None);
        // 8 across: the middle 2 x 2 columns.
        let (x, m, r, p, dom) = column(8);
        let g = gauges(&x, &m, &r, &p, dom, 9.81, true).unwrap();
        assert!(g.hydrostatic_error.unwrap() < 1e-6, "{g:?}");
        assert!(g.hydrostatic_slope_error.unwrap() < 1e-6, "{g:?}");
        assert!((g.front_m - 0.08).abs() < 1e-6);
        assert_eq!((g.density_median, g.density_p95), (1.0, 1.0));
        // Pressure 10% low everywhere: inner particles at y = 2.5 .. 7.5 cm, depths 7.5 .. 2.5
        // cm of 10, so an RMS of 0.1 d / H over the six layers.
        let low: Vec<f32> = p.iter().map(|p| 0.9 * p).collect();
        let e = gauges(&x, &m, &r, &low, dom, 9.81, true)
            .unwrap()
            .hydrostatic_error
            .unwrap();
        let want = 0.1
            * ([7.5f64, 6.5, 5.5, 4.5, 3.5, 2.5]
                .iter()
                .map(|d| (d / 10.0).powi(2))
                .sum::<f64>()
                / 6.0)
                .sqrt();
        assert!((e - want).abs() < 1e-4, "{e} against {want}");
        // ... and a slope 10% shallow; an offset alone leaves the slope exact.
        let g = gauges(&x, &m, &r, &low, dom, 9.81, true).unwrap();
        assert!(
            (g.hydrostatic_slope_error.unwrap() - 0.1).abs() < 1e-4,
            "{g:?}"
        );
        let offset: Vec<f32> = p.iter().map(|p| p + 30.0).collect();
        let g = gauges(&x, &m, &r, &offset, dom, 9.81, true).unwrap();
        assert!(g.hydrostatic_slope_error.unwrap() < 1e-5, "{g:?}");
        assert!(g.hydrostatic_error.unwrap() > 0.01, "{g:?}");
    }

    #[test]
    fn the_density_percentiles_and_the_front_follow_the_particles() {
        let x: Vec<Vec3> = (0..100)
            .map(|i| Vec3::new(i as f32 * 0.001, 0.0, 0.0))
            .collect();
        let rho: Vec<f32> = (0..100).map(|i| 1000.0 + i as f32).collect();
        let m = vec![1e-6f32; 100]; // spacing 1 mm
        let g = gauges(
            &x,
            &m,
            &rho,
            &vec![0.0; 100],
            (Vec3::ZERO, Vec3::ONE),
            9.81,
            false,
        )
        .unwrap();
        assert!((g.density_median - 1.0495).abs() < 6e-4, "{g:?}");
        assert!((g.density_p95 - 1.094).abs() < 1e-3, "{g:?}");
        assert!((g.front_m - 0.0995).abs() < 1e-6, "{g:?}");
        assert_eq!(g.hydrostatic_error, None);
        assert_eq!(g.hydrostatic_slope_error, None);
    }

    #[test]
    fn the_experiments_interpolate_and_end_where_the_table_does() {
        assert_eq!(interpolate(&MARTIN_MOYCE_225, 0.5), None);
        let z = interpolate(&MARTIN_MOYCE_225, 1.6080).unwrap();
        assert!((z - 1.883).abs() < 1e-3, "{z}");
    }
}
