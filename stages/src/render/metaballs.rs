//! Water particles drawn as metaballs (paper Sec. 6, after [Kanamori et al. 2008]): the field
//! `F(x) = sum_i (1 - |x - c_i|^2 / R_i^2)^2` over the balls whose support sphere holds x, the
//! surface `F = T`. A ray finds the support spheres it crosses through a BVH, sorts their
//! entry and exit points, and in each stretch between two of them the field along the ray is
//! one polynomial of degree 4; its first root is isolated exactly through the roots of its
//! derivatives (monotone pieces, then bisection), so no thin drop is stepped over.

use icemelt_framework::glam::{DVec3, Vec3};

use crate::render::bvh::{Aabb, Bvh};
use crate::support::constants::RHO_WATER;
use crate::support::fields::WATER;

/// Metaballs with their hierarchy.
#[derive(Clone, Debug, Default)]
pub struct Metaballs {
    /// Centres, m.
    pub centres: Vec<Vec3>,
    /// Support radii R, m.
    pub radii: Vec<f32>,
    /// Iso-level T of the surface, (0, 1).
    pub threshold: f32,
    bvh: Bvh,
}

/// The water particles of a store as drops: centre (m) and the radius of a sphere of the
/// particle's volume (m), in particle order.
pub fn water_drops(phase: &[u32], pos: &[Vec3], mass: &[f32]) -> Vec<(Vec3, f32)> {
    (0..phase.len())
        .filter(|&p| phase[p] == WATER)
        .map(|p| {
            let vol = mass[p] as f64 / RHO_WATER;
            let r = (3.0 * vol / (4.0 * std::f64::consts::PI)).cbrt() as f32;
            (pos[p], r)
        })
        .collect()
}

/// Support radius that gives a lone ball of surface radius `r` at threshold `t`.
pub fn support_radius(r: f32, t: f32) -> f32 {
    r / (1.0 - t.sqrt()).sqrt()
}

/// Value of a polynomial (coefficients lowest first) at `t`.
fn eval(p: &[f64], t: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, &c| acc * t + c)
}

/// Roots of `p` in `[a, b]`, ascending: the derivative's roots split `[a, b]` into monotone
/// pieces, each bisected where its ends differ in sign.
pub fn roots_in(p: &[f64], a: f64, b: f64) -> Vec<f64> {
    let deg = p.iter().rposition(|&c| c != 0.0).unwrap_or(0);
    if deg == 0 {
        return vec![];
    }
    if deg == 1 {
        let t = -p[0] / p[1];
        return if (a..=b).contains(&t) {
            vec![t]
        } else {
            vec![]
        };
    }
    let dp: Vec<f64> = (1..=deg).map(|k| k as f64 * p[k]).collect();
    let mut knots = vec![a];
    knots.extend(roots_in(&dp, a, b));
    knots.push(b);
    let mut out = vec![];
    for w in knots.windows(2) {
        let (mut lo, mut hi) = (w[0], w[1]);
        let (flo, fhi) = (eval(p, lo), eval(p, hi));
        if flo == 0.0 {
            if out.last() != Some(&lo) {
                out.push(lo);
            }
            continue;
        }
        if flo.signum() == fhi.signum() {
            continue;
        }
        for _ in 0..80 {
            let m = 0.5 * (lo + hi);
            if eval(p, m).signum() == flo.signum() {
                lo = m;
            } else {
                hi = m;
            }
            if hi - lo <= 1e-13 * (1.0 + hi.abs()) {
                break;
            }
        }
        out.push(0.5 * (lo + hi));
    }
    out
}

impl Metaballs {
    /// Balls at `centres` with support radii `radii`, surface at `threshold`.
    pub fn new(centres: Vec<Vec3>, radii: Vec<f32>, threshold: f32) -> Self {
        let boxes: Vec<Aabb> = centres
            .iter()
            .zip(&radii)
            .map(|(&c, &r)| Aabb {
                min: c - Vec3::splat(r),
                max: c + Vec3::splat(r),
            })
            .collect();
        Metaballs {
            bvh: Bvh::build(&boxes),
            centres,
            radii,
            threshold,
        }
    }

    /// Number of balls.
    pub fn len(&self) -> usize {
        self.centres.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.centres.is_empty()
    }

    /// The field at `x`.
    pub fn field(&self, x: Vec3) -> f32 {
        self.near(x)
            .iter()
            .map(|&i| {
                let (c, r) = (self.centres[i as usize], self.radii[i as usize]);
                let q = 1.0 - x.distance_squared(c) / (r * r);
                q * q
            })
            .sum()
    }

    /// Indices of the balls whose support holds `x`.
    fn near(&self, x: Vec3) -> Vec<u32> {
        let mut near = vec![];
        self.bvh.traverse(x, Vec3::X, -1e-9, 1e-9, |i, _| {
            let (c, r) = (self.centres[i as usize], self.radii[i as usize]);
            if x.distance_squared(c) < r * r {
                near.push(i);
            }
            None
        });
        near
    }

    /// Outward unit normal at `x` (minus the field gradient).
    pub fn normal(&self, x: Vec3) -> Vec3 {
        self.normal_of(x, &self.near(x))
    }

    /// Outward normal at `x` using only the balls in `near` (indices).
    fn normal_of(&self, x: Vec3, near: &[u32]) -> Vec3 {
        let mut g = Vec3::ZERO;
        for &i in near {
            let (c, r) = (self.centres[i as usize], self.radii[i as usize]);
            let q = 1.0 - x.distance_squared(c) / (r * r);
            if q > 0.0 {
                g += 2.0 * q * (-2.0 * (x - c) / (r * r));
            }
        }
        (-g).try_normalize().unwrap_or(Vec3::Y)
    }

    /// The first crossing of the surface by the ray `o + t d` (`d` a unit vector) with `t` in
    /// `(t0, t1)`: its `t` and outward normal. Entering or leaving, whichever comes first.
    pub fn first_hit(&self, o: Vec3, d: Vec3, t0: f32, t1: f32) -> Option<(f32, Vec3)> {
        // Support intervals along the ray.
        let mut spans: Vec<(f64, f64, u32)> = vec![];
        let (od, dd) = (o.as_dvec3(), d.as_dvec3());
        self.bvh.traverse(o, d, t0, t1, |i, _| {
            let c = self.centres[i as usize].as_dvec3();
            let r = self.radii[i as usize] as f64;
            let oc = od - c;
            let b = dd.dot(oc);
            let disc = b * b - (oc.length_squared() - r * r);
            if disc > 0.0 {
                let s = disc.sqrt();
                let (a, e) = ((-b - s).max(t0 as f64), (-b + s).min(t1 as f64));
                if a < e {
                    spans.push((a, e, i));
                }
            }
            None
        });
        if spans.is_empty() {
            return None;
        }
        let mut cuts: Vec<f64> = spans.iter().flat_map(|s| [s.0, s.1]).collect();
        cuts.sort_by(f64::total_cmp);
        cuts.dedup();
        let thr = self.threshold as f64;
        let poly = |active: &[u32]| {
            let mut p = [-thr, 0.0, 0.0, 0.0, 0.0];
            for &i in active {
                let c = self.centres[i as usize].as_dvec3();
                let r2 = (self.radii[i as usize] as f64).powi(2);
                let oc: DVec3 = od - c;
                let (a, b, cc) = (
                    1.0 - oc.length_squared() / r2,
                    -2.0 * dd.dot(oc) / r2,
                    -1.0 / r2,
                );
                p[0] += a * a;
                p[1] += 2.0 * a * b;
                p[2] += b * b + 2.0 * a * cc;
                p[3] += 2.0 * b * cc;
                p[4] += cc * cc;
            }
            p
        };
        let mut active: Vec<u32> = vec![];
        for w in cuts.windows(2) {
            let (a, b) = (w[0], w[1]);
            let m = 0.5 * (a + b);
            active.clear();
            active.extend(spans.iter().filter(|s| s.0 <= m && m <= s.1).map(|s| s.2));
            if active.is_empty() {
                continue;
            }
            let p = poly(&active);
            if let Some(&t) = roots_in(&p, a, b).iter().find(|&&t| t > t0 as f64 + 1e-9) {
                let x = o + d * t as f32;
                return Some((t as f32, self.normal_of(x, &active)));
            }
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn roots_of_a_quartic_with_four_real_roots() {
        // (t - 1)(t - 2)(t - 3)(t - 4) = t^4 - 10 t^3 + 35 t^2 - 50 t + 24.
        let r = roots_in(&[24.0, -50.0, 35.0, -10.0, 1.0], 0.0, 5.0);
        assert_eq!(r.len(), 4);
        for (a, b) in r.iter().zip([1.0, 2.0, 3.0, 4.0]) {
            assert!((a - b).abs() < 1e-9, "{r:?}");
        }
    }

    #[test]
    fn a_lone_ball_is_a_sphere_of_the_chosen_radius() {
        let t = 0.5;
        let m = Metaballs::new(vec![Vec3::ZERO], vec![support_radius(0.3, t)], t);
        let (hit, n) = m
            .first_hit(Vec3::new(0.0, 0.0, 5.0), -Vec3::Z, 0.0, 10.0)
            .unwrap();
        assert!((hit - 4.7).abs() < 1e-5, "{hit}");
        assert!(n.distance(Vec3::Z) < 1e-4);
        // From inside, the first crossing is the way out.
        let (out, n) = m.first_hit(Vec3::ZERO, Vec3::X, 0.0, 10.0).unwrap();
        assert!((out - 0.3).abs() < 1e-5 && n.distance(Vec3::X) < 1e-4);
        assert!(m
            .first_hit(Vec3::new(0.31, 0.0, 5.0), -Vec3::Z, 0.0, 10.0)
            .is_none());
    }
}
