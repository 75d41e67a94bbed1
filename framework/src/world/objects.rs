//! What is in the world: domain, objects, planes, heat sources and air. Plain data with SI
//! units and documented defaults; the physics that uses it lives in the stages.

use glam::{Vec2, Vec3};
use serde::{Deserialize, Serialize};

use crate::params::Checks;

/// The simulation box. Particles live inside it; walls are at its faces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Domain {
    /// Minimum corner, m.
    pub min: Vec3,
    /// Maximum corner, m.
    pub max: Vec3,
}

impl Default for Domain {
    fn default() -> Self {
        Domain {
            min: Vec3::splat(-0.08),
            max: Vec3::new(0.08, 0.16, 0.08),
        }
    }
}

/// Thermal properties of an object's material. Defaults: ice at atmospheric pressure.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Material {
    /// Density, kg/m^3 (ice: 917).
    pub density: f32,
    /// Specific heat capacity, J/(kg K) (ice: 2100).
    pub specific_heat: f32,
    /// Thermal conductivity, W/(m K) (ice: 2.2).
    pub conductivity: f32,
    /// Latent heat of fusion, J/kg (ice: 333.5e3).
    pub latent_heat: f32,
    /// Melting point, K (ice: 273.15).
    pub melting_point: f32,
}

impl Default for Material {
    fn default() -> Self {
        Material {
            density: 917.0,
            specific_heat: 2100.0,
            conductivity: 2.2,
            latent_heat: 333.5e3,
            melting_point: 273.15,
        }
    }
}

/// How a mesh is scaled into the scene.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Fit {
    /// Multiply the file's coordinates by this factor.
    Scale(f32),
    /// Scale so the bounding box is this tall (along y), m.
    Height(f32),
    /// Scale so the longest side of the bounding box has this length, m.
    Longest(f32),
}

/// Geometry of an object, centred on the object's `center`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum Shape {
    /// Axis-aligned box with edge lengths `size`, m.
    Box {
        /// Edge lengths along x, y, z, m.
        size: Vec3,
    },
    /// Sphere.
    Sphere {
        /// Radius, m.
        radius: f32,
    },
    /// Upright cylinder (axis along y).
    Cylinder {
        /// Radius, m.
        radius: f32,
        /// Height, m.
        height: f32,
    },
    /// Hanging icicle: a cone along -y from a flat top of `radius` to a tip, `length` long.
    Icicle {
        /// Radius at the top, m.
        radius: f32,
        /// Length from top to tip, m.
        length: f32,
    },
    /// Triangle mesh from an OBJ file (resolved against the scene directory, then the model
    /// directory).
    Mesh {
        /// File path.
        path: String,
        /// Scaling.
        fit: Fit,
    },
}

/// An ice object.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Object {
    /// Name used in messages.
    #[serde(default)]
    pub name: String,
    /// Geometry.
    pub shape: Shape,
    /// Centre of the object's bounding box, m.
    pub center: Vec3,
    /// Initial temperature, K (default 263.15).
    #[serde(default = "default_ice_temperature")]
    pub temperature: f32,
    /// Material (default ice).
    #[serde(default)]
    pub material: Material,
}

fn default_ice_temperature() -> f32 {
    263.15
}

/// Which side of a plane is solid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Facing {
    /// Solid below, surface faces +y (floor, table top).
    Up,
    /// Solid above, surface faces -y (ceiling).
    Down,
}

/// A horizontal plane: floor, table top or ceiling.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plane {
    /// Name used in messages.
    #[serde(default)]
    pub name: String,
    /// Height of the surface, m.
    pub height: f32,
    /// Which side is solid (default `Up`).
    #[serde(default = "default_facing")]
    pub facing: Facing,
    /// Extent in x and z (min, max), m; `None` = infinite (a floor).
    #[serde(default)]
    pub rect: Option<(Vec2, Vec2)>,
    /// Surface temperature, K; `None` = adiabatic (no contact heat).
    #[serde(default)]
    pub temperature: Option<f32>,
    /// Contact heat-transfer coefficient with touching particles, W/(m^2 K) (default 50).
    #[serde(default = "default_contact")]
    pub contact_coefficient: f32,
    /// The surface temperature over time: `(heat time, s; temperature, K)` points, linear
    /// between them and held before the first and after the last. Heat time runs
    /// `thermal_speedup` times the scene's time (what the heat stages integrate over). With
    /// points it replaces `temperature` (a plate that is cooled, then warmed).
    #[serde(default)]
    pub schedule: Vec<(f32, f32)>,
}

fn default_facing() -> Facing {
    Facing::Up
}
fn default_contact() -> f32 {
    50.0
}

/// Geometry of a heat source.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub enum SourceShape {
    /// Rectangular radiating panel.
    Panel {
        /// Centre, m.
        center: Vec3,
        /// Direction the radiating face looks at (normalised on use).
        normal: Vec3,
        /// Width and height, m.
        size: Vec2,
    },
    /// Isotropic point radiator.
    Point {
        /// Position, m.
        position: Vec3,
        /// Radiant power, W.
        power: f32,
    },
}

/// A radiating heat source.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeatSource {
    /// Name used in messages.
    #[serde(default)]
    pub name: String,
    /// Geometry.
    pub shape: SourceShape,
    /// Surface temperature, K (panels).
    #[serde(default = "default_source_temperature")]
    pub temperature: f32,
    /// Emissivity in (0, 1] (default 0.97).
    #[serde(default = "default_emissivity")]
    pub emissivity: f32,
}

fn default_source_temperature() -> f32 {
    500.0
}
fn default_emissivity() -> f32 {
    0.97
}

/// The surrounding air.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Air {
    /// Temperature, K (default 293.15).
    pub temperature: f32,
    /// Heat-transfer coefficient of the exposed surface, W/(m^2 K) (default 10, natural
    /// convection).
    pub coefficient: f32,
}

impl Default for Air {
    fn default() -> Self {
        Air {
            temperature: 293.15,
            coefficient: 10.0,
        }
    }
}

/// Largest temperature accepted anywhere, K.
pub const MAX_TEMPERATURE: f64 = 10_000.0;

/// Checks a temperature field: finite, in [1, MAX_TEMPERATURE] K.
fn temperature(c: &mut Checks, field: &str, value: f32) {
    c.range(field, value as f64, 1.0, MAX_TEMPERATURE, "K");
}

fn finite_vec(c: &mut Checks, field: &str, v: Vec3) {
    if !v.is_finite() {
        c.fail(field, format!("must be finite; got {v}"));
    }
}

impl Domain {
    pub(crate) fn check(&self, c: &mut Checks) {
        finite_vec(c, "domain.min", self.min);
        finite_vec(c, "domain.max", self.max);
        if self.min.cmpge(self.max).any() {
            c.fail(
                "domain",
                format!(
                    "min {} must be below max {} on every axis",
                    self.min, self.max
                ),
            );
        }
    }
    /// Whether a point lies inside (faces included).
    pub fn contains(&self, p: Vec3) -> bool {
        p.cmpge(self.min).all() && p.cmple(self.max).all()
    }
}

impl Material {
    fn check(&self, c: &mut Checks, at: &str) {
        c.above(&format!("{at}.density"), self.density as f64, 0.0, "kg/m^3");
        c.above(
            &format!("{at}.specific_heat"),
            self.specific_heat as f64,
            0.0,
            "J/(kg K)",
        );
        c.range(
            &format!("{at}.conductivity"),
            self.conductivity as f64,
            0.0,
            1e4,
            "W/(m K)",
        );
        c.above(
            &format!("{at}.latent_heat"),
            self.latent_heat as f64,
            0.0,
            "J/kg",
        );
        temperature(c, &format!("{at}.melting_point"), self.melting_point);
    }
}

impl Shape {
    /// Half extents of the bounding box, m; `None` for meshes (known only once loaded).
    pub fn half_extent(&self) -> Option<Vec3> {
        match self {
            Shape::Box { size } => Some(*size * 0.5),
            Shape::Sphere { radius } => Some(Vec3::splat(*radius)),
            Shape::Cylinder { radius, height } => Some(Vec3::new(*radius, height * 0.5, *radius)),
            Shape::Icicle { radius, length } => Some(Vec3::new(*radius, length * 0.5, *radius)),
            Shape::Mesh { .. } => None,
        }
    }
    fn check(&self, c: &mut Checks, at: &str) {
        let pos = |c: &mut Checks, f: &str, v: f32| {
            c.above(&format!("{at}.{f}"), v as f64, 0.0, "m");
        };
        match self {
            Shape::Box { size } => {
                if !size.is_finite() || size.cmple(Vec3::ZERO).any() {
                    c.fail(
                        &format!("{at}.size"),
                        format!("every edge must be a finite length > 0 m; got {size}"),
                    );
                }
            }
            Shape::Sphere { radius } => pos(c, "radius", *radius),
            Shape::Cylinder { radius, height } => {
                pos(c, "radius", *radius);
                pos(c, "height", *height);
            }
            Shape::Icicle { radius, length } => {
                pos(c, "radius", *radius);
                pos(c, "length", *length);
            }
            Shape::Mesh { path, fit } => {
                if path.trim().is_empty() {
                    c.fail(&format!("{at}.path"), "must name an OBJ file");
                }
                let (name, v) = match fit {
                    Fit::Scale(v) => ("Scale", *v),
                    Fit::Height(v) => ("Height", *v),
                    Fit::Longest(v) => ("Longest", *v),
                };
                c.above(
                    &format!("{at}.fit.{name}"),
                    v as f64,
                    0.0,
                    if name == "Scale" { "-" } else { "m" },
                );
            }
        }
    }
}

impl Object {
    pub(crate) fn check(&self, c: &mut Checks, at: &str, domain: &Domain) {
        finite_vec(c, &format!("{at}.center"), self.center);
        temperature(c, &format!("{at}.temperature"), self.temperature);
        self.material.check(c, &format!("{at}.material"));
        self.shape.check(c, &format!("{at}.shape"));
        if let Some(h) = self.shape.half_extent() {
            if h.is_finite() && self.center.is_finite() {
                let (lo, hi) = (self.center - h, self.center + h);
                // An object may touch the domain's faces: allow f32 rounding of centre +- half size.
                let slack = Vec3::splat(1e-6) * (domain.max - domain.min).max_element();
                let inside = |p: Vec3| {
                    p.cmpge(domain.min - slack).all() && p.cmple(domain.max + slack).all()
                };
                if !inside(lo) || !inside(hi) {
                    c.fail(
                        at,
                        format!(
                            "object spans {lo} .. {hi}, outside the domain {} .. {}; move it or enlarge the domain",
                            domain.min, domain.max
                        ),
                    );
                }
            }
        }
    }
}

impl Plane {
    /// Whether the plane exchanges heat by contact: it has a temperature or a schedule.
    pub fn has_temperature(&self) -> bool {
        self.temperature.is_some() || !self.schedule.is_empty()
    }

    /// The surface temperature at heat time `t` (s), K: the schedule's where it has points,
    /// else `temperature`; `None` for an adiabatic plane.
    pub fn temperature_at(&self, t: f64) -> Option<f32> {
        let s = &self.schedule;
        let (first, last) = match (s.first(), s.last()) {
            (Some(f), Some(l)) => (*f, *l),
            _ => return self.temperature,
        };
        if t <= first.0 as f64 {
            return Some(first.1);
        }
        if t >= last.0 as f64 {
            return Some(last.1);
        }
        let k = s.partition_point(|p| (p.0 as f64) <= t);
        let (a, b) = (s[k - 1], s[k]);
        let f = (t - a.0 as f64) / (b.0 - a.0) as f64;
        Some((a.1 as f64 + f * (b.1 - a.1) as f64) as f32)
    }

    pub(crate) fn check(&self, c: &mut Checks, at: &str) {
        c.range(&format!("{at}.height"), self.height as f64, -1e6, 1e6, "m");
        if let Some(t) = self.temperature {
            temperature(c, &format!("{at}.temperature"), t);
        }
        for (i, &(t, k)) in self.schedule.iter().enumerate() {
            let here = format!("{at}.schedule[{i}]");
            c.range(&format!("{here}.0"), t as f64, 0.0, 1e12, "s of heat time");
            temperature(c, &format!("{here}.1"), k);
            if i > 0 && t <= self.schedule[i - 1].0 {
                c.fail(
                    &format!("{here}.0"),
                    format!(
                        "the schedule's times must rise; got {t} s after {} s",
                        self.schedule[i - 1].0
                    ),
                );
            }
        }
        c.range(
            &format!("{at}.contact_coefficient"),
            self.contact_coefficient as f64,
            0.0,
            1e6,
            "W/(m^2 K)",
        );
        if let Some((lo, hi)) = self.rect {
            if !lo.is_finite() || !hi.is_finite() || lo.cmpge(hi).any() {
                c.fail(
                    &format!("{at}.rect"),
                    format!(
                        "must be finite (min, max) with min < max in x and z; got {lo} .. {hi}"
                    ),
                );
            }
        }
    }
}

impl HeatSource {
    pub(crate) fn check(&self, c: &mut Checks, at: &str) {
        temperature(c, &format!("{at}.temperature"), self.temperature);
        c.range(
            &format!("{at}.emissivity"),
            self.emissivity as f64,
            1e-6,
            1.0,
            "-",
        );
        match &self.shape {
            SourceShape::Panel {
                center,
                normal,
                size,
            } => {
                finite_vec(c, &format!("{at}.shape.center"), *center);
                if !normal.is_finite() || normal.length() < 1e-6 {
                    c.fail(
                        &format!("{at}.shape.normal"),
                        format!("must be a finite non-zero vector; got {normal}"),
                    );
                }
                if !size.is_finite() || size.cmple(Vec2::ZERO).any() {
                    c.fail(
                        &format!("{at}.shape.size"),
                        format!("must be finite lengths > 0 m; got {size}"),
                    );
                }
            }
            SourceShape::Point { position, power } => {
                finite_vec(c, &format!("{at}.shape.position"), *position);
                c.range(&format!("{at}.shape.power"), *power as f64, 0.0, 1e9, "W");
            }
        }
    }
}

impl Air {
    pub(crate) fn check(&self, c: &mut Checks) {
        temperature(c, "air.temperature", self.temperature);
        c.range(
            "air.coefficient",
            self.coefficient as f64,
            0.0,
            1e6,
            "W/(m^2 K)",
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plate(temperature: Option<f32>, schedule: Vec<(f32, f32)>) -> Plane {
        Plane {
            name: "plate".into(),
            height: 0.0,
            facing: Facing::Up,
            rect: None,
            temperature,
            contact_coefficient: 50.0,
            schedule,
        }
    }

    #[test]
    fn a_schedule_is_linear_between_its_points_and_held_beyond_them() {
        let p = plate(Some(250.0), vec![(600.0, 253.15), (660.0, 303.15)]);
        assert!(p.has_temperature());
        assert_eq!(p.temperature_at(0.0), Some(253.15));
        assert_eq!(p.temperature_at(600.0), Some(253.15));
        assert!((p.temperature_at(630.0).unwrap() - 278.15).abs() < 1e-4);
        assert_eq!(p.temperature_at(1e6), Some(303.15));
        // Without points the plane's temperature; with neither, adiabatic.
        assert_eq!(plate(Some(250.0), vec![]).temperature_at(5.0), Some(250.0));
        let adiabatic = plate(None, vec![]);
        assert!(!adiabatic.has_temperature() && adiabatic.temperature_at(5.0).is_none());
        assert!(plate(None, vec![(0.0, 280.0)]).has_temperature());
    }

    #[test]
    fn a_schedule_whose_times_do_not_rise_is_refused_naming_the_point() {
        let mut c = Checks::default();
        plate(None, vec![(10.0, 280.0), (10.0, 290.0)]).check(&mut c, "planes[0]");
        let e = c.finish().unwrap_err();
        let text: Vec<String> = e.iter().map(|e| e.to_string()).collect();
        assert!(
            text.iter()
                .any(|t| t.contains("planes[0].schedule[1].0") && t.contains("must rise")),
            "{text:?}"
        );
        let mut c = Checks::default();
        plate(None, vec![(10.0, -5.0)]).check(&mut c, "planes[0]");
        let e = c.finish().unwrap_err();
        assert!(
            e[0].to_string().contains("planes[0].schedule[0].1"),
            "{}",
            e[0]
        );
    }
}
