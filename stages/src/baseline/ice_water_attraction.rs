//! Ice-water interaction (IUDN10's "springs", as transcribed by re-implementations; docs/method.md, Water particles): water particle i is pulled by `sum_j k (x_j - x_i) / |x_j - x_i|^2` over nearby
//! ice and water particles, with k_ice > k_water so water wets ice. Strengths are given as the
//! pull at one voxel's distance in units of g, so they do not change with the resolution. Ice
//! feels nothing (the paper's ice is static). Written to `external_acceleration`, which the
//! fluid solver applies.

use icemelt_framework::glam::{BVec4A, IVec3, Vec3, Vec4};
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[cfg(feature = "gpu")]
use crate::support::device_tables::{kernel, DeviceGrid, GRID_KERNELS};
use crate::support::fields::*;
use crate::water::neighbours::{splat3, Columns, Grid};
#[cfg(feature = "gpu")]
use icemelt_framework::gpu::{groups, Gpu};
#[cfg(feature = "gpu")]
use icemelt_framework::wgpu;

/// Attraction of water particles to ice and to each other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IceWaterAttraction {
    /// Pull of one ice particle at one voxel's distance, in units of |g|.
    pub ice_strength: f32,
    /// Pull of one water particle at one voxel's distance, in units of |g| (less than ice).
    pub water_strength: f32,
    /// Interaction radius, in voxels.
    pub radius: f32,
}

impl Default for IceWaterAttraction {
    fn default() -> Self {
        IceWaterAttraction {
            ice_strength: 0.6,
            water_strength: 0.1,
            radius: 1.5,
        }
    }
}

impl StageType for IceWaterAttraction {
    const NAME: &'static str = "IceWaterAttraction";
    const SUMMARY: &'static str =
        "water is pulled to ice (k_ice) and to water (k_water < k_ice), IUDN10 springs";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("ice_strength", "g", "pull of one ice particle at one voxel")
            .range(0.0, 100.0),
        ParamDoc::new(
            "water_strength",
            "g",
            "pull of one water particle at one voxel",
        )
        .range(0.0, 100.0),
        ParamDoc::new("radius", "voxels", "interaction radius").range(0.5, 3.0),
    ];
}

/// The WGSL kernels of [`IceWaterAttraction`]'s device path.
#[cfg(feature = "gpu")]
const ATTRACTION_WGSL: &str = concat!(
    include_str!("../support/shaders/common.wgsl"),
    include_str!("../support/shaders/lattice.wgsl"),
    include_str!("../support/shaders/grid.wgsl"),
    include_str!("shaders/attraction.wgsl")
);

impl IceWaterAttraction {
    /// Pull strengths (k_ice, k_water, m^2/s^2), reach r (m) and the distance floor (m^2).
    fn constants(&self, ctx: &StageCtx<'_>, dx: f32) -> (f32, f32, f32, f32) {
        let gmag = ctx.world().gravity.length().max(1e-6);
        (
            self.ice_strength * gmag * dx,
            self.water_strength * gmag * dx,
            self.radius * dx,
            (0.5 * dx) * (0.5 * dx),
        )
    }

    /// The device path: gather the water positions, build the grid, one kernel for the pull.
    #[cfg(feature = "gpu")]
    fn run_device(&self, ctx: &StageCtx<'_>, gpu: &Gpu) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("IceWaterAttraction needs the ice lattice".into()))?;
        let (k_ice, k_water, r, floor_d2) = self.constants(ctx, lat.spacing);
        let water = water_indices(&ctx.read(&PHASE)?);
        let nw = water.len();
        let mut p: Vec<u8> = vec![];
        for v in [lat.origin.x, lat.origin.y, lat.origin.z, lat.spacing] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [lat.dims[0], lat.dims[1], lat.dims[2], nw as u32] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [k_ice, k_water, r, floor_d2] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        for v in [self.radius.ceil() as u32, 0, 0, 0] {
            p.extend_from_slice(&v.to_le_bytes());
        }
        let storage = wgpu::BufferUsages::STORAGE;
        let params = ctx.upload("attraction params", &p, wgpu::BufferUsages::UNIFORM)?;
        let water_buf = ctx.upload(
            "water",
            icemelt_framework::bytemuck::cast_slice(&water),
            storage,
        )?;
        let wx = gpu.storage("attraction points", nw as u64 * 16);
        let scene = ctx.world();
        let grid = DeviceGrid::new(ctx, gpu, scene.domain.min, scene.domain.max, r, nw)?;
        let (_, lattice) = ctx.device_structure()?;
        let mut all = vec![
            (0, params.as_entire_binding()),
            (1, water_buf.as_entire_binding()),
            (2, ctx.device_binding(POSITION.name)?),
            (3, ctx.device_binding(EXTERNAL_ACCEL.name)?),
            (4, lattice.as_entire_binding()),
            (8, wx.as_entire_binding()),
            (31, wx.as_entire_binding()),
        ];
        all.extend(grid.bindings());
        let kernels: Vec<(&str, &[u32], u32)> =
            std::iter::once(("gather", &[0, 1, 2, 8][..], groups(nw, 64)))
                .chain(
                    GRID_KERNELS
                        .iter()
                        .zip(grid.workgroups())
                        .map(|((n, b), w)| (*n, *b, w)),
                )
                .chain(std::iter::once((
                    "attract",
                    &[0, 1, 2, 3, 4, 8, 30, 34, 35][..],
                    groups(nw, 64),
                )))
                .collect();
        let built = kernels
            .iter()
            .map(|(entry, used, wg)| {
                kernel(gpu, "attraction", ATTRACTION_WGSL, entry, used, &all)
                    .map(|(p, g)| (p, g, *wg))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let passes: Vec<_> = built.iter().map(|(p, g, w)| (p, g, *w)).collect();
        gpu.dispatch("attraction", &passes)
            .map_err(StageError::from)
    }
}

#[typetag::serde]
impl Stage for IceWaterAttraction {
    fn info(&self) -> StageInfo {
        StageInfo::new("motion of particles")
            .gpu()
            .effect("drops")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION])
            .writes(&[&EXTERNAL_ACCEL])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "ice_strength", self.ice_strength as f64);
        c.param(Self::PARAMS, "water_strength", self.water_strength as f64);
        c.param(Self::PARAMS, "radius", self.radius as f64);
        if self.water_strength > self.ice_strength {
            c.fail(
                "water_strength",
                format!(
                    "must not exceed ice_strength ({}) so that water wets ice",
                    self.ice_strength
                ),
            );
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_water(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        #[cfg(feature = "gpu")]
        if let Some(gpu) = ctx.gpu() {
            return self.run_device(ctx, gpu);
        }
        let scene = ctx.world();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("IceWaterAttraction needs the ice lattice".into()))?;
        let dx = lat.spacing;
        let (k_ice, k_water, r, floor_d2) = self.constants(ctx, dx);
        let reach = self.radius.ceil() as i32;
        let (phase_col, pos_col) = (ctx.read(&PHASE)?, ctx.read(&POSITION)?);
        let (phase, pos): (&[u32], &[Vec3]) = (&phase_col, &pos_col);
        let water: Vec<usize> = (0..phase.len()).filter(|&i| phase[i] == WATER).collect();
        let wx: Vec<Vec3> = water.iter().map(|&i| pos[i]).collect();
        let grid = Grid::build(&wx, scene.domain.min, scene.domain.max, r);
        // Ice sits at voxel centres and the water particle within half a diagonal of its own
        // cell's centre, so only offsets shorter than radius + sqrt(3)/2 voxels can hold ice
        // in reach (57 of the 125 for the default 1.5); (z, y, x) order as the full block.
        let offsets: Vec<IVec3> = (-reach..=reach)
            .flat_map(|z| {
                (-reach..=reach)
                    .flat_map(move |y| (-reach..=reach).map(move |x| IVec3::new(x, y, z)))
            })
            .filter(|o| (o.as_vec3().length() - 0.75f32.sqrt()) < self.radius)
            .collect();

        // Positions in the grid's order, so that the 9 rows around a particle are read as
        // contiguous memory; `acc` is in that order too.
        let xs: Vec<Vec3> = grid.sorted.iter().map(|&k| wx[k as usize]).collect();
        let mut columns = Columns::default();
        columns.fill(&xs);
        let (r2v, floor_v, k_water_v) = (
            Vec4::splat(r * r),
            Vec4::splat(floor_d2),
            Vec4::splat(k_water),
        );
        let acc: Vec<Vec3> = (0..water.len())
            .into_par_iter()
            .map(|slot| {
                let xi = xs[slot];
                let mut a = Vec3::ZERO;
                let pull = |j: u32| {
                    let d = pos[j as usize] - xi;
                    let d2 = d.length_squared();
                    if d2 < r * r {
                        a += k_ice * d / d2.max(floor_d2);
                    }
                };
                let c = lat.cell_of_point(xi);
                offsets.iter().filter_map(|&o| lat.at(c + o)).for_each(pull);
                // Four water candidates at a time, the pull summed in four lanes.
                let centre = splat3(xi);
                let mut lanes = [Vec4::ZERO; 3];
                for run in grid.rows(xi) {
                    let mut j = run.start;
                    while j + 4 <= run.end {
                        let d = columns.offsets4(j, centre);
                        let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                        let others =
                            BVec4A::new(j != slot, j + 1 != slot, j + 2 != slot, j + 3 != slot);
                        let near = d2.cmplt(r2v) & others;
                        let m = d2.max(floor_v);
                        for (l, dk) in lanes.iter_mut().zip(d) {
                            *l += Vec4::select(near, (k_water_v * dk) / m, Vec4::ZERO);
                        }
                        j += 4;
                    }
                    for (j, &xj) in (j..run.end).zip(&xs[j..run.end]) {
                        if j == slot {
                            continue;
                        }
                        let d = xj - xi;
                        let d2 = d.length_squared();
                        if d2 < r * r {
                            a += k_water * d / d2.max(floor_d2);
                        }
                    }
                }
                a + Vec3::from_array(lanes.map(Vec4::element_sum))
            })
            .collect();
        drop((phase_col, pos_col));

        let mut ext = ctx.write(&EXTERNAL_ACCEL)?;
        for (&k, a) in grid.sorted.iter().zip(acc) {
            ext[water[k as usize]] = a;
        }
        Ok(())
    }
}
