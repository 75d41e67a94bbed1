//! Water-water motion by SPH (docs/method.md, Water particles; IUDN10 builds on Mueller et al. 2003): poly6
//! density, a weakly compressible pressure `p = c_s^2 (rho - rho_0)` (no tension), the spiky
//! pressure gradient and the viscosity Laplacian; gravity; the acceleration that interaction
//! stages left in `external_acceleration`; collisions with floors, tables, ceilings, the domain
//! walls and the ice voxels (ice is static, as in the paper). Symplectic Euler with adaptive
//! substeps limited by CFL and by the largest acceleration; the count is in the report.

use icemelt_framework::glam::Vec3;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::support::constants::RHO_WATER;
use crate::support::fields::*;
use crate::water::neighbours::{Columns, Grid};

#[cfg(feature = "gpu")]
pub(crate) mod device;
mod pairs;
#[cfg(test)]
mod tests;
mod walls;

use pairs::{HalfPairs, Neighbour};
pub(crate) use walls::Walls;

/// SPH water.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SphFluid {
    /// Support radius as a multiple of the water-particle spacing V_wp^(1/3).
    pub support: f32,
    /// Numerical speed of sound c_s, m/s (stiffness c_s^2).
    pub sound_speed: f32,
    /// Dynamic-viscosity-like coefficient of the Laplacian term, Pa s.
    pub viscosity: f32,
    /// CFL number of the adaptive substeps.
    pub cfl: f32,
    /// Most substeps per call; beyond it the call fails with an error naming this parameter.
    pub max_substeps: u32,
    /// Fraction of the normal velocity kept after hitting a wall or plane.
    pub restitution: f32,
    /// The pressure model: `DivergenceFree(...)` (incompressible, [`crate::water::dfsph`], the
    /// default) or `WeaklyCompressible` (the state law above; IUDN10's baseline).
    pub pressure: Pressure,
    /// The divergence-free solver's ice boundary samples, kept between steps (a cache).
    #[serde(skip)]
    pub(crate) ice: crate::water::dfsph::IceBoundary,
}

/// How [`SphFluid`] computes pressure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Pressure {
    /// `p = c_s^2 (rho - rho_0)` with `sound_speed`, spiky gradient, `viscosity` Laplacian.
    WeaklyCompressible,
    /// Divergence-free SPH (Bender & Koschier 2017): constant-density and divergence solves
    /// with flat walls (floors, tables, ceilings, domain sides) as exact volume maps.
    DivergenceFree(DivergenceFree),
}

/// Parameters of the divergence-free solver.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DivergenceFree {
    /// Mean relative density error the constant-density solve stops at (0.001 = 0.1%).
    pub density_tolerance: f32,
    /// Mean relative density change per substep the divergence solve stops at.
    pub divergence_tolerance: f32,
    /// Most iterations of either solve per substep; beyond, the step fails naming this.
    pub max_iterations: u32,
    /// Kinematic viscosity of the Monaghan term, m^2/s.
    pub kinematic_viscosity: f32,
    /// Surface tension coefficient gamma of Akinci et al. (2013): cohesion and curvature
    /// forces between water particles, m^4/(kg s^2); 0 turns them off.
    pub surface_tension: f32,
    /// Adhesion coefficient beta of Akinci et al. (2013): water pulled towards the ice and
    /// the walls (floors, tables, domain sides), m^4/(kg s^2); 0 turns it off.
    pub adhesion: f32,
    /// XSPH velocity smoothing c (0..1): each substep every water particle's velocity moves
    /// the fraction c towards its neighbours' kernel average; stable at any step, so the
    /// step is limited by the velocity CFL only. 0 turns it off.
    pub xsph: f32,
    /// Contact-line friction k, 1/s: a water particle within the support of the solid (ice
    /// samples, floors, walls) whose neighbourhood is at most a monolayer is slowed as
    /// `v <- v / (1 + dt k w)`, `w` rising from 0 at 41% of a full neighbourhood to 1 at 30%
    /// ([`crate::water::dfsph::film_weight`]). A stand-in for the wall stress of a film
    /// thinner than one spacing (docs/water.md); 0 turns it off.
    pub contact_friction: f32,
}

impl Default for DivergenceFree {
    fn default() -> Self {
        DivergenceFree {
            density_tolerance: 1e-3,
            divergence_tolerance: 1e-2,
            max_iterations: 100,
            kinematic_viscosity: 1e-4,
            surface_tension: 0.1,
            adhesion: 0.01,
            xsph: 0.0,
            contact_friction: 0.0,
        }
    }
}

impl Default for SphFluid {
    fn default() -> Self {
        SphFluid {
            support: 2.0,
            sound_speed: 1.0,
            viscosity: 0.05,
            cfl: 0.4,
            max_substeps: 2000,
            restitution: 0.1,
            pressure: Pressure::DivergenceFree(DivergenceFree::default()),
            ice: Default::default(),
        }
    }
}

impl StageType for SphFluid {
    const NAME: &'static str = "SphFluid";
    const SUMMARY: &'static str =
        "SPH water (poly6 density, spiky pressure, viscosity), gravity, wall/plane/ice collisions, CFL substeps";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("support", "-", "support radius / particle spacing").range(1.0, 4.0),
        ParamDoc::new("sound_speed", "m/s", "c_s of the pressure law").range(1e-6, 100.0),
        ParamDoc::new("viscosity", "Pa s", "viscosity coefficient").range(0.0, 10.0),
        ParamDoc::new("cfl", "-", "CFL number").range(1e-6, 1.0),
        ParamDoc::new("max_substeps", "-", "most substeps per call").range(1.0, 1e6),
        ParamDoc::new("restitution", "-", "normal velocity kept at a collision").range(0.0, 1.0),
        ParamDoc::new("pressure", "-", "WeaklyCompressible (p = c_s^2 (rho - rho_0)), or DivergenceFree((...)): incompressible, its fields below"),
        ParamDoc::new("pressure.DivergenceFree.density_tolerance", "-", "mean relative density error the constant-density solve stops at (0.001 = 0.1%)").range(1e-6, 0.1),
        ParamDoc::new("pressure.DivergenceFree.divergence_tolerance", "-", "mean relative density change per substep the divergence solve stops at").range(1e-6, 1.0),
        ParamDoc::new("pressure.DivergenceFree.max_iterations", "-", "most iterations of either solve per substep; beyond, the step fails naming this").range(2.0, 1e5),
        ParamDoc::new("pressure.DivergenceFree.kinematic_viscosity", "m^2/s", "kinematic viscosity of the Monaghan term").range(0.0, 1.0),
        ParamDoc::new("pressure.DivergenceFree.surface_tension", "m^4/(kg s^2)", "surface tension gamma of Akinci et al. (2013), cohesion and curvature; 0 = off (docs/water.md: 0.1 is water's at 5-6 mm spacing only)").range(0.0, 10.0),
        ParamDoc::new("pressure.DivergenceFree.adhesion", "m^4/(kg s^2)", "adhesion beta of Akinci et al. (2013), towards the ice and the walls; 0 = off").range(0.0, 10.0),
        ParamDoc::new("pressure.DivergenceFree.xsph", "-", "XSPH velocity smoothing c: the share each velocity moves towards its neighbours' average per substep; 0 = off").range(0.0, 1.0),
        ParamDoc::new("pressure.DivergenceFree.contact_friction", "1/s", "contact-line friction k on water touching the solid in a film at most one particle thick, v <- v / (1 + dt k w); a stand-in (docs/water.md: 20 keeps a free puddle one sheet); 0 = off").range(0.0, 1000.0),
    ];
}

/// The poly6 density of water on a cubic lattice of its particle spacing `s` with support
/// `support s`, kg/m^3: the weakly compressible law's rest density (`p = c_s^2 (rho - this)`),
/// so that water laid down at rest is at zero pressure (the sum is 1% above `rho_water` at a
/// support of 2: a block of water laid down at rest at `c_s` = 30 m/s would otherwise start at
/// 9 kPa).
pub fn rest_density(support: f32) -> f32 {
    let h2 = (support as f64).powi(2);
    let k = 315.0 / (64.0 * std::f64::consts::PI * h2.powi(4) * support as f64);
    let n = support.ceil() as i32;
    let mut sum = 0.0f64;
    for i in -n..=n {
        for j in -n..=n {
            for l in -n..=n {
                let r2 = (i * i + j * j + l * l) as f64;
                if r2 < h2 {
                    sum += k * (h2 - r2).powi(3);
                }
            }
        }
    }
    (RHO_WATER * sum) as f32
}

impl SphFluid {
    /// The largest substep the CFL and acceleration limits allow, s.
    fn substep(&self, h: f32, vmax: f32, amax: f32) -> f32 {
        (self.cfl * h / (self.sound_speed + vmax)).min(0.25 * (h / amax.max(1e-9)).sqrt())
    }

    fn too_many_substeps(&self, dt_total: f32, vmax: f32) -> StageError {
        StageError::input(format!(
            "SphFluid.max_substeps: the water needs more than {} substeps in a step of {dt_total} s (max speed {vmax:.3} m/s); raise max_substeps, lower sound_speed, or use more scene substeps",
            self.max_substeps
        ))
    }
}

#[typetag::serde]
impl Stage for SphFluid {
    fn info(&self) -> StageInfo {
        StageInfo::new("motion of particles")
            .gpu()
            .effect("drops")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &MASS, &EXTERNAL_ACCEL])
            .updates(&[&POSITION, &VELOCITY, &AGE, &DENSITY])
            .writes(&[&PRESSURE])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "support", self.support as f64);
        c.param(Self::PARAMS, "sound_speed", self.sound_speed as f64);
        c.param(Self::PARAMS, "viscosity", self.viscosity as f64);
        c.param(Self::PARAMS, "cfl", self.cfl as f64);
        c.param(Self::PARAMS, "max_substeps", self.max_substeps as f64);
        c.param(Self::PARAMS, "restitution", self.restitution as f64);
        if let Pressure::DivergenceFree(d) = &self.pressure {
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.density_tolerance",
                d.density_tolerance as f64,
            );
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.divergence_tolerance",
                d.divergence_tolerance as f64,
            );
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.max_iterations",
                d.max_iterations as f64,
            );
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.kinematic_viscosity",
                d.kinematic_viscosity as f64,
            );
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.surface_tension",
                d.surface_tension as f64,
            );
            c.param(Self::PARAMS, "pressure.DivergenceFree.xsph", d.xsph as f64);
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.adhesion",
                d.adhesion as f64,
            );
            c.param(
                Self::PARAMS,
                "pressure.DivergenceFree.contact_friction",
                d.contact_friction as f64,
            );
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_water(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        if let Pressure::DivergenceFree(d) = &self.pressure {
            let mut ice = std::mem::take(&mut self.ice);
            let d = d.clone();
            #[cfg(feature = "gpu")]
            let result = if ctx.gpu().is_some() {
                crate::water::dfsph::device::run(self, &d, &mut ice, ctx)
            } else {
                crate::water::dfsph::run(self, &d, &mut ice, ctx)
            };
            #[cfg(not(feature = "gpu"))]
            let result = crate::water::dfsph::run(self, &d, &mut ice, ctx);
            self.ice = ice;
            return result;
        }
        #[cfg(feature = "gpu")]
        if let Some(gpu) = ctx.gpu() {
            let (steps, fastest) = self.run_device(ctx, gpu)?;
            record_substeps(ctx, steps, fastest);
            return Ok(());
        }
        let scene = ctx.world();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
        let (lo, hi) = (scene.domain.min, scene.domain.max);
        let water: Vec<usize> = water_indices(&ctx.read(&PHASE)?)
            .into_iter()
            .map(|i| i as usize)
            .collect();
        let nw = water.len();
        // `slots.ids[k]`: the frame's water index of the particle now at slot k (slots are
        // re-sorted by grid cell every substep so that neighbour queries read contiguous memory).
        let mut slots = {
            let (p, u, m, e) = (
                ctx.read(&POSITION)?,
                ctx.read(&VELOCITY)?,
                ctx.read(&MASS)?,
                ctx.read(&EXTERNAL_ACCEL)?,
            );
            Slots {
                x: water.iter().map(|&i| p[i]).collect(),
                v: water.iter().map(|&i| u[i]).collect(),
                ext: water.iter().map(|&i| e[i]).collect(),
                mass: water.iter().map(|&i| m[i]).collect(),
                ids: (0..nw as u32).collect(),
                columns: Columns::default(),
            }
        };
        let spacing = water_spacing(slots.mass.iter().copied());
        let h = self.support * spacing;
        let mut rho = vec![RHO_WATER as f32; nw];
        let cs2 = self.sound_speed * self.sound_speed;
        // The state law's zero: the density its kernel gives water at rest on a cubic lattice.
        let rho0 = rest_density(self.support);
        let spiky = -45.0 / (std::f32::consts::PI * h.powi(6));
        let visc = 45.0 / (std::f32::consts::PI * h.powi(6));
        let poly6_scale = 315.0 / (64.0 * std::f32::consts::PI * h.powi(9));
        let (gravity, viscosity) = (scene.gravity, self.viscosity);
        let dt_total = ctx.dt() as f32;
        let walls = Walls {
            planes: &scene.planes,
            lattice: lat,
            lo,
            hi,
            radius: 0.5 * spacing,
            restitution: self.restitution,
        };
        let mut t = 0.0f32;
        let (mut steps, mut fastest) = (0u32, 0.0f32);
        let (mut pairs, mut spare) = (HalfPairs::default(), Slots::default());
        let (mut me, mut acc) = (Vec::with_capacity(nw), vec![Vec3::ZERO; nw]);
        let mut grid = Grid::build(&[], lo, hi, h);
        // The water's bounding box and largest speed; after the first substep, what the
        // integration found.
        let mut reach = slots
            .x
            .iter()
            .zip(&slots.v)
            .map(|(&x, v)| Reach::of(x, v.length()))
            .fold(Reach::EMPTY, Reach::join);
        while t < dt_total {
            // Cells of h over the water's bounding box (not the domain: a tall domain with a
            // thin pool would otherwise mostly count empty cells). Cells of h/2, or rows
            // split along x and trimmed to the support, read 40-60% fewer candidates but
            // measured no faster: the runs get short.
            let blo = reach.lo.max(lo);
            grid.rebuild(&slots.x, blo, reach.hi.min(hi).max(blo), h);
            slots.sort(&grid.sorted, &mut spare);
            let (x, v, mass) = (&slots.x, &slots.v, &slots.mass);
            // Each pair within h is visited once, from its lower slot (see [`HalfPairs`]).
            pairs.densities(&grid, (x, &slots.columns), mass, h, &mut rho);
            // Everything a neighbour contributes, in one 32-byte record per particle.
            rho.par_iter_mut()
                .enumerate()
                .map(|(i, r)| {
                    *r = (*r * poly6_scale).max(1e-6);
                    Neighbour::new(x[i], cs2 * (*r - rho0).max(0.0), v[i], mass[i] / *r)
                })
                .collect_into_vec(&mut me);
            let sums = pairs.forces(&me, h);
            // Spiky pressure gradient and viscosity Laplacian, constants applied here.
            let amax = acc
                .par_iter_mut()
                .enumerate()
                .map(|(i, a)| {
                    *a = sums[i][0] * (-spiky / (2.0 * rho[i]))
                        + sums[i][1] * (viscosity * visc / rho[i])
                        + gravity
                        + slots.ext[i];
                    a.length()
                })
                .reduce(|| 0.0, f32::max);
            let vmax = reach.speed;
            fastest = fastest.max(vmax);
            let dt = self.substep(h, vmax, amax).min(dt_total - t);
            if dt <= 0.0 || !dt.is_finite() {
                break;
            }
            steps += 1;
            if steps > self.max_substeps {
                return Err(self.too_many_substeps(dt_total, vmax));
            }
            reach = slots
                .x
                .par_iter_mut()
                .zip(slots.v.par_iter_mut())
                .zip(acc.par_iter())
                .map(|((x, v), a)| {
                    let vi = *v + *a * dt;
                    (*x, *v) = walls.collide(*x, *x + vi * dt, vi);
                    Reach::of(*x, v.length())
                })
                .reduce(|| Reach::EMPTY, Reach::join);
            t += dt;
        }
        let Slots { x, v, ids, .. } = slots;
        {
            let mut p = ctx.write(&POSITION)?;
            let mut u = ctx.write(&VELOCITY)?;
            let mut r = ctx.write(&DENSITY)?;
            let mut pr = ctx.write(&PRESSURE)?;
            let mut age = ctx.write(&AGE)?;
            for (k, &id) in ids.iter().enumerate() {
                let i = water[id as usize];
                p[i] = x[k];
                u[i] = v[k];
                r[i] = rho[k];
                pr[i] = cs2 * (rho[k] - rho0).max(0.0);
                age[i] += dt_total;
            }
        }
        record_substeps(ctx, steps, fastest);
        Ok(())
    }
}

/// The water's state per slot; [`Slots::sort`] puts the slots in the grid's order.
#[derive(Default)]
struct Slots {
    /// Position, m.
    x: Vec<Vec3>,
    /// Velocity, m/s.
    v: Vec<Vec3>,
    /// Acceleration left by interaction stages, m/s^2.
    ext: Vec<Vec3>,
    /// Mass, kg.
    mass: Vec<f32>,
    /// The frame's water index of the particle in each slot.
    ids: Vec<u32>,
    /// `x` by axis.
    columns: Columns,
}

impl Slots {
    /// Slot k takes what slot `order[k]` held (one parallel pass, through `spare`'s buffers).
    fn sort(&mut self, order: &[u32], spare: &mut Slots) {
        let n = order.len();
        spare.x.resize(n, Vec3::ZERO);
        spare.v.resize(n, Vec3::ZERO);
        spare.ext.resize(n, Vec3::ZERO);
        spare.mass.resize(n, 0.0);
        spare.ids.resize(n, 0);
        let c = &mut spare.columns;
        for axis in [&mut c.x, &mut c.y, &mut c.z] {
            axis.resize(n, 0.0);
        }
        let columns =
            c.x.par_iter_mut()
                .zip(c.y.par_iter_mut())
                .zip(c.z.par_iter_mut());
        spare
            .x
            .par_iter_mut()
            .zip(spare.v.par_iter_mut())
            .zip(spare.ext.par_iter_mut())
            .zip(spare.mass.par_iter_mut())
            .zip(spare.ids.par_iter_mut())
            .zip(columns)
            .zip(order.par_iter())
            .for_each(|((((((x, v), e), m), id), ((cx, cy), cz)), &k)| {
                let k = k as usize;
                (*x, *v, *e, *m, *id) =
                    (self.x[k], self.v[k], self.ext[k], self.mass[k], self.ids[k]);
                (*cx, *cy, *cz) = (x.x, x.y, x.z);
            });
        std::mem::swap(self, spare);
    }
}

/// The water's bounding box (m) and largest speed (m/s), joined over particles in any order.
#[derive(Clone, Copy)]
struct Reach {
    /// Lowest corner of the bounding box, m.
    lo: Vec3,
    /// Highest corner, m.
    hi: Vec3,
    /// Largest speed, m/s.
    speed: f32,
}

impl Reach {
    /// Nothing yet.
    const EMPTY: Reach = Reach {
        lo: Vec3::INFINITY,
        hi: Vec3::NEG_INFINITY,
        speed: 0.0,
    };

    /// One particle at `x` moving at `speed`.
    fn of(x: Vec3, speed: f32) -> Reach {
        Reach {
            lo: x,
            hi: x,
            speed,
        }
    }

    /// Both.
    fn join(a: Reach, b: Reach) -> Reach {
        Reach {
            lo: a.lo.min(b.lo),
            hi: a.hi.max(b.hi),
            speed: a.speed.max(b.speed),
        }
    }
}

/// Report keys: SPH substeps summed over the frame (the summary averages them per frame), and
/// the largest water speed at the start of any substep, m/s.
pub(crate) fn record_substeps(ctx: &mut StageCtx<'_>, steps: u32, fastest: f32) {
    ctx.record_sum("sph_substeps", steps as f64);
    ctx.record_max("water_speed_max_m_s", fastest as f64);
}
