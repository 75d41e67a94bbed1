//! Ray tracing (paper Sec. 6): the ice surface (marching-cubes mesh behind a linear BVH
//! [LGS*09]) and the water particles as metaballs (or, where a `ParticleSurface` stage made
//! one, the water's own mesh), with Fresnel reflection and refraction
//! (IOR 1.31 ice, 1.33 water), absorption inside, shadow rays, the floor and tables, from the
//! scene's `view` (camera, lights, 720 x 720 by default). Rows are traced in parallel; no
//! randomness, so a frame is the same on any thread count. `preview: true` traces primary rays
//! only (opaque shading, no shadows) for quick looks. PNG frames go to `images/`.

use std::time::Instant;

use icemelt_framework::exporters::frame_path;
use icemelt_framework::glam::Vec3;
use icemelt_framework::mesh::{TriangleMesh, SURFACE_MESH};
use icemelt_framework::report::OUTPUT_GROUP;
use icemelt_framework::scene::{Domain, Facing, Plane, View};
use icemelt_framework::{
    Checks, Key, ParamDoc, ParamError, Stage, StageCtx, StageError, StageInfo, StageType,
};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::render::bvh::{hit_triangle, Aabb, Bvh};
use crate::render::metaballs::{support_radius, water_drops, Metaballs};
use crate::render::povray_export::{IOR_ICE, IOR_WATER};
use crate::support::fields::*;
use crate::surface::particle_surface::WATER_MESH;

/// Renders PNG frames of the ice and water.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RayTracer {
    /// Primary rays only, opaque shading, no shadows.
    pub preview: bool,
    /// Most reflection / refraction bounces.
    pub max_depth: u32,
    /// Adaptive depth control [Hall & Greenberg 1983]: a reflected or refracted branch whose
    /// share of the pixel (the product of the Fresnel factors above it) is below this is not
    /// traced, and the sky in its direction stands in; 0 traces the whole tree to `max_depth`.
    pub min_weight: f32,
    /// Samples per pixel along each axis (1 = one ray per pixel).
    pub supersample: u32,
    /// Iso-level of the water metaballs, (0, 1).
    pub threshold: f32,
}

impl Default for RayTracer {
    fn default() -> Self {
        RayTracer {
            preview: false,
            max_depth: 6,
            min_weight: 0.01,
            supersample: 1,
            threshold: 0.5,
        }
    }
}

impl StageType for RayTracer {
    const NAME: &'static str = "RayTracer";
    const SUMMARY: &'static str =
        "ray-traced PNG frames: LBVH mesh, metaball water, Fresnel reflection/refraction, shadows (Sec. 6)";
    const PARAMS: &'static [ParamDoc] = &[
        ParamDoc::new(
            "preview",
            "-",
            "true: primary rays only, opaque, no shadows",
        ),
        ParamDoc::new("max_depth", "-", "most secondary bounces").range(0.0, 16.0),
        ParamDoc::new(
            "min_weight",
            "-",
            "smallest share of a pixel a branch must carry to be traced",
        )
        .range(0.0, 0.5),
        ParamDoc::new("supersample", "-", "samples per pixel per axis").range(1.0, 4.0),
        ParamDoc::new("threshold", "-", "metaball iso-level").range(0.01, 0.99),
    ];
}

/// What a ray hit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Surface {
    /// The ice mesh.
    Ice,
    /// The water metaballs.
    Water,
    /// Plane `i` of the scene.
    Plane(usize),
}

/// A hit: distance, outward normal, what.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Ray parameter, m.
    pub t: f32,
    /// Outward unit normal of the surface.
    pub normal: Vec3,
    /// The surface.
    pub what: Surface,
}

/// Fresnel reflectance of unpolarised light from a medium of index `n1` into `n2` at
/// incidence cosine `cos_i` (exact dielectric formula; 1 at total internal reflection).
pub fn fresnel(cos_i: f32, n1: f32, n2: f32) -> f32 {
    let cos_i = cos_i.clamp(0.0, 1.0);
    let sin_t = n1 / n2 * (1.0 - cos_i * cos_i).max(0.0).sqrt();
    if sin_t >= 1.0 {
        return 1.0;
    }
    let cos_t = (1.0 - sin_t * sin_t).sqrt();
    let rs = (n1 * cos_i - n2 * cos_t) / (n1 * cos_i + n2 * cos_t);
    let rp = (n1 * cos_t - n2 * cos_i) / (n1 * cos_t + n2 * cos_i);
    0.5 * (rs * rs + rp * rp)
}

/// Refracted direction of unit `d` through unit normal `n` (facing against `d`), index ratio
/// `eta = n1 / n2`; `None` at total internal reflection.
pub fn refract(d: Vec3, n: Vec3, eta: f32) -> Option<Vec3> {
    let cos_i = -d.dot(n);
    let k = 1.0 - eta * eta * (1.0 - cos_i * cos_i);
    (k >= 0.0).then(|| (eta * d + (eta * cos_i - k.sqrt()) * n).normalize())
}

/// Everything a frame is traced against.
pub struct Tracer<'a> {
    mesh: &'a TriangleMesh,
    mesh_bvh: Bvh,
    /// The water as a mesh (a particle surface), in place of the metaballs.
    water: Option<(&'a TriangleMesh, Bvh)>,
    balls: Metaballs,
    planes: &'a [Plane],
    lights: Vec<(Vec3, f32)>,
    preview: bool,
    max_depth: u32,
    min_weight: f32,
    /// Wall time of the mesh BVH build, ms.
    pub mesh_bvh_ms: f64,
    /// Wall time of the metaball BVH build, ms.
    pub ball_bvh_ms: f64,
}

const EPS: f32 = 1e-5;
const SKY_TOP: Vec3 = Vec3::new(0.55, 0.7, 0.95);
const SKY_LOW: Vec3 = Vec3::new(0.95, 0.96, 1.0);

impl<'a> Tracer<'a> {
    /// Builds the hierarchies for a frame.
    pub fn new(
        mesh: &'a TriangleMesh,
        balls: (Vec<Vec3>, Vec<f32>, f32),
        planes: &'a [Plane],
        lights: Vec<(Vec3, f32)>,
        preview: bool,
        max_depth: u32,
        min_weight: f32,
    ) -> Self {
        let t0 = Instant::now();
        let mesh_bvh = mesh_bvh(mesh);
        let mesh_bvh_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let balls = Metaballs::new(balls.0, balls.1, balls.2);
        let ball_bvh_ms = t1.elapsed().as_secs_f64() * 1e3;
        Tracer {
            mesh,
            mesh_bvh,
            water: None,
            balls,
            planes,
            lights,
            preview,
            max_depth,
            min_weight,
            mesh_bvh_ms,
            ball_bvh_ms,
        }
    }

    /// The water drawn as `mesh` (a closed surface, wound outwards) instead of metaballs;
    /// the time of its hierarchy is added to [`Tracer::ball_bvh_ms`].
    pub fn with_water_mesh(mut self, mesh: &'a TriangleMesh) -> Self {
        let t0 = Instant::now();
        self.water = Some((mesh, mesh_bvh(mesh)));
        self.ball_bvh_ms += t0.elapsed().as_secs_f64() * 1e3;
        self
    }

    /// The nearest hit of the ray `o + t d` with `t` in `(EPS, t_max)`.
    pub fn intersect(&self, o: Vec3, d: Vec3, t_max: f32) -> Option<Hit> {
        let mut best: Option<Hit> = None;
        if let Some((t, i)) = nearest_triangle(self.mesh, &self.mesh_bvh, o, d, t_max) {
            best = Some(Hit {
                t,
                normal: mesh_normal(self.mesh, i, o + d * t),
                what: Surface::Ice,
            });
        }
        let limit = best.map_or(t_max, |h| h.t);
        if let Some((m, bvh)) = &self.water {
            if let Some((t, i)) = nearest_triangle(m, bvh, o, d, limit) {
                best = Some(Hit {
                    t,
                    normal: mesh_normal(m, i, o + d * t),
                    what: Surface::Water,
                });
            }
        }
        let limit = best.map_or(t_max, |h| h.t);
        if let Some((t, n)) = self.balls.first_hit(o, d, EPS, limit) {
            best = Some(Hit {
                t,
                normal: n,
                what: Surface::Water,
            });
        }
        for (k, p) in self.planes.iter().enumerate() {
            if p.facing != Facing::Up || d.y.abs() < 1e-9 {
                continue;
            }
            let t = (p.height - o.y) / d.y;
            let limit = best.map_or(t_max, |h| h.t);
            if t <= EPS || t >= limit {
                continue;
            }
            let x = o + d * t;
            let inside = p
                .rect
                .is_none_or(|(lo, hi)| x.x >= lo.x && x.x <= hi.x && x.z >= lo.y && x.z <= hi.y);
            if inside {
                best = Some(Hit {
                    t,
                    normal: if o.y >= p.height { Vec3::Y } else { -Vec3::Y },
                    what: Surface::Plane(k),
                });
            }
        }
        best
    }
}

/// The hierarchy over a mesh's triangles.
fn mesh_bvh(mesh: &TriangleMesh) -> Bvh {
    let boxes: Vec<Aabb> = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.positions[i as usize]);
            Aabb {
                min: a.min(b).min(c),
                max: a.max(b).max(c),
            }
        })
        .collect();
    Bvh::build(&boxes)
}

/// The nearest triangle of `m` the ray `o + t d` hits with `t` in `(EPS, t_max)`: `(t, index)`.
fn nearest_triangle(
    m: &TriangleMesh,
    bvh: &Bvh,
    o: Vec3,
    d: Vec3,
    t_max: f32,
) -> Option<(f32, u32)> {
    let mut tri_hit: Option<(f32, u32)> = None;
    bvh.traverse(o, d, EPS, t_max, |i, tm| {
        let [a, b, c] = m.triangles[i as usize].map(|k| m.positions[k as usize]);
        let t = hit_triangle(o, d, a, b, c, EPS, tm)?;
        tri_hit = Some((t, i));
        Some(t)
    });
    tri_hit
}

/// Whether the ray `x + t d` meets a triangle of `m` with `t` in `(EPS, limit)` (an any-hit
/// query: the first triangle found ends the traversal).
fn blocks(m: &TriangleMesh, bvh: &Bvh, x: Vec3, d: Vec3, limit: f32) -> bool {
    let mut blocked = false;
    bvh.traverse(x, d, EPS, limit, |i, tm| {
        let [a, b, c] = m.triangles[i as usize].map(|k| m.positions[k as usize]);
        hit_triangle(x, d, a, b, c, EPS, tm)?;
        blocked = true;
        // A t_max below t0: every box left on the stack now fails its test.
        Some(0.5 * EPS)
    });
    blocked
}

/// Interpolated vertex normal of triangle `i` of `m` at `x` (the face normal without normals).
fn mesh_normal(m: &TriangleMesh, i: u32, x: Vec3) -> Vec3 {
    let t = m.triangles[i as usize];
    let [a, b, c] = t.map(|k| m.positions[k as usize]);
    let face = (b - a).cross(c - a).normalize_or_zero();
    if m.normals.len() != m.positions.len() {
        return face;
    }
    let area = (b - a).cross(c - a).length().max(1e-30);
    let wa = (b - x).cross(c - x).length() / area;
    let wb = (c - x).cross(a - x).length() / area;
    let wc = 1.0 - wa - wb;
    let n = m.normals[t[0] as usize] * wa
        + m.normals[t[1] as usize] * wb
        + m.normals[t[2] as usize] * wc;
    let n = n.normalize_or_zero();
    if n.dot(face) > 0.0 {
        n
    } else {
        face
    }
}

impl<'a> Tracer<'a> {
    /// Light from `l` that reaches `x`: 1 unobstructed, 0.55 through ice or water (they pass
    /// most light), 0 behind a plane.
    ///
    /// What the nearest hit along the shadow ray would say, found as an any-hit query: ice or
    /// water before the nearest plane in the way (any triangle ends the mesh's traversal),
    /// else that plane, else nothing.
    fn visibility(&self, x: Vec3, l: Vec3) -> f32 {
        let to = l - x;
        let dist = to.length();
        let d = to / dist;
        let plane = self
            .planes
            .iter()
            .filter(|p| p.facing == Facing::Up && d.y.abs() >= 1e-9)
            .filter_map(|p| {
                let t = (p.height - x.y) / d.y;
                let y = x + d * t;
                let inside = p.rect.is_none_or(|(lo, hi)| {
                    y.x >= lo.x && y.x <= hi.x && y.z >= lo.y && y.z <= hi.y
                });
                (t > EPS && t < dist && inside).then_some(t)
            })
            .fold(None, |m: Option<f32>, t| Some(m.map_or(t, |m| m.min(t))));
        let limit = plane.unwrap_or(dist);
        let blocked = blocks(self.mesh, &self.mesh_bvh, x, d, limit)
            || self
                .water
                .as_ref()
                .is_some_and(|(m, bvh)| blocks(m, bvh, x, d, limit));
        if blocked || self.balls.first_hit(x, d, EPS, limit).is_some() {
            0.55
        } else if plane.is_some() {
            0.0
        } else {
            1.0
        }
    }

    fn sky(d: Vec3) -> Vec3 {
        SKY_LOW.lerp(SKY_TOP, d.y.clamp(0.0, 1.0))
    }

    /// Colour seen along the ray `o + t d` (unit `d`), linear RGB.
    pub fn trace(&self, o: Vec3, d: Vec3, depth: u32) -> Vec3 {
        self.trace_share(o, d, depth, 1.0)
    }

    /// [`Tracer::trace`] for a ray that carries `share` of its pixel.
    fn trace_share(&self, o: Vec3, d: Vec3, depth: u32, share: f32) -> Vec3 {
        let Some(h) = self.intersect(o, d, f32::INFINITY) else {
            return Self::sky(d);
        };
        let x = o + d * h.t;
        match h.what {
            Surface::Plane(k) => {
                let p = &self.planes[k];
                let base = if p.rect.is_none() {
                    let s = ((x.x / 0.02).floor() + (x.z / 0.02).floor()) as i64;
                    if s.rem_euclid(2) == 0 {
                        Vec3::splat(0.8)
                    } else {
                        Vec3::splat(0.6)
                    }
                } else {
                    Vec3::new(0.6, 0.45, 0.3)
                };
                let mut c = base * 0.25;
                for &(l, i) in &self.lights {
                    let to = (l - x).normalize();
                    let lambert = h.normal.dot(to).max(0.0);
                    if lambert > 0.0 {
                        let vis = if self.preview {
                            1.0
                        } else {
                            self.visibility(x + h.normal * EPS, l)
                        };
                        c += base * lambert * vis * i * 0.8;
                    }
                }
                c
            }
            Surface::Ice | Surface::Water => {
                let ior = if h.what == Surface::Ice {
                    IOR_ICE
                } else {
                    IOR_WATER
                };
                let tint = if h.what == Surface::Ice {
                    Vec3::new(0.85, 0.93, 1.0)
                } else {
                    Vec3::new(0.9, 0.95, 1.0)
                };
                if self.preview || depth >= self.max_depth {
                    let mut c = tint * 0.3;
                    for &(l, i) in &self.lights {
                        let to = (l - x).normalize();
                        let half = (to - d).normalize();
                        c += tint * h.normal.dot(to).max(0.0) * i * 0.6
                            + Vec3::splat(h.normal.dot(half).max(0.0).powi(40) * i * 0.5);
                    }
                    return c;
                }
                let entering = d.dot(h.normal) < 0.0;
                let n = if entering { h.normal } else { -h.normal };
                let (n1, n2) = if entering { (1.0, ior) } else { (ior, 1.0) };
                let cos_i = -d.dot(n);
                let r = fresnel(cos_i, n1, n2);
                let refl_dir = (d + 2.0 * cos_i * n).normalize();
                // Each branch is traced when it carries enough of the pixel, else the sky.
                let branch = |from: Vec3, dir: Vec3, w: f32| {
                    if share * w >= self.min_weight {
                        self.trace_share(from, dir, depth + 1, share * w)
                    } else {
                        Self::sky(dir)
                    }
                };
                let mut c = r * branch(x + n * EPS, refl_dir, r);
                if r < 1.0 {
                    if let Some(t_dir) = refract(d, n, n1 / n2) {
                        c += (1.0 - r) * branch(x - n * EPS, t_dir, 1.0 - r);
                    }
                }
                // Absorption of the path just travelled inside the medium.
                if !entering {
                    let sigma = Vec3::new(6.0, 2.5, 1.2);
                    c *= Vec3::new(
                        (-sigma.x * h.t).exp(),
                        (-sigma.y * h.t).exp(),
                        (-sigma.z * h.t).exp(),
                    );
                } else {
                    c *= tint;
                }
                // A highlight from each light.
                for &(l, i) in &self.lights {
                    let to = (l - x).normalize();
                    let half = (to - d).normalize();
                    c += Vec3::splat(n.dot(half).max(0.0).powi(120) * i * 0.6);
                }
                c
            }
        }
    }

    /// Renders the view (rows in parallel), `ss` x `ss` samples per pixel; sRGB bytes.
    pub fn render(&self, projection: &Projection, ss: u32) -> Vec<u8> {
        let (w, h) = (projection.width, projection.height);
        let mut px = vec![0u8; (w * h * 3) as usize];
        px.par_chunks_mut((w * 3) as usize)
            .enumerate()
            .for_each(|(row, out)| {
                for col in 0..w {
                    let mut c = Vec3::ZERO;
                    for sy in 0..ss {
                        for sx in 0..ss {
                            let (o, d) = projection.ray(
                                col as f32 + (sx as f32 + 0.5) / ss as f32,
                                row as f32 + (sy as f32 + 0.5) / ss as f32,
                            );
                            c += self.trace(o, d, 0);
                        }
                    }
                    c /= (ss * ss) as f32;
                    for (k, ch) in c.to_array().into_iter().enumerate() {
                        out[(col * 3) as usize + k] = (srgb(ch) * 255.0).round() as u8;
                    }
                }
            });
        px
    }
}

/// Linear to sRGB, clamped to [0, 1].
fn srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.0031308 {
        12.92 * c
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// The pinhole camera of a view, in pixels.
#[derive(Clone, Debug)]
pub struct Projection {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    eye: Vec3,
    fwd: Vec3,
    right: Vec3,
    up: Vec3,
    half: f32,
}

impl Projection {
    /// The camera of `view` (its default framed on `domain`).
    pub fn new(view: &View, domain: &Domain) -> Self {
        let (width, height) = view.size();
        let cam = view.camera_for(domain);
        let fwd = (cam.look_at - cam.position).normalize();
        let right = fwd.cross(Vec3::Y).try_normalize().unwrap_or(Vec3::X);
        Projection {
            width,
            height,
            eye: cam.position,
            fwd,
            right,
            up: right.cross(fwd),
            half: (cam.fov_deg.to_radians() * 0.5).tan(),
        }
    }

    /// The ray through image point (`x`, `y`) in pixels from the top-left corner.
    pub fn ray(&self, x: f32, y: f32) -> (Vec3, Vec3) {
        let aspect = self.width as f32 / self.height as f32;
        let u = (x / self.width as f32 * 2.0 - 1.0) * self.half * aspect;
        let v = (1.0 - y / self.height as f32 * 2.0) * self.half;
        (
            self.eye,
            (self.fwd + self.right * u + self.up * v).normalize(),
        )
    }
}

/// The water particles as metaballs: centres and support radii.
fn water_balls(ctx: &StageCtx<'_>, threshold: f32) -> Result<(Vec<Vec3>, Vec<f32>), StageError> {
    let drops = water_drops(&ctx.read(&PHASE)?, &ctx.read(&POSITION)?, &ctx.read(&MASS)?);
    Ok(drops
        .into_iter()
        .map(|(c, r)| (c, support_radius(r, threshold)))
        .unzip())
}

#[typetag::serde]
impl Stage for RayTracer {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .output("images")
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS])
            .read_key(Key::resource(SURFACE_MESH))
            .read_key(Key::resource(WATER_MESH))
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "max_depth", self.max_depth as f64);
        c.param(Self::PARAMS, "min_weight", self.min_weight as f64);
        c.param(Self::PARAMS, "supersample", self.supersample as f64);
        c.param(Self::PARAMS, "threshold", self.threshold as f64);
        c.finish()
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let empty = TriangleMesh::default();
        let mesh_ref = if ctx.has_resource(SURFACE_MESH) {
            Some(ctx.resource::<TriangleMesh>(SURFACE_MESH)?)
        } else {
            None
        };
        let mesh: &TriangleMesh = mesh_ref.as_deref().unwrap_or(&empty);
        // A particle surface of the water (ParticleSurface) stands in for the metaballs.
        let water_ref = if ctx.has_resource(WATER_MESH) {
            Some(ctx.resource::<TriangleMesh>(WATER_MESH)?)
        } else {
            None
        };
        let (centres, radii) = if water_ref.is_some() {
            (vec![], vec![])
        } else {
            water_balls(ctx, self.threshold)?
        };
        let scene = ctx.world();
        let lights = scene
            .view
            .lights_for(&scene.domain)
            .into_iter()
            .map(|l| (l.position, l.intensity))
            .collect();
        let tracer = Tracer::new(
            mesh,
            (centres, radii, self.threshold),
            &scene.planes,
            lights,
            self.preview,
            self.max_depth,
            self.min_weight,
        );
        let tracer = match water_ref.as_deref() {
            Some(water) => tracer.with_water_mesh(water),
            None => tracer,
        };
        let t0 = Instant::now();
        let projection = Projection::new(&scene.view, &scene.domain);
        let (w, h) = (projection.width, projection.height);
        let px = tracer.render(&projection, self.supersample);
        let trace_ms = t0.elapsed().as_secs_f64() * 1e3;
        let (mesh_ms, ball_ms) = (tracer.mesh_bvh_ms, tracer.ball_bvh_ms);
        drop(tracer);
        drop(mesh_ref);
        drop(water_ref);
        ctx.record("render_mesh_bvh_ms", mesh_ms);
        ctx.record("render_metaball_bvh_ms", ball_ms);
        ctx.record("render_trace_ms", trace_ms);
        let path = frame_path(ctx, "images", "frame", "png")?;
        let png = encode_png(w, h, &px)
            .map_err(|e| StageError::Other(format!("{}: {e}", path.display())))?;
        ctx.paths().write_output(&path, &png)
    }
}

/// Encodes RGB bytes as a PNG file's bytes.
pub fn encode_png(w: u32, h: u32, rgb: &[u8]) -> Result<Vec<u8>, String> {
    use image::ImageEncoder;
    let mut buf = Vec::new();
    image::codecs::png::PngEncoder::new(&mut buf)
        .write_image(rgb, w, h, image::ColorType::Rgb8)
        .map_err(|e| format!("cannot encode PNG: {e}"))?;
    Ok(buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fresnel_at_normal_incidence_and_total_internal_reflection() {
        let r0 = ((1.31f32 - 1.0) / (1.31 + 1.0)).powi(2);
        assert!((fresnel(1.0, 1.0, 1.31) - r0).abs() < 1e-6);
        assert!((fresnel(1.0, 1.31, 1.0) - r0).abs() < 1e-6);
        assert!(fresnel(0.0, 1.0, 1.33) > 0.999);
        // Beyond the critical angle asin(1 / 1.33) = 48.8 deg, from inside water.
        assert_eq!(fresnel(50f32.to_radians().cos(), 1.33, 1.0), 1.0);
        assert!(fresnel(45f32.to_radians().cos(), 1.33, 1.0) < 1.0);
    }

    #[test]
    fn refraction_follows_snell() {
        let d = Vec3::new(0.5f32.sin(), -0.5f32.cos(), 0.0);
        let t = refract(d, Vec3::Y, 1.0 / 1.33).unwrap();
        let sin_t = t.x;
        assert!((0.5f32.sin() - 1.33 * sin_t).abs() < 1e-5);
        assert!(refract(Vec3::new(0.9, -0.435_889_9, 0.0), Vec3::Y, 1.33).is_none());
    }
}
