//! Conservation diagnostics for the run report (docs/method.md, Cases with known answers): total mass
//! `rho_ice sum V + rho_water (sum Z + water particles)` and the energy balance
//! (heat absorbed = sensible + latent heat stored), accumulated in f64 every frame.

use icemelt_framework::report::OUTPUT_GROUP;
use icemelt_framework::{Key, ParamDoc, Stage, StageCtx, StageError, StageInfo, StageType};
use serde::{Deserialize, Serialize};

use crate::heat::ice_water_conduction::water_heat;
use crate::heat::latent::{MeltCell, ENERGY_ABSORBED, LATENT_CONVERTED};
use crate::support::compensated;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Per-frame mass and energy totals, particle counts and temperature range.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Diagnostics {
    /// Total mass of the initial state, kg (set on the first call).
    #[serde(skip)]
    mass0: Option<f64>,
    /// Stored heat of the initial state, J (set on the first call).
    #[serde(skip)]
    heat0: Option<f64>,
}

impl StageType for Diagnostics {
    const NAME: &'static str = "Diagnostics";
    const SUMMARY: &'static str =
        "mass and energy totals per frame in f64 (docs/method.md, Cases with known answers), for the run report";
    const PARAMS: &'static [ParamDoc] = &[];
}

/// Totals of one state.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Totals {
    /// Ice particles.
    pub ice_particles: usize,
    /// Water particles.
    pub water_particles: usize,
    /// rho_ice sum V, kg.
    pub ice_kg: f64,
    /// rho_water sum Z, kg.
    pub virtual_water_kg: f64,
    /// Mass of water particles, kg.
    pub water_particle_kg: f64,
    /// sum V, m^3.
    pub ice_m3: f64,
    /// Heat stored relative to all ice at its melting point, J (without converted latent heat).
    pub heat_j: f64,
    /// Lowest and highest temperature, K.
    pub t_range: (f64, f64),
    /// Mass-weighted mean height (y) of the water particles, m (0 without water).
    pub water_height_m: f64,
    /// Mass-weighted RMS horizontal (x-z) distance of the water particles from their mean, m:
    /// how far the melt has spread (0 without water).
    pub water_spread_m: f64,
}

impl Diagnostics {
    /// Computes the totals of the current state.
    pub fn totals(ctx: &StageCtx<'_>) -> Result<Totals, StageError> {
        let objects = &ctx.world().objects;
        let phase = ctx.read(&PHASE)?;
        let volume = ctx.read(&ICE_VOLUME)?;
        let volume_lo = ctx.read(&ICE_VOLUME_LO)?;
        let water = ctx.read(&VIRTUAL_WATER)?;
        let water_lo = ctx.read(&VIRTUAL_WATER_LO)?;
        let mass = ctx.read(&MASS)?;
        let temp = ctx.read(&TEMPERATURE)?;
        let temp_lo = ctx.read(&TEMPERATURE_LO)?;
        let latent = ctx.read(&LATENT_HEAT)?;
        let object = ctx.read(&OBJECT)?;
        let position = ctx.read(&POSITION)?;
        let mut t = Totals {
            t_range: (f64::INFINITY, f64::NEG_INFINITY),
            ..Default::default()
        };
        for p in 0..phase.len() {
            let tp = compensated::value(temp[p], temp_lo[p]);
            t.t_range = (t.t_range.0.min(tp), t.t_range.1.max(tp));
            if phase[p] == ICE {
                // Ice frozen from water in a scene without objects (MPM) has water's ice.
                let fallback = icemelt_framework::scene::Material::default();
                let mat = objects
                    .get(object[p] as usize)
                    .map_or(&fallback, |o| &o.material);
                t.ice_particles += 1;
                let v = compensated::value(volume[p], volume_lo[p]);
                t.ice_m3 += v;
                t.ice_kg += mat.density as f64 * v;
                let z = RHO_WATER * compensated::value(water[p], water_lo[p]);
                t.virtual_water_kg += z;
                // Ice below the melting point, latent heat at it; retained melt (no ice mass)
                // and melt-layer cells above it as water (`MeltCell`).
                t.heat_j += MeltCell {
                    ice: mass[p] as f64,
                    water: z,
                    c: mat.specific_heat as f64,
                    tm: mat.melting_point as f64,
                    latent: mat.latent_heat as f64,
                }
                .enthalpy(tp, latent[p] as f64);
            } else {
                t.water_particles += 1;
                t.water_particle_kg += mass[p] as f64;
                t.heat_j += water_heat(mass[p] as f64, tp, latent[p] as f64);
            }
        }
        if phase.is_empty() {
            t.t_range = (f64::NAN, f64::NAN);
        }
        // Where the water is: first and second moments in f64, in index order.
        let (mut m, mut first, mut second) = (0.0f64, [0.0f64; 3], 0.0f64);
        for p in (0..phase.len()).filter(|&p| phase[p] != ICE) {
            let (w, x) = (mass[p] as f64, position[p].as_dvec3());
            m += w;
            for (f, v) in first.iter_mut().zip([x.x, x.y, x.z]) {
                *f += w * v;
            }
            second += w * (x.x * x.x + x.z * x.z);
        }
        if m > 0.0 {
            let c = first.map(|f| f / m);
            t.water_height_m = c[1];
            t.water_spread_m = (second / m - c[0] * c[0] - c[2] * c[2]).max(0.0).sqrt();
        }
        Ok(t)
    }
}

#[typetag::serde]
impl Stage for Diagnostics {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .output("report")
            .read_key(Key::Particles)
            .reads(&[
                &PHASE,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &MASS,
                &TEMPERATURE,
                &TEMPERATURE_LO,
                &LATENT_HEAT,
                &OBJECT,
                &POSITION,
            ])
    }

    fn save_state(&self) -> Result<Vec<u8>, StageError> {
        icemelt_framework::checkpoint::encode(&(self.mass0, self.heat0))
    }

    fn load_state(&mut self, state: &[u8]) -> Result<(), StageError> {
        (self.mass0, self.heat0) = icemelt_framework::checkpoint::decode(state)?;
        Ok(())
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let t = Self::totals(ctx)?;
        let ledger = ctx.ledger();
        let mass = t.ice_kg + t.virtual_water_kg + t.water_particle_kg;
        let heat = t.heat_j + ledger.get(LATENT_CONVERTED);
        let absorbed = ledger.get(ENERGY_ABSORBED);
        let mass0 = *self.mass0.get_or_insert(mass);
        let heat0 = *self.heat0.get_or_insert(heat);
        let stored = heat - heat0;
        ctx.record_count("ice_particles", t.ice_particles as f64);
        ctx.record_count("water_particles", t.water_particles as f64);
        ctx.record("ice_mass_kg", t.ice_kg);
        ctx.record("virtual_water_mass_kg", t.virtual_water_kg);
        ctx.record("water_particle_mass_kg", t.water_particle_kg);
        ctx.record("total_mass_kg", mass);
        ctx.record(
            "mass_drift_rel",
            if mass0 > 0.0 {
                (mass - mass0) / mass0
            } else {
                0.0
            },
        );
        ctx.record("ice_volume_m3", t.ice_m3);
        ctx.record("energy_absorbed_J", absorbed);
        ctx.record("energy_stored_J", stored);
        ctx.record("energy_balance_J", stored - absorbed);
        let converted = ctx.ledger().get(LATENT_CONVERTED);
        ctx.record(LATENT_CONVERTED, converted);
        for key in [
            crate::phase::births::WATER_BORN,
            crate::phase::births::WATER_BORN_AT_FLOOR,
        ] {
            let v = ctx.ledger().get(key);
            ctx.record(key, v);
        }
        for key in [
            crate::heat::radiation::EMITTED,
            crate::heat::radiation::ESCAPED,
            crate::phase::ice_settling::SETTLED_VOXELS,
        ] {
            let v = ctx.ledger().get(key);
            if v != 0.0 {
                ctx.record(key, v);
            }
        }
        if t.water_particles > 0 {
            ctx.record("water_height_m", t.water_height_m);
            ctx.record("water_spread_m", t.water_spread_m);
        }
        if !t.t_range.0.is_nan() {
            // No particles, no temperature range (left empty in the CSV).
            ctx.record("temperature_min_K", t.t_range.0);
            ctx.record("temperature_max_K", t.t_range.1);
        }
        Ok(())
    }
}
