//! Heat conduction between water particles and the ice they touch (docs/method.md, Beyond the paper): for a
//! water particle within `radius` voxels of an ice particle, `dQ = G (T_ice - T_water) dt` with
//! `G = k_h dx`, k_h the harmonic mean of the two conductivities (ice conducts about four times
//! better than water). Water below the melting point freezes: its latent-heat field goes
//! negative (heat released, at most m L) before its temperature drops further, and rises back
//! (thawing) when heat returns. Fluxes are clipped like the lattice conduction's, so any step
//! stays bounded; the pair exchange is exactly antisymmetric, so heat is conserved.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::heat::latent::deposit;
use crate::phase::water_emission::WATER_BIRTH_TEMPERATURE;
use crate::support::compensated;
use crate::support::constants::{C_ICE, C_WATER, K_WATER};
use crate::support::fields::*;

/// Ice <-> water-particle conduction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct IceWaterConduction {
    /// Contact distance, in voxels.
    pub radius: f32,
}

impl Default for IceWaterConduction {
    fn default() -> Self {
        IceWaterConduction { radius: 1.0 }
    }
}

impl StageType for IceWaterConduction {
    const NAME: &'static str = "IceWaterConduction";
    const SUMMARY: &'static str =
        "heat between water particles and touching ice, harmonic-mean conductivity; water freezes below 273.15 K";
    const PARAMS: &'static [ParamDoc] =
        &[ParamDoc::new("radius", "voxels", "contact distance").range(0.5, 2.0)];
}

/// Water's latent heat of fusion, J/kg.
const L_WATER: f64 = 333.5e3;

/// Adds `dq` J to a water particle (mass `m`): sensible heat above the melting point; below it,
/// freezing (latent field `e` down to `-m L`), then the frozen particle cools with ice's
/// specific heat.
pub fn deposit_water(dq: f64, m: f64, t: &mut f64, e: &mut f64) {
    let tm = WATER_BIRTH_TEMPERATURE as f64;
    let c_ice = C_ICE;
    let mut q = dq;
    if q < 0.0 {
        // Cool the liquid to the melting point, then freeze, then cool the ice.
        if *t > tm && *e >= 0.0 {
            let room = m * C_WATER * (*t - tm);
            let take = (-q).min(room);
            *t -= take / (m * C_WATER);
            q += take;
        }
        if q < 0.0 {
            let room = m * L_WATER + *e;
            let take = (-q).min(room.max(0.0));
            *e -= take;
            q += take;
        }
        if q < 0.0 {
            *t += q / (m * c_ice);
        }
    } else {
        if *t < tm {
            let room = m * c_ice * (tm - *t);
            let give = q.min(room);
            *t += give / (m * c_ice);
            q -= give;
        }
        if q > 0.0 && *e < 0.0 {
            let give = q.min(-*e);
            *e += give;
            q -= give;
        }
        if q > 0.0 {
            *t += q / (m * C_WATER);
        }
    }
}

/// Heat stored in a water particle relative to liquid water at the melting point, J (the
/// inverse of [`deposit_water`]).
pub fn water_heat(m: f64, t: f64, e: f64) -> f64 {
    let tm = WATER_BIRTH_TEMPERATURE as f64;
    e + m * (t - tm) * if t >= tm { C_WATER } else { C_ICE }
}

#[typetag::serde]
impl Stage for IceWaterConduction {
    fn info(&self) -> StageInfo {
        StageInfo::new("heat transfer")
            .effect("conduction")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS, &OBJECT])
            .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "radius", self.radius as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_water(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let scene = ctx.world();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("IceWaterConduction needs the ice lattice".into()))?;
        let dx = lat.spacing;
        let r2 = (self.radius * dx) * (self.radius * dx);
        let dt = ctx.thermal_dt();
        let reach = self.radius.ceil() as i32;
        let (phase_col, pos_col) = (ctx.read(&PHASE)?, ctx.read(&POSITION)?);
        let (mass_col, object_col) = (ctx.read(&MASS)?, ctx.read(&OBJECT)?);
        let (phase, pos, mass, object): (&[u32], &[Vec3], &[f32], &[u32]) =
            (&phase_col, &pos_col, &mass_col, &object_col);
        let mut temp = ctx.write(&TEMPERATURE)?;
        let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
        let mut latent = ctx.write(&LATENT_HEAT)?;
        let t: Vec<f64> = (0..phase.len())
            .map(|p| compensated::value(temp[p], temp_lo[p]))
            .collect();
        let water: Vec<usize> = (0..phase.len()).filter(|&p| phase[p] == WATER).collect();
        let mat = |p: usize| &scene.objects[object[p] as usize].material;
        let (cond, spec): (Vec<f64>, Vec<f64>) = (0..phase.len())
            .map(|p| (mat(p).conductivity as f64, mat(p).specific_heat as f64))
            .unzip();
        // Heat into each water particle from each ice particle it touches (J), from the
        // temperatures at the start of the step.
        let flows: Vec<Vec<(u32, f64)>> = water
            .par_iter()
            .map(|&w| {
                let c = lat.cell_of_point(pos[w]);
                let mut touching = vec![];
                for dz in -reach..=reach {
                    for dy in -reach..=reach {
                        for dxx in -reach..=reach {
                            if let Some(i) = lat.at(c + IVec3::new(dxx, dy, dz)) {
                                if phase[i as usize] == ICE
                                    && pos[i as usize].distance_squared(pos[w]) <= r2
                                {
                                    touching.push(i as usize);
                                }
                            }
                        }
                    }
                }
                let n = touching.len() as f64;
                let cw = mass[w] as f64 * C_WATER;
                touching
                    .into_iter()
                    .map(|i| {
                        let ki = cond[i];
                        let kh = 2.0 * ki * K_WATER / (ki + K_WATER);
                        let ci = mass[i] as f64 * spec[i];
                        let dtemp = t[i] - t[w];
                        let clip = dtemp.abs() * (cw / n).min(ci / 6.0);
                        (i as u32, (kh * dx as f64 * dt * dtemp).clamp(-clip, clip))
                    })
                    .collect()
            })
            .collect();
        let mut into_ice = vec![0.0f64; phase.len()];
        for (k, &w) in water.iter().enumerate() {
            let q: f64 = flows[k].iter().map(|f| f.1).sum();
            if q != 0.0 {
                let (mut tw, mut ew) = (t[w], latent[w] as f64);
                deposit_water(q, mass[w] as f64, &mut tw, &mut ew);
                compensated::set(&mut temp[w], &mut temp_lo[w], tw);
                latent[w] = ew as f32;
            }
            for &(i, f) in &flows[k] {
                into_ice[i as usize] -= f;
            }
        }
        for (i, &q) in into_ice.iter().enumerate() {
            if q != 0.0 {
                let m = mat(i);
                deposit(
                    q,
                    mass[i] as f64,
                    m.specific_heat as f64,
                    m.melting_point as f64,
                    &mut temp[i],
                    &mut temp_lo[i],
                    &mut latent[i],
                );
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn water_cools_then_freezes_then_thaws_back() {
        let m = 1e-3;
        let tm = WATER_BIRTH_TEMPERATURE as f64;
        let (mut t, mut e) = (tm + 2.0, 0.0f64);
        deposit_water(-m * C_WATER * 2.0, m, &mut t, &mut e);
        assert!((t - tm).abs() < 1e-9 && e == 0.0, "{t} {e}");
        deposit_water(-100.0, m, &mut t, &mut e);
        assert!((e + 100.0).abs() < 1e-9 && (t - tm).abs() < 1e-9, "{t} {e}");
        deposit_water(150.0, m, &mut t, &mut e);
        assert!(
            e.abs() < 1e-12 && (t - (tm + 50.0 / (m * C_WATER))).abs() < 1e-9,
            "{t} {e}"
        );
        assert!((water_heat(m, t, e) - 50.0).abs() < 1e-9);
    }
}
