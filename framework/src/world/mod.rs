//! The world a scene sets up, as the stages see it: the domain, gravity, the objects, the
//! floors, tables and ceilings, the heat sources, the air and the view. Its types are the
//! scene file's (`crate::scene` reads them); [`World`] is the part of a scene a stage is given,
//! without the run settings and the stage list.

pub mod objects;
pub mod view;

use glam::Vec3;

pub use objects::{
    Air, Domain, Facing, Fit, HeatSource, Material, Object, Plane, Shape, SourceShape,
};
pub use view::{Camera, Light, View};

/// The physical setup of a scene: what the stages read of it.
#[derive(Clone, Debug)]
pub struct World {
    /// The scene's name (for titles of exported files).
    pub name: String,
    /// The simulation box.
    pub domain: Domain,
    /// Gravity, m/s^2.
    pub gravity: Vec3,
    /// The ice objects.
    pub objects: Vec<Object>,
    /// Floors, tables and ceilings.
    pub planes: Vec<Plane>,
    /// Radiant heat sources.
    pub sources: Vec<HeatSource>,
    /// The surrounding air.
    pub air: Air,
    /// The camera and lights of rendered frames.
    pub view: View,
}
