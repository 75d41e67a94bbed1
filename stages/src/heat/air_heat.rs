//! Heat from the surrounding air, IUDN10 style (docs/method.md, Heat): Newton exchange
//! `Q_a = h_air (T_air - T_a) A_exposed dt` with `A_exposed` = voxel face area x faces open to
//! air. Integrated exactly over the step (exponential approach to the air temperature, then
//! latent heat at the melting point), so it is stable at any step size. With a GPU
//! (`--backend auto|gpu`) it runs on the device mirrors: `shaders/newton_heat.wgsl` computes,
//! deposits and sums the heat per workgroup (f32, compensated temperatures), and the host
//! books the sums in f64.

#[cfg(feature = "gpu")]
use icemelt_framework::gpu::{groups, Gpu};
#[cfg(feature = "gpu")]
use icemelt_framework::wgpu;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::heat::latent::{deposit, ENERGY_ABSORBED};
use crate::heat::surface_distance::SurfaceDistances;
use crate::heat::surroundings::{self, Exchange, SURROUNDINGS};
use crate::setup::exposure::StaircaseNormals;
use crate::support::compensated;
#[cfg(feature = "gpu")]
use crate::support::device_tables::{material_table, numbered, opaque_zero};
use crate::support::fields::*;
use icemelt_framework::glam::IVec3;
use icemelt_framework::lattice::{FACES, NONE};

/// Newton heat exchange between the air and the exposed faces of ice particles.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AirHeat {
    /// Heat-transfer coefficient, W/(m^2 K); `None` takes the scene's `air.coefficient`.
    pub coefficient: Option<f32>,
    /// How a particle's exposed area is counted.
    pub area: AreaModel,
    /// Where the air's temperature acts: on the voxel faces (`Face`) or at the particle's
    /// centre (`Centre`, IUDN10).
    pub boundary: Boundary,
    /// The lattice's staircase normals, kept up to date between calls.
    #[serde(skip)]
    pub normals: StaircaseNormals,
    /// Where the objects' surfaces cross the exposed faces (`boundary: Surface`).
    #[serde(skip)]
    pub surface: SurfaceDistances,
}

/// The exposed area of an external particle.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum AreaModel {
    /// Voxel faces open to air x face area (IUDN10): a staircase over-counts a curved or
    /// slanted surface by up to sqrt(3) (1.5 on a sphere).
    Faces,
    /// Faces scaled by the staircase factor of the local surface normal, so a sphere or a
    /// rounded edge takes the heat of its smooth surface.
    #[default]
    Normal,
}

impl StageType for AirHeat {
    const NAME: &'static str = "AirHeat";
    const SUMMARY: &'static str =
        "warm air: Newton exchange on voxel faces exposed to air (IUDN10; docs/method.md, Heat)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new(
            "coefficient",
            "W/(m^2 K)",
            "h_air; None = the scene's air.coefficient",
        )
        .range(0.0, 1e6),
        ParamDoc::new(
            "area",
            "-",
            "Normal (faces corrected for the staircase) or Faces (IUDN10's face count)",
        ),
        ParamDoc::new(
            "boundary",
            "-",
            "Face (the air acts on the voxel faces, through the half cell), Surface (on the object's true surface, ghost-fluid distance; host only) or Centre (at the particle, IUDN10)",
        ),
    ];
}

/// Heat `Q` (J) a particle at `t` takes from air at `ta` over `dt`, with conductance `g = h A`
/// (W/K), heat capacity `mc` (J/K) and melting point `tm`, integrated exactly: the temperature
/// relaxes exponentially towards `ta` and stops at `tm`, where the rest is latent heat.
pub fn newton_heat(g: f64, mc: f64, t: f64, ta: f64, tm: f64, dt: f64) -> f64 {
    newton_heat_surface(g, g, mc, t, ta, tm, dt)
}

/// [`newton_heat`] with the conductance `g_below` while the particle is below its melting
/// point and `g_at` once it is at it: the boundary at the voxel's face, where heat reaching a
/// cold cell crosses its half cell ([`half_cell`]) but heat reaching a melting cell melts its
/// surface (at the melting point) directly.
pub fn newton_heat_surface(
    g_below: f64,
    g_at: f64,
    mc: f64,
    t: f64,
    ta: f64,
    tm: f64,
    dt: f64,
) -> f64 {
    if g_below <= 0.0 || g_at <= 0.0 || dt <= 0.0 {
        return 0.0;
    }
    if t >= tm && ta >= tm {
        return g_at * (ta - tm) * dt; // at the melting point: all latent
    }
    let tau = mc / g_below;
    if ta > tm && t < tm {
        // Time to reach the melting point.
        let t_star = tau * ((ta - t) / (ta - tm)).ln();
        if dt <= t_star {
            mc * (ta - t) * (1.0 - (-dt / tau).exp())
        } else {
            mc * (tm - t) + g_at * (ta - tm) * (dt - t_star)
        }
    } else {
        // Cooling or warming that stays on one side of the melting point.
        let target = if t > tm { tm.max(ta) } else { ta };
        mc * (target - t) * (1.0 - (-dt / tau).exp())
    }
}

/// The share of a film coefficient `h` (W/(m^2 K)) that reaches a cell's centre through half a
/// cell of ice (edge `dx`, m; conductivity `k`, W/(m K)): the two resistances in series,
/// `1 / (1 + h dx / (2 k))`. With it the surroundings act on the voxel's face, the true
/// surface, rather than at the particle's centre half a cell inside it (a second-order
/// boundary: a held face is the limit `h -> inf`, `2 k / dx`).
pub fn half_cell(h: f64, k: f64, dx: f64) -> f64 {
    depth_share(h, k, dx / 2.0)
}

/// The share of a film coefficient `h` that reaches a cell's centre through `depth` (m) of ice:
/// `1 / (1 + h depth / k)` ([`half_cell`] is `depth = dx / 2`).
pub fn depth_share(h: f64, k: f64, depth: f64) -> f64 {
    if k > 0.0 {
        1.0 / (1.0 + h * depth / k)
    } else {
        0.0
    }
}

/// Where the air's temperature acts.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Boundary {
    /// On the voxel's exposed faces, through the half cell ([`half_cell`]) while the particle
    /// is below its melting point: converges at second order in space.
    #[default]
    Face,
    /// At the particle's centre (IUDN10): half a cell inside the true surface, first order.
    Centre,
    /// On the object's true surface where its shape places it between the particle's centre
    /// and the open neighbour's (the ghost-fluid distance `theta dx`,
    /// [`surface_distance`](crate::heat::surface_distance)); on the voxel face where that is
    /// not known (meshes, ice that melted inwards or settled). Computed on the host.
    Surface,
}

/// The WGSL kernel of [`AirHeat`]'s device path.
#[cfg(feature = "gpu")]
const AIR_HEAT_WGSL: &str = concat!(
    include_str!("../support/shaders/common.wgsl"),
    include_str!("../support/shaders/lattice.wgsl"),
    include_str!("shaders/newton_heat.wgsl")
);

impl AirHeat {
    /// The share of the coefficient that reaches a cold particle's centre (1 at the centre).
    fn share(&self, h: f64, k: f64, dx: f64) -> f64 {
        match self.boundary {
            Boundary::Face | Boundary::Surface => half_cell(h, k, dx),
            Boundary::Centre => 1.0,
        }
    }

    /// The device path: one kernel computes, deposits and sums the heat on the device
    /// mirrors (f32 with compensated temperatures); the host books the per-workgroup sums in
    /// f64. Returns the heat taken, J.
    #[cfg(feature = "gpu")]
    fn run_device(
        &self,
        ctx: &StageCtx<'_>,
        gpu: &Gpu,
        [hf, half]: [f64; 2],
        ta: f64,
        dt: f64,
    ) -> Result<f64, StageError> {
        let n = ctx.len();
        let dims = ctx.lattice()?.expect("checked by the caller").dims;
        let wg = groups(n, 64);
        let mut params: Vec<u8> = vec![];
        for v in [ta as f32, dt as f32, hf as f32] {
            params.extend_from_slice(&v.to_le_bytes());
        }
        for v in [
            n as u32,
            dims[0],
            dims[1],
            dims[2],
            (self.area == AreaModel::Normal) as u32,
        ] {
            params.extend_from_slice(&v.to_le_bytes());
        }
        // h dx / 2 (W/(m K)), then the padding to the uniform's 48 bytes.
        for v in [half as f32, 0.0, 0.0, 0.0] {
            params.extend_from_slice(&v.to_le_bytes());
        }
        let uniform = ctx.upload("air_heat params", &params, wgpu::BufferUsages::UNIFORM)?;
        let materials = ctx.upload(
            "materials",
            &material_table(ctx.world()),
            wgpu::BufferUsages::STORAGE,
        )?;
        let (cells, lattice) = ctx.device_structure()?;
        let partial = gpu.storage("air_heat partial sums", wg as u64 * 4);
        let opaque = opaque_zero(ctx)?;
        let pipeline = gpu.pipeline("air_heat", AIR_HEAT_WGSL, "main")?;
        let group = gpu.bind(
            "air_heat",
            &pipeline,
            &[
                numbered(vec![
                    uniform.as_entire_binding(),
                    ctx.device_binding(AIR_FACES.name)?,
                    ctx.device_binding(MASS.name)?,
                    ctx.device_binding(OBJECT.name)?,
                    ctx.device_binding(PHASE.name)?,
                    ctx.device_binding(TEMPERATURE.name)?,
                    ctx.device_binding(TEMPERATURE_LO.name)?,
                    ctx.device_binding(LATENT_HEAT.name)?,
                    materials.as_entire_binding(),
                    cells.as_entire_binding(),
                    lattice.as_entire_binding(),
                    partial.as_entire_binding(),
                ]),
                vec![(63, opaque.as_entire_binding())],
            ]
            .concat(),
        )?;
        gpu.dispatch("air_heat", &[(&pipeline, &group, wg)])?;
        let sums = ctx.read_back(&[(&partial, wg as u64 * 4)])?;
        Ok(icemelt_framework::bytemuck::cast_slice::<u8, f32>(&sums[0])
            .iter()
            .map(|&q| q as f64)
            .sum())
    }
}

#[typetag::serde]
impl Stage for AirHeat {
    fn bytes_per_cell(&self) -> u64 {
        // The staircase normals: one gradient per cell of their bricks.
        12
    }

    fn info(&self) -> StageInfo {
        let info = StageInfo::new("heat transfer").requires(
            crate::setup::voxelize::LATTICE,
            crate::setup::voxelize::LATTICE_HINT,
        );
        // The true surface's depths are the host's.
        let info = if self.boundary == Boundary::Surface {
            info
        } else {
            info.gpu()
        };
        info.effect("air")
            .rate(Rate::Substep)
            .read_key(Key::Particles)
            .reads(&[&AIR_FACES, &MASS, &OBJECT, &PHASE])
            .updates(&[&TEMPERATURE, &TEMPERATURE_LO, &LATENT_HEAT])
            .read_key(Key::resource(SURROUNDINGS))
            .write_key(Key::resource(SURROUNDINGS))
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        if let Some(h) = self.coefficient {
            c.param(Self::PARAMS, "coefficient", h as f64);
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        let h = self.coefficient.unwrap_or(ctx.world().air.coefficient);
        if h <= 0.0 || ctx.is_empty() {
            Activity::Skip("no air exchange (coefficient 0 or no particles)")
        } else {
            Activity::Run
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let scene = ctx.world();
        let h = self.coefficient.unwrap_or(scene.air.coefficient) as f64;
        let ta = scene.air.temperature as f64;
        let dt = ctx.thermal_dt();
        let dx = {
            let lat = ctx.lattice()?.ok_or_else(|| {
                StageError::Other("AirHeat needs the ice lattice (Voxelize)".into())
            })?;
            lat.spacing as f64
        };
        let face = dx * dx;
        if ctx.is_empty() {
            return Ok(());
        }
        #[cfg(feature = "gpu")]
        if let Some(gpu) = ctx.gpu() {
            let half = match self.boundary {
                Boundary::Face | Boundary::Surface => h * dx / 2.0,
                Boundary::Centre => 0.0,
            };
            let total = self.run_device(ctx, gpu, [h * face, half], ta, dt)?;
            ctx.ledger_add(ENERGY_ABSORBED, total);
            return Ok(());
        }
        let objects = &scene.objects;
        let factor: Vec<f64> = {
            let lat = ctx.lattice()?.expect("checked above");
            let faces_col = ctx.read(&AIR_FACES)?;
            let faces: &[u32] = &faces_col;
            let cells = ctx.cell_indices()?;
            if self.area == AreaModel::Normal {
                self.normals.update(lat);
                let exposed: Vec<u32> = (0..cells.len())
                    .filter(|&p| faces[p] > 0)
                    .map(|p| cells[p])
                    .collect();
                self.normals.prepare(lat, &exposed);
            }
            let normals = &self.normals;
            (0..ctx.len())
                .into_par_iter()
                .map(|p| match (self.area, faces[p], cells[p]) {
                    (AreaModel::Normal, f, l) if f > 0 && l != NONE => {
                        normals.factor(lat.coords(l))
                    }
                    _ => 1.0,
                })
                .collect()
        };
        // Boundary `Surface`: per exposed particle, the mean share of the film that reaches
        // its centre through its open faces, each from its own depth theta dx to the object's
        // surface (none elsewhere).
        let shares: Vec<f64> = if self.boundary == Boundary::Surface {
            let lat = ctx.lattice()?.expect("checked above");
            let (faces_col, object_col) = (ctx.read(&AIR_FACES)?, ctx.read(&OBJECT)?);
            let (faces, object): (&[u32], &[u32]) = (&faces_col, &object_col);
            let cells = ctx.cell_indices()?;
            let asked: Vec<(IVec3, usize)> = (0..cells.len())
                .filter(|&p| faces[p] > 0 && cells[p] != NONE)
                .map(|p| (lat.coords(cells[p]), object[p] as usize))
                .collect();
            self.surface.prepare(lat, objects, &asked);
            let surface = &self.surface;
            (0..cells.len())
                .into_par_iter()
                .map(|p| {
                    if faces[p] == 0 || cells[p] == NONE {
                        return f64::NAN;
                    }
                    let c = lat.coords(cells[p]);
                    let hf = h * factor[p];
                    let k = objects[object[p] as usize].material.conductivity as f64;
                    let (mut sum, mut n) = (0.0, 0u32);
                    for (i, d) in FACES.iter().enumerate() {
                        if !lat.occupied(c + *d) {
                            sum += depth_share(hf, k, surface.theta(c, i) as f64 * dx);
                            n += 1;
                        }
                    }
                    if n > 0 {
                        sum / n as f64
                    } else {
                        f64::NAN
                    }
                })
                .collect()
        } else {
            vec![]
        };
        let (total, exchanges): (f64, Vec<Exchange>) = {
            let (faces_col, mass_col) = (ctx.read(&AIR_FACES)?, ctx.read(&MASS)?);
            let (object_col, phase_col) = (ctx.read(&OBJECT)?, ctx.read(&PHASE)?);
            let (faces, mass, object, phase) = (&*faces_col, &*mass_col, &*object_col, &*phase_col);
            let mut temp = ctx.write(&TEMPERATURE)?;
            let mut temp_lo = ctx.write(&TEMPERATURE_LO)?;
            let mut latent = ctx.write(&LATENT_HEAT)?;
            let chunk = 4096;
            let partial: Vec<(f64, Vec<Exchange>)> = (
                temp.par_chunks_mut(chunk),
                temp_lo.par_chunks_mut(chunk),
                latent.par_chunks_mut(chunk),
            )
                .into_par_iter()
                .enumerate()
                .map(|(ci, (ts, tls, es))| {
                    let mut sum = 0.0;
                    let mut booked = vec![];
                    for (k, ((t, tl), e)) in ts
                        .iter_mut()
                        .zip(tls.iter_mut())
                        .zip(es.iter_mut())
                        .enumerate()
                    {
                        let p = ci * chunk + k;
                        if phase[p] != ICE || faces[p] == 0 {
                            continue;
                        }
                        let mat = &objects[object[p] as usize].material;
                        let m = mass[p] as f64;
                        let c = mat.specific_heat as f64;
                        let tm = mat.melting_point as f64;
                        // The film acts over the true area (the staircase's, scaled by the
                        // factor), the half cell over the voxel faces, in series.
                        let g = h * face * faces[p] as f64 * factor[p];
                        let below = match shares.get(p).filter(|s| !s.is_nan()) {
                            Some(share) => g * share,
                            None => g * self.share(h * factor[p], mat.conductivity as f64, dx),
                        };
                        let tt = compensated::value(*t, *tl);
                        let q = newton_heat_surface(below, g, m * c, tt, ta, tm, dt);
                        deposit(q, m, c, tm, t, tl, e);
                        sum += q;
                        booked.push(Exchange {
                            particle: p as u32,
                            g_below: below,
                            g_at: g,
                            temperature: ta,
                            heat: q,
                        });
                    }
                    (sum, booked)
                })
                .collect();
            let total = partial.iter().map(|(q, _)| q).sum();
            (total, partial.into_iter().flat_map(|(_, b)| b).collect())
        };
        ctx.ledger_add(ENERGY_ABSORBED, total);
        surroundings::book(ctx, exchanges)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exact_integration_matches_the_exponential_and_stays_bounded() {
        // Lumped body: T(t) = Ta + (T0 - Ta) exp(-t/tau).
        let (g, mc, t0, ta, tm) = (0.01, 1.0, 250.0, 260.0, 273.15);
        let q = newton_heat(g, mc, t0, ta, tm, 50.0);
        let expect = mc * (ta - t0) * (1.0 - (-50.0f64 * g / mc).exp());
        assert!((q - expect).abs() < 1e-12);
        // A huge step never overshoots the air temperature.
        assert!((newton_heat(g, mc, t0, ta, tm, 1e9) - mc * (ta - t0)).abs() < 1e-9);
        // Crossing the melting point: sensible part then latent part.
        let q = newton_heat(g, mc, 263.15, 293.15, tm, 1e4);
        let t_star = mc / g * ((293.15f64 - 263.15) / (293.15 - tm)).ln();
        assert!((q - (mc * 10.0 + g * 20.0 * (1e4 - t_star))).abs() < 1e-9);
    }
}
