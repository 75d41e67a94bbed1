//! # icemelt-plugin-hair-dryer: the template for your own stage
//!
//! A jet of warm air, like a hair dryer pointed at the ice: forced convection on the voxel faces
//! that face the nozzle, inside a cone, weakening with distance.
//!
//! For an ice particle at `x`, `r = |x - nozzle|`, and each of its faces exposed to air with
//! outward normal `n` that lies inside the jet's cone (angle to the jet axis below
//! `half_angle_deg`) and faces the nozzle (`n . (nozzle - x) > 0`):
//!
//! `dQ = h(r) (n . u) A (T_jet - T) dt`, `h(r) = coefficient * exp(-r / falloff)`,
//!
//! with `u` the unit vector from `x` to the nozzle, `A` the face area and `dt` the thermal step.
//! The heat goes in through the built-ins' sensible-then-latent rule
//! (`icemelt_stages::heat::latent::deposit`) and is booked in the run ledger
//! (`icemelt_stages::heat::latent::ENERGY_ABSORBED`), so the report's energy balance still closes.
//!
//! To make your own stage: copy this crate, rename the package and the stage, change `info`
//! (what it reads and writes, its effect and rate) and `run`, keep the `export_plugin!` line,
//! build it with `cargo build --release -p <your-crate>` and run
//! `icemelt run scene.ron --plugin target/release/lib<your_crate>.so`.

use icemelt_framework::glam::Vec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::plugin::PluginRegistrar;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use icemelt_stages::heat::latent::{deposit, ENERGY_ABSORBED};
use icemelt_stages::setup::exposure::face_on_plane;
use icemelt_stages::support::fields::*;
use serde::{Deserialize, Serialize};

/// A hair-dryer jet of warm air.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HairDryer {
    /// Nozzle position, m.
    pub nozzle: Vec3,
    /// Jet direction (normalised internally).
    pub direction: Vec3,
    /// Air temperature at the nozzle, K.
    pub temperature: f32,
    /// Heat-transfer coefficient at the nozzle, W/(m^2 K).
    pub coefficient: f32,
    /// Distance over which the coefficient falls by 1/e, m.
    pub falloff: f32,
    /// Half opening angle of the jet's cone, degrees.
    pub half_angle_deg: f32,
}

impl Default for HairDryer {
    fn default() -> Self {
        HairDryer {
            nozzle: Vec3::new(0.2, 0.05, 0.0),
            direction: Vec3::new(-1.0, 0.0, 0.0),
            temperature: 333.15,
            coefficient: 60.0,
            falloff: 0.2,
            half_angle_deg: 20.0,
        }
    }
}

impl StageType for HairDryer {
    const NAME: &'static str = "HairDryer";
    const SUMMARY: &'static str =
        "plugin example: a cone of warm air from a nozzle, h = h0 exp(-r / falloff) on the faces facing it";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("nozzle", "m", "nozzle position"),
        ParamDoc::new("direction", "-", "jet direction, non-zero"),
        ParamDoc::new("temperature", "K", "jet air temperature").range(200.0, 1000.0),
        ParamDoc::new(
            "coefficient",
            "W/(m^2 K)",
            "heat-transfer coefficient at the nozzle",
        )
        .range(0.0, 1e4),
        ParamDoc::new("falloff", "m", "1/e distance of the coefficient").range(1e-6, 100.0),
        ParamDoc::new(
            "half_angle_deg",
            "degrees",
            "half opening angle of the cone",
        )
        .range(1e-3, 90.0),
    ];
}

impl HairDryer {
    /// The coefficient times the facing factor for a face with outward normal `n` of a voxel
    /// centred at `x`, W/(m^2 K); 0 outside the cone or facing away.
    pub fn face_coefficient(&self, x: Vec3, n: Vec3) -> f64 {
        let to_nozzle = self.nozzle - x;
        let r = to_nozzle.length();
        let axis = self.direction.normalize();
        let u = to_nozzle / r.max(1e-12);
        let inside = (-u).dot(axis) >= self.half_angle_deg.to_radians().cos();
        let facing = n.dot(u);
        if !inside || facing <= 0.0 {
            return 0.0;
        }
        self.coefficient as f64 * (-(r as f64) / self.falloff as f64).exp() * facing as f64
    }
}

#[typetag::serde]
impl Stage for HairDryer {
    fn info(&self) -> StageInfo {
        StageInfo::new("heat transfer")
            .effect("air")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS, &OBJECT])
            .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        if !self.nozzle.is_finite() {
            c.fail("nozzle", "must be finite (m)");
        }
        if !self.direction.is_finite() || self.direction.length() < 1e-9 {
            c.fail("direction", "must be a finite, non-zero vector");
        }
        c.param(Self::PARAMS, "temperature", self.temperature as f64);
        c.param(Self::PARAMS, "coefficient", self.coefficient as f64);
        c.param(Self::PARAMS, "falloff", self.falloff as f64);
        c.param(Self::PARAMS, "half_angle_deg", self.half_angle_deg as f64);
        c.finish()
    }

    fn activity(&self, _ctx: &StageCtx<'_>) -> Activity {
        if self.coefficient > 0.0 {
            Activity::Run
        } else {
            Activity::Skip("the dryer is off (coefficient 0)")
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let dt = ctx.thermal_dt();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("HairDryer needs the ice lattice".into()))?;
        let area = (lat.spacing as f64).powi(2);
        let planes = ctx.world().planes.clone();
        let objects = &ctx.world().objects;
        // Conductance per particle, W/K, from its air faces inside the jet.
        let g: Vec<f64> = {
            let (phase, pos) = (ctx.read(&PHASE)?, ctx.read(&POSITION)?);
            (0..phase.len())
                .map(|p| {
                    let Ok(Some(c)) = ctx.cell_of(p) else {
                        return 0.0;
                    };
                    if phase[p] != ICE {
                        return 0.0;
                    }
                    FACES
                        .iter()
                        .filter(|&&d| !lat.occupied(c + d) && !face_on_plane(lat, c, d, &planes))
                        .map(|d| self.face_coefficient(pos[p], d.as_vec3()) * area)
                        .sum()
                })
                .collect()
        };
        let tj = self.temperature as f64;
        let mut total = 0.0;
        {
            let (mass, object) = (ctx.read(&MASS)?, ctx.read(&OBJECT)?);
            let mut temp = ctx.write(&TEMPERATURE)?;
            let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
            let mut latent = ctx.write(&LATENT_HEAT)?;
            for p in 0..g.len() {
                if g[p] == 0.0 {
                    continue;
                }
                let mat = &objects[object[p] as usize].material;
                let t = temp[p] as f64 + temp_lo[p] as f64;
                let dq = g[p] * (tj - t) * dt;
                deposit(
                    dq,
                    mass[p] as f64,
                    mat.specific_heat as f64,
                    mat.melting_point as f64,
                    &mut temp[p],
                    &mut temp_lo[p],
                    &mut latent[p],
                );
                total += dq;
            }
        }
        ctx.ledger_add(ENERGY_ABSORBED, total);
        Ok(())
    }
}

fn register(r: &mut PluginRegistrar<'_>) {
    r.register::<HairDryer>();
}

icemelt_framework::export_plugin!("hair-dryer", register);
