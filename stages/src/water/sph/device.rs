//! [`SphFluid`]'s device path: the CPU's substep loop in WGSL over the store's device mirrors.

use super::{rest_density, SphFluid};
use crate::support::device_tables::{kernel, DeviceGrid, GRID_KERNELS};
use crate::support::fields::*;
use icemelt_framework::glam::Vec3;
use icemelt_framework::gpu::{groups, Gpu};
use icemelt_framework::wgpu;
use icemelt_framework::{StageCtx, StageError};

/// The WGSL kernels of [`SphFluid`]'s device path.
const SPH_WGSL: &str = concat!(
    include_str!("../../support/shaders/grid.wgsl"),
    include_str!("../shaders/sph.wgsl"),
    include_str!("../shaders/water_shared.wgsl"),
    include_str!("../../support/shaders/lattice.wgsl")
);

/// Bindings each kernel of `shaders/sph.wgsl` uses (the grid's come from [`GRID_KERNELS`]).
const SPH_KERNELS: [(&str, &[u32]); 6] = [
    ("gather", &[0, 1, 2, 3, 4, 5, 8, 9, 11]),
    ("clear_maxima", &[17]),
    ("densities", &[0, 8, 12, 30, 34, 35]),
    ("forces", &[0, 8, 9, 10, 11, 12, 17, 30, 34, 35]),
    ("integrate", &[0, 8, 9, 10, 18, 19, 20]),
    ("scatter_back", &[0, 1, 2, 3, 6, 7, 8, 9, 12, 13]),
];

impl SphFluid {
    /// The device path: the CPU's substep loop in WGSL over the device mirrors; each substep
    /// reads back only the speed and acceleration maxima (8 bytes) to choose its length.
    /// Returns the substeps taken.
    pub(super) fn run_device(
        &self,
        ctx: &StageCtx<'_>,
        gpu: &Gpu,
    ) -> Result<(u32, f32), StageError> {
        let scene = ctx.world();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
        let water = water_indices(&ctx.read(&PHASE)?);
        let nw = water.len();
        let spacing = {
            let m = ctx.read(&MASS)?;
            water_spacing(water.iter().map(|&i| m[i as usize]))
        };
        let h = self.support * spacing;
        let (lo, hi) = (scene.domain.min, scene.domain.max);
        let dt_total = ctx.dt() as f32;
        let pi = std::f32::consts::PI;
        let f = |v: f32| v.to_le_bytes();
        let u = |v: u32| v.to_le_bytes();
        let v3 = |v: Vec3| [f(v.x), f(v.y), f(v.z)].concat();
        let params: Vec<u8> = [
            v3(lo),
            f(h).to_vec(),
            v3(hi),
            f(0.5 * spacing).to_vec(),
            v3(scene.gravity),
            f(0.0).to_vec(),
            [u(0), u(0), u(0), u(nw as u32)].concat(),
            [
                u(lat.dims[0]),
                u(lat.dims[1]),
                u(lat.dims[2]),
                u(scene.planes.len() as u32),
            ]
            .concat(),
            v3(lat.origin),
            f(lat.spacing).to_vec(),
            [
                f(self.sound_speed * self.sound_speed),
                f(rest_density(self.support)),
                f(self.viscosity),
                f(self.restitution),
            ]
            .concat(),
            [
                f(-45.0 / (pi * h.powi(6))),
                f(45.0 / (pi * h.powi(6))),
                f(315.0 / (64.0 * pi * h.powi(9))),
                u(0),
            ]
            .concat(),
            [f(dt_total), u(0), u(0), u(0)].concat(),
        ]
        .concat();
        let planes = crate::support::device_tables::plane_table(scene);
        let storage = wgpu::BufferUsages::STORAGE;
        let uniform = ctx.upload("sph params", &params, wgpu::BufferUsages::UNIFORM)?;
        let water_buf = ctx.upload(
            "water",
            icemelt_framework::bytemuck::cast_slice(&water),
            storage,
        )?;
        let planes_buf = ctx.upload(
            "planes",
            icemelt_framework::bytemuck::cast_slice(&planes),
            storage,
        )?;
        let step_dt = ctx.upload("sph dt", &[0u8; 16], wgpu::BufferUsages::UNIFORM)?;
        let scratch = |label: &str, bytes: u64| gpu.storage(label, bytes);
        let n = nw as u64;
        let (xw, vw, aw, ew) = (
            scratch("xw", n * 16),
            scratch("vw", n * 16),
            scratch("aw", n * 16),
            scratch("ew", n * 16),
        );
        let rho = scratch("rho", n * 4);
        let grid = DeviceGrid::new(ctx, gpu, lo, hi, h, nw)?;
        let maxima = scratch("maxima", 8);
        let (_, lattice) = ctx.device_structure()?;
        let mut all: Vec<(u32, wgpu::BindingResource<'_>)> = vec![
            (0, uniform.as_entire_binding()),
            (1, water_buf.as_entire_binding()),
            (8, xw.as_entire_binding()),
            (9, vw.as_entire_binding()),
            (10, aw.as_entire_binding()),
            (11, ew.as_entire_binding()),
            (12, rho.as_entire_binding()),
            (17, maxima.as_entire_binding()),
            (18, planes_buf.as_entire_binding()),
            (19, lattice.as_entire_binding()),
            (20, step_dt.as_entire_binding()),
            (31, xw.as_entire_binding()),
        ];
        all.extend(store_bindings(ctx)?);
        all.extend(grid.bindings());
        let kernels = SPH_KERNELS
            .iter()
            .chain(&GRID_KERNELS)
            .map(|(entry, used)| kernel(gpu, "sph", SPH_WGSL, entry, used, &all))
            .collect::<Result<Vec<_>, _>>()?;
        let k = |name: &str| {
            let i = SPH_KERNELS
                .iter()
                .chain(&GRID_KERNELS)
                .position(|(e, _)| *e == name)
                .expect("kernel");
            (&kernels[i].0, &kernels[i].1)
        };
        let per_particle = groups(nw, 64);
        let pass = |name: &str, wg: u32| {
            let (p, g) = k(name);
            (p, g, wg)
        };
        let mut neighbours_and_forces = vec![pass("clear_maxima", 1)];
        for ((name, _), wg) in GRID_KERNELS.iter().zip(grid.workgroups()) {
            neighbours_and_forces.push(pass(name, wg));
        }
        neighbours_and_forces.push(pass("densities", per_particle));
        neighbours_and_forces.push(pass("forces", per_particle));
        let mut first = vec![pass("gather", per_particle)];
        first.extend_from_slice(&neighbours_and_forces);
        gpu.dispatch("sph", &first)?;
        let (mut t, mut steps, mut fastest) = (0.0f32, 0u32, 0.0f32);
        loop {
            let m = ctx.read_back(&[(&maxima, 8)])?;
            let m: &[u32] = icemelt_framework::bytemuck::cast_slice(&m[0]);
            let (vmax, amax) = (f32::from_bits(m[0]), f32::from_bits(m[1]));
            fastest = fastest.max(vmax);
            let dt = self.substep(h, vmax, amax).min(dt_total - t);
            if dt <= 0.0 || !dt.is_finite() || t >= dt_total {
                break;
            }
            steps += 1;
            if steps > self.max_substeps {
                return Err(self.too_many_substeps(dt_total, vmax));
            }
            gpu.queue.write_buffer(&step_dt, 0, &f(dt));
            t += dt;
            let mut passes = vec![pass("integrate", per_particle)];
            if t < dt_total {
                passes.extend_from_slice(&neighbours_and_forces);
            }
            gpu.dispatch("sph", &passes)?;
            if t >= dt_total {
                break;
            }
        }
        gpu.dispatch("sph", &[pass("scatter_back", per_particle)])?;
        Ok((steps, fastest))
    }
}

/// The store's device mirrors both water kernels bind, at the binding numbers their WGSL
/// declares (`shaders/sph.wgsl`, `shaders/dfsph.wgsl`).
pub(crate) fn store_bindings<'a>(
    ctx: &'a StageCtx<'_>,
) -> Result<Vec<(u32, wgpu::BindingResource<'a>)>, StageError> {
    Ok(vec![
        (2, ctx.device_binding(POSITION.name)?),
        (3, ctx.device_binding(VELOCITY.name)?),
        (4, ctx.device_binding(MASS.name)?),
        (5, ctx.device_binding(EXTERNAL_ACCEL.name)?),
        (6, ctx.device_binding(DENSITY.name)?),
        (7, ctx.device_binding(AGE.name)?),
        (13, ctx.device_binding(PRESSURE.name)?),
    ])
}
