//! Heat from a warm floor, table or ceiling by contact: a voxel face resting on a plane with a
//! temperature exchanges `h_c (T_plane - T) A dt` (h_c the plane's `contact_coefficient`, A the
//! face area), integrated exactly like the air exchange (stable at any step), on the voxel's
//! face: through the half cell while the particle is below its melting point
//! (`air_heat::half_cell`).

use icemelt_framework::lattice::FACES;
use icemelt_framework::{
    Activity, Key, ParamDoc, Rate, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};

use crate::heat::air_heat::{half_cell, newton_heat_surface};
use crate::heat::latent::{deposit, ENERGY_ABSORBED};
use crate::heat::surroundings::{self, Exchange, SURROUNDINGS};
use crate::setup::exposure::face_on_plane;
use crate::support::compensated;
use crate::support::fields::*;

/// Contact heat exchange with planes that have a temperature.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactHeat {}

impl StageType for ContactHeat {
    const NAME: &'static str = "ContactHeat";
    const SUMMARY: &'static str =
        "warm floor / table / ceiling: Newton exchange on voxel faces resting on a plane";
    const PARAMS: &'static [ParamDoc] = &[];
}

#[typetag::serde]
impl Stage for ContactHeat {
    fn info(&self) -> StageInfo {
        StageInfo::new("heat transfer")
            .requires(
                crate::setup::voxelize::LATTICE,
                crate::setup::voxelize::LATTICE_HINT,
            )
            .effect("contact")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&MASS, &OBJECT, &PHASE, &OPEN_FACES])
            .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT])
            .read_key(Key::resource(SURROUNDINGS))
            .write_key(Key::resource(SURROUNDINGS))
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        if ctx
            .world()
            .planes
            .iter()
            .any(|p| p.has_temperature() && p.contact_coefficient > 0.0)
        {
            Activity::Run
        } else {
            Activity::Skip("no plane with a temperature")
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let scene = ctx.world();
        let dt = ctx.thermal_dt();
        // The plates' temperatures at the step's midpoint (a schedule changes them).
        let when = ctx.thermal_time() + 0.5 * dt;
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("ContactHeat needs the ice lattice".into()))?;
        let face = (lat.spacing as f64).powi(2);
        let mut total = 0.0;
        let mut booked = vec![];
        {
            let (mass, object, phase, open) = (
                ctx.read(&MASS)?,
                ctx.read(&OBJECT)?,
                ctx.read(&PHASE)?,
                ctx.read(&OPEN_FACES)?,
            );
            let mut t = ctx.write(&TEMPERATURE)?;
            let mut tl = ctx.write(&TEMPERATURE_LO)?;
            let mut e = ctx.write(&LATENT_HEAT)?;
            for p in 0..mass.len() {
                if phase[p] != ICE || open[p] == 0 {
                    continue;
                }
                let Some(c) = ctx.cell_of(p)? else { continue };
                for d in [FACES[2], FACES[3]] {
                    if lat.occupied(c + d) {
                        continue;
                    }
                    for plane in &scene.planes {
                        let Some(tp) = plane.temperature_at(when) else {
                            continue;
                        };
                        if !face_on_plane(lat, c, d, std::slice::from_ref(plane)) {
                            continue;
                        }
                        let mat = &scene.objects[object[p] as usize].material;
                        let (m, cc, tm) = (
                            mass[p] as f64,
                            mat.specific_heat as f64,
                            mat.melting_point as f64,
                        );
                        let hc = plane.contact_coefficient as f64;
                        let g = hc * face;
                        let below = g * half_cell(hc, mat.conductivity as f64, lat.spacing as f64);
                        let q = newton_heat_surface(
                            below,
                            g,
                            m * cc,
                            compensated::value(t[p], tl[p]),
                            tp as f64,
                            tm,
                            dt,
                        );
                        deposit(q, m, cc, tm, &mut t[p], &mut tl[p], &mut e[p]);
                        total += q;
                        booked.push(Exchange {
                            particle: p as u32,
                            g_below: below,
                            g_at: g,
                            temperature: tp as f64,
                            heat: q,
                        });
                    }
                }
            }
        }
        ctx.ledger_add(ENERGY_ABSORBED, total);
        surroundings::book(ctx, booked)?;
        Ok(())
    }
}
