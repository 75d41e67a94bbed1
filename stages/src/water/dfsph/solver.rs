//! One substep of the divergence-free solver (Bender & Koschier 2015, 2017): densities and
//! factors, the divergence solve, the non-pressure forces (tension, adhesion, viscosity, XSPH),
//! the constant-density solve and the collision guard; the substep length from CFL.

use super::lists::Lists;
use super::tension::{adhesion_shape32, cohesion, ADHESION_SCALE};
use super::{Boundary, Cubic, SolveStats, Tolerances};
use crate::support::constants::RHO_WATER;
use crate::water::neighbours::Grid;
use icemelt_framework::glam::Vec3;
use rayon::prelude::*;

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
    /// Contact-line friction k, 1/s ([`film_weight`]); 0 for none.
    pub friction: f32,
    /// The water particles a full neighbourhood holds ([`lattice_neighbours`] of the
    /// support in spacings).
    pub full: u32,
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

/// How thin a particle's film is, 0 to 1, from `n`, the water particles within its support
/// (itself included), and `full`, the particles a full neighbourhood holds
/// ([`lattice_neighbours`]): 1 at `n <= (FILM_FULL - FILM_SPAN) full` (a monolayer with gaps),
/// falling linearly to 0 at `FILM_FULL full`. At a support of 2 spacings a full neighbourhood
/// holds 27, a flat monolayer 9 (weight 0.67), the bottom layer of a two-layer sheet 18
/// (weight 0).
///
/// The contact-line friction `v <- v / (1 + dt k w)` acts on water within the support of
/// the solid with this weight. It stands in for the wall stress of a film thinner than the
/// particles resolve: a real puddle rests 2.7-3.8 mm thick, under a 5 mm spacing, so its
/// half-Poiseuille drag `3 nu / delta^2` (0.12 1/s for water) cannot act through the
/// resolved viscosity. With it at 20 1/s a 22 mL drop at the default viscosity pools into one
/// sheet instead of 20-50 beads, and the dam break's front lags Martin & Moyce by 3-4 points
/// more (docs/water.md).
pub fn film_weight(n: u32, full: u32) -> f32 {
    let full = full as f32;
    ((FILM_FULL * full - n as f32) / (FILM_SPAN * full)).clamp(0.0, 1.0)
}

/// See [`film_weight`]: 11 and 3 of 27 (measured on the drop and the dam break, docs/water.md).
const FILM_FULL: f32 = 11.0 / 27.0;
/// See [`film_weight`].
const FILM_SPAN: f32 = 3.0 / 27.0;

/// The points of a cubic lattice of unit spacing within `support` of one of them, itself
/// included: the water particles a full neighbourhood holds (27 at a support of 2).
pub fn lattice_neighbours(support: f32) -> u32 {
    let n = support.ceil() as i32;
    let h2 = support * support;
    let mut count = 0;
    for i in -n..=n {
        for j in -n..=n {
            for k in -n..=n {
                if ((i * i + j * j + k * k) as f32) < h2 {
                    count += 1;
                }
            }
        }
    }
    count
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
    if s.friction > 0.0 {
        // Contact-line friction on the film touching the solid, implicit (stable at any dt).
        for (i, v) in f.v.iter_mut().enumerate() {
            if lists.wall_of(i).is_empty() && wall_grad[i] == Vec3::ZERO {
                continue;
            }
            let w = film_weight(lists.fluid_of(i).len() as u32 + 1, s.full);
            if w > 0.0 {
                *v /= 1.0 + dt * s.friction * w;
            }
        }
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
