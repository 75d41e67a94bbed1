//! # icemelt-framework
//!
//! The machinery of icemelt, with no physics in it: a structure-of-arrays particle
//! [`Store`] with a voxel [`Lattice`], the [`Stage`] trait with declared data access, the RON
//! [`Scene`](scene::Scene), the [`Registry`] that resolves stage names (built-in or plugin),
//! the [`graph`] planner that orders and prunes stages, the [`Simulation`] scheduler, VTK
//! [`exporters`] and the run [`report`].

pub mod atomic;
pub mod checkpoint;
pub mod context;
pub mod error;
pub mod exporters;
pub mod field;
pub mod gpu;
pub mod graph;
pub mod info;
pub mod lattice;
pub mod mesh;
pub mod params;
pub mod plugin;
pub mod registry;
pub mod report;
pub mod residency;
pub mod resources;
pub mod run_dir;
pub mod scene;
pub mod scheduler;
pub mod stage;
pub mod store;
pub mod world;

pub use context::{Paths, SetupCtx, StageCtx, Time};
pub use error::{Error, GraphError, SceneError, StageError};
pub use field::{Declares, Field, FieldKind, FieldSpec, Value};
pub use lattice::Lattice;
pub use registry::{Origin, Registry};
pub use scheduler::Simulation;
pub use stage::{
    Accepts, Activity, Checks, Key, MemoryPlan, ParamDoc, ParamError, Rate, SetupPlan, Stage,
    StageInfo, StageType,
};
pub use store::Store;

/// Re-exported so stage crates use the same versions.
pub use bytemuck;
pub use glam;
pub use typetag;
#[cfg(feature = "gpu")]
pub use wgpu;
