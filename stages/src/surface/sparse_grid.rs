//! A scalar field sampled on the corners of a sparse set of grid cubes: what the density
//! field stage hands to marching cubes. Only cubes near the ice are listed (a narrow band), so
//! the meshing follows the surface, not the domain; the values sit in a dense box over the
//! band's extent (4 bytes per grid point of the box), so that a lookup is an index, not a
//! hash.

use icemelt_framework::glam::{IVec3, UVec3, Vec3};
use rayon::prelude::*;

/// Name of the resource holding the ice's density field (Eq. 4).
pub const DENSITY_FIELD: &str = "density_field";

/// Field values at grid points `origin + spacing * (i, j, k)`.
#[derive(Clone, Debug, Default)]
pub struct SparseGrid {
    /// Position of grid point (0, 0, 0), m.
    pub origin: Vec3,
    /// Grid spacing, m.
    pub spacing: f32,
    /// Iso-level of the surface (inside where the value is above it).
    pub iso: f32,
    /// The cubes to polygonise, by their lowest corner, sorted by (z, y, x).
    pub cubes: Vec<IVec3>,
    /// Lowest grid point of the box the values are stored over.
    lo: IVec3,
    /// Grid points of that box along x, y and z.
    dims: UVec3,
    /// Values over the box in (z, y, x) order; NaN where not sampled.
    values: Vec<f32>,
}

impl SparseGrid {
    /// A grid with its cubes and no samples yet, over the box of grid points `lo ..= hi`
    /// (an empty box where `hi < lo` on some axis).
    pub fn new(
        origin: Vec3,
        spacing: f32,
        iso: f32,
        cubes: Vec<IVec3>,
        lo: IVec3,
        hi: IVec3,
    ) -> SparseGrid {
        let dims = (hi - lo + IVec3::ONE).max(IVec3::ZERO).as_uvec3();
        SparseGrid {
            origin,
            spacing,
            iso,
            cubes,
            lo,
            dims,
            values: vec![f32::NAN; (dims.x * dims.y * dims.z) as usize],
        }
    }

    /// A grid with its cubes and the given samples (the box is their extent).
    pub fn from_samples(
        origin: Vec3,
        spacing: f32,
        iso: f32,
        cubes: Vec<IVec3>,
        samples: &[(IVec3, f32)],
    ) -> SparseGrid {
        let lo = samples.iter().fold(IVec3::MAX, |m, s| m.min(s.0));
        let hi = samples.iter().fold(IVec3::MIN, |m, s| m.max(s.0));
        let mut grid = if samples.is_empty() {
            SparseGrid::new(origin, spacing, iso, cubes, IVec3::ZERO, -IVec3::ONE)
        } else {
            SparseGrid::new(origin, spacing, iso, cubes, lo, hi)
        };
        for &(g, v) in samples {
            grid.set(g, v);
        }
        grid
    }

    /// Index of grid point `g` in the box, if it lies in it.
    #[inline]
    fn index(&self, g: IVec3) -> Option<usize> {
        let r = g - self.lo;
        let d = self.dims.as_ivec3();
        if r.x < 0 || r.y < 0 || r.z < 0 || r.x >= d.x || r.y >= d.y || r.z >= d.z {
            return None;
        }
        Some(r.x as usize + d.x as usize * (r.y as usize + d.y as usize * r.z as usize))
    }

    /// Position of grid point `g`, m.
    pub fn point(&self, g: IVec3) -> Vec3 {
        self.origin + g.as_vec3() * self.spacing
    }

    /// The value sampled at grid point `g`, if it was.
    #[inline]
    pub fn get(&self, g: IVec3) -> Option<f32> {
        self.index(g)
            .map(|i| self.values[i])
            .filter(|v| !v.is_nan())
    }

    /// The value at grid point `g` (0 where it was not sampled: no particle near).
    #[inline]
    pub fn value(&self, g: IVec3) -> f32 {
        self.get(g).unwrap_or(0.0)
    }

    /// Samples `v` at grid point `g`, which must lie in the box given to [`SparseGrid::new`]
    /// (panics otherwise: the caller built the box around its points); `v` must not be NaN.
    pub fn set(&mut self, g: IVec3, v: f32) {
        let i = self.index(g).expect("grid point outside the sampled box");
        self.values[i] = v;
    }

    /// The grid points of the box whose entry of `marked` (in the box's (z, y, x) order) is
    /// true, in that order (one z-layer per task).
    pub fn marked_points(&self, marked: &[bool]) -> Vec<IVec3> {
        let (lo, nx, ny) = (self.lo, self.dims.x as usize, self.dims.y as usize);
        if nx * ny == 0 {
            return vec![];
        }
        assert_eq!(marked.len(), self.values.len(), "marks over another box");
        let layers: Vec<Vec<IVec3>> = marked
            .par_chunks(nx * ny)
            .enumerate()
            .map(|(k, m)| {
                let on = m.iter().enumerate().filter(|(_, &on)| on);
                on.map(|(r, _)| lo + IVec3::new((r % nx) as i32, (r / nx) as i32, k as i32))
                    .collect()
            })
            .collect();
        layers.concat()
    }

    /// Hands each row of the box along x to `f`, in parallel: its first grid point, its
    /// entries of `marked` and its values, which `f` sets where marked.
    pub fn sample_rows(&mut self, marked: &[bool], f: impl Fn(IVec3, &[bool], &mut [f32]) + Sync) {
        let (lo, nx, ny) = (self.lo, self.dims.x as usize, self.dims.y as usize);
        if nx == 0 {
            return;
        }
        assert_eq!(marked.len(), self.values.len(), "marks over another box");
        self.values
            .par_chunks_mut(nx)
            .zip(marked.par_chunks(nx))
            .enumerate()
            .for_each(|(row, (out, mark))| {
                let (j, k) = ((row % ny) as i32, (row / ny) as i32);
                f(lo + IVec3::new(0, j, k), mark, out);
            });
    }

    /// Hands each z-layer of the box to `f`, in parallel: its index from the box's lowest
    /// layer and its values in (y, x) order, which `f` sets (all of them, none NaN).
    pub fn fill_layers(&mut self, f: impl Fn(i32, &mut [f32]) + Sync) {
        let layer = self.dims.x as usize * self.dims.y as usize;
        if layer == 0 {
            return;
        }
        self.values
            .par_chunks_mut(layer)
            .enumerate()
            .for_each(|(k, out)| f(k as i32, out));
    }

    /// Lists as [`SparseGrid::cubes`] every cube of the box whose corners lie on both sides
    /// of the iso-level (unsampled corners count as 0), in (z, y, x) order.
    pub fn list_crossing_cubes(&mut self) {
        let (nx, ny, nz) = (
            self.dims.x as usize,
            self.dims.y as usize,
            self.dims.z as usize,
        );
        if nx < 2 || ny < 2 || nz < 2 {
            self.cubes.clear();
            return;
        }
        let (lo, iso, values) = (self.lo, self.iso, &self.values);
        let layer = nx * ny;
        let layers: Vec<Vec<IVec3>> = (0..nz - 1)
            .into_par_iter()
            .map(|k| {
                let v = |i: usize, j: usize, dk: usize| {
                    let x = values[i + nx * j + layer * (k + dk)];
                    if x.is_nan() {
                        0.0
                    } else {
                        x
                    }
                };
                let mut out = vec![];
                for j in 0..ny - 1 {
                    for i in 0..nx - 1 {
                        let (mut above, mut below) = (false, false);
                        for c in 0..8 {
                            let x = v(i + (c & 1), j + ((c >> 1) & 1), (c >> 2) & 1);
                            if x > iso {
                                above = true;
                            } else {
                                below = true;
                            }
                        }
                        if above && below {
                            out.push(lo + IVec3::new(i as i32, j as i32, k as i32));
                        }
                    }
                }
                out
            })
            .collect();
        self.cubes = layers.concat();
    }

    /// The sampled grid points and their values, in (z, y, x) order.
    pub fn samples(&self) -> impl Iterator<Item = (IVec3, f32)> + '_ {
        let (nx, ny) = (self.dims.x as usize, self.dims.y as usize);
        self.values
            .iter()
            .enumerate()
            .filter(|(_, v)| !v.is_nan())
            .map(move |(i, &v)| {
                let r = IVec3::new(
                    (i % nx) as i32,
                    ((i / nx) % ny) as i32,
                    (i / (nx * ny)) as i32,
                );
                (self.lo + r, v)
            })
    }

    /// Number of sampled grid points.
    pub fn sample_count(&self) -> usize {
        self.values.iter().filter(|v| !v.is_nan()).count()
    }

    /// Gradient at grid point `g` by central differences (one-sided where a neighbour is
    /// missing), per m.
    pub fn gradient(&self, g: IVec3) -> Vec3 {
        let mut out = Vec3::ZERO;
        for axis in 0..3 {
            let e = IVec3::AXES[axis];
            let (lo, hi) = (self.get(g - e), self.get(g + e));
            let here = self.value(g);
            out[axis] = match (lo, hi) {
                (Some(a), Some(b)) => (b - a) / (2.0 * self.spacing),
                (None, Some(b)) => (b - here) / self.spacing,
                (Some(a), None) => (here - a) / self.spacing,
                (None, None) => 0.0,
            };
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn samples_come_back_where_they_were_set_and_nowhere_else() {
        let pts = [
            (IVec3::new(-2, 3, 1), 0.5),
            (IVec3::new(4, -1, 2), 1.5),
            (IVec3::new(0, 0, 0), 0.0),
        ];
        let g = SparseGrid::from_samples(Vec3::ZERO, 1.0, 0.5, vec![], &pts);
        let mut got: Vec<_> = g.samples().collect();
        got.sort_by_key(|(p, _)| (p.z, p.y, p.x));
        let mut want = pts.to_vec();
        want.sort_by_key(|(p, _)| (p.z, p.y, p.x));
        assert_eq!(got, want);
        assert_eq!(g.sample_count(), 3);
        assert_eq!(
            g.get(IVec3::new(1, 1, 1)),
            None,
            "inside the box, not sampled"
        );
        assert_eq!(g.get(IVec3::new(9, 0, 0)), None, "outside the box");
        assert_eq!(g.value(IVec3::new(9, 0, 0)), 0.0);
        assert_eq!(g.get(IVec3::new(4, -1, 2)), Some(1.5));
        let empty = SparseGrid::from_samples(Vec3::ZERO, 1.0, 0.5, vec![], &[]);
        assert_eq!((empty.sample_count(), empty.value(IVec3::ZERO)), (0, 0.0));
    }

    #[test]
    fn marked_rows_are_sampled_with_their_own_coordinates() {
        let (lo, hi) = (IVec3::new(-1, 2, 5), IVec3::new(3, 4, 6));
        let mut g = SparseGrid::new(Vec3::ZERO, 1.0, 0.5, vec![], lo, hi);
        let n = 5 * 3 * 2;
        let marked: Vec<bool> = (0..n).map(|i| i % 3 == 0).collect();
        g.sample_rows(&marked, |first, mark, out| {
            for (i, (o, &m)) in out.iter_mut().zip(mark).enumerate() {
                if m {
                    let p = first + IVec3::new(i as i32, 0, 0);
                    *o = (p.x + 10 * p.y + 100 * p.z) as f32;
                }
            }
        });
        assert_eq!(g.sample_count(), n / 3);
        let points = g.marked_points(&marked);
        assert_eq!(points, g.samples().map(|(p, _)| p).collect::<Vec<_>>());
        for (p, v) in g.samples() {
            assert_eq!(v, (p.x + 10 * p.y + 100 * p.z) as f32);
        }
    }
}
