//! The [`Stage`] trait: one step of the simulation, with declared data access, effect and rate.

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::context::{SetupCtx, StageCtx};
use crate::error::StageError;
pub use crate::info::{Activity, Key, MemoryPlan, Rate, SetupPlan, StageInfo};
pub use crate::params::{Accepts, Checks, ParamDoc, ParamError};

/// One stage of the simulation.
///
/// Parameters are the implementing type's serde fields: a scene names the stage and gives
/// them as `(type: "Name", params: (...))`. Built-in stages use typetag for (de)serialisation;
/// the scene loader resolves names through the [`Registry`](crate::Registry), which also holds
/// stages from dynamic plugins.
#[typetag::serde(tag = "type", content = "params")]
pub trait Stage: Send {
    /// Declared access, effect, rate and report group.
    fn info(&self) -> StageInfo;

    /// Checks parameter ranges. Each error names the parameter and what would be accepted.
    fn validate(&self) -> Result<(), Vec<ParamError>> {
        Ok(())
    }

    /// Runs once before the first frame, with full access to the store (voxelisation, ...).
    fn init(&mut self, _setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }

    /// For a setup stage that lays down the lattice: its size and a bound on the particles
    /// it will create, computed from the scene without allocating (the scheduler estimates
    /// the run's memory from it before any `init`, see [`MemoryPlan`]).
    fn setup_plan(&self, _world: &crate::world::World) -> Option<SetupPlan> {
        None
    }

    /// Bytes this stage keeps per lattice cell (dense per-cell arrays), for the memory
    /// estimate made before `init`.
    fn bytes_per_cell(&self) -> u64 {
        0
    }

    /// Whether there is work this step. A skipped stage is counted, not run.
    fn activity(&self, _ctx: &StageCtx<'_>) -> Activity {
        Activity::Run
    }

    /// One step.
    fn run(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError>;

    /// Runs once after the last frame (flush outputs, ...).
    fn finish(&mut self, _ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        Ok(())
    }

    /// State the stage carries from frame to frame beyond its parameters (the initial
    /// totals, the frames listed in a collection file, ...), for a checkpoint. Encode it with
    /// [`crate::checkpoint::encode`]; the default is none. A stage whose later results depend
    /// on such state must save it, or a resumed run would drift from an uninterrupted one.
    fn save_state(&self) -> Result<Vec<u8>, StageError> {
        Ok(Vec::new())
    }

    /// Restores what [`Stage::save_state`] returned, on resume (in place of `init`).
    fn load_state(&mut self, _state: &[u8]) -> Result<(), StageError> {
        Ok(())
    }

    // The `*_caught` methods below are how the framework calls every method above: each turns
    // a panic into an error. Do not override them: as provided methods they are compiled with
    // the stage's type, so for a stage from a plugin they catch the panic inside the plugin,
    // whose runtime is not the host's (a panic unwinding across the library boundary would
    // abort the process). The framework calls each exactly once and catches nothing again.

    /// [`Stage::info`], a panic turned into an error.
    fn info_caught(&self) -> Result<StageInfo, StageError> {
        caught("panicked in info", || Ok(self.info()))
    }

    /// [`Stage::validate`], a panic turned into an error (the outer one).
    fn validate_caught(&self) -> Result<Result<(), Vec<ParamError>>, StageError> {
        caught("panicked in validate", || Ok(self.validate()))
    }

    /// [`Stage::init`], a panic turned into an error.
    fn init_caught(&mut self, setup: &mut SetupCtx<'_>) -> Result<(), StageError> {
        caught("panicked in init", || self.init(setup))
    }

    /// [`Stage::setup_plan`], a panic turned into an error.
    fn setup_plan_caught(
        &self,
        world: &crate::world::World,
    ) -> Result<Option<SetupPlan>, StageError> {
        caught("panicked in setup_plan", || Ok(self.setup_plan(world)))
    }

    /// [`Stage::bytes_per_cell`], a panic turned into an error.
    fn bytes_per_cell_caught(&self) -> Result<u64, StageError> {
        caught("panicked in bytes_per_cell", || Ok(self.bytes_per_cell()))
    }

    /// [`Stage::activity`], a panic turned into an error.
    fn activity_caught(&self, ctx: &StageCtx<'_>) -> Result<Activity, StageError> {
        caught("panicked in activity", || Ok(self.activity(ctx)))
    }

    /// [`Stage::run`], a panic turned into an error.
    fn run_caught(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        caught("panicked", || self.run(ctx))
    }

    /// [`Stage::finish`], a panic turned into an error.
    fn finish_caught(&mut self, ctx: &mut StageCtx<'_>) -> Result<(), StageError> {
        caught("panicked in finish", || self.finish(ctx))
    }

    /// [`Stage::save_state`], a panic turned into an error.
    fn save_state_caught(&self) -> Result<Vec<u8>, StageError> {
        caught("panicked in save_state", || self.save_state())
    }

    /// [`Stage::load_state`], a panic turned into an error.
    fn load_state_caught(&mut self, state: &[u8]) -> Result<(), StageError> {
        caught("panicked in load_state", || self.load_state(state))
    }
}

/// Runs `f`, turning a panic into `StageError::Other("<what>: <message>")`.
fn caught<T>(what: &str, f: impl FnOnce() -> Result<T, StageError>) -> Result<T, StageError> {
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(f))
        .unwrap_or_else(|p| Err(StageError::Other(format!("{what}: {}", panic_message(&*p)))))
}

/// The message of a caught panic's payload (`&str` or `String`), or "unknown panic".
pub(crate) fn panic_message(p: &(dyn std::any::Any + Send)) -> String {
    p.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| p.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// A stage type that can be registered: it has a name, a summary, parameter docs and defaults.
pub trait StageType: Stage + Serialize + DeserializeOwned + Default + 'static {
    /// Name used in scenes; must equal the typetag name.
    const NAME: &'static str;
    /// One-line description, with the paper's equation numbers where they apply.
    const SUMMARY: &'static str;
    /// One entry per parameter field.
    const PARAMS: &'static [ParamDoc];
}
