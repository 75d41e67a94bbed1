//! The calibrated volume function f(X) (paper Appendix): the fraction of a voxel's volume an ice
//! particle contributes, tabulated per number of open faces from placed test particles, and
//! cached per (radius, theta).

/// f(X) calibrated on the lattice ([`VolumeFunction::Calibrated`](super::VolumeFunction::Calibrated)) for the three places a
/// particle holds on a voxel solid's surface, told apart by its open faces: in a face (1), on
/// an edge (2), at a corner (3). For each, the volume inside the isosurface near the particle
/// is counted on a fine sample grid with the particle at weight f (in a face: its whole layer;
/// on an edge: its whole row) and every particle behind it full, and f is chosen so that this
/// volume is linear in X, from the particle gone (f = 0) to full (f = 1).
#[derive(Clone, Debug, PartialEq)]
pub struct CalibratedTable {
    /// Per place (open faces - 1), f at X / V_init = i * STEP.
    f: [Vec<f32>; 3],
}

impl CalibratedTable {
    /// Table step in X / V_init.
    const STEP: f64 = 1.0 / 64.0;
    /// Largest X / V_init tabulated (f is held beyond).
    const X_MAX: f64 = 2.0;
    /// Sample points per voxel spacing along each axis.
    const SAMPLES: usize = 16;

    /// The table for h = `radius` voxels and iso-level `theta`.
    pub fn new(radius: f32, theta: f32) -> CalibratedTable {
        let place = |open| Self::place(open, radius as f64, theta as f64);
        CalibratedTable {
            f: [place(1), place(2), place(3)],
        }
    }

    /// f for a particle of `x_ratio = X / V_init` with `open` (1..=3) open faces.
    pub fn f(&self, open: u32, x_ratio: f32) -> f32 {
        let t = &self.f[(open.clamp(1, 3) - 1) as usize];
        let u = (x_ratio.max(0.0) / Self::STEP as f32).min((t.len() - 1) as f32);
        let i = (u as usize).min(t.len() - 2);
        let w = u - i as f32;
        t[i] * (1.0 - w) + t[i + 1] * w
    }

    /// The table of one place: its first `open` axes point out of the solid (+ side).
    fn place(open: usize, radius: f64, theta: f64) -> Vec<f32> {
        let th2 = theta * theta;
        // Samples: one period [-0.5, 0.5) along a closed axis (the varying particles repeat
        // along it); from inside the solid to beyond the particle's reach along an open one.
        let s = Self::SAMPLES as f64;
        let axis = |a: usize| -> Vec<f64> {
            let (lo, hi) = if a < open {
                (-1.5, radius + 0.5)
            } else {
                (-0.5, 0.5)
            };
            let n = ((hi - lo) * s).round() as usize;
            (0..n).map(|i| lo + (i as f64 + 0.5) / s).collect()
        };
        let (ax, ay, az) = (axis(0), axis(1), axis(2));
        // Each sample is inside for f above sqrt((theta^2 - A) / B): A from the full
        // particles, B from the varying ones at unit weight (those with every open axis at 0).
        let r = radius;
        let mut thresholds = Vec::with_capacity(ax.len() * ay.len() * az.len());
        let near = |a: usize, x: f64| {
            let (lo, hi) = ((x - r).ceil() as i32, (x + r).floor() as i32);
            if a < open {
                lo..=hi.min(0)
            } else {
                lo..=hi
            }
        };
        for &z in &az {
            for &y in &ay {
                for &x in &ax {
                    let (mut fixed, mut varying) = (0.0, 0.0);
                    for k in near(2, z) {
                        for j in near(1, y) {
                            for i in near(0, x) {
                                let c = [i, j, k];
                                let d2 = (x - i as f64).powi(2)
                                    + (y - j as f64).powi(2)
                                    + (z - k as f64).powi(2);
                                if d2 < r * r {
                                    let w = (1.0 - d2.sqrt() / r).powi(2);
                                    if (0..open).all(|a| c[a] == 0) {
                                        varying += w;
                                    } else {
                                        fixed += w;
                                    }
                                }
                            }
                        }
                    }
                    thresholds.push(if fixed >= th2 {
                        0.0
                    } else if varying > 0.0 {
                        ((th2 - fixed) / varying).sqrt()
                    } else {
                        f64::INFINITY
                    });
                }
            }
        }
        thresholds.sort_by(f64::total_cmp);
        let inside = |f: f64| thresholds.partition_point(|&t| t <= f) as f64;
        let (n0, n1) = (inside(0.0), inside(1.0));
        let finite = thresholds.partition_point(|t| t.is_finite());
        let n = (Self::X_MAX / Self::STEP).round() as usize;
        (0..=n)
            .map(|i| {
                let target = n0 + i as f64 * Self::STEP * (n1 - n0);
                // The f at which the target-th sample comes inside.
                let k = (target.round() as usize).clamp(1, finite.max(1));
                if i == 0 {
                    0.0
                } else {
                    thresholds[k - 1] as f32
                }
            })
            .collect()
    }
}

/// A lazily built [`CalibratedTable`] (not part of the configuration: equal whatever it
/// holds).
#[derive(Clone, Debug, Default)]
pub struct CalibratedCache(std::sync::OnceLock<(f32, f32, CalibratedTable)>);

impl PartialEq for CalibratedCache {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl CalibratedCache {
    /// The table for (radius, theta), built on first use or when they changed.
    pub(super) fn get(&self, radius: f32, theta: f32) -> CalibratedTable {
        match self.0.get() {
            Some((r, t, table)) if *r == radius && *t == theta => table.clone(),
            Some(_) => CalibratedTable::new(radius, theta),
            None => {
                let table = CalibratedTable::new(radius, theta);
                let _ = self.0.set((radius, theta, table.clone()));
                table
            }
        }
    }
}
