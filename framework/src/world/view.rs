//! How pictures of a scene are taken: camera, lights and image size, shared by every renderer
//! (the ray tracer, the POV-Ray export). Everything has a default framed on the domain.

use glam::Vec3;
use serde::{Deserialize, Serialize};

use super::objects::Domain;
use crate::params::Checks;

/// A pinhole camera.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Camera {
    /// Eye position, m.
    pub position: Vec3,
    /// Point looked at, m.
    pub look_at: Vec3,
    /// Vertical field of view, degrees (default 40).
    #[serde(default = "default_fov")]
    pub fov_deg: f32,
}

fn default_fov() -> f32 {
    40.0
}

/// A point light.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Light {
    /// Position, m.
    pub position: Vec3,
    /// Brightness relative to 1 (default 1).
    #[serde(default = "default_intensity")]
    pub intensity: f32,
}

fn default_intensity() -> f32 {
    1.0
}

/// Camera, lights and picture size.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct View {
    /// The camera; `None`: in front of the domain, slightly above, framing it.
    pub camera: Option<Camera>,
    /// Point lights; empty: one above and to the left of the camera.
    pub lights: Vec<Light>,
    /// Image width and height, pixels (default 720 x 720, the paper's).
    pub size: Option<(u32, u32)>,
}

impl View {
    /// The camera to use for `domain`.
    pub fn camera_for(&self, domain: &Domain) -> Camera {
        self.camera.clone().unwrap_or_else(|| {
            let centre = 0.5 * (domain.min + domain.max);
            let extent = (domain.max - domain.min).max_element();
            let look_at = Vec3::new(centre.x, domain.min.y + 0.35 * extent, centre.z);
            Camera {
                position: look_at + Vec3::new(0.25, 0.55, 1.0).normalize() * 1.7 * extent,
                look_at,
                fov_deg: default_fov(),
            }
        })
    }

    /// The lights to use for `domain`.
    pub fn lights_for(&self, domain: &Domain) -> Vec<Light> {
        if !self.lights.is_empty() {
            return self.lights.clone();
        }
        let cam = self.camera_for(domain);
        let extent = (domain.max - domain.min).max_element();
        vec![Light {
            position: cam.look_at + Vec3::new(-0.8, 1.6, 0.9).normalize() * 4.0 * extent,
            intensity: 1.0,
        }]
    }

    /// The image size, pixels.
    pub fn size(&self) -> (u32, u32) {
        self.size.unwrap_or((720, 720))
    }

    pub(crate) fn check(&self, c: &mut Checks) {
        if let Some(cam) = &self.camera {
            if !cam.position.is_finite() || !cam.look_at.is_finite() {
                c.fail("view.camera", "position and look_at must be finite (m)");
            } else if cam.position.distance(cam.look_at) < 1e-6 {
                c.fail("view.camera", "position and look_at must differ");
            }
            c.range(
                "view.camera.fov_deg",
                cam.fov_deg as f64,
                1.0,
                170.0,
                "degrees",
            );
        }
        for (i, l) in self.lights.iter().enumerate() {
            if !l.position.is_finite() {
                c.fail(&format!("view.lights[{i}].position"), "must be finite (m)");
            }
            c.range(
                &format!("view.lights[{i}].intensity"),
                l.intensity as f64,
                0.0,
                1e6,
                "-",
            );
        }
        if let Some((w, h)) = self.size {
            c.range("view.size.0", w as f64, 1.0, 16384.0, "pixels");
            c.range("view.size.1", h as f64, 1.0, 16384.0, "pixels");
        }
    }
}
