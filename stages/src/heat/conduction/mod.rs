//! Heat conduction inside the ice (docs/method.md, Beyond the paper): the heat equation on the lattice, six
//! face neighbours, `dQ_ab = G_ab (T_b - T_a) dt` with `G_ab = k_ab dx a_ab`, `k_ab` the
//! harmonic mean of the two conductivities and `a_ab` the smaller contact-area factor
//! `(V / V_init)^(2/3)` of the two (a shrinking particle touches less).
//!
//! Explicit in time, with as many internal substeps as the stability limit
//! `dt <= safety * min_a C_a / sum_b G_ab` asks (C_a = m_a c_a; counted in the report). Each
//! pair flux is also clipped so that neither particle moves more than `1/n` of the way to the
//! other's temperature (n = its neighbour count), which makes every update a convex
//! combination of neighbour temperatures: the maximum principle

//! holds at any step size (no blow-up), and fluxes are exactly antisymmetric, so the heat
//! moved is conserved to rounding. Sensible heat below the melting point, latent heat at it.

#[cfg(feature = "gpu")]
mod device;
mod melt_layer;

use icemelt_framework::lattice::FACES;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::heat::latent::deposit_f64;
use crate::support::compensated;
use crate::support::fields::*;

/// Capability of [`Conduction`] with `melt_layer`: melt kept in its voxel conducts as water.
pub const MELT_LAYER: &str = "melt layer";

/// Lattice heat conduction between ice particles.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Conduction {
    /// Fraction of the explicit stability limit used per internal substep, in (0, 1].
    pub safety: f32,
    /// Most internal substeps per scheduler step; beyond it the clipped fluxes keep the result
    /// bounded but slow the heat flow (the report shows the count).
    pub max_substeps: u32,
    /// The melt-layer model (with `PhaseTransition.retain_melt`): melt stays in its voxel as
    /// water that conducts (K_WATER) and warms above the melting point, the one-phase Stefan
    /// problem (docs/method.md, Cases with known answers). Each cell moves its enthalpy (`heat::MeltCell`); it
    /// conducts as ice while it holds ice and as water once melted, re-evaluated every
    /// internal substep; no contact-area factor (ice and melt fill the voxel). CPU only.
    pub melt_layer: bool,
}

impl Default for Conduction {
    fn default() -> Self {
        Conduction {
            safety: 0.9,
            max_substeps: 10_000,
            melt_layer: false,
        }
    }
}

impl StageType for Conduction {
    const NAME: &'static str = "Conduction";
    const SUMMARY: &'static str =
        "heat equation on the ice lattice, harmonic-mean conductivities, stable at any step (docs/method.md, Beyond the paper)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("safety", "-", "fraction of the explicit stability limit per internal substep").range(1e-6, 1.0),
        ParamDoc::new("max_substeps", "-", "most internal substeps per step").range(1.0, 1e6),
        ParamDoc::new("melt_layer", "-", "melt stays in its voxel and conducts as water (with PhaseTransition.retain_melt; CPU only)"),
    ];
}

/// Neighbour list and conductances of one particle.
#[derive(Clone, Copy, Default)]
struct Links {
    n: u8,
    to: [u32; 6],
    g: [f64; 6],
}

#[typetag::serde]
impl Stage for Conduction {
    fn info(&self) -> StageInfo {
        let info = StageInfo::new("heat transfer")
            .requires(
                crate::setup::voxelize::LATTICE,
                crate::setup::voxelize::LATTICE_HINT,
            )
            .effect("conduction")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&MASS, &OBJECT, &PHASE, &ICE_VOLUME, &ICE_VOLUME_LO])
            .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT]);
        if self.melt_layer {
            info.reads(&[&VIRTUAL_WATER, &VIRTUAL_WATER_LO])
                .provides(MELT_LAYER)
        } else {
            info.gpu()
        }
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "safety", self.safety as f64);
        c.param(Self::PARAMS, "max_substeps", self.max_substeps as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        if ctx.len() < 2 {
            return Activity::Skip("fewer than two particles");
        }
        // Only the ice conducts here (water particles exchange heat in IceWaterConduction).
        let (Ok(t), Ok(phase)) = (ctx.read(&TEMPERATURE), ctx.read(&PHASE)) else {
            return Activity::Run;
        };
        let mut ice = t.iter().zip(phase.iter()).filter(|(_, &ph)| ph == ICE);
        let first = ice.next().map(|(&x, _)| x);
        if ice.all(|(&x, _)| Some(x) == first) {
            Activity::Skip("uniform ice temperature")
        } else {
            Activity::Run
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        if self.melt_layer {
            return self.run_melt_layer(ctx);
        }
        self.refuse_retained_melt(ctx)?;
        #[cfg(feature = "gpu")]
        if let Some(gpu) = ctx.gpu() {
            if let Some(steps) = self.run_device(ctx, gpu)? {
                ctx.record_sum("conduction_substeps", steps as f64);
            }
            return Ok(());
        }
        let scene = ctx.world();
        let objects = &scene.objects;
        let lat = ctx.lattice()?.ok_or_else(|| {
            StageError::Other("Conduction needs the ice lattice (Voxelize)".into())
        })?;
        let dx = lat.spacing as f64;
        let v_init = lat.cell_volume() as f64;
        let n = ctx.len();
        let (links, cap, min_ratio) = {
            let (mass_col, object_col) = (ctx.read(&MASS)?, ctx.read(&OBJECT)?);
            let phase_col = ctx.read(&PHASE)?;
            let (mass, object, phase): (&[f32], &[u32], &[u32]) =
                (&mass_col, &object_col, &phase_col);
            let (vh, vl) = (ctx.read(&ICE_VOLUME)?, ctx.read(&ICE_VOLUME_LO)?);
            let area: Vec<f64> = (0..n)
                .map(|p| {
                    (compensated::value(vh[p], vl[p]) / v_init)
                        .max(0.0)
                        .powf(2.0 / 3.0)
                })
                .collect();
            let cells = ctx.cells()?;
            let k = |p: usize| objects[object[p] as usize].material.conductivity as f64;
            let cap: Vec<f64> = (0..n)
                .map(|p| mass[p] as f64 * objects[object[p] as usize].material.specific_heat as f64)
                .collect();
            let links: Vec<Links> = (0..n)
                .into_par_iter()
                .map(|p| {
                    let mut l = Links::default();
                    let Some(c) = cells[p].filter(|_| phase[p] == ICE) else {
                        return l;
                    };
                    for d in FACES {
                        if let Some(q) = lat.at(c + d).filter(|&q| phase[q as usize] == ICE) {
                            let (ka, kb) = (k(p), k(q as usize));
                            let kh = if ka + kb > 0.0 {
                                2.0 * ka * kb / (ka + kb)
                            } else {
                                0.0
                            };
                            let g = kh * dx * area[p].min(area[q as usize]);
                            if g > 0.0 {
                                l.to[l.n as usize] = q;
                                l.g[l.n as usize] = g;
                                l.n += 1;
                            }
                        }
                    }
                    l
                })
                .collect();
            // Stability from particles that still hold a tenth of their ice; thinner ones are
            // kept bounded by the flux clip.
            let min_ratio = (0..n)
                .filter(|&p| links[p].n > 0 && area[p] > 0.1f64.powf(2.0 / 3.0))
                .map(|p| cap[p] / links[p].g[..links[p].n as usize].iter().sum::<f64>())
                .fold(f64::INFINITY, f64::min);
            (links, cap, min_ratio)
        };
        if !min_ratio.is_finite() {
            return Ok(());
        }
        let dt = ctx.thermal_dt();
        let steps = self.substeps(dt, min_ratio);
        let h = dt / steps as f64;
        let (object_col, mass_col) = (ctx.read(&OBJECT)?, ctx.read(&MASS)?);
        let (object, mass): (&[u32], &[f32]) = (&object_col, &mass_col);
        let mut temp = ctx.write(&TEMPERATURE)?;
        let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
        let mut latent = ctx.write(&LATENT_HEAT)?;
        // f64 working state over the internal substeps, stored back once.
        let mut tf: Vec<f64> = (0..n)
            .map(|p| compensated::value(temp[p], temp_lo[p]))
            .collect();
        let mut ef: Vec<f64> = latent.iter().map(|&e| e as f64).collect();
        let mut q = vec![0.0f64; n];
        // Per link, constant over the substeps: the conductance times the substep, J/K, and
        // the clip's capacity min(C_a / n_a, C_b / n_b), J/K (so a substep reads only the
        // particle's own links and its partners' temperatures).
        let per_link: Vec<[(f64, f64); 6]> = (0..n)
            .into_par_iter()
            .map(|a| {
                let l = &links[a];
                let mut out = [(0.0, 0.0); 6];
                for (i, o) in out.iter_mut().enumerate().take(l.n as usize) {
                    let b = l.to[i] as usize;
                    let nb = links[b].n as f64;
                    *o = (l.g[i] * h, (cap[a] / l.n as f64).min(cap[b] / nb));
                }
                out
            })
            .collect();
        for _ in 0..steps {
            let t: &[f64] = &tf;
            q.par_iter_mut().enumerate().for_each(|(a, qa)| {
                let (l, c) = (&links[a], &per_link[a]);
                let mut sum = 0.0;
                for i in 0..l.n as usize {
                    let dtemp = t[l.to[i] as usize] - t[a];
                    let flux = c[i].0 * dtemp;
                    let clip = dtemp.abs() * c[i].1;
                    sum += flux.clamp(-clip, clip);
                }
                *qa = sum;
            });
            tf.par_iter_mut()
                .zip(ef.par_iter_mut())
                .enumerate()
                .for_each(|(a, (ta, ea))| {
                    if q[a] != 0.0 {
                        let mat = &objects[object[a] as usize].material;
                        deposit_f64(
                            q[a],
                            mass[a] as f64,
                            mat.specific_heat as f64,
                            mat.melting_point as f64,
                            ta,
                            ea,
                        );
                    }
                });
        }
        for p in 0..n {
            if links[p].n > 0 {
                compensated::set(&mut temp[p], &mut temp_lo[p], tf[p]);
                latent[p] = ef[p] as f32;
            }
        }
        drop((temp, temp_lo, latent, object_col, mass_col));
        ctx.record_sum("conduction_substeps", steps as f64);
        Ok(())
    }
}
