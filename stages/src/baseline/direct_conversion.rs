//! Direct conversion, the [IUDN10] baseline the paper compares against (docs/method.md, The baseline [IUDN10]):
//! an ice particle that has absorbed its full latent heat, `E_a >= m_a L`, is replaced in place
//! by `n_w` water particles of mass `m_a / n_w` each, at rest, on a fixed sub-grid of its voxel.
//! There is no virtual water and no gradual loss of ice volume: the ice shrinks one whole voxel
//! at a time, wherever it melts. Heat beyond the latent heat warms the new water; the
//! neighbours of the removed voxel are re-classified as external where they now face air.
//! The water then flows by the same SPH and ice-water stages as the paper's method.

use icemelt_framework::glam::Vec3;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use serde::{Deserialize, Serialize};

use crate::heat::latent::{sensible, LATENT_CONVERTED};
use crate::phase::births;
use crate::setup::exposure::reclassify_around;
use crate::support::compensated;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Ice -> water particles once the full latent heat is absorbed ([IUDN10]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DirectConversion {
    /// n_w, water particles per melted ice particle (the paper: "some"; public
    /// re-implementations use 1).
    pub particles_per_voxel: u32,
}

impl Default for DirectConversion {
    fn default() -> Self {
        DirectConversion {
            particles_per_voxel: 1,
        }
    }
}

impl StageType for DirectConversion {
    const NAME: &'static str = "DirectConversion";
    const SUMMARY: &'static str =
        "[IUDN10] baseline: a fully melted ice particle becomes n_w water particles in place, no virtual water";
    const PARAMS: &'static [ParamDoc] = &[ParamDoc::new(
        "particles_per_voxel",
        "-",
        "n_w water particles per melted ice particle",
    )
    .range(1.0, 27.0)];
}

/// Offsets (in voxel spacings, from the voxel centre) of `n` particles: the first `n` centres
/// of a `k^3` sub-grid, `k = ceil(cbrt(n))`, x fastest; one particle sits at the centre.
pub fn sub_positions(n: u32) -> Vec<Vec3> {
    let k = (1..=n).find(|k| k * k * k >= n).unwrap_or(1);
    (0..n)
        .map(|i| {
            let (x, y, z) = (i % k, (i / k) % k, i / (k * k));
            (Vec3::new(x as f32, y as f32, z as f32) + Vec3::splat(0.5)) / k as f32
                - Vec3::splat(0.5)
        })
        .collect()
}

/// One ice particle to convert.
struct Conversion {
    /// Index of the ice particle.
    p: usize,
    /// Its voxel centre, m.
    centre: Vec3,
    /// Total mass it turns into, kg (ice and any virtual water).
    mass: f64,
    /// Heat beyond its latent heat, J, carried by the new water as sensible heat.
    excess: f64,
    /// Latent heat of its ice, m_ice L, J.
    latent: f64,
}

#[typetag::serde]
impl Stage for DirectConversion {
    fn info(&self) -> StageInfo {
        StageInfo::new("phase transition")
            .requires(
                crate::setup::voxelize::LATTICE,
                crate::setup::voxelize::LATTICE_HINT,
            )
            .effect("melting")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .write_key(Key::Particles)
            .reads(&[&OBJECT, &PHASE, &POSITION])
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
            .writes(&[&VELOCITY, &AGE])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(
            Self::PARAMS,
            "particles_per_voxel",
            self.particles_per_voxel as f64,
        );
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        match ctx.read(&LATENT_HEAT) {
            Ok(e) if !e.iter().any(|&x| x > 0.0) => Activity::Skip("no latent heat absorbed"),
            _ => Activity::Run,
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("DirectConversion needs the ice lattice".into()))?;
        let objects = &ctx.world().objects;
        let planes = ctx.world().planes.clone();
        let mut todo: Vec<Conversion> = vec![];
        {
            let (object, phase, latent, temp, temp_lo, volume, volume_lo, mass, z, z_lo) = (
                ctx.read(&OBJECT)?,
                ctx.read(&PHASE)?,
                ctx.read(&LATENT_HEAT)?,
                ctx.read(&TEMPERATURE)?,
                ctx.read(&TEMPERATURE_LO)?,
                ctx.read(&ICE_VOLUME)?,
                ctx.read(&ICE_VOLUME_LO)?,
                ctx.read(&MASS)?,
                ctx.read(&VIRTUAL_WATER)?,
                ctx.read(&VIRTUAL_WATER_LO)?,
            );
            for p in 0..phase.len() {
                if phase[p] != ICE || latent[p] <= 0.0 {
                    continue;
                }
                let mat = &objects[object[p] as usize].material;
                let (rho, l) = (mat.density as f64, mat.latent_heat as f64);
                let m_ice = rho * compensated::value(volume[p], volume_lo[p]);
                let e = latent[p] as f64;
                if e < m_ice * l {
                    continue;
                }
                let Some(c) = ctx.cell_of(p)? else { continue };
                let t = compensated::value(temp[p], temp_lo[p]);
                let stored = e + sensible(
                    mass[p] as f64,
                    mat.specific_heat as f64,
                    mat.melting_point as f64,
                    t,
                );
                todo.push(Conversion {
                    p,
                    centre: lat.centre(c),
                    mass: m_ice + RHO_WATER * compensated::value(z[p], z_lo[p]),
                    excess: stored - m_ice * l,
                    latent: m_ice * l,
                });
            }
        }
        if todo.is_empty() {
            return Ok(());
        }
        // The neighbours of the removed voxels may now face air.
        let gone: Vec<usize> = todo.iter().map(|c| c.p).collect();
        let is_gone = |q: u32| gone.binary_search(&(q as usize)).is_ok();
        let cells: Vec<_> = gone
            .iter()
            .filter_map(|&p| ctx.cell_of(p).transpose())
            .collect::<Result<_, _>>()?;
        {
            let mut open = ctx.write(&OPEN_FACES)?;
            let mut air = ctx.write(&AIR_FACES)?;
            reclassify_around(lat, &cells, &planes, is_gone, &mut open, &mut air);
        }
        let spacing = lat.spacing;
        let mut births = Vec::with_capacity(todo.len() * self.particles_per_voxel as usize);
        for c in &todo {
            births.extend(births::spawn_at_rest(
                ctx,
                c.centre,
                spacing,
                self.particles_per_voxel,
                c.mass,
                c.excess,
            )?);
            ctx.despawn(c.p)?;
        }
        births::record(ctx, spacing, births);

        ctx.ledger_add(LATENT_CONVERTED, todo.iter().map(|c| c.latent).sum());
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sub_positions_lie_inside_the_voxel_and_are_distinct() {
        assert_eq!(sub_positions(1), vec![Vec3::ZERO]);
        for n in 1..=27 {
            let s = sub_positions(n);
            assert_eq!(s.len(), n as usize);
            assert!(s.iter().all(|o| o.abs().max_element() < 0.5));
            for (i, a) in s.iter().enumerate() {
                assert!(s[i + 1..].iter().all(|b| a.distance(*b) > 0.1), "n = {n}");
            }
        }
    }
}
