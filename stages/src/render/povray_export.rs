//! POV-Ray scene export (docs/method.md, Rendering; the paper's Fig. 6 was rendered with POV-Ray): one
//! `.pov` file per output frame under `povray/`, with the ice surface as a `mesh2` (vertices,
//! normals, faces) of refractive ice and the water particles as a `blob` of metaballs of
//! refractive water, the scene's camera, lights, floor and tables. Render a frame with
//! `povray +W720 +H720 +A povray/frame_00100.pov`. POV-Ray is left-handed, so z is mirrored:
//! the picture matches the scene's right-handed camera.

use icemelt_framework::exporters::frame_path;
use icemelt_framework::glam::Vec3;
use icemelt_framework::mesh::{TriangleMesh, SURFACE_MESH};
use icemelt_framework::report::OUTPUT_GROUP;
use icemelt_framework::scene::Facing;
use icemelt_framework::{
    Checks, Key, ParamDoc, ParamError, Stage, StageCtx, StageError, StageInfo, StageType,
};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;

use crate::render::metaballs::water_drops;
use crate::support::fields::*;

/// Index of refraction of ice.
pub const IOR_ICE: f32 = 1.31;
/// Index of refraction of water.
pub const IOR_WATER: f32 = 1.33;

/// Writes a POV-Ray scene per output frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PovrayExport {
    /// Blob threshold of the water metaballs, (0, 1).
    pub threshold: f32,
}

impl Default for PovrayExport {
    fn default() -> Self {
        PovrayExport { threshold: 0.5 }
    }
}

impl StageType for PovrayExport {
    const NAME: &'static str = "PovrayExport";
    const SUMMARY: &'static str =
        "a .pov per output frame: the ice surface as mesh2, water particles as a blob (Sec. 6)";
    const PARAMS: &'static [ParamDoc] =
        &[
            ParamDoc::new("threshold", "-", "blob threshold of the water metaballs")
                .range(0.01, 0.99),
        ];
}

/// A POV-Ray vector for a point or direction of the scene (z mirrored).
fn v(p: Vec3) -> String {
    format!("<{:.6},{:.6},{:.6}>", p.x, p.y, -p.z)
}

/// The text of one frame.
pub fn scene_text(
    ctx: &StageCtx<'_>,
    mesh: Option<&TriangleMesh>,
    drops: &[(Vec3, f32)],
    threshold: f32,
) -> String {
    let scene = ctx.world();
    let (w, h) = scene.view.size();
    let cam = scene.view.camera_for(&scene.domain);
    let mut s = String::new();
    let t = ctx.time();
    let _ = writeln!(
        s,
        "// icemelt: scene '{}', frame {}, t = {:.4} s\n#version 3.7;\nglobal_settings {{ assumed_gamma 1.0 max_trace_level 12 }}",
        scene.name, t.frame, t.t
    );
    let fov_h = 2.0
        * ((cam.fov_deg.to_radians() * 0.5).tan() * w as f32 / h as f32)
            .atan()
            .to_degrees();
    let _ = writeln!(
        s,
        "camera {{ perspective location {} look_at {} right x*{w}/{h} angle {fov_h:.4} }}",
        v(cam.position),
        v(cam.look_at)
    );
    for l in scene.view.lights_for(&scene.domain) {
        let _ = writeln!(
            s,
            "light_source {{ {} color rgb {:.4} }}",
            v(l.position),
            l.intensity
        );
    }
    let _ = writeln!(s, "background {{ color rgb <0.92, 0.94, 1.0> }}");
    for p in &scene.planes {
        let y = p.height;
        match (p.rect, p.facing) {
            (None, Facing::Up) => {
                let _ = writeln!(s, "plane {{ y, {y:.6} pigment {{ checker color rgb 0.85 color rgb 0.65 scale 0.02 }} finish {{ diffuse 0.8 }} }}");
            }
            (Some((lo, hi)), Facing::Up) => {
                let _ = writeln!(
                    s,
                    "box {{ {} {} pigment {{ color rgb <0.6, 0.45, 0.3> }} }}",
                    v(Vec3::new(lo.x, y - 0.01, lo.y)),
                    v(Vec3::new(hi.x, y, hi.y))
                );
            }
            _ => {} // ceilings are left out so they do not hide the view
        }
    }
    let _ = writeln!(s, "#declare IceMaterial = material {{ texture {{ pigment {{ rgbf <0.92, 0.96, 1.0, 0.92> }} finish {{ specular 0.6 roughness 0.005 reflection {{ 0.02, 1.0 fresnel on }} conserve_energy }} }} interior {{ ior {IOR_ICE} fade_distance 0.05 fade_power 1001 fade_color <0.8, 0.9, 1.0> }} }}");
    let _ = writeln!(s, "#declare WaterMaterial = material {{ texture {{ pigment {{ rgbf <0.95, 0.97, 1.0, 0.95> }} finish {{ specular 0.8 roughness 0.002 reflection {{ 0.02, 1.0 fresnel on }} conserve_energy }} }} interior {{ ior {IOR_WATER} }} }}");
    if let Some(m) = mesh.filter(|m| !m.triangles.is_empty()) {
        let _ = writeln!(s, "mesh2 {{\n  vertex_vectors {{ {},", m.positions.len());
        for p in &m.positions {
            let _ = writeln!(s, "    {}", v(*p));
        }
        let _ = writeln!(s, "  }}");
        if m.normals.len() == m.positions.len() {
            let _ = writeln!(s, "  normal_vectors {{ {},", m.normals.len());
            for n in &m.normals {
                let _ = writeln!(s, "    {}", v(*n));
            }
            let _ = writeln!(s, "  }}");
        }
        let _ = writeln!(s, "  face_indices {{ {},", m.triangles.len());
        for t in &m.triangles {
            let _ = writeln!(s, "    <{},{},{}>", t[0], t[1], t[2]);
        }
        let _ = writeln!(s, "  }}\n  material {{ IceMaterial }}\n}}");
    }
    if !drops.is_empty() {
        let _ = writeln!(s, "blob {{\n  threshold {threshold}");
        // A lone component's surface lies at radius * sqrt(1 - sqrt(threshold)).
        let k = (1.0 - threshold.sqrt()).sqrt();
        for &(x, r_eq) in drops {
            let _ = writeln!(s, "  sphere {{ {}, {:.6}, 1 }}", v(x), r_eq / k);
        }
        let _ = writeln!(s, "  material {{ WaterMaterial }}\n}}");
    }
    s
}

#[typetag::serde]
impl Stage for PovrayExport {
    fn info(&self) -> StageInfo {
        StageInfo::new(OUTPUT_GROUP)
            .output("povray")
            .read_key(Key::Particles)
            .reads(&[&PHASE, &POSITION, &MASS])
            .read_key(Key::resource(SURFACE_MESH))
    }

    fn validate(&self) -> Result<(), Vec<ParamError>> {
        let mut c = Checks::default();
        c.param(Self::PARAMS, "threshold", self.threshold as f64);
        c.finish()
    }

    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        let drops = water_drops(&ctx.read(&PHASE)?, &ctx.read(&POSITION)?, &ctx.read(&MASS)?);
        let text = if ctx.has_resource(SURFACE_MESH) {
            let mesh = ctx.resource::<TriangleMesh>(SURFACE_MESH)?;
            scene_text(ctx, Some(&mesh), &drops, self.threshold)
        } else {
            scene_text(ctx, None, &drops, self.threshold)
        };
        let path = frame_path(ctx, "povray", "frame", "pov")?;
        ctx.paths().write_output(&path, text.as_bytes())
    }
}
