//! Ice and water moving on one grid: MLS-MPM (Hu et al. 2018) with the materials of
//! Stomakhin et al. (2014). Each substep of length `dt`:
//!
//! 1. particle to grid (Eq. 1): `m_i = sum_p w_ip m_p`,
//!    `m_i v_i = sum_p w_ip (m_p v_p + A_p (x_i - x_p))` with
//!    `A_p = -dt V_p (4 / dx^2) tau_p + m_p C_p`, `tau_p` the Kirchhoff stress:
//!    - ice, fixed-corotated: `tau = 2 mu (F - R) F^T + lambda (J - 1) J I`, `F = R S`,
//!      `mu = E / (2 (1 + nu))`, `lambda = E nu / ((1 + nu)(1 - 2 nu))` with a softened
//!      Young's modulus `E`;
//!    - water, weakly compressible: `tau = K (J - 1) I + rho_w nu J (C + C^T)`, `K = rho_w c^2`,
//!      no tension (J <= 1); J is tracked as `J <- (1 + dt tr C) J` and relaxed over
//!      `relaxation` towards `1 / fill`, the grid's fill at the particle (the rest volumes of
//!      all particles per cell volume, walls and planes counting as full);
//! 2. grid (Eq. 2): `v_i += dt g`; at the domain walls and the scene's planes the velocity
//!    into the solid is removed and the tangential part slowed by Coulomb friction `mu_f`;
//! 3. grid to particle (Eq. 3): `v_p = sum_i w_ip v_i`,
//!    `C_p = (4 / dx^2) sum_i w_ip v_i (x_i - x_p)^T`, `x_p += dt v_p`,
//!    `F_p <- (I + dt C_p) F_p` (ice), `J_p <- (1 + dt tr C_p) J_p` (water).
//!
//! With `plasticity: Snow` (Stomakhin et al. 2013), `F = F_E F_P`: after each substep the
//! singular values of `F_E` are clamped to `[1 - theta_c, 1 + theta_s]`, the rest goes into
//! `J_P = det F_P` (field `mpm_jp`), and the Lame parameters above are times
//! `exp(xi (1 - J_P))`.
//!
//! The substep is the CFL limit `cfl dx / (|v|_max + c)` with `c` the faster of the ice's
//! elastic wave speed `sqrt((lambda + 2 mu) / rho_ice)` (times the root of the largest
//! hardening factor) and the water's sound speed.
//!
//! What it keeps: mass exactly (particles carry it and are neither made nor removed); linear
//! momentum in the transfers (APIC), up to the boundaries and gravity; angular momentum in the
//! transfers (APIC). The water's density is `rho_w / J`, recorded as `density`.

use icemelt_framework::glam::{Mat3, Vec3};
use icemelt_framework::scene::Facing;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::*;
use crate::support::constants::RHO_WATER;
use crate::support::fields::*;

/// Moves the MPM ice and water (see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpmMotion {
    /// Grid cell over particle spacing (2: eight particles per cell).
    pub particles_per_cell: f32,
    /// Young's modulus of the ice, Pa (softened: real ice's 9 GPa would need 3 km/s waves).
    pub youngs_modulus: f32,
    /// Poisson's ratio of the ice.
    pub poisson_ratio: f32,
    /// Sound speed of the water's state law, m/s.
    pub sound_speed: f32,
    /// Kinematic viscosity of the water, m^2/s (the stress `rho_w nu J (C + C^T)`).
    pub viscosity: f32,
    /// Time over which a water particle's tracked volume ratio relaxes to the grid's fill, s.
    pub relaxation: f32,
    /// Coulomb friction coefficient of ice at the walls and planes (water slips).
    pub friction: f32,
    /// CFL number of the substep.
    pub cfl: f32,
    /// Most substeps per call; beyond, the step fails naming this.
    pub max_substeps: u32,
    /// How the ice yields: elastic only, or with snow-style plasticity (for cracking).
    pub plasticity: Plasticity,
}

/// How the MPM ice yields.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Plasticity {
    /// Elastic only: the fixed-corotated stress of the whole F.
    Elastic,
    /// The plasticity of Stomakhin et al. (2013), "A material point method for snow
    /// simulation": `F = F_E F_P`; after each substep the singular values of `F_E` are
    /// clamped to `[1 - critical_compression, 1 + critical_stretch]` and what is cut goes into
    /// `F_P`, tracked as `J_P = det F_P`; the Lame parameters harden as
    /// `exp(hardening (1 - J_P))`. Ice stretched past the bound flows instead of storing the
    /// stress, so a loaded piece cracks and compacted ice stiffens.
    Snow(Snow),
}

/// Parameters of [`Plasticity::Snow`] (defaults: Stomakhin et al. 2013's snow).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Snow {
    /// theta_c: the largest compression the elastic part keeps, 1 - sigma.
    pub critical_compression: f32,
    /// theta_s: the largest stretch the elastic part keeps, sigma - 1.
    pub critical_stretch: f32,
    /// xi: the hardening exponent.
    pub hardening: f32,
}

impl Default for Snow {
    fn default() -> Self {
        Snow {
            critical_compression: 2.5e-2,
            critical_stretch: 7.5e-3,
            hardening: 10.0,
        }
    }
}

/// The largest hardening factor `exp(xi (1 - J_P))` (the substep's wave speed grows with its
/// square root).
pub const MAX_HARDENING: f32 = 1e4;

impl Snow {
    /// The hardening factor of the Lame parameters at `J_P`.
    pub fn hardening_factor(&self, jp: f32) -> f32 {
        (self.hardening * (1.0 - jp)).exp().min(MAX_HARDENING)
    }

    /// The return mapping: `F_E` with its singular values clamped to the elastic range and
    /// `J_P` times what was cut (`F_E F_P` is kept: `det F_E J_P` does not change).
    pub fn project(&self, f: Mat3, jp: f32) -> (Mat3, f32) {
        let (lo, hi) = (1.0 - self.critical_compression, 1.0 + self.critical_stretch);
        let (u, sigma, v) = svd3(f);
        let clamped = sigma.clamp(Vec3::splat(lo), Vec3::splat(hi));
        if clamped == sigma {
            return (f, jp);
        }
        let cut = (sigma.x * sigma.y * sigma.z) / (clamped.x * clamped.y * clamped.z);
        (u * Mat3::from_diagonal(clamped) * v.transpose(), jp * cut)
    }
}

impl Default for MpmMotion {
    fn default() -> Self {
        MpmMotion {
            particles_per_cell: 2.0,
            youngs_modulus: 1e5,
            poisson_ratio: 0.3,
            sound_speed: 12.0,
            viscosity: 1e-4,
            relaxation: 0.02,
            friction: 0.3,
            cfl: 0.4,
            max_substeps: 100_000,
            plasticity: Plasticity::Elastic,
        }
    }
}

impl StageType for MpmMotion {
    const NAME: &'static str = "MpmMotion";
    const SUMMARY: &'static str =
        "MPM strategy: ice (fixed-corotated) and water (weakly compressible) moving on one MLS-MPM grid (Stomakhin et al. 2014)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("particles_per_cell", "-", "grid cell / particle spacing").range(1.0, 4.0),
        ParamDoc::new("youngs_modulus", "Pa", "Young's modulus of the (softened) ice").range(1e2, 1e9),
        ParamDoc::new("poisson_ratio", "-", "Poisson's ratio of the ice").range(0.0, 0.45),
        ParamDoc::new("sound_speed", "m/s", "sound speed of the water's state law K = rho c^2 (p95 density within 1% needs c^2 >= 100 g H)").range(0.1, 1000.0),
        ParamDoc::new("viscosity", "m^2/s", "kinematic viscosity of the water").range(0.0, 1.0),
        ParamDoc::new("relaxation", "s", "time over which the water's tracked volume ratio J relaxes to the grid's fill (corrects J's drift)").range(1e-6, 1e6),
        ParamDoc::new("friction", "-", "Coulomb friction at the walls and planes").range(0.0, 10.0),
        ParamDoc::new("cfl", "-", "CFL number: dt = cfl dx / (|v|max + c)").range(1e-3, 1.0),
        ParamDoc::new("max_substeps", "-", "most substeps per call").range(1.0, 1e7),
        ParamDoc::new("plasticity", "-", "Elastic, or Snow((...)): Stomakhin et al. 2013's plasticity (singular values of F_E clamped, hardening), for cracking"),
        ParamDoc::new("plasticity.Snow.critical_compression", "-", "theta_c: largest elastic compression 1 - sigma").range(1e-5, 0.9),
        ParamDoc::new("plasticity.Snow.critical_stretch", "-", "theta_s: largest elastic stretch sigma - 1").range(1e-5, 10.0),
        ParamDoc::new("plasticity.Snow.hardening", "-", "xi: Lame parameters times exp(xi (1 - J_P)), at most 1e4").range(0.0, 100.0),
    ];
}

/// The substep the CFL allows for cell `dx` (m), fastest particle `vmax` and wave speed `c`
/// (m/s), s.
pub fn cfl_step(cfl: f32, dx: f32, vmax: f32, c: f32) -> f32 {
    cfl * dx / (vmax + c).max(1e-9)
}

impl MpmMotion {
    /// Lame parameters of the ice, Pa.
    fn lame(&self) -> (f32, f32) {
        let (e, nu) = (self.youngs_modulus, self.poisson_ratio);
        (
            e / (2.0 * (1.0 + nu)),
            e * nu / ((1.0 + nu) * (1.0 - 2.0 * nu)),
        )
    }

    /// The fastest wave, m/s: the ice's P wave or the water's sound.
    pub fn wave_speed(&self, ice_density: f32) -> f32 {
        self.ice_wave_speed(ice_density).max(self.sound_speed)
    }

    /// The ice's P wave `sqrt((lambda + 2 mu) / rho_ice)`, m/s (unhardened).
    pub fn ice_wave_speed(&self, ice_density: f32) -> f32 {
        let (mu, lambda) = self.lame();
        ((lambda + 2.0 * mu) / ice_density).sqrt()
    }
}

/// The state one substep advances (the MPM particles, in store order of a selection).
pub struct State {
    pub x: Vec<Vec3>,
    pub v: Vec<Vec3>,
    pub m: Vec<f32>,
    /// Rest volumes, m^3.
    pub vol: Vec<f32>,
    pub ice: Vec<bool>,
    pub f: Vec<Mat3>,
    pub c: Vec<Mat3>,
    pub j: Vec<f32>,
    /// Plastic volume ratio J_P of the ice (1 without plasticity).
    pub jp: Vec<f32>,
}

/// The walls and planes of a scene as grid boundary conditions.
pub struct Bounds<'a> {
    pub min: Vec3,
    pub max: Vec3,
    pub planes: &'a [icemelt_framework::scene::Plane],
    pub friction: f32,
}

impl Bounds<'_> {
    /// Removes the velocity into the solid at node `x`, with Coulomb friction on the rest in
    /// proportion to the node's share of ice mass `ice` (water slips: a per-substep friction
    /// on the hydrostatic push into a wall acts as a strong drag).
    fn apply(&self, x: Vec3, mut v: Vec3, dx: f32, ice: f32) -> Vec3 {
        let friction = self.friction * ice;
        let push = |n: Vec3, v: &mut Vec3| {
            let vn = v.dot(n);
            if vn < 0.0 {
                let vt = *v - n * vn;
                let t = vt.length();
                let keep = if t > 0.0 {
                    (1.0 + friction * vn / t).max(0.0)
                } else {
                    0.0
                };
                *v = vt * keep;
            }
        };
        for a in 0..3 {
            if x[a] < self.min[a] + WALL * dx {
                push(Vec3::AXES[a], &mut v);
            }
            if x[a] > self.max[a] - WALL * dx {
                push(-Vec3::AXES[a], &mut v);
            }
        }
        for p in self.planes {
            if let Some((a, b)) = p.rect {
                if x.x < a.x || x.x > b.x || x.z < a.y || x.z > b.y {
                    continue;
                }
            }
            match p.facing {
                Facing::Up if x.y < p.height + WALL * dx && x.y > p.height - 2.5 * dx => {
                    push(Vec3::Y, &mut v)
                }
                Facing::Down if x.y > p.height - WALL * dx && x.y < p.height + 2.5 * dx => {
                    push(-Vec3::Y, &mut v)
                }
                _ => {}
            }
        }
        v
    }
}

/// The share of a quadratic B-spline centred `d` cells inside a flat wall that lies beyond
/// it: `int_d^inf N(u) du`.
fn beyond(d: f32) -> f32 {
    if d >= 1.5 {
        0.0
    } else if d >= 0.5 {
        (1.5 - d).powi(3) / 6.0
    } else if d >= -0.5 {
        0.5 - 0.75 * d + d * d * d / 3.0
    } else {
        1.0 - beyond(-d)
    }
}

impl Bounds<'_> {
    /// The share of node `x`'s B-spline that lies in the walls and planes (they count as
    /// full, so that water next to them is not read as a free surface and pressed into them).
    fn share(&self, x: Vec3, dx: f32) -> f32 {
        let mut inside = 1.0f32;
        for a in 0..3 {
            inside *= 1.0 - beyond((x[a] - self.min[a]) / dx);
            inside *= 1.0 - beyond((self.max[a] - x[a]) / dx);
        }
        for p in self.planes {
            if let Some((a, b)) = p.rect {
                if x.x < a.x || x.x > b.x || x.z < a.y || x.z > b.y {
                    continue;
                }
            }
            let d = match p.facing {
                Facing::Up => (x.y - p.height) / dx,
                Facing::Down => (p.height - x.y) / dx,
            };
            if d > -1.5 {
                inside *= 1.0 - beyond(d);
            }
        }
        1.0 - inside
    }
}

/// The grid nodes within `WALL dx` of a wall or plane, or beyond it, take its boundary
/// condition: the nodes on the wall and outside, so that material rests about half a cell
/// from it (with the nodes within half a cell it rested a whole cell off).
const WALL: f32 = 0.1;

/// Material constants of a substep.
pub struct Material {
    pub mu: f32,
    pub lambda: f32,
    /// Water's bulk modulus, Pa.
    pub k: f32,
    /// Water's dynamic viscosity, Pa s.
    pub mu_w: f32,
    /// Relaxation time of J, s.
    pub relax: f32,
    /// The ice's plasticity, if any.
    pub snow: Option<Snow>,
}

/// One substep of length `dt` on `grid` (see the module doc); returns the fastest particle
/// speed after it, m/s.
pub fn substep(
    s: &mut State,
    grid: &Grid,
    mat: &Material,
    bounds: &Bounds<'_>,
    gravity: Vec3,
    dt: f32,
) -> f32 {
    let n = s.x.len();
    let dx = grid.dx;
    let inv = 4.0 / (dx * dx);
    let st: Vec<Stencil> = s.x.par_iter().map(|&x| grid.stencil(x)).collect();
    // The affine momentum of each particle.
    let affine: Vec<Mat3> = (0..n)
        .into_par_iter()
        .with_min_len(256)
        .map(|p| {
            let tau = if s.ice[p] {
                let f = s.f[p];
                let r = polar_rotation(f);
                let j = f.determinant();
                let hard = mat.snow.map_or(1.0, |sn| sn.hardening_factor(s.jp[p]));
                (f - r) * f.transpose() * (2.0 * mat.mu * hard)
                    + Mat3::IDENTITY * (mat.lambda * hard * (j - 1.0) * j)
            } else {
                let c = s.c[p];
                Mat3::IDENTITY * (mat.k * (s.j[p].min(1.0) - 1.0))
                    + (c + c.transpose()) * (mat.mu_w * s.j[p])
            };
            tau * (-dt * s.vol[p] * inv) + s.c[p] * s.m[p]
        })
        .collect();
    let bins = Bins::build(grid, &st);
    let (x, v, m) = (&s.x, &s.v, &s.m);
    let (ice, vol) = (&s.ice, &s.vol);
    let nodes = bins.gather(
        grid,
        &st,
        (0.0f32, Vec3::ZERO, 0.0f32, 0.0f32),
        |acc, p, w, xi| {
            acc.0 += w * m[p];
            acc.1 += (v[p] * m[p] + affine[p] * (xi - x[p])) * w;
            if ice[p] {
                acc.2 += w * m[p];
            }
            acc.3 += w * vol[p];
        },
    );
    let cell = dx * dx * dx;
    let coords = bins.nodes();
    // How full each node is: the particles' rest volumes and the solid's share.
    let full: Vec<f32> = nodes
        .par_iter()
        .zip(coords.par_iter())
        .map(|(n, &[i, j, k])| n.3 / cell + bounds.share(grid.node(i, j, k), dx))
        .collect();
    let vel: Vec<Vec3> = nodes
        .par_iter()
        .zip(coords.par_iter())
        .map(|(&(mi, pi, ice, _), &[i, j, k])| {
            if mi <= 0.0 {
                return Vec3::ZERO;
            }
            let u = pi / mi + gravity * dt;
            bounds.apply(grid.node(i, j, k), u, dx, ice / mi)
        })
        .collect();
    // Grid to particle.
    let lo = Vec3::splat(0.25 * dx);
    let out: Vec<(Vec3, Vec3, Mat3, f32)> = (0..n)
        .into_par_iter()
        .with_min_len(256)
        .map(|p| {
            let sp = &st[p];
            let (mut u, mut b, mut fill) = (Vec3::ZERO, Mat3::ZERO, 0.0f32);
            for c in 0..3 {
                for bb in 0..3 {
                    for a in 0..3 {
                        let (i, j, k) = (sp.base[0] + a, sp.base[1] + bb, sp.base[2] + c);
                        let w = sp.weight(a, bb, c);
                        let l = bins.local(i, j, k);
                        let vi = vel[l];
                        let d = grid.node(i, j, k) - s.x[p];
                        u += vi * w;
                        b += outer(vi * w, d);
                        fill += w * full[l];
                    }
                }
            }
            let xn = (s.x[p] + u * dt).clamp(bounds.min + lo, bounds.max - lo);
            (xn, u, b * inv, fill)
        })
        .collect();
    let mut vmax = 0.0f32;
    for (p, (xn, u, c, fill)) in out.into_iter().enumerate() {
        s.x[p] = xn;
        s.v[p] = u;
        s.c[p] = c;
        let step = Mat3::IDENTITY + c * dt;
        if s.ice[p] {
            s.f[p] = step * s.f[p];
        } else {
            // The water's volume ratio from how full the grid is around it (the rest volumes
            // of all particles, ice and water, over the cells' volume): J tracked through
            // tr C drifts from the particles' arrangement (a floating cube rode 2x too high).
            // No tension: water that is less than full is at zero pressure (a free surface).
            let tracked = s.j[p] * (1.0 + dt * (c.x_axis.x + c.y_axis.y + c.z_axis.z));
            let from_fill = if fill > 0.5 { 1.0 / fill } else { 2.0 };
            let relax = (dt / mat.relax).min(1.0);
            s.j[p] = (tracked + (from_fill - tracked) * relax).clamp(0.5, 2.0);
        }
        vmax = vmax.max(u.length());
    }
    if let Some(snow) = mat.snow {
        s.f.par_iter_mut()
            .zip(s.jp.par_iter_mut())
            .zip(s.ice.par_iter())
            .with_min_len(256)
            .filter(|(_, &ice)| ice)
            .for_each(|((f, jp), _)| (*f, *jp) = snow.project(*f, *jp));
    }
    vmax
}

/// `a b^T`.
#[inline]
fn outer(a: Vec3, b: Vec3) -> Mat3 {
    Mat3::from_cols(a * b.x, a * b.y, a * b.z)
}

/// The ice density of a particle's object (the first object's for water frozen without one).
pub(crate) fn ice_density(objects: &[icemelt_framework::scene::Object], object: u32) -> f32 {
    objects
        .get(object as usize)
        .or(objects.first())
        .map_or(917.0, |o| o.material.density)
}

#[typetag::serde]
impl Stage for MpmMotion {
    fn info(&self) -> StageInfo {
        let info = StageInfo::new("motion of particles")
            .effect("mpm_motion")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .fields(&[
                &VELOCITY,
                &DENSITY,
                &PRESSURE,
                &DEFORMATION_X,
                &DEFORMATION_Y,
                &DEFORMATION_Z,
                &AFFINE_X,
                &AFFINE_Y,
                &AFFINE_Z,
                &VOLUME_RATIO,
            ])
            .reads(&[&PHASE, &MASS, &OBJECT])
            .updates(&[
                &POSITION,
                &VELOCITY,
                &DEFORMATION_X,
                &DEFORMATION_Y,
                &DEFORMATION_Z,
                &AFFINE_X,
                &AFFINE_Y,
                &AFFINE_Z,
                &VOLUME_RATIO,
            ])
            .writes(&[&DENSITY, &PRESSURE]);
        if matches!(self.plasticity, Plasticity::Snow(_)) {
            info.fields(&[&PLASTIC_J]).updates(&[&PLASTIC_J])
        } else {
            info
        }
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(
            Self::PARAMS,
            "particles_per_cell",
            self.particles_per_cell as f64,
        );
        c.param(Self::PARAMS, "youngs_modulus", self.youngs_modulus as f64);
        c.param(Self::PARAMS, "poisson_ratio", self.poisson_ratio as f64);
        c.param(Self::PARAMS, "sound_speed", self.sound_speed as f64);
        c.param(Self::PARAMS, "viscosity", self.viscosity as f64);
        c.param(Self::PARAMS, "relaxation", self.relaxation as f64);
        c.param(Self::PARAMS, "friction", self.friction as f64);
        c.param(Self::PARAMS, "cfl", self.cfl as f64);
        c.param(Self::PARAMS, "max_substeps", self.max_substeps as f64);
        if let Plasticity::Snow(sn) = &self.plasticity {
            c.param(
                Self::PARAMS,
                "plasticity.Snow.critical_compression",
                sn.critical_compression as f64,
            );
            c.param(
                Self::PARAMS,
                "plasticity.Snow.critical_stretch",
                sn.critical_stretch as f64,
            );
            c.param(
                Self::PARAMS,
                "plasticity.Snow.hardening",
                sn.hardening as f64,
            );
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_particles(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let snow = match &self.plasticity {
            Plasticity::Snow(sn) => Some(*sn),
            Plasticity::Elastic => None,
        };
        let world = ctx.world();
        let objects = &world.objects;
        let mut s = {
            let (x, v, m, ph, ob) = (
                ctx.read(&POSITION)?,
                ctx.read(&VELOCITY)?,
                ctx.read(&MASS)?,
                ctx.read(&PHASE)?,
                ctx.read(&OBJECT)?,
            );
            let j = ctx.read(&VOLUME_RATIO)?;
            let n = x.len();
            State {
                x: x.to_vec(),
                v: v.to_vec(),
                m: m.to_vec(),
                vol: (0..n)
                    .map(|p| rest_volume(m[p], ph[p], ice_density(objects, ob[p])))
                    .collect(),
                ice: ph.iter().map(|&p| p == ICE).collect(),
                // A particle laid down without F (water) reads as at rest.
                f: read_columns(ctx, DEFORMATION, Mat3::IDENTITY)?,
                c: read_columns(ctx, AFFINE, Mat3::ZERO)?,
                j: j.to_vec(),
                jp: if snow.is_some() {
                    ctx.read(&PLASTIC_J)?.to_vec()
                } else {
                    vec![1.0; n]
                },
            }
        };
        let rho_ice = objects.first().map_or(917.0, |o| o.material.density);
        let spacing = spacing(s.vol.iter().copied());
        let dx = self.particles_per_cell * spacing;
        let grid = Grid::over(world.domain.min, world.domain.max, dx);
        let (mu, lambda) = self.lame();
        let mat = Material {
            mu,
            lambda,
            k: RHO_WATER as f32 * self.sound_speed * self.sound_speed,
            mu_w: RHO_WATER as f32 * self.viscosity,
            relax: self.relaxation,
            snow,
        };
        let bounds = Bounds {
            min: world.domain.min,
            max: world.domain.max,
            planes: &world.planes,
            friction: self.friction,
        };
        let c = self.wave_speed(rho_ice);
        let total = ctx.dt() as f32;
        let (mut t, mut steps) = (0.0f32, 0u32);
        let mut vmax = s.v.iter().fold(0.0f32, |a, v| a.max(v.length()));
        let mut fastest = vmax;
        while t < total {
            let left = total - t;
            // Hardened ice carries faster waves: the P wave times the root of the largest
            // hardening factor.
            let c = match snow {
                Some(sn) => {
                    let hard = (0..s.x.len())
                        .filter(|&p| s.ice[p])
                        .fold(1.0f32, |a, p| a.max(sn.hardening_factor(s.jp[p])));
                    (self.ice_wave_speed(rho_ice) * hard.sqrt()).max(c)
                }
                None => c,
            };
            let longest = cfl_step(self.cfl, dx, vmax, c);
            let dt = left / (left / longest).ceil().max(1.0);
            if !(dt > 0.0 && dt.is_finite()) {
                break;
            }
            steps += 1;
            if steps > self.max_substeps {
                return Err(StageError::input(format!(
                    "MpmMotion.max_substeps: the step of {total} s needs more than {} substeps (fastest particle {vmax:.3} m/s, wave speed {c:.2} m/s); raise max_substeps or lower youngs_modulus / sound_speed",
                    self.max_substeps
                )));
            }
            vmax = substep(&mut s, &grid, &mat, &bounds, world.gravity, dt);
            if !vmax.is_finite() {
                return Err(StageError::Other(format!(
                    "MpmMotion: the motion became unstable (a speed of {vmax}) in substep {steps}; lower cfl"
                )));
            }
            fastest = fastest.max(vmax);
            t += dt;
        }
        {
            let mut x = ctx.write(&POSITION)?;
            x.copy_from_slice(&s.x);
        }
        ctx.write(&VELOCITY)?.copy_from_slice(&s.v);
        write_columns(ctx, DEFORMATION, &s.f)?;
        write_columns(ctx, AFFINE, &s.c)?;
        ctx.write(&VOLUME_RATIO)?.copy_from_slice(&s.j);
        if snow.is_some() {
            ctx.write(&PLASTIC_J)?.copy_from_slice(&s.jp);
        }
        {
            let (mut rho, mut pr) = (ctx.write(&DENSITY)?, ctx.write(&PRESSURE)?);
            for p in 0..s.x.len() {
                if s.ice[p] {
                    rho[p] = s.m[p] / (s.vol[p] * s.f[p].determinant());
                    pr[p] = 0.0;
                } else {
                    rho[p] = RHO_WATER as f32 / s.j[p];
                    pr[p] = mat.k * (1.0 / s.j[p].min(1.0) - 1.0);
                }
            }
        }
        ctx.record_sum("mpm_substeps", steps as f64);
        ctx.record_max("mpm_fastest_m_per_s", fastest as f64);
        ctx.record_max("mpm_wave_speed_m_per_s", c as f64);
        ctx.record_max("mpm_cell_m", dx as f64);
        Ok(())
    }
}
