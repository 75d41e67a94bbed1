//! What a stage sees: [`SetupCtx`] for `init` (full access) and [`StageCtx`] for a step (only
//! what the stage declared).

use std::cell::{Ref, RefMut};
use std::path::{Path, PathBuf};

use glam::IVec3;

use crate::error::StageError;
use crate::field::{Element, Field, Value};
use crate::info::{Key, StageInfo};
use crate::lattice::Lattice;
use crate::report::FrameRecord;
use crate::residency::DeviceStore;
#[cfg(feature = "gpu")]
use crate::residency::Transfers;
use crate::resources::{Ledger, Resources};
use crate::store::Store;
use crate::world::World;

/// Simulation time of a step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Time {
    /// Frame number, 1-based while stepping (0 = the initial state).
    pub frame: u32,
    /// Substep within the frame, 0-based.
    pub substep: u32,
    /// Simulated time at the start of this step, s.
    pub t: f64,
    /// Length of this step, s.
    pub dt: f64,
}

/// A queued particle: its field values and its lattice cell, if any.
type Spawn = (Vec<(&'static str, Value)>, Option<IVec3>);

/// Structural changes a stage asks for; applied by the scheduler right after the stage.
#[derive(Debug, Default)]
pub struct Commands {
    pub(crate) spawns: Vec<Spawn>,

    pub(crate) despawns: Vec<usize>,

    pub(crate) moves: Vec<(usize, IVec3)>,
}

impl Commands {
    /// Applies and clears the queued changes: cell moves first and removals next (indices as
    /// seen by the stage), then insertions in the order they were queued.
    pub(crate) fn apply(&mut self, store: &mut Store) -> Result<(), StageError> {
        let moves = std::mem::take(&mut self.moves);
        store.relocate(&moves)?;
        store.remove(&self.despawns);
        self.despawns.clear();
        for (values, cell) in self.spawns.drain(..) {
            store.push(&values, cell)?;
        }
        Ok(())
    }
    /// Whether nothing is queued.
    pub fn is_empty(&self) -> bool {
        self.spawns.is_empty() && self.despawns.is_empty() && self.moves.is_empty()
    }
}

/// Where files come from and go to.
#[derive(Clone, Debug, Default)]
pub struct Paths {
    /// Directory of the scene file (relative mesh paths are tried here first).
    pub scene_dir: PathBuf,
    /// Model directory (`ICEMELT_MODELS`, default `models/`).
    pub model_dir: PathBuf,
    /// The run directory (outputs).
    pub out_dir: PathBuf,
    /// The run directory's file list and lock, once the run has started
    /// ([`crate::run_dir`]); every output goes through it.
    pub run: Option<std::sync::Arc<crate::run_dir::RunDir>>,
}

impl Paths {
    /// Writes an output file (a path inside [`out_dir`](Paths::out_dir)) whole or not at all,
    /// recorded in the run directory's file list so that a later run into the same directory
    /// can prove it wrote it. Stages write their files through this, never directly.
    pub fn write_output(&self, path: &Path, bytes: &[u8]) -> Result<(), StageError> {
        match &self.run {
            Some(run) => run.write(path, bytes),
            None => crate::atomic::write_atomic(path, bytes),
        }
        .map_err(|e| StageError::io(path, e))
    }

    /// Creates an output directory (inside [`out_dir`](Paths::out_dir)), recorded in the
    /// run directory's file list.
    pub fn create_output_dir(&self, path: &Path) -> Result<(), StageError> {
        match &self.run {
            Some(run) => run.create_dir(path),
            None => std::fs::create_dir_all(path),
        }
        .map_err(|e| StageError::io(path, e))
    }

    /// Resolves an input file: absolute as given, else relative to the scene's directory, else
    /// to the model directory. The error names every path tried.
    pub fn resolve_input(&self, p: &str) -> Result<PathBuf, StageError> {
        let path = Path::new(p);
        let tried: Vec<PathBuf> = if path.is_absolute() {
            vec![path.to_path_buf()]
        } else {
            vec![self.scene_dir.join(path), self.model_dir.join(path)]
        };
        if let Some(t) = tried.iter().find(|t| t.is_file()) {
            return Ok(t.clone());
        }
        // Something is there, but not a regular file: say what, not "not found".
        if let Some((t, meta)) = tried
            .iter()
            .find_map(|t| std::fs::metadata(t).ok().map(|m| (t, m)))
        {
            let what = if meta.is_dir() {
                "a directory"
            } else {
                "not a regular file (a device, pipe or socket)"
            };
            return Err(StageError::input(format!(
                "'{}' is {what}; a mesh is a Wavefront OBJ file",
                t.display()
            )));
        }
        tried.iter().find(|t| t.is_file()).cloned().ok_or_else(|| {
            StageError::input(format!(
                "file '{p}' not found; tried {} (set ICEMELT_MODELS to the directory holding the models)",
                tried.iter().map(|t| format!("'{}'", t.display())).collect::<Vec<_>>().join(", ")
            ))
        })
    }
}

/// Context of a stage's `init`: full access to the store, before the first frame.
pub struct SetupCtx<'a> {
    /// The particle store.
    pub store: &'a mut Store,
    /// Resource slots.
    pub resources: &'a Resources,
    /// The world the scene sets up (domain, objects, planes, sources, air, view).
    pub world: &'a World,
    /// Input and output locations.
    pub paths: &'a Paths,
    /// Run-long totals.
    pub ledger: &'a mut Ledger,
}

/// Context of one step of a stage. Field, resource and structure access is checked against
/// the stage's declared [`StageInfo`].
pub struct StageCtx<'a> {
    pub(crate) name: &'a str,
    pub(crate) info: &'a StageInfo,
    pub(crate) store: &'a Store,
    pub(crate) resources: &'a Resources,
    pub(crate) world: &'a World,
    pub(crate) seed: u64,
    pub(crate) thermal_speedup: f64,
    pub(crate) paths: &'a Paths,
    pub(crate) ledger: &'a mut Ledger,
    pub(crate) record: &'a mut FrameRecord,
    pub(crate) commands: &'a mut Commands,
    pub(crate) time: Time,
    pub(crate) device: Option<&'a DeviceStore>,
}

impl<'a> StageCtx<'a> {
    /// The GPU device when this stage runs on the device side (a GPU is in use and the stage
    /// declared a device path, [`StageInfo::gpu`]); `None`: use the CPU path.
    pub fn gpu(&self) -> Option<&crate::gpu::Gpu> {
        self.device.map(DeviceStore::gpu)
    }

    #[cfg(feature = "gpu")]
    fn device(&self) -> Result<&DeviceStore, StageError> {
        self.device.ok_or_else(|| {
            StageError::Other(format!(
                "'{}' asked for device data on the host side",
                self.name
            ))
        })
    }

    /// The device mirror of a declared field, bound over its current length (device side
    /// only; the scheduler uploaded it if it was stale there). Kernels see `f32`, `u32`, or
    /// three `f32` per vector.
    #[cfg(feature = "gpu")]
    pub fn device_binding(&self, field: &str) -> Result<wgpu::BindingResource<'_>, StageError> {
        self.check_read(Key::field(field))?;
        let bytes = self
            .store
            .with_column(field, |c| c.data.as_bytes().len() as u64)?;
        let buffer = self
            .device()?
            .buffer(field)
            .ok_or_else(|| StageError::Other(format!("field '{field}' has no device mirror")))?;
        Ok(wgpu::BindingResource::Buffer(wgpu::BufferBinding {
            buffer,
            offset: 0,
            size: std::num::NonZeroU64::new(bytes.max(4)),
        }))
    }

    /// Device mirrors of the structure (requires reading the particle set): the linear lattice
    /// cell of each particle and the particle of each linear cell, `u32::MAX` for none.
    #[cfg(feature = "gpu")]
    pub fn device_structure(&self) -> Result<(&wgpu::Buffer, &wgpu::Buffer), StageError> {
        self.check_read(Key::Particles)?;
        self.device()?
            .structure()
            .ok_or_else(|| StageError::Other("no device mirror of the lattice".into()))
    }

    /// Reads device buffers back (first `bytes` of each, one submission), counted in the
    /// run's transfers: for reductions a stage books on the host.
    #[cfg(feature = "gpu")]
    pub fn read_back(&self, buffers: &[(&wgpu::Buffer, u64)]) -> Result<Vec<Vec<u8>>, StageError> {
        let d = self.device()?;
        let out = d
            .gpu()
            .read_back(buffers)
            .map_err(|e| StageError::Other(e.to_string()))?;
        d.count(Transfers {
            download_bytes: out.iter().map(|b| b.len() as u64).sum(),
            downloads: out.len() as u64,
            ..Default::default()
        });
        Ok(out)
    }

    /// Uploads a table or parameter block the stage builds on the host (materials, uniforms),
    /// counted in the run's transfers.
    #[cfg(feature = "gpu")]
    pub fn upload(
        &self,
        label: &str,
        data: &[u8],
        usage: wgpu::BufferUsages,
    ) -> Result<wgpu::Buffer, StageError> {
        let d = self.device()?;
        d.count(Transfers {
            upload_bytes: data.len() as u64,
            uploads: 1,
            ..Default::default()
        });
        Ok(d.gpu().buffer_with(label, data, usage))
    }

    fn check_read(&self, key: Key) -> Result<(), StageError> {
        if self.info.may_read(&key) {
            Ok(())
        } else {
            Err(StageError::Undeclared(format!(
                "a read of {}",
                described(&key)
            )))
        }
    }
    fn check_write(&self, key: Key) -> Result<(), StageError> {
        if self.info.may_write(&key) {
            Ok(())
        } else {
            Err(StageError::Undeclared(format!(
                "a write of {}",
                described(&key)
            )))
        }
    }

    /// Shared access to a declared field's host copy, typed by its handle. On the device side
    /// only while the host copy is fresh (a column the device wrote is read through
    /// [`StageCtx::device_binding`]).
    pub fn read<T: Element>(&self, field: &Field<T>) -> Result<Ref<'_, [T]>, StageError> {
        self.read_named(field.name)
    }

    /// Exclusive access to a declared written field's host copy, typed by its handle (host
    /// side only: a device stage writes the device mirror).
    pub fn write<T: Element>(&self, field: &Field<T>) -> Result<RefMut<'_, [T]>, StageError> {
        self.write_named(field.name)
    }

    /// [`StageCtx::read`] by name, for a field whose type is only known at run time (a field
    /// the scene names); a wrong `T` is an error, not a compile failure.
    pub fn read_named<T: Element>(&self, field: &str) -> Result<Ref<'_, [T]>, StageError> {
        self.check_read(Key::field(field))?;
        if self.device.is_some() && self.store.freshness(field)?.host_stale() {
            return Err(StageError::Other(format!(
                "'{}' runs on the device and read the host copy of '{field}', which is stale",
                self.name
            )));
        }
        Ok(self.store.read(field)?)
    }

    /// [`StageCtx::write`] by name (see [`StageCtx::read_named`]).
    pub fn write_named<T: Element>(&self, field: &str) -> Result<RefMut<'_, [T]>, StageError> {
        self.check_write(Key::field(field))?;
        if self.device.is_some() {
            return Err(StageError::Other(format!(
                "'{}' runs on the device and wrote the host copy of '{field}'",
                self.name
            )));
        }
        Ok(self.store.write(field)?)
    }

    /// The kind of a field, if the store has it (metadata: always allowed; reading or writing
    /// its values needs the declarations).
    pub fn field_kind(&self, name: &str) -> Option<crate::field::FieldKind> {
        self.store.kind_of(name)
    }

    /// Hands the current buffer of a declared field to the caller, leaving the store an
    /// identical copy ([`Store::detach`]): for a foreign view (a numpy array) that a stage
    /// kept past its call.
    pub fn detach(&self, name: &str) -> Result<crate::field::ColumnData, StageError> {
        self.check_read(Key::field(name))?;
        Ok(self.store.detach(name)?)
    }

    /// The whole store, read-only (requires reading all fields).
    pub fn store(&self) -> Result<&Store, StageError> {
        self.check_read(Key::AllFields)?;
        Ok(self.store)
    }

    /// Number of particles (always allowed).
    pub fn len(&self) -> usize {
        self.store.len()
    }

    /// Whether there are no particles.
    pub fn is_empty(&self) -> bool {
        self.store.is_empty()
    }

    /// The lattice (requires reading the particle set).
    pub fn lattice(&self) -> Result<Option<&Lattice>, StageError> {
        self.check_read(Key::Particles)?;
        Ok(self.store.lattice())
    }

    /// Lattice cell of particle `p` (requires reading the particle set).
    pub fn cell_of(&self, p: usize) -> Result<Option<IVec3>, StageError> {
        self.check_read(Key::Particles)?;
        Ok(self.store.cell_of(p))
    }

    /// Every particle's linear lattice cell at once, or [`crate::lattice::NONE`] (requires
    /// reading the particle set; [`crate::Lattice::coords`] gives (i, j, k)).
    pub fn cell_indices(&self) -> Result<&[u32], StageError> {
        self.check_read(Key::Particles)?;
        Ok(self.store.cell_indices())
    }

    /// Every particle's lattice cell (i, j, k) at once, `None` off the lattice (requires
    /// reading the particle set): what a loop over [`StageCtx::cell_of`] gives, faster.
    pub fn cells(&self) -> Result<Vec<Option<IVec3>>, StageError> {
        let indices = self.cell_indices()?;
        let Some(lat) = self.store.lattice() else {
            return Ok(vec![None; indices.len()]);
        };
        Ok(indices
            .iter()
            .map(|&l| (l != crate::lattice::NONE).then(|| lat.coords(l)))
            .collect())
    }

    /// Stable particle ids (requires reading the particle set).
    pub fn ids(&self) -> Result<&[u64], StageError> {
        self.check_read(Key::Particles)?;
        Ok(self.store.ids())
    }

    /// Queues a new particle (applied after this stage). Requires writing the particle set.
    pub fn spawn(
        &mut self,
        values: Vec<(&'static str, Value)>,
        cell: Option<IVec3>,
    ) -> Result<(), StageError> {
        self.check_write(Key::Particles)?;
        self.commands.spawns.push((values, cell));
        Ok(())
    }

    /// Queues moving particle `p` to lattice cell `cell` (applied after this stage, all moves
    /// at once, before removals). Its position field is the stage's to update. Requires writing
    /// the particle set.
    pub fn relocate(&mut self, p: usize, cell: IVec3) -> Result<(), StageError> {
        self.check_write(Key::Particles)?;
        self.commands.moves.push((p, cell));
        Ok(())
    }

    /// Queues the removal of particle `p` (applied after this stage, before queued spawns).
    pub fn despawn(&mut self, p: usize) -> Result<(), StageError> {
        self.check_write(Key::Particles)?;
        self.commands.despawns.push(p);
        Ok(())
    }

    /// Shared access to a declared resource.
    pub fn resource<T: 'static>(&self, name: &str) -> Result<Ref<'_, T>, StageError> {
        self.check_read(Key::resource(name))?;
        Ok(self.resources.get(name)?)
    }

    /// Whether a declared resource holds a value yet.
    pub fn has_resource(&self, name: &str) -> bool {
        self.info.may_read(&Key::resource(name)) && self.resources.is_set(name)
    }

    /// Stores a declared written resource.
    pub fn set_resource<T: Send + 'static>(&self, name: &str, value: T) -> Result<(), StageError> {
        self.check_write(Key::resource(name))?;
        Ok(self.resources.set(name, value)?)
    }

    /// Exclusive access to a declared written resource.
    pub fn resource_mut<T: 'static>(&self, name: &str) -> Result<RefMut<'_, T>, StageError> {
        self.check_write(Key::resource(name))?;
        Ok(self.resources.get_mut(name)?)
    }

    /// Adds to a run-long f64 total (e.g. `"energy_absorbed_J"`).
    pub fn ledger_add(&mut self, key: &str, amount: f64) {
        self.ledger.add(key, amount);
    }

    /// Run-long totals so far.
    pub fn ledger(&self) -> &Ledger {
        self.ledger
    }

    /// Records a diagnostic value for this frame's row of the report.
    pub fn record(&mut self, key: &str, value: f64) {
        self.record.set(key, value, false);
    }

    /// Adds to a count of this frame (substeps over the frame's steps, ...), averaged per
    /// frame in the summary.
    pub fn record_sum(&mut self, key: &str, value: f64) {
        let v = self.record.get(key).unwrap_or(0.0) + value;
        self.record.set(key, v, true);
    }

    /// Records the largest value seen this frame.
    pub fn record_max(&mut self, key: &str, value: f64) {
        let v = self.record.get(key).map_or(value, |old| old.max(value));
        self.record.set(key, v, false);
    }

    /// Records a count for this frame (averaged in the Table-2 summary).
    pub fn record_count(&mut self, key: &str, value: f64) {
        self.record.set(key, value, true);
    }

    /// The world the scene sets up (domain, objects, planes, sources, air, view).
    pub fn world(&self) -> &World {
        self.world
    }

    /// Input and output locations.
    pub fn paths(&self) -> &Paths {
        self.paths
    }

    /// Time of this step.
    pub fn time(&self) -> Time {
        self.time
    }

    /// Step length, s.
    pub fn dt(&self) -> f64 {
        self.time.dt
    }

    /// Step length in thermal time (`dt * thermal_speedup`), s: what heat stages integrate over.
    pub fn thermal_dt(&self) -> f64 {
        self.time.dt * self.thermal_speedup
    }

    /// Thermal time at the start of this step (`t * thermal_speedup`), s.
    pub fn thermal_time(&self) -> f64 {
        self.time.t * self.thermal_speedup
    }

    /// A seed for this stage and step, derived from the scene seed, the stage name, the frame
    /// and the substep: the same on every run and every thread count. `stream` separates
    /// independent random streams of one stage.
    pub fn seed(&self, stream: u64) -> u64 {
        let mut h = splitmix(self.seed ^ 0x1ce_3e17);
        for b in self.name.bytes() {
            h = splitmix(h ^ b as u64);
        }
        splitmix(
            h ^ splitmix(((self.time.frame as u64) << 32) | self.time.substep as u64)
                ^ splitmix(stream),
        )
    }

    /// The stage's name in the scene.
    pub fn name(&self) -> &str {
        self.name
    }
}

/// SplitMix64 finaliser: a cheap, well-mixed hash for seed derivation.
pub fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// What an access key names, for a refusal.
fn described(key: &Key) -> String {
    match key {
        Key::Field(n) => format!("field '{n}'"),
        Key::AllFields => "all fields (the whole store)".into(),
        Key::Resource(n) => format!("resource '{n}'"),
        Key::Particles => "the particle set (the lattice)".into(),
    }
}
