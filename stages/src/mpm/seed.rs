//! The MPM strategy's ice: the scene's objects filled with particles on a cubic lattice of
//! `spacing` (centres inside each object's shape or mesh, as [`crate::setup::voxelize`]
//! classifies them), each of mass `rho_ice spacing^3`, at rest, with the deformation gradient
//! `F = I`. Unlike the lattice strategies the particles keep no cell: they move freely.

use icemelt_framework::glam::Vec3;
use icemelt_framework::lattice::Lattice;
use icemelt_framework::{
    Checks, Key, ParamDoc, ParamError, Rate, SetupCtx, SetupPlan, Stage, StageCtx, StageError,
    StageInfo, StageType, Value,
};
use serde::{Deserialize, Serialize};

use super::{DEFORMATION_X, DEFORMATION_Y, DEFORMATION_Z, VOLUME_RATIO};
use crate::setup::voxelize::object_cells;
use crate::support::fields::*;

/// Fills the scene's objects with MPM ice particles.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpmSeed {
    /// Particle spacing, m.
    pub spacing: f32,
}

impl Default for MpmSeed {
    fn default() -> Self {
        MpmSeed { spacing: 0.0025 }
    }
}

/// Most particles the seed lays down.
const MAX_PARTICLES: f64 = 5e7;

impl StageType for MpmSeed {
    const NAME: &'static str = "MpmSeed";
    const SUMMARY: &'static str =
        "MPM strategy: the scene's objects filled with free ice particles (F = I) on a cubic lattice of spacing";
    const PARAMS: &'static [ParamDoc] =
        &[ParamDoc::new("spacing", "m", "particle spacing").range(1e-5, 1.0)];
}

impl MpmSeed {
    fn dims(&self, extent: Vec3) -> [u64; 3] {
        let d = (extent / self.spacing).ceil();
        [d.x, d.y, d.z].map(|c| c.max(1.0) as u64)
    }
}

#[typetag::serde]
impl Stage for MpmSeed {
    fn info(&self) -> StageInfo {
        // No effect: like `Voxelize`, the particles are there for whatever the scene does
        // with them (a heat-only reference runs without `mpm_motion`).
        StageInfo::new("setup")
            .rate(Rate::Setup)
            .fields(&[
                &POSITION,
                &VELOCITY,
                &MASS,
                &PHASE,
                &TEMPERATURE,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &OBJECT,
                &DEFORMATION_X,
                &DEFORMATION_Y,
                &DEFORMATION_Z,
                &VOLUME_RATIO,
            ])
            .write_key(Key::Particles)
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "spacing", self.spacing as f64);
        c.finish()
    }

    fn setup_plan(&self, world: &icemelt_framework::world::World) -> Option<SetupPlan> {
        let n: u64 = world
            .objects
            .iter()
            .filter_map(|o| o.shape.half_extent())
            .map(|h| self.dims(2.0 * h).iter().product::<u64>())
            .sum();
        Some(SetupPlan {
            lattice: [0; 3],
            particles_max: n,
            brick_cells: 0,
            scratch_bytes: 0,
        })
    }

    fn init(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        let world = setup.world;
        let extent = world.domain.max - world.domain.min;
        let dims = self.dims(extent);
        let cells: f64 = dims.iter().map(|&d| d as f64).product();
        if dims.iter().any(|&d| d > u32::MAX as u64 / 2) || cells > 1e12 {
            return Err(StageError::input(format!(
                "MpmSeed.spacing: {} m gives {dims:?} sites over the domain; use a larger spacing",
                self.spacing
            )));
        }
        // A sampling lattice only: bricks hold nothing, so the memory is the objects'.
        let lat = Lattice::new(dims.map(|d| d as u32), world.domain.min, self.spacing);
        let volume = self.spacing.powi(3);
        let mut laid = 0u64;
        let mut taken = std::collections::HashSet::new();
        for (oi, obj) in world.objects.iter().enumerate() {
            let label = if obj.name.is_empty() {
                format!("objects[{oi}]")
            } else {
                format!("objects[{oi}] '{}'", obj.name)
            };
            let cells = object_cells(&lat, obj, setup.paths, &label)?;
            if cells.is_empty() {
                return Err(StageError::input(format!(
                    "{label}: holds no MPM particle at a spacing of {} m; use a smaller MpmSeed.spacing",
                    self.spacing
                )));
            }
            laid += cells.len() as u64;
            if laid as f64 > MAX_PARTICLES {
                return Err(StageError::input(format!(
                    "MpmSeed.spacing: more than {MAX_PARTICLES:e} particles; use a larger spacing"
                )));
            }
            // The ice volume as a compensated pair of exactly the mass over the density, so
            // that the report's `rho_ice V` is the particle's mass to rounding in f64.
            let mass = obj.material.density * volume;
            let (mut v_hi, mut v_lo) = (0.0f32, 0.0f32);
            crate::support::compensated::set(
                &mut v_hi,
                &mut v_lo,
                mass as f64 / obj.material.density as f64,
            );
            for c in cells {
                if !taken.insert(c) {
                    continue; // overlapping objects: the first one keeps the site
                }
                setup.store.push(
                    &[
                        (POSITION.name, Value::Vec3(lat.centre(c))),
                        (VELOCITY.name, Value::Vec3(Vec3::ZERO)),
                        (MASS.name, Value::F32(mass)),
                        (TEMPERATURE.name, Value::F32(obj.temperature)),
                        (ICE_VOLUME.name, Value::F32(v_hi)),
                        (ICE_VOLUME_LO.name, Value::F32(v_lo)),
                        (PHASE.name, Value::U32(ICE)),
                        (OBJECT.name, Value::U32(oi as u32)),
                        (DEFORMATION_X.name, Value::Vec3(Vec3::X)),
                        (DEFORMATION_Y.name, Value::Vec3(Vec3::Y)),
                        (DEFORMATION_Z.name, Value::Vec3(Vec3::Z)),
                        (VOLUME_RATIO.name, Value::F32(1.0)),
                    ],
                    None,
                )?;
            }
        }
        Ok(())
    }

    fn run(&mut self, _ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }
}
