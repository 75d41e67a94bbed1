//! Writing a run's checkpoint and resuming from one ([`Simulation::write_checkpoint`],
//! [`Simulation::resume`]): the state of every part of the run, written whole or not at all,
//! and checked before it is trusted.

use std::path::Path;
use std::time::Instant;

use super::{Checkpoint, StatsImage};
use crate::checkpoint;
use crate::error::Error;
use crate::registry::Registry;
use crate::report::DiagnosticsCsv;
use crate::run_dir::RunDir;
use crate::scheduler::{stage_error, Simulation};

impl Simulation {
    /// Removes the run's checkpoint (a complete run leaves nothing to resume); only the file
    /// this run wrote, through its run directory.
    pub(crate) fn remove_checkpoint(&self) -> Result<(), Error> {
        let ckpt = self.paths.out_dir.join(checkpoint::FILE);
        if let Some(run) = &self.paths.run {
            run.remove(&ckpt)
                .map_err(|source| Error::Io { path: ckpt, source })?;
        }
        Ok(())
    }

    /// Writes a checkpoint every `every` frames (0: never) into the run directory; see
    /// [`crate::checkpoint`]. The last frame writes none: the run is then complete.
    pub fn set_checkpoint_every(&mut self, every: u32) {
        self.checkpoint_every = every;
    }

    /// The checkpoint interval, frames (0: none).
    pub fn checkpoint_every(&self) -> u32 {
        self.checkpoint_every
    }

    /// Writes the whole state of the run into `checkpoint.bin` of the run directory,
    /// atomically (a GPU run first brings every device-written column back).
    pub fn write_checkpoint(&mut self) -> Result<(), Error> {
        self.sync_host()?;
        let mut stages = Vec::with_capacity(self.plan.stages.len());
        for p in &self.plan.stages {
            let state = p
                .stage
                .save_state_caught()
                .map_err(|e| stage_error(&p.label(), e))?;
            stages.push((p.label(), state));
        }
        let (csv_columns, csv_rows) = self
            .csv
            .as_ref()
            .map(DiagnosticsCsv::snapshot)
            .unwrap_or_default();
        let ckpt = Checkpoint {
            icemelt_version: env!("CARGO_PKG_VERSION").into(),
            scene_file: self.scene_file.clone(),
            scene_dir: self.paths.scene_dir.clone(),
            model_dir: self.paths.model_dir.clone(),
            resolved_scene: self.resolved.clone(),
            scene_sha256: crate::report::sha256_hex(&self.resolved),
            plugins: crate::plugin::loaded(),
            frame: self.frame,
            t: self.t,
            every: self.checkpoint_every,
            ledger: self.ledger.clone(),
            store: self.store.image(),
            stats: self
                .stats
                .iter()
                .map(|s| StatsImage {
                    name: s.name.clone(),
                    frame_ms: s.frame_ms.clone(),
                    init_ms: s.init_ms,
                    runs: s.runs,
                    skipped: s.skipped.iter().map(|(k, v)| (k.clone(), *v)).collect(),
                })
                .collect(),
            count_values: self.count_values.clone(),
            csv_columns,
            csv_rows,
            stages,
            wall_s: self.summary().wall_s,
        };
        let run = self.paths.run.as_ref().ok_or_else(|| Error::Output {
            path: self.paths.out_dir.clone(),
            message: "a checkpoint needs a started run".into(),
        })?;
        ckpt.write(run)
    }

    /// Continues the run in `dir` from its checkpoint: the scene comes from the checkpoint
    /// (it must resolve to the same text with this build), the state replaces what `init`
    /// would build, `diagnostics.csv` is rewritten with the checkpoint's rows, and the next
    /// [`step`](Simulation::step) simulates the frame after the checkpoint. Call
    /// [`set_gpu`](Simulation::set_gpu) on the result before stepping, as for a new run.
    pub fn resume(
        dir: &Path,
        registry: &Registry,
        gpu: Option<std::sync::Arc<crate::gpu::Gpu>>,
    ) -> Result<Simulation, Error> {
        let path = dir.join(checkpoint::FILE);
        let bad = |message: String| Error::Checkpoint {
            path: path.clone(),
            message,
        };
        // The checkpoint is checked whole (checksum) before anything else; then the lock, so
        // a second resume of the same run is refused before it restores or writes anything.
        let ckpt = Checkpoint::read(dir)?;
        let run = RunDir::reopen(dir)?;
        let version = env!("CARGO_PKG_VERSION");
        if ckpt.icemelt_version != version {
            return Err(bad(format!(
                "written by icemelt {}, this is {version}; resume it with the build that started it",
                ckpt.icemelt_version
            )));
        }
        check_run_files(dir, &ckpt)?;
        let loaded = crate::scene::load_text(
            &ckpt.resolved_scene,
            &ckpt.scene_file,
            ckpt.scene_dir.clone(),
            &[],
            registry,
        )?;
        let mut sim = Simulation::new(loaded, registry, ckpt.model_dir.clone())?;
        if sim.resolved != ckpt.resolved_scene {
            return Err(bad(
                "its scene resolves differently with this build (changed defaults or stages); resume it with the build that started it".into(),
            ));
        }
        sim.set_gpu(gpu);
        let labels: Vec<String> = sim.plan.stages.iter().map(|p| p.label()).collect();
        let saved: Vec<&String> = ckpt.stages.iter().map(|(l, _)| l).collect();
        if labels.iter().collect::<Vec<_>>() != saved || ckpt.stats.len() != labels.len() {
            return Err(bad(format!(
                "its stages [{}] differ from this plan's [{}]",
                saved
                    .iter()
                    .map(|s| s.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
                labels.join(", ")
            )));
        }
        sim.store
            .restore(ckpt.store)
            .map_err(|m| bad(format!("the particle store does not fit the scene: {m}")))?;
        for (p, (label, state)) in sim.plan.stages.iter_mut().zip(&ckpt.stages) {
            p.stage
                .load_state_caught(state)
                .map_err(|e| stage_error(label, e))?;
        }
        for (st, img) in sim.stats.iter_mut().zip(ckpt.stats) {
            st.frame_ms = img.frame_ms;
            st.init_ms = img.init_ms;
            st.runs = img.runs;
            st.skipped = img.skipped.into_iter().collect();
        }
        sim.ledger = ckpt.ledger;
        sim.count_values = ckpt.count_values;
        sim.frame = ckpt.frame;
        sim.t = ckpt.t;
        sim.checkpoint_every = ckpt.every;
        sim.wall_before = ckpt.wall_s;
        sim.paths.out_dir = dir.to_path_buf();
        sim.paths.run = Some(run.clone());
        let csv_path = dir.join("diagnostics.csv");
        sim.csv = Some(
            DiagnosticsCsv::restore(csv_path.clone(), Some(run), ckpt.csv_columns, ckpt.csv_rows)
                .map_err(|source| Error::Io {
                path: csv_path,
                source,
            })?,
        );
        sim.started = Some(Instant::now());
        Ok(sim)
    }
}

/// Before a resume trusts its checkpoint: the run's `scene.ron` and `manifest.json` must be
/// the ones it wrote (same SHA-256), and every plugin it used must be loaded again, from a
/// library with the same SHA-256.
fn check_run_files(dir: &Path, ckpt: &Checkpoint) -> Result<(), Error> {
    let out = |file: &str, message: String| Error::Output {
        path: dir.join(file),
        message,
    };
    let scene_path = dir.join("scene.ron");
    let scene = std::fs::read(&scene_path)
        .map_err(|e| out("scene.ron", format!("cannot read the run's scene: {e}")))?;
    let ours = crate::run_dir::sha256_bytes(&scene);
    if ours != ckpt.scene_sha256 || crate::report::sha256_hex(&ckpt.resolved_scene) != ours {
        return Err(out(
            "scene.ron",
            format!(
                "changed after the checkpoint was written (SHA-256 {ours}, the checkpoint's {}); a resume continues the run's own scene: restore the file, or start a new run with the edited scene",
                ckpt.scene_sha256
            ),
        ));
    }
    let manifest_text = std::fs::read_to_string(dir.join("manifest.json")).map_err(|e| {
        out(
            "manifest.json",
            format!("cannot read the run's manifest: {e}"),
        )
    })?;
    let manifest: crate::report::Manifest = serde_json::from_str(&manifest_text).map_err(|e| {
        out(
            "manifest.json",
            format!("changed or damaged after the run wrote it: {e}"),
        )
    })?;
    if manifest.scene_sha256 != ckpt.scene_sha256 {
        return Err(out(
            "manifest.json",
            format!(
                "records scene SHA-256 {}, the checkpoint {}: the file changed after the run wrote it",
                manifest.scene_sha256, ckpt.scene_sha256
            ),
        ));
    }
    if manifest.plugins != ckpt.plugins {
        return Err(out(
            "manifest.json",
            "records other plugins than the checkpoint: the file changed after the run wrote it"
                .into(),
        ));
    }
    let loaded = crate::plugin::loaded();
    for p in &ckpt.plugins {
        match loaded.iter().find(|l| l.name == p.name) {
            None => {
                return Err(out(
                    "manifest.json",
                    format!(
                        "the run used plugin '{}' ({}); load it again: icemelt run --resume {} --plugin {}",
                        p.name,
                        p.path.display(),
                        dir.display(),
                        p.path.display()
                    ),
                ))
            }
            Some(l) if l.sha256 != p.sha256 => {
                return Err(out(
                    "manifest.json",
                    format!(
                        "the run used plugin '{}' from a library with SHA-256 {}, the one loaded now ({}) has {}; resume with the library the run started with",
                        p.name,
                        p.sha256,
                        l.path.display(),
                        l.sha256
                    ),
                ))
            }
            Some(_) => {}
        }
    }
    Ok(())
}
