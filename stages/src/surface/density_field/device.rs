//! [`DensityField`]'s device path: Phi (Eq. 4) at the band's grid corners by a kernel over the
//! device mirror of the positions.

use super::DensityField;
use crate::support::device_tables::numbered;
use crate::support::fields::*;
use crate::surface::sparse_grid::SparseGrid;
use icemelt_framework::bytemuck;
use icemelt_framework::glam::Vec3;
use icemelt_framework::gpu::{groups, Gpu};
use icemelt_framework::wgpu;
use icemelt_framework::{Lattice, StageCtx, StageError};

/// The WGSL kernel of [`DensityField`]'s device path.
const DENSITY_WGSL: &str = concat!(
    include_str!("../../support/shaders/common.wgsl"),
    include_str!("../../support/shaders/lattice.wgsl"),
    include_str!("../shaders/density.wgsl")
);

impl DensityField {
    /// The device path: the band on the host, Phi at its corners by a kernel on the device
    /// mirror of the positions (weights and corners up, values down).
    pub(super) fn sample_device(
        &self,
        ctx: &StageCtx<'_>,
        gpu: &Gpu,
        lat: &Lattice,
    ) -> Result<SparseGrid, StageError> {
        let band = {
            let (phase, vol, z, open) = (
                ctx.read(&PHASE)?,
                ctx.read(&ICE_VOLUME)?,
                ctx.read(&VIRTUAL_WATER)?,
                ctx.read(&OPEN_FACES)?,
            );
            // Positions of ice particles never change on the device (only water moves there),
            // but the band needs them on the host: the lattice gives every ice centre.
            let pos: Vec<Vec3> = (0..phase.len())
                .map(|p| match ctx.cell_of(p) {
                    Ok(Some(c)) => lat.centre(c),
                    _ => Vec3::ZERO,
                })
                .collect();
            self.band(lat, &phase, &pos, &vol, &z, &open)
        };
        let corners = band.grid.marked_points(&band.marked);
        let m = corners.len();
        if m == 0 {
            return Ok(band.grid);
        }
        let g = &band.grid;
        let mut p: Vec<u8> = vec![];
        for v in [lat.origin.x, lat.origin.y, lat.origin.z, lat.spacing] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [lat.dims[0], lat.dims[1], lat.dims[2], m as u32] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [
            g.origin.x,
            g.origin.y,
            g.origin.z,
            g.spacing,
            self.radius * lat.spacing,
        ] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        p.extend_from_slice(&[0u8; 12]);
        let storage = wgpu::BufferUsages::STORAGE;
        let params = ctx.upload("density params", &p, wgpu::BufferUsages::UNIFORM)?;
        let coords: Vec<i32> = corners.iter().flat_map(|c| [c.x, c.y, c.z]).collect();
        let corners_buf = ctx.upload("corners", bytemuck::cast_slice(&coords), storage)?;
        let weights = ctx.upload("weights", bytemuck::cast_slice(&band.weights), storage)?;
        let values = gpu.storage("density values", m as u64 * 4);
        let (_, lattice) = ctx.device_structure()?;
        let pipeline = gpu.pipeline("density", DENSITY_WGSL, "phi")?;
        let group = gpu.bind(
            "density",
            &pipeline,
            &numbered(vec![
                params.as_entire_binding(),
                corners_buf.as_entire_binding(),
                ctx.device_binding(POSITION.name)?,
                weights.as_entire_binding(),
                lattice.as_entire_binding(),
                values.as_entire_binding(),
            ]),
        )?;
        gpu.dispatch("density", &[(&pipeline, &group, groups(m, 64))])?;
        let out = ctx.read_back(&[(&values, m as u64 * 4)])?;
        let vals: &[f32] = bytemuck::cast_slice(&out[0]);
        let mut grid = band.grid;
        for (&q, &v) in corners.iter().zip(vals) {
            grid.set(q, v);
        }
        Ok(grid)
    }
}
