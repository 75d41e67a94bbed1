//! Error types of the framework. Every variant says whether it is the user's input
//! ([`Error::is_bad_input`], exit code 2) or an internal failure (exit code 1).

use std::path::PathBuf;

use thiserror::Error;

use crate::resources::ResourceError;
use crate::store::StoreError;

/// Failure inside a stage.
#[derive(Debug, Error)]
pub enum StageError {
    /// Store access failed (undeclared or mistyped field).
    #[error(transparent)]
    Store(#[from] StoreError),
    /// Resource access failed.
    #[error(transparent)]
    Resource(#[from] ResourceError),
    /// An access the stage did not declare.
    #[error("{0} that its info() does not declare")]
    Undeclared(String),
    /// The user's input is unusable (a mesh that cannot be read, an object outside the
    /// domain, ...). Reported with exit code 2.
    #[error("{0}")]
    Input(String),
    /// A file could not be written or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// Any other failure.
    #[error("{0}")]
    Other(String),
}

/// A failed kernel, device or adapter inside a stage's device path.
impl From<crate::gpu::GpuError> for StageError {
    fn from(e: crate::gpu::GpuError) -> Self {
        StageError::Other(e.to_string())
    }
}

impl StageError {
    /// An input error with a message.
    pub fn input(msg: impl Into<String>) -> Self {
        StageError::Input(msg.into())
    }
    /// An I/O error on a path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        StageError::Io {
            path: path.into(),
            source,
        }
    }
}

/// A problem with the scene file or its values.
#[derive(Debug, Error)]
pub enum SceneError {
    /// The scene file could not be read.
    #[error("{path}: cannot read scene: {source}")]
    Read {
        /// Scene path.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// RON syntax or type error at a position.
    #[error("{file}:{line}:{col}: {message}")]
    Parse {
        /// Scene file (or `<--set ...>`).
        file: String,
        /// 1-based line.
        line: usize,
        /// 1-based column.
        col: usize,
        /// What went wrong, and what would be accepted.
        message: String,
    },
    /// A value is out of range, not finite, or inconsistent; names the field.
    #[error("{file}: {field}: {message}")]
    Value {
        /// Scene file.
        file: String,
        /// Path of the field, e.g. `objects[0].temperature` or `stages[2] (AirHeat).h`.
        field: String,
        /// What is wrong and what would be accepted.
        message: String,
    },
    /// Several value errors at once.
    #[error("{}", .0.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("\n"))]
    Many(Vec<SceneError>),
}

/// A problem building the stage graph.
#[derive(Debug, Error, PartialEq)]
pub enum GraphError {
    /// The ordering constraints form a cycle.
    #[error("stage ordering has a cycle: {}", .0.join(" -> "))]
    Cycle(Vec<String>),
    /// The scene asks for an output no stage produces.
    #[error("output '{output}' is requested but no stage produces it (known outputs: {known})")]
    NoProducer {
        /// The output.
        output: String,
        /// Outputs the registry knows.
        known: String,
    },
    /// An effect name nobody implements.
    #[error("unknown effect '{name}' (known effects: {known})")]
    UnknownEffect {
        /// The effect.
        name: String,
        /// Known effects.
        known: String,
    },
    /// An output name nobody implements.
    #[error("unknown output '{name}' (known outputs: {known})")]
    UnknownOutput {
        /// The output.
        name: String,
        /// Known outputs.
        known: String,
    },
    /// A stage failed while it was asked what it declares (a panic in its `info`).
    #[error("stage '{stage}' failed: {message}")]
    Stage {
        /// The stage.
        stage: String,
        /// What went wrong.
        message: String,
    },
    /// A stage needs a capability that no live stage offers.
    #[error("stage '{stage}' needs '{capability}', which no stage of the plan offers: {hint}")]
    Unprovided {
        /// The stage.
        stage: String,
        /// The capability ([`crate::StageInfo::requires`]).
        capability: String,
        /// What would offer it.
        hint: String,
    },
    /// Two stages declare the same field differently.
    #[error("{0}")]
    Field(String),
}

/// Any error of a run.
#[derive(Debug, Error)]
pub enum Error {
    /// Bad scene.
    #[error(transparent)]
    Scene(#[from] SceneError),
    /// A plugin was refused.
    #[error(transparent)]
    Plugin(#[from] PluginError),
    /// The GPU backend asked for is not available.
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
    /// Bad graph.
    #[error(transparent)]
    Graph(#[from] GraphError),
    /// A bad graph, with the scene file that asked for it.
    #[error("{file}: {source}")]
    SceneGraph {
        /// The scene file.
        file: String,
        /// The problem.
        source: GraphError,
    },
    /// A stage failed.
    #[error("stage '{stage}' failed: {source}")]
    Stage {
        /// Stage name.
        stage: String,
        /// Cause.
        source: StageError,
    },
    /// The output directory is unusable.
    #[error("{path}: {message}")]
    Output {
        /// The path.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A checkpoint that cannot be read or does not fit this build and scene.
    #[error("{path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong and what would be accepted.
        message: String,
    },
    /// The scene would need more memory than the machine has or `--max-memory` allows.
    #[error("{file}: {message}")]
    Memory {
        /// The scene file.
        file: String,
        /// What would be needed, what is allowed, and the knobs that change it.
        message: String,
    },
    /// An I/O failure while writing results.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
}

impl Error {
    /// Whether this error is the user's input (exit code 2) rather than an internal failure.
    pub fn is_bad_input(&self) -> bool {
        match self {
            Error::Graph(GraphError::Stage { .. })
            | Error::SceneGraph {
                source: GraphError::Stage { .. },
                ..
            } => false,
            Error::Scene(_)
            | Error::Graph(_)
            | Error::SceneGraph { .. }
            | Error::Output { .. }
            | Error::Checkpoint { .. }
            | Error::Memory { .. }
            | Error::Plugin(_)
            | Error::Gpu(_) => true,
            Error::Stage { source, .. } => matches!(source, StageError::Input(_)),
            Error::Io { .. } => false,
        }
    }
}

/// Why a plugin was refused.
#[derive(Debug, Error, PartialEq)]
pub enum PluginError {
    /// No file at the path.
    #[error("plugin {path}: no such file")]
    Missing {
        /// The path tried.
        path: PathBuf,
    },
    /// A bare plugin name not found on the search path.
    #[error("plugin '{name}': not found as {tried}; give a path or add its directory to ICEMELT_PLUGIN_PATH")]
    NotFound {
        /// The name.
        name: String,
        /// The paths tried.
        tried: String,
    },
    /// The dynamic loader refused the file.
    #[error("plugin {path}: cannot be loaded: {reason}")]
    Load {
        /// The path.
        path: PathBuf,
        /// The loader's reason.
        reason: String,
    },
    /// The library exports no declaration.
    #[error("{path} is not an icemelt plugin: it exports no {symbol} (a plugin calls icemelt_framework::export_plugin!)")]
    NotAPlugin {
        /// The path.
        path: PathBuf,
        /// The symbol looked for.
        symbol: &'static str,
    },
    /// The symbol is not a plugin declaration (no magic number, or the wrong size).
    #[error("{path}: its {symbol} is not an icemelt plugin declaration ({what}); a plugin exports it with icemelt_framework::export_plugin!")]
    BadDeclaration {
        /// The path.
        path: PathBuf,
        /// The symbol.
        symbol: &'static str,
        /// What did not match.
        what: String,
    },
    /// Built for another plugin interface.
    #[error("plugin {path} was built for plugin interface {found}, this icemelt has interface {expected}; rebuild it against icemelt-framework {framework}")]
    Interface {
        /// The path.
        path: PathBuf,
        /// Its interface version.
        found: u32,
        /// Ours.
        expected: u32,
        /// Our framework version.
        framework: &'static str,
    },
    /// Built by another compiler or against another framework.
    #[error("plugin {path} was built with {what} '{found}', this icemelt with '{expected}'; rebuild it with the same toolchain and framework")]
    Version {
        /// The path.
        path: PathBuf,
        /// "rustc" or "icemelt-framework".
        what: &'static str,
        /// Its version.
        found: String,
        /// Ours.
        expected: String,
    },
    /// Its stages clash with registered ones.
    #[error("plugin {path}: {source}")]
    Registry {
        /// The path.
        path: PathBuf,
        /// The clash.
        source: RegistryError,
    },
}

/// Errors of registration.
#[derive(Debug, Error, PartialEq)]
pub enum RegistryError {
    /// A name registered twice.
    #[error("two stages are named '{name}': one from {first}, one from {second}")]
    Duplicate {
        /// The name.
        name: String,
        /// Origin of the first.
        first: String,
        /// Origin of the second.
        second: String,
    },
    /// A plugin's registration function panicked, or the `info` of a stage it registers.
    #[error("the registration of {origin} panicked: {message}")]
    Panicked {
        /// The plugin.
        origin: String,
        /// The panic's message.
        message: String,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_errors_are_exit_2_and_internal_ones_exit_1() {
        let io = || std::io::Error::other("disk full");
        assert!(Error::Scene(SceneError::Many(vec![])).is_bad_input());
        assert!(Error::Graph(GraphError::Cycle(vec![])).is_bad_input());
        assert!(Error::Output {
            path: "x".into(),
            message: "m".into()
        }
        .is_bad_input());
        assert!(Error::Stage {
            stage: "S".into(),
            source: StageError::input("bad mesh")
        }
        .is_bad_input());
        assert!(!Error::Stage {
            stage: "S".into(),
            source: StageError::Other("bug".into())
        }
        .is_bad_input());
        assert!(!Error::Io {
            path: "x".into(),
            source: io()
        }
        .is_bad_input());
    }
}
