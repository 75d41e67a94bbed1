//! The divergence-free solver (Bender & Koschier 2015, 2017) of [`SphFluid`] on the device:
//! [`crate::water::dfsph::substep`]'s five parts in WGSL (`shaders/dfsph.wgsl`) over the device
//! mirrors of the store, with the same boundary (the ice's samples of
//! [`IceBoundary`], Akinci et al. 2012, and the flat walls' volume maps), surface tension and
//! adhesion (Akinci et al. 2013), viscosity and collision guard.
//!
//! Per substep the host reads back 8 words of solver state per batch of Jacobi iterations (the
//! kernels decide on the device whether a solve goes on; a finished solve turns the rest of
//! its batch into no-ops) and the fastest speed (4 bytes) to choose the next substep's length
//! as the CPU does. The solid's pressure impulse and the guard's are summed per particle on
//! the device and added up on the host in particle order at the end of the step.
//!
//! It differs from the CPU path only in rounding: the water stays in store order (the CPU
//! sorts it by cell) and the neighbours are visited cell by cell (cells of the support
//! radius, the CPU's are half of it), so sums add in another order; the solves' means are
//! reduced in f32 (the CPU's in f64). Two device runs are identical.

use icemelt_framework::bytemuck;
use icemelt_framework::glam::Vec3;
use icemelt_framework::gpu::{groups, Gpu};
use icemelt_framework::wgpu;
use icemelt_framework::{StageCtx, StageError};

use crate::support::constants::RHO_WATER;
use crate::support::device_tables::{kernel, plane_table, DeviceGrid, GRID_KERNELS};
use crate::support::fields::*;
use crate::water::dfsph::{
    capped, half_space_table, max_step, record, scene_walls, too_many_substeps, Cubic, IceBoundary,
    Totals, GUARD,
};
use crate::water::neighbours::Grid;
use crate::water::sph::device::store_bindings;
use crate::water::sph::{DivergenceFree, SphFluid};

/// The kernels of the device path.
const DFSPH_WGSL: &str = concat!(
    include_str!("../../support/shaders/grid.wgsl"),
    include_str!("../shaders/dfsph.wgsl"),
    include_str!("../shaders/water_shared.wgsl"),
    include_str!("../../support/shaders/lattice.wgsl")
);

/// Bindings each kernel of `shaders/dfsph.wgsl` uses (the grid's come from [`GRID_KERNELS`]).
const DFSPH_KERNELS: [(&str, &[u32]); 23] = [
    ("gather", &[0, 1, 2, 3, 4, 5, 8, 9, 11, 21, 22, 41]),
    ("clear_maxima", &[17]),
    ("speed_max", &[0, 9, 17]),
    (
        "df_densities",
        &[0, 8, 12, 14, 15, 16, 30, 34, 35, 36, 37, 38, 39],
    ),
    ("div_rate", &[0, 8, 9, 15, 25, 28, 29, 30, 34, 35, 36, 37]),
    ("div_warm", &[0, 20, 22, 23, 24, 25]),
    ("set_k_div", &[0, 14, 20, 23, 24, 25, 29]),
    ("apply", &[0, 8, 9, 15, 20, 24, 29, 30, 34, 35, 36, 37]),
    ("reset_state", &[29]),
    ("reduce_div", &[0, 20, 28, 29]),
    ("div_finish", &[0, 20, 22, 23]),
    ("df_normals", &[0, 8, 12, 30, 34, 35, 40]),
    (
        "other",
        &[0, 8, 9, 10, 11, 12, 15, 20, 30, 34, 35, 36, 37, 38, 39, 40],
    ),
    ("add_dv", &[0, 9, 10]),
    ("xsph", &[0, 8, 9, 10, 12, 30, 34, 35]),
    ("dens_prep", &[0, 9, 12, 20, 26, 27]),
    (
        "dens_err",
        &[0, 8, 9, 12, 14, 15, 20, 25, 26, 28, 29, 30, 34, 35, 36, 37],
    ),
    ("dens_warm", &[0, 20, 21, 23, 24, 25]),
    ("set_k_dens", &[0, 14, 20, 23, 24, 25, 29]),
    ("reduce_dens", &[0, 28, 29]),
    (
        "dens_finish",
        &[0, 8, 9, 16, 20, 21, 22, 23, 26, 27, 30, 34, 35, 41],
    ),
    ("df_integrate", &[0, 8, 9, 17, 18, 19, 20, 41]),
    ("df_scatter_back", &[0, 1, 2, 3, 6, 7, 8, 9, 12, 13, 20, 21]),
];

/// Jacobi iterations queued per read of the solver state: the divergence solve's and the
/// constant-density solve's (what they usually need in a substep of the shipped scenes).
const BATCH: (usize, usize) = (2, 4);

/// [`SphFluid`]'s step with the divergence-free solver on the device; see the module doc.
pub(crate) fn run(
    sph: &SphFluid,
    d: &DivergenceFree,
    ice: &mut IceBoundary,
    ctx: &mut StageCtx<'_>,
) -> Result<(), StageError> {
    let water = water_indices(&ctx.read(&PHASE)?);
    let mass: Vec<f32> = {
        let m = ctx.read(&MASS)?;
        water.iter().map(|&i| m[i as usize]).collect()
    };
    if water.is_empty() {
        return Ok(());
    }
    let totals = {
        let gpu = ctx
            .gpu()
            .ok_or_else(|| StageError::Other("no device".into()))?;
        substeps(sph, d, ice, ctx, gpu, &water, &mass)?
    };
    record(ctx, &totals, &mass);
    Ok(())
}

/// The step's substeps on the device; the totals to record.
fn substeps(
    sph: &SphFluid,
    d: &DivergenceFree,
    ice: &mut IceBoundary,
    ctx: &StageCtx<'_>,
    gpu: &Gpu,
    water: &[u32],
    mass: &[f32],
) -> Result<Totals, StageError> {
    let scene = ctx.world();
    let lat = ctx
        .lattice()?
        .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
    let nw = water.len();
    let spacing = water_spacing(mass.iter().copied());
    let rho0 = RHO_WATER as f32;
    let h = sph.support * spacing;
    let kernel_shape = Cubic::new(h);
    let (lo, hi) = (scene.domain.min, scene.domain.max);
    let walls = scene_walls(scene);
    let (boundary, _) = ice.update(lat, walls.clone(), lo, hi, kernel_shape);
    let samples = boundary.x.len();
    let dt_total = ctx.dt() as f32;
    let g = scene.gravity.length();
    let parts = groups(nw, 64);

    // Uniforms and tables.
    let f = |v: f32| v.to_le_bytes();
    let u = |v: u32| v.to_le_bytes();
    let v3 = |v: Vec3| [f(v.x), f(v.y), f(v.z)].concat();
    let params: Vec<u8> = [
        v3(lo),
        f(h).to_vec(),
        v3(hi),
        f(GUARD * spacing).to_vec(),
        [
            u(nw as u32),
            u(walls.len() as u32),
            u(scene.planes.len() as u32),
            u(d.max_iterations),
        ]
        .concat(),
        [u(lat.dims[0]), u(lat.dims[1]), u(lat.dims[2]), u(parts)].concat(),
        v3(lat.origin),
        f(lat.spacing).to_vec(),
        [
            f(rho0),
            f(8.0 / (std::f32::consts::PI * h * h * h)),
            f(spacing),
            f(sph.restitution),
        ]
        .concat(),
        [
            f(d.kinematic_viscosity),
            f(d.surface_tension),
            f(d.adhesion),
            f(d.xsph),
        ]
        .concat(),
        [
            f(d.density_tolerance),
            f(d.divergence_tolerance),
            f(dt_total),
            f(d.contact_friction),
        ]
        .concat(),
        v3(scene.gravity),
        f(crate::water::dfsph::lattice_neighbours(sph.support) as f32).to_vec(),
    ]
    .concat();
    let wall_rows: Vec<[f32; 4]> = walls
        .iter()
        .flat_map(|w| {
            let r = w
                .rect
                .map_or([-f32::MAX, -f32::MAX, f32::MAX, f32::MAX], |(a, b)| {
                    [a.x, a.z, b.x, b.z]
                });
            [[w.n.x, w.n.y, w.n.z, w.offset], r]
        })
        .collect();
    // The boundary samples by cell of the fluid grid's cells (edge h), with their volumes.
    let bgrid = Grid::build(&boundary.x, lo, hi, h);
    let mut bsamples: Vec<[f32; 4]> = bgrid
        .sorted
        .iter()
        .map(|&k| {
            let x = boundary.x[k as usize];
            [x.x, x.y, x.z, boundary.volume[k as usize]]
        })
        .collect();
    if bsamples.is_empty() {
        bsamples.push([0.0; 4]);
    }
    let storage = wgpu::BufferUsages::STORAGE;
    let cast = |rows: &[[f32; 4]]| bytemuck::cast_slice::<[f32; 4], u8>(rows).to_vec();
    let uniform = ctx.upload("dfsph params", &params, wgpu::BufferUsages::UNIFORM)?;
    let step_dt = ctx.upload("dfsph dt", &[0u8; 16], wgpu::BufferUsages::UNIFORM)?;
    let water_buf = ctx.upload("water", bytemuck::cast_slice(water), storage)?;
    let planes_buf = ctx.upload("planes", &cast(&plane_table(scene)), storage)?;
    let walls_buf = ctx.upload("walls", &cast(&wall_rows), storage)?;
    let tables_buf = ctx.upload("half space", &cast(&half_space_table()), storage)?;
    let bsamples_buf = ctx.upload("boundary samples", &cast(&bsamples), storage)?;
    let bstart_buf = ctx.upload(
        "boundary starts",
        bytemuck::cast_slice(bgrid.starts()),
        storage,
    )?;
    let n = nw as u64;
    let scratch = |label: &str, bytes: u64| gpu.storage(label, bytes);
    let (xw, vw, aw, ew) = (
        scratch("xw", n * 16),
        scratch("vw", n * 16),
        scratch("aw", n * 16),
        scratch("ew", n * 16),
    );
    let (rho, factor, wgrad, sgrad) = (
        scratch("rho", n * 4),
        scratch("factor", n * 4),
        scratch("wall grad", n * 16),
        scratch("solid grad", n * 16),
    );
    let (kappa, kappa_v, ksum, kk) = (
        scratch("kappa", n * 4),
        scratch("kappa_v", n * 4),
        scratch("ksum", n * 4),
        scratch("kk", n * 4),
    );
    let (res, target, vbefore, normals) = (
        scratch("residual", n * 4),
        scratch("target", n * 4),
        scratch("v before", n * 16),
        scratch("normals", n * 16),
    );
    let partials = scratch("partials", parts as u64 * 16);
    let state = scratch("state", 32);
    let maxima = scratch("maxima", 4);
    let impulse = scratch("impulse", n * 32);
    let grid = DeviceGrid::new(ctx, gpu, lo, hi, h, nw)?;
    let (_, lattice) = ctx.device_structure()?;
    let mut all: Vec<(u32, wgpu::BindingResource<'_>)> = vec![
        (0, uniform.as_entire_binding()),
        (1, water_buf.as_entire_binding()),
        (8, xw.as_entire_binding()),
        (9, vw.as_entire_binding()),
        (10, aw.as_entire_binding()),
        (11, ew.as_entire_binding()),
        (12, rho.as_entire_binding()),
        (14, factor.as_entire_binding()),
        (15, wgrad.as_entire_binding()),
        (16, sgrad.as_entire_binding()),
        (17, maxima.as_entire_binding()),
        (18, planes_buf.as_entire_binding()),
        (19, lattice.as_entire_binding()),
        (20, step_dt.as_entire_binding()),
        (21, kappa.as_entire_binding()),
        (22, kappa_v.as_entire_binding()),
        (23, ksum.as_entire_binding()),
        (24, kk.as_entire_binding()),
        (25, res.as_entire_binding()),
        (26, target.as_entire_binding()),
        (27, vbefore.as_entire_binding()),
        (28, partials.as_entire_binding()),
        (29, state.as_entire_binding()),
        (31, xw.as_entire_binding()),
        (36, bsamples_buf.as_entire_binding()),
        (37, bstart_buf.as_entire_binding()),
        (38, walls_buf.as_entire_binding()),
        (39, tables_buf.as_entire_binding()),
        (40, normals.as_entire_binding()),
        (41, impulse.as_entire_binding()),
    ];
    all.extend(store_bindings(ctx)?);
    all.extend(grid.bindings());
    let kernels = DFSPH_KERNELS
        .iter()
        .chain(&GRID_KERNELS)
        .map(|(entry, used)| kernel(gpu, "dfsph", DFSPH_WGSL, entry, used, &all))
        .collect::<Result<Vec<_>, _>>()?;
    let per_particle = groups(nw, 64);
    let pass = |name: &str| {
        let i = DFSPH_KERNELS
            .iter()
            .chain(&GRID_KERNELS)
            .position(|(e, _)| *e == name)
            .expect("a kernel of the table");
        let wg = match name {
            "clear_maxima" | "reset_state" | "reduce_div" | "reduce_dens" => 1,
            _ if i >= DFSPH_KERNELS.len() => grid.workgroups()[i - DFSPH_KERNELS.len()],
            _ => per_particle,
        };
        (&kernels[i].0, &kernels[i].1, wg)
    };
    let grid_passes: Vec<_> = GRID_KERNELS.iter().map(|(name, _)| pass(name)).collect();
    let read_state = || -> Result<[u32; 8], StageError> {
        let b = ctx.read_back(&[(&state, 32)])?;
        let w: &[u32] = bytemuck::cast_slice(&b[0]);
        Ok(std::array::from_fn(|k| w[k]))
    };
    // Runs `first`, then batches of `iteration` until the solve's state says done; the
    // state at the end.
    let solve = |first: Vec<_>, iteration: &[_], batch: usize| -> Result<[u32; 8], StageError> {
        let mut passes = first;
        loop {
            for _ in 0..batch {
                passes.extend_from_slice(iteration);
            }
            gpu.dispatch("dfsph", &passes)?;
            let s = read_state()?;
            if s[0] != 0 {
                return Ok(s);
            }
            passes = vec![];
        }
    };
    gpu.dispatch(
        "dfsph",
        &[pass("gather"), pass("clear_maxima"), pass("speed_max")],
    )?;
    let mut totals = Totals {
        steps: 0,
        fastest: 0.0,
        iterations: 0,
        worst: 0.0,
        samples,
        pressure_impulse: Vec3::ZERO,
        guard_impulse: Vec3::ZERO,
        time: 0.0,
    };
    let div_iteration = [
        pass("reduce_div"),
        pass("set_k_div"),
        pass("apply"),
        pass("div_rate"),
    ];
    let dens_iteration = [
        pass("reduce_dens"),
        pass("set_k_dens"),
        pass("apply"),
        pass("dens_err"),
    ];
    let mut t = 0.0f32;
    while t < dt_total {
        let m = ctx.read_back(&[(&maxima, 4)])?;
        let vmax = f32::from_bits(bytemuck::cast_slice::<u8, u32>(&m[0])[0]);
        totals.fastest = totals.fastest.max(vmax);
        let longest = max_step(sph.cfl, spacing, vmax, h, d.kinematic_viscosity, g);
        let left = dt_total - t;
        let dt = left / (left / longest).ceil().max(1.0);
        if !(dt > 0.0 && dt.is_finite()) {
            break;
        }
        totals.steps += 1;
        if totals.steps > sph.max_substeps {
            return Err(too_many_substeps(sph, dt_total, vmax));
        }
        gpu.queue.write_buffer(&step_dt, 0, &f(dt));
        // 1-2. Densities and factors, the divergence solve.
        let mut first = grid_passes.clone();
        first.extend([
            pass("df_densities"),
            pass("reset_state"),
            pass("div_rate"),
            pass("div_warm"),
            pass("apply"),
            pass("div_rate"),
        ]);
        let s = solve(first, &div_iteration, BATCH.0)?;
        totals.iterations += s[1] as u64;
        let mut stopped = s[2] != 0;
        // 3. Other accelerations; 4. the constant-density solve.
        let mut first = vec![pass("div_finish")];
        if d.surface_tension > 0.0 {
            first.push(pass("df_normals"));
        }
        first.extend([pass("other"), pass("add_dv")]);
        if d.xsph > 0.0 {
            first.extend([pass("xsph"), pass("add_dv")]);
        }
        first.extend([
            pass("dens_prep"),
            pass("reset_state"),
            pass("dens_err"),
            pass("dens_warm"),
            pass("apply"),
            pass("dens_err"),
        ]);
        let s = solve(first, &dens_iteration, BATCH.1)?;
        totals.iterations += s[1] as u64;
        let error = f32::from_bits(s[5]);
        stopped |= s[2] != 0;
        if stopped {
            return Err(capped(d, error));
        }
        totals.worst = totals.worst.max(error);
        // 5. Positions, with the guard.
        gpu.dispatch(
            "dfsph",
            &[
                pass("dens_finish"),
                pass("clear_maxima"),
                pass("df_integrate"),
            ],
        )?;
        t += dt;
    }
    totals.time = t;
    // The density written is that of the positions written.
    let mut last = grid_passes.clone();
    last.extend([pass("df_densities"), pass("df_scatter_back")]);
    gpu.dispatch("dfsph", &last)?;
    let b = ctx.read_back(&[(&impulse, n * 32)])?;
    let rows: &[[f32; 4]] = bytemuck::cast_slice(&b[0]);
    let (mut p, mut q) = ([0.0f64; 3], [0.0f64; 3]);
    for pair in rows.chunks_exact(2) {
        for k in 0..3 {
            p[k] += pair[0][k] as f64;
            q[k] += pair[1][k] as f64;
        }
    }
    let v = |a: [f64; 3]| Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32);
    totals.pressure_impulse = v(p);
    totals.guard_impulse = v(q);
    Ok(totals)
}
