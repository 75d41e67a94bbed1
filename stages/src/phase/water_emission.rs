//! Water particles from virtual water (paper Sec. 5.1): when an external ice particle holds
//! more than V_wp of virtual water, a water particle of volume V_wp is created at its centre
//! with a velocity pointing out of the ice (along the sum of its open face directions), and
//! V_wp is taken from its Z. Mass is conserved exactly (m = rho_water V_wp).

use icemelt_framework::glam::Vec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType, Value,
};
use serde::{Deserialize, Serialize};

use crate::support::compensated;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Which external ice particles may emit water particles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Outlets {
    /// Any external particle (the paper: "if the ice object melts fast, water drops also
    /// appear at the other places").
    Anywhere,
    /// Only where water can leave the ice downwards: the voxel's bottom face is open (drip
    /// points, icicle tips) or rests on a floor or table (the ring where the ice meets it).
    /// Elsewhere the virtual water waits for the transfer to carry it down.
    Drip,
}

/// Creates water particles where virtual water exceeds V_wp.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WaterEmission {
    /// V_wp as a fraction of the voxel volume V_init (the paper's water-particle volume).
    pub volume_fraction: f32,
    /// Speed of a new water particle along the outward normal, m/s.
    pub speed: f32,
    /// Most particles one ice particle emits per step.
    pub max_per_step: u32,
    /// Where emission may happen.
    pub outlets: Outlets,
}

impl Default for WaterEmission {
    fn default() -> Self {
        WaterEmission {
            volume_fraction: 0.5,
            speed: 0.05,
            max_per_step: 1,
            outlets: Outlets::Drip,
        }
    }
}

impl StageType for WaterEmission {
    const NAME: &'static str = "WaterEmission";
    const SUMMARY: &'static str =
        "virtual water above V_wp -> a water particle at the ice centre, moving outward (Sec. 5.1)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("volume_fraction", "-", "V_wp / V_init").range(1e-6, 1e3),
        ParamDoc::new("speed", "m/s", "initial speed along the outward normal").range(0.0, 100.0),
        ParamDoc::new(
            "max_per_step",
            "-",
            "most particles per ice particle per step",
        )
        .range(1.0, 64.0),
        ParamDoc::new(
            "outlets",
            "-",
            "Drip (bottom face open or on a floor) or Anywhere",
        ),
    ];
}

/// Temperature of a new water particle (melt water at the melting point), K; also the
/// reference of water's sensible heat in the diagnostics.
pub const WATER_BIRTH_TEMPERATURE: f32 = 273.15;

/// V_wp, m^3, for a lattice cell volume.
pub fn water_particle_volume(fraction: f32, cell_volume: f32) -> f64 {
    fraction as f64 * cell_volume as f64
}

#[typetag::serde]
impl Stage for WaterEmission {
    fn info(&self) -> StageInfo {
        StageInfo::new("phase transition")
            .effect("drops")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .reads(&[&PHASE, &OPEN_FACES, &POSITION])
            .updates(&[&VIRTUAL_WATER, &VIRTUAL_WATER_LO])
            .writes(&[&VELOCITY, &MASS, &TEMPERATURE, &AGE])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "volume_fraction", self.volume_fraction as f64);
        c.param(Self::PARAMS, "speed", self.speed as f64);
        c.param(Self::PARAMS, "max_per_step", self.max_per_step as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        let Ok(Some(lat)) = ctx.lattice() else {
            return Activity::Skip("no ice lattice");
        };
        let vwp = water_particle_volume(self.volume_fraction, lat.cell_volume()) as f32;
        match ctx.read(&VIRTUAL_WATER) {
            Ok(z) if z.iter().all(|&x| x <= vwp) => Activity::Skip("no virtual water above V_wp"),
            _ => Activity::Run,
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("WaterEmission needs the ice lattice".into()))?;
        // The particle's f32 mass is what the store holds: take exactly that much water from Z.
        let mass =
            (RHO_WATER * water_particle_volume(self.volume_fraction, lat.cell_volume())) as f32;
        let vwp = mass as f64 / RHO_WATER;
        let n = ctx.len();
        let mut births: Vec<(Vec3, Vec3)> = vec![];
        {
            let (phase, open, pos) = (
                ctx.read(&PHASE)?,
                ctx.read(&OPEN_FACES)?,
                ctx.read(&POSITION)?,
            );
            let mut zh = ctx.write(&VIRTUAL_WATER)?;
            let mut zl = ctx.write(&VIRTUAL_WATER_LO)?;
            for p in 0..n {
                // Most exterior particles hold less than V_wp: skip them before the cell lookup.
                if phase[p] != ICE || open[p] == 0 || compensated::value(zh[p], zl[p]) <= vwp {
                    continue;
                }
                let Some(c) = ctx.cell_of(p)? else { continue };
                if self.outlets == Outlets::Drip && lat.occupied(c + FACES[3]) {
                    continue; // ice below: the water has to flow on first
                }
                let mut k = 0;
                while k < self.max_per_step && compensated::value(zh[p], zl[p]) > vwp {
                    compensated::add(&mut zh[p], &mut zl[p], -vwp);
                    let out: Vec3 = FACES
                        .iter()
                        .filter(|&&d| !lat.occupied(c + d))
                        .map(|d| d.as_vec3())
                        .sum();
                    let dir = out.try_normalize().unwrap_or(Vec3::NEG_Y);
                    // Several births from one particle in one step are spread along the normal.
                    let at = pos[p] + dir * (k as f32 * 0.25 * lat.spacing);
                    births.push((at, dir * self.speed));
                    k += 1;
                }
            }
        }
        let spacing = lat.spacing;
        crate::phase::births::record(ctx, spacing, births.iter().map(|b| b.0));
        for (x, v) in births {
            ctx.spawn(
                vec![
                    (POSITION.name, Value::Vec3(x)),
                    (VELOCITY.name, Value::Vec3(v)),
                    (MASS.name, Value::F32(mass)),
                    (PHASE.name, Value::U32(WATER)),
                    (TEMPERATURE.name, Value::F32(WATER_BIRTH_TEMPERATURE)),
                    (AGE.name, Value::F32(0.0)),
                ],
                None,
            )?;
        }
        Ok(())
    }
}
