//! Divergence-free SPH (Bender & Koschier 2015, 2017) with boundary particles (Akinci et al.
//! 2012): the incompressible pressure model of [`SphFluid`](crate::sph_fluid::SphFluid).
//!
//! Each substep of length `dt` (CFL on the velocity only):
//!
//! 1. densities `rho_i = m_i W(0) + sum_j m_j W_ij + sum_b rho_0 V_b W_ib` (cubic spline of
//!    support `h`) and the factors `a_i = 1 / (|sum_j V_j grad W_ij + sum_b V_b grad W_ib|^2 +
//!    sum_j |V_j grad W_ij|^2)`, with `V_j = m_j / rho_0` and the boundary volumes
//!    `V_b = 1 / sum_k W_bk` (over the boundary samples near b);
//! 2. the divergence solve: Jacobi iterations on `kv_i = max(D rho_i / rho_0, 0) a_i / dt`,
//!    `D rho_i / rho_0 = sum_j V_j (v_i - v_j) . grad W_ij + sum_b V_b v_i . grad W_ib`, each
//!    changing the velocities by `-dt (sum_j V_j (kv_i + kv_j) grad W_ij + sum_b V_b kv_i grad
//!    W_ib)`, until the mean relative density change per step `dt D rho / rho_0` is below the
//!    divergence tolerance;
//! 3. the other accelerations (gravity, what interaction stages left, the Monaghan viscosity
//!    `10 nu sum_j (m_j / rho_j) (v_ij . x_ij) / (|x_ij|^2 + 0.01 h^2) grad W_ij`) and the
//!    predicted velocities;
//! 4. the constant-density solve: the same iterations on `k_i = (max(rho*_i, 1) - 1) a_i /
//!    dt^2` with the predicted density `rho*_i = rho_i / rho_0 + dt D rho_i / rho_0`, until the
//!    mean relative density error is below the density tolerance (two iterations at least;
//!    a particle's compression is removed at most at `CORRECTION_SPEED`, see there);
//! 5. positions `x += dt v`, then the collision guard of the weakly compressible model (no
//!    particle may end inside a wall, a plane or an ice voxel).
//!
//! What it keeps: mass (particles are neither made nor removed), the rest density to the
//! density tolerance (mean over the particles), and momentum in the pair terms (each pair's
//! pressure terms are equal and opposite). Every sum is a gather in a fixed neighbour order,
//! so a run is the same on any thread count.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::Facing;
use icemelt_framework::{StageCtx, StageError};
use rayon::prelude::*;

use crate::constants::RHO_WATER;
use crate::fields::*;
use crate::neighbours::Grid;
use crate::sph_fluid::{record_substeps, DivergenceFree, SphFluid, Walls};

/// The cubic spline kernel of support radius `h` (zero from `r = h` on).
#[derive(Clone, Copy, Debug)]
pub struct Cubic {
    h: f32,
    k: f32,
}

impl Cubic {
    /// The kernel of support radius `h`, m.
    pub fn new(h: f32) -> Self {
        Cubic {
            h,
            k: 8.0 / (std::f32::consts::PI * h * h * h),
        }
    }

    /// W(r), 1/m^3.
    #[inline]
    pub fn w(&self, r: f32) -> f32 {
        let q = r / self.h;
        if q <= 0.5 {
            self.k * (6.0 * q * q * (q - 1.0) + 1.0)
        } else if q <= 1.0 {
            let a = 1.0 - q;
            self.k * 2.0 * a * a * a
        } else {
            0.0
        }
    }

    /// `(W(r), grad W(x))` at offset `x` of length `r` (`r = |x|`, given), as [`Cubic::w`]
    /// and [`Cubic::grad`] compute them (bit for bit), with one square root and one branch.
    #[inline]
    pub fn w_grad(&self, x: Vec3, r: f32) -> (f32, Vec3) {
        let q = r / self.h;
        if q > 1.0 {
            return (0.0, Vec3::ZERO);
        }
        let (w, dw) = if q <= 0.5 {
            (
                self.k * (6.0 * q * q * (q - 1.0) + 1.0),
                self.k * (18.0 * q * q - 12.0 * q) / self.h,
            )
        } else {
            let a = 1.0 - q;
            (self.k * 2.0 * a * a * a, -6.0 * self.k * a * a / self.h)
        };
        if r < 1e-9 * self.h {
            return (w, Vec3::ZERO);
        }
        (w, x * (dw / r))
    }

    /// grad W at offset `x` (from the neighbour to the particle), 1/m^4.
    #[inline]
    pub fn grad(&self, x: Vec3) -> Vec3 {
        let r = x.length();
        let q = r / self.h;
        if r < 1e-9 * self.h || q > 1.0 {
            return Vec3::ZERO;
        }
        let dw = if q <= 0.5 {
            self.k * (18.0 * q * q - 12.0 * q) / self.h
        } else {
            let a = 1.0 - q;
            -6.0 * self.k * a * a / self.h
        };
        x * (dw / r)
    }
}

/// A flat wall (a floor, a ceiling, a domain side) as a volume map: the solid is the half
/// space `n . x < offset`, and its share of a particle's kernel is integrated exactly.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Wall {
    /// Unit normal pointing into the fluid.
    pub n: Vec3,
    /// `n . x` on the wall, m.
    pub offset: f32,
    /// For a horizontal wall of finite extent (a table): its x and z range, m; particles
    /// outside it do not see the wall.
    pub rect: Option<(Vec3, Vec3)>,
}

impl Wall {
    /// Whether a particle at `x` sees the wall (inside a table's rectangle, or any wall
    /// without one).
    #[inline]
    pub fn covers(&self, x: Vec3) -> bool {
        self.rect
            .is_none_or(|(lo, hi)| x.x >= lo.x && x.x <= hi.x && x.z >= lo.z && x.z <= hi.z)
    }

    /// An infinite wall.
    pub fn new(n: Vec3, offset: f32) -> Self {
        Wall {
            n,
            offset,
            rect: None,
        }
    }
}

/// The part of a kernel of unit support that lies beyond a plane at distance q (0..1) from its
/// centre, `phi(q)`, and the area integral over that plane, `a(q) = -phi'(q)`, tabulated.
struct HalfSpace {
    phi: Vec<f32>,
    a: Vec<f32>,
    /// `adh(q)`: the normal component of the adhesion kernel (Akinci et al. 2013, unit
    /// support, without its 0.007) integrated over the half space.
    adh: Vec<f32>,
    /// `(t, n)`: the Monaghan viscosity's kernel factor `u_t^2 W'(u) / (u (u^2 + 0.01))` (and
    /// with `u_n^2`) integrated over the half space (unit support; negative: a drag).
    drag: Vec<(f32, f32)>,
}

impl HalfSpace {
    const N: usize = 1024;

    fn new() -> Self {
        let unit = Cubic::new(1.0);
        // a(q) = 2 pi int_q^1 W(r) r dr, phi(q) = int_q^1 a(z) dz, by the midpoint rule on a
        // fine grid, from q = 1 down.
        let fine = 64 * Self::N;
        let dq = 1.0 / fine as f64;
        let mut a = vec![0.0f64; fine + 1];
        let mut phi = vec![0.0f64; fine + 1];
        for k in (0..fine).rev() {
            let r = (k as f64 + 0.5) * dq;
            a[k] = a[k + 1] + 2.0 * std::f64::consts::PI * unit.w(r as f32) as f64 * r * dq;
        }
        for k in (0..fine).rev() {
            phi[k] = phi[k + 1] + 0.5 * (a[k] + a[k + 1]) * dq;
        }
        // adh(q) = int_q^1 2 pi z G(z) dz with G(z) = int_z^1 g(r) dr (a plane at depth z
        // contributes 2 pi z G(z): rho d rho = r dr and the normal component is z / r).
        let mut big_g = vec![0.0f64; fine + 1];
        for k in (0..fine).rev() {
            let r = (k as f64 + 0.5) * dq;
            big_g[k] = big_g[k + 1] + adhesion_shape(r) * dq;
        }
        let mut adh = vec![0.0f64; fine + 1];
        for k in (0..fine).rev() {
            let z = (k as f64 + 0.5) * dq;
            adh[k] =
                adh[k + 1] + 2.0 * std::f64::consts::PI * z * 0.5 * (big_g[k] + big_g[k + 1]) * dq;
        }
        // drag(q) = int_q^1 dz int_0^sqrt(1 - z^2) 2 pi rho (rho^2 / 2, z^2) W'(u) / (u (u^2 +
        // 0.01)) d rho, coarser (a smooth integrand).
        let unit64 = |u: f64| -> f64 {
            // W'(u) of the unit cubic kernel.
            let k = 8.0 / std::f64::consts::PI;
            if u <= 0.5 {
                k * (18.0 * u * u - 12.0 * u)
            } else if u <= 1.0 {
                -6.0 * k * (1.0 - u) * (1.0 - u)
            } else {
                0.0
            }
        };
        let m = 512usize;
        let dz = 1.0 / m as f64;
        let mut slab = vec![(0.0f64, 0.0f64); m + 1];
        for (k, sl) in slab.iter_mut().enumerate().take(m) {
            let z = (k as f64 + 0.5) * dz;
            let top = (1.0 - z * z).max(0.0).sqrt();
            let dr = top / 256.0;
            let (mut t, mut n) = (0.0, 0.0);
            for l in 0..256 {
                let r = (l as f64 + 0.5) * dr;
                let u = (z * z + r * r).sqrt();
                let f = 2.0 * std::f64::consts::PI * r * unit64(u) / (u * (u * u + 0.01)) * dr;
                t += f * r * r / 2.0;
                n += f * z * z;
            }
            *sl = (t, n);
        }
        let mut drag = vec![(0.0f32, 0.0f32); Self::N + 1];
        let (mut at, mut an) = (0.0f64, 0.0f64);
        let mut k = m;
        for i in (0..=Self::N).rev() {
            let q = i as f64 / Self::N as f64;
            while k > 0 && (k as f64 - 0.5) * dz >= q {
                k -= 1;
                at += slab[k].0 * dz;
                an += slab[k].1 * dz;
            }
            drag[i] = (at as f32, an as f32);
        }
        HalfSpace {
            drag,
            phi: (0..=Self::N).map(|i| phi[i * 64] as f32).collect(),
            a: (0..=Self::N).map(|i| a[i * 64] as f32).collect(),
            adh: (0..=Self::N).map(|i| adh[i * 64] as f32).collect(),
        }
    }

    /// The tables, computed once per process (they depend on nothing: unit support).
    fn shared() -> &'static HalfSpace {
        static TABLES: std::sync::OnceLock<HalfSpace> = std::sync::OnceLock::new();
        TABLES.get_or_init(HalfSpace::new)
    }

    /// drag at q (nearest entry).
    fn drag_at(&self, q: f32) -> (f32, f32) {
        if q >= 1.0 {
            return (0.0, 0.0);
        }
        self.drag[((q.max(0.0) * Self::N as f32) as usize).min(Self::N)]
    }

    /// adh at q, linearly interpolated (as [`HalfSpace::at`]).
    fn adhesion_at(&self, q: f32) -> f32 {
        if q >= 1.0 {
            return 0.0;
        }
        let t = q.max(0.0) * Self::N as f32;
        let i = (t as usize).min(Self::N - 1);
        let f = t - i as f32;
        self.adh[i] + f * (self.adh[i + 1] - self.adh[i])
    }

    /// (phi, a) at q, linearly interpolated; q below 0 reads as 0 (a particle that reached
    /// the wall), above 1 as nothing.
    fn at(&self, q: f32) -> (f32, f32) {
        if q >= 1.0 {
            return (0.0, 0.0);
        }
        let t = q.max(0.0) * Self::N as f32;
        let i = (t as usize).min(Self::N - 1);
        let f = t - i as f32;
        (
            self.phi[i] + f * (self.phi[i + 1] - self.phi[i]),
            self.a[i] + f * (self.a[i + 1] - self.a[i]),
        )
    }
}

/// The half-space tables for a device kernel: for q = i / 1024 (i = 0..=1024), `(phi, a, adh,
/// 0)` then `(drag t, drag n, 0, 0)`, read there as [`HalfSpace`] reads them here.
pub(crate) fn half_space_table() -> Vec<[f32; 4]> {
    let t = HalfSpace::shared();
    (0..=HalfSpace::N)
        .flat_map(|i| {
            [
                [t.phi[i], t.a[i], t.adh[i], 0.0],
                [t.drag[i].0, t.drag[i].1, 0.0, 0.0],
            ]
        })
        .collect()
}

/// The solid around the fluid: flat walls (volume maps) and boundary samples (Akinci et al.
/// 2012) with their volumes (for the ice, each the lattice's [`lattice_volume`]).
pub struct Boundary {
    /// Flat walls.
    pub walls: Vec<Wall>,
    /// Sample positions, m.
    pub x: Vec<Vec3>,
    /// Sample volumes `V_b = 1 / sum_k W_bk`, m^3.
    pub volume: Vec<f32>,
    grid: Grid,
    half: &'static HalfSpace,
}

impl Boundary {
    /// Boundary samples at `x` inside `lo .. hi`, each of volume `volume` (m^3), with the flat
    /// walls `walls`, for a kernel of support `h`.
    pub fn uniform(
        x: Vec<Vec3>,
        volume: f32,
        walls: Vec<Wall>,
        lo: Vec3,
        hi: Vec3,
        h: f32,
    ) -> Self {
        let grid = Grid::build(&x, lo, hi, 0.5 * h);
        Boundary {
            walls,
            volume: vec![volume; x.len()],
            x,
            grid,
            half: HalfSpace::shared(),
        }
    }

    /// Flat walls only.
    pub fn walls(walls: Vec<Wall>) -> Self {
        Boundary {
            walls,
            x: vec![],
            volume: vec![],
            grid: Grid::build(&[], Vec3::ZERO, Vec3::ONE, 1.0),
            half: HalfSpace::shared(),
        }
    }

    /// The walls' share of the kernel at `x` (dimensionless) and its gradient (1/m) for
    /// support `h`. Where two or three walls meet, their half spaces overlap; the share of
    /// the union is taken as `1 - prod (1 - phi_k)` (exact for one wall, and for walls whose
    /// shares are independent), so a corner is not counted twice.
    fn wall_terms(&self, x: Vec3, h: f32) -> (f32, Vec3) {
        let mut parts = [(0.0f32, Vec3::ZERO); 8];
        let mut n = 0;
        for w in &self.walls {
            if !w.covers(x) {
                continue;
            }
            let (p, a) = self.half.at((w.n.dot(x) - w.offset) / h);
            if p > 0.0 && n < parts.len() {
                parts[n] = (p, -w.n * (a / h));
                n += 1;
            }
        }
        let parts = &parts[..n];
        let keep: f32 = parts.iter().map(|(p, _)| 1.0 - p).product();
        let mut grad = Vec3::ZERO;
        for (k, (_, g)) in parts.iter().enumerate() {
            let others: f32 = parts
                .iter()
                .enumerate()
                .filter(|(l, _)| *l != k)
                .map(|(_, (p, _))| 1.0 - p)
                .product();
            grad += *g * others;
        }
        (1.0 - keep, grad)
    }

    /// The flat walls' share of the Monaghan viscosity on a particle at `x` moving at `v` (the
    /// walls at rest), per unit of `10 nu` (m/s^2 per m^2/s): the viscosity's sum over the
    /// wall's half space as a continuum, `(T_t v_t + T_n v_n) / h^2`.
    fn wall_drag(&self, x: Vec3, v: Vec3, h: f32) -> Vec3 {
        let mut a = Vec3::ZERO;
        for w in &self.walls {
            if !w.covers(x) {
                continue;
            }
            let (t, n) = self.half.drag_at((w.n.dot(x) - w.offset) / h);
            let vn = w.n * w.n.dot(v);
            a += ((v - vn) * t + vn * n) / (h * h);
        }
        a
    }

    /// The flat walls' adhesion pull at `x` per unit of `beta rho_0` (m/s^2 per m^4/(kg s^2)
    /// kg/m^3): the Akinci et al. (2013) adhesion kernel integrated over each wall's half
    /// space, towards the wall.
    fn wall_adhesion(&self, x: Vec3, h: f32) -> Vec3 {
        let mut a = Vec3::ZERO;
        for w in &self.walls {
            if !w.covers(x) {
                continue;
            }
            a -= w.n * (ADHESION_SCALE * self.half.adhesion_at((w.n.dot(x) - w.offset) / h));
        }
        a
    }
}

/// The constant of the Akinci et al. (2013) adhesion kernel, `A(r) = 0.007 / h^3.25
/// (-4 r^2 / h + 6 r - 2 h)^(1/4)` for `h / 2 < r <= h`.
const ADHESION_SCALE: f32 = 0.007;

/// The shape of the adhesion kernel at unit support, `(-4 q^2 + 6 q - 2)^(1/4)` on
/// `0.5 < q <= 1`, zero elsewhere (so `A(r) = 0.007 / h^3 adhesion_shape(r / h)`).
fn adhesion_shape(q: f64) -> f64 {
    if q > 0.5 && q <= 1.0 {
        (-4.0 * q * q + 6.0 * q - 2.0).max(0.0).sqrt().sqrt()
    } else {
        0.0
    }
}

/// [`adhesion_shape`] in f32, for the per-pair sums.
#[inline]
fn adhesion_shape32(q: f32) -> f32 {
    adhesion_shape(q as f64) as f32
}

/// The Akinci et al. (2013) cohesion kernel of support `h`, 1/m^3:
/// `32 / (pi h^9) (h - r)^3 r^3` for `h / 2 < r <= h`, `32 / (pi h^9) (2 (h - r)^3 r^3 -
/// h^6 / 64)` for `0 < r <= h / 2`, zero beyond (negative near 0: close pairs repel).
#[inline]
fn cohesion(r: f32, h: f32) -> f32 {
    // In units of h: 32 / (pi h^3) c(q), c(q) = (1 - q)^3 q^3 (or 2 (1 - q)^3 q^3 - 1 / 64).
    let q = r / h;
    if q <= 0.0 || q > 1.0 {
        return 0.0;
    }
    let k = 32.0 / (std::f32::consts::PI * h * h * h);
    let a = (1.0 - q) * q;
    let c = a * a * a;
    if 2.0 * q > 1.0 {
        k * c
    } else {
        k * (2.0 * c - 1.0 / 64.0)
    }
}

/// The lattice's volume per sample for kernel `kernel`: `1 / sum_k W(a k)` over the whole
/// infinite lattice of spacing `a` (m^3; the voxel volume `a^3` corrected so that a full
/// kernel inside the ice sums to exactly one).
pub fn lattice_volume(a: f32, kernel: Cubic) -> f32 {
    let reach = (kernel.h / a).ceil() as i32;
    let mut sum = 0.0f64;
    for i in -reach..=reach {
        for j in -reach..=reach {
            for k in -reach..=reach {
                sum += kernel.w(Vec3::new(i as f32, j as f32, k as f32).length() * a) as f64;
            }
        }
    }
    (1.0 / sum) as f32
}

/// The ice as boundary samples for the pressure solve: one at the centre of every ice voxel,
/// each of [`lattice_volume`] (a uniform sampling of the solid, so its share of a kernel is a
/// midpoint-rule integral up to the voxel faces; the water sees only the samples within its
/// support, which are those of the surface layers), together with the scene's flat walls.
/// Kept between steps and updated only where cells melted or settled: each call compares the
/// lattice's occupancy (one bit per cell) with the last call's and inserts or removes just
/// the cells that changed; the sample order is always ascending cell index, so a resumed run
/// (which rebuilds it whole) sums in the same order as an uninterrupted one.
#[derive(Default)]
pub struct IceBoundary {
    /// Occupancy bits of the lattice it was built from.
    bits: Vec<u64>,
    /// Occupied cells (linear index).
    cells: std::collections::BTreeSet<u32>,
    /// What it was built for: lattice dims, origin, spacing; support; walls.
    key: Option<BoundaryKey>,
    boundary: Option<Boundary>,
}

/// What an [`IceBoundary`] was built for: lattice dims, origin and spacing; support; walls.
type BoundaryKey = ([u32; 3], Vec3, f32, f32, Vec<Wall>);

impl Clone for IceBoundary {
    /// A clone starts empty (it is a cache, rebuilt on first use).
    fn clone(&self) -> Self {
        IceBoundary::default()
    }
}

impl std::fmt::Debug for IceBoundary {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "IceBoundary({} cells)", self.cells.len())
    }
}

impl PartialEq for IceBoundary {
    /// Caches compare equal: they hold nothing a stage's parameters say.
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl IceBoundary {
    /// The boundary for `lat`'s ice and `walls`, brought up to date; also the number of cells
    /// that changed since the last call (every occupied cell on the first).
    pub fn update(
        &mut self,
        lat: &icemelt_framework::lattice::Lattice,
        walls: Vec<Wall>,
        lo: Vec3,
        hi: Vec3,
        kernel: Cubic,
    ) -> (&Boundary, usize) {
        let key = (lat.dims, lat.origin, lat.spacing, kernel.h, walls.clone());
        let map = lat.map();
        let words = map.len().div_ceil(64);
        let fresh = self.key.as_ref() != Some(&key) || self.boundary.is_none();
        if fresh {
            self.bits = vec![0; words];
            self.cells.clear();
            self.key = Some(key);
        }
        let mut changed = 0usize;
        for w in 0..words {
            let chunk = &map[w * 64..((w + 1) * 64).min(map.len())];
            let mut now = 0u64;
            for (b, &p) in chunk.iter().enumerate() {
                now |= ((p != icemelt_framework::lattice::NONE) as u64) << b;
            }
            let mut diff = now ^ self.bits[w];
            while diff != 0 {
                let b = diff.trailing_zeros() as usize;
                diff &= diff - 1;
                let l = (w * 64 + b) as u32;
                if now >> b & 1 == 1 {
                    self.cells.insert(l);
                } else {
                    self.cells.remove(&l);
                }
                changed += 1;
            }
            self.bits[w] = now;
        }
        if changed > 0 || self.boundary.is_none() {
            let x: Vec<Vec3> = self
                .cells
                .iter()
                .map(|&l| lat.centre(lat.coords(l)))
                .collect();
            let volume = lattice_volume(lat.spacing, kernel);
            self.boundary = Some(Boundary::uniform(x, volume, walls, lo, hi, kernel.h));
        }
        (self.boundary.as_ref().expect("built above"), changed)
    }
}

/// The solver's tolerances and limits.
#[derive(Clone, Copy, Debug)]
pub struct Tolerances {
    /// Mean relative density error the constant-density solve stops at (0.001 = 0.1%).
    pub density: f32,
    /// Mean relative density change per step the divergence solve stops at.
    pub divergence: f32,
    /// Most iterations of either solve per substep.
    pub max_iterations: u32,
}

/// What a substep's solves did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SolveStats {
    /// Iterations of the constant-density solve.
    pub density_iterations: u32,
    /// Its final mean relative density error.
    pub density_error: f32,
    /// Iterations of the divergence solve.
    pub divergence_iterations: u32,
    /// Whether a solve stopped at the iteration cap before its tolerance.
    pub capped: bool,
    /// The pressure force of the solid (walls and ice samples) on the water in this substep,
    /// N: `-sum_i m_i (k_i + k_v,i) (grad phi_i + sum_b V_b grad W_ib)` over both solves. A
    /// column at rest on a floor: its weight.
    pub boundary_force: Vec3,
    /// The impulse the collision guard gave the water in this substep, N s
    /// (`sum_i m_i (v_after - v_before)`): zero while the pressure holds the water off the
    /// solid by itself.
    pub guard_impulse: Vec3,
}

/// A neighbour within the support: its index, the kernel and its gradient at it.
#[derive(Clone, Copy)]
struct Pair {
    j: u32,
    w: f32,
    g: Vec3,
}

/// One chunk's lists: fluid partners and their ends, boundary partners and their ends.
type ChunkLists = (Vec<Pair>, Vec<u32>, Vec<Pair>, Vec<u32>);

/// Each particle's neighbours within h, one particle's after another.
#[derive(Default)]
struct Lists {
    /// Fluid partners.
    fluid: Vec<Pair>,
    /// End of each particle's fluid list.
    fluid_end: Vec<u32>,
    /// Boundary-sample partners.
    wall: Vec<Pair>,
    /// End of each particle's boundary list.
    wall_end: Vec<u32>,
}

impl Lists {
    /// Particles per parallel chunk of the list build.
    const CHUNK: usize = 256;

    fn fluid_of(&self, i: usize) -> &[Pair] {
        &self.fluid[Self::span(&self.fluid_end, i)]
    }
    fn wall_of(&self, i: usize) -> &[Pair] {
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
    fn build(x: &[Vec3], grid: &Grid, b: &Boundary, kernel: Cubic) -> Lists {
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

/// The fluid state a substep advances.
pub struct Fluid<'a> {
    /// Positions, m.
    pub x: &'a mut [Vec3],
    /// Velocities, m/s.
    pub v: &'a mut [Vec3],
    /// Masses, kg.
    pub mass: &'a [f32],
    /// Accelerations other than pressure and viscosity (gravity, interactions), m/s^2.
    pub accel: &'a [Vec3],
    /// Densities, kg/m^3 (written).
    pub rho: &'a mut [f32],
    /// Each particle's pressure stiffness of the last constant-density solve, times dt^2
    /// (m^2), for the warm start of the next; 0 for a new particle.
    pub kappa: &'a mut [f32],
    /// The same for the divergence solve, times dt (m^2/s).
    pub kappa_v: &'a mut [f32],
}

/// Everything a substep needs besides the fluid.
pub struct Step<'a> {
    /// The kernel.
    pub kernel: Cubic,
    /// Particle spacing `(m / rho_0)^(1/3)`, m.
    pub spacing: f32,
    /// Rest density, kg/m^3.
    pub rho0: f32,
    /// Kinematic viscosity of the Monaghan term, m^2/s.
    pub nu: f32,
    /// Surface tension coefficient gamma of Akinci et al. (2013) (cohesion and curvature),
    /// m^4/(kg s^2); 0 for none.
    pub gamma: f32,
    /// Adhesion coefficient beta of Akinci et al. (2013) to the boundary (ice samples and
    /// walls), m^4/(kg s^2); 0 for none.
    pub beta: f32,
    /// XSPH velocity smoothing `c`: `v_i += c sum_j (m_j / rho_j) (v_j - v_i) W_ij` each
    /// substep (an average of the neighbours' velocities, stable at any step for `c <= 1`);
    /// 0 for none.
    pub xsph: f32,
    /// Tolerances.
    pub tol: Tolerances,
    /// Boundary samples.
    pub boundary: &'a Boundary,
    /// The grid cell box for the fluid: lowest and highest corner, m.
    pub lo: Vec3,
    /// Highest corner, m.
    pub hi: Vec3,
}

/// The longest substep for particles of spacing `spacing` (m) moving at most at `vmax` (m/s)
/// under gravity `g` (m/s^2): `cfl spacing / vmax` (the velocity CFL of SPlisHSPlasH);
/// `GRAVITY_CFL sqrt(spacing / g)`, so that water starting the step at rest falls at most
/// 0.8% of a spacing in it (the density prediction of the solves is first order in the
/// displacement: a 16-layer resting column of 1 cm particles held its density at 4 ms steps
/// and collapsed at 8 ms); and `h^2 / (80 nu)` for the explicit viscosity (larger steps made a
/// resting column jitter at 1 m/s in a test).
pub fn max_step(cfl: f32, spacing: f32, vmax: f32, h: f32, nu: f32, g: f32) -> f32 {
    let mut dt = cfl * spacing / vmax.max(1e-9);
    if g > 0.0 {
        dt = dt.min(GRAVITY_CFL * (spacing / g).sqrt());
    }
    if nu > 0.0 {
        dt = dt.min(h * h / (80.0 * nu));
    }
    dt
}

/// See [`max_step`].
const GRAVITY_CFL: f32 = 0.125;

/// The fewest particles a parallel pass of a substep hands one task: each of the dozen passes
/// per solver iteration is a few microseconds of work per hundred particles, about rayon's
/// cost of splitting it further.
const MIN_LEN: usize = 128;

/// The collision guard's radius, in spacings: how close to a wall, plane or ice voxel face a
/// particle may end a substep. It only catches what the solve lets through: in a resting
/// column the pressure holds the outer layer 0.16 spacings off the walls by itself. A guard
/// of a quarter spacing caught that layer, carried 5.5% of the column's weight and left the
/// layer behind it 0.6% compressed (the solve pushes the outer layer into the guard to relax
/// it); one of half a spacing moved 22% of the cube's water every substep.
pub(crate) const GUARD: f32 = 0.05;

/// One substep of length `dt`; `collide(x0, x1, v)` corrects a particle's move (walls as a
/// guard). Returns what the solves did.
pub fn substep(
    s: &Step<'_>,
    f: &mut Fluid<'_>,
    dt: f32,
    collide: &(dyn Fn(Vec3, Vec3, Vec3) -> (Vec3, Vec3) + Sync),
) -> SolveStats {
    let n = f.x.len();
    let (kernel, rho0) = (s.kernel, s.rho0);
    let grid = Grid::build(f.x, s.lo, s.hi, 0.5 * kernel.h);
    let b = s.boundary;
    let lists = Lists::build(f.x, &grid, b, kernel);
    let vol: Vec<f32> = f.mass.iter().map(|m| m / rho0).collect();
    // Densities and factors; the flat walls' share and its gradient at each particle, and the
    // gradient of the whole solid's share (walls and samples), fixed during the substep.
    let (x, mass) = (&*f.x, f.mass);
    let dens_factor: Vec<(f32, f32, Vec3, Vec3)> = (0..n)
        .into_par_iter()
        .with_min_len(MIN_LEN)
        .map(|i| {
            let mut rho = mass[i] * kernel.w(0.0);
            let mut g = Vec3::ZERO;
            let mut sq = 0.0f32;
            for p in lists.fluid_of(i) {
                let j = p.j as usize;
                rho += mass[j] * p.w;
                let t = p.g * vol[j];
                g += t;
                sq += t.length_squared();
            }
            let mut solid = Vec3::ZERO;
            for p in lists.wall_of(i) {
                let k = p.j as usize;
                rho += rho0 * b.volume[k] * p.w;
                let t = p.g * b.volume[k];
                g += t;
                solid += t;
            }
            let (phi, gphi) = b.wall_terms(x[i], kernel.h);
            rho += rho0 * phi;
            g += gphi;
            solid += gphi;
            let denom = g.length_squared() + sq;
            (
                rho,
                if denom > 1e-6 { 1.0 / denom } else { 0.0 },
                gphi,
                solid,
            )
        })
        .collect();
    for (r, d) in f.rho.iter_mut().zip(&dens_factor) {
        *r = d.0;
    }
    let factor: Vec<f32> = dens_factor.iter().map(|d| d.1).collect();
    let wall_grad: Vec<Vec3> = dens_factor.iter().map(|d| d.2).collect();
    let solid_grad: Vec<Vec3> = dens_factor.iter().map(|d| d.3).collect();
    let mut stats = SolveStats::default();
    // Relative density change rate of each particle at the current velocities.
    let rate = |v: &[Vec3], i: usize| -> f32 {
        let mut d = 0.0f32;
        for p in lists.fluid_of(i) {
            d += vol[p.j as usize] * (v[i] - v[p.j as usize]).dot(p.g);
        }
        for p in lists.wall_of(i) {
            d += b.volume[p.j as usize] * v[i].dot(p.g);
        }
        d + v[i].dot(wall_grad[i])
    };
    // One Jacobi update of the velocities by the stiffnesses `k` (per unit of dt).
    let apply = |v: &mut [Vec3], k: &[f32], dt: f32| {
        let dv: Vec<Vec3> = (0..n)
            .into_par_iter()
            .with_min_len(MIN_LEN)
            .map(|i| {
                let mut a = Vec3::ZERO;
                for p in lists.fluid_of(i) {
                    a += p.g * (vol[p.j as usize] * (k[i] + k[p.j as usize]));
                }
                for p in lists.wall_of(i) {
                    a += p.g * (b.volume[p.j as usize] * k[i]);
                }
                a += wall_grad[i] * k[i];
                -dt * a
            })
            .collect();
        for (v, d) in v.iter_mut().zip(dv) {
            *v += d;
        }
    };
    // 2. Divergence solve, warm-started with half the last stiffnesses (Bender & Koschier
    // 2017, as SPlisHSPlasH does).
    let divergence = |v: &[Vec3]| -> Vec<f32> {
        (0..n)
            .into_par_iter()
            .with_min_len(MIN_LEN)
            .map(|i| {
                // Too few neighbours (a drop, a thin film): no divergence to correct.
                if lists.fluid_of(i).len() + lists.wall_of(i).len() < 20
                    && wall_grad[i] == Vec3::ZERO
                {
                    0.0
                } else {
                    rate(v, i).max(0.0)
                }
            })
            .collect()
    };
    let mut div = divergence(f.v);
    let mut kv_sum: Vec<f32> = div
        .iter()
        .zip(f.kappa_v.iter())
        .map(|(&d, &k)| if d > 0.0 { 0.5 * k.min(0.5) / dt } else { 0.0 })
        .collect();
    if kv_sum.iter().any(|&k| k != 0.0) {
        apply(f.v, &kv_sum, dt);
        div = divergence(f.v);
    }
    for it in 0..=s.tol.max_iterations {
        stats.divergence_iterations = it;
        if mean(&div) * dt <= s.tol.divergence && it >= 1 {
            break;
        }
        if it == s.tol.max_iterations {
            stats.capped = true;
            break;
        }
        let k: Vec<f32> = div
            .iter()
            .zip(&factor)
            .map(|(d, a)| RELAX * d * a / dt)
            .collect();
        apply(f.v, &k, dt);
        for (s, k) in kv_sum.iter_mut().zip(&k) {
            *s += k;
        }
        div = divergence(f.v);
    }
    for (kv, s) in f.kappa_v.iter_mut().zip(&kv_sum) {
        *kv = s * dt;
    }
    // 3. Other accelerations, predicted velocities.
    let rho = &*f.rho;
    let h2 = kernel.h * kernel.h;
    // Surface normals of Akinci et al. (2013), n_i = h sum_j (m_j / rho_j) grad W_ij (zero
    // inside the water, of length about 1 at its surface).
    let normals: Vec<Vec3> = if s.gamma > 0.0 {
        (0..n)
            .into_par_iter()
            .with_min_len(MIN_LEN)
            .map(|i| {
                let mut g = Vec3::ZERO;
                for p in lists.fluid_of(i) {
                    g += p.g * (mass[p.j as usize] / rho[p.j as usize]);
                }
                g * kernel.h
            })
            .collect()
    } else {
        vec![]
    };
    let other: Vec<Vec3> = (0..n)
        .into_par_iter()
        .with_min_len(MIN_LEN)
        .map(|i| {
            let mut a = f.accel[i];
            if s.gamma > 0.0 {
                // Cohesion and curvature, each pair weighted by K_ij = 2 rho_0 / (rho_i + rho_j).
                let mut sum = Vec3::ZERO;
                for p in lists.fluid_of(i) {
                    let j = p.j as usize;
                    let xij = x[i] - x[j];
                    let r = xij.length();
                    let k = 2.0 * rho0 / (rho[i] + rho[j]);
                    let mut t = normals[i] - normals[j];
                    if r > 1e-9 * kernel.h {
                        t += xij * (mass[j] * cohesion(r, kernel.h) / r);
                    }
                    sum += t * k;
                }
                a -= sum * s.gamma;
            }
            if s.beta > 0.0 {
                // Adhesion to the boundary samples and the walls.
                let mut sum = Vec3::ZERO;
                let scale = ADHESION_SCALE / kernel.h.powi(3);
                for p in lists.wall_of(i) {
                    let kb = p.j as usize;
                    let xib = x[i] - b.x[kb];
                    let r = xib.length();
                    if r > 1e-9 * kernel.h {
                        let w = scale * adhesion_shape32(r / kernel.h);
                        sum += xib * (b.volume[kb] * w / r);
                    }
                }
                a -= sum * (s.beta * rho0);
                a += b.wall_adhesion(x[i], kernel.h) * (s.beta * rho0);
            }
            if s.nu > 0.0 {
                let mut sum = Vec3::ZERO;
                for p in lists.fluid_of(i) {
                    let j = p.j as usize;
                    let xij = x[i] - x[j];
                    let vij = f.v[i] - f.v[j];
                    sum += p.g
                        * (mass[j] / rho[j] * vij.dot(xij) / (xij.length_squared() + 0.01 * h2));
                }
                // The boundary at rest: its samples and walls.
                for p in lists.wall_of(i) {
                    let xib = x[i] - b.x[p.j as usize];
                    sum += p.g
                        * (b.volume[p.j as usize] * f.v[i].dot(xib)
                            / (xib.length_squared() + 0.01 * h2));
                }
                sum += b.wall_drag(x[i], f.v[i], kernel.h);
                a += sum * (10.0 * s.nu);
            }
            a
        })
        .collect();
    for (v, a) in f.v.iter_mut().zip(&other) {
        *v += *a * dt;
    }
    if s.xsph > 0.0 {
        let v = &*f.v;
        let dv: Vec<Vec3> = (0..n)
            .into_par_iter()
            .with_min_len(MIN_LEN)
            .map(|i| {
                let mut a = Vec3::ZERO;
                for p in lists.fluid_of(i) {
                    let j = p.j as usize;
                    a += (v[j] - v[i]) * (mass[j] / rho[j] * p.w);
                }
                a * s.xsph
            })
            .collect();
        for (v, d) in f.v.iter_mut().zip(dv) {
            *v += d;
        }
    }
    // 4. Constant-density solve, warm-started the same way. A particle that starts the substep
    // compressed by more than it can shed at CORRECTION_SPEED (one born overlapping others)
    // is relaxed by that much per substep: the solve's target for it is its present
    // compression less `CORRECTION_SPEED dt / spacing`, and the residual each iteration is
    // what lies above. Compression the velocities would add in the substep is removed whole.
    let most = CORRECTION_SPEED * dt / s.spacing;
    let predicted = |v: &[Vec3], i: usize| (rho[i] / rho0 + dt * rate(v, i)).max(1.0) - 1.0;
    let target: Vec<f32> = (0..n)
        .into_par_iter()
        .with_min_len(MIN_LEN)
        .map(|i| (rho[i] / rho0 - 1.0 - most).max(0.0))
        .collect();
    let density_error = |v: &[Vec3]| -> Vec<f32> {
        (0..n)
            .into_par_iter()
            .with_min_len(MIN_LEN)
            // A particle the solve cannot move (no kernel gradient: one that coincides with
            // its neighbours) is left out.
            .map(|i| {
                if factor[i] > 0.0 {
                    (predicted(v, i) - target[i]).max(0.0)
                } else {
                    0.0
                }
            })
            .collect()
    };
    let mut err_i = density_error(f.v);
    let before: Vec<Vec3> = f.v.to_vec();
    let mut k_sum: Vec<f32> = err_i
        .iter()
        .zip(f.kappa.iter())
        .map(|(&e, &k)| {
            if e > 0.0 {
                0.5 * k.min(2.5e-4) / (dt * dt)
            } else {
                0.0
            }
        })
        .collect();
    if k_sum.iter().any(|&k| k != 0.0) {
        apply(f.v, &k_sum, dt);
        err_i = density_error(f.v);
    }
    for it in 0..=s.tol.max_iterations {
        let err = mean(&err_i);
        // The mean compression left (at most residual + target per particle).
        stats.density_error = err + mean(&target);
        stats.density_iterations = it;
        // Converged: the mean at the tolerance and no particle above PEAK times it.
        let peak = err_i.iter().fold(0.0f32, |a, &e| a.max(e));
        if err <= s.tol.density && peak <= PEAK * s.tol.density && it >= 2 {
            break;
        }
        if it == s.tol.max_iterations {
            // Only a mean above the tolerance is a failure; a few particles above the peak
            // bound at the cap are not.
            stats.capped = err > s.tol.density;
            break;
        }
        let k: Vec<f32> = err_i
            .iter()
            .zip(&factor)
            .map(|(e, a)| RELAX * e * a / (dt * dt))
            .collect();
        apply(f.v, &k, dt);
        for (s, k) in k_sum.iter_mut().zip(&k) {
            *s += k;
        }
        err_i = density_error(f.v);
    }
    // A relaxing particle (one with a target) leaves the solve at most RELAXING_KICK faster
    // than it entered: a cluster of births, whose kernel gradients nearly cancel,
    // would otherwise be shot apart (9 m/s was seen in `configs/hard/tiny_vwp.ron`).
    // The same for their neighbours, which the relaxing particles' stiffness pushes too.
    let relaxing: Vec<bool> = (0..n)
        .into_par_iter()
        .with_min_len(MIN_LEN)
        .map(|i| target[i] > 0.0 || lists.fluid_of(i).iter().any(|p| target[p.j as usize] > 0.0))
        .collect();
    for ((v, v0), r) in f.v.iter_mut().zip(&before).zip(&relaxing) {
        let dv = *v - *v0;
        if *r && dv.length() > RELAXING_KICK {
            *v = *v0 + dv * (RELAXING_KICK / dv.length());
        }
    }
    for (kp, s) in f.kappa.iter_mut().zip(&k_sum) {
        *kp = s * dt * dt;
    }
    // The solid's pressure force on the water (summed in particle order: deterministic).
    stats.boundary_force = (0..n).fold(Vec3::ZERO, |a, i| {
        a - solid_grad[i] * (mass[i] * (k_sum[i] + kv_sum[i]))
    });
    // 5. Positions, with the collision guard.
    let kicks: Vec<Vec3> =
        f.x.par_iter_mut()
            .zip(f.v.par_iter_mut())
            .zip(mass.par_iter())
            .map(|((x, v), &m)| {
                let before = *v;
                (*x, *v) = collide(*x, *x + *v * dt, *v);
                (*v - before) * m
            })
            .collect();
    stats.guard_impulse = kicks.iter().fold(Vec3::ZERO, |a, &p| a + p);
    stats
}

/// The densities of the particles at `x` (masses `mass`, kg) with the boundary `b`, kg/m^3:
/// what a substep computes first, at the positions it ends with.
pub fn densities(
    x: &[Vec3],
    mass: &[f32],
    b: &Boundary,
    kernel: Cubic,
    lo: Vec3,
    hi: Vec3,
) -> Vec<f32> {
    let grid = Grid::build(x, lo, hi, 0.5 * kernel.h);
    let lists = Lists::build(x, &grid, b, kernel);
    let rho0 = RHO_WATER as f32;
    (0..x.len())
        .into_par_iter()
        .map(|i| {
            let mut rho = mass[i] * kernel.w(0.0);
            for p in lists.fluid_of(i) {
                rho += mass[p.j as usize] * p.w;
            }
            for p in lists.wall_of(i) {
                rho += rho0 * b.volume[p.j as usize] * p.w;
            }
            rho + rho0 * b.wall_terms(x[i], kernel.h).0
        })
        .collect()
}

/// The flat walls of a scene: its floors, tables and ceilings (tables over their rectangle)
/// and the six sides of the domain.
pub fn scene_walls(scene: &icemelt_framework::scene::Scene) -> Vec<Wall> {
    let (lo, hi) = (scene.domain.min, scene.domain.max);
    let mut walls: Vec<Wall> = scene
        .planes
        .iter()
        .map(|p| {
            let rect = p
                .rect
                .map(|(a, b)| (Vec3::new(a.x, 0.0, a.y), Vec3::new(b.x, 0.0, b.y)));
            let (n, offset) = match p.facing {
                Facing::Up => (Vec3::Y, p.height),
                Facing::Down => (-Vec3::Y, -p.height),
            };
            Wall { n, offset, rect }
        })
        .collect();
    for k in 0..3 {
        let e = Vec3::AXES[k];
        walls.push(Wall::new(e, lo[k]));
        walls.push(Wall::new(-e, -hi[k]));
    }
    walls
}

/// [`SphFluid`]'s step with the divergence-free solver: the water particles advance over the
/// step in equal substeps no longer than [`max_step`] (CFL 0.4 of the spacing), each a
/// [`substep`] against the ice's boundary samples ([`IceBoundary`], brought up to date first)
/// and the scene's flat walls; the ice voxels and walls also stay collisions (a guard).
/// Records the substeps, the fastest water, the solves' iterations, the largest mean density
/// error, and the ice cells whose samples changed.
pub fn run(
    sph: &SphFluid,
    d: &DivergenceFree,
    ice: &mut IceBoundary,
    ctx: &mut StageCtx<'_>,
) -> Result<(), StageError> {
    let scene = ctx.scene();
    let lat = ctx
        .lattice()?
        .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
    let water: Vec<usize> = water_indices(&ctx.read::<u32>(PHASE.name)?)
        .into_iter()
        .map(|i| i as usize)
        .collect();
    let spacing = {
        let m = ctx.read::<f32>(MASS.name)?;
        water_spacing(water.iter().map(|&i| m[i]))
    };
    // The water in the order of a grid of cells of a few spacings (neighbours close in
    // memory); the order follows from the positions alone, so a resumed run takes the same.
    let water: Vec<usize> = {
        let p = ctx.read::<Vec3>(POSITION.name)?;
        let pts: Vec<Vec3> = water.iter().map(|&i| p[i]).collect();
        let cell = 2.0 * spacing;
        let grid = Grid::build(&pts, scene.domain.min, scene.domain.max, cell.max(1e-6));
        grid.sorted.iter().map(|&k| water[k as usize]).collect()
    };
    let (mut x, mut v, mass, accel) = {
        let (p, u, m, e) = (
            ctx.read::<Vec3>(POSITION.name)?,
            ctx.read::<Vec3>(VELOCITY.name)?,
            ctx.read::<f32>(MASS.name)?,
            ctx.read::<Vec3>(EXTERNAL_ACCEL.name)?,
        );
        (
            water.iter().map(|&i| p[i]).collect::<Vec<Vec3>>(),
            water.iter().map(|&i| u[i]).collect::<Vec<Vec3>>(),
            water.iter().map(|&i| m[i]).collect::<Vec<f32>>(),
            water
                .iter()
                .map(|&i| e[i] + scene.gravity)
                .collect::<Vec<Vec3>>(),
        )
    };
    let n = water.len();
    let rho0 = RHO_WATER as f32;
    let h = sph.support * spacing;
    let kernel = Cubic::new(h);
    let (lo, hi) = (scene.domain.min, scene.domain.max);
    // (The cells changed are a property of the cache, not of the run: a resumed run rebuilds
    // it whole, so they stay out of the diagnostics.)
    let (boundary, _changed) = ice.update(lat, scene_walls(scene), lo, hi, kernel);
    let samples = boundary.x.len();
    let step = Step {
        kernel,
        spacing,
        rho0,
        nu: d.kinematic_viscosity,
        gamma: d.surface_tension,
        beta: d.adhesion,
        xsph: d.xsph,
        tol: Tolerances {
            density: d.density_tolerance,
            divergence: d.divergence_tolerance,
            max_iterations: d.max_iterations,
        },
        boundary,
        lo,
        hi,
    };
    let walls = Walls {
        planes: &scene.planes,
        lattice: lat,
        lo,
        hi,
        radius: GUARD * spacing,
        restitution: sph.restitution,
    };
    let collide = |a: Vec3, b: Vec3, u: Vec3| walls.collide(a, b, u);
    let mut rho = vec![rho0; n];
    let (mut kappa, mut kappa_v) = (vec![0.0f32; n], vec![0.0f32; n]);
    let dt_total = ctx.dt() as f32;
    let (mut t, mut steps, mut fastest) = (0.0f32, 0u32, 0.0f32);
    let (mut iterations, mut worst, mut last_dt) = (0u64, 0.0f32, 0.0f32);
    // Time integrals over the step of the solid's pressure force and the guard's impulse.
    let (mut pressure_impulse, mut guard_impulse) = (Vec3::ZERO, Vec3::ZERO);
    while t < dt_total {
        let vmax = v.iter().fold(0.0f32, |a, u| a.max(u.length()));
        fastest = fastest.max(vmax);
        let longest = max_step(sph.cfl, spacing, vmax, h, step.nu, scene.gravity.length());
        let left = dt_total - t;
        let dt = left / (left / longest).ceil().max(1.0);
        if !(dt > 0.0 && dt.is_finite()) {
            break;
        }
        steps += 1;
        if steps > sph.max_substeps {
            return Err(too_many_substeps(sph, dt_total, vmax));
        }
        let mut f = Fluid {
            x: &mut x,
            v: &mut v,
            mass: &mass,
            accel: &accel,
            rho: &mut rho,
            kappa: &mut kappa,
            kappa_v: &mut kappa_v,
        };
        let stats = substep(&step, &mut f, dt, &collide);
        if stats.capped {
            return Err(capped(d, stats.density_error));
        }
        iterations += (stats.density_iterations + stats.divergence_iterations) as u64;
        pressure_impulse += stats.boundary_force * dt;
        guard_impulse += stats.guard_impulse;
        worst = worst.max(stats.density_error);
        last_dt = dt;
        t += dt;
    }
    // The density written is that of the positions written (the last substep's was of its
    // start).
    let rho = densities(&x, &mass, boundary, kernel, lo, hi);
    {
        let mut p = ctx.write::<Vec3>(POSITION.name)?;
        let mut u = ctx.write::<Vec3>(VELOCITY.name)?;
        let mut r = ctx.write::<f32>(DENSITY.name)?;
        let mut pr = ctx.write::<f32>(PRESSURE.name)?;
        let mut age = ctx.write::<f32>(AGE.name)?;
        // The pressure of the last constant-density solve (kappa is per unit rest density
        // and dt^2 of its substep).
        let to_pa = if last_dt > 0.0 {
            rho0 / (last_dt * last_dt)
        } else {
            0.0
        };
        for (k, &i) in water.iter().enumerate() {
            p[i] = x[k];
            u[i] = v[k];
            r[i] = rho[k];
            pr[i] = kappa[k] * to_pa;
            age[i] += dt_total;
        }
    }
    record(
        ctx,
        &Totals {
            steps,
            fastest,
            iterations,
            worst,
            samples,
            pressure_impulse,
            guard_impulse,
            time: t,
        },
        &mass,
    );
    Ok(())
}

/// The error of a step that needs more than `max_substeps` substeps.
pub(crate) fn too_many_substeps(sph: &SphFluid, dt_total: f32, vmax: f32) -> StageError {
    StageError::input(format!(
        "SphFluid.max_substeps: the water needs more than {} substeps in a step of {dt_total} s (max speed {vmax:.3} m/s); raise max_substeps or use more scene substeps",
        sph.max_substeps
    ))
}

/// The error of a solve stopped at its iteration cap with mean density error `error`.
pub(crate) fn capped(d: &DivergenceFree, error: f32) -> StageError {
    StageError::input(format!(
        "SphFluid.pressure.DivergenceFree.max_iterations: the solves did not reach their tolerances in {} iterations (mean density error {error:.2e}, tolerance {:.1e}); raise max_iterations or the tolerances",
        d.max_iterations, d.density_tolerance
    ))
}

/// What the solver did over a step (either path), for the diagnostics.
pub(crate) struct Totals {
    /// Substeps.
    pub(crate) steps: u32,
    /// Fastest water at a substep's start, m/s.
    pub(crate) fastest: f32,
    /// Iterations of both solves over all substeps.
    pub(crate) iterations: u64,
    /// Largest mean density error a constant-density solve ended with.
    pub(crate) worst: f32,
    /// Boundary samples of the ice.
    pub(crate) samples: usize,
    /// Time integral of the solid's pressure force on the water, N s.
    pub(crate) pressure_impulse: Vec3,
    /// The collision guard's impulse, N s.
    pub(crate) guard_impulse: Vec3,
    /// Time advanced, s.
    pub(crate) time: f32,
}

/// Records a step's [`Totals`] for water particles of masses `mass` (kg).
pub(crate) fn record(ctx: &mut StageCtx<'_>, t: &Totals, mass: &[f32]) {
    record_substeps(ctx, t.steps, t.fastest);
    ctx.record_sum("sph_solver_iterations", t.iterations as f64);
    ctx.record_max("sph_density_error", t.worst as f64);
    ctx.record_max("sph_boundary_samples", t.samples as f64);
    // Who carries the water's weight over the step: the solid's pressure (1 for water at
    // rest on a floor) or the collision guard (0 when the pressure holds it by itself).
    let gravity = ctx.scene().gravity;
    let g = gravity.length();
    let weight: f64 = mass.iter().map(|&m| (m * g) as f64).sum();
    if weight > 0.0 && t.time > 0.0 {
        let up = -gravity / g;
        let per = |j: Vec3| up.dot(j) as f64 / (weight * t.time as f64);
        ctx.record("sph_pressure_support", per(t.pressure_impulse));
        ctx.record("sph_guard_support", per(t.guard_impulse));
    }
}

/// How fast a particle's constant-density solve may remove its compression: at most
/// `CORRECTION_SPEED dt / spacing` of relative compression per substep (m/s). A water particle
/// born overlapping others (emission at the ice) is pushed out over several substeps at about
/// this speed instead of at `error x spacing / dt` in one (6 m/s was seen); compression that
/// builds up within one substep (falling water, about `g dt^2 / spacing`) is far below it.
const CORRECTION_SPEED: f32 = 0.1;

/// The largest velocity change the constant-density solve may give a relaxing particle or a
/// neighbour of one in a substep, m/s (see [`substep`], step 4).
const RELAXING_KICK: f32 = 1.0;

/// The constant-density solve also iterates until no particle's error is above `PEAK` times
/// the tolerance (the mean alone let the bottom of a puddle stay 2% compressed at 0.1% mean).
const PEAK: f32 = 10.0;

/// Relaxation of the Jacobi updates: each particle's and its neighbours' stiffnesses both act
/// on a pair, so the full step overshoots where neighbours are compressed alike.
const RELAX: f32 = 0.5;

fn mean(v: &[f32]) -> f32 {
    if v.is_empty() {
        0.0
    } else {
        (v.iter().map(|&x| x as f64).sum::<f64>() / v.len() as f64) as f32
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    #[test]
    fn the_cubic_kernel_integrates_to_one_and_its_gradient_is_minus_the_derivative() {
        let k = Cubic::new(0.1);
        let (n, step) = (60, 0.2 / 60.0);
        let mut sum = 0.0f64;
        for a in 0..n {
            for b in 0..n {
                for c in 0..n {
                    let p = Vec3::new(a as f32, b as f32, c as f32) * step
                        - Vec3::splat(0.1 - 0.5 * step);
                    sum += k.w(p.length()) as f64;
                }
            }
        }
        sum *= (step as f64).powi(3);
        assert!((sum - 1.0).abs() < 2e-3, "{sum}");
        let x = Vec3::new(0.03, 0.01, -0.02);
        let e = 1e-4;
        let fd = Vec3::new(
            k.w((x + Vec3::X * e).length()) - k.w((x - Vec3::X * e).length()),
            k.w((x + Vec3::Y * e).length()) - k.w((x - Vec3::Y * e).length()),
            k.w((x + Vec3::Z * e).length()) - k.w((x - Vec3::Z * e).length()),
        ) / (2.0 * e);
        assert!(
            (fd - k.grad(x)).length() < 1e-2 * fd.length(),
            "{fd} {}",
            k.grad(x)
        );
        // The fused evaluation of the lists is the two, bit for bit: at the centre, across
        // the kernel's joint at h / 2, at and beyond the support.
        for i in 0..=240 {
            let d = Vec3::new(0.6, -0.3, 0.74).normalize() * (i as f32 * 0.125 / 240.0);
            let (w, g) = k.w_grad(d, d.length_squared().sqrt());
            assert_eq!(w.to_bits(), k.w(d.length()).to_bits(), "w at {d}");
            assert_eq!(g, k.grad(d), "grad at {d}");
        }
    }

    /// Water particles in an open box `[0, w] x [0, inf) x [0, d]` (flat walls as volume
    /// maps, a clamp GUARD spacings inside them as the collision guard).
    pub(crate) struct Tank {
        pub x: Vec<Vec3>,
        pub v: Vec<Vec3>,
        pub rho: Vec<f32>,
        pub kappa: Vec<f32>,
        pub kappa_v: Vec<f32>,
        pub s: f32,
        pub w: f32,
        pub d: f32,
        pub nu: f32,
        pub gamma: f32,
        pub beta: f32,
        pub tol: Tolerances,
        /// Gravity, m/s^2 (down).
        pub g: f32,
        pub t: f32,
        /// The last substep's length, s, and stats.
        pub dt: f32,
        pub stats: SolveStats,
    }

    impl Tank {
        /// A block of `nx x ny x nz` particles of spacing `s` in the tank's corner, 0.585
        /// spacings from the walls (where the walls' share balances the lattice's).
        pub fn block((nx, ny, nz): (usize, usize, usize), s: f32, w: f32, d: f32) -> Tank {
            let mut x = vec![];
            for j in 0..ny {
                for k in 0..nz {
                    for i in 0..nx {
                        x.push(Vec3::new(i as f32 + 0.585, j as f32 + 0.585, k as f32 + 0.585) * s);
                    }
                }
            }
            Tank::new(x, s, w, d)
        }

        pub fn new(x: Vec<Vec3>, s: f32, w: f32, d: f32) -> Tank {
            let n = x.len();
            Tank {
                x,
                v: vec![Vec3::ZERO; n],
                rho: vec![1000.0; n],
                kappa: vec![0.0; n],
                kappa_v: vec![0.0; n],
                s,
                w,
                d,
                nu: 0.01,
                gamma: 0.0,
                beta: 0.0,
                tol: Tolerances {
                    density: 1e-3,
                    divergence: 1e-3,
                    max_iterations: 200,
                },
                g: 9.81,
                t: 0.0,
                dt: 0.0,
                stats: SolveStats::default(),
            }
        }

        /// Runs to time `until`, s.
        pub fn run(&mut self, until: f32) {
            let (s, w, d) = (self.s, self.w, self.d);
            let rho0 = 1000.0f32;
            let kernel = Cubic::new(2.0 * s);
            let top = self.x.iter().fold(0.0f32, |a, p| a.max(p.y)) * 2.0 + 10.0 * s;
            let walls = vec![
                Wall::new(Vec3::Y, 0.0),
                Wall::new(Vec3::X, 0.0),
                Wall::new(-Vec3::X, -w),
                Wall::new(Vec3::Z, 0.0),
                Wall::new(-Vec3::Z, -d),
            ];
            let (lo, hi) = (Vec3::splat(-0.1), Vec3::new(w + 0.1, top + 0.1, d + 0.1));
            let boundary = Boundary::walls(walls);
            let n = self.x.len();
            let mass = vec![rho0 * s * s * s; n];
            let accel = vec![Vec3::new(0.0, -self.g, 0.0); n];
            let step = Step {
                kernel,
                spacing: s,
                rho0,
                nu: self.nu,
                gamma: self.gamma,
                beta: self.beta,
                xsph: 0.0,
                tol: self.tol,
                boundary: &boundary,
                lo,
                hi,
            };
            // The guard (as the stage's) stops the velocity into a wall it clamps, and keeps
            // the rest.
            let clamp = |_x0: Vec3, x1: Vec3, v: Vec3| {
                let c = x1.clamp(
                    Vec3::splat(GUARD * s),
                    Vec3::new(w - GUARD * s, top, d - GUARD * s),
                );
                let keep = Vec3::select(c.cmpeq(x1), Vec3::ONE, Vec3::ZERO);
                (c, v * keep)
            };
            while self.t < until - 1e-7 {
                let vmax = self.v.iter().fold(0.0f32, |a, u| a.max(u.length()));
                // Equal substeps to the end (no sliver of a step at the end).
                let cfl = max_step(0.4, s, vmax, 2.0 * s, step.nu, self.g);
                let left = until - self.t;
                let dt = left / (left / cfl).ceil();
                let mut f = Fluid {
                    x: &mut self.x,
                    v: &mut self.v,
                    mass: &mass,
                    accel: &accel,
                    rho: &mut self.rho,
                    kappa: &mut self.kappa,
                    kappa_v: &mut self.kappa_v,
                };
                self.stats = substep(&step, &mut f, dt, &clamp);
                self.dt = dt;
                self.t += dt;
            }
        }

        /// Each particle's pressure of the last constant-density solve, `rho_0 kappa / dt^2`,
        /// Pa.
        pub fn pressure(&self) -> Vec<f32> {
            self.kappa
                .iter()
                .map(|k| 1000.0 * k / (self.dt * self.dt))
                .collect()
        }

        pub fn kinetic_energy_per_kg(&self) -> f32 {
            self.v.iter().map(|u| 0.5 * u.length_squared()).sum::<f32>() / self.v.len() as f32
        }
    }

    /// A column of water `nx x ny x nz` particles of spacing `s` resting in an open box just
    /// wider than it, after `seconds`.
    pub(crate) fn column(
        (nx, ny, nz): (usize, usize, usize),
        s: f32,
        seconds: f32,
        tol: Tolerances,
    ) -> Tank {
        let mut t = Tank::block(
            (nx, ny, nz),
            s,
            (nx as f32 + 0.17) * s,
            (nz as f32 + 0.17) * s,
        );
        t.tol = tol;
        t.run(seconds);
        t
    }

    #[test]
    fn a_resting_column_keeps_its_rest_density_and_comes_to_rest() {
        let tol = Tolerances {
            density: 1e-3,
            divergence: 1e-3,
            max_iterations: 200,
        };
        let tank = column((6, 16, 6), 0.01, 1.5, tol);
        let (x, v, rho, stats) = (&tank.x, &tank.v, &tank.rho, tank.stats);
        assert!(!stats.capped, "{stats:?}");
        let mut r: Vec<f32> = rho.iter().map(|r| r / 1000.0).collect();
        r.sort_by(f32::total_cmp);
        let p95 = r[r.len() * 95 / 100];
        let median = r[r.len() / 2];
        let ke: f32 = v.iter().map(|u| 0.5 * u.length_squared()).sum::<f32>() / v.len() as f32;
        let top = x.iter().fold(0.0f32, |a, p| a.max(p.y));
        eprintln!(
            "median {median} p95 {p95} max {} ke {ke} top {top} {stats:?}",
            r[r.len() - 1]
        );
        assert!(p95 <= 1.01, "p95 density {p95}");
        assert!((median - 1.0).abs() < 0.01, "median density {median}");
        assert!(ke < 1e-4, "kinetic energy per kg {ke}");
        // Incompressible: the column keeps its height (16 layers of 1 cm).
        assert!((top - 0.155).abs() < 0.01, "top {top}");
    }

    #[test]
    fn a_substep_is_the_same_on_one_and_on_two_threads() {
        let tol = Tolerances {
            density: 1e-3,
            divergence: 1e-3,
            max_iterations: 100,
        };
        let on = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| column((5, 8, 5), 0.01, 0.05, tol))
        };
        let (a, b) = (on(1), on(2));
        assert!(
            a.x == b.x && a.v == b.v && a.rho == b.rho && a.kappa == b.kappa,
            "positions, velocities, densities or pressures differ"
        );
        assert_eq!(a.stats, b.stats);
    }

    #[test]
    fn a_wall_takes_half_the_kernel_at_its_surface_and_none_beyond_the_support() {
        let half = HalfSpace::new();
        let (phi0, a0) = half.at(0.0);
        assert!((phi0 - 0.5).abs() < 1e-4, "{phi0}");
        assert_eq!(half.at(1.0), (0.0, 0.0));
        // a = -dphi/dq, by central differences.
        let q = 0.37;
        let fd = (half.at(q - 1e-3).0 - half.at(q + 1e-3).0) / 2e-3;
        assert!(
            (fd - half.at(q).1).abs() < 1e-2 * fd,
            "{fd} {}",
            half.at(q).1
        );
        assert!(a0 > half.at(0.5).1);
    }

    #[test]
    fn a_resting_column_has_hydrostatic_pressure() {
        // 10 x 16 x 10 particles of 1 cm at a 0.01% density tolerance: p = rho_0 g (H - y)
        // below the free surface, with H the column's volume over the tank's floor area; the
        // pressure on the floor (the walls' pressure force over the floor area) rho_0 g H.
        let tol = Tolerances {
            density: 1e-4,
            divergence: 1e-3,
            max_iterations: 200,
        };
        let (nx, ny, nz, s) = (10, 16, 10, 0.01f32);
        let mut tank = Tank::block(
            (nx, ny, nz),
            s,
            (nx as f32 + 0.17) * s,
            (nz as f32 + 0.17) * s,
        );
        // A viscosity of 1e-3 m^2/s damps the settling (the rest state does not depend on it).
        (tank.tol, tank.nu) = (tol, 1e-3);
        tank.run(1.5);
        let p = tank.pressure();
        let area = tank.w * tank.d;
        let height = (nx * ny * nz) as f32 * s * s * s / area;
        let (rho0, g) = (1000.0f32, 9.81f32);
        // Away from the walls (2.5 spacings) and the free surface (two layers), the layer
        // means of the pressure against the hydrostatic law: a least-squares line p = p0 + b y.
        let (mut ys, mut ps) = (vec![], vec![]);
        for layer in 2..ny - 2 {
            let y0 = (layer as f32 + 0.085) * s;
            let sel: Vec<f32> = tank
                .x
                .iter()
                .zip(&p)
                .filter(|(x, _)| {
                    x.y >= y0
                        && x.y < y0 + s
                        && x.x.min(tank.w - x.x) > 2.5 * s
                        && x.z.min(tank.d - x.z) > 2.5 * s
                })
                .map(|(_, p)| *p)
                .collect();
            let mean = sel.iter().sum::<f32>() / sel.len().max(1) as f32;
            ys.push((y0 + 0.5 * s) as f64);
            ps.push(mean as f64);
        }
        let k = ys.len() as f64;
        let (my, mp) = (ys.iter().sum::<f64>() / k, ps.iter().sum::<f64>() / k);
        let slope = ys
            .iter()
            .zip(&ps)
            .map(|(y, p)| (y - my) * (p - mp))
            .sum::<f64>()
            / ys.iter().map(|y| (y - my).powi(2)).sum::<f64>();
        // Where the line reaches zero: the free surface it implies.
        let surface = my - mp / slope;
        let mut r: Vec<f32> = tank.rho.iter().map(|r| r / rho0).collect();
        let mean_density = r.iter().map(|&r| r as f64).sum::<f64>() / r.len() as f64;
        r.sort_by(f32::total_cmp);
        eprintln!(
            "dp/dy {slope:.1} Pa/m against {:.1}; surface {surface:.4} m against {height:.4} m; density mean {mean_density:.5} median {} p95 {}; {:?}",
            -(rho0 * g), r[r.len() / 2], r[r.len() * 95 / 100], tank.stats
        );
        let median = r[r.len() / 2] as f64;
        // Below the free surface (a kernel's support under the highest particle; the surface
        // layers lack neighbours, as in any SPH).
        let top = tank.x.iter().fold(0.0f32, |a, x| a.max(x.y));
        let inner: Vec<f64> = tank
            .x
            .iter()
            .zip(&tank.rho)
            .filter(|(x, _)| x.y < top - 2.0 * s)
            .map(|(_, r)| (r / rho0) as f64)
            .collect();
        let mut off: Vec<f64> = inner.iter().map(|r| (r - 1.0).abs()).collect();
        off.sort_by(f64::total_cmp);
        let p99 = off[off.len() * 99 / 100];
        let lowest = inner.iter().copied().fold(f64::INFINITY, f64::min);
        let highest = inner.iter().copied().fold(0.0, f64::max);
        // The floor's pressure carries the column's weight (the pressure on the floor is
        // rho_0 g H), and the guard none of it.
        let weight = (nx * ny * nz) as f64 * (rho0 * s * s * s * g) as f64;
        let floor = tank.stats.boundary_force.y as f64 / weight;
        let guard = tank.stats.guard_impulse.y as f64 / (tank.dt as f64 * weight);
        eprintln!("density {lowest} .. {highest} (99% within {p99}); floor force / weight {floor}; guard {guard}");

        assert!((median - 1.0).abs() < 1e-3, "median density {median} rho_0");
        // Hydrostatic density: 99% of the particles below the surface within 0.1% of rho_0,
        // next to the walls and the floor too; the rest (at the floor's edges, where a particle
        // below rest density gets no push from the walls) within 0.3%.
        assert!(p99 < 1e-3, "99% of the densities within {p99} of rho_0");
        assert!(
            lowest > 1.0 - 3e-3 && highest < 1.0 + 3e-3,
            "density {lowest} .. {highest} rho_0"
        );
        assert!(
            (mean_density - 1.0).abs() < 1e-3,
            "mean density {mean_density} rho_0"
        );
        assert!(
            (floor - 1.0).abs() < 1e-3,
            "the floor carries {floor} of the weight"
        );
        assert!(
            guard.abs() < 1e-3,
            "the guard carries {guard} of the weight"
        );
        assert!(
            (slope / -(rho0 as f64 * g as f64) - 1.0).abs() < 0.01,
            "dp/dy {slope} Pa/m"
        );
        assert!(
            (surface - height as f64).abs() < 0.5 * s as f64,
            "surface {surface} m"
        );
    }

    /// The points of the cubic lattice of spacing `s` (m) centred at `c` within `r` spacings of
    /// it: a drop.
    fn ball(c: Vec3, r: f32, s: f32) -> Vec<Vec3> {
        let k = r.ceil() as i32;
        let mut x = vec![];
        for i in -k..=k {
            for j in -k..=k {
                for l in -k..=k {
                    let o = Vec3::new(i as f32, j as f32, l as f32);
                    if o.length() <= r {
                        x.push(c + o * s);
                    }
                }
            }
        }
        x
    }

    /// A drop of `r` spacings of `s` (m) in zero gravity with the default tension coefficient,
    /// relaxed, stretched by 8% along x and let go: the angular frequency (1/s) and damping
    /// rate (1/s) of a damped cosine fitted to `<x^2> - <(y^2 + z^2) / 2>`, the fit's R^2, and
    /// the drop's radius (m).
    fn drop_oscillation(s: f32, r: f32, until: f32) -> (f64, f64, f64, f64) {
        let w = 4.0 * r * s + 0.1;
        let c = Vec3::splat(0.5 * w);
        let x = ball(c, r, s);
        let n = x.len();
        let gamma = crate::sph_fluid::DivergenceFree::default().surface_tension;
        let mut tank = Tank::new(x, s, w, w);
        (tank.nu, tank.gamma, tank.beta, tank.g) = (1e-3, gamma, 0.0, 0.0);
        tank.tol.divergence = 1e-2;
        // Relaxed from the lattice first (viscous), then stretched at rest.
        tank.run(0.5);
        let e = 1.08f32;
        let m = tank.x.iter().copied().sum::<Vec3>() / n as f32;
        for (p, v) in tank.x.iter_mut().zip(tank.v.iter_mut()) {
            let d = *p - m;
            *p = m + Vec3::new(d.x * e, d.y / e.sqrt(), d.z / e.sqrt());
            *v = Vec3::ZERO;
        }
        tank.kappa.iter_mut().for_each(|k| *k = 0.0);
        tank.kappa_v.iter_mut().for_each(|k| *k = 0.0);
        tank.nu = 1e-5;
        let t0 = tank.t;
        let dt = 0.005;
        let trace: Vec<(f64, f64)> = (1..=(until / dt) as usize)
            .map(|k| {
                tank.run(t0 + dt * k as f32);
                let m = tank.x.iter().copied().sum::<Vec3>() / n as f32;
                let y = tank
                    .x
                    .iter()
                    .map(|p| {
                        let d = *p - m;
                        (d.x * d.x - 0.5 * (d.y * d.y + d.z * d.z)) as f64
                    })
                    .sum::<f64>()
                    / n as f64;
                ((dt * k as f32) as f64, y)
            })
            .collect();
        assert_eq!(tank.x.len(), n);
        let radius = (n as f64 * (s as f64).powi(3) * 3.0 / (4.0 * std::f64::consts::PI)).cbrt();
        // y = exp(-l t) (a cos wt + b sin wt) + c: (w, l) on a grid, (a, b, c) by least
        // squares (normal equations, Cramer's rule).
        let omega0 = (8.0 * 0.072 / (1000.0 * radius.powi(3))).sqrt();
        let det = |m: &[[f64; 3]; 3]| {
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        };
        let mut best = (f64::MAX, 0.0, 0.0);
        for iw in 1..=800 {
            let om = omega0 * iw as f64 / 200.0;
            for il in 0..60 {
                let l = il as f64 * 0.25;
                let basis = |t: f64| {
                    let d = (-l * t).exp();
                    [d * (om * t).cos(), d * (om * t).sin(), 1.0]
                };
                let (mut a, mut b) = ([[0.0f64; 3]; 3], [0.0f64; 3]);
                for &(t, y) in &trace {
                    let f = basis(t);
                    for p in 0..3 {
                        for q in 0..3 {
                            a[p][q] += f[p] * f[q];
                        }
                        b[p] += f[p] * y;
                    }
                }
                let d0 = det(&a);
                if d0.abs() < 1e-300 {
                    continue;
                }
                let coef: [f64; 3] = std::array::from_fn(|p| {
                    let mut m2 = a;
                    for q in 0..3 {
                        m2[q][p] = b[q];
                    }
                    det(&m2) / d0
                });
                let res: f64 = trace
                    .iter()
                    .map(|&(t, y)| {
                        let f = basis(t);
                        (y - (coef[0] * f[0] + coef[1] * f[1] + coef[2])).powi(2)
                    })
                    .sum();
                if res < best.0 {
                    best = (res, om, l);
                }
            }
        }
        let mean = trace.iter().map(|p| p.1).sum::<f64>() / trace.len() as f64;
        let var: f64 = trace.iter().map(|p| (p.1 - mean).powi(2)).sum();
        (best.1, best.2, 1.0 - best.0 / var, radius)
    }

    /// Rayleigh (1879): a drop of radius R and surface tension sigma oscillates in its second
    /// mode at `omega^2 = 8 sigma / (rho R^3)`. A drop of 5 spacings' radius (515 particles of
    /// 5 mm, about the paper's scenes' water spacing) at the default gamma: the frequency of
    /// the damped cosine fitted to its deformation gives the model's sigma, which should be
    /// water's 0.072 N/m. Measured 0.086 N/m (gamma 0.05 gave 0.036, 0.09 gave 0.066). Akinci's
    /// gamma is not a tension: the tension it makes goes as gamma rho_0 h^2, so this holds at
    /// this resolution only (docs/water.md).
    #[test]
    fn a_drop_oscillates_at_rayleighs_frequency() {
        let (omega, damping, fit, radius) = drop_oscillation(0.005, 5.0, 2.5);
        let sigma = omega * omega * 1000.0 * radius.powi(3) / 8.0;
        eprintln!(
            "R {radius:.4} m: omega {omega:.2}/s, damping {damping:.2}/s, fit R^2 {fit:.3}, sigma {sigma:.4} N/m"
        );
        assert!(fit > 0.9, "not a damped oscillation (R^2 {fit})");
        assert!(
            (0.75 * 0.072..=1.3 * 0.072).contains(&sigma),
            "sigma {sigma} N/m (water: 0.072 N/m)"
        );
    }

    #[test]
    fn a_drop_on_a_floor_spreads_and_comes_to_rest() {
        let s = 0.005f32;
        let (w, r) = (40.0 * s, 3.5f32);
        let c = Vec3::new(0.5 * w, (r + 1.0) * s, 0.5 * w);
        let x = ball(c, r, s);
        let n = x.len();
        let mut tank = Tank::new(x, s, w, w);
        let d = crate::sph_fluid::DivergenceFree::default();
        (tank.nu, tank.gamma, tank.beta) = (d.kinematic_viscosity, d.surface_tension, d.adhesion);
        tank.tol.divergence = 1e-2;
        let radius = |t: &Tank| {
            t.x.iter()
                .map(|p| ((p.x - c.x).powi(2) + (p.z - c.z).powi(2)).sqrt())
                .fold(0.0f32, f32::max)
        };
        let r0 = radius(&tank);
        let mut trace = vec![];
        for k in 1..=30 {
            tank.run(0.1 * k as f32);
            trace.push(tank.kinetic_energy_per_kg());
        }
        let peak = trace.iter().cloned().fold(0.0f32, f32::max);
        let tail = trace[25..].iter().cloned().fold(0.0f32, f32::max);
        let top = tank.x.iter().fold(0.0f32, |a, p| a.max(p.y));
        eprintln!(
            "n {n} r0 {r0} r {} top {top} ke trace {trace:?}",
            radius(&tank)
        );
        assert_eq!(tank.x.len(), n);
        assert!(
            radius(&tank) > 1.3 * r0,
            "the drop did not spread: {r0} -> {}",
            radius(&tank)
        );
        assert!(
            tail < 1e-3 * peak,
            "kinetic energy in the last 0.5 s {tail} J/kg, peak {peak}"
        );
        assert!(top < 2.0 * r * s, "the drop is {top} m high");
    }

    #[test]
    fn a_dam_break_front_follows_martin_and_moyce() {
        use crate::water_probe::{interpolate, MARTIN_MOYCE_1125, MARTIN_MOYCE_225};
        let a = 0.05715f32;
        let s = a / 10.0;
        let mut tank = Tank::block((10, 20, 4), s, 5.0 * a, 4.17 * s);
        // The solver's defaults (kinematic viscosity 1e-4 m^2/s, divergence tolerance 1%).
        (tank.nu, tank.tol.divergence) = (1e-4, 1e-2);
        let scale = (2.0 * 9.81 / a).sqrt();
        let mut worst = 0.0f32;
        for &tt in &[0.85f32, 1.2, 1.6, 2.0, 2.3, 2.55, 2.95, 3.3] {
            tank.run(tt / scale);
            // The front: the farthest particle's far side.
            let z = (tank.x.iter().fold(0.0f32, |m, p| m.max(p.x)) + 0.5 * s) / a;
            // Martin & Moyce at a = 2.25 in and 1.125 in: the experiment's scatter.
            let lo = [
                interpolate(&MARTIN_MOYCE_225, tt as f64),
                interpolate(&MARTIN_MOYCE_1125, tt as f64),
            ];
            let known: Vec<f32> = lo.iter().flatten().map(|&z| z as f32).collect();
            let (min, max) = known
                .iter()
                .fold((f32::MAX, f32::MIN), |(a, b), &z| (a.min(z), b.max(z)));
            let off = if z < min {
                z / min - 1.0
            } else if z > max {
                z / max - 1.0
            } else {
                0.0
            };
            worst = worst.max(off.abs());
            eprintln!("T {tt}: Z {z:.3}, experiment {known:?}, outside by {off:+.3}");
        }
        assert!(worst < 0.1, "front off the experiments by {worst}");
    }

    #[test]
    fn the_ice_samples_give_a_slab_the_share_of_a_half_space() {
        // A slab of ice voxels of 5 mm, 4 cells deep, under a kernel of support 11.4 mm: the
        // samples' share at a height d above the slab's top face is the half space's phi(d / h).
        use icemelt_framework::glam::IVec3;
        use icemelt_framework::lattice::Lattice;
        let (a, h) = (0.005f32, 0.0114f32);
        let kernel = Cubic::new(h);
        let lat = Lattice::new([16, 8, 16], Vec3::ZERO, a);
        let mut x = vec![];
        for i in 0..16 {
            for j in 0..4 {
                for k in 0..16 {
                    x.push(lat.centre(IVec3::new(i, j, k)));
                }
            }
        }
        let v = lattice_volume(a, kernel);
        let b = Boundary::uniform(x, v, vec![], Vec3::ZERO, Vec3::splat(0.08), h);
        let half = HalfSpace::new();
        for &d in &[0.0f32, 0.002, 0.004, 0.006, 0.009] {
            // Over a cell corner and over a cell centre.
            for &(px, pz) in &[(0.04f32, 0.04f32), (0.0425, 0.0425)] {
                let p = Vec3::new(px, 4.0 * a + d, pz);
                let share: f32 =
                    b.x.iter()
                        .zip(&b.volume)
                        .map(|(q, v)| v * kernel.w((p - *q).length()))
                        .sum();
                let want = half.at(d / h).0;
                assert!(
                    (share - want).abs() < 0.03,
                    "at {d} m above the slab: share {share}, half space {want}"
                );
            }
        }
        // Incremental updates give what a fresh build gives, in the same order.
        let mut store = icemelt_framework::Store::new();
        store.set_lattice(lat);
        for i in 0..16 {
            for j in 0..4 {
                for k in 0..16 {
                    store.push(&[], Some(IVec3::new(i, j, k))).unwrap();
                }
            }
        }
        let (lo, hi) = (Vec3::ZERO, Vec3::splat(0.08));
        let mut ice = IceBoundary::default();
        let (_, first) = ice.update(store.lattice().unwrap(), vec![], lo, hi, kernel);
        assert_eq!(first, 1024);
        // Three cells melt, one settles onto the top.
        let gone: Vec<usize> = [
            IVec3::new(3, 3, 3),
            IVec3::new(10, 3, 1),
            IVec3::new(0, 0, 0),
        ]
        .iter()
        .map(|&c| store.lattice().unwrap().at(c).unwrap() as usize)
        .collect();
        store.remove(&gone);
        store.push(&[], Some(IVec3::new(5, 4, 5))).unwrap();
        let lat = store.lattice().unwrap();
        let (kept, changed) = ice.update(lat, vec![], lo, hi, kernel);
        assert_eq!(changed, 4);
        let kept = kept.x.clone();
        let mut other = IceBoundary::default();
        let (fresh, _) = other.update(lat, vec![], lo, hi, kernel);
        assert_eq!(kept, fresh.x);
        assert_eq!(kept.len(), 1024 - 3 + 1);
        let (_, again) = ice.update(lat, vec![], lo, hi, kernel);
        assert_eq!(again, 0);
    }
}
