//! [`Conduction`]'s device path: the lattice heat equation's substeps as WGSL kernels over the
//! store's device mirrors.

use super::Conduction;
use crate::support::device_tables::{material_table, opaque_zero};
use crate::support::fields::*;
use icemelt_framework::gpu::{groups, Gpu};
use icemelt_framework::wgpu;
use icemelt_framework::{StageCtx, StageError};

/// The WGSL kernels of [`Conduction`]'s device path.
const CONDUCTION_WGSL: &str = concat!(
    include_str!("../../support/shaders/common.wgsl"),
    include_str!("../../support/shaders/lattice.wgsl"),
    include_str!("../shaders/conduction.wgsl")
);

impl Conduction {
    /// The device path: a pass building each particle's links and the stability limit (atomic
    /// min, read back: 4 bytes), then one dispatch per internal substep on ping-pong buffers,
    /// all in one submission. f32 with compensated
    /// temperatures; the CPU path works in f64.
    /// Returns the internal substeps taken (`None`: no links, or a uniform temperature).
    pub(super) fn run_device(
        &self,
        ctx: &StageCtx<'_>,
        gpu: &Gpu,
    ) -> Result<Option<u64>, StageError> {
        let n = ctx.len();
        let (dims, dx, v_init) = {
            let lat = ctx.lattice()?.ok_or_else(|| {
                StageError::Other("Conduction needs the ice lattice (Voxelize)".into())
            })?;
            (lat.dims, lat.spacing, lat.cell_volume())
        };
        let params = |h: f32| {
            let mut b: Vec<u8> = vec![];
            for v in [h, dx, v_init] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            for v in [n as u32, dims[0], dims[1], dims[2], 0] {
                b.extend_from_slice(&v.to_le_bytes());
            }
            b
        };
        let uniform = wgpu::BufferUsages::UNIFORM;
        let storage = wgpu::BufferUsages::STORAGE;
        let materials = ctx.upload("materials", &material_table(ctx.world()), storage)?;
        let (cells, lattice) = ctx.device_structure()?;
        let wg = groups(n, 64);
        // Links and the stability limit.
        let p0 = ctx.upload("conduction params", &params(0.0), uniform)?;
        let inf = f32::INFINITY.to_bits();
        let ratio = ctx.upload(
            "ratio and range",
            icemelt_framework::bytemuck::cast_slice(&[inf, inf, 0u32]),
            storage,
        )?;
        let links = gpu.storage("conduction links", n as u64 * 64);
        let stability = gpu.pipeline("conduction", CONDUCTION_WGSL, "build_links")?;
        let group = gpu.bind(
            "conduction stability",
            &stability,
            &[
                (0, p0.as_entire_binding()),
                (1, ctx.device_binding(MASS.name)?),
                (2, ctx.device_binding(OBJECT.name)?),
                (3, ctx.device_binding(PHASE.name)?),
                (4, ctx.device_binding(ICE_VOLUME.name)?),
                (5, ctx.device_binding(ICE_VOLUME_LO.name)?),
                (12, materials.as_entire_binding()),
                (13, cells.as_entire_binding()),
                (14, lattice.as_entire_binding()),
                (6, ctx.device_binding(TEMPERATURE.name)?),
                (15, ratio.as_entire_binding()),
                (16, links.as_entire_binding()),
            ],
        )?;
        gpu.dispatch("conduction stability", &[(&stability, &group, wg)])?;
        let back = ctx.read_back(&[(&ratio, 12)])?;
        let bits: &[u32] = icemelt_framework::bytemuck::cast_slice(&back[0]);
        let min_ratio = f32::from_bits(bits[0]) as f64;
        if !min_ratio.is_finite() || bits[1] == bits[2] {
            return Ok(None);
        }
        let dt = ctx.thermal_dt();
        let steps = self.substeps(dt, min_ratio);
        let h = dt / steps as f64;
        // Substeps: A = the store's mirrors, B = scratch.
        let p1 = ctx.upload("conduction params", &params(h as f32), uniform)?;
        let opaque = opaque_zero(ctx)?;
        let b: Vec<wgpu::Buffer> = (0..3)
            .map(|_| gpu.storage("conduction scratch", n as u64 * 4))
            .collect();
        let a = [
            ctx.device_binding(TEMPERATURE.name)?,
            ctx.device_binding(TEMPERATURE_LO.name)?,
            ctx.device_binding(LATENT_HEAT.name)?,
        ];
        let b: Vec<wgpu::BindingResource<'_>> = b.iter().map(|x| x.as_entire_binding()).collect();
        let step = gpu.pipeline("conduction", CONDUCTION_WGSL, "step")?;
        let copy = gpu.pipeline("conduction", CONDUCTION_WGSL, "copy_back")?;
        fn sets<'b>(
            from: &[wgpu::BindingResource<'b>],
            to: &[wgpu::BindingResource<'b>],
        ) -> Vec<(u32, wgpu::BindingResource<'b>)> {
            let mut v = vec![];
            for k in 0..3 {
                v.push((6 + k as u32, from[k].clone()));
                v.push((9 + k as u32, to[k].clone()));
            }
            v
        }
        let step_entries = |from, to| -> Result<wgpu::BindGroup, StageError> {
            let mut v = vec![
                (0, p1.as_entire_binding()),
                (16, links.as_entire_binding()),
                (63, opaque.as_entire_binding()),
            ];
            v.extend(sets(from, to));
            gpu.bind("conduction step", &step, &v)
                .map_err(StageError::from)
        };
        let ab = step_entries(&a, &b)?;
        let ba = step_entries(&b, &a)?;
        let mut back = vec![(0, p1.as_entire_binding())];
        back.extend(sets(&b, &a));
        let back = gpu.bind("conduction copy", &copy, &back)?;
        let mut passes: Vec<(&wgpu::ComputePipeline, &wgpu::BindGroup, u32)> = (0..steps)
            .map(|s| (&step, if s % 2 == 0 { &ab } else { &ba }, wg))
            .collect();
        if steps % 2 == 1 {
            passes.push((&copy, &back, wg));
        }
        gpu.dispatch("conduction", &passes)?;
        Ok(Some(steps))
    }
}
