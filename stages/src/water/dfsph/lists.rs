//! The neighbour lists of one substep: each water particle's fluid partners and boundary
//! samples within the support, built in fixed-size chunks so that they do not depend on the
//! thread count.

use super::{Boundary, Cubic};
use crate::water::neighbours::Grid;
use icemelt_framework::glam::Vec3;
use rayon::prelude::*;

/// A neighbour within the support: its index, the kernel and its gradient at it.
#[derive(Clone, Copy)]
pub(super) struct Pair {
    pub(super) j: u32,
    pub(super) w: f32,
    pub(super) g: Vec3,
}

/// One chunk's lists: fluid partners and their ends, boundary partners and their ends.
type ChunkLists = (Vec<Pair>, Vec<u32>, Vec<Pair>, Vec<u32>);

/// Each particle's neighbours within h, one particle's after another.
#[derive(Default)]
pub(super) struct Lists {
    /// Fluid partners.
    pub(super) fluid: Vec<Pair>,
    /// End of each particle's fluid list.
    pub(super) fluid_end: Vec<u32>,
    /// Boundary-sample partners.
    pub(super) wall: Vec<Pair>,
    /// End of each particle's boundary list.
    pub(super) wall_end: Vec<u32>,
}

impl Lists {
    /// Particles per parallel chunk of the list build.
    const CHUNK: usize = 256;

    pub(super) fn fluid_of(&self, i: usize) -> &[Pair] {
        &self.fluid[Self::span(&self.fluid_end, i)]
    }
    pub(super) fn wall_of(&self, i: usize) -> &[Pair] {
        &self.wall[Self::span(&self.wall_end, i)]
    }
    /// Particle `i`'s entries in a list whose particles end at `ends`.
    #[inline]
    fn span(ends: &[u32], i: usize) -> std::ops::Range<usize> {
        let a = if i == 0 { 0 } else { ends[i - 1] as usize };
        a..ends[i] as usize
    }

    /// The lists of the particles at `x` against themselves (grid `grid`) and the boundary
    /// samples, built in parallel chunks and joined in particle order (the same on any
    /// thread count).
    pub(super) fn build(x: &[Vec3], grid: &Grid, b: &Boundary, kernel: Cubic) -> Lists {
        let n = x.len();
        let h2 = kernel.h * kernel.h;
        let near = |p: Pair, d: Vec3, out: &mut Vec<Pair>| {
            let r2 = d.length_squared();
            if r2 < h2 {
                let (w, g) = kernel.w_grad(d, r2.sqrt());
                out.push(Pair { w, g, ..p });
            }
        };
        let parts: Vec<ChunkLists> = (0..n.div_ceil(Self::CHUNK))
            .into_par_iter()
            .map(|c| {
                let range = c * Self::CHUNK..((c + 1) * Self::CHUNK).min(n);
                let (mut fl, mut fe) = (Vec::with_capacity(range.len() * 40), vec![]);
                let (mut wl, mut we) = (vec![], vec![]);
                for i in range {
                    let xi = x[i];
                    for run in grid.rows2(xi) {
                        for &j in &grid.sorted[run] {
                            if j as usize != i {
                                let p = Pair {
                                    j,
                                    w: 0.0,
                                    g: Vec3::ZERO,
                                };
                                near(p, xi - x[j as usize], &mut fl);
                            }
                        }
                    }
                    fe.push(fl.len() as u32);
                    if !b.x.is_empty() {
                        for run in b.grid.rows2(xi) {
                            for &k in &b.grid.sorted[run] {
                                let p = Pair {
                                    j: k,
                                    w: 0.0,
                                    g: Vec3::ZERO,
                                };
                                near(p, xi - b.x[k as usize], &mut wl);
                            }
                        }
                    }
                    we.push(wl.len() as u32);
                }
                (fl, fe, wl, we)
            })
            .collect();
        let mut lists = Lists::default();
        for (fl, fe, wl, we) in parts {
            let (f0, w0) = (lists.fluid.len() as u32, lists.wall.len() as u32);
            lists.fluid.extend(fl);
            lists.fluid_end.extend(fe.iter().map(|e| e + f0));
            lists.wall.extend(wl);
            lists.wall_end.extend(we.iter().map(|e| e + w0));
        }
        lists
    }
}
