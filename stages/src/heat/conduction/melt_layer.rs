//! [`Conduction`]'s melt-layer path: the heat equation on the lattice with the melting ice's
//! latent heat as a layer that conducts at the water's conductivity.

use super::implicit::{self, Bound, Bounds, Outcome, Region};
use super::{Conduction, Links, Preconditioner, Scheme};
use crate::heat::latent::MeltCell;
use crate::heat::latent::ENERGY_ABSORBED;
use crate::heat::surroundings;
use crate::support::compensated;
use crate::support::constants::{C_WATER, K_WATER, RHO_WATER};
use crate::support::fields::*;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{StageCtx, StageError};
use rayon::prelude::*;

/// The least melted fraction the sub-cell front is placed at (a front at the face itself
/// would conduct without bound).
const FRONT_MIN: f64 = 0.05;

impl Conduction {
    /// Internal substeps for a step of `dt` when the tightest particle allows
    /// `safety * min_ratio` each.
    pub(super) fn substeps(&self, dt: f64, min_ratio: f64) -> u64 {
        let limit = self.safety as f64 * min_ratio;
        ((dt / limit).ceil() as u64).clamp(1, self.max_substeps as u64)
    }

    /// One backward-Euler solve with this stage's settings (`implicit::backward_euler`); a
    /// solve that does not converge is an error naming the stage's knobs.
    pub(super) fn solve<G, X>(
        &mut self,
        ctx: &StageCtx<'_>,
        problem: implicit::Problem<'_, G, X>,
    ) -> Result<Outcome, StageError>
    where
        G: Fn(usize, usize, Region, Region, &[f64]) -> f64 + Sync,
        X: Fn(usize) -> [i32; 3] + Sync,
    {
        let settings = implicit::Settings {
            tolerance: self.tolerance,
            max_iterations: self.max_iterations,
            max_passes: 8,
            multigrid: self.preconditioner == Preconditioner::Multigrid,
        };
        let hierarchy = &mut self.hierarchy.0;
        // On a worker of the thread pool throughout: the solve's many small parallel loops
        // then split and join among the workers instead of each being handed to the pool
        // from outside it (a wake-up per loop, which dominates a small lattice's solve).
        rayon::scope(|_| {
            implicit::backward_euler(&problem, &settings, hierarchy)
        }).map_err(|e| {
            StageError::Other(format!(
                "Conduction: the implicit solve of frame {} substep {} stopped at {} iterations with \
                 a temperature error of {:.2e} K left (tolerance {:.2e} K); raise \
                 Conduction.max_iterations or Conduction.tolerance, or take shorter steps \
                 (more substeps)",
                ctx.time().frame,
                ctx.time().substep,
                e.iterations,
                e.residual,
                self.tolerance
            ))
        })
    }

    /// This step's exchanges with the surroundings (`heat::surroundings`) summed per
    /// conducting cell, and taken back out of the cells' enthalpies (the solve books them
    /// anew, coupled to the conduction).
    pub(super) fn take_back_surroundings(
        &self,
        ctx: &StageCtx<'_>,
        cells: &mut [Option<implicit::Cell>],
        links: &[Links],
    ) -> Result<Bounds, StageError> {
        let n = cells.len();
        let mut bounds = Bounds {
            slot: vec![u32::MAX; n],
            list: vec![],
        };
        for x in surroundings::this_step(ctx)? {
            let p = x.particle as usize;
            if p >= n || cells[p].is_none() || links[p].n == 0 {
                continue; // not conducting: the producer's deposit stands
            }
            if bounds.slot[p] == u32::MAX {
                bounds.slot[p] = bounds.list.len() as u32;
                bounds.list.push((Bound::default(), 0.0));
            }
            let (b, taken) = &mut bounds.list[bounds.slot[p] as usize];
            // Conductance-weighted temperatures (sums of g T until the loop below).
            b.g_below += x.g_below;
            b.t_below += x.g_below * x.temperature;
            b.g_at += x.g_at;
            b.t_at += x.g_at * x.temperature;
            *taken += x.heat;
        }
        for (p, &slot) in bounds.slot.iter().enumerate() {
            if slot == u32::MAX {
                continue;
            }
            let (b, taken) = &mut bounds.list[slot as usize];
            b.t_below = if b.g_below > 0.0 {
                b.t_below / b.g_below
            } else {
                0.0
            };
            b.t_at = if b.g_at > 0.0 { b.t_at / b.g_at } else { 0.0 };
            if let Some(c) = cells[p].as_mut() {
                c.h -= *taken;
            }
        }
        Ok(bounds)
    }

    /// Books the difference between the coupled exchanges and the ones taken back.
    pub(super) fn book_surroundings(ctx: &mut StageCtx<'_>, out: &Outcome, bounds: &Bounds) {
        let before: f64 = bounds.list.iter().map(|(_, q)| q).sum();
        if out.boundary_heat != 0.0 || before != 0.0 {
            ctx.ledger_add(ENERGY_ABSORBED, out.boundary_heat - before);
        }
    }

    /// Books an implicit step's counts in the report.
    pub(super) fn record(&self, ctx: &mut StageCtx<'_>, out: &Outcome) {
        ctx.record_sum("conduction_substeps", 1.0);
        ctx.record_sum("conduction_iterations", out.iterations as f64);
        ctx.record_sum("conduction_passes", out.passes as f64);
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
    pub(super) fn run_melt_layer(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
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
        if self.scheme == Scheme::Implicit {
            return self.melt_layer_implicit(ctx, &cells, &links, &k_ice, dx);
        }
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

    /// The melt-layer model's backward-Euler step: each cell's enthalpy with its three
    /// regions, conducting as water once it holds no ice or has melted through.
    fn melt_layer_implicit(
        &mut self,
        ctx: &mut StageCtx<'_>,
        melt: &[Option<MeltCell>],
        links: &[Links],
        k_ice: &[f64],
        dx: f64,
    ) -> Result<(), StageError> {
        let n = ctx.len();
        let dt = ctx.thermal_dt();
        let start: Vec<Option<(f64, f64)>> = {
            let (temp, temp_lo, latent) = (
                ctx.read(&TEMPERATURE)?,
                ctx.read(&TEMPERATURE_LO)?,
                ctx.read(&LATENT_HEAT)?,
            );
            (0..n)
                .map(|p| {
                    melt[p].map(|c| {
                        let t = compensated::value(temp[p], temp_lo[p]);
                        (t, c.enthalpy(t, latent[p] as f64))
                    })
                })
                .collect()
        };
        let mut cells: Vec<Option<implicit::Cell>> = (0..n)
            .map(|p| {
                let (c, (t, h)) = (melt[p]?, start[p]?);
                let c_below = if c.ice > 0.0 {
                    c.ice * c.c
                } else {
                    c.water * C_WATER
                };
                let c_above = (c.ice + c.water) * C_WATER;
                (links[p].n > 0 && c_below > 0.0 && c_above > 0.0).then_some(implicit::Cell {
                    tm: c.tm,
                    h,
                    t,
                    c_below,
                    c_above,
                    melt: c.to_melt(),
                })
            })
            .collect();
        let k = |p: usize, r: Region| {
            if r == Region::Above || melt[p].is_some_and(|c| c.ice == 0.0) {
                K_WATER
            } else {
                k_ice[p]
            }
        };
        let harmonic = |a: f64, b: f64| {
            if a + b > 0.0 {
                2.0 * a * b / (a + b)
            } else {
                0.0
            }
        };
        let bounds = self.take_back_surroundings(ctx, &mut cells, links)?;
        // The melting front inside a cell (the sub-cell front): a cell on its plateau with
        // some ice left, next to a cell warmer than its melting point, has melted from that
        // side by the fraction f of its latent heat taken (at the step's start), so the heat
        // between the two crosses the warm cell's half cell and f dx of water to reach the
        // front at the melting point: `G = dx^2 / (dx / (2 k_o) + f dx / k_w)`. The plain
        // enthalpy method puts the front at the cell's centre whatever f is: a first-order
        // error in the front's position (Voller & Cross 1981).
        let front = |m: usize, o: usize, rm: Region, last: &[f64]| -> Option<f64> {
            let (cm, co, mc) = (cells[m]?, cells[o]?, melt[m]?);
            // Melted so far: the melt PhaseTransition has moved to the voxel's water, and the
            // latent heat it has not yet.
            let total = mc.ice + mc.water;
            let h = cm.h + 0.5 * last[m];
            let f = (mc.water + h.max(0.0) / mc.latent) / total;
            (rm == Region::Melting && mc.ice > 0.0 && total > 0.0 && co.t > cm.tm)
                .then(|| f.clamp(FRONT_MIN, 1.0))
        };
        let lattice_cells = ctx.cells()?;
        let problem = implicit::Problem {
            links,
            cells: &cells,
            bounds: &bounds,
            dt,
            g: |a: usize, i: usize, ra: Region, rb: Region, last: &[f64]| {
                let b = links[a].to[i] as usize;
                match (front(a, b, ra, last), front(b, a, rb, last)) {
                    (Some(f), _) => dx / (0.5 / k(b, rb) + f / K_WATER),
                    (_, Some(f)) => dx / (0.5 / k(a, ra) + f / K_WATER),
                    _ => dx * harmonic(k(a, ra), k(b, rb)),
                }
            },
            coords: |p: usize| lattice_cells[p].map_or([0; 3], |c| c.to_array()),
            heat_dependent: true,
        };
        let out = self.solve(ctx, problem)?;
        let mut temp = ctx.write(&TEMPERATURE)?;
        let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
        let mut latent = ctx.write(&LATENT_HEAT)?;
        for p in 0..n {
            if let (Some(c), Some(m)) = (cells[p], melt[p]) {
                let (tp, e) = m.state(c.h + out.heat[p]);
                compensated::set(&mut temp[p], &mut temp_lo[p], tp);
                latent[p] = e as f32;
            }
        }
        drop((temp, temp_lo, latent));
        Self::book_surroundings(ctx, &out, &bounds);
        self.record(ctx, &out);
        Ok(())
    }
}
