//! The scene file: world, run settings, effects, outputs and the stage list (RON).

mod load;
mod stage_list;

use glam::Vec3;
use serde::{Deserialize, Serialize};

pub use crate::world::{
    Air, Camera, Domain, Facing, Fit, HeatSource, Light, Material, Object, Plane, Shape,
    SourceShape, View, World,
};
pub use load::{apply_override, load_scene, load_text, parse_scene, resolved_ron, LoadedScene};
pub use stage_list::StageList;

use crate::params::Checks;

impl Scene {
    /// What the stages see of the scene: its world, without the run settings and stages.
    pub fn world(&self) -> World {
        World {
            name: self.name.clone(),
            domain: self.domain.clone(),
            gravity: self.gravity,
            objects: self.objects.clone(),
            planes: self.planes.clone(),
            sources: self.sources.clone(),
            air: self.air.clone(),
            view: self.view.clone(),
        }
    }
}

/// A whole experiment. Every field has a documented default except `effects` and `stages`,
/// which a scene must state. Unknown keys are errors.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scene {
    /// Name of the experiment; the default run directory is `out/<name>` (default `"scene"`).
    #[serde(default = "default_name")]
    pub name: String,
    /// Seed of every random stream (default 0).
    #[serde(default)]
    pub seed: u64,
    /// Number of frames to simulate (default 100).
    #[serde(default = "default_frames")]
    pub frames: u32,
    /// Simulated time per frame, s (default 1/30).
    #[serde(default = "default_frame_time")]
    pub frame_time: f64,
    /// Substeps per frame for substep-rate stages (default 1).
    #[serde(default = "default_one")]
    pub substeps: u32,
    /// Heat stages advance `thermal_speedup` seconds of thermal time per second of motion
    /// (default 1). Ice in room air melts over hours while water moves over milliseconds; a
    /// speedup shows a whole melt in a run of short frames without changing any material
    /// constant. Energies in the report are in thermal time.
    #[serde(default = "default_speedup")]
    pub thermal_speedup: f64,
    /// Simulation box.
    #[serde(default)]
    pub domain: Domain,
    /// Gravity, m/s^2 (default (0, -9.81, 0)).
    #[serde(default = "default_gravity")]
    pub gravity: Vec3,
    /// Ice objects.
    #[serde(default)]
    pub objects: Vec<Object>,
    /// Floor, table tops, ceilings.
    #[serde(default)]
    pub planes: Vec<Plane>,
    /// Radiating heat sources.
    #[serde(default)]
    pub sources: Vec<HeatSource>,
    /// The surrounding air.
    #[serde(default)]
    pub air: Air,
    /// Effects switched on (`"radiation"`, `"conduction"`, `"air"`, `"melting"`, ...); a stage
    /// whose effect is not listed is dropped before the run. `icemelt stages` lists them.
    pub effects: Vec<String>,
    /// Outputs wanted besides the run report (`"particles_vtk"`, `"surface_vtk"`, ...).
    #[serde(default)]
    pub outputs: Vec<String>,
    /// Camera, lights and image size for the renderers (defaults frame the domain).
    #[serde(default)]
    pub view: View,
    /// Write outputs every N frames (default 1).
    #[serde(default = "default_one")]
    pub output_every: u32,
    /// The stages, as `(type: "Name", params: (...))`, in the order they run where their data
    /// access does not order them.
    pub stages: StageList,
}

fn default_name() -> String {
    "scene".into()
}
fn default_frames() -> u32 {
    100
}
fn default_frame_time() -> f64 {
    1.0 / 30.0
}
fn default_one() -> u32 {
    1
}
fn default_speedup() -> f64 {
    1.0
}
fn default_gravity() -> Vec3 {
    Vec3::new(0.0, -9.81, 0.0)
}

impl Scene {
    /// Checks every run setting and world value; each error names its field and the accepted
    /// range. Stage parameters are checked by the stages' own `validate`.
    pub fn check_values(&self) -> Vec<(String, String)> {
        let mut c = Checks::default();
        if self.name.is_empty()
            || !self
                .name
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || matches!(ch, '_' | '-' | '.'))
            || self.name.starts_with('.')
        {
            c.fail("name", format!("must be non-empty letters, digits, '_', '-', '.' (it names the run directory); got {:?}", self.name));
        }
        c.range("frames", self.frames as f64, 1.0, 10_000_000.0, "frames");
        c.above("frame_time", self.frame_time, 0.0, "s");
        if self.frame_time.is_finite() && self.frame_time > 0.0 {
            c.range("frame_time", self.frame_time, 0.0, 1e6, "s");
        }
        c.range("substeps", self.substeps as f64, 1.0, 100_000.0, "-");
        c.range("thermal_speedup", self.thermal_speedup, 1e-6, 1e9, "-");

        c.range(
            "output_every",
            self.output_every as f64,
            1.0,
            10_000_000.0,
            "frames",
        );
        if !self.gravity.is_finite() || self.gravity.length() > 1e4 {
            c.fail(
                "gravity",
                format!(
                    "must be finite with magnitude <= 1e4 m/s^2; got {}",
                    self.gravity
                ),
            );
        }
        self.domain.check(&mut c);
        self.view.check(&mut c);
        for (i, o) in self.objects.iter().enumerate() {
            o.check(&mut c, &format!("objects[{i}]"), &self.domain);
        }
        for (i, p) in self.planes.iter().enumerate() {
            p.check(&mut c, &format!("planes[{i}]"));
        }
        for (i, s) in self.sources.iter().enumerate() {
            s.check(&mut c, &format!("sources[{i}]"));
        }
        self.air.check(&mut c);
        for (list, what) in [(&self.effects, "effects"), (&self.outputs, "outputs")] {
            let mut seen = std::collections::BTreeSet::new();
            for e in list {
                if !seen.insert(e) {
                    c.fail(what, format!("'{e}' is listed twice"));
                }
            }
        }
        c.0.into_iter().map(|e| (e.field, e.message)).collect()
    }

    /// Length of one substep, s.
    pub fn substep_dt(&self) -> f64 {
        self.frame_time / self.substeps as f64
    }
}
