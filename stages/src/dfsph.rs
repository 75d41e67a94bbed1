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
//!    at most 1% of compression per particle is removed per substep, see `MAX_CORRECTION`);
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
        HalfSpace {
            phi: (0..=Self::N).map(|i| phi[i * 64] as f32).collect(),
            a: (0..=Self::N).map(|i| a[i * 64] as f32).collect(),
        }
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

/// The solid around the fluid: flat walls (volume maps) and boundary samples (Akinci et al.
/// 2012) with their volumes.
pub struct Boundary {
    /// Flat walls.
    pub walls: Vec<Wall>,
    /// Sample positions, m.
    pub x: Vec<Vec3>,
    /// Sample volumes `V_b = 1 / sum_k W_bk`, m^3.
    pub volume: Vec<f32>,
    grid: Grid,
    half: HalfSpace,
}

impl Boundary {
    /// Boundary samples at `x` inside `lo .. hi`, their volumes computed for kernel `kernel`.
    pub fn new(x: Vec<Vec3>, lo: Vec3, hi: Vec3, kernel: Cubic) -> Self {
        let grid = Grid::build(&x, lo, hi, kernel.h);
        let volume = (0..x.len())
            .into_par_iter()
            .map(|b| {
                let mut sum = 0.0f32;
                for run in grid.rows(x[b]) {
                    for &k in &grid.sorted[run] {
                        sum += kernel.w((x[b] - x[k as usize]).length());
                    }
                }
                1.0 / sum.max(f32::MIN_POSITIVE)
            })
            .collect();
        Boundary {
            walls: vec![],
            x,
            volume,
            grid,
            half: HalfSpace::new(),
        }
    }

    /// Flat walls only.
    pub fn walls(walls: Vec<Wall>) -> Self {
        Boundary {
            walls,
            x: vec![],
            volume: vec![],
            grid: Grid::build(&[], Vec3::ZERO, Vec3::ONE, 1.0),
            half: HalfSpace::new(),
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
            if let Some((lo, hi)) = w.rect {
                if x.x < lo.x || x.x > hi.x || x.z < lo.z || x.z > hi.z {
                    continue;
                }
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
}

/// Partners of one particle and the kernel gradient at each.
type Partners = Vec<(u32, Vec3)>;

/// A particle's neighbours within h, with the kernel gradients at them.
#[derive(Default)]
struct Lists {
    /// Fluid partners and grad W_ij, one particle's after another.
    fluid: Vec<(u32, Vec3)>,
    /// End of each particle's fluid list.
    fluid_end: Vec<u32>,
    /// Boundary partners and grad W_ib.
    wall: Vec<(u32, Vec3)>,
    /// End of each particle's boundary list.
    wall_end: Vec<u32>,
}

impl Lists {
    fn fluid_of(&self, i: usize) -> &[(u32, Vec3)] {
        let a = if i == 0 {
            0
        } else {
            self.fluid_end[i - 1] as usize
        };
        &self.fluid[a..self.fluid_end[i] as usize]
    }
    fn wall_of(&self, i: usize) -> &[(u32, Vec3)] {
        let a = if i == 0 {
            0
        } else {
            self.wall_end[i - 1] as usize
        };
        &self.wall[a..self.wall_end[i] as usize]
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
    /// Rest density, kg/m^3.
    pub rho0: f32,
    /// Kinematic viscosity of the Monaghan term, m^2/s.
    pub nu: f32,
    /// Tolerances.
    pub tol: Tolerances,
    /// Boundary samples.
    pub boundary: &'a Boundary,
    /// The grid cell box for the fluid: lowest and highest corner, m.
    pub lo: Vec3,
    /// Highest corner, m.
    pub hi: Vec3,
}

/// The longest substep for particles of spacing `spacing` (m) moving at most at `vmax` (m/s):
/// `cfl spacing / vmax` (the velocity CFL of SPlisHSPlasH), and `h^2 / (80 nu)` for the
/// explicit viscosity (larger steps made a resting column jitter at 1 m/s in a test).
pub fn max_step(cfl: f32, spacing: f32, vmax: f32, h: f32, nu: f32) -> f32 {
    let cfl = cfl * spacing / vmax.max(1e-9);
    if nu > 0.0 {
        cfl.min(h * h / (80.0 * nu))
    } else {
        cfl
    }
}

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
    let grid = Grid::build(f.x, s.lo, s.hi, kernel.h);
    let b = s.boundary;
    // Neighbour lists with gradients (a gather per particle, in the grid's fixed order).
    let per: Vec<(Partners, Partners)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let xi = f.x[i];
            let h2 = kernel.h * kernel.h;
            let mut fl = vec![];
            for run in grid.rows(xi) {
                for &j in &grid.sorted[run] {
                    let d = xi - f.x[j as usize];
                    if j as usize != i && d.length_squared() < h2 {
                        fl.push((j, kernel.grad(d)));
                    }
                }
            }
            let mut wl = vec![];
            if !b.x.is_empty() {
                for run in b.grid.rows(xi) {
                    for &k in &b.grid.sorted[run] {
                        let d = xi - b.x[k as usize];
                        if d.length_squared() < h2 {
                            wl.push((k, kernel.grad(d)));
                        }
                    }
                }
            }
            (fl, wl)
        })
        .collect();
    let mut lists = Lists::default();
    for (fl, wl) in per {
        lists.fluid.extend(fl);
        lists.fluid_end.push(lists.fluid.len() as u32);
        lists.wall.extend(wl);
        lists.wall_end.push(lists.wall.len() as u32);
    }
    let vol: Vec<f32> = f.mass.iter().map(|m| m / rho0).collect();
    // Densities and factors.
    let (x, mass) = (&*f.x, f.mass);
    let dens_factor: Vec<(f32, f32)> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut rho = mass[i] * kernel.w(0.0);
            let mut g = Vec3::ZERO;
            let mut sq = 0.0f32;
            for &(j, gw) in lists.fluid_of(i) {
                let j = j as usize;
                rho += mass[j] * kernel.w((x[i] - x[j]).length());
                let t = gw * vol[j];
                g += t;
                sq += t.length_squared();
            }
            for &(k, gw) in lists.wall_of(i) {
                let k = k as usize;
                rho += rho0 * b.volume[k] * kernel.w((x[i] - b.x[k]).length());
                g += gw * b.volume[k];
            }
            let (phi, gphi) = b.wall_terms(x[i], kernel.h);
            rho += rho0 * phi;
            g += gphi;
            let denom = g.length_squared() + sq;
            (rho, if denom > 1e-6 { 1.0 / denom } else { 0.0 })
        })
        .collect();
    for (r, (rho, _)) in f.rho.iter_mut().zip(&dens_factor) {
        *r = *rho;
    }
    let factor: Vec<f32> = dens_factor.iter().map(|d| d.1).collect();
    // The flat walls' kernel gradient at each particle (fixed during the substep).
    let wall_grad: Vec<Vec3> = x.par_iter().map(|&p| b.wall_terms(p, kernel.h).1).collect();
    let mut stats = SolveStats::default();
    // Relative density change rate of each particle at the current velocities.
    let rate = |v: &[Vec3], i: usize| -> f32 {
        let mut d = 0.0f32;
        for &(j, gw) in lists.fluid_of(i) {
            d += vol[j as usize] * (v[i] - v[j as usize]).dot(gw);
        }
        for &(k, gw) in lists.wall_of(i) {
            d += b.volume[k as usize] * v[i].dot(gw);
        }
        d + v[i].dot(wall_grad[i])
    };
    // One Jacobi update of the velocities by the stiffnesses `k` (per unit of dt).
    let apply = |v: &mut [Vec3], k: &[f32], dt: f32| {
        let dv: Vec<Vec3> = (0..n)
            .into_par_iter()
            .map(|i| {
                let mut a = Vec3::ZERO;
                for &(j, gw) in lists.fluid_of(i) {
                    a += gw * (vol[j as usize] * (k[i] + k[j as usize]));
                }
                for &(kb, gw) in lists.wall_of(i) {
                    a += gw * (b.volume[kb as usize] * k[i]);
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
    let other: Vec<Vec3> = (0..n)
        .into_par_iter()
        .map(|i| {
            let mut a = f.accel[i];
            if s.nu > 0.0 {
                let mut sum = Vec3::ZERO;
                for &(j, gw) in lists.fluid_of(i) {
                    let j = j as usize;
                    let xij = x[i] - x[j];
                    let vij = f.v[i] - f.v[j];
                    sum +=
                        gw * (mass[j] / rho[j] * vij.dot(xij) / (xij.length_squared() + 0.01 * h2));
                }
                a += sum * (10.0 * s.nu);
            }
            a
        })
        .collect();
    for (v, a) in f.v.iter_mut().zip(&other) {
        *v += *a * dt;
    }
    // 4. Constant-density solve, warm-started the same way.
    let density_error = |v: &[Vec3]| -> Vec<f32> {
        (0..n)
            .into_par_iter()
            .map(|i| ((rho[i] / rho0 + dt * rate(v, i)).max(1.0) - 1.0).min(MAX_CORRECTION))
            .collect()
    };
    let mut err_i = density_error(f.v);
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
        stats.density_error = err;
        stats.density_iterations = it;
        if err <= s.tol.density && it >= 2 {
            break;
        }
        if it == s.tol.max_iterations {
            stats.capped = true;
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
    for (kp, s) in f.kappa.iter_mut().zip(&k_sum) {
        *kp = s * dt * dt;
    }
    // 5. Positions, with the collision guard.
    f.x.par_iter_mut()
        .zip(f.v.par_iter_mut())
        .for_each(|(x, v)| {
            (*x, *v) = collide(*x, *x + *v * dt, *v);
        });
    stats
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
/// [`substep`]; ice voxels are collisions (their boundary samples are to come). Records the
/// substeps, the fastest water, the solves' iterations and the largest mean density error.
pub fn run(sph: &SphFluid, d: &DivergenceFree, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
    let scene = ctx.scene();
    let lat = ctx
        .lattice()?
        .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
    let water: Vec<usize> = water_indices(&ctx.read::<u32>(PHASE.name)?)
        .into_iter()
        .map(|i| i as usize)
        .collect();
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
    let spacing = (mass.iter().fold(0.0f32, |a, &m| a.max(m)) / rho0).cbrt();
    let h = sph.support * spacing;
    let kernel = Cubic::new(h);
    let (lo, hi) = (scene.domain.min, scene.domain.max);
    let boundary = Boundary::walls(scene_walls(scene));
    let step = Step {
        kernel,
        rho0,
        nu: d.kinematic_viscosity,
        tol: Tolerances {
            density: d.density_tolerance,
            divergence: d.divergence_tolerance,
            max_iterations: d.max_iterations,
        },
        boundary: &boundary,
        lo,
        hi,
    };
    let walls = Walls {
        planes: &scene.planes,
        lattice: lat,
        lo,
        hi,
        radius: 0.5 * spacing,
        restitution: sph.restitution,
    };
    let collide = |a: Vec3, b: Vec3, u: Vec3| walls.collide(a, b, u);
    let mut rho = vec![rho0; n];
    let (mut kappa, mut kappa_v) = (vec![0.0f32; n], vec![0.0f32; n]);
    let dt_total = ctx.dt() as f32;
    let (mut t, mut steps, mut fastest) = (0.0f32, 0u32, 0.0f32);
    let (mut iterations, mut worst) = (0u64, 0.0f32);
    while t < dt_total {
        let vmax = v.iter().fold(0.0f32, |a, u| a.max(u.length()));
        fastest = fastest.max(vmax);
        let longest = max_step(sph.cfl, spacing, vmax, h, step.nu);
        let left = dt_total - t;
        let dt = left / (left / longest).ceil().max(1.0);
        if !(dt > 0.0 && dt.is_finite()) {
            break;
        }
        steps += 1;
        if steps > sph.max_substeps {
            return Err(StageError::input(format!(
                "SphFluid.max_substeps: the water needs more than {} substeps in a step of {dt_total} s (max speed {vmax:.3} m/s); raise max_substeps or use more scene substeps",
                sph.max_substeps
            )));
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
            return Err(StageError::input(format!(
                "SphFluid.pressure.DivergenceFree.max_iterations: the solves did not reach their tolerances in {} iterations (mean density error {:.2e}, tolerance {:.1e}); raise max_iterations or the tolerances",
                d.max_iterations, stats.density_error, d.density_tolerance
            )));
        }
        iterations += (stats.density_iterations + stats.divergence_iterations) as u64;
        worst = worst.max(stats.density_error);
        t += dt;
    }
    {
        let mut p = ctx.write::<Vec3>(POSITION.name)?;
        let mut u = ctx.write::<Vec3>(VELOCITY.name)?;
        let mut r = ctx.write::<f32>(DENSITY.name)?;
        let mut age = ctx.write::<f32>(AGE.name)?;
        for (k, &i) in water.iter().enumerate() {
            p[i] = x[k];
            u[i] = v[k];
            r[i] = rho[k];
            age[i] += dt_total;
        }
    }
    record_substeps(ctx, steps, fastest);
    ctx.record_sum("sph_solver_iterations", iterations as f64);
    ctx.record_max("sph_density_error", worst as f64);
    Ok(())
}

/// The most compression a particle's constant-density solve removes in one substep (1%): a
/// water particle born overlapping others (emission at the ice) is pushed out over several
/// substeps at a few cm/s instead of at `error x spacing / dt` in one (6 m/s was seen).
const MAX_CORRECTION: f32 = 0.01;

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
mod tests {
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
    }

    /// A column of water `nx x ny x nz` particles of spacing `s` resting in an open box whose
    /// floor and walls are boundary samples at spacing `s`; returns (positions, velocities,
    /// densities) after `seconds` and the last substep's stats.
    pub(crate) fn column(
        (nx, ny, nz): (usize, usize, usize),
        s: f32,
        seconds: f32,
        tol: Tolerances,
    ) -> (Vec<Vec3>, Vec<Vec3>, Vec<f32>, SolveStats) {
        let rho0 = 1000.0f32;
        let kernel = Cubic::new(2.0 * s);
        let (w, d, top) = (
            (nx as f32 + 0.17) * s,
            (nz as f32 + 0.17) * s,
            2.0 * ny as f32 * s,
        );
        let walls = vec![
            Wall::new(Vec3::Y, 0.0),
            Wall::new(Vec3::X, 0.0),
            Wall::new(-Vec3::X, -w),
            Wall::new(Vec3::Z, 0.0),
            Wall::new(-Vec3::Z, -d),
        ];
        let (lo, hi) = (Vec3::splat(-0.1), Vec3::new(w + 0.1, top + 0.1, d + 0.1));
        let boundary = Boundary::walls(walls);
        let mut x = vec![];
        for j in 0..ny {
            for k in 0..nz {
                for i in 0..nx {
                    // 0.585 spacings from each wall: where the walls' share balances the lattice's.
                    x.push(Vec3::new(i as f32 + 0.585, j as f32 + 0.585, k as f32 + 0.585) * s);
                }
            }
        }
        let n = x.len();
        let mut v = vec![Vec3::ZERO; n];
        let mass = vec![rho0 * s * s * s; n];
        let accel = vec![Vec3::new(0.0, -9.81, 0.0); n];
        let mut rho = vec![rho0; n];
        let (mut kappa, mut kappa_v) = (vec![0.0; n], vec![0.0; n]);
        let step = Step {
            kernel,
            rho0,
            nu: 0.01,
            tol,
            boundary: &boundary,
            lo,
            hi,
        };
        let (mut t, mut stats) = (0.0f32, SolveStats::default());
        let clamp = |_x0: Vec3, x1: Vec3, v: Vec3| {
            let c = x1.clamp(
                Vec3::splat(0.25 * s),
                Vec3::new(w - 0.25 * s, top, d - 0.25 * s),
            );
            (c, if c == x1 { v } else { Vec3::ZERO })
        };
        while t < seconds {
            let vmax = v.iter().fold(0.0f32, |a, u| a.max(u.length()));
            // Equal substeps to the end (no sliver of a step at the end).
            let cfl = max_step(0.2, s, vmax, 2.0 * s, step.nu).min(0.004);
            let dt = (seconds - t) / ((seconds - t) / cfl).ceil();
            let mut f = Fluid {
                x: &mut x,
                v: &mut v,
                mass: &mass,
                accel: &accel,
                rho: &mut rho,
                kappa: &mut kappa,
                kappa_v: &mut kappa_v,
            };
            stats = substep(&step, &mut f, dt, &clamp);
            t += dt;
        }
        (x, v, rho, stats)
    }

    #[test]
    fn a_resting_column_keeps_its_rest_density_and_comes_to_rest() {
        let tol = Tolerances {
            density: 1e-3,
            divergence: 1e-3,
            max_iterations: 200,
        };
        let (x, v, rho, stats) = column((6, 16, 6), 0.01, 1.5, tol);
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
            a.0 == b.0 && a.1 == b.1 && a.2 == b.2,
            "positions, velocities or densities differ"
        );
        assert_eq!(a.3, b.3);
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
}
