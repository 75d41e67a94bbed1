//! Radiant heat by photon tracing (paper Sec. 4, Eq. 1). Each of the N photons a source emits
//! in a step of length dt carries `E_p = eps sigma T^4 A dt / N` (the paper says "N per unit
//! time"; only N per step makes the energy add up); a particle hit by N_a photons gains
//! `N_a E_p`. Photons stop at the first external particle on their path. Two stages: panels
//! (area radiators, Lambertian) and point radiators (isotropic, power P: `E_p = P dt / N`).
//! Every step, energy absorbed + escaped = energy emitted (ledger `radiation_*_J`).

use icemelt_framework::scene::{HeatSource, SourceShape};
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::heat::latent::{deposit, ENERGY_ABSORBED};
use crate::heat::photons::{cosine_direction, sphere_direction, trace};
use crate::support::constants::SIGMA;
#[cfg(feature = "gpu")]
use crate::support::device_tables::{material_table, opaque_zero};
use crate::support::fields::*;
#[cfg(feature = "gpu")]
use icemelt_framework::bytemuck;
#[cfg(feature = "gpu")]
use icemelt_framework::gpu::{groups, Gpu};
#[cfg(feature = "gpu")]
use icemelt_framework::wgpu;

/// Ledger key: radiant energy emitted by the sources, J.
pub const EMITTED: &str = "radiation_emitted_J";
/// Ledger key: radiant energy that missed the ice, J.
pub const ESCAPED: &str = "radiation_escaped_J";

macro_rules! radiation_stage {
    ($name:ident, $label:literal, $summary:literal, $matches:pat) => {
        #[doc = $summary]
        #[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
        #[serde(deny_unknown_fields, default)]
        pub struct $name {
            /// Photons per source per step.
            pub photons: u32,
            /// Share of a landing photon's energy the ice absorbs (the rest escapes), (0, 1].
            pub absorptivity: f32,
        }

        impl Default for $name {
            fn default() -> Self {
                $name {
                    photons: 20_000,
                    absorptivity: 1.0,
                }
            }
        }

        impl StageType for $name {
            const NAME: &'static str = $label;
            const SUMMARY: &'static str = $summary;
            const PARAMS: &'static [ParamDoc] = &[
                ParamDoc::new("photons", "-", "photons per source per step").range(1.0, 1e8),
                ParamDoc::new("absorptivity", "-", "absorbed share of a landing photon")
                    .range(1e-6, 1.0),
            ];
        }

        #[typetag::serde]
        impl Stage for $name {
            fn info(&self) -> StageInfo {
                StageInfo::new("heat transfer")
                    .gpu()
                    .effect("radiation")
                    .rate(Rate::Substep)
                    .read_key(Key::Particles)
                    .reads(&[&MASS, &OBJECT, &PHASE])
                    .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT])
            }

            fn validate(&self) -> Result<(), Vec<ParamError>> {
                let mut c = Checks::default();
                c.param(Self::PARAMS, "photons", self.photons as f64);
                c.param(Self::PARAMS, "absorptivity", self.absorptivity as f64);
                c.finish()
            }

            fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
                if !ctx
                    .world()
                    .sources
                    .iter()
                    .any(|s| matches!(s.shape, $matches))
                {
                    Activity::Skip("no heat source of this kind")
                } else if ctx.is_empty() {
                    Activity::Skip("no particles")
                } else {
                    Activity::Run
                }
            }

            fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
                let sources: Vec<(usize, HeatSource)> = ctx
                    .world()
                    .sources
                    .iter()
                    .cloned()
                    .enumerate()
                    .filter(|(_, s)| matches!(s.shape, $matches))
                    .collect();
                for (i, s) in sources {
                    #[cfg(feature = "gpu")]
                    if let Some(gpu) = ctx.gpu() {
                        let (absorbed, total) = radiate_device(
                            ctx,
                            gpu,
                            i,
                            &s,
                            self.photons,
                            self.absorptivity as f64,
                        )?;
                        ctx.ledger_add(ENERGY_ABSORBED, absorbed);
                        ctx.ledger_add(EMITTED, total);
                        ctx.ledger_add(ESCAPED, total - absorbed);
                        continue;
                    }
                    radiate(ctx, i, &s, self.photons, self.absorptivity as f64)?;
                }
                Ok(())
            }
        }
    };
}

radiation_stage!(
    PanelRadiation,
    "PanelRadiation",
    "area radiators by photon tracing, E_p = eps sigma T^4 A dt / N (Eq. 1)",
    SourceShape::Panel { .. }
);
radiation_stage!(
    PointRadiation,
    "PointRadiation",
    "point radiators by photon tracing, E_p = P dt / N, isotropic (Sec. 4)",
    SourceShape::Point { .. }
);

/// Energy a source emits in a step of `dt` thermal seconds, J.
fn emitted(s: &HeatSource, dt: f64) -> f64 {
    match &s.shape {
        SourceShape::Panel { size, .. } => {
            s.emissivity as f64
                * SIGMA
                * (s.temperature as f64).powi(4)
                * (size.x * size.y) as f64
                * dt
        }
        SourceShape::Point { power, .. } => *power as f64 * dt,
    }
}

/// The WGSL kernels of the device path.
#[cfg(feature = "gpu")]
const PHOTONS_WGSL: &str = concat!(
    include_str!("../support/shaders/common.wgsl"),
    include_str!("../support/shaders/lattice.wgsl"),
    include_str!("shaders/photons.wgsl")
);

/// The device path of one source for one step: photons traced and counted per particle on
/// the device (integer atomics: exact), heat deposited there; the ice-hit count comes back
/// (8 bytes) so the ledger books `hits x E_p x absorptivity` exactly. Returns (absorbed,
/// emitted), J.
#[cfg(feature = "gpu")]
fn radiate_device(
    ctx: &StageCtx<'_>,
    gpu: &Gpu,
    index: usize,
    s: &HeatSource,
    n: u32,
    absorptivity: f64,
) -> Result<(f64, f64), StageError> {
    let total = emitted(s, ctx.thermal_dt());
    let e_p = total / n as f64;
    let lat = ctx
        .lattice()?
        .ok_or_else(|| StageError::Other("radiation needs the ice lattice".into()))?;
    let seed = ctx.seed((index as u64) << 32);
    let (kind, center, normal, size) = match &s.shape {
        SourceShape::Panel {
            center,
            normal,
            size,
        } => (0u32, *center, normal.normalize(), *size),
        SourceShape::Point { position, .. } => (
            1,
            *position,
            icemelt_framework::glam::Vec3::Y,
            icemelt_framework::glam::Vec2::ZERO,
        ),
    };
    let mut p: Vec<u8> = vec![];
    let mut f = |v: f32| p.extend_from_slice(&v.to_le_bytes());
    f(lat.origin.x);
    f(lat.origin.y);
    f(lat.origin.z);
    f(lat.spacing);
    let words =
        |p: &mut Vec<u8>, v: &[u32]| v.iter().for_each(|w| p.extend_from_slice(&w.to_le_bytes()));
    words(&mut p, &[lat.dims[0], lat.dims[1], lat.dims[2], n]);
    for v in [center.x, center.y, center.z] {
        p.extend_from_slice(&v.to_le_bytes());
    }
    words(&mut p, &[kind]);
    for v in [normal.x, normal.y, normal.z] {
        p.extend_from_slice(&v.to_le_bytes());
    }
    words(&mut p, &[seed as u32]);
    for v in [size.x, size.y] {
        p.extend_from_slice(&v.to_le_bytes());
    }
    words(&mut p, &[(seed >> 32) as u32, ctx.len() as u32]);
    p.extend_from_slice(&((e_p * absorptivity) as f32).to_le_bytes());
    words(&mut p, &[0, 0, 0]);
    let params = ctx.upload("photon params", &p, wgpu::BufferUsages::UNIFORM)?;
    let materials = ctx.upload(
        "materials",
        &material_table(ctx.world()),
        wgpu::BufferUsages::STORAGE,
    )?;
    let hits = gpu.storage("photon hits", ctx.len() as u64 * 4);
    let totals = gpu.storage("photon totals", 8);
    let opaque = opaque_zero(ctx)?;
    let (_, lattice) = ctx.device_structure()?;
    let trace_k = gpu.pipeline("photons", PHOTONS_WGSL, "trace")?;
    let deposit_k = gpu.pipeline("photons", PHOTONS_WGSL, "deposit_hits")?;
    let g1 = gpu.bind(
        "photon trace",
        &trace_k,
        &[
            (0, params.as_entire_binding()),
            (1, lattice.as_entire_binding()),
            (2, hits.as_entire_binding()),
            (3, totals.as_entire_binding()),
        ],
    )?;
    let g2 = gpu.bind(
        "photon deposit",
        &deposit_k,
        &[
            (0, params.as_entire_binding()),
            (2, hits.as_entire_binding()),
            (3, totals.as_entire_binding()),
            (4, ctx.device_binding(MASS.name)?),
            (5, ctx.device_binding(OBJECT.name)?),
            (6, ctx.device_binding(PHASE.name)?),
            (7, ctx.device_binding(TEMPERATURE.name)?),
            (8, ctx.device_binding(TEMPERATURE_LO.name)?),
            (9, ctx.device_binding(LATENT_HEAT.name)?),
            (10, materials.as_entire_binding()),
            (63, opaque.as_entire_binding()),
        ],
    )?;
    gpu.dispatch(
        "photons",
        &[
            (&trace_k, &g1, groups(n as usize, 64).min(65_535)),
            (&deposit_k, &g2, groups(ctx.len(), 64)),
        ],
    )?;
    let back = ctx.read_back(&[(&totals, 8)])?;
    let counts: &[u32] = bytemuck::cast_slice(&back[0]);
    Ok((counts[0] as f64 * e_p * absorptivity, total))
}

/// Emits, traces and deposits the photons of one source for one step.
fn radiate(
    ctx: &mut StageCtx<'_>,
    index: usize,
    s: &HeatSource,
    n: u32,
    absorptivity: f64,
) -> Result<(), StageError> {
    let dt = ctx.thermal_dt();
    let total = emitted(s, dt);
    let e_p = total / n as f64;
    let seeds: Vec<u64> = (0..n.div_ceil(crate::heat::photons::BATCH) as u64)
        .map(|b| ctx.seed(((index as u64) << 32) | b))
        .collect();
    let tally = {
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("radiation needs the ice lattice".into()))?;
        let shape = s.shape.clone();
        trace(
            lat,
            ctx.len(),
            n,
            e_p,
            absorptivity,
            |b| seeds[b as usize],
            move |rng| match &shape {
                SourceShape::Panel {
                    center,
                    normal,
                    size,
                } => {
                    let nn = normal.normalize();
                    let (t, b) = nn.any_orthonormal_pair();
                    let (u, v): (f32, f32) = (rng.random(), rng.random());
                    let o = *center + t * ((u - 0.5) * size.x) + b * ((v - 0.5) * size.y);
                    (o, cosine_direction(rng, nn))
                }
                SourceShape::Point { position, .. } => (*position, sphere_direction(rng)),
            },
        )
    };
    let objects = &ctx.world().objects;
    let mut absorbed = 0.0;
    {
        let (mass, object, phase) = (ctx.read(&MASS)?, ctx.read(&OBJECT)?, ctx.read(&PHASE)?);
        let mut t = ctx.write(&TEMPERATURE)?;
        let mut tl = ctx.write(&TEMPERATURE_LO)?;
        let mut e = ctx.write(&LATENT_HEAT)?;
        for (p, &q) in tally.absorbed.iter().enumerate() {
            if q > 0.0 && phase[p] == ICE {
                let mat = &objects[object[p] as usize].material;
                deposit(
                    q,
                    mass[p] as f64,
                    mat.specific_heat as f64,
                    mat.melting_point as f64,
                    &mut t[p],
                    &mut tl[p],
                    &mut e[p],
                );
                absorbed += q;
            }
        }
    }
    let escaped = tally.escaped + (tally.absorbed.iter().sum::<f64>() - absorbed);
    ctx.ledger_add(ENERGY_ABSORBED, absorbed);
    ctx.ledger_add(EMITTED, total);
    ctx.ledger_add(ESCAPED, escaped);
    Ok(())
}
