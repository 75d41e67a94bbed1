//! Boundaries that count (Akinci et al. 2012, volume maps after Bender et al. 2019): the domain walls,
//! floors, tables and ceilings as half-spaces with tabulated kernel integrals, and the ice as
//! boundary samples of its lattice, updated where the ice melted or settled.

use super::kernel::Cubic;
use super::tension::{adhesion_shape, ADHESION_SCALE};
use crate::water::neighbours::Grid;
use icemelt_framework::glam::Vec3;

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
pub(super) struct HalfSpace {
    pub(super) phi: Vec<f32>,
    pub(super) a: Vec<f32>,
    /// `adh(q)`: the normal component of the adhesion kernel (Akinci et al. 2013, unit
    /// support, without its 0.007) integrated over the half space.
    pub(super) adh: Vec<f32>,
    /// `(t, n)`: the Monaghan viscosity's kernel factor `u_t^2 W'(u) / (u (u^2 + 0.01))` (and
    /// with `u_n^2`) integrated over the half space (unit support; negative: a drag).
    pub(super) drag: Vec<(f32, f32)>,
}

impl HalfSpace {
    pub(super) const N: usize = 1024;

    pub(super) fn new() -> Self {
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
    pub(super) fn at(&self, q: f32) -> (f32, f32) {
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
#[cfg(feature = "gpu")]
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
    pub(super) grid: Grid,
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
    pub(super) fn wall_terms(&self, x: Vec3, h: f32) -> (f32, Vec3) {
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
    pub(super) fn wall_drag(&self, x: Vec3, v: Vec3, h: f32) -> Vec3 {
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
    pub(super) fn wall_adhesion(&self, x: Vec3, h: f32) -> Vec3 {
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
/// Kept between steps and updated only where cells melted or settled: each call asks the
/// lattice which cells were filled or emptied since the last call (a
/// [`Watch`](icemelt_framework::lattice::Watch) over its changed bricks) and inserts or
/// removes just those; the sample order is always ascending cell index, so a resumed run
/// (which rebuilds it whole) sums in the same order as an uninterrupted one.
#[derive(Default)]
pub struct IceBoundary {
    /// The lattice's occupancy changes since the last update.
    watch: icemelt_framework::lattice::Watch,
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
        if self.key.as_ref() != Some(&key) || self.boundary.is_none() {
            self.watch = icemelt_framework::lattice::Watch::default();
            self.key = Some(key);
        }
        let changed = match self.watch.changes(lat) {
            None => {
                self.cells = lat.occupied_cells().map(|(l, _)| l).collect();
                self.cells.len()
            }
            Some(changes) => {
                for &(l, now) in &changes {
                    if now {
                        self.cells.insert(l);
                    } else {
                        self.cells.remove(&l);
                    }
                }
                changes.len()
            }
        };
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
