//! Heat for the MPM strategy (Stomakhin et al. 2014, Sec. 4): the heat equation on the
//! background grid, backward Euler, with a latent-heat buffer per particle.
//!
//! Once a step of thermal length `dt`:
//!
//! 1. particle to grid: each node's heat capacity `C_i = sum_p w_ip m_p c_p`, temperature
//!    `T_i = sum_p w_ip m_p c_p T_p / C_i`, filled fraction `phi_i = sum_p w_ip V_p / dx^3` and
//!    conductivity `k_i = sum_p w_ip V_p k_p / sum_p w_ip V_p` (`c`, `k` by phase: the object's
//!    material for ice, water's constants for water);
//! 2. the implicit step `C_i (T'_i - T_i) / dt = sum_j G_ij (T'_j - T'_i) + H_i (T_air - T'_i)`
//!    over the nodes with capacity, `G_ij = dx k_ij` between face neighbours (harmonic mean of
//!    the conductivities), and the air's exchange `H_i = h dx^2` per face of a filled node
//!    (`phi >= 1/2`) towards an empty one (`phi < 1/2`) in the open; from each node's face
//!    towards a floor, table or ceiling with a `temperature`, its contact exchange
//!    `h_c min(phi_i, 1) dx^2 (T_plane - T'_i)`; the domain's walls and adiabatic planes insulate (a neighbour node within half
//!    a cell of a wall or plane counts as beyond it).
//!    Conjugate gradients, Jacobi-preconditioned, in f64, to a relative residual of
//!    `tolerance`;
//! 3. grid to particle: each particle receives `dQ_p = m_p c_p sum_i w_ip (T'_i - T_i)`,
//!    which sums to the grid's `sum_i C_i (T'_i - T_i)`: the heat booked as absorbed;
//! 4. the buffer (`latent_heat`, J): ice warms to its melting point, then stores latent heat;
//!    at `m L` it turns to water (`phase` 1, `J` = 1). Water cools to the melting point, then
//!    gives up latent heat (a negative buffer); at `-m L` it freezes into ice at rest
//!    (`F` = I). Both ways the converted latent heat is booked (`latent_converted_J`), so the
//!    energy balance of the diagnostics closes. An ice particle's buffer is also its melted
//!    share `f = e / (m L)`: `ice_volume = (1 - f) m / rho_ice`, `virtual_water = f m /
//!    rho_w` (the paper's virtual water, Sec. 3), so the report's ice volume falls smoothly.
//!
//! What it keeps: energy exactly in the bookkeeping (the heat given to the particles is what
//! the ledger records), and the maximum principle of the implicit step between the
//! particles' temperatures and the air's.

use icemelt_framework::glam::Vec3;
use icemelt_framework::scene::Facing;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::motion::ice_density;
use super::*;
use crate::heat::latent::{ENERGY_ABSORBED, LATENT_CONVERTED};
use crate::phase::water_emission::WATER_BIRTH_TEMPERATURE;
use crate::support::compensated;
use crate::support::constants::{C_WATER, K_WATER};
use crate::support::fields::*;

/// Grid heat with a latent buffer per particle (see the module doc).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpmHeat {
    /// Grid cell over particle spacing.
    pub particles_per_cell: f32,
    /// Relative residual the conjugate gradients stop at.
    pub tolerance: f64,
    /// Most iterations; beyond, the step fails naming this.
    pub max_iterations: u32,
    /// Whether the air exchanges heat with the exposed faces.
    pub air: bool,
}

impl Default for MpmHeat {
    fn default() -> Self {
        MpmHeat {
            particles_per_cell: 2.0,
            tolerance: 1e-10,
            max_iterations: 2000,
            air: true,
        }
    }
}

impl StageType for MpmHeat {
    const NAME: &'static str = "MpmHeat";
    const SUMMARY: &'static str =
        "MPM strategy: implicit heat on the grid with the air at its exposed faces, and a latent buffer per particle (melting and freezing)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("particles_per_cell", "-", "grid cell / particle spacing").range(1.0, 4.0),
        ParamDoc::new(
            "tolerance",
            "-",
            "relative residual of the conjugate gradients",
        )
        .range(1e-14, 1e-2),
        ParamDoc::new(
            "max_iterations",
            "-",
            "most iterations; beyond, the step fails naming this",
        )
        .range(1.0, 1e6),
        ParamDoc::new(
            "air",
            "-",
            "whether the air exchanges heat at the exposed faces",
        ),
    ];
}

/// A particle's heat properties: specific heat J/(kg K), conductivity W/(m K), melting point
/// K, latent heat J/kg.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Props {
    pub c_ice: f64,
    pub k_ice: f64,
    pub tm: f64,
    pub latent: f64,
}

/// The state of a particle the buffer changes.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Heat {
    /// Phase ([`ICE`] or [`WATER`]).
    pub phase: u32,
    /// Temperature, K (f64: the compensated pair).
    pub t: f64,
    /// Latent buffer, J: ice `[0, m L)`, water `(-m L, 0]`.
    pub e: f64,
}

/// Deposits heat `q` (J) into a particle of mass `m` (kg): returns its new state and the
/// latent heat converted (+ m L melted, - m L frozen), J.
pub fn deposit(mut h: Heat, m: f64, q: f64, p: &Props) -> (Heat, f64) {
    let full = m * p.latent;
    let mut q = q;
    let mut converted = 0.0;
    // At most one phase change per step and direction is enough at any step the motion
    // allows; a loop bounds the rare second change.
    for _ in 0..4 {
        if h.phase == ICE {
            if q >= 0.0 {
                let room = (p.tm - h.t).max(0.0) * m * p.c_ice;
                let warm = q.min(room);
                h.t += warm / (m * p.c_ice);
                q -= warm;
                if q <= 0.0 {
                    break;
                }
                h.t = p.tm;
                let take = q.min(full - h.e);
                h.e += take;
                q -= take;
                if h.e >= full {
                    // Melted through: water at the melting point, buffer empty.
                    h = Heat {
                        phase: WATER,
                        t: p.tm,
                        e: 0.0,
                    };
                    converted += full;
                    continue;
                }
                break;
            } else {
                let give = (-q).min(h.e);
                h.e -= give;
                q += give;
                h.t += q / (m * p.c_ice);
                break;
            }
        } else if q >= 0.0 {
            let fill = q.min(-h.e);
            h.e += fill;
            q -= fill;
            h.t += q / (m * C_WATER);
            break;
        } else {
            let room = (h.t - p.tm).max(0.0) * m * C_WATER;
            let cool = (-q).min(room);
            h.t -= cool / (m * C_WATER);
            q += cool;
            if q >= 0.0 {
                break;
            }
            h.t = p.tm;
            let take = (-q).min(full + h.e);
            h.e -= take;
            q += take;
            if h.e <= -full {
                // Frozen through: ice at the melting point.
                h = Heat {
                    phase: ICE,
                    t: p.tm,
                    e: 0.0,
                };
                converted -= full;
                continue;
            }
            break;
        }
    }
    (h, converted)
}

/// Conjugate gradients on the SPD system `A x = b` with `A` given by its diagonal and
/// off-diagonal links (`(i, j, -g)` once per pair), Jacobi-preconditioned, from `x`; serial,
/// so deterministic. Returns the iterations, or `None` past `max` without `tol`.
fn solve(
    diag: &[f64],
    links: &[(u32, u32, f64)],
    b: &[f64],
    x: &mut [f64],
    tol: f64,
    max: u32,
) -> Option<u32> {
    let n = b.len();
    let apply = |v: &[f64], out: &mut [f64]| {
        for i in 0..n {
            out[i] = diag[i] * v[i];
        }
        for &(i, j, g) in links {
            let (i, j) = (i as usize, j as usize);
            out[i] -= g * v[j];
            out[j] -= g * v[i];
        }
    };
    let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f64>();
    let mut r = vec![0.0; n];
    apply(x, &mut r);
    for i in 0..n {
        r[i] = b[i] - r[i];
    }
    let norm_b = dot(b, b).sqrt().max(1e-300);
    let mut z: Vec<f64> = r.iter().zip(diag).map(|(r, d)| r / d).collect();
    let mut p = z.clone();
    let mut rz = dot(&r, &z);
    let mut ap = vec![0.0; n];
    for it in 0..=max {
        if dot(&r, &r).sqrt() <= tol * norm_b {
            return Some(it);
        }
        if it == max {
            break;
        }
        apply(&p, &mut ap);
        let alpha = rz / dot(&p, &ap);
        for i in 0..n {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        for i in 0..n {
            z[i] = r[i] / diag[i];
        }
        let next = dot(&r, &z);
        let beta = next / rz;
        rz = next;
        for i in 0..n {
            p[i] = z[i] + beta * p[i];
        }
    }
    None
}

/// A node's sums: capacity J/K, capacity x temperature J, volume m^3, volume x conductivity.
type Sums = (f64, f64, f64, f64);

#[typetag::serde]
impl Stage for MpmHeat {
    fn info(&self) -> StageInfo {
        StageInfo::new("heat transfer")
            .effect("mpm_heat")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .fields(&[
                &TEMPERATURE_LO,
                &LATENT_HEAT,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &VOLUME_RATIO,
            ])
            .reads(&[&POSITION, &MASS, &OBJECT])
            .updates(&[
                &PHASE,
                &TEMPERATURE,
                &TEMPERATURE_LO,
                &LATENT_HEAT,
                &ICE_VOLUME,
                &ICE_VOLUME_LO,
                &VIRTUAL_WATER,
                &VIRTUAL_WATER_LO,
                &VOLUME_RATIO,
                &DEFORMATION_X,
                &DEFORMATION_Y,
                &DEFORMATION_Z,
            ])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(
            Self::PARAMS,
            "particles_per_cell",
            self.particles_per_cell as f64,
        );
        c.param(Self::PARAMS, "tolerance", self.tolerance);
        c.param(Self::PARAMS, "max_iterations", self.max_iterations as f64);
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        when_particles(ctx)
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let world = ctx.world();
        let objects = &world.objects;
        let dt = ctx.thermal_dt();
        // The plates' temperatures at the step's midpoint (a schedule changes them).
        let when = ctx.thermal_time() + 0.5 * dt;
        let (x, m, ph, ob) = (
            ctx.read(&POSITION)?.to_vec(),
            ctx.read(&MASS)?.to_vec(),
            ctx.read(&PHASE)?.to_vec(),
            ctx.read(&OBJECT)?.to_vec(),
        );
        let t: Vec<f64> = {
            let (hi, lo) = (ctx.read(&TEMPERATURE)?, ctx.read(&TEMPERATURE_LO)?);
            (0..x.len())
                .map(|p| compensated::value(hi[p], lo[p]))
                .collect()
        };
        let n = x.len();
        let props = |p: usize| -> Props {
            let mat = objects
                .get(ob[p] as usize)
                .or(objects.first())
                .map(|o| o.material.clone())
                .unwrap_or_default();
            Props {
                c_ice: mat.specific_heat as f64,
                k_ice: mat.conductivity as f64,
                tm: if ph[p] == ICE {
                    mat.melting_point as f64
                } else {
                    WATER_BIRTH_TEMPERATURE as f64
                },
                latent: mat.latent_heat as f64,
            }
        };
        let heat: Vec<(f64, f64, f64)> = (0..n)
            .map(|p| {
                let pr = props(p);
                let vol = rest_volume(m[p], ph[p], ice_density(objects, ob[p])) as f64;
                if ph[p] == ICE {
                    (m[p] as f64 * pr.c_ice, vol, pr.k_ice)
                } else {
                    (m[p] as f64 * C_WATER, vol, K_WATER)
                }
            })
            .collect();
        let vols: Vec<f32> = heat.iter().map(|h| h.1 as f32).collect();
        let dx = self.particles_per_cell * spacing(vols.iter().copied());
        let grid = Grid::over(world.domain.min, world.domain.max, dx);
        let st: Vec<Stencil> = x.par_iter().map(|&p| grid.stencil(p)).collect();
        let bins = Bins::build(&grid, &st);
        let sums: Vec<Sums> = bins.gather(&grid, &st, (0.0, 0.0, 0.0, 0.0), |a, p, w, _| {
            let (cap, vol, k) = heat[p];
            let w = w as f64;
            a.0 += w * cap;
            a.1 += w * cap * t[p];
            a.2 += w * vol;
            a.3 += w * vol * k;
        });
        let coords = bins.nodes();
        let cell = (dx as f64).powi(3);
        let (lo, hi) = bins.range;
        let filled = |i: usize| sums[i].2 / cell >= 0.5;
        // Unknowns: nodes with capacity.
        let mut unknown = vec![u32::MAX; sums.len()];
        let mut nodes = vec![];
        for (l, s) in sums.iter().enumerate() {
            if s.0 > 0.0 {
                unknown[l] = nodes.len() as u32;
                nodes.push(l);
            }
        }
        let cap: Vec<f64> = nodes.iter().map(|&l| sums[l].0).collect();
        let t0: Vec<f64> = nodes.iter().map(|&l| sums[l].1 / sums[l].0).collect();
        let k: Vec<f64> = nodes
            .iter()
            .map(|&l| {
                if sums[l].2 > 0.0 {
                    sums[l].3 / sums[l].2
                } else {
                    0.0
                }
            })
            .collect();
        let mut diag: Vec<f64> = cap.iter().map(|c| c / dt).collect();
        let mut b: Vec<f64> = cap.iter().zip(&t0).map(|(c, t)| c / dt * t).collect();
        let mut links = vec![];
        let air = &world.air;
        let h_air = air.coefficient as f64 * (dx as f64).powi(2);
        let half = 0.5 * dx;
        // The plane whose solid side holds `p`, `margin` (m) counted as solid.
        let plane_at = |p: Vec3, margin: f32| {
            world.planes.iter().find(|pl| {
                let inside = pl
                    .rect
                    .is_none_or(|(a, b)| p.x >= a.x && p.x <= b.x && p.z >= a.y && p.z <= b.y);
                inside
                    && match pl.facing {
                        Facing::Up => p.y < pl.height + margin,
                        Facing::Down => p.y > pl.height - margin,
                    }
            })
        };
        // Whether a node's neighbour at `p` is in the open air (not within half a cell of a
        // plane or the domain's walls).
        let open = |p: Vec3| -> bool {
            plane_at(p, half).is_none()
                && !(p.cmplt(world.domain.min + Vec3::splat(half)).any()
                    || p.cmpgt(world.domain.max - Vec3::splat(half)).any())
        };
        let (mut exposed_area, mut contact_area) = (0.0f64, 0.0f64);
        for (u, &l) in nodes.iter().enumerate() {
            let [i, j, kk] = coords[l];
            for axis in 0..3 {
                for dir in [-1i64, 1] {
                    let mut c = [i as i64, j as i64, kk as i64];
                    c[axis] += dir;
                    let inside = (0..3).all(|a| c[a] >= lo[a] as i64 && c[a] <= hi[a] as i64);
                    let nl =
                        inside.then(|| bins.local(c[0] as usize, c[1] as usize, c[2] as usize));
                    if let Some(nl) = nl {
                        let v = unknown[nl];
                        // Each pair once, from its lower end.
                        if v != u32::MAX && dir == 1 {
                            let (ka, kb) = (k[u], k[v as usize]);
                            let g = if ka + kb > 0.0 {
                                dx as f64 * 2.0 * ka * kb / (ka + kb)
                            } else {
                                0.0
                            };
                            if g > 0.0 {
                                links.push((u as u32, v, g));
                                diag[u] += g;
                                diag[v as usize] += g;
                            }
                        }
                    }
                    if !c.iter().all(|&q| q >= 0) {
                        continue;
                    }
                    let p = grid.node(c[0] as usize, c[1] as usize, c[2] as usize);
                    let face = (dx as f64).powi(2);
                    let here = grid.node(i, j, kk);
                    if open(p) && self.air && filled(l) && !nl.is_some_and(filled) {
                        diag[u] += h_air;
                        b[u] += h_air * air.temperature as f64;
                        exposed_area += face;
                    }
                    // Contact: from the lowest node layer not inside a plane with a
                    // temperature, through its face towards the plane. Its area is the face's
                    // times how full the node one further from the plane is (a node on the
                    // plane is half in the solid, and the water rests off it by part of a
                    // cell; at the domain's walls a node is half in the domain): the area
                    // under a layer counts whole.
                    let strict = 0.25 * dx;
                    if let (Some(pl), None) = (plane_at(p, -strict), plane_at(here, -strict)) {
                        if let Some(t) = pl.temperature_at(when) {
                            let h = pl.contact_coefficient as f64;
                            let up = [i as i64, j as i64, kk as i64];
                            let mut o = up;
                            o[axis] -= dir;
                            let full =
                                if (0..3).all(|a| o[a] >= lo[a] as i64 && o[a] <= hi[a] as i64) {
                                    sums[bins.local(o[0] as usize, o[1] as usize, o[2] as usize)].2
                                        / cell
                                } else {
                                    0.0
                                };
                            let a = face * (2.0 * sums[l].2 / cell).max(full).min(1.0);
                            diag[u] += h * a;
                            b[u] += h * a * t as f64;
                            contact_area += a;
                        }
                    }
                }
            }
        }
        let mut tn = t0.clone();
        let iterations = solve(
            &diag,
            &links,
            &b,
            &mut tn,
            self.tolerance,
            self.max_iterations,
        )
        .ok_or_else(|| {
            StageError::input(format!(
                "MpmHeat.max_iterations: the heat solve did not reach {:e} in {} iterations; raise max_iterations or the tolerance",
                self.tolerance, self.max_iterations
            ))
        })?;
        // The change of each node's temperature, back to the particles.
        let mut change = vec![0.0f64; sums.len()];
        for (u, &l) in nodes.iter().enumerate() {
            change[l] = tn[u] - t0[u];
        }
        let dq: Vec<f64> = (0..n)
            .into_par_iter()
            .with_min_len(256)
            .map(|p| {
                let s = &st[p];
                let mut d = 0.0f64;
                for c in 0..3 {
                    for bb in 0..3 {
                        for a in 0..3 {
                            let l = bins.local(s.base[0] + a, s.base[1] + bb, s.base[2] + c);
                            d += s.weight(a, bb, c) as f64 * change[l];
                        }
                    }
                }
                heat[p].0 * d
            })
            .collect();
        let mut absorbed = 0.0f64;
        let mut converted = 0.0f64;
        let (mut melted, mut frozen) = (0u64, 0u64);
        {
            let (mut phase, mut th, mut tl, mut lat) = (
                ctx.write(&PHASE)?,
                ctx.write(&TEMPERATURE)?,
                ctx.write(&TEMPERATURE_LO)?,
                ctx.write(&LATENT_HEAT)?,
            );
            let (mut iv, mut jr) = (ctx.write(&ICE_VOLUME)?, ctx.write(&VOLUME_RATIO)?);
            let (mut ivl, mut z, mut zl) = (
                ctx.write(&ICE_VOLUME_LO)?,
                ctx.write(&VIRTUAL_WATER)?,
                ctx.write(&VIRTUAL_WATER_LO)?,
            );
            let (mut fx, mut fy, mut fz) = (
                ctx.write(&DEFORMATION_X)?,
                ctx.write(&DEFORMATION_Y)?,
                ctx.write(&DEFORMATION_Z)?,
            );
            for p in 0..n {
                absorbed += dq[p];
                let before = Heat {
                    phase: phase[p],
                    t: t[p],
                    e: lat[p] as f64,
                };
                let (after, conv) = deposit(before, m[p] as f64, dq[p], &props(p));
                converted += conv;
                compensated::set(&mut th[p], &mut tl[p], after.t);
                lat[p] = after.e as f32;
                if after.phase != before.phase {
                    phase[p] = after.phase;
                    if after.phase == WATER {
                        melted += 1;
                        jr[p] = 1.0;
                    } else {
                        frozen += 1;
                        (fx[p], fy[p], fz[p]) = (Vec3::X, Vec3::Y, Vec3::Z);
                    }
                }
                // An ice particle's buffer as its melted share (the paper's virtual water):
                // ice `(1 - f) m / rho_ice`, water `f m / rho_w`, `f = e / (m L)`; the report's
                // ice volume falls as the ice melts, and its mass stays exact.
                let (mass, share) = (m[p] as f64, after.e / (m[p] as f64 * props(p).latent));
                let (vi, vw) = if after.phase == ICE {
                    (
                        (1.0 - share) * mass / ice_density(objects, ob[p]) as f64,
                        share * mass / crate::support::constants::RHO_WATER,
                    )
                } else {
                    (0.0, 0.0)
                };
                compensated::set(&mut iv[p], &mut ivl[p], vi);
                compensated::set(&mut z[p], &mut zl[p], vw);
            }
        }
        ctx.ledger_add(ENERGY_ABSORBED, absorbed);
        ctx.ledger_add(LATENT_CONVERTED, converted);
        ctx.record_sum("mpm_heat_iterations", iterations as f64);
        ctx.record_sum("mpm_melted", melted as f64);
        ctx.record_sum("mpm_frozen", frozen as f64);
        ctx.record_max("mpm_exposed_area_m2", exposed_area);
        ctx.record_max("mpm_contact_area_m2", contact_area);
        Ok(())
    }
}
