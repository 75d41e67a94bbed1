//! A surface for free particles (issue 26; the paper's water is metaballs, Sec. 6): the SPH
//! colour field of a set of particles, sampled on a grid and polygonised by marching cubes,
//! so that MPM ice, MPM water or the lattice methods' water particles can be drawn as one
//! continuous surface.
//!
//! With the cubic spline `W` of compact support `R = 2 s r` (`r` the particle radius, `s` the
//! smoothing length in radii), each particle's density is `rho_i = sum_j m_j W(|x_i - x_j|)`
//! and the field is
//!
//! `phi(x) = sum_i (m_i / rho_i) W(|x - x_i|)`,
//!
//! about 1 inside the particles and 0 away from them; the surface is `phi = threshold`, on a
//! grid of cubes of `c r`. This is the field and the parameters of splashsurf (Löschner et
//! al.; `--smoothing-length`, `--cube-size`, `--surface-threshold`), so the two reconstruct the
//! same surface from the same particles and their times compare (docs/surfaces.md). The
//! field is summed per grid layer in a fixed particle order, so a mesh is the same on any
//! thread count.

use icemelt_framework::glam::{IVec3, Vec3};
use icemelt_framework::mesh::{TriangleMesh, SURFACE_MESH};
use icemelt_framework::{
    Activity, Checks, Key, ParamDoc, ParamError, Rate, Stage, StageCtx, StageError, StageInfo,
    StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::support::constants::RHO_WATER;
use crate::support::fields::*;
use crate::surface::marching_cubes::{polygonise, publish};
use crate::surface::sparse_grid::SparseGrid;
use crate::water::dfsph::Cubic;
use crate::water::neighbours::Grid;

/// Name of the resource holding the water's surface mesh (drawn as water by the ray tracer,
/// in place of the metaballs).
pub const WATER_MESH: &str = "water_mesh";

/// Density of ice for the default particle radius of the ice particles, kg/m^3 (the
/// objects' default; the radius is an estimate, `particle_radius` sets it exactly).
pub const RHO_ICE_DEFAULT: f64 = 917.0;

/// The most grid points a surface may sample (4 bytes each: 1 GiB).
pub const MAX_POINTS: usize = 1 << 28;

/// How the field is built: the splashsurf parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Reconstruction {
    /// Particle radius r, m.
    pub radius: f32,
    /// Smoothing length in radii (the kernel's compact support is twice this).
    pub smoothing_length: f32,
    /// Grid cube edge in radii.
    pub cube_size: f32,
    /// Iso-level of the colour field.
    pub threshold: f32,
}

/// Why a surface was not built.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SurfaceError {
    /// The particles' box holds more grid points than [`MAX_POINTS`].
    #[error("the particles span {points} grid points of {cube} m (at most {MAX_POINTS}): raise cube_size or particle_radius")]
    TooLarge {
        /// Grid points the box would hold.
        points: usize,
        /// The cube edge, m.
        cube: f32,
    },
}

impl Reconstruction {
    /// The kernel's compact support R, m.
    pub fn support(&self) -> f32 {
        2.0 * self.smoothing_length * self.radius
    }

    /// The colour field of the particles at `x` (masses `mass`, kg) on a grid of cubes of
    /// `cube_size * radius` aligned with the origin, with the cubes the surface crosses
    /// listed.
    pub fn field(&self, x: &[Vec3], mass: &[f32]) -> Result<SparseGrid, SurfaceError> {
        let support = self.support();
        let cube = self.cube_size * self.radius;
        if x.is_empty() {
            return Ok(SparseGrid::new(
                Vec3::ZERO,
                cube,
                self.threshold,
                vec![],
                IVec3::ZERO,
                -IVec3::ONE,
            ));
        }
        let kernel = Cubic::new(support);
        let lo = x.iter().fold(Vec3::MAX, |a, &p| a.min(p));
        let hi = x.iter().fold(Vec3::MIN, |a, &p| a.max(p));
        // Grid points at multiples of the cube edge, over the particles' box grown by R.
        let glo = ((lo - Vec3::splat(support)) / cube).floor().as_ivec3();
        let ghi = ((hi + Vec3::splat(support)) / cube).ceil().as_ivec3();
        let n = (ghi - glo + IVec3::ONE).as_uvec3();
        let points = (n.x as f64 * n.y as f64 * n.z as f64).min(usize::MAX as f64) as usize;
        if points > MAX_POINTS {
            return Err(SurfaceError::TooLarge { points, cube });
        }
        // The particles in cells of R, in cell order: each density sums its 27 cells in that
        // order.
        let cells = Grid::build(x, lo, hi + Vec3::splat(support), support);
        let xs: Vec<Vec3> = cells.sorted.iter().map(|&i| x[i as usize]).collect();
        let ms: Vec<f32> = cells.sorted.iter().map(|&i| mass[i as usize]).collect();
        let r2 = support * support;
        let volume: Vec<f32> = xs
            .par_iter()
            .zip(&ms)
            .with_min_len(256)
            .map(|(&p, &m)| {
                let mut rho = 0.0f32;
                for run in cells.rows(p) {
                    for (q, &mq) in xs[run.clone()].iter().zip(&ms[run]) {
                        let d2 = p.distance_squared(*q);
                        if d2 < r2 {
                            rho += mq * kernel.w(d2.sqrt());
                        }
                    }
                }
                m / rho
            })
            .collect();
        let mut grid = SparseGrid::new(Vec3::ZERO, cube, self.threshold, vec![], glo, ghi);
        // The particles that reach each z-layer of grid points, in cell order.
        let mut by_layer: Vec<Vec<u32>> = vec![vec![]; n.z as usize];
        for (i, p) in xs.iter().enumerate() {
            let k0 = ((p.z - support) / cube).ceil() as i32;
            let k1 = ((p.z + support) / cube).floor() as i32;
            for k in k0.max(glo.z)..=k1.min(ghi.z) {
                by_layer[(k - glo.z) as usize].push(i as u32);
            }
        }
        let nx = n.x as usize;
        let (scale, inv) = (kernel.w(0.0), 1.0 / support);
        grid.fill_layers(|k, layer| {
            layer.fill(0.0);
            let z = (glo.z + k) as f32 * cube;
            for &i in &by_layer[k as usize] {
                let p = xs[i as usize];
                let v = volume[i as usize];
                let dz = z - p.z;
                let rest = r2 - dz * dz;
                if rest <= 0.0 {
                    continue;
                }
                let reach = rest.sqrt();
                let j0 = (((p.y - reach) / cube).ceil() as i32).max(glo.y);
                let j1 = (((p.y + reach) / cube).floor() as i32).min(ghi.y);
                for j in j0..=j1 {
                    let dy = j as f32 * cube - p.y;
                    let row = rest - dy * dy;
                    if row <= 0.0 {
                        continue;
                    }
                    let half = row.sqrt();
                    let i0 = (((p.x - half) / cube).ceil() as i32).max(glo.x);
                    let i1 = (((p.x + half) / cube).floor() as i32).min(ghi.x);
                    if i1 < i0 {
                        continue;
                    }
                    let base = (j - glo.y) as usize * nx;
                    let run =
                        &mut layer[base + (i0 - glo.x) as usize..=base + (i1 - glo.x) as usize];
                    // Branch-free, so that the loop runs in vector lanes: W = k (2 a^3 - 8 b^3)
                    // with a = max(1 - q, 0), b = max(1/2 - q, 0) is the cubic spline.
                    let (yz, x0, vk) = (dy * dy + dz * dz, i0 as f32 * cube - p.x, v * scale);
                    for (o, t) in run.iter_mut().zip(0..) {
                        let dx = x0 + t as f32 * cube;
                        let q = (dx * dx + yz).sqrt() * inv;
                        let a = (1.0 - q).max(0.0);
                        let b = (0.5 - q).max(0.0);
                        *o += vk * (2.0 * a * a * a - 8.0 * b * b * b);
                    }
                }
            }
        });
        grid.list_crossing_cubes();
        Ok(grid)
    }

    /// The surface of the particles: [`Reconstruction::field`] polygonised.
    pub fn mesh(&self, x: &[Vec3], mass: &[f32]) -> Result<TriangleMesh, SurfaceError> {
        Ok(polygonise(&self.field(x, mass)?))
    }
}

/// Which particles get a surface.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Phases {
    /// The water particles, as `water_mesh` (drawn as water in place of the metaballs).
    Water,
    /// The ice particles, as the ice surface `surface_mesh` (for ice off a lattice: MPM).
    Ice,
    /// Both, each its own surface.
    Both,
}

/// The surface of free particles (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ParticleSurface {
    /// Which particles.
    pub phases: Phases,
    /// Particle radius r, m; 0: half the cube root of the particles' median volume (mass
    /// over 1000 kg/m^3 for water, 917 for ice).
    pub particle_radius: f32,
    /// Smoothing length in radii (the kernel's compact support is twice this).
    pub smoothing_length: f32,
    /// Grid cube edge in radii.
    pub cube_size: f32,
    /// Iso-level of the colour field, (0, 1).
    pub threshold: f32,
}

impl Default for ParticleSurface {
    fn default() -> Self {
        ParticleSurface {
            phases: Phases::Water,
            particle_radius: 0.0,
            smoothing_length: 2.0,
            cube_size: 0.5,
            threshold: 0.6,
        }
    }
}

impl StageType for ParticleSurface {
    const NAME: &'static str = "ParticleSurface";
    const SUMMARY: &'static str =
        "surface of free particles (water, MPM ice): the SPH colour field on a grid, marching cubes (splashsurf's parameters)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new("phases", "-", "Water (water_mesh, drawn in place of the metaballs), Ice (the ice surface, for MPM ice) or Both"),
        ParamDoc::new("particle_radius", "m", "r; 0: half the cube root of the median particle volume").range(0.0, 0.1),
        ParamDoc::new("smoothing_length", "radii", "kernel support is twice this").range(1.0, 4.0),
        ParamDoc::new("cube_size", "radii", "grid cube edge").range(0.1, 4.0),
        ParamDoc::new("threshold", "-", "iso-level of the colour field").range(0.05, 0.95),
    ];
}

impl ParticleSurface {
    /// The reconstruction with this stage's parameters for particles of masses `mass` (kg)
    /// and rest density `rho` (kg/m^3): its `particle_radius`, or by default half the cube
    /// root of their median volume `m / rho`.
    pub fn reconstruction(&self, mass: &[f32], rho: f64) -> Reconstruction {
        let radius = if self.particle_radius > 0.0 {
            self.particle_radius
        } else {
            let mut m: Vec<f32> = mass.to_vec();
            m.sort_by(f32::total_cmp);
            let median = m.get(m.len() / 2).copied().unwrap_or(0.0) as f64;
            (0.5 * (median / rho).cbrt()) as f32
        };
        Reconstruction {
            radius,
            smoothing_length: self.smoothing_length,
            cube_size: self.cube_size,
            threshold: self.threshold,
        }
    }

    fn surface(
        &self,
        ctx: &mut StageCtx<'_>,
        which: u32,
        rho: f64,
    ) -> Result<Option<TriangleMesh>, StageError> {
        let (x, m): (Vec<Vec3>, Vec<f32>) = {
            let (phase, pos, mass) = (ctx.read(&PHASE)?, ctx.read(&POSITION)?, ctx.read(&MASS)?);
            (0..phase.len())
                .filter(|&p| phase[p] == which && mass[p] > 0.0)
                .map(|p| (pos[p], mass[p]))
                .unzip()
        };
        if x.is_empty() {
            return Ok(None);
        }
        let r = self.reconstruction(&m, rho);
        let mesh = r
            .mesh(&x, &m)
            .map_err(|e| StageError::Other(format!("ParticleSurface: {e}")))?;
        Ok(Some(mesh))
    }
}

#[typetag::serde]
impl Stage for ParticleSurface {
    fn info(&self) -> StageInfo {
        let mut info = StageInfo::new("MC construction")
            .effect("surface")
            .rate(Rate::OutputFrames)
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS]);
        if self.phases != Phases::Ice {
            info = info.write_key(Key::resource(WATER_MESH));
        }
        if self.phases != Phases::Water {
            info = info.write_key(Key::resource(SURFACE_MESH));
        }
        info
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "particle_radius", self.particle_radius as f64);
        c.param(
            Self::PARAMS,
            "smoothing_length",
            self.smoothing_length as f64,
        );
        c.param(Self::PARAMS, "cube_size", self.cube_size as f64);
        c.param(Self::PARAMS, "threshold", self.threshold as f64);
        c.finish()
    }

    fn activity(&self, _ctx: &StageCtx<'_>) -> Activity {
        Activity::Run
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        if self.phases != Phases::Ice {
            let mesh = self.surface(ctx, WATER, RHO_WATER)?.unwrap_or_default();
            publish(ctx, WATER_MESH, "water_", mesh)?;
        }
        if self.phases != Phases::Water {
            let mesh = self.surface(ctx, ICE, RHO_ICE_DEFAULT)?.unwrap_or_default();
            publish(ctx, SURFACE_MESH, "", mesh)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The points of a cubic lattice of spacing `s` within `r` of `c`.
    fn ball(c: Vec3, r: f32, s: f32) -> Vec<Vec3> {
        let k = (r / s).ceil() as i32;
        let mut x = vec![];
        for i in -k..=k {
            for j in -k..=k {
                for l in -k..=k {
                    let p = c + Vec3::new(i as f32, j as f32, l as f32) * s;
                    if p.distance(c) <= r {
                        x.push(p);
                    }
                }
            }
        }
        x
    }

    /// Every edge of the mesh borders exactly two triangles, once each way.
    fn closed(mesh: &TriangleMesh) -> bool {
        let mut edges: Vec<(u32, u32)> = mesh
            .triangles
            .iter()
            .flat_map(|t| [(t[0], t[1]), (t[1], t[2]), (t[2], t[0])])
            .collect();
        edges.sort_unstable();
        let n = edges.len();
        edges.dedup();
        n == edges.len()
            && edges
                .iter()
                .all(|&(a, b)| edges.binary_search(&(b, a)).is_ok())
    }

    fn recon(s: f32) -> Reconstruction {
        Reconstruction {
            radius: 0.5 * s,
            smoothing_length: 2.0,
            cube_size: 0.5,
            threshold: 0.6,
        }
    }

    #[test]
    fn a_ball_of_particles_gets_one_closed_surface_of_its_volume() {
        // 4,169 particles of 2.5 mm within 2.5 cm: the surface should enclose their volume
        // (N s^3), its vertices at the ball's radius plus about half a spacing.
        let s = 0.0025f32;
        let c = Vec3::new(0.05, 0.04, 0.03);
        let x = ball(c, 0.025, s);
        let m = vec![1000.0 * s * s * s; x.len()];
        let mesh = recon(s).mesh(&x, &m).unwrap();
        assert!(closed(&mesh), "the surface has a hole or a seam");
        let volume = mesh.signed_volume();
        let want = (x.len() as f64) * (s as f64).powi(3);
        let radius = (3.0 * volume / (4.0 * std::f64::consts::PI)).cbrt();
        let radii: Vec<f32> = mesh.positions.iter().map(|p| p.distance(c)).collect();
        let (rmin, rmax) = radii
            .iter()
            .fold((f32::MAX, 0.0f32), |(a, b), &r| (a.min(r), b.max(r)));
        eprintln!(
            "{} particles, {} triangles, volume {volume:.4e} against {want:.4e}; radius {radius:.5} (vertices {rmin:.5} .. {rmax:.5})",
            x.len(),
            mesh.triangles.len()
        );
        assert!(
            (volume / want - 1.0).abs() < 0.05,
            "volume {volume} against {want}"
        );
        // Round but for the lattice's own steps: the vertices' radii scatter by a tenth of
        // a spacing about their mean.
        let mean = radii.iter().map(|&r| r as f64).sum::<f64>() / radii.len() as f64;
        let rms = (radii
            .iter()
            .map(|&r| (r as f64 - mean).powi(2))
            .sum::<f64>()
            / radii.len() as f64)
            .sqrt();
        eprintln!("vertex radius {mean:.5} +- {rms:.2e}");
        assert!(rms < 0.2 * s as f64, "the surface is not round: +- {rms} m");
    }

    #[test]
    fn two_drops_apart_get_two_surfaces_and_nothing_between() {
        let s = 0.0025f32;
        let a = Vec3::new(0.02, 0.02, 0.02);
        let b = a + Vec3::new(0.03, 0.0, 0.0);
        let mut x = ball(a, 0.006, s);
        let na = x.len();
        x.extend(ball(b, 0.006, s));
        let m = vec![1000.0 * s * s * s; x.len()];
        let mesh = recon(s).mesh(&x, &m).unwrap();
        assert!(closed(&mesh));
        let mid = 0.5 * (a.x + b.x);
        let near_a = mesh.positions.iter().filter(|p| p.x < mid).count();
        assert!(near_a > 0 && near_a < mesh.positions.len());
        // Each drop's vertices lie around it; none half-way between.
        assert!(mesh
            .positions
            .iter()
            .all(|p| p.distance(a).min(p.distance(b)) < 0.006 + 2.0 * s));
        // One drop alone gives as many triangles as each of the two (they sit alike on the
        // grid).
        let alone = recon(s).mesh(&x[..na], &m[..na]).unwrap();
        assert_eq!(2 * alone.triangles.len(), mesh.triangles.len());
    }

    #[test]
    fn the_surface_is_the_same_on_one_and_on_two_threads() {
        let s = 0.0025f32;
        let mut x = ball(Vec3::splat(0.03), 0.012, s);
        // Jittered, so that the sums' order matters.
        for (i, p) in x.iter_mut().enumerate() {
            let h = (i as f32 * 12.9898).sin() * 43758.547;
            *p += Vec3::splat((h - h.floor() - 0.5) * 0.3 * s);
        }
        let m = vec![1000.0 * s * s * s; x.len()];
        let run = |threads| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| recon(s).mesh(&x, &m).unwrap())
        };
        assert_eq!(run(1), run(2));
    }

    #[test]
    fn a_box_too_large_for_the_grid_is_refused_naming_what_to_change() {
        let x = vec![Vec3::ZERO, Vec3::splat(100.0)];
        let m = vec![1e-3; 2];
        let e = recon(0.0025).field(&x, &m).unwrap_err();
        assert!(e.to_string().contains("cube_size"), "{e}");
    }
}
