//! [`Conduction`]'s melt-layer path: the heat equation on the lattice with the melting ice's
//! latent heat as a layer that conducts at the water's conductivity.

use super::{Conduction, Links};
use crate::heat::latent::MeltCell;
use crate::support::compensated;
use crate::support::constants::{C_WATER, K_WATER, RHO_WATER};
use crate::support::fields::*;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{StageCtx, StageError};
use rayon::prelude::*;

impl Conduction {
    /// Internal substeps for a step of `dt` when the tightest particle allows
    /// `safety * min_ratio` each.
    pub(super) fn substeps(&self, dt: f64, min_ratio: f64) -> u64 {
        let limit = self.safety as f64 * min_ratio;
        ((dt / limit).ceil() as u64).clamp(1, self.max_substeps as u64)
    }

    /// A retained melt cell (an ice-phase particle with no ice mass left) needs the melt-layer
    /// model: ice conduction would give it no heat capacity.
    pub(super) fn refuse_retained_melt(&self, ctx: &StageCtx<'_>) -> Result<(), StageError> {
        let (Ok(mass), Ok(phase)) = (ctx.read(&MASS), ctx.read(&PHASE)) else {
            return Ok(());
        };
        match (0..mass.len()).find(|&p| phase[p] == ICE && mass[p] == 0.0) {
            Some(p) => Err(StageError::input(format!(
                "particle {p} is melt kept in its voxel (PhaseTransition.retain_melt: true); \
                 set Conduction.melt_layer: true so that it conducts as water"
            ))),
            None => Ok(()),
        }
    }

    /// The melt-layer model on the CPU (see [`Conduction::melt_layer`]).
    pub(super) fn run_melt_layer(&self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let objects = &ctx.world().objects;
        let lat = ctx.lattice()?.ok_or_else(|| {
            StageError::Other("Conduction needs the ice lattice (Voxelize)".into())
        })?;
        let dx = lat.spacing as f64;
        let n = ctx.len();
        let harmonic = |a: f64, b: f64| {
            if a + b > 0.0 {
                2.0 * a * b / (a + b)
            } else {
                0.0
            }
        };
        let (cells, links, k_ice) = {
            let (mass, object, phase) = (ctx.read(&MASS)?, ctx.read(&OBJECT)?, ctx.read(&PHASE)?);
            let (zh, zl) = (ctx.read(&VIRTUAL_WATER)?, ctx.read(&VIRTUAL_WATER_LO)?);
            let cells: Vec<Option<MeltCell>> = (0..n)
                .map(|p| {
                    (phase[p] == ICE).then(|| {
                        let m = &objects[object[p] as usize].material;
                        MeltCell {
                            ice: mass[p] as f64,
                            water: RHO_WATER * compensated::value(zh[p], zl[p]),
                            c: m.specific_heat as f64,
                            tm: m.melting_point as f64,
                            latent: m.latent_heat as f64,
                        }
                    })
                })
                .collect();
            let k_ice: Vec<f64> = (0..n)
                .map(|p| objects[object[p] as usize].material.conductivity as f64)
                .collect();
            let mut links = vec![Links::default(); n];
            for (p, l) in links.iter_mut().enumerate() {
                let Some(c) = ctx.cell_of(p)?.filter(|_| cells[p].is_some()) else {
                    continue;
                };
                for d in FACES {
                    if let Some(q) = lat.at(c + d).filter(|&q| cells[q as usize].is_some()) {
                        l.to[l.n as usize] = q;
                        l.n += 1;
                    }
                }
            }
            (cells, links, k_ice)
        };
        // Heat capacities bounding each update (a melting cell's capacity only grows as its
        // ice turns to water, whose specific heat is the larger), and the stability limit with
        // the larger conductivity of each cell.
        let cap: Vec<f64> = cells
            .iter()
            .map(|c| c.map_or(0.0, |c| c.ice * c.c + c.water * C_WATER))
            .collect();
        let k_max: Vec<f64> = k_ice.iter().map(|&k| k.max(K_WATER)).collect();
        let min_ratio = (0..n)
            .filter(|&p| links[p].n > 0 && cap[p] > 0.0)
            .map(|p| {
                let l = &links[p];
                let g: f64 = l.to[..l.n as usize]
                    .iter()
                    .map(|&q| dx * harmonic(k_max[p], k_max[q as usize]))
                    .sum();
                cap[p] / g
            })
            .fold(f64::INFINITY, f64::min);
        if !min_ratio.is_finite() {
            return Ok(());
        }
        let dt = ctx.thermal_dt();
        let steps = self.substeps(dt, min_ratio);
        let h = dt / steps as f64;
        let mut temp = ctx.write(&TEMPERATURE)?;
        let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
        let mut latent = ctx.write(&LATENT_HEAT)?;
        // The step's heat is summed apart from the starting enthalpy, which can be large for
        // a reservoir far below its melting point: conserved to rounding of the sums.
        let start: Vec<f64> = (0..n)
            .map(|p| {
                cells[p].map_or(0.0, |c| {
                    c.enthalpy(compensated::value(temp[p], temp_lo[p]), latent[p] as f64)
                })
            })
            .collect();
        let mut gained = vec![0.0f64; n];
        let mut t = vec![0.0f64; n];
        let mut k = vec![0.0f64; n];
        let mut q = vec![0.0f64; n];
        for _ in 0..steps {
            t.par_iter_mut()
                .zip(k.par_iter_mut())
                .enumerate()
                .for_each(|(p, (tp, kp))| {
                    if let Some(c) = cells[p] {
                        let hp = start[p] + gained[p];
                        *tp = c.state(hp).0;
                        // Conducts as water once it holds no ice (or all of it has melted).
                        *kp = if c.ice == 0.0 || hp > c.to_melt() {
                            K_WATER
                        } else {
                            k_ice[p]
                        };
                    }
                });
            let (t, k): (&[f64], &[f64]) = (&t, &k);
            q.par_iter_mut().enumerate().for_each(|(a, qa)| {
                let l = &links[a];
                let mut sum = 0.0;
                for &b in &l.to[..l.n as usize] {
                    let b = b as usize;
                    let dtemp = t[b] - t[a];
                    let flux = dx * harmonic(k[a], k[b]) * h * dtemp;
                    let clip = dtemp.abs() * (cap[a] / l.n as f64).min(cap[b] / links[b].n as f64);
                    sum += flux.clamp(-clip, clip);
                }
                *qa = sum;
            });
            gained
                .par_iter_mut()
                .zip(q.par_iter())
                .for_each(|(e, &dq)| *e += dq);
        }
        for p in 0..n {
            if let (Some(c), true) = (cells[p], links[p].n > 0) {
                let (tp, e) = c.state(start[p] + gained[p]);
                compensated::set(&mut temp[p], &mut temp_lo[p], tp);
                latent[p] = e as f32;
            }
        }
        drop((temp, temp_lo, latent));
        ctx.record_sum("conduction_substeps", steps as f64);
        Ok(())
    }
}
