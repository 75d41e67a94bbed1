//! A block of water at rest, laid down before the first frame: the input of the water-only
//! scenes that check the SPH solver against experiments and analytic answers (a dam break
//! against Martin & Moyce 1952, a resting column against `p = rho_0 g depth`). Not part of
//! the paper's pipeline, where water comes from melting ice (Sec. 3.4).
//!
//! The particles sit on a cubic lattice of `spacing` filling the box `[min, max]`: centres at
//! `min + (i + 1/2) spacing` along each axis, as many as fit whole, each of mass
//! `rho_water spacing^3` (the fluid solver takes its particle spacing from that mass).

use icemelt_framework::glam::Vec3;
use icemelt_framework::{
    Checks, Key, ParamDoc, ParamError, Rate, SetupCtx, SetupPlan, Stage, StageCtx, StageError,
    StageInfo, StageType, Value,
};
use serde::{Deserialize, Serialize};

use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Water particles at rest filling a box.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaterBlock {
    /// Lower corner of the box, m.
    pub min: Vec3,
    /// Upper corner of the box, m.
    pub max: Vec3,
    /// Particle spacing, m.
    pub spacing: f32,
    /// Temperature of the water, K.
    pub temperature: f32,
}

impl Default for WaterBlock {
    fn default() -> Self {
        WaterBlock {
            min: Vec3::ZERO,
            max: Vec3::splat(0.01),
            spacing: 0.001,
            temperature: 273.15,
        }
    }
}

/// Most particles one block may lay down.
const MAX_PARTICLES: f64 = 1e8;

impl StageType for WaterBlock {
    const NAME: &'static str = "WaterBlock";
    const SUMMARY: &'static str =
        "water particles at rest on a cubic lattice filling a box (water-only validation scenes)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("min", "m", "lower corner of the box, inside the domain"),
        ParamDoc::new(
            "max",
            "m",
            "upper corner, above min on every axis, inside the domain",
        ),
        ParamDoc::new(
            "spacing",
            "m",
            "particle spacing, at least one particle along every axis",
        )
        .above(0.0),
        ParamDoc::new("temperature", "K", "water temperature").range(273.0, 373.15),
    ];
}

impl WaterBlock {
    /// Particles along each axis.
    fn counts(&self) -> [u64; 3] {
        let n = ((self.max - self.min) / self.spacing + Vec3::splat(1e-4)).floor();
        [n.x, n.y, n.z].map(|c| c.max(0.0) as u64)
    }

    /// The particles' centres, x fastest, then z, then y (layer by layer from the bottom).
    pub fn positions(&self) -> Vec<Vec3> {
        let [nx, ny, nz] = self.counts();
        let mut out = Vec::with_capacity((nx * ny * nz) as usize);
        for j in 0..ny {
            for k in 0..nz {
                for i in 0..nx {
                    let o = Vec3::new(i as f32, j as f32, k as f32) + Vec3::splat(0.5);
                    out.push(self.min + o * self.spacing);
                }
            }
        }
        out
    }
}

#[typetag::serde]
impl Stage for WaterBlock {
    fn info(&self) -> StageInfo {
        StageInfo::new("setup")
            .effect("drops")
            .rate(Rate::Setup)
            .fields(&[&POSITION, &VELOCITY, &MASS, &PHASE, &TEMPERATURE, &AGE])
            .write_key(Key::Particles)
            .writes(&[&POSITION, &VELOCITY, &MASS, &PHASE, &TEMPERATURE, &AGE])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "spacing", self.spacing as f64);
        c.param(Self::PARAMS, "temperature", self.temperature as f64);
        for (axis, lo, hi) in [
            ("x", self.min.x, self.max.x),
            ("y", self.min.y, self.max.y),
            ("z", self.min.z, self.max.z),
        ] {
            if !(lo.is_finite() && hi.is_finite()) {
                c.fail(&format!("min.{axis}"), "must be finite numbers (m)");
            } else if self.spacing > 0.0 && hi - lo < self.spacing * (1.0 - 1e-4) {
                c.fail(
                    &format!("max.{axis}"),
                    format!(
                        "must be at least one spacing ({} m) above min.{axis} ({lo} m); got {hi} m",
                        self.spacing
                    ),
                );
            }
        }
        if c.0.is_empty() {
            let n: f64 = self.counts().iter().map(|&n| n as f64).product();
            if n > MAX_PARTICLES {
                c.fail(
                    "spacing",
                    format!("gives {n:.3e} particles; at most {MAX_PARTICLES:e} are accepted"),
                );
            }
        }
        c.finish()
    }

    fn setup_plan(&self, _scene: &icemelt_framework::world::World) -> Option<SetupPlan> {
        Some(SetupPlan {
            lattice: [0; 3],
            particles_max: self.counts().iter().product(),
            brick_cells: 0,
            scratch_bytes: 0,
        })
    }

    fn init(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        let domain = &setup.world.domain;
        if self.min.cmplt(domain.min).any() || self.max.cmpgt(domain.max).any() {
            return Err(StageError::input(format!(
                "WaterBlock.min/max: the box {} .. {} m is not inside the domain {} .. {} m",
                self.min, self.max, domain.min, domain.max
            )));
        }
        let m = (RHO_WATER * (self.spacing as f64).powi(3)) as f32;
        for x in self.positions() {
            setup.store.push(
                &[
                    (POSITION.name, Value::Vec3(x)),
                    (VELOCITY.name, Value::Vec3(Vec3::ZERO)),
                    (MASS.name, Value::F32(m)),
                    (PHASE.name, Value::U32(WATER)),
                    (TEMPERATURE.name, Value::F32(self.temperature)),
                    (AGE.name, Value::F32(0.0)),
                ],
                None,
            )?;
        }
        Ok(())
    }

    fn run(&mut self, _ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_block_fills_its_box_with_whole_cells_of_the_spacing() {
        let b = WaterBlock {
            min: Vec3::new(0.0, 0.0, 0.0),
            max: Vec3::new(0.03, 0.02, 0.01),
            spacing: 0.005,
            temperature: 280.0,
        };
        let x = b.positions();
        assert_eq!(x.len(), 6 * 4 * 2);
        assert!((x[0] - Vec3::splat(0.0025)).length() < 1e-7);
        let far = x.iter().fold(Vec3::ZERO, |a, &p| a.max(p));
        assert!((far - Vec3::new(0.0275, 0.0175, 0.0075)).length() < 1e-6);
        assert!(b.validate().is_ok());
    }

    #[test]
    fn a_box_thinner_than_a_spacing_is_refused_naming_the_axis() {
        let b = WaterBlock {
            max: Vec3::new(0.01, 0.0005, 0.01),
            ..Default::default()
        };
        let e = b.validate().unwrap_err();
        assert_eq!(e.len(), 1, "{e:?}");
        assert_eq!(e[0].field, "max.y");
        assert!(e[0].message.contains("at least one spacing"), "{}", e[0]);
    }
}
