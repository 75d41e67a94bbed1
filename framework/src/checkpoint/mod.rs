//! Checkpoints: the whole state of a run in one file, `checkpoint.bin` in the run directory,
//! written atomically (a killed run leaves the previous checkpoint or the new one, never half
//! of one). [`Simulation::resume`](crate::Simulation::resume) continues from it; since runs
//! are deterministic for a seed on any thread count, the resumed run ends bit for bit where an
//! uninterrupted one does.
//!
//! Format: a 16-byte magic line, the SHA-256 of the rest (32 bytes), then one
//! [postcard](https://docs.rs/postcard) record (f64 totals and f32 columns as their exact
//! bits). The checksum is checked before anything is decoded, so a flipped bit anywhere
//! (header, particles, report rows) refuses the resume instead of continuing from it. The
//! record holds the SHA-256 of the run's `scene.ron` and the plugins it used; a resume
//! compares them with the files on disk and the plugins loaded.

mod resume;

use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::error::{Error, StageError};
use crate::resources::Ledger;
use crate::store::StoreImage;

/// File name of the checkpoint inside a run directory.
pub const FILE: &str = "checkpoint.bin";

const MAGIC: &[u8; 16] = b"icemelt-ckpt-v2\n";
const MAGIC_V1: &[u8; 16] = b"icemelt-ckpt-v1\n";

/// Encodes a stage's state for [`Stage::save_state`](crate::Stage::save_state).
pub fn encode<T: Serialize>(state: &T) -> Result<Vec<u8>, StageError> {
    postcard::to_stdvec(state).map_err(|e| StageError::Other(format!("cannot encode state: {e}")))
}

/// Decodes what [`encode`] wrote, for [`Stage::load_state`](crate::Stage::load_state).
pub fn decode<T: DeserializeOwned>(bytes: &[u8]) -> Result<T, StageError> {
    postcard::from_bytes(bytes)
        .map_err(|e| StageError::Input(format!("checkpoint state does not decode: {e}")))
}

/// Timing and skip counts of one stage so far (the run report continues them).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct StatsImage {
    /// Stage label.
    pub name: String,
    /// Wall time per frame, ms.
    pub frame_ms: Vec<f64>,
    /// Wall time of `init`, ms.
    pub init_ms: f64,
    /// Calls that ran.
    pub runs: u64,
    /// Calls skipped, by reason.
    pub skipped: Vec<(String, u64)>,
}

/// Everything a resumed run needs.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Checkpoint {
    /// icemelt version that wrote it (a resume needs the same).
    pub icemelt_version: String,
    /// Scene file as shown in messages.
    pub scene_file: String,
    /// Directory relative paths of the scene resolve against.
    pub scene_dir: PathBuf,
    /// Directory of mesh files.
    pub model_dir: PathBuf,
    /// The resolved scene text (`scene.ron`).
    pub resolved_scene: String,
    /// SHA-256 of `scene.ron` as the run wrote it.
    pub scene_sha256: String,
    /// The plugins the run used.
    pub plugins: Vec<crate::report::PluginRecord>,
    /// Frames simulated.
    pub frame: u32,
    /// Simulated time, s.
    pub t: f64,
    /// Checkpoint interval, frames.
    pub every: u32,
    /// Run-long totals.
    pub ledger: Ledger,
    /// The particles.
    pub store: StoreImage,
    /// Per-stage statistics, in plan order.
    pub stats: Vec<StatsImage>,
    /// Per-frame values of the averaged counts.
    pub count_values: Vec<(String, Vec<f64>)>,
    /// Diagnostics columns.
    pub csv_columns: Vec<String>,
    /// Diagnostics rows so far (frame 0 first).
    pub csv_rows: Vec<Vec<Option<f64>>>,
    /// Each stage's [`save_state`](crate::Stage::save_state), by label in plan order.
    pub stages: Vec<(String, Vec<u8>)>,
    /// Wall time of the run so far, s.
    pub wall_s: f64,
}

fn refuse(path: &Path, message: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

impl Checkpoint {
    /// The checkpoint file's bytes: magic, checksum, record.
    pub fn encode(&self) -> Result<Vec<u8>, postcard::Error> {
        use sha2::Digest;
        let body = postcard::to_stdvec(self)?;
        let mut bytes = MAGIC.to_vec();
        bytes.extend(sha2::Sha256::digest(&body));
        bytes.extend(body);
        Ok(bytes)
    }

    /// Writes the checkpoint into run directory `run` atomically.
    pub fn write(&self, run: &crate::run_dir::RunDir) -> Result<(), Error> {
        let path = run.path().join(FILE);
        let bytes = self.encode().map_err(|e| refuse(&path, e.to_string()))?;
        run.write(&path, &bytes)
            .map_err(|source| Error::Io { path, source })
    }

    /// Reads the checkpoint of run directory `dir`.
    pub fn read(dir: &Path) -> Result<Checkpoint, Error> {
        let path = dir.join(FILE);
        let bytes = std::fs::read(&path).map_err(|e| {
            refuse(
                &path,
                format!(
                    "cannot read the checkpoint ({e}); --resume takes the directory of a run started with --checkpoint-every N that has not finished"
                ),
            )
        })?;
        Self::decode(&bytes).map_err(|m| refuse(&path, m))
    }

    /// Checks and decodes a checkpoint file's bytes.
    pub fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
        use sha2::Digest;
        if bytes.starts_with(MAGIC_V1) {
            return Err("written by an earlier icemelt (checkpoint version 1, without a checksum); resume it with the build that started it".into());
        }
        let rest = bytes.strip_prefix(MAGIC.as_slice()).ok_or(
            "not an icemelt checkpoint (version 2): its first bytes are not the checkpoint header",
        )?;
        if rest.len() < 32 {
            return Err(format!(
                "damaged checkpoint: {} bytes, too short to hold its checksum; nothing was restored",
                bytes.len()
            ));
        }
        let (sum, body) = rest.split_at(32);
        if sha2::Sha256::digest(body).as_slice() != sum {
            return Err("damaged checkpoint: its SHA-256 checksum does not match its contents (the file changed after it was written); nothing was restored".into());
        }
        postcard::from_bytes(body).map_err(|e| format!("damaged checkpoint: {e}"))
    }
}
