//! [`Conduction`]'s melt-layer path: the heat equation on the lattice with the melting ice's
//! latent heat as a layer that conducts at the water's conductivity.

use super::implicit::{self, Bound, Bounds, Outcome, Region};
use super::{Conduction, Links, Preconditioner, Scheme};
use crate::heat::latent::MeltCell;
use crate::heat::latent::ENERGY_ABSORBED;
use crate::heat::neumann;
use crate::heat::surroundings;
use crate::support::compensated;
use crate::support::constants::{C_WATER, K_WATER, RHO_WATER};
use crate::support::fields::*;
use icemelt_framework::lattice::FACES;
use icemelt_framework::{StageCtx, StageError};
use rayon::prelude::*;

/// The least melted fraction the sub-cell front is placed at: the front's conductance is
/// bounded by the warm neighbour's half cell, but a reservoir's (a plate of large
/// conductivity) is nearly unbounded at the face itself. (At 0.05 the front lost the heat of
/// the first twentieth of each crossing: a lag of the first order in the cell.)
const FRONT_MIN: f64 = 1e-6;

/// The water layer of a melting cell (the melt layer's front cell): its ice melts from the
/// faces of its warm neighbours, and the water between a face and the front holds sensible
/// heat. A layer of fraction `f` next to a warm neighbour `o`, `T_o - T_m = d` above the
/// melting point, holds `S_o(f) = C f d phi(f) / 2` (`C` the cell's capacity as water; with
/// several warm neighbours, their sum with each `d` weighted by its share of the sum of the
/// `d`s), and the face between the two passes `flux(f)` times the heat of a straight line from
/// `o` to the front, whose depth in water is `(beta_o + f) dx`, `beta_o = k_w / (2 k_o)`.
/// [`Shape`] gives `phi` and `flux`. At `f = 1`, `S` is the cell's sensible heat when melted
/// through: it melts into the state the profile gives it, without the transient of a cell
/// that starts at the melting point at each crossing of the front (a sawtooth in the front's
/// error of about `c_w |grad T| dx^2 / (2 L)`).
#[derive(Clone, Copy, Debug, Default)]
struct Layer {
    /// `C / 2`, J/K.
    half: f64,
    /// Warm neighbours.
    n: usize,
    /// Per warm neighbour: its weighted `d` (K), `beta_o` and the profile's shape.
    warm: [(f64, f64, Shape); 6],
}

/// The water's temperature profile in a melting cell's layer, from a warm neighbour to the
/// front; `r = f / (beta + f)`, the layer's share of the depth from `o`'s centre.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
enum Shape {
    /// A straight line: `phi = r`, `flux = 1`.
    #[default]
    Line,
    /// Next to a warm solid (a neighbour that does not melt at its temperature: a plate, a
    /// stone) the layer is all the water between the solid and the ice, and its profile is
    /// Neumann's ([`neumann::profile`]) for `St = c_w d / L`: `phi = 2 heat r`, `flux =
    /// flux`, and `beta` is `flux k_w / (2 k_o)`. A straight line there lets in St / 6 too
    /// little heat while the front crosses the first cell: a lag of St / 12 of a cell.
    Neumann { flux: f64, heat: f64 },
    /// Next to water: the profile curves as the front requires. At the front the water
    /// stays at `T_m`, so `dT/dt + v dT/dx = 0` there, and with the Stefan condition `rho L v
    /// = -k dT/dx`, `d2T/dx2 = (c_w / L) (dT/dx)^2`: the profile `theta = a x + (c_w / (2 L))
    /// a^2 x^2` from the front, through `d` at `o`'s centre. With `sigma = 2 c_w d / L` and
    /// `A = 2 (sqrt(1 + sigma) - 1) / sigma` (the front's gradient over the straight
    /// line's): `phi = A r + sigma A^2 r^2 / 6`, `flux = A (1 + sigma A r / 2)`. The straight
    /// line is right at `f = 1/2` only: it lets in `sigma (1/2 - f) / 2` too much heat early
    /// in a crossing and too little late, and holds too much heat at the end (a lead, then a
    /// lag, of the first order in the cell).
    Curved { sigma: f64 },
}

impl Shape {
    /// The curved profile of a water neighbour `d` kelvin above `T_m` (latent heat `latent`,
    /// J/kg).
    fn curved(d: f64, latent: f64) -> Shape {
        Shape::Curved {
            sigma: 2.0 * C_WATER * d.max(0.0) / latent,
        }
    }

    /// `A` of [`Shape::Curved`].
    fn gradient(sigma: f64) -> f64 {
        if sigma < 1e-9 {
            1.0 - 0.25 * sigma
        } else {
            2.0 * ((1.0 + sigma).sqrt() - 1.0) / sigma
        }
    }

    /// `(phi, d phi / d f)` at layer fraction `f` for `beta` `b`.
    fn phi(&self, f: f64, b: f64) -> (f64, f64) {
        let r = f / (b + f);
        let dr = b / ((b + f) * (b + f));
        match *self {
            Shape::Line => (r, dr),
            Shape::Neumann { heat, .. } => (2.0 * heat * r, 2.0 * heat * dr),
            Shape::Curved { sigma } => {
                let a = Self::gradient(sigma);
                (
                    a * r + sigma * a * a * r * r / 6.0,
                    (a + sigma * a * a * r / 3.0) * dr,
                )
            }
        }
    }

    /// The face's heat over the straight line's at layer fraction `f` for `beta` `b`.
    fn flux(&self, f: f64, b: f64) -> f64 {
        let r = f / (b + f);
        match *self {
            Shape::Line => 1.0,
            Shape::Neumann { flux, .. } => flux,
            Shape::Curved { sigma } => {
                let a = Self::gradient(sigma);
                a * (1.0 + 0.5 * sigma * a * r)
            }
        }
    }
}

impl Layer {
    /// The layer's sensible heat at fraction `f`, J.
    fn heat(&self, f: f64) -> f64 {
        let sum: f64 = self.warm[..self.n]
            .iter()
            .map(|&(d, b, shape)| d * f * shape.phi(f, b).0)
            .sum();
        self.half * sum
    }

    /// `d heat / d f`, J.
    fn slope(&self, f: f64) -> f64 {
        let sum: f64 = self.warm[..self.n]
            .iter()
            .map(|&(d, b, shape)| {
                let (phi, dphi) = shape.phi(f, b);
                d * (phi + f * dphi)
            })
            .sum();
        self.half * sum
    }

    /// The latent part `e` (J, `0 <= e <= to_melt`) of cell `c`'s enthalpy `h >= 0`:
    /// `e + heat(f(e)) = h`, `f(e) = (water + e / L) / (ice + water)`, by Newton's method
    /// from above (the left side is convex and increasing in `e`); the rest of `h` is the
    /// layer's sensible heat.
    fn latent(&self, c: &MeltCell, h: f64) -> f64 {
        let (total, melt) = (c.ice + c.water, c.to_melt());
        let mut e = h.min(melt);
        if self.n == 0 || h <= 0.0 || total <= 0.0 {
            return e;
        }
        let f = |e: f64| (c.water + e / c.latent) / total;
        if e == melt && melt + self.heat(1.0) <= h {
            return melt; // melted through: the rest is the water's
        }
        for _ in 0..64 {
            let r = e + self.heat(f(e)) - h;
            let step = r / (1.0 + self.slope(f(e)) / (c.latent * total));
            let next = (e - step).max(0.0);
            if (e - next).abs() <= 1e-14 * melt.max(h) {
                return next;
            }
            e = next;
        }
        e
    }
}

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
        // Each cell's temperature, enthalpy and latent heat at the step's start.
        let start: Vec<Option<(f64, f64, f64)>> = {
            let (temp, temp_lo, latent) = (
                ctx.read(&TEMPERATURE)?,
                ctx.read(&TEMPERATURE_LO)?,
                ctx.read(&LATENT_HEAT)?,
            );
            (0..n)
                .map(|p| {
                    melt[p].map(|c| {
                        let (t, e) = (compensated::value(temp[p], temp_lo[p]), latent[p] as f64);
                        (t, c.enthalpy(t, e), e)
                    })
                })
                .collect()
        };
        // Ice left beyond the f32 rounding of what melted (PhaseTransition can leave a remnant
        // of a cell that has melted through, which then conducts and warms as water).
        let has_ice = |c: &MeltCell| c.ice > 1e-5 * (c.ice + c.water);
        // On its plateau: ice left, at or above its melting point (a front cell's temperature
        // is its mean, the water layer's sensible heat over its capacity), latent heat to take.
        let plateau: Vec<bool> = (0..n)
            .map(|p| match (melt[p], start[p]) {
                (Some(c), Some((t, _, e))) => has_ice(&c) && t >= c.tm && e < c.to_melt(),
                _ => false,
            })
            .collect();
        let k = |p: usize, r: Region| {
            if r == Region::Above || melt[p].is_some_and(|c| c.ice == 0.0) {
                K_WATER
            } else {
                k_ice[p]
            }
        };
        let mut cells: Vec<Option<implicit::Cell>> = (0..n)
            .map(|p| {
                let (c, (t, h, _)) = (melt[p]?, start[p]?);
                let c_below = if c.ice > 0.0 {
                    c.ice * c.c
                } else {
                    c.water * C_WATER
                };
                let c_above = (c.ice + c.water) * C_WATER;
                (links[p].n > 0 && c_below > 0.0 && c_above > 0.0).then_some(implicit::Cell {
                    tm: c.tm,
                    h,
                    // The warm start: a cell on its plateau is held at its melting point.
                    t: if plateau[p] { c.tm } else { t },
                    c_below,
                    c_above,
                    melt: c.to_melt(),
                    layer: 0.0,
                })
            })
            .collect();
        // A neighbour that melts cell m from its side: warmer than m's melting point and not
        // on a plateau itself.
        let warm = |o: usize, m: usize| {
            !plateau[o] && matches!((start[o], melt[m]), (Some((t, _, _)), Some(cm)) if t > cm.tm)
        };
        // A solid neighbour: one with ice (or another material that melts) below its melting
        // point at the step's start. A warm neighbour conducts as its material when solid, as
        // water otherwise.
        let solid = |o: usize| matches!((melt[o], start[o]), (Some(c), Some((t, _, _))) if c.ice > 0.0 && t <= c.tm);
        let k_warm = |o: usize| if solid(o) { k_ice[o] } else { K_WATER };
        let lattice_cells = ctx.cells()?;
        // The shape of the layer's profile next to warm neighbour o of melting cell m, at the
        // temperatures `temps`.
        let shape = |m: usize, o: usize, temps: &dyn Fn(usize) -> Option<f64>| {
            let (Some(mc), Some(to)) = (melt[m], temps(o)) else {
                return Shape::Line;
            };
            let d = (to - mc.tm).max(0.0);
            if solid(o) {
                let (flux, heat) = neumann::profile(C_WATER * d / mc.latent);
                return Shape::Neumann { flux, heat };
            }
            Shape::curved(d, mc.latent)
        };
        // The water layer of each cell with ice and warm neighbours at the given temperatures
        // (`Layer`); its heat when melted through ends the cell's plateau.
        let layer_of = |m: usize, temps: &dyn Fn(usize) -> Option<f64>| -> Layer {
            let mut l = Layer::default();
            let Some(mc) = melt[m].filter(has_ice) else {
                return l;
            };
            let ls = &links[m];
            for &o in &ls.to[..ls.n as usize] {
                let o = o as usize;
                if let (true, Some(to)) = (warm(o, m), temps(o)) {
                    let shape = shape(m, o, temps);
                    let beta = match shape {
                        Shape::Neumann { flux, .. } => flux * 0.5 * K_WATER / k_warm(o),
                        _ => 0.5 * K_WATER / k_warm(o),
                    };
                    l.warm[l.n] = ((to - mc.tm).max(0.0), beta, shape);
                    l.n += 1;
                }
            }
            // Several warm neighbours: their layers weighted by their temperature differences
            // (a lateral neighbour that has just melted through, at the melting point, counts
            // for nothing).
            let sum: f64 = l.warm[..l.n].iter().map(|w| w.0).sum();
            if sum > 0.0 {
                for w in &mut l.warm[..l.n] {
                    w.0 *= w.0 / sum;
                }
                l.half = 0.5 * (mc.ice + mc.water) * C_WATER;
            } else {
                l.n = 0;
            }
            l
        };
        let layers: Vec<Layer> = (0..n)
            .map(|m| layer_of(m, &|o| start[o].map(|s| s.0)))
            .collect();
        for (c, l) in cells.iter_mut().zip(&layers) {
            if let Some(c) = c.as_mut() {
                c.layer = l.heat(1.0);
            }
        }
        let bounds = self.take_back_surroundings(ctx, &mut cells, links)?;
        let harmonic = |a: f64, b: f64| {
            if a + b > 0.0 {
                2.0 * a * b / (a + b)
            } else {
                0.0
            }
        };
        // The melting front inside a cell (the sub-cell front): a cell on its plateau with
        // some ice left, next to a warm cell, has melted from that side by the fraction f of
        // its ice (its water and the latent heat taken halfway through the step), so the heat
        // between the two crosses the warm cell's half cell and f dx of water to reach the
        // front at the melting point: `G = dx^2 / (dx / (2 k_o) + f dx / k_w)`. The plain
        // enthalpy method puts the front at the cell's centre whatever f is: a first-order
        // error in the front's position (Voller & Cross 1981).
        let front = |m: usize, o: usize, rm: Region, last: &[f64]| -> Option<f64> {
            let (cm, mc) = (cells[m]?, melt[m]?);
            let total = mc.ice + mc.water;
            if rm != Region::Melting || mc.ice <= 0.0 || total <= 0.0 || !warm(o, m) {
                return None;
            }
            let e_start = start[m]?.2;
            // Past its plateau the cell melts through within the step: the fraction goes on
            // past 1 (and is held there), as the heat would take it.
            let h = cm.h + last[m];
            let e_end = if h > cm.melt + cm.layer {
                h - cm.layer
            } else {
                layers[m].latent(&mc, h)
            };
            let e = 0.5 * (e_start + e_end);
            Some(((mc.water + e.max(0.0) / mc.latent) / total).clamp(FRONT_MIN, 1.0))
        };
        // The initial melt layer on a warm solid: water cell w on solid face o's side, with
        // only water between it and a melting cell along the axis, the front `s` from the
        // face. Its profile is Neumann's (the inner solution of a melt that started at the
        // face), whose mean over w is not its value at w's centre: the half cell from the
        // face to w's centre passes `R(z)` times what the straight line does, `R(z) = z^2 /
        // (sqrt(pi) z erf(z) + e^(-z^2) - 1)`, `z = lambda dx / s` (1 + z^2 / 6 + ...: 1% at
        // s = dx, 0.03% at 5.5 dx). Without it the face lets in too little heat while the melt
        // is a few cells deep, a lag of about 1% of a cell that stays: first order in the cell.
        let water = |p: usize| melt[p].is_some() && !solid(p) && !plateau[p];
        let initial = |w: usize, o: usize| -> Option<f64> {
            if !solid(o) || !water(w) {
                return None;
            }
            let dir = lattice_cells[w]? - lattice_cells[o]?;
            let (mut here, mut cells_deep) = (w, 1.0);
            for _ in 0..16 {
                let want = lattice_cells[here]? + dir;
                let l = &links[here];
                let next = l.to[..l.n as usize]
                    .iter()
                    .map(|&q| q as usize)
                    .find(|&q| lattice_cells[q] == Some(want))?;
                if water(next) {
                    (here, cells_deep) = (next, cells_deep + 1.0);
                    continue;
                }
                let (mc, (t_o, _, _), (_, _, e)) = (melt[next]?, start[o]?, start[next]?);
                if !plateau[next] || t_o <= mc.tm {
                    return None;
                }
                let total = mc.ice + mc.water;
                let f = ((mc.water + e.max(0.0) / mc.latent) / total).clamp(0.0, 1.0);
                let lambda = neumann::lambda(C_WATER * (t_o - mc.tm) / mc.latent);
                let z = lambda / (cells_deep + f);
                return Some(neumann::half_cell(z));
            }
            None
        };
        // Per link slot of each cell, fixed over the step (the solve's passes read them):
        // the layer's shape towards a warm neighbour (at the step's start temperatures) and
        // the initial melt layer's half cell.
        let at_start = |q: usize| start[q].map(|s| s.0);
        let per_link: Vec<[(Option<Shape>, Option<f64>); 6]> = (0..n)
            .into_par_iter()
            .map(|m| {
                let mut row = [(None, None); 6];
                let l = &links[m];
                for (i, &o) in l.to[..l.n as usize].iter().enumerate() {
                    let o = o as usize;
                    let layered = melt[m].is_some_and(|c| c.ice > 0.0) && warm(o, m);
                    row[i] = (layered.then(|| shape(m, o, &at_start)), initial(m, o));
                }
                row
            })
            .collect();
        let slot = |m: usize, o: usize| {
            let l = &links[m];
            l.to[..l.n as usize].iter().position(|&q| q as usize == o)
        };
        let problem = implicit::Problem {
            links,
            cells: &cells,
            bounds: &bounds,
            dt,
            g: |a: usize, i: usize, ra: Region, rb: Region, last: &[f64]| {
                let b = links[a].to[i] as usize;
                let (ia, ib) = (Some(i), slot(b, a));
                // The face passes what the layer's profile lets through (at the warm
                // neighbour's temperature at the step's start).
                let through = |m: usize, o: usize, f: f64| {
                    let ko = k(o, if m == a { rb } else { ra });
                    let sh = (if m == a { ia } else { ib })
                        .and_then(|j| per_link[m][j].0)
                        .unwrap_or_else(|| shape(m, o, &at_start));
                    match sh {
                        Shape::Neumann { flux, .. } => dx / (0.5 / ko + f / (K_WATER * flux)),
                        _ => sh.flux(f, 0.5 * K_WATER / ko) * dx / (0.5 / ko + f / K_WATER),
                    }
                };
                match (front(a, b, ra, last), front(b, a, rb, last)) {
                    (Some(f), _) => through(a, b, f),
                    (_, Some(f)) => through(b, a, f),
                    _ => match (per_link[a][i].1, ib.and_then(|j| per_link[b][j].1)) {
                        (Some(r), _) => dx / (0.5 / k(b, rb) + 0.5 / (K_WATER * r)),
                        (_, Some(r)) => dx / (0.5 / k(a, ra) + 0.5 / (K_WATER * r)),
                        _ => dx * harmonic(k(a, ra), k(b, rb)),
                    },
                }
            },
            coords: |p: usize| lattice_cells[p].map_or([0; 3], |c| c.to_array()),
            heat_dependent: true,
        };
        let out = self.solve(ctx, problem)?;
        // The new states: the cells without ice or without warm neighbours by their enthalpy
        // alone; a cell with ice splits its enthalpy into latent heat and its water layer's
        // sensible heat at its neighbours' new temperatures, and keeps the layer's heat as its
        // mean temperature.
        let end: Vec<Option<f64>> = (0..n).map(|p| Some(cells[p]?.h + out.heat[p])).collect();
        let simple: Vec<Option<(f64, f64)>> =
            (0..n).map(|p| Some(melt[p]?.state(end[p]?))).collect();
        let mut temp = ctx.write(&TEMPERATURE)?;
        let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
        let mut latent = ctx.write(&LATENT_HEAT)?;
        for p in 0..n {
            let (Some(c), Some(m), Some(h)) = (cells[p], melt[p], end[p]) else {
                continue;
            };
            let (tp, e) = if has_ice(&m) && h >= 0.0 {
                let l = layer_of(p, &|o| simple[o].map(|s| s.0));
                let e = l.latent(&m, h);
                (c.tm + (h - e) / c.c_above, e)
            } else {
                simple[p].expect("a melt cell")
            };
            compensated::set(&mut temp[p], &mut temp_lo[p], tp);
            latent[p] = e as f32;
        }
        drop((temp, temp_lo, latent));
        Self::book_surroundings(ctx, &out, &bounds);
        self.record(ctx, &out);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell(ice: f64, water: f64) -> MeltCell {
        MeltCell {
            ice,
            water,
            c: 2100.0,
            tm: 273.15,
            latent: 333.5e3,
        }
    }

    /// One warm water neighbour `d` kelvin above the melting point.
    fn one(c: &MeltCell, d: f64) -> Layer {
        let mut l = Layer {
            half: 0.5 * (c.ice + c.water) * C_WATER,
            n: 1,
            ..Layer::default()
        };
        l.warm[0] = (d, 0.5, Shape::Line);
        l
    }

    #[test]
    fn a_melted_through_layer_holds_the_heat_of_the_linear_profile_at_the_cells_centre() {
        let c = cell(1e-3, 0.0);
        let l = one(&c, 6.0);
        // From the neighbour's centre (6 K above) to the far face (at the melting point) over
        // 1.5 cells: the centre is 2 K above.
        let cap = 1e-3 * C_WATER;
        assert!(
            (l.heat(1.0) - cap * 2.0).abs() < 1e-12 * cap,
            "{}",
            l.heat(1.0)
        );
        assert_eq!(l.heat(0.0), 0.0);
        // The slope is the derivative of the heat.
        let (f, h) = (0.4, 1e-6);
        let fd = (l.heat(f + h) - l.heat(f - h)) / (2.0 * h);
        assert!((l.slope(f) - fd).abs() < 1e-6 * fd, "{} {fd}", l.slope(f));
    }

    #[test]
    fn each_shape_s_slope_is_the_derivative_of_its_heat() {
        let neu = neumann::profile(0.3);
        let shapes = [
            Shape::Line,
            Shape::Neumann {
                flux: neu.0,
                heat: neu.1,
            },
            Shape::curved(8.0, 333.5e3),
        ];
        for shape in shapes {
            let c = cell(1e-3, 0.0);
            let mut l = one(&c, 6.0);
            l.warm[0].2 = shape;
            for f in [0.05, 0.4, 0.9] {
                let h = 1e-6;
                let fd = (l.heat(f + h) - l.heat(f - h)) / (2.0 * h);
                assert!((l.slope(f) - fd).abs() < 1e-6 * fd, "{shape:?} at {f}");
            }
        }
    }

    #[test]
    fn the_curved_layer_is_the_parabola_the_stefan_condition_gives() {
        // theta(x) = a x + (c / (2 L)) a^2 x^2 from the front, through d at the warm
        // neighbour's centre, (beta + f) dx away: its heat over [0, f dx] and its slope at
        // the face, against the shape's phi and flux.
        let (latent, d, beta) = (333.5e3, 30.0, 0.5);
        let kappa = C_WATER / (2.0 * latent);
        let shape = Shape::curved(d, latent);
        for f in [0.1, 0.5, 0.9] {
            let depth = beta + f; // in cells
            let a = ((1.0 + 4.0 * kappa * d).sqrt() - 1.0) / (2.0 * kappa * depth);
            let theta = |x: f64| a * x + kappa * a * a * x * x;
            assert!((theta(depth) - d).abs() < 1e-9 * d);
            let n = 10000;
            let heat = (0..n)
                .map(|i| theta((i as f64 + 0.5) / n as f64 * f))
                .sum::<f64>()
                * f
                / n as f64;
            // S = C f d phi / 2 with C = 1 per cell: heat over the cell = f d phi / 2.
            let (phi, _) = shape.phi(f, beta);
            assert!((heat - f * d * phi / 2.0).abs() < 1e-6 * heat, "f {f}");
            let slope = a + 2.0 * kappa * a * a * f;
            assert!(
                (slope * depth / d - shape.flux(f, beta)).abs() < 1e-9,
                "f {f}"
            );
        }
        // A straight line's flux is right at the middle of a crossing only.
        assert!((shape.flux(0.5, beta) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn the_latent_part_and_the_layers_heat_add_up_to_the_enthalpy() {
        let c = cell(6e-4, 4e-4);
        let l = one(&c, 3.0);
        let total = c.ice + c.water;
        // At least the heat of the layer melted so far (less: all of it sensible, e = 0).
        let least = l.heat(c.water / total);
        assert_eq!(l.latent(&c, 0.5 * least), 0.0);
        for h in [1e-3, 10.0, 100.0, 0.5 * c.to_melt()].map(|x| least + x) {
            let e = l.latent(&c, h);
            let f = (c.water + e / c.latent) / total;
            assert!((0.0..=c.to_melt()).contains(&e));
            assert!((e + l.heat(f) - h).abs() < 1e-9 * h, "h {h}: e {e}");
        }
        // Past the plateau and the layer's heat when melted through: all the ice's latent
        // heat, the rest the water's.
        let h = c.to_melt() + l.heat(1.0) + 1.0;
        assert_eq!(l.latent(&c, h), c.to_melt());
        // Without a warm neighbour there is no layer: all latent.
        assert_eq!(Layer::default().latent(&c, 5.0), 5.0);
    }
}
