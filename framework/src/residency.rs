//! Residency: device mirrors of the store's columns and of its structure (the particle ->
//! cell and cell -> particle maps), kept fresh by the scheduler.
//!
//! Each stage runs on one [`Side`]. Before it runs, every column it declares (reads or
//! writes) that is stale on its side is copied there, all of them in one batch; after a
//! device stage, its declared written columns are marked as written on the device. So a copy
//! happens only where a stage on one side touches a column last written on the other.
//! Structural changes (spawns, removals, cell moves) are host work: a stage that writes the
//! particle set runs on the host with every column fresh there. Bytes moved are counted per
//! frame and over the run; [`plan_copies`] replays the same rules on a plan for
//! `icemelt check`.

#[cfg(feature = "gpu")]
use std::cell::Cell;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

use serde::Serialize;

use crate::field::Freshness;
use crate::gpu::{Gpu, GpuError};
use crate::info::{Key, Rate, StageInfo};
use crate::store::Store;

/// Where a stage runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    /// The CPU, on the store's host columns.
    Host,
    /// The GPU, on the device mirrors.
    Device,
}

/// Where a stage goes: on the device when a GPU is in use, the stage has a device path
/// ([`StageInfo::gpu`]) and it does not change the particle set (structural changes are host
/// work).
pub fn placement(info: &StageInfo, gpu: bool) -> Side {
    if gpu && info.gpu && !info.writes.contains(&Key::Particles) {
        Side::Device
    } else {
        Side::Host
    }
}

/// Bytes and copies between host and device.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Transfers {
    /// Bytes copied host -> device.
    pub upload_bytes: u64,
    /// Bytes copied device -> host.
    pub download_bytes: u64,
    /// Buffers uploaded.
    pub uploads: u64,
    /// Buffers downloaded.
    pub downloads: u64,
}

impl Transfers {
    #[cfg(feature = "gpu")]
    fn add(&mut self, o: Transfers) {
        self.upload_bytes += o.upload_bytes;
        self.download_bytes += o.download_bytes;
        self.uploads += o.uploads;
        self.downloads += o.downloads;
    }
}

/// The columns a stage touches, and whether it touches the structure.
struct Needs {
    fields: BTreeSet<String>,
    structure: bool,
}

fn needs(info: &StageInfo, side: Side, all: &[&'static str]) -> Needs {
    let keys = || info.reads.iter().chain(&info.writes);
    let everything = keys().any(|k| *k == Key::AllFields)
        || (side == Side::Host && info.writes.contains(&Key::Particles));
    let fields = if everything {
        all.iter().map(|s| s.to_string()).collect()
    } else {
        keys()
            .filter_map(|k| match k {
                Key::Field(f) => Some(f.clone()),
                _ => None,
            })
            .collect()
    };
    Needs {
        fields,
        structure: side == Side::Device && keys().any(|k| *k == Key::Particles),
    }
}

/// Name of the structure mirrors in copy lists.
pub const STRUCTURE: &str = "<particles: cells, lattice map>";

/// The device mirrors of one run.
#[cfg(feature = "gpu")]
pub struct DeviceStore {
    gpu: Arc<Gpu>,
    columns: BTreeMap<String, (wgpu::Buffer, u64)>,
    structure: Option<(u64, wgpu::Buffer, wgpu::Buffer)>,
    frame: Cell<Transfers>,
    total: Cell<Transfers>,
}

#[cfg(feature = "gpu")]
impl DeviceStore {
    /// No mirrors yet.
    pub fn new(gpu: Arc<Gpu>) -> Self {
        DeviceStore {
            gpu,
            columns: BTreeMap::new(),
            structure: None,
            frame: Cell::default(),
            total: Cell::default(),
        }
    }

    /// The device.
    pub fn gpu(&self) -> &Gpu {
        &self.gpu
    }

    /// Counts a transfer made outside the scheduler (a stage reading back a reduction, or
    /// uploading a table).
    pub fn count(&self, t: Transfers) {
        let mut f = self.frame.get();
        f.add(t);
        self.frame.set(f);
        let mut a = self.total.get();
        a.add(t);
        self.total.set(a);
    }

    /// Transfers since the last call (the scheduler calls it once per frame).
    pub fn take_frame(&self) -> Transfers {
        self.frame.take()
    }

    /// Transfers over the run.
    pub fn total(&self) -> Transfers {
        self.total.get()
    }

    /// The device mirror of a column, if it was ever uploaded.
    pub fn buffer(&self, field: &str) -> Option<&wgpu::Buffer> {
        self.columns.get(field).map(|(b, _)| b)
    }

    /// Device mirrors of the structure: (linear cell per particle or `u32::MAX`, particle per
    /// linear cell or `u32::MAX`).
    pub fn structure(&self) -> Option<(&wgpu::Buffer, &wgpu::Buffer)> {
        self.structure.as_ref().map(|(_, c, l)| (c, l))
    }

    /// Makes every column the stage touches fresh on `side` (one batch of uploads or one
    /// batched read-back), and on the device the structure too.
    pub fn prepare(&mut self, store: &Store, info: &StageInfo, side: Side) -> Result<(), GpuError> {
        let need = needs(info, side, &store.field_names());
        let mut moved = Transfers::default();
        match side {
            Side::Host => {
                let stale: Vec<String> = need
                    .fields
                    .iter()
                    .filter(|f| store.freshness(f).is_ok_and(|s| s.host_stale()))
                    .cloned()
                    .collect();
                if stale.is_empty() {
                    return Ok(());
                }
                let sizes: Vec<u64> = stale
                    .iter()
                    .map(|f| {
                        store
                            .with_column(f, |c| c.data.as_bytes().len() as u64)
                            .unwrap_or(0)
                    })
                    .collect();
                let bufs: Vec<(&wgpu::Buffer, u64)> = stale
                    .iter()
                    .zip(&sizes)
                    .map(|(f, &n)| (&self.columns[f.as_str()].0, n))
                    .collect();
                let data = self.gpu.read_back(&bufs)?;
                for (f, bytes) in stale.iter().zip(data) {
                    let _ = store.with_column(f, |c| {
                        c.data.copy_from_bytes(&bytes);
                        c.freshness.downloaded();
                    });
                    moved.download_bytes += bytes.len() as u64;
                    moved.downloads += 1;
                }
            }
            Side::Device => {
                for f in &need.fields {
                    let Ok(fresh) = store.freshness(f) else {
                        continue;
                    };
                    if !fresh.device_stale() {
                        continue;
                    }
                    let gpu = &self.gpu;
                    let columns = &mut self.columns;
                    let _ = store.with_column(f, |c| {
                        let bytes = c.data.as_bytes();
                        let len = bytes.len() as u64;
                        let entry = columns
                            .entry(f.clone())
                            .or_insert_with(|| (gpu.storage(f, len), 0));
                        if entry.0.size() < len {
                            entry.0 = gpu.storage(f, len + len / 2);
                        }
                        entry.1 = len;
                        if len > 0 {
                            gpu.queue.write_buffer(&entry.0, 0, bytes);
                        }
                        c.freshness.uploaded();
                        moved.upload_bytes += len;
                        moved.uploads += 1;
                    });
                }
                let version = store.structure_version();
                if need.structure && self.structure.as_ref().is_none_or(|s| s.0 != version) {
                    let cells = bytemuck::cast_slice::<u32, u8>(store.particle_cells());
                    let map = store
                        .lattice()
                        .map(|l| bytemuck::cast_slice::<u32, u8>(l.device_words()))
                        .unwrap_or(&[]);
                    let usage = wgpu::BufferUsages::STORAGE;
                    let c = self.gpu.buffer_with("cells", cells, usage);
                    let l = self.gpu.buffer_with("lattice", map, usage);
                    self.structure = Some((version, c, l));
                    moved.upload_bytes += (cells.len() + map.len()) as u64;
                    moved.uploads += 2;
                }
            }
        }
        self.count(moved);
        Ok(())
    }

    /// Records that a device stage wrote its declared columns.
    pub fn device_written(&self, store: &Store, info: &StageInfo) {
        for k in &info.writes {
            if let Key::Field(f) = k {
                let _ = store.with_column(f, |c| c.freshness.device_written());
            }
        }
    }

    /// Brings every column back to the host (end of a run, checkpoints, tests).
    pub fn download_all(&mut self, store: &Store) -> Result<(), GpuError> {
        let mut info = StageInfo::new("residency");
        info.reads.push(Key::AllFields);
        self.prepare(store, &info, Side::Host)
    }
}

/// Built without the `gpu` feature there is no [`Gpu`], so no device store exists either;
/// these are the methods the scheduler and the contexts call.
#[cfg(not(feature = "gpu"))]
pub enum DeviceStore {}

#[cfg(not(feature = "gpu"))]
impl DeviceStore {
    /// Never called: there is no [`Gpu`] to pass.
    pub fn new(gpu: Arc<Gpu>) -> Self {
        match *gpu {}
    }
    /// The device.
    pub fn gpu(&self) -> &Gpu {
        match *self {}
    }
    /// Counts a transfer.
    pub fn count(&self, _: Transfers) {
        match *self {}
    }
    /// Transfers since the last call.
    pub fn take_frame(&self) -> Transfers {
        match *self {}
    }
    /// Transfers over the run.
    pub fn total(&self) -> Transfers {
        match *self {}
    }
    /// Makes the stage's columns fresh on `side`.
    pub fn prepare(&mut self, _: &Store, _: &StageInfo, _: Side) -> Result<(), GpuError> {
        match *self {}
    }
    /// Records that a device stage wrote its declared columns.
    pub fn device_written(&self, _: &Store, _: &StageInfo) {
        match *self {}
    }
    /// Brings every column back to the host.
    pub fn download_all(&mut self, _: &Store) -> Result<(), GpuError> {
        match *self {}
    }
}

/// A copy the scheduler makes before a stage, as [`plan_copies`] predicts it.
#[derive(Clone, Debug, PartialEq, Eq, Serialize)]
pub struct PlannedCopy {
    /// The stage it is made for.
    pub before: String,
    /// When in the frame (`"substep 1"`, `"frame"`, `"output"`).
    pub when: String,
    /// Its direction: to the device (upload) or to the host (download).
    pub to: Side,
    /// The columns copied ([`STRUCTURE`] for the structure mirrors).
    pub columns: Vec<String>,
}

/// The copies a steady-state frame makes, replaying the scheduler's rules over the plan's
/// stages (name, declaration, side) in run order with `substeps` substeps, assuming every
/// stage runs and every structural stage changes the particle set (so it is an upper bound:
/// a frame with no spawns or removals copies less). `fields` are the store's columns.
pub fn plan_copies(
    stages: &[(String, &StageInfo, Side)],
    substeps: u32,
    fields: &[&'static str],
) -> Vec<PlannedCopy> {
    let mut fresh: BTreeMap<&str, Freshness> =
        fields.iter().map(|f| (*f, Freshness::default())).collect();
    let (mut structure, mut structure_dev) = (0u64, None::<u64>);
    let mut order: Vec<(usize, String)> = vec![];
    for sub in 0..substeps.max(1) {
        for (i, s) in stages.iter().enumerate() {
            if s.1.rate == Rate::Substep && s.1.output.is_none() {
                order.push((i, format!("substep {}", sub + 1)));
            }
        }
    }
    for (i, s) in stages.iter().enumerate() {
        if !matches!(s.1.rate, Rate::Substep | Rate::Setup) && s.1.output.is_none() {
            order.push((i, "frame".into()));
        }
    }
    for (i, s) in stages.iter().enumerate() {
        if s.1.output.is_some() {
            order.push((i, "output".into()));
        }
    }
    let mut out = vec![];
    // Two frames: the first brings the mirrors up, the second is the steady state.
    for frame in 0..2 {
        for (i, when) in &order {
            let (name, info, side) = &stages[*i];
            let need = needs(info, *side, fields);
            let mut copied = vec![];
            for f in &need.fields {
                let Some(s) = fresh.get_mut(f.as_str()) else {
                    continue;
                };
                match side {
                    Side::Host if s.host_stale() => {
                        s.downloaded();
                        copied.push(f.clone());
                    }
                    Side::Device if s.device_stale() => {
                        s.uploaded();
                        copied.push(f.clone());
                    }
                    _ => {}
                }
            }
            if need.structure && structure_dev != Some(structure) {
                structure_dev = Some(structure);
                copied.push(STRUCTURE.to_string());
            }
            for k in &info.writes {
                match (k, side) {
                    (Key::Field(f), Side::Host) => {
                        if let Some(s) = fresh.get_mut(f.as_str()) {
                            s.host_written();
                        }
                    }
                    (Key::Field(f), Side::Device) => {
                        if let Some(s) = fresh.get_mut(f.as_str()) {
                            s.device_written();
                        }
                    }
                    (Key::Particles, _) => {
                        structure += 1;
                        fresh.values_mut().for_each(Freshness::host_written);
                    }
                    _ => {}
                }
            }
            if frame == 1 && !copied.is_empty() {
                out.push(PlannedCopy {
                    before: name.clone(),
                    when: when.clone(),
                    to: *side,
                    columns: copied,
                });
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A stage reading and writing the fields named (only the names matter here).
    fn named(group: &'static str, reads: &[&str], writes: &[&str]) -> StageInfo {
        let i = StageInfo::new(group).rate(Rate::Substep);
        let i = reads.iter().fold(i, |i, r| i.read_key(Key::field(r)));
        writes.iter().fold(i, |i, w| i.write_key(Key::field(w)))
    }

    fn info(reads: &[&str], writes: &[&str]) -> StageInfo {
        let mut i = named("g", reads, writes);
        i.gpu = true;
        i
    }

    #[test]
    fn copies_only_where_a_side_touches_a_column_last_written_on_the_other() {
        let heat = info(&["t", "m"], &["t"]);
        let cond = info(&["t", "m"], &["t"]);
        let phase = named("p", &["t", "v"], &["v"]);
        let stages = vec![
            ("Heat".to_string(), &heat, Side::Device),
            ("Cond".to_string(), &cond, Side::Device),
            ("Phase".to_string(), &phase, Side::Host),
        ];
        let copies = plan_copies(&stages, 1, &["m", "t", "v"]);
        // Steady state: t was last written on the device and Phase (host) reads it: one
        // download before Phase; t and m are then fresh on both sides, so nothing else.
        assert_eq!(
            copies,
            vec![PlannedCopy {
                before: "Phase".into(),
                when: "substep 1".into(),
                to: Side::Host,
                columns: vec!["t".into()],
            }]
        );
        // A host writer of t between the device stages: a download before it, an upload after.
        let warm = named("w", &["t"], &["t"]);
        let stages = vec![
            ("Heat".to_string(), &heat, Side::Device),
            ("Warm".to_string(), &warm, Side::Host),
            ("Cond".to_string(), &cond, Side::Device),
        ];
        let copies = plan_copies(&stages, 1, &["m", "t"]);
        let names: Vec<_> = copies
            .iter()
            .map(|c| (c.before.as_str(), c.to, c.columns.join(",")))
            .collect();
        // (Heat needs nothing: Cond, on the device, wrote t last.)
        assert_eq!(
            names,
            vec![
                ("Warm", Side::Host, "t".into()),
                ("Cond", Side::Device, "t".into()),
            ]
        );
    }

    #[test]
    fn structural_stages_stay_on_the_host() {
        let mut spawn = info(&["t"], &["t"]);
        spawn.writes.push(Key::Particles);
        assert_eq!(placement(&spawn, true), Side::Host);
        assert_eq!(placement(&info(&["t"], &["t"]), true), Side::Device);
        assert_eq!(placement(&info(&["t"], &["t"]), false), Side::Host);
    }
}
