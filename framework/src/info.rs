//! What a stage declares: the fields and resources it reads and writes ([`Key`]), its effect,
//! output, rate and report group ([`StageInfo`]), and what a setup stage will lay down. The
//! planner and the residency plan work from these declarations alone.

use std::fmt;

use serde::Serialize;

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

/// What a setup stage will lay down ([`Stage::setup_plan`](crate::Stage::setup_plan)).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SetupPlan {
    /// Lattice cells along x, y, z.
    pub lattice: [u64; 3],
    /// At most this many particles.
    pub particles_max: u64,
    /// At most this many cells in the lattice's allocated bricks (the 8x8x8 bricks that can
    /// hold its particles; see [`crate::Lattice`]).
    pub brick_cells: u64,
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
    /// The cells of the bricks that can hold the lattice's particles.
    pub brick_cells: u64,
    /// The bound on particles.
    pub particles: u64,
    /// The stage that lays the lattice down (named in the refusal), if any.
    pub setup_stage: Option<String>,
}
