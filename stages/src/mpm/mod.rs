//! The third melting strategy: thermomechanical MPM after Stomakhin et al., *Augmented MPM for
//! phase-change and varied materials* (TOG 33(4), 2014), with the moving least squares
//! transfers of Hu et al. (TOG 37(4), 2018). The ice is not on a lattice: its particles carry
//! a deformation gradient and move as an elastic solid; the melt carries a volume ratio `J`
//! and moves as a weakly compressible fluid; both share one background grid.
//!
//! - [`seed::MpmSeed`] fills the scene's objects with ice particles (setup);
//! - [`motion::MpmMotion`] moves ice and water: particle-to-grid, grid forces and boundaries,
//!   grid-to-particle (Eq. 1-3 of the module doc there);
//! - [`heat::MpmHeat`] solves the heat equation on the grid, implicitly, with the air's
//!   exchange at the grid's exposed faces, and carries a latent-heat buffer per particle so
//!   that ice melts and water freezes.
//!
//! The grid is the quadratic B-spline grid of cell `dx` over the domain, padded by two cells;
//! `dx` is `particles_per_cell` particle spacings. Each transfer is a gather: particles are
//! binned by the lowest node of their stencil, and each node sums over the 27 bins that can
//! reach it in a fixed order, so a run is the same on any thread count.

pub mod heat;
pub mod motion;
pub mod seed;
#[cfg(test)]
mod tests;

use icemelt_framework::glam::{Mat3, Vec3};
use icemelt_framework::{Activity, Field, StageCtx, StageError};
use rayon::prelude::*;

use crate::support::constants::RHO_WATER;
use crate::support::fields::ICE;

/// First column of the deformation gradient F of an MPM ice particle (identity at rest).
pub const DEFORMATION_X: Field<Vec3> = Field::vec3(
    "mpm_f_x",
    "-",
    "MPM ice: first column of the deformation gradient F",
);
/// Second column of F.
pub const DEFORMATION_Y: Field<Vec3> = Field::vec3(
    "mpm_f_y",
    "-",
    "MPM ice: second column of the deformation gradient F",
);
/// Third column of F.
pub const DEFORMATION_Z: Field<Vec3> = Field::vec3(
    "mpm_f_z",
    "-",
    "MPM ice: third column of the deformation gradient F",
);
/// First column of the affine velocity C (APIC / MLS-MPM), 1/s.
pub const AFFINE_X: Field<Vec3> = Field::vec3(
    "mpm_c_x",
    "1/s",
    "MPM: first column of the affine velocity C",
);
/// Second column of C, 1/s.
pub const AFFINE_Y: Field<Vec3> = Field::vec3(
    "mpm_c_y",
    "1/s",
    "MPM: second column of the affine velocity C",
);
/// Third column of C, 1/s.
pub const AFFINE_Z: Field<Vec3> = Field::vec3(
    "mpm_c_z",
    "1/s",
    "MPM: third column of the affine velocity C",
);
/// Volume ratio J = V / V_0 of an MPM water particle (1 at rest density).
pub const VOLUME_RATIO: Field<f32> = Field::f32(
    "mpm_j",
    "-",
    "MPM water: volume ratio J = V / V0 (density rho_water / J)",
    1.0,
);

/// Plastic volume ratio `J_P = det F_P` of an MPM ice particle (1: no plastic flow), with
/// `MpmMotion.plasticity: Snow`.
pub const PLASTIC_J: Field<f32> = Field::f32(
    "mpm_jp",
    "-",
    "MPM ice: plastic volume ratio J_P = det F_P (1: no plastic flow)",
    1.0,
);

/// An MPM stage's activity: it skips a store without particles.
pub fn when_particles(ctx: &StageCtx<'_>) -> Activity {
    if ctx.is_empty() {
        Activity::Skip("no particles")
    } else {
        Activity::Run
    }
}

/// The 3 x 3 matrices held as three column fields (`F` or `C`); an all-zero matrix (a
/// particle laid down without one) reads as `empty`.
pub fn read_columns(
    ctx: &StageCtx<'_>,
    cols: [&Field<Vec3>; 3],
    empty: Mat3,
) -> Result<Vec<Mat3>, StageError> {
    let (a, b, c) = (ctx.read(cols[0])?, ctx.read(cols[1])?, ctx.read(cols[2])?);
    Ok((0..a.len())
        .map(|p| {
            let m = Mat3::from_cols(a[p], b[p], c[p]);
            if m == Mat3::ZERO {
                empty
            } else {
                m
            }
        })
        .collect())
}

/// Writes `m` into three column fields.
pub fn write_columns(
    ctx: &mut StageCtx<'_>,
    cols: [&Field<Vec3>; 3],
    m: &[Mat3],
) -> Result<(), StageError> {
    let (mut a, mut b, mut c) = (
        ctx.write(cols[0])?,
        ctx.write(cols[1])?,
        ctx.write(cols[2])?,
    );
    for (p, m) in m.iter().enumerate() {
        (a[p], b[p], c[p]) = (m.x_axis, m.y_axis, m.z_axis);
    }
    Ok(())
}

/// The deformation gradient's columns.
pub const DEFORMATION: [&Field<Vec3>; 3] = [&DEFORMATION_X, &DEFORMATION_Y, &DEFORMATION_Z];
/// The affine velocity's columns.
pub const AFFINE: [&Field<Vec3>; 3] = [&AFFINE_X, &AFFINE_Y, &AFFINE_Z];

/// A particle's rest volume, m^3: its mass over its phase's density.
pub fn rest_volume(mass: f32, phase: u32, ice_density: f32) -> f32 {
    if phase == ICE {
        mass / ice_density
    } else {
        mass / RHO_WATER as f32
    }
}

/// The particles' spacing, m: the edge of the cube the largest rest volume fills.
pub fn spacing(volumes: impl IntoIterator<Item = f32>) -> f32 {
    volumes.into_iter().fold(0.0f32, f32::max).cbrt()
}

/// The background grid: nodes at `lo + (i, j, k) dx`, `n` per axis.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Grid {
    /// The first node, m.
    pub lo: Vec3,
    /// Cell size, m.
    pub dx: f32,
    /// Nodes per axis.
    pub n: [usize; 3],
}

impl Grid {
    /// The grid of cell `dx` over the box `[min, max]`, padded by two cells on every side.
    pub fn over(min: Vec3, max: Vec3, dx: f32) -> Grid {
        let lo = min - Vec3::splat(2.0 * dx);
        let cells = ((max - min) / dx).ceil();
        let n = [cells.x, cells.y, cells.z].map(|c| c as usize + 5);
        Grid { lo, dx, n }
    }

    /// Nodes in all.
    pub fn len(&self) -> usize {
        self.n[0] * self.n[1] * self.n[2]
    }

    /// Whether the grid has no nodes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index of node `(i, j, k)` (x fastest).
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.n[0] * (j + self.n[1] * k)
    }

    /// The position of node `(i, j, k)`, m.
    #[inline]
    pub fn node(&self, i: usize, j: usize, k: usize) -> Vec3 {
        self.lo + Vec3::new(i as f32, j as f32, k as f32) * self.dx
    }

    /// The quadratic B-spline stencil of a point inside the grid.
    #[inline]
    pub fn stencil(&self, x: Vec3) -> Stencil {
        let u = (x - self.lo) / self.dx;
        let base = (u - Vec3::splat(0.5)).floor();
        let f = u - base;
        // Quadratic B-spline weights at distances f, f - 1, f - 2 from the three nodes.
        let w = |f: f32| {
            [
                0.5 * (1.5 - f).powi(2),
                0.75 - (f - 1.0).powi(2),
                0.5 * (f - 0.5).powi(2),
            ]
        };
        let clamp = |b: f32, n: usize| (b.max(0.0) as usize).min(n - 3);
        Stencil {
            base: [
                clamp(base.x, self.n[0]),
                clamp(base.y, self.n[1]),
                clamp(base.z, self.n[2]),
            ],
            w: [w(f.x), w(f.y), w(f.z)],
        }
    }
}

/// A particle's stencil: its lowest node and the weights along each axis.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Stencil {
    /// Lowest node of the 3 x 3 x 3.
    pub base: [usize; 3],
    /// Weights of the three nodes per axis.
    pub w: [[f32; 3]; 3],
}

impl Stencil {
    /// The weight of the node `(a, b, c)` of the stencil (each 0..3).
    #[inline]
    pub fn weight(&self, a: usize, b: usize, c: usize) -> f32 {
        self.w[0][a] * self.w[1][b] * self.w[2][c]
    }
}

/// Particles binned by the lowest node of their stencil, in particle order within a bin.
pub struct Bins {
    /// Start of each node's bin in `order` (one more than the nodes).
    pub start: Vec<u32>,
    /// Particle indices, bin after bin.
    pub order: Vec<u32>,
    /// The lowest and highest node any stencil touches, per axis.
    pub range: ([usize; 3], [usize; 3]),
}

impl Bins {
    /// Bins the stencils `s` on `grid` (a counting sort: deterministic).
    pub fn build(grid: &Grid, s: &[Stencil]) -> Bins {
        let mut start = vec![0u32; grid.len() + 1];
        let (mut lo, mut hi) = ([usize::MAX; 3], [0usize; 3]);
        for st in s {
            let [i, j, k] = st.base;
            start[grid.index(i, j, k) + 1] += 1;
            for a in 0..3 {
                lo[a] = lo[a].min(st.base[a]);
                hi[a] = hi[a].max(st.base[a] + 2);
            }
        }
        for c in 1..start.len() {
            start[c] += start[c - 1];
        }
        let mut fill = start.clone();
        let mut order = vec![0u32; s.len()];
        for (p, st) in s.iter().enumerate() {
            let [i, j, k] = st.base;
            let c = grid.index(i, j, k);
            order[fill[c] as usize] = p as u32;
            fill[c] += 1;
        }
        if s.is_empty() {
            (lo, hi) = ([0; 3], [0; 3]);
        }
        Bins {
            start,
            order,
            range: (lo, hi),
        }
    }

    /// The nodes of the range, as (i, j, k), z slowest.
    pub fn nodes(&self) -> Vec<[usize; 3]> {
        let (lo, hi) = self.range;
        let mut out = Vec::new();
        for k in lo[2]..=hi[2] {
            for j in lo[1]..=hi[1] {
                for i in lo[0]..=hi[0] {
                    out.push([i, j, k]);
                }
            }
        }
        out
    }

    /// For each node of [`Bins::nodes`], `f` folded over the particles whose stencil covers it,
    /// with the particle's index and its stencil's weight there, in a fixed order (bins from
    /// the lowest, particles in store order): a deterministic gather, in parallel over nodes.
    pub fn gather<T, F>(&self, grid: &Grid, s: &[Stencil], zero: T, f: F) -> Vec<T>
    where
        T: Clone + Send + Sync,
        F: Fn(&mut T, usize, f32, Vec3) + Sync,
    {
        let nodes = self.nodes();
        nodes
            .par_iter()
            .with_min_len(64)
            .map(|&[i, j, k]| {
                let mut acc = zero.clone();
                let xi = grid.node(i, j, k);
                for c in 0..3 {
                    let Some(bk) = k.checked_sub(c) else { continue };
                    for b in 0..3 {
                        let Some(bj) = j.checked_sub(b) else { continue };
                        for a in 0..3 {
                            let Some(bi) = i.checked_sub(a) else { continue };
                            let cell = grid.index(bi, bj, bk);
                            let (p0, p1) = (self.start[cell], self.start[cell + 1]);
                            for &p in &self.order[p0 as usize..p1 as usize] {
                                let w = s[p as usize].weight(a, b, c);
                                f(&mut acc, p as usize, w, xi);
                            }
                        }
                    }
                }
                acc
            })
            .collect()
    }

    /// The index into [`Bins::nodes`] of node `(i, j, k)` (inside the range).
    #[inline]
    pub fn local(&self, i: usize, j: usize, k: usize) -> usize {
        let (lo, hi) = self.range;
        let (nx, ny) = (hi[0] - lo[0] + 1, hi[1] - lo[1] + 1);
        (i - lo[0]) + nx * ((j - lo[1]) + ny * (k - lo[2]))
    }
}

/// The rotation of the polar decomposition `F = R S` (Higham's scaled Newton iteration;
/// `F` must be invertible), for the fixed-corotated stress.
pub fn polar_rotation(f: Mat3) -> Mat3 {
    let mut r = f;
    for _ in 0..20 {
        let det = r.determinant();
        if det.abs() < 1e-12 {
            break;
        }
        let inv_t = r.inverse().transpose();
        // Frobenius-norm scaling (Higham 1986).
        let g = ((frob(inv_t) / frob(r)) as f64).sqrt() as f32;
        let next = (r * g + inv_t * (1.0 / g)) * 0.5;
        let change = frob(next - r);
        r = next;
        if change < 1e-6 {
            break;
        }
    }
    r
}

fn frob(m: Mat3) -> f32 {
    (m.x_axis.length_squared() + m.y_axis.length_squared() + m.z_axis.length_squared()).sqrt()
}

/// The singular value decomposition `F = U diag(sigma) V^T` of a 3 x 3 matrix, with `U` and
/// `V` rotations (a reflection goes into the smallest singular value's sign, as the
/// fixed-corotated model expects): the eigenvectors of `F^T F` by cyclic Jacobi sweeps in f64,
/// then `U = F V diag(sigma)^-1`, completed to a rotation where a singular value vanishes.
pub fn svd3(f: Mat3) -> (Mat3, Vec3, Mat3) {
    let fd = f.as_dmat3();
    let mut a = fd.transpose() * fd;
    let mut v = icemelt_framework::glam::DMat3::IDENTITY;
    for _ in 0..12 {
        let off = a.x_axis.y.powi(2) + a.x_axis.z.powi(2) + a.y_axis.z.powi(2);
        if off < 1e-30 * (a.x_axis.x.powi(2) + a.y_axis.y.powi(2) + a.z_axis.z.powi(2)) {
            break;
        }
        for (p, q) in [(0usize, 1usize), (0, 2), (1, 2)] {
            let apq = a.col(q)[p];
            if apq.abs() < 1e-300 {
                continue;
            }
            let (app, aqq) = (a.col(p)[p], a.col(q)[q]);
            let theta = (aqq - app) / (2.0 * apq);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let t = if theta == 0.0 { 1.0 } else { t };
            let c = 1.0 / (t * t + 1.0).sqrt();
            let sn = t * c;
            let mut r = icemelt_framework::glam::DMat3::IDENTITY;
            r.col_mut(p)[p] = c;
            r.col_mut(q)[q] = c;
            r.col_mut(q)[p] = sn;
            r.col_mut(p)[q] = -sn;
            a = r.transpose() * a * r;
            v *= r;
        }
    }
    // Singular values in descending order.
    let mut order = [0usize, 1, 2];
    let eig = [a.x_axis.x, a.y_axis.y, a.z_axis.z];
    order.sort_by(|&i, &j| eig[j].total_cmp(&eig[i]));
    let mut vs = icemelt_framework::glam::DMat3::from_cols(
        v.col(order[0]),
        v.col(order[1]),
        v.col(order[2]),
    );
    if vs.determinant() < 0.0 {
        vs.z_axis = -vs.z_axis;
    }
    let mut sigma = [0.0f64; 3];
    let mut u = icemelt_framework::glam::DMat3::ZERO;
    for (k, s) in sigma.iter_mut().enumerate() {
        let fv = fd * vs.col(k);
        *s = fv.length();
        *u.col_mut(k) = if *s > 1e-12 { fv / *s } else { fv };
    }
    // Where a singular value vanishes, complete U from the others.
    if sigma[2] <= 1e-12 {
        u.z_axis = u.x_axis.cross(u.y_axis).normalize_or_zero();
    }
    if u.determinant() < 0.0 {
        u.z_axis = -u.z_axis;
        sigma[2] = -sigma[2];
    }
    (
        u.as_mat3(),
        Vec3::new(sigma[0] as f32, sigma[1] as f32, sigma[2] as f32),
        vs.as_mat3(),
    )
}
