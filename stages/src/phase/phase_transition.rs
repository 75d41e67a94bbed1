//! Phase transition, the paper's method (Eq. 2-3): latent heat turns ice gradually into
//! virtual water. `ratio = dE_a / (m_a L)` (Eq. 2), `dV = gamma V_a ratio` is added to Z_a and
//! `dV / gamma` taken from V_a (Eq. 3), with gamma = rho_ice / rho_water so that mass is
//! conserved; the particle mass follows the ice volume, m_a = rho_ice V_a. A particle that
//! melts away first hands its virtual water (and any heat beyond its latent heat) to its ice
//! neighbours (Sec. 5.2, case 1); the external/interior classification of those neighbours is
//! updated. A particle with no ice neighbour left (the last of a piece) turns its water into
//! water particles at rest in its voxel, of at most one voxel volume each, warmed by the
//! excess heat.

use icemelt_framework::glam::Vec3;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{
    Activity, Key, ParamDoc, Rate, Stage, StageCtx, StageError, StageInfo, StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::heat::latent::{deposit, LATENT_CONVERTED};
use crate::setup::exposure::reclassify_around;
use crate::support::compensated;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Water left by a particle that melted away with no ice neighbour to take it.
struct Orphan {
    /// Its voxel centre, m.
    centre: Vec3,
    /// Water volume, m^3.
    volume: f64,
    /// Heat beyond its latent heat, J.
    excess: f64,
}

/// Gradual ice -> virtual water conversion (Eq. 2-3).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PhaseTransition {
    /// The melt-layer model (with `Conduction.melt_layer`): a particle that melts away stays
    /// in its voxel holding its melt as water (no ice mass, Z = its water), which conducts and
    /// warms above the melting point; it is removed only once its water has left (e.g. by
    /// VirtualWaterTransfer). Default false: the paper's method.
    pub retain_melt: bool,
}

impl StageType for PhaseTransition {
    const NAME: &'static str = "PhaseTransition";
    const SUMMARY: &'static str =
        "latent heat -> virtual water, gamma = rho_ice/rho_water, mass follows ice volume (Eq. 2-3, Sec. 5.2)";
    const PARAMS: &'static [ParamDoc] = &[ParamDoc::new("retain_melt", "-", "a melted particle keeps its water in its voxel (the melt layer, with Conduction.melt_layer)")];
}

/// Per-particle result of the conversion.
struct Melt {
    /// Latent heat turned into water this step, J.
    converted: f64,
    /// Heat beyond the particle's whole latent heat, J (only when it melted away).
    excess: f64,
    /// Whether the particle melted away.
    gone: bool,
}

#[typetag::serde]
impl Stage for PhaseTransition {
    fn info(&self) -> StageInfo {
        let info = StageInfo::new("phase transition");
        let info = if self.retain_melt {
            info.requires(
                crate::heat::conduction::MELT_LAYER,
                "add Conduction with melt_layer: true (and the \"conduction\" effect) so that the kept melt conducts as water",
            )
        } else {
            info
        };
        info.effect("melting")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .reads(&[&OBJECT, &PHASE])
            .updates(&[
                &LATENT_HEAT,
                &TEMPERATURE,
                &TEMPERATURE_LO,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &MASS,
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &OPEN_FACES,
                &AIR_FACES,
            ])
            .fields(&[&POSITION, &VELOCITY, &AGE])
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        let any = ctx
            .read(&LATENT_HEAT)
            .map(|e| e.iter().any(|&x| x > 0.0))
            .unwrap_or(true);
        // Retained melt also goes once its water has left.
        if any || self.retain_melt {
            Activity::Run
        } else {
            Activity::Skip("no latent heat to convert")
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let objects = &ctx.world().objects;
        let planes = ctx.world().planes.clone();
        let retain = self.retain_melt;
        let (converted, orphans, gone) = {
            let (object_col, phase_col) = (ctx.read(&OBJECT)?, ctx.read(&PHASE)?);
            let (object, phase) = (&*object_col, &*phase_col);
            let mut latent = ctx.write(&LATENT_HEAT)?;
            let mut temp = ctx.write(&TEMPERATURE)?;
            let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
            let mut volume = ctx.write(&ICE_VOLUME)?;
            let mut volume_lo = ctx.write(&ICE_VOLUME_LO)?;
            let mut mass = ctx.write(&MASS)?;
            let mut water = ctx.write(&VIRTUAL_WATER)?;
            let mut water_lo = ctx.write(&VIRTUAL_WATER_LO)?;
            let melt_one = |p: usize,
                            e: &mut f32,
                            v: &mut f32,
                            v_lo: &mut f32,
                            m: &mut f32,
                            z: &mut f32,
                            z_lo: &mut f32| {
                let none = Melt {
                    converted: 0.0,
                    excess: 0.0,
                    gone: false,
                };
                let retained = retain && phase[p] == ICE && *m == 0.0;
                if retained && compensated::value(*z, *z_lo) <= 0.0 {
                    // Its water has left: nothing remains in the voxel.
                    return Melt {
                        converted: 0.0,
                        excess: *e as f64,
                        gone: true,
                    };
                }
                if phase[p] != ICE || *e <= 0.0 || retained {
                    return none;
                }
                let mat = &objects[object[p] as usize].material;
                let (rho, l) = (mat.density as f64, mat.latent_heat as f64);
                let e0 = *e as f64;
                let m_ice = rho * compensated::value(*v, *v_lo);
                if e0 >= m_ice * l && retain {
                    // Melts away and stays as water in its voxel, warmed by the excess.
                    compensated::add(z, z_lo, m_ice / RHO_WATER);
                    compensated::set(v, v_lo, 0.0);
                    *m = 0.0;
                    *e = (e0 - m_ice * l) as f32;
                    return Melt {
                        converted: m_ice * l,
                        excess: 0.0,
                        gone: false,
                    };
                }
                if e0 >= m_ice * l {
                    // Melts away this step: all its ice becomes virtual water.
                    compensated::add(z, z_lo, m_ice / RHO_WATER);
                    compensated::set(v, v_lo, 0.0);
                    *m = 0.0;
                    *e = 0.0;
                    return Melt {
                        converted: m_ice * l,
                        excess: e0 - m_ice * l,
                        gone: true,
                    };
                }
                let dm = e0 / l; // Eq. 2: ratio = dE / (m L); Eq. 3: V loses ratio * V
                compensated::add(v, v_lo, -dm / rho);
                compensated::add(z, z_lo, dm / RHO_WATER); // gamma = rho_ice / rho_water
                *m = (rho * compensated::value(*v, *v_lo)) as f32;
                *e = 0.0;
                Melt {
                    converted: e0,
                    excess: 0.0,
                    gone: false,
                }
            };
            // Fixed runs of particles, each summed in order and the runs' sums in order, so
            // the total is the same on any thread count; only the particles gone are kept.
            const RUN: usize = 4096;
            let runs: Vec<(f64, Vec<(usize, f64)>)> = (
                latent.par_chunks_mut(RUN),
                volume.par_chunks_mut(RUN),
                volume_lo.par_chunks_mut(RUN),
                mass.par_chunks_mut(RUN),
                water.par_chunks_mut(RUN),
                water_lo.par_chunks_mut(RUN),
            )
                .into_par_iter()
                .enumerate()
                .map(|(r, (e, v, v_lo, m, z, z_lo))| {
                    let (mut converted, mut gone) = (0.0f64, vec![]);
                    for k in 0..e.len() {
                        let p = r * RUN + k;
                        let melt = melt_one(
                            p,
                            &mut e[k],
                            &mut v[k],
                            &mut v_lo[k],
                            &mut m[k],
                            &mut z[k],
                            &mut z_lo[k],
                        );
                        converted += melt.converted;
                        if melt.gone {
                            gone.push((p, melt.excess));
                        }
                    }
                    (converted, gone)
                })
                .collect();
            let converted: f64 = runs.iter().map(|r| r.0).sum();
            let gone_excess: Vec<(usize, f64)> = runs.into_iter().flat_map(|r| r.1).collect();
            let gone: Vec<usize> = gone_excess.iter().map(|g| g.0).collect();
            // Hand-off to ice neighbours (Sec. 5.2, case 1), in index order.
            let lat = ctx
                .lattice()?
                .ok_or_else(|| StageError::Other("PhaseTransition needs the ice lattice".into()))?;
            let is_gone = |q: u32| gone.binary_search(&(q as usize)).is_ok();
            let mut orphans = vec![];
            for &(p, excess) in &gone_excess {
                let Some(c) = ctx.cell_of(p)? else { continue };
                let heirs: Vec<usize> = FACES
                    .iter()
                    .filter_map(|d| lat.at(c + *d))
                    .filter(|&q| !is_gone(q) && phase[q as usize] == ICE)
                    .map(|q| q as usize)
                    .collect();
                let z = compensated::value(water[p], water_lo[p]);
                if heirs.is_empty() {
                    orphans.push(Orphan {
                        centre: lat.centre(c),
                        volume: z,
                        excess,
                    });
                } else {
                    let k = heirs.len() as f64;
                    for q in heirs {
                        compensated::add(&mut water[q], &mut water_lo[q], z / k);
                        let mat = &objects[object[q] as usize].material;
                        let (c, tm) = (mat.specific_heat as f64, mat.melting_point as f64);
                        deposit(
                            excess / k,
                            mass[q] as f64,
                            c,
                            tm,
                            &mut temp[q],
                            &mut temp_lo[q],
                            &mut latent[q],
                        );
                    }
                }
                compensated::set(&mut water[p], &mut water_lo[p], 0.0);
            }
            // Neighbours of removed particles may have become external.
            if !gone.is_empty() {
                let cells: Vec<_> = gone
                    .iter()
                    .filter_map(|&p| ctx.cell_of(p).transpose())
                    .collect::<Result<_, _>>()?;
                let mut open = ctx.write(&OPEN_FACES)?;
                let mut air = ctx.write(&AIR_FACES)?;
                reclassify_around(lat, &cells, &planes, is_gone, &mut open, &mut air);
            }
            (converted, orphans, gone)
        };
        ctx.ledger_add(LATENT_CONVERTED, converted);
        if !orphans.is_empty() {
            let lat = ctx.lattice()?.expect("checked above");
            let (spacing, cell) = (lat.spacing, lat.cell_volume() as f64);
            let mut births = vec![];
            for o in orphans.iter().filter(|o| o.volume > 0.0) {
                let n = (o.volume / cell).ceil().clamp(1.0, 27.0) as u32;
                let mass = o.volume * RHO_WATER;
                births.extend(crate::phase::births::spawn_at_rest(
                    ctx, o.centre, spacing, n, mass, o.excess,
                )?);
            }
            crate::phase::births::record(ctx, spacing, births);
        }
        for p in gone {
            ctx.despawn(p)?;
        }
        Ok(())
    }
}
