//! Water particles that come to rest on ice turn back into virtual water (paper Sec. 5.2,
//! case 2): a water particle older than `min_age`, slower than `rest_speed`, with ice in the
//! voxel below it, is removed and its volume spread evenly over the external ice particles
//! around it. Mass is conserved exactly, and so is heat: the particle's heat relative to
//! liquid water at the melting point (sensible, and the latent deficit of water that has
//! frozen) goes to the same ice particles.

use icemelt_framework::glam::IVec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use serde::{Deserialize, Serialize};

use crate::heat::ice_water_conduction::water_heat;
use crate::heat::latent::deposit;
use crate::support::compensated;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Resting water particles on ice -> virtual water.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaterAbsorption {
    /// Speed below which a particle is at rest, m/s.
    pub rest_speed: f32,
    /// Age a particle must reach before it can be absorbed, s.
    pub min_age: f32,
}

impl Default for WaterAbsorption {
    fn default() -> Self {
        WaterAbsorption {
            rest_speed: 0.02,
            min_age: 0.5,
        }
    }
}

impl StageType for WaterAbsorption {
    const NAME: &'static str = "WaterAbsorption";
    const SUMMARY: &'static str =
        "water particles resting on ice -> virtual water of the nearby external ice (Sec. 5.2)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("rest_speed", "m/s", "speed below which a particle rests").range(0.0, 10.0),
        ParamDoc::new("min_age", "s", "age before a particle can be absorbed").range(0.0, 1e6),
    ];
}

#[typetag::serde]
impl Stage for WaterAbsorption {
    fn info(&self) -> StageInfo {
        StageInfo::new("phase transition")
            .effect("drops")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .reads(&[
                &PHASE,
                &POSITION,
                &VELOCITY,
                &AGE,
                &MASS,
                &OPEN_FACES,
                &OBJECT,
            ])
            .updates(&[
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &TEMPERATURE,
                &TEMPERATURE_LO,
                &LATENT_HEAT,
            ])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "rest_speed", self.rest_speed as f64);
        c.param(Self::PARAMS, "min_age", self.min_age as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_water(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("WaterAbsorption needs the ice lattice".into()))?;
        let mut gone = vec![];
        {
            let (phase, pos, vel) = (
                ctx.read(&PHASE)?,
                ctx.read(&POSITION)?,
                ctx.read(&VELOCITY)?,
            );
            let (age, mass, open) = (ctx.read(&AGE)?, ctx.read(&MASS)?, ctx.read(&OPEN_FACES)?);
            let object = ctx.read(&OBJECT)?;
            let objects = &ctx.world().objects;
            let mut zh = ctx.write(&VIRTUAL_WATER)?;
            let mut zl = ctx.write(&VIRTUAL_WATER_LO)?;
            let mut temp = ctx.write(&TEMPERATURE)?;
            let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
            let mut latent = ctx.write(&LATENT_HEAT)?;
            for i in 0..phase.len() {
                if phase[i] != WATER || age[i] < self.min_age || vel[i].length() >= self.rest_speed
                {
                    continue;
                }
                let c = lat.cell_of_point(pos[i]);
                if !lat.occupied(c + FACES[3]) {
                    continue; // not resting on ice
                }
                let mut heirs = vec![];
                for dz in -1..=1 {
                    for dy in -1..=1 {
                        for dx in -1..=1 {
                            if let Some(q) = lat.at(c + IVec3::new(dx, dy, dz)) {
                                if phase[q as usize] == ICE && open[q as usize] > 0 {
                                    heirs.push(q as usize);
                                }
                            }
                        }
                    }
                }
                if heirs.is_empty() {
                    continue;
                }
                let k = heirs.len() as f64;
                let share = mass[i] as f64 / RHO_WATER / k;
                let t = compensated::value(temp[i], temp_lo[i]);
                let heat = water_heat(mass[i] as f64, t, latent[i] as f64) / k;
                for q in heirs {
                    compensated::add(&mut zh[q], &mut zl[q], share);
                    let mat = &objects[object[q] as usize].material;
                    deposit(
                        heat,
                        mass[q] as f64,
                        mat.specific_heat as f64,
                        mat.melting_point as f64,
                        &mut temp[q],
                        &mut temp_lo[q],
                        &mut latent[q],
                    );
                }
                gone.push(i);
            }
        }
        ctx.record_count("water_absorbed", gone.len() as f64);
        for i in gone {
            ctx.despawn(i)?;
        }
        Ok(())
    }
}
