//! Water-water motion by SPH (docs/method.md, Water particles; IUDN10 builds on Mueller et al. 2003): poly6
//! density, a weakly compressible pressure `p = c_s^2 (rho - rho_0)` (no tension), the spiky
//! pressure gradient and the viscosity Laplacian; gravity; the acceleration that interaction
//! stages left in `external_acceleration`; collisions with floors, tables, ceilings, the domain
//! walls and the ice voxels (ice is static, as in the paper). Symplectic Euler with adaptive
//! substeps limited by CFL and by the largest acceleration; the count is in the report.

use icemelt_framework::glam::{BVec4A, Mat4, Vec3, Vec4};
use icemelt_framework::lattice::FACES;
use icemelt_framework::scene::Facing;
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::constants::RHO_WATER;
use crate::device_tables::{kernel, DeviceGrid, GRID_KERNELS};
use crate::fields::*;
use crate::neighbours::{splat3, Columns, Grid};
use icemelt_framework::gpu::{groups, Gpu};
use icemelt_framework::wgpu;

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
    /// The pressure model: `DivergenceFree(...)` (incompressible, [`crate::dfsph`], the
    /// default) or `WeaklyCompressible` (the state law above; IUDN10's baseline).
    pub pressure: Pressure,
    /// The divergence-free solver's ice boundary samples, kept between steps (a cache).
    #[serde(skip)]
    pub(crate) ice: crate::dfsph::IceBoundary,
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
        ParamDoc {
            name: "support",
            unit: "-",
            doc: "support radius / particle spacing, [1, 4]",
        },
        ParamDoc {
            name: "sound_speed",
            unit: "m/s",
            doc: "c_s of the pressure law, (0, 100]",
        },
        ParamDoc {
            name: "viscosity",
            unit: "Pa s",
            doc: "viscosity coefficient, [0, 10]",
        },
        ParamDoc {
            name: "cfl",
            unit: "-",
            doc: "CFL number, (0, 1]",
        },
        ParamDoc {
            name: "max_substeps",
            unit: "-",
            doc: "most substeps per call, 1..=1e6",
        },
        ParamDoc {
            name: "restitution",
            unit: "-",
            doc: "normal velocity kept at a collision, [0, 1]",
        },
        ParamDoc {
            name: "pressure",
            unit: "-",
            doc: "WeaklyCompressible, or DivergenceFree((density_tolerance: 1e-3, divergence_tolerance: 1e-2, max_iterations: 100, kinematic_viscosity: 1e-4 m^2/s, surface_tension: 0.1, adhesion: 0.01, xsph: 0)) (incompressible)",
        },
    ];
}

/// The WGSL kernels of [`SphFluid`]'s device path.
const SPH_WGSL: &str = concat!(
    include_str!("shaders/grid.wgsl"),
    include_str!("shaders/sph.wgsl"),
    include_str!("shaders/water_shared.wgsl")
);

/// Bindings each kernel of `shaders/sph.wgsl` uses (the grid's come from [`GRID_KERNELS`]).
const SPH_KERNELS: [(&str, &[u32]); 6] = [
    ("gather", &[0, 1, 2, 3, 4, 5, 8, 9, 11]),
    ("clear_maxima", &[17]),
    ("densities", &[0, 8, 12, 30, 34, 35]),
    ("forces", &[0, 8, 9, 10, 11, 12, 17, 30, 34, 35]),
    ("integrate", &[0, 8, 9, 10, 18, 19, 20]),
    ("scatter_back", &[0, 1, 2, 3, 6, 7, 8, 9, 12, 13]),
];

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

    /// The device path: the CPU's substep loop in WGSL over the device mirrors; each substep
    /// reads back only the speed and acceleration maxima (8 bytes) to choose its length.
    /// Returns the substeps taken.
    fn run_device(&self, ctx: &StageCtx<'_>, gpu: &Gpu) -> Result<(u32, f32), StageError> {
        let scene = ctx.scene();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
        let water = water_indices(&ctx.read::<u32>(PHASE.name)?);
        let nw = water.len();
        let spacing = {
            let m = ctx.read::<f32>(MASS.name)?;
            water_spacing(water.iter().map(|&i| m[i as usize]))
        };
        let h = self.support * spacing;
        let (lo, hi) = (scene.domain.min, scene.domain.max);
        let dt_total = ctx.dt() as f32;
        let pi = std::f32::consts::PI;
        let f = |v: f32| v.to_le_bytes();
        let u = |v: u32| v.to_le_bytes();
        let v3 = |v: Vec3| [f(v.x), f(v.y), f(v.z)].concat();
        let params: Vec<u8> = [
            v3(lo),
            f(h).to_vec(),
            v3(hi),
            f(0.5 * spacing).to_vec(),
            v3(scene.gravity),
            f(0.0).to_vec(),
            [u(0), u(0), u(0), u(nw as u32)].concat(),
            [
                u(lat.dims[0]),
                u(lat.dims[1]),
                u(lat.dims[2]),
                u(scene.planes.len() as u32),
            ]
            .concat(),
            v3(lat.origin),
            f(lat.spacing).to_vec(),
            [
                f(self.sound_speed * self.sound_speed),
                f(rest_density(self.support)),
                f(self.viscosity),
                f(self.restitution),
            ]
            .concat(),
            [
                f(-45.0 / (pi * h.powi(6))),
                f(45.0 / (pi * h.powi(6))),
                f(315.0 / (64.0 * pi * h.powi(9))),
                u(0),
            ]
            .concat(),
            [f(dt_total), u(0), u(0), u(0)].concat(),
        ]
        .concat();
        let planes = crate::device_tables::plane_table(scene);
        let storage = wgpu::BufferUsages::STORAGE;
        let uniform = ctx.upload("sph params", &params, wgpu::BufferUsages::UNIFORM)?;
        let water_buf = ctx.upload(
            "water",
            icemelt_framework::bytemuck::cast_slice(&water),
            storage,
        )?;
        let planes_buf = ctx.upload(
            "planes",
            icemelt_framework::bytemuck::cast_slice(&planes),
            storage,
        )?;
        let step_dt = ctx.upload("sph dt", &[0u8; 16], wgpu::BufferUsages::UNIFORM)?;
        let scratch = |label: &str, bytes: u64| gpu.storage(label, bytes);
        let n = nw as u64;
        let (xw, vw, aw, ew) = (
            scratch("xw", n * 16),
            scratch("vw", n * 16),
            scratch("aw", n * 16),
            scratch("ew", n * 16),
        );
        let rho = scratch("rho", n * 4);
        let grid = DeviceGrid::new(ctx, gpu, lo, hi, h, nw)?;
        let maxima = scratch("maxima", 8);
        let (_, lattice) = ctx.device_structure()?;
        let mut all: Vec<(u32, wgpu::BindingResource<'_>)> = vec![
            (0, uniform.as_entire_binding()),
            (1, water_buf.as_entire_binding()),
            (2, ctx.device_binding(POSITION.name)?),
            (3, ctx.device_binding(VELOCITY.name)?),
            (4, ctx.device_binding(MASS.name)?),
            (5, ctx.device_binding(EXTERNAL_ACCEL.name)?),
            (6, ctx.device_binding(DENSITY.name)?),
            (7, ctx.device_binding(AGE.name)?),
            (8, xw.as_entire_binding()),
            (9, vw.as_entire_binding()),
            (10, aw.as_entire_binding()),
            (11, ew.as_entire_binding()),
            (12, rho.as_entire_binding()),
            (13, ctx.device_binding(PRESSURE.name)?),
            (17, maxima.as_entire_binding()),
            (18, planes_buf.as_entire_binding()),
            (19, lattice.as_entire_binding()),
            (20, step_dt.as_entire_binding()),
            (31, xw.as_entire_binding()),
        ];
        all.extend(grid.bindings());
        let fail = |e: icemelt_framework::gpu::GpuError| StageError::Other(e.to_string());
        let kernels = SPH_KERNELS
            .iter()
            .chain(&GRID_KERNELS)
            .map(|(entry, used)| kernel(gpu, "sph", SPH_WGSL, entry, used, &all))
            .collect::<Result<Vec<_>, _>>()?;
        let k = |name: &str| {
            let i = SPH_KERNELS
                .iter()
                .chain(&GRID_KERNELS)
                .position(|(e, _)| *e == name)
                .expect("kernel");
            (&kernels[i].0, &kernels[i].1)
        };
        let per_particle = groups(nw, 64);
        let pass = |name: &str, wg: u32| {
            let (p, g) = k(name);
            (p, g, wg)
        };
        let mut neighbours_and_forces = vec![pass("clear_maxima", 1)];
        for ((name, _), wg) in GRID_KERNELS.iter().zip(grid.workgroups()) {
            neighbours_and_forces.push(pass(name, wg));
        }
        neighbours_and_forces.push(pass("densities", per_particle));
        neighbours_and_forces.push(pass("forces", per_particle));
        let mut first = vec![pass("gather", per_particle)];
        first.extend_from_slice(&neighbours_and_forces);
        gpu.dispatch("sph", &first).map_err(fail)?;
        let (mut t, mut steps, mut fastest) = (0.0f32, 0u32, 0.0f32);
        loop {
            let m = ctx.read_back(&[(&maxima, 8)])?;
            let m: &[u32] = icemelt_framework::bytemuck::cast_slice(&m[0]);
            let (vmax, amax) = (f32::from_bits(m[0]), f32::from_bits(m[1]));
            fastest = fastest.max(vmax);
            let dt = self.substep(h, vmax, amax).min(dt_total - t);
            if dt <= 0.0 || !dt.is_finite() || t >= dt_total {
                break;
            }
            steps += 1;
            if steps > self.max_substeps {
                return Err(self.too_many_substeps(dt_total, vmax));
            }
            gpu.queue.write_buffer(&step_dt, 0, &f(dt));
            t += dt;
            let mut passes = vec![pass("integrate", per_particle)];
            if t < dt_total {
                passes.extend_from_slice(&neighbours_and_forces);
            }
            gpu.dispatch("sph", &passes).map_err(fail)?;
            if t >= dt_total {
                break;
            }
        }
        gpu.dispatch("sph", &[pass("scatter_back", per_particle)])
            .map_err(fail)?;
        Ok((steps, fastest))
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
            .reads(&[PHASE.name, MASS.name, EXTERNAL_ACCEL.name])
            .updates(&[POSITION.name, VELOCITY.name, AGE.name, DENSITY.name])
            .writes(&[PRESSURE.name])
            .fields(&[
                PHASE,
                MASS,
                EXTERNAL_ACCEL,
                POSITION,
                VELOCITY,
                AGE,
                DENSITY,
                PRESSURE,
            ])
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.range("support", self.support as f64, 1.0, 4.0, "-");
        c.range("sound_speed", self.sound_speed as f64, 1e-6, 100.0, "m/s");
        c.range("viscosity", self.viscosity as f64, 0.0, 10.0, "Pa s");
        c.range("cfl", self.cfl as f64, 1e-6, 1.0, "-");
        c.range("max_substeps", self.max_substeps as f64, 1.0, 1e6, "-");
        c.range("restitution", self.restitution as f64, 0.0, 1.0, "-");
        if let Pressure::DivergenceFree(d) = &self.pressure {
            c.range(
                "pressure.DivergenceFree.density_tolerance",
                d.density_tolerance as f64,
                1e-6,
                0.1,
                "-",
            );
            c.range(
                "pressure.DivergenceFree.divergence_tolerance",
                d.divergence_tolerance as f64,
                1e-6,
                1.0,
                "-",
            );
            c.range(
                "pressure.DivergenceFree.max_iterations",
                d.max_iterations as f64,
                2.0,
                1e5,
                "-",
            );
            c.range(
                "pressure.DivergenceFree.kinematic_viscosity",
                d.kinematic_viscosity as f64,
                0.0,
                1.0,
                "m^2/s",
            );
            c.range(
                "pressure.DivergenceFree.surface_tension",
                d.surface_tension as f64,
                0.0,
                10.0,
                "m^4/(kg s^2)",
            );
            c.range("pressure.DivergenceFree.xsph", d.xsph as f64, 0.0, 1.0, "-");
            c.range(
                "pressure.DivergenceFree.adhesion",
                d.adhesion as f64,
                0.0,
                10.0,
                "m^4/(kg s^2)",
            );
        }
        c.finish()
    }

    fn activity(&self, ctx: &StageCtx<'_>) -> Activity {
        match ctx.read::<u32>(PHASE.name) {
            Ok(ph) if !ph.contains(&WATER) => Activity::Skip("no water particles"),
            _ => Activity::Run,
        }
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        if let Pressure::DivergenceFree(d) = &self.pressure {
            let mut ice = std::mem::take(&mut self.ice);
            let d = d.clone();
            let result = if ctx.gpu().is_some() {
                crate::dfsph_device::run(self, &d, &mut ice, ctx)
            } else {
                crate::dfsph::run(self, &d, &mut ice, ctx)
            };
            self.ice = ice;
            return result;
        }
        if let Some(gpu) = ctx.gpu() {
            let (steps, fastest) = self.run_device(ctx, gpu)?;
            record_substeps(ctx, steps, fastest);
            return Ok(());
        }
        let scene = ctx.scene();
        let lat = ctx
            .lattice()?
            .ok_or_else(|| StageError::Other("SphFluid needs the ice lattice".into()))?;
        let (lo, hi) = (scene.domain.min, scene.domain.max);
        let water: Vec<usize> = water_indices(&ctx.read::<u32>(PHASE.name)?)
            .into_iter()
            .map(|i| i as usize)
            .collect();
        let nw = water.len();
        // `slots.ids[k]`: the frame's water index of the particle now at slot k (slots are
        // re-sorted by grid cell every substep so that neighbour queries read contiguous memory).
        let mut slots = {
            let (p, u, m, e) = (
                ctx.read::<Vec3>(POSITION.name)?,
                ctx.read::<Vec3>(VELOCITY.name)?,
                ctx.read::<f32>(MASS.name)?,
                ctx.read::<Vec3>(EXTERNAL_ACCEL.name)?,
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
            let mut p = ctx.write::<Vec3>(POSITION.name)?;
            let mut u = ctx.write::<Vec3>(VELOCITY.name)?;
            let mut r = ctx.write::<f32>(DENSITY.name)?;
            let mut pr = ctx.write::<f32>(PRESSURE.name)?;
            let mut age = ctx.write::<f32>(AGE.name)?;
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

/// What a water particle collides with: floors, tables and ceilings, the ice voxels and the
/// domain walls.
pub(crate) struct Walls<'a> {
    pub(crate) planes: &'a [icemelt_framework::scene::Plane],
    pub(crate) lattice: &'a icemelt_framework::lattice::Lattice,
    /// Lowest corner of the domain, m.
    pub(crate) lo: Vec3,
    /// Highest corner of the domain, m.
    pub(crate) hi: Vec3,
    /// Particle radius, m.
    pub(crate) radius: f32,
    /// Fraction of the normal velocity kept.
    pub(crate) restitution: f32,
}

impl Walls<'_> {
    /// A particle moving from `x0` to `xi` with velocity `vi`, after the collisions: the
    /// corrected position and velocity.
    pub(crate) fn collide(&self, x0: Vec3, mut xi: Vec3, mut vi: Vec3) -> (Vec3, Vec3) {
        let (radius, lat, e) = (self.radius, self.lattice, self.restitution);
        for p in self.planes {
            let inside = p
                .rect
                .is_none_or(|(a, b)| xi.x >= a.x && xi.x <= b.x && xi.z >= a.y && xi.z <= b.y);
            if !inside {
                continue;
            }
            match p.facing {
                Facing::Up if x0.y >= p.height - radius && xi.y < p.height + radius => {
                    xi.y = p.height + radius;
                    vi.y = -e * vi.y.min(0.0);
                }
                Facing::Down if x0.y <= p.height + radius && xi.y > p.height - radius => {
                    xi.y = p.height - radius;
                    vi.y = -e * vi.y.max(0.0);
                }
                _ => {}
            }
        }
        // Ice voxels: a particle that ends inside one leaves through its nearest open face.
        let c = lat.cell_of_point(xi);
        if lat.occupied(c) {
            let local = (xi - lat.centre(c)) / lat.spacing;
            let mut best: Option<(f32, icemelt_framework::glam::IVec3)> = None;
            for d in FACES {
                if lat.occupied(c + d) {
                    continue;
                }
                let depth = 0.5 - local.dot(d.as_vec3());
                if best.is_none_or(|(b, _)| depth < b) {
                    best = Some((depth, d));
                }
            }
            if let Some((depth, d)) = best {
                let n = d.as_vec3();
                xi += n * (depth * lat.spacing + 1e-4 * lat.spacing);
                let vn = vi.dot(n);
                if vn < 0.0 {
                    vi -= (1.0 + e) * vn * n;
                }
            }
        }
        for k in 0..3 {
            if xi[k] < self.lo[k] + radius {
                xi[k] = self.lo[k] + radius;
                vi[k] = -e * vi[k].min(0.0);
            } else if xi[k] > self.hi[k] - radius {
                xi[k] = self.hi[k] - radius;
                vi[k] = -e * vi[k].max(0.0);
            }
        }
        (xi, vi)
    }
}

/// What one particle contributes to its neighbours' SPH forces, as two 4-lane vectors (the
/// force pass loads four partners' records and transposes them).
struct Neighbour {
    /// Position, m (x, y, z), and pressure c_s^2 max(rho - rho_0, 0), Pa (w).
    xp: Vec4,
    /// Velocity, m/s (x, y, z), and volume m / rho, m^3 (w).
    vv: Vec4,
}

impl Neighbour {
    /// The record of a particle at `x` (m) with pressure `p` (Pa), velocity `v` (m/s) and
    /// volume `vol` (m^3).
    fn new(x: Vec3, p: f32, v: Vec3, vol: f32) -> Neighbour {
        Neighbour {
            xp: x.extend(p),
            vv: v.extend(vol),
        }
    }
}

/// For each 4-bit lane mask, its set lanes in order (then padding): the density pass appends
/// the candidates within h of a group of four with one 4-wide store.
const PACKED_LANES: [[u32; 4]; 16] = {
    let mut table = [[0u32; 4]; 16];
    let mut mask = 0;
    while mask < 16 {
        let (mut lane, mut n) = (0, 0);
        while lane < 4 {
            if mask & (1 << lane) != 0 {
                table[mask][n] = lane as u32;
                n += 1;
            }
            lane += 1;
        }
        mask += 1;
    }
    table
};

/// Particles per task of the pair passes.
const PAIR_CHUNK: usize = 256;

/// Visits every pair of particles within `h` once, from the lower of its two slots in the
/// grid's sorted order, and adds what the pair gives to both particles: half the distance
/// computations of a per-particle gather.
///
/// The tasks are fixed runs of [`PAIR_CHUNK`] slots. Sorted by cell (x fastest, z slowest),
/// the partners above a slot lie less than one z-layer of cells after it, so each task adds
/// into a buffer of its own that spans its slots and that reach; the buffers are then summed
/// slot by slot in task order, so the sums are the same on any thread count.
#[derive(Default)]
struct HalfPairs {
    /// One per task.
    tasks: Vec<PairTask>,
}

/// One task's partner lists and partial sums.
#[derive(Default)]
struct PairTask {
    /// First slot of the task.
    first: usize,
    /// The partners (slots above the particle's, within h) of each particle, one after another.
    flat: Vec<u32>,
    /// End of each particle's list in `flat`.
    ends: Vec<u32>,
    /// Partial densities of slots `first ..`.
    rho: Vec<f32>,
    /// Partial pressure and viscosity sums of slots `first ..`.
    forces: Vec<[Vec3; 2]>,
}

impl HalfPairs {
    /// Unscaled poly6 sums `sum_j m_j (h^2 - r_ij^2)^3` (self included) into `rho`, and the
    /// partner lists that [`HalfPairs::forces`] then reads. `x` must be in the grid's order.
    fn densities(
        &mut self,
        grid: &Grid,
        (x, columns): (&[Vec3], &Columns),
        mass: &[f32],
        h: f32,
        rho: &mut [f32],
    ) {
        let n = x.len();
        self.tasks
            .resize_with(n.div_ceil(PAIR_CHUNK), PairTask::default);
        self.tasks.par_iter_mut().enumerate().for_each(|(t, task)| {
            let slots = t * PAIR_CHUNK..((t + 1) * PAIR_CHUNK).min(n);
            task.densities(slots, grid, (x, columns), mass, h)
        });
        rho.fill(0.0);
        gather_partials(rho, &self.tasks, |t| &t.rho, |a, b| *a += b);
    }

    /// Per slot, the unscaled sums `sum_j V_j (p_i + p_j) (h - r)^2 r_hat_ij` (pressure) and
    /// `sum_j V_j (h - r) (v_j - v_i)` (viscosity) over the partners found by the last
    /// [`HalfPairs::densities`].
    fn forces(&mut self, me: &[Neighbour], h: f32) -> Vec<[Vec3; 2]> {
        self.tasks
            .par_iter_mut()
            .for_each(|task| task.forces(me, h));
        let mut out = vec![[Vec3::ZERO; 2]; me.len()];
        gather_partials(
            &mut out,
            &self.tasks,
            |t| &t.forces,
            |a, b| {
                a[0] += b[0];
                a[1] += b[1];
            },
        );
        out
    }
}

impl PairTask {
    /// [`HalfPairs::densities`] for the particles in `slots` (kept out of line, as is
    /// [`PairTask::forces`], so that profiles name the two passes).
    #[inline(never)]
    fn densities(
        &mut self,
        slots: std::ops::Range<usize>,
        grid: &Grid,
        (x, columns): (&[Vec3], &Columns),
        mass: &[f32],
        h: f32,
    ) {
        let h2 = h * h;
        let first = slots.start;
        self.first = first;
        self.ends.clear();
        self.rho.clear();
        // Three slots of slack: a last group of four may reach past the task's reach.
        self.rho
            .resize(grid.reach(x[slots.end - 1]) - first + 3, 0.0);
        let (h2v, zero, n) = (Vec4::splat(h2), Vec4::ZERO, x.len());
        let lane = Vec4::new(0.0, 1.0, 2.0, 3.0);
        let mut k = 0usize;
        for i in slots {
            let (xi, mi) = (x[i], mass[i]);
            let rows = grid.rows(xi).map(|r| r.start.max(i + 1)..r.end);
            let most = k + rows.iter().map(|r| r.len()).sum::<usize>();
            if self.flat.len() < most + 4 {
                self.flat.resize(most + 1024, 0);
            }
            let (centre, miv) = (splat3(xi), Vec4::splat(mi));
            // Four candidates at a time (a short last group masked): the partner's density
            // gets its term in place, the particle's own sum is kept in four lanes (added up
            // in a fixed order below).
            let mut lanes = Vec4::ZERO;
            let mut s = mi * (h2 * h2 * h2);
            let (rho, flat) = (&mut self.rho[..], &mut self.flat[..]);
            for run in rows.into_iter().filter(|r| !r.is_empty()) {
                let mut j = run.start;
                while j < run.end && j + 4 <= n {
                    let [dx, dy, dz] = columns.offsets4(j, centre);
                    let r2 = dx * dx + dy * dy + dz * dz;
                    let inside = lane.cmplt(Vec4::splat((run.end - j) as f32));
                    // Poly6 is exactly zero beyond h: every candidate is summed, and kept in
                    // the list only when within h (stored always, counted only when kept).
                    let q = Vec4::select(inside, (h2v - r2).max(zero), zero);
                    let w = q * q * q;
                    lanes += Vec4::from_slice(&mass[j..j + 4]) * w;
                    let o = &mut rho[j - first..j - first + 4];
                    (Vec4::from_slice(o) + miv * w).write_to_slice(o);
                    let within = (r2.cmplt(h2v) & inside).bitmask();
                    let picked = &PACKED_LANES[within as usize];
                    for (f, &l) in flat[k..k + 4].iter_mut().zip(picked) {
                        *f = j as u32 + l;
                    }
                    k += within.count_ones() as usize;
                    j += 4;
                }
                // The last slots of all, one at a time.
                for j in j..run.end {
                    let r2 = xi.distance_squared(x[j]);
                    let q = (h2 - r2).max(0.0);
                    let w = q * q * q;
                    s += mass[j] * w;
                    rho[j - first] += mi * w;
                    flat[k] = j as u32;
                    k += (r2 < h2) as usize;
                }
            }
            self.rho[i - first] += s + lanes.element_sum();
            self.ends.push(k as u32);
        }
        self.rho.truncate(self.rho.len() - 3);
    }

    /// [`HalfPairs::forces`] for this task's particles.
    #[inline(never)]
    fn forces(&mut self, me: &[Neighbour], h: f32) {
        let first = self.first;
        self.forces.clear();
        self.forces.resize(self.rho.len(), [Vec3::ZERO; 2]);
        let (hv, tiny) = (Vec4::splat(h), Vec4::splat(1e-9));
        let mut a = 0usize;
        for (i, &end) in (first..).zip(&self.ends) {
            let o = &me[i];
            let (ox, oy, oz, op) = splat4(o.xp);
            let (ovx, ovy, ovz, ovol) = splat4(o.vv);
            let [mut ax, mut ay, mut az, mut bx, mut by, mut bz] = [Vec4::ZERO; 6];
            // Four partners at a time; a short last group is filled with the particle itself,
            // whose lanes are masked to zero.
            for group in self.flat[a..end as usize].chunks(4) {
                let js: [usize; 4] =
                    std::array::from_fn(|l| group.get(l).map_or(i, |&j| j as usize));
                let [x, y, z, p] = transpose(js.map(|j| me[j].xp));
                let [vx, vy, vz, vol] = transpose(js.map(|j| me[j].vv));
                let (dx, dy, dz) = (ox - x, oy - y, oz - z);
                let r = (dx * dx + dy * dy + dz * dz).map(f32::sqrt);
                let valid = Vec4::select(
                    BVec4A::new(true, group.len() > 1, group.len() > 2, group.len() > 3),
                    Vec4::ONE,
                    Vec4::ZERO,
                );
                let q = (hv - r) * valid;
                let apart = r.cmpgt(tiny);
                let inv = Vec4::ONE / r;
                let (ux, uy, uz) = (
                    Vec4::select(apart, dx * inv, Vec4::ZERO),
                    Vec4::select(apart, dy * inv, Vec4::ONE),
                    Vec4::select(apart, dz * inv, Vec4::ZERO),
                );
                let s = (op + p) * q * q;
                let (tx, ty, tz) = (s * ux, s * uy, s * uz);
                let (wx, wy, wz) = (q * (vx - ovx), q * (vy - ovy), q * (vz - ovz));
                ax += vol * tx;
                ay += vol * ty;
                az += vol * tz;
                bx += vol * wx;
                by += vol * wy;
                bz += vol * wz;
                // Back to one vector per partner (lane l of each) for the partners' sums.
                let t = transpose([ovol * tx, ovol * ty, ovol * tz, Vec4::ZERO]);
                let w = transpose([ovol * wx, ovol * wy, ovol * wz, Vec4::ZERO]);
                for (l, &j) in js.iter().enumerate().take(group.len()) {
                    let other = &mut self.forces[j - first];
                    other[0] -= t[l].truncate();
                    other[1] -= w[l].truncate();
                }
            }
            let own = &mut self.forces[i - first];
            let sum = |a: Vec4, b: Vec4, c: Vec4| {
                Vec3::new(a.element_sum(), b.element_sum(), c.element_sum())
            };
            own[0] += sum(ax, ay, az);
            own[1] += sum(bx, by, bz);
            a = end as usize;
        }
    }
}

/// The four lanes of `v`, each splatted.
#[inline]
fn splat4(v: Vec4) -> (Vec4, Vec4, Vec4, Vec4) {
    (
        Vec4::splat(v.x),
        Vec4::splat(v.y),
        Vec4::splat(v.z),
        Vec4::splat(v.w),
    )
}

/// Four records as four lane vectors: x of each, then y, z and w.
#[inline]
fn transpose(rows: [Vec4; 4]) -> [Vec4; 4] {
    let m = Mat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose();
    [m.x_axis, m.y_axis, m.z_axis, m.w_axis]
}

/// Adds every task's partial sums into `out`, slot by slot in task order (parallel over runs
/// of [`PAIR_CHUNK`] output slots).
fn gather_partials<T: Copy + Send + Sync>(
    out: &mut [T],
    tasks: &[PairTask],
    part: impl Fn(&PairTask) -> &[T] + Sync,
    add: impl Fn(&mut T, T) + Sync,
) {
    out.par_chunks_mut(PAIR_CHUNK)
        .enumerate()
        .for_each(|(k, run)| {
            let (lo, hi) = (k * PAIR_CHUNK, k * PAIR_CHUNK + run.len());
            for task in &tasks[..=k] {
                let p = part(task);
                let (a, b) = (lo.max(task.first), hi.min(task.first + p.len()));
                for s in a..b {
                    add(&mut run[s - lo], p[s - task.first]);
                }
            }
        });
}

/// Report keys: SPH substeps summed over the frame (the summary averages them per frame), and
/// the largest water speed at the start of any substep, m/s.
pub(crate) fn record_substeps(ctx: &mut StageCtx<'_>, steps: u32, fastest: f32) {
    ctx.record_sum("sph_substeps", steps as f64);
    ctx.record_max("water_speed_max_m_s", fastest as f64);
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Random particles in a box, about 33 within `h` of each, sorted into a grid of cell `h`.
    fn cloud(n: usize, h: f32) -> (Grid, Vec<Vec3>, Vec<f32>, Vec<Neighbour>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let side = (n as f32 / 8.0).cbrt() * h;
        let pts: Vec<Vec3> = (0..n)
            .map(|_| Vec3::new(rng.random(), rng.random(), rng.random()) * side)
            .collect();
        let grid = Grid::build(&pts, Vec3::ZERO, Vec3::splat(side), h);
        let x: Vec<Vec3> = grid.sorted.iter().map(|&k| pts[k as usize]).collect();
        let mass: Vec<f32> = (0..n).map(|_| rng.random_range(0.5..1.5)).collect();
        let me = x
            .iter()
            .map(|&x| {
                let p = rng.random_range(0.0..2.0);
                let v = Vec3::new(rng.random(), rng.random(), rng.random());
                Neighbour::new(x, p, v, rng.random_range(0.5..1.5))
            })
            .collect();
        (grid, x, mass, me)
    }

    #[test]
    fn half_pairs_give_every_particle_the_sums_over_all_its_neighbours() {
        let (n, h) = (3000, 1.0f32);
        let (grid, x, mass, me) = cloud(n, h);
        let mut pairs = HalfPairs::default();
        let mut rho = vec![0.0; n];
        let mut columns = Columns::default();
        columns.fill(&x);
        pairs.densities(&grid, (&x, &columns), &mass, h, &mut rho);
        let sums = pairs.forces(&me, h);
        let mut counted = 0usize;
        for i in 0..n {
            let (mut r, mut p, mut v) = (0.0f64, [0.0f64; 3], [0.0f64; 3]);
            for j in 0..n {
                let d = x[i] - x[j];
                let dist = d.length();
                if dist >= h {
                    continue;
                }
                r += mass[j] as f64 * ((h * h - dist * dist) as f64).powi(3);
                if i == j {
                    continue;
                }
                counted += 1;
                let (a, b) = (&me[i], &me[j]);
                let q = (h - dist) as f64;
                for k in 0..3 {
                    p[k] += (b.vv.w * (a.xp.w + b.xp.w) * d[k] / dist) as f64 * q * q;
                    v[k] += (b.vv.w * (b.vv[k] - a.vv[k])) as f64 * q;
                }
            }
            assert!(
                (rho[i] as f64 - r).abs() <= 1e-5 * r,
                "density {i}: {} vs {r}",
                rho[i]
            );
            for k in 0..3 {
                assert!((sums[i][0][k] as f64 - p[k]).abs() < 1e-4, "pressure {i}");
                assert!((sums[i][1][k] as f64 - v[k]).abs() < 1e-4, "viscosity {i}");
            }
        }
        // The cloud is dense enough that the sums are not trivially zero.
        assert!(counted > 20 * n, "{counted} pairs");
    }

    #[test]
    fn half_pairs_add_in_the_same_order_on_any_thread_count() {
        let (n, h) = (3000, 1.0f32);
        let (grid, x, mass, me) = cloud(n, h);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut pairs = HalfPairs::default();
                let mut rho = vec![0.0; n];
                let mut columns = Columns::default();
                columns.fill(&x);
                pairs.densities(&grid, (&x, &columns), &mass, h, &mut rho);
                let sums = pairs.forces(&me, h);
                let bits = |v: Vec3| v.to_array().map(f32::to_bits);
                let rho: Vec<u32> = rho.iter().map(|r| r.to_bits()).collect();
                let sums: Vec<_> = sums.iter().map(|s| (bits(s[0]), bits(s[1]))).collect();
                (rho, sums)
            })
        };
        let one = run(1);
        assert_eq!(one, run(2));
        assert_eq!(one, run(5));
    }
}
