//! Virtual-water transfer between external ice particles (paper Sec. 5, Fig. 3), with +y up
//! (the paper's j+1 "next level" is j-1 here):
//!
//! - Type I: to a same-level face neighbour b with less water, `lambda_I (Z_a - Z_b) dt`;
//! - Type II: to a diagonal particle one level down, `(i+-1, j-1, k)` or `(i, j-1, k+-1)`, when
//!   the side cell between them (`(i+-1, j, k)` or `(i, j, k+-1)`) is empty, `lambda_II Z_a dt`;
//! - Type III: straight down to `(i, j-1, k)` when all four side cells are empty,
//!   `lambda_III Z_a dt`. Read literally this stops water on a vertical wall (a wall particle
//!   has ice behind it, and nothing diagonally below in front of it), so the default
//!   [`Downhill::AnySideOpen`] lets the film run down a wall to the external particle below;
//!   [`Downhill::AllSidesOpen`] is the paper's literal rule.
//!
//! The paper prints `Z_b += lambda Z_b dt` for Types II/III, which creates water; this is the
//! conserving form `Z_b += lambda Z_a dt` (docs/method.md, Virtual-water transfer). The paper also applies its update
//! lists one entry at a time, so its result depends on the order; here every flux is computed
//! from the Z of the start of the step, a particle's outflows are scaled so that its Z never
//! goes negative, and then all are applied: order-independent, deterministic, parallel in the
//! flux computation. The per-step rate `lambda dt` of Type I is capped at 1/5 (a particle and
//! its four level neighbours), so a pair never swaps which holds more.

use icemelt_framework::glam::IVec3;
use icemelt_framework::{
    Activity, Checks, Key, Lattice, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError,
    StageInfo, StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::support::compensated;
use crate::support::fields::*;

/// When Type III (straight down) applies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Downhill {
    /// The paper's rule: all four side cells empty (thin columns, icicle tips).
    AllSidesOpen,
    /// At least one side cell empty: the particle is on a wall and its film runs down it.
    AnySideOpen,
}

/// Types I, II and III of the paper's virtual-water flow.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VirtualWaterTransfer {
    /// Type I rate (same level, towards less water), 1/s.
    pub lambda_i: f32,
    /// Type II rate (diagonal, one level down), 1/s.
    pub lambda_ii: f32,
    /// Type III rate (straight down), 1/s.
    pub lambda_iii: f32,
    /// When Type III applies.
    pub type_iii: Downhill,
}

impl Default for VirtualWaterTransfer {
    fn default() -> Self {
        VirtualWaterTransfer {
            lambda_i: 2.0,
            lambda_ii: 10.0,
            lambda_iii: 10.0,
            type_iii: Downhill::AnySideOpen,
        }
    }
}

impl StageType for VirtualWaterTransfer {
    const NAME: &'static str = "VirtualWaterTransfer";
    const SUMMARY: &'static str =
        "virtual water flows over external ice: Types I/II/III, conserving, order-independent (Sec. 5)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new(
            "lambda_i",
            "1/s",
            "Type I rate, same level towards less water",
        )
        .range(0.0, 1e6),
        ParamDoc::new("lambda_ii", "1/s", "Type II rate, diagonal one level down").range(0.0, 1e6),
        ParamDoc::new("lambda_iii", "1/s", "Type III rate, straight down").range(0.0, 1e6),
        ParamDoc::new(
            "type_iii",
            "-",
            "AnySideOpen (film runs down walls) or AllSidesOpen (paper's literal rule)",
        ),
    ];
}

/// Per-step rates (`lambda dt`, capped) of the three types.
#[derive(Clone, Copy, Debug)]
pub struct Rates {
    /// Type I.
    pub i: f64,
    /// Type II.
    pub ii: f64,
    /// Type III.
    pub iii: f64,
    /// Sides that must be open for Type III (4 = the paper's rule, 1 = any).
    pub iii_open_sides: u32,
}

impl Rates {
    /// Rates for a step of `dt` seconds.
    pub fn new(p: &VirtualWaterTransfer, dt: f64) -> Self {
        Rates {
            i: (p.lambda_i as f64 * dt).min(0.2),
            ii: (p.lambda_ii as f64 * dt).min(1.0),
            iii: (p.lambda_iii as f64 * dt).min(1.0),
            iii_open_sides: match p.type_iii {
                Downhill::AllSidesOpen => 4,
                Downhill::AnySideOpen => 1,
            },
        }
    }
}

const SIDES: [IVec3; 4] = [
    IVec3::new(1, 0, 0),
    IVec3::new(-1, 0, 0),
    IVec3::new(0, 0, 1),
    IVec3::new(0, 0, -1),
];
const DOWN: IVec3 = IVec3::new(0, -1, 0);

/// The transfers out of every particle: `(from, to, amount)` in m^3, computed from `z` (the
/// virtual water at the start of the step) and already scaled so no particle gives more than it
/// holds. `holds[p]` says whether particle p is an external ice particle (only those hold and
/// pass virtual water); `cell[p]` is its lattice cell.
pub fn fluxes(
    lat: &Lattice,
    cell: &[Option<IVec3>],
    holds: &[bool],
    z: &[f64],
    r: Rates,
) -> Vec<(u32, u32, f64)> {
    // Only external particles holding water give (most of a lattice is interior and dry).
    let givers: Vec<usize> = (0..z.len())
        .filter(|&a| holds[a] && z[a] > 0.0 && cell[a].is_some())
        .collect();
    fluxes_of(
        lat,
        &givers,
        |a| cell[a].expect("a giver is on the lattice"),
        |q| holds[q],
        |q| z[q],
        r,
    )
}

/// [`fluxes`] from the givers (external particles on the lattice with Z > 0, in index order)
/// and lookups of a giver's cell and of any particle's `holds` and Z, so that a step reads
/// only the wet particles and their neighbours.
fn fluxes_of(
    lat: &Lattice,
    givers: &[usize],
    cell: impl Fn(usize) -> IVec3 + Sync,
    holds: impl Fn(usize) -> bool + Sync,
    z: impl Fn(usize) -> f64 + Sync,
    r: Rates,
) -> Vec<(u32, u32, f64)> {
    let target = |c: IVec3| lat.at(c).filter(|&q| holds(q as usize));
    // At most five transfers out of one particle (four sides and down), kept inline.
    type Out = ([(u32, u32, f64); 5], usize);
    let per: Vec<Out> = givers
        .par_iter()
        .map(|&a| {
            let mut out: Out = ([(0, 0, 0.0); 5], 0);
            let mut push = |f: (u32, u32, f64)| {
                out.0[out.1] = f;
                out.1 += 1;
            };
            let za = z(a);
            let c = cell(a);
            let mut sides_empty = 0;
            for s in SIDES {
                if lat.occupied(c + s) {
                    if let Some(b) = target(c + s) {
                        let zb = z(b as usize);
                        if zb < za && r.i > 0.0 {
                            push((a as u32, b, r.i * (za - zb)));
                        }
                    }
                } else {
                    sides_empty += 1;
                    // Type II: the side cell is empty, so water runs over the edge to the
                    // particle diagonally below.
                    if let Some(b) = target(c + s + DOWN) {
                        if r.ii > 0.0 {
                            push((a as u32, b, r.ii * za));
                        }
                    }
                }
            }
            if sides_empty >= r.iii_open_sides {
                if let Some(b) = target(c + DOWN) {
                    if r.iii > 0.0 {
                        push((a as u32, b, r.iii * za));
                    }
                }
            }
            let flows = &mut out.0[..out.1];
            let total: f64 = flows.iter().map(|f| f.2).sum();
            if total > za {
                let s = za / total;
                for f in flows {
                    f.2 *= s;
                }
            }
            out
        })
        .collect();
    per.iter()
        .flat_map(|(f, n)| f[..*n].iter().copied())
        .collect()
}

#[typetag::serde]
impl Stage for VirtualWaterTransfer {
    fn info(&self) -> StageInfo {
        StageInfo::new("transfer of virtual water")
            .effect("surface_water")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &OPEN_FACES])
            .updates(&[&VIRTUAL_WATER, &VIRTUAL_WATER_LO])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "lambda_i", self.lambda_i as f64);
        c.param(Self::PARAMS, "lambda_ii", self.lambda_ii as f64);
        c.param(Self::PARAMS, "lambda_iii", self.lambda_iii as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        match ctx.read(&VIRTUAL_WATER) {
            Ok(z) if z.iter().all(|&x| x <= 0.0) => Activity::Skip("no virtual water"),
            _ => Activity::Run,
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let lat = ctx.lattice()?.ok_or_else(|| {
            StageError::Other("VirtualWaterTransfer needs the ice lattice".into())
        })?;
        let n = ctx.len();
        let cells = ctx.cell_indices()?;
        let (phase_col, open_col) = (ctx.read(&PHASE)?, ctx.read(&OPEN_FACES)?);
        let (phase, open): (&[u32], &[u32]) = (&phase_col, &open_col);
        let mut zh = ctx.write(&VIRTUAL_WATER)?;
        let mut zl = ctx.write(&VIRTUAL_WATER_LO)?;
        let holds = |q: usize| phase[q] == ICE && open[q] > 0;
        let none = icemelt_framework::lattice::NONE;
        let flows = {
            let (zh, zl) = (&*zh, &*zl);
            let z = |q: usize| compensated::value(zh[q], zl[q]);
            let givers: Vec<usize> = (0..n)
                .filter(|&a| z(a) > 0.0 && holds(a) && cells[a] != none)
                .collect();
            let cell = |a: usize| lat.coords(cells[a]);
            fluxes_of(lat, &givers, cell, holds, z, Rates::new(self, ctx.dt()))
        };
        // Each particle a flow touches is set once, from its start-of-step Z.
        let mut delta = vec![0.0f64; n];
        for &(a, b, v) in &flows {
            delta[a as usize] -= v;
            delta[b as usize] += v;
        }
        for p in flows.iter().flat_map(|&(a, b, _)| [a as usize, b as usize]) {
            if delta[p] != 0.0 {
                let z = compensated::value(zh[p], zl[p]);
                compensated::set(&mut zh[p], &mut zl[p], (z + delta[p]).max(0.0));
                delta[p] = 0.0;
            }
        }
        Ok(())
    }
}
