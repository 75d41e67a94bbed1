//! The density field of the ice surface (paper Eq. 4 and Appendix):
//! `Phi(x) = sqrt( sum_a [ f(X_a) (1 - |x - x_a| / h) ]^2 )` over the ice particles within h,
//! `X_a = V_a + Z_a` (ice plus virtual water). A lone particle's isosurface at theta is a
//! sphere of radius `(1 - theta / f(X)) h`; the exact volume-preserving
//! `f(X) = theta / (1 - (X / V_init)^(1/3) (1 - theta))` (Eq. 7) makes that sphere's volume
//! proportional to X, the paper's shortcut `f(X) = (X / V_init)^(1/3)` (Eq. 4) only near
//! X = V_init. The field is sampled on a grid `refine` times finer than the voxels, only in the
//! cubes within h of an external or partly melted ice particle (where the surface can be),
//! in parallel.

mod calibration;
#[cfg(feature = "gpu")]
mod device;
pub use calibration::{CalibratedCache, CalibratedTable};

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::lattice::{ceil_i32, floor_i32};
use icemelt_framework::{
    Activity, Checks, Key, Lattice, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError,
    StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

use crate::support::fields::*;
use crate::surface::sparse_grid::{SparseGrid, DENSITY_FIELD};
use rayon::prelude::*;

/// The volume function f(X) of Eq. 4.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum VolumeFunction {
    /// `theta / (1 - (X / V_init)^(1/3) (1 - theta))`: a lone particle's isosurface volume
    /// is proportional to X (Appendix, Eq. 7).
    Exact,
    /// `(X / V_init)^(1/3)`: the paper's Eq. 4, good near X = V_init only.
    CubeRoot,
    /// Eq. 7's idea applied where a particle sits on a voxel solid instead of alone: for a
    /// particle in a face, on an edge or at a corner (1, 2 or 3 open faces) the f that makes
    /// the volume inside the surface near it linear in X ([`CalibratedTable`], computed for
    /// the stage's h and theta); Exact otherwise (a lone particle, a thin rod's).
    Calibrated,
}

/// Largest `(X / V_init)^(1/3) (1 - theta)` the exact f accepts (it has a pole at 1).
const EXACT_LIMIT: f32 = 0.95;

impl VolumeFunction {
    /// f for a particle of total volume `x_ratio = X / V_init` at iso-level `theta`.
    pub fn f(self, x_ratio: f32, theta: f32) -> f32 {
        let c = x_ratio.max(0.0).cbrt();
        match self {
            VolumeFunction::Exact | VolumeFunction::Calibrated => {
                theta / (1.0 - (c * (1.0 - theta)).min(EXACT_LIMIT))
            }
            VolumeFunction::CubeRoot => c,
        }
    }
}

/// Samples Eq. 4 near the ice surface.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DensityField {
    /// h, in voxel spacings. 1.12 puts the surface of a flat face of full voxels at the voxel
    /// faces (on average over the face), so a fresh voxelised solid keeps its volume.
    pub radius: f32,
    /// theta, the iso-level.
    pub iso: f32,
    /// Grid cells per voxel spacing (need not be whole: 1.25 gives 1.56x the triangles of 1).
    pub refine: f32,
    /// f(X).
    pub volume_function: VolumeFunction,
    /// The table of [`VolumeFunction::Calibrated`], built on first use.
    #[serde(skip)]
    pub calibrated: CalibratedCache,
}

impl Default for DensityField {
    fn default() -> Self {
        DensityField {
            radius: 1.12,
            iso: 0.5,
            refine: 2.0,
            volume_function: VolumeFunction::Exact,
            calibrated: CalibratedCache::default(),
        }
    }
}

impl StageType for DensityField {
    const NAME: &'static str = "DensityField";
    const SUMMARY: &'static str =
        "Eq. 4 density field of ice + virtual water, sampled in a narrow band near the surface";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("radius", "voxels", "h in voxel spacings").range(0.5, 4.0),
        ParamDoc::new("iso", "-", "iso-level theta").range(1e-3, 0.999),
        ParamDoc::new("refine", "-", "grid cells per voxel (need not be whole)").range(1.0, 8.0),
        ParamDoc::new("volume_function", "-", "Exact (volume-preserving for a lone particle, Eq. 7), CubeRoot (the paper's Eq. 4) or Calibrated (volume-preserving in a face, on an edge and at a corner of a voxel solid, Exact elsewhere)"),
    ];
}

impl DensityField {
    /// Samples the field for the particles of a store's columns (by particle index; the
    /// lattice maps cells to ice particles): every cube within h of an external or partly
    /// melted ice particle, with the values at its corners.
    pub fn sample(
        &self,
        lat: &Lattice,
        phase: &[u32],
        pos: &[Vec3],
        vol: &[f32],
        z: &[f32],
        open: &[u32],
    ) -> SparseGrid {
        let band = self.band(lat, phase, pos, vol, z, open);
        let h = self.radius * lat.spacing;
        let mut grid = band.grid;
        let (origin, spacing) = (grid.origin, grid.spacing);
        grid.sample_rows(&band.marked, |first, marked, out| {
            let point =
                |i: usize| origin + (first + IVec3::new(i as i32, 0, 0)).as_vec3() * spacing;
            self.phi_row(point, marked, out, lat, h, pos, &band.weights)
        });
        grid
    }

    /// The narrow band: the cubes and corners to sample and f(X) per particle.
    fn band(
        &self,
        lat: &Lattice,
        phase: &[u32],
        pos: &[Vec3],
        vol: &[f32],
        z: &[f32],
        open: &[u32],
    ) -> Band {
        let v_init = lat.cell_volume();
        let h = self.radius * lat.spacing;
        // f(X) per particle (0 for water: it is drawn as metaballs, not by this field).
        let table = (self.volume_function == VolumeFunction::Calibrated)
            .then(|| self.calibrated.get(self.radius, self.iso));
        let ratio = |p: usize| (vol[p] + z[p]) / v_init;
        let weights: Vec<f32> = (0..phase.len())
            .into_par_iter()
            .map(|p| match (phase[p] == ICE, &table) {
                (false, _) => 0.0,
                (true, Some(t)) if (1..=3).contains(&open[p]) => t.f(open[p], ratio(p)),
                (true, _) => self.volume_function.f(ratio(p), self.iso),
            })
            .collect();
        // The narrow band: grid cubes within h of a particle next to the surface.
        let gs = lat.spacing / self.refine;
        // Grid points half a cell off the voxel faces, where a fresh solid's surface lies:
        // a surface on a grid plane would be cut into slivers.
        let origin = lat.origin + Vec3::splat(0.5 * gs);
        let g = |x: Vec3| ((x - origin) / gs).floor().as_ivec3();
        let boxes: Vec<(IVec3, IVec3)> = (0..phase.len())
            .into_par_iter()
            .filter(|&p| phase[p] == ICE && (open[p] > 0 || ratio(p) < 0.999))
            .map(|p| (g(pos[p] - Vec3::splat(h)), g(pos[p] + Vec3::splat(h))))
            .collect();
        let lo = boxes.iter().fold(IVec3::MAX, |m, b| m.min(b.0));
        let hi = boxes.iter().fold(IVec3::MIN, |m, b| m.max(b.1)) + IVec3::ONE;
        let (lo, hi) = if boxes.is_empty() {
            (IVec3::ZERO, -IVec3::ONE)
        } else {
            (lo, hi)
        };
        let mut grid = SparseGrid::new(origin, gs, self.iso, vec![], lo, hi);
        let mut marked = vec![];
        if !boxes.is_empty() {
            // Marked in a dense box over the band's extent, the grid's (a byte per cube or
            // corner), one z-layer per task: the band's cubes come out in (z, y, x) order.
            let n = (hi - lo + IVec3::ONE).as_uvec3();
            let (nx, ny, nz) = (n.x as usize, n.y as usize, n.z as usize);
            let layer = nx * ny;
            // The boxes that reach each z-layer.
            let mut by_layer: Vec<Vec<u32>> = vec![vec![]; nz];
            for (b, &(a, c)) in boxes.iter().enumerate() {
                for k in a.z..=c.z {
                    by_layer[(k - lo.z) as usize].push(b as u32);
                }
            }
            let mut cube = vec![false; layer * nz];
            cube.par_chunks_mut(layer)
                .zip(&by_layer)
                .for_each(|(m, reach)| {
                    for &b in reach {
                        let (a, c) = boxes[b as usize];
                        for j in a.y..=c.y {
                            let row = (a.x - lo.x) as usize + nx * (j - lo.y) as usize;
                            m[row..=row + (c.x - a.x) as usize].fill(true);
                        }
                    }
                });
            grid.cubes = grid.marked_points(&cube);
            let cubes = &grid.cubes;
            // The corners of the band cubes, one z-layer of grid points per task: layer k
            // holds corners of the cubes of layers k - 1 and k (a run of the sorted cubes).
            let mut corner = vec![false; cube.len()];
            let first_of = |k: i32| cubes.partition_point(|c| c.z < k);
            corner
                .par_chunks_mut(layer)
                .enumerate()
                .for_each(|(kk, out)| {
                    let k = lo.z + kk as i32;
                    for c in &cubes[first_of(k - 1)..first_of(k + 1)] {
                        let r = (c.x - lo.x) as usize + nx * (c.y - lo.y) as usize;
                        for q in [r, r + 1, r + nx, r + nx + 1] {
                            out[q] = true;
                        }
                    }
                });
            marked = corner;
        }
        Band {
            grid,
            marked,
            weights,
        }
    }

    /// Phi (Eq. 4) at the marked points of one row of grid points along x (`point(i)`
    /// gives the i-th): the sum over the ice particles of the lattice cells within h, with
    /// their centres and f(X) by particle index. The row's points share their y and z, so the
    /// lattice rows (along x) within h of them, and how far along x each reaches, are found
    /// once per row; each point then reads a run of each lattice row from the lattice's map
    /// (trimmed by a bound 0.1% loose: an ice particle sits at its cell's centre) and the
    /// exact test `r < h` decides, so each sum, in (z, y, x) order of the cells, is what a
    /// test of every cell would give.
    #[allow(clippy::too_many_arguments)]
    fn phi_row(
        &self,
        point: impl Fn(usize) -> Vec3,
        marked: &[bool],
        out: &mut [f32],
        lat: &Lattice,
        h: f32,
        centres: &[Vec3],
        weights: &[f32],
    ) {
        let Some(first) = marked.iter().position(|&m| m) else {
            return;
        };
        let (o, step) = (lat.origin, lat.spacing);
        let top = IVec3::from_array(lat.dims.map(|d| d as i32)) - IVec3::ONE;
        let reach2 = (h * 1.001) * (h * 1.001);
        // Offsets from the centres of cells 0, in cells (x varies along the row, y and z not).
        let cells = |p: Vec3| (p - o) / step - Vec3::splat(0.5);
        let u = cells(point(first));
        let reach = h * 1.001 / step;
        // The lattice rows near the grid row: (y, z, half-width along x in cells), in (z, y)
        // order.
        let mut rows: Vec<(i32, i32, f32)> = vec![];
        for k in ceil_i32(u.z - reach).max(0)..=floor_i32(u.z + reach).min(top.z) {
            let dz = (u.z - k as f32) * step;
            for j in ceil_i32(u.y - reach).max(0)..=floor_i32(u.y + reach).min(top.y) {
                let dy = (u.y - j as f32) * step;
                let rest = reach2 - dy * dy - dz * dz;
                if rest > 0.0 {
                    rows.push((j, k, rest.sqrt() / step));
                }
            }
        }
        for (i, (o, &m)) in out.iter_mut().zip(marked).enumerate().skip(first) {
            if !m {
                continue;
            }
            let x = point(i);
            let ux = cells(x).x;
            let mut s = 0.0f32;
            for &(j, k, half) in &rows {
                let (i0, i1) = (ceil_i32(ux - half), floor_i32(ux + half));
                lat.for_each_in_row(j, k, i0, i1, |a| {
                    let r = x.distance(centres[a as usize]);
                    if r < h {
                        let t = weights[a as usize] * (1.0 - r / h);
                        s += t * t;
                    }
                });
            }
            *o = s.sqrt();
        }
    }
}

/// What [`DensityField::band`] finds: the grid without values, the corners to sample marked
/// over the grid's box, and f(X) per particle.
struct Band {
    grid: SparseGrid,
    marked: Vec<bool>,
    weights: Vec<f32>,
}

#[typetag::serde]
impl Stage for DensityField {
    fn info(&self) -> StageInfo {
        StageInfo::new("MC construction")
            .requires(
                crate::setup::voxelize::LATTICE,
                crate::setup::voxelize::LATTICE_HINT,
            )
            .gpu()
            .effect("surface")
            .rate(Rate::OutputFrames)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &ICE_VOLUME, &VIRTUAL_WATER, &OPEN_FACES])
            .write_key(Key::resource(DENSITY_FIELD))
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "radius", self.radius as f64);
        c.param(Self::PARAMS, "iso", self.iso as f64);
        c.param(Self::PARAMS, "refine", self.refine as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        match ctx.lattice() {
            Ok(Some(_)) => Activity::Run,
            _ => Activity::Skip("no ice lattice"),
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("DensityField needs the ice lattice".into()))?;
        #[cfg(feature = "gpu")]
        if let Some(gpu) = ctx.gpu() {
            let grid = self.sample_device(ctx, gpu, lat)?;
            ctx.record_count("field_cubes", grid.cubes.len() as f64);
            ctx.set_resource(DENSITY_FIELD, grid)?;
            return Ok(());
        }
        let grid = {
            let (phase, pos, vol, z, open) = (
                ctx.read(&PHASE)?,
                ctx.read(&POSITION)?,
                ctx.read(&ICE_VOLUME)?,
                ctx.read(&VIRTUAL_WATER)?,
                ctx.read(&OPEN_FACES)?,
            );
            self.sample(lat, &phase, &pos, &vol, &z, &open)
        };
        ctx.record_count("field_cubes", grid.cubes.len() as f64);
        ctx.set_resource(DENSITY_FIELD, grid)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f_is_one_at_a_full_voxel_and_the_exact_form_preserves_a_lone_particles_volume() {
        for vf in [VolumeFunction::Exact, VolumeFunction::CubeRoot] {
            assert!((vf.f(1.0, 0.5) - 1.0).abs() < 1e-6);
        }
        // docs/method.md, Surface: X = 2 V_init gives exact 1.351, shortcut 1.260.
        assert!((VolumeFunction::Exact.f(2.0, 0.5) - 1.351).abs() < 1e-3);
        assert!((VolumeFunction::CubeRoot.f(2.0, 0.5) - 1.260).abs() < 1e-3);
        // Lone-particle radius (1 - theta / f) h: its cube is proportional to X.
        let theta = 0.4;
        let r = |x: f32| 1.0 - theta / VolumeFunction::Exact.f(x, theta);
        for x in [0.1f32, 0.5, 1.5, 3.0] {
            let ratio = (r(x) / r(1.0)).powi(3);
            assert!((ratio - x).abs() < 1e-4 * x.max(1.0), "X = {x}: {ratio}");
        }
    }

    #[test]
    fn the_calibrated_table_runs_from_nothing_to_one_and_grows_with_x() {
        let t = CalibratedTable::new(1.12, 0.5);
        for open in 1..=3 {
            assert_eq!(t.f(open, 0.0), 0.0);
            assert!(
                (t.f(open, 1.0) - 1.0).abs() < 0.01,
                "{open}: {}",
                t.f(open, 1.0)
            );
            for i in 1..=128 {
                let x = i as f32 / 64.0;
                assert!(
                    t.f(open, x) >= t.f(open, x - 1.0 / 64.0),
                    "{open}: f falls at X = {x}"
                );
            }
        }
        // A half-full face layer needs a far smaller f than a lone particle (whose exact f
        // would put that face 0.4 voxels out).
        let (face, lone) = (t.f(1, 0.5), VolumeFunction::Exact.f(0.5, 0.5));
        assert!(
            face > 0.55 && face < 0.7 && lone > 0.8,
            "face {face}, lone {lone}"
        );
    }
}
