//! Divergence-free SPH (Bender & Koschier 2015, 2017) with boundary particles (Akinci et al.
//! 2012): the incompressible pressure model of [`SphFluid`](crate::water::sph::SphFluid).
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
//!    predicted velocities; on water touching the solid in a film at most a monolayer thick,
//!    the contact-line friction `v <- v / (1 + dt k w)` ([`film_weight`]);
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

pub mod boundary;
#[cfg(feature = "gpu")]
pub mod device;
pub mod kernel;
mod lists;
pub mod solver;
mod tension;
#[cfg(test)]
pub(crate) mod tests;

#[cfg(feature = "gpu")]
pub(crate) use boundary::half_space_table;
pub use boundary::{lattice_volume, Boundary, IceBoundary, Wall};
pub use kernel::Cubic;
pub use solver::{densities, film_weight, lattice_neighbours, max_step, substep, Fluid, Step};
pub(crate) use solver::{Totals, GUARD};

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::Facing;
use icemelt_framework::{StageCtx, StageError};

use crate::support::constants::RHO_WATER;
use crate::support::fields::*;
use crate::water::neighbours::Grid;
use crate::water::sph::{record_substeps, DivergenceFree, SphFluid, Walls};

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

/// The flat walls of a scene: its floors, tables and ceilings (tables over their rectangle)
/// and the six sides of the domain.
pub fn scene_walls(scene: &icemelt_framework::world::World) -> Vec<Wall> {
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
    let scene = ctx.world();
    let lat = ctx
        .lattice()?
        .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
    let water: Vec<usize> = water_indices(&ctx.read(&PHASE)?)
        .into_iter()
        .map(|i| i as usize)
        .collect();
    let spacing = {
        let m = ctx.read(&MASS)?;
        water_spacing(water.iter().map(|&i| m[i]))
    };
    // The water in the order of a grid of cells of a few spacings (neighbours close in
    // memory); the order follows from the positions alone, so a resumed run takes the same.
    let water: Vec<usize> = {
        let p = ctx.read(&POSITION)?;
        let pts: Vec<Vec3> = water.iter().map(|&i| p[i]).collect();
        let cell = 2.0 * spacing;
        let grid = Grid::build(&pts, scene.domain.min, scene.domain.max, cell.max(1e-6));
        grid.sorted.iter().map(|&k| water[k as usize]).collect()
    };
    let (mut x, mut v, mass, accel) = {
        let (p, u, m, e) = (
            ctx.read(&POSITION)?,
            ctx.read(&VELOCITY)?,
            ctx.read(&MASS)?,
            ctx.read(&EXTERNAL_ACCEL)?,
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
        friction: d.contact_friction,
        full: lattice_neighbours(sph.support),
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
        let mut p = ctx.write(&POSITION)?;
        let mut u = ctx.write(&VELOCITY)?;
        let mut r = ctx.write(&DENSITY)?;
        let mut pr = ctx.write(&PRESSURE)?;
        let mut age = ctx.write(&AGE)?;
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

/// Records a step's [`Totals`] for water particles of masses `mass` (kg).
pub(crate) fn record(ctx: &mut StageCtx<'_>, t: &Totals, mass: &[f32]) {
    record_substeps(ctx, t.steps, t.fastest);
    ctx.record_sum("sph_solver_iterations", t.iterations as f64);
    ctx.record_max("sph_density_error", t.worst as f64);
    ctx.record_max("sph_boundary_samples", t.samples as f64);
    // Who carries the water's weight over the step: the solid's pressure (1 for water at
    // rest on a floor) or the collision guard (0 when the pressure holds it by itself).
    let gravity = ctx.world().gravity;
    let g = gravity.length();
    let weight: f64 = mass.iter().map(|&m| (m * g) as f64).sum();
    if weight > 0.0 && t.time > 0.0 {
        let up = -gravity / g;
        let per = |j: Vec3| up.dot(j) as f64 / (weight * t.time as f64);
        ctx.record("sph_pressure_support", per(t.pressure_impulse));
        ctx.record("sph_guard_support", per(t.guard_impulse));
    }
}
