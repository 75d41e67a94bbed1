//! The [`Stage`] trait: one step of the simulation, with declared data access, effect and rate.

use std::fmt;

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::context::{SetupCtx, StageCtx};
use crate::error::StageError;
use crate::field::{Declares, FieldSpec};

/// Something a stage reads or writes. Declarations are the contract: the scheduler orders,
/// prunes and (later) moves data between host and device from them, and a stage's context
/// refuses any access that was not declared.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize)]
pub enum Key {
    /// A particle field (column), by name.
    Field(String),
    /// Every particle field (exporters).
    AllFields,
    /// A named resource (a mesh, a grid, ...): a per-step product, ordered producer -> consumer.
    Resource(String),
    /// The particle set itself: adding or removing particles, the lattice map.
    Particles,
}

impl Key {
    /// Shorthand for a field key.
    pub fn field(name: &str) -> Key {
        Key::Field(name.to_string())
    }
    /// Shorthand for a resource key.
    pub fn resource(name: &str) -> Key {
        Key::Resource(name.to_string())
    }
    /// Whether an access to `self` and one to `other` touch the same data.
    pub fn overlaps(&self, other: &Key) -> bool {
        match (self, other) {
            (Key::AllFields, Key::Field(_) | Key::AllFields) | (Key::Field(_), Key::AllFields) => {
                true
            }
            (a, b) => a == b,
        }
    }
}

impl fmt::Display for Key {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Key::Field(n) => write!(f, "{n}"),
            Key::AllFields => write!(f, "<all fields>"),
            Key::Resource(n) => write!(f, "resource:{n}"),
            Key::Particles => write!(f, "<particles>"),
        }
    }
}

/// How often a stage runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum Rate {
    /// Only its `init` runs, before the first frame (voxelisation, ...).
    Setup,
    /// Every substep, with the substep's dt.
    Substep,
    /// Once per frame, with the frame time as dt.
    Frame,
    /// Every N frames (N >= 1), with N frame times as dt.
    EveryFrames(u32),
    /// On the frames whose files are written (`output_every`, the last frame, and the initial
    /// state when the run starts): producers that only feed file outputs, like a surface mesh.
    OutputFrames,
}

impl fmt::Display for Rate {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Rate::Setup => write!(f, "setup"),
            Rate::Substep => write!(f, "every substep"),
            Rate::Frame => write!(f, "every frame"),
            Rate::EveryFrames(n) => write!(f, "every {n} frames"),
            Rate::OutputFrames => write!(f, "on output frames"),
        }
    }
}

/// What a stage declares about itself; computed once per run from its parameters.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StageInfo {
    /// Data it reads.
    pub reads: Vec<Key>,
    /// Data it writes (a read-modify-write is listed in both).
    pub writes: Vec<Key>,
    /// Fields it needs to exist (created before any `init`).
    pub fields: Vec<FieldSpec>,
    /// The physical effect it simulates (`"radiation"`, `"air"`, `"melting"`, ...). `None`:
    /// core machinery that is on whenever something needs it.
    pub effect: Option<&'static str>,
    /// The output it produces (`"particles_vtk"`, `"report"`, ...); `None` for simulation stages.
    /// An output stage runs only if the scene asks for its output.
    pub output: Option<&'static str>,
    /// How often it runs.
    pub rate: Rate,
    /// Column of the paper's Table 2 / 3 its time is reported under (`"heat transfer"`, ...).
    pub group: &'static str,
    /// Whether it has a device (GPU) path: with a GPU in use it then runs on the device
    /// mirrors of the columns it declares ([`crate::residency`]).
    pub gpu: bool,
    /// Capabilities it offers other stages (free-form names, e.g. a model variant).
    pub provides: Vec<&'static str>,
    /// Capabilities some other live stage must offer ([`StageInfo::provides`]); the plan is
    /// refused, naming both, when none does.
    pub requires: Vec<(&'static str, &'static str)>,
}

impl StageInfo {
    /// A frame-rate simulation stage with no access declared yet.
    pub fn new(group: &'static str) -> Self {
        StageInfo {
            reads: vec![],
            writes: vec![],
            fields: vec![],
            effect: None,
            output: None,
            rate: Rate::Frame,
            group,
            gpu: false,
            provides: vec![],
            requires: vec![],
        }
    }
    /// Offers a capability to other stages.
    pub fn provides(mut self, capability: &'static str) -> Self {
        self.provides.push(capability);
        self
    }
    /// Needs a capability from another live stage; `hint` says what would offer it.
    pub fn requires(mut self, capability: &'static str, hint: &'static str) -> Self {
        self.requires.push((capability, hint));
        self
    }
    /// Declares a device path (see [`StageInfo::gpu`]).
    pub fn gpu(mut self) -> Self {
        self.gpu = true;
        self
    }
    /// Adds read fields, registering their specs.
    pub fn reads(mut self, fields: &[&dyn Declares]) -> Self {
        for f in fields {
            let spec = f.field_spec();
            self.reads.push(Key::field(spec.name));
            self.declare(spec);
        }
        self
    }
    /// Adds written fields, registering their specs.
    pub fn writes(mut self, fields: &[&dyn Declares]) -> Self {
        for f in fields {
            let spec = f.field_spec();
            self.writes.push(Key::field(spec.name));
            self.declare(spec);
        }
        self
    }
    /// Adds read-modify-write fields (listed in both reads and writes).
    pub fn updates(self, fields: &[&dyn Declares]) -> Self {
        self.reads(fields).writes(fields)
    }
    fn declare(&mut self, spec: FieldSpec) {
        if !self.fields.iter().any(|s| s.name == spec.name) {
            self.fields.push(spec);
        }
    }
    /// Adds a read key.
    pub fn read_key(mut self, key: Key) -> Self {
        self.reads.push(key);
        self
    }
    /// Adds a written key.
    pub fn write_key(mut self, key: Key) -> Self {
        self.writes.push(key);
        self
    }
    /// Declares fields that must exist without reading or writing them (a field only an
    /// exporter or a later plugin reads by name).
    pub fn fields(mut self, fields: &[&dyn Declares]) -> Self {
        for f in fields {
            self.declare(f.field_spec());
        }
        self
    }
    /// Sets the effect.
    pub fn effect(mut self, effect: &'static str) -> Self {
        self.effect = Some(effect);
        self
    }
    /// Marks the stage as the producer of an output.
    pub fn output(mut self, output: &'static str) -> Self {
        self.output = Some(output);
        self
    }
    /// Sets the rate.
    pub fn rate(mut self, rate: Rate) -> Self {
        self.rate = rate;
        self
    }
    /// Whether the stage may read `key`.
    pub fn may_read(&self, key: &Key) -> bool {
        self.reads
            .iter()
            .chain(&self.writes)
            .any(|k| k.overlaps(key) && !matches!((k, key), (Key::Field(_), Key::AllFields)))
    }
    /// Whether the stage may write `key`.
    pub fn may_write(&self, key: &Key) -> bool {
        self.writes
            .iter()
            .any(|k| k.overlaps(key) && !matches!((k, key), (Key::Field(_), Key::AllFields)))
    }
}

/// Whether a stage has work this step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Activity {
    /// Run it.
    Run,
    /// Nothing to do; the reason is counted in the report.
    Skip(&'static str),
}

/// What a setup stage will lay down ([`Stage::setup_plan`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SetupPlan {
    /// Lattice cells along x, y, z.
    pub lattice: [u64; 3],
    /// At most this many particles.
    pub particles_max: u64,
    /// Bytes of scratch memory the stage needs in `init` beyond the lattice.
    pub scratch_bytes: u64,
}

/// The memory a scene will need, estimated before anything is allocated.
#[derive(Clone, Debug, PartialEq)]
pub struct MemoryPlan {
    /// Total, bytes.
    pub bytes: u64,
    /// The lattice's cells.
    pub cells: u64,
    /// The bound on particles.
    pub particles: u64,
    /// The stage that lays the lattice down (named in the refusal), if any.
    pub setup_stage: Option<String>,
}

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
    fn setup_plan(&self, _scene: &crate::scene::Scene) -> Option<SetupPlan> {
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
        scene: &crate::scene::Scene,
    ) -> Result<Option<SetupPlan>, StageError> {
        caught("panicked in setup_plan", || Ok(self.setup_plan(scene)))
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

/// A parameter value that is out of range.
#[derive(Clone, Debug, PartialEq)]
pub struct ParamError {
    /// Parameter name (a path inside the stage's params, e.g. `"h"` or `"source.size"`).
    pub field: String,
    /// What is wrong and what would be accepted.
    pub message: String,
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.field, self.message)
    }
}

/// Collects parameter checks.
#[derive(Debug, Default)]
pub struct Checks(pub Vec<ParamError>);

impl Checks {
    /// Requires `lo <= v <= hi` and finite; `unit` is shown in the message.
    pub fn range(&mut self, field: &str, v: f64, lo: f64, hi: f64, unit: &str) -> &mut Self {
        if !v.is_finite() || v < lo || v > hi {
            self.0.push(ParamError {
                field: field.to_string(),
                message: format!("must be a finite number in [{lo}, {hi}] {unit}; got {v}"),
            });
        }
        self
    }
    /// Requires a finite number strictly greater than `lo`.
    pub fn above(&mut self, field: &str, v: f64, lo: f64, unit: &str) -> &mut Self {
        if !v.is_finite() || v <= lo {
            self.0.push(ParamError {
                field: field.to_string(),
                message: format!("must be a finite number greater than {lo} {unit}; got {v}"),
            });
        }
        self
    }
    /// Checks `v` against the entry `name` of a stage's parameter table (its
    /// [`StageType::PARAMS`]): the range there is the one `icemelt stages` shows.
    pub fn param(&mut self, table: &[ParamDoc], name: &str, v: f64) -> &mut Self {
        match table.iter().find(|p| p.name == name) {
            Some(p) => match p.accepts {
                Accepts::Any => self,
                Accepts::Range(lo, hi) => self.range(name, v, lo, hi, p.unit),
                Accepts::Above(lo) => self.above(name, v, lo, p.unit),
            },
            None => self.fail(
                name,
                "is not in the stage's parameter table (a defect of the stage: add it to PARAMS)",
            ),
        }
    }
    /// Adds an arbitrary failed check.
    pub fn fail(&mut self, field: &str, message: impl Into<String>) -> &mut Self {
        self.0.push(ParamError {
            field: field.to_string(),
            message: message.into(),
        });
        self
    }
    /// The result.
    pub fn finish(&mut self) -> Result<(), Vec<ParamError>> {
        if self.0.is_empty() {
            Ok(())
        } else {
            Err(std::mem::take(&mut self.0))
        }
    }
}

/// Documentation of one parameter, shown by `icemelt stages`, and the values it accepts,
/// checked by [`Checks::param`]: one table per stage drives both. The default value is taken
/// from the type's `Default`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParamDoc {
    /// Field name as written in a scene (`a.b` for a field `b` inside `a`, `a.V.b` inside the
    /// variant `V` of `a`).
    pub name: &'static str,
    /// SI unit, or `"-"`.
    pub unit: &'static str,
    /// Meaning (the accepted values are in `accepts`).
    pub doc: &'static str,
    /// The numbers accepted.
    pub accepts: Accepts,
}

/// The numbers a parameter accepts.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Accepts {
    /// Anything its type holds (or a rule `validate` states in words).
    Any,
    /// A finite number in `[lo, hi]`.
    Range(f64, f64),
    /// A finite number greater than `lo`.
    Above(f64),
}

impl ParamDoc {
    /// A parameter that accepts anything its type holds.
    pub const fn new(name: &'static str, unit: &'static str, doc: &'static str) -> Self {
        ParamDoc {
            name,
            unit,
            doc,
            accepts: Accepts::Any,
        }
    }
    /// Accepts a finite number in `[lo, hi]`.
    pub const fn range(mut self, lo: f64, hi: f64) -> Self {
        self.accepts = Accepts::Range(lo, hi);
        self
    }
    /// Accepts a finite number greater than `lo`.
    pub const fn above(mut self, lo: f64) -> Self {
        self.accepts = Accepts::Above(lo);
        self
    }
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
