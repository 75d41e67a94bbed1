//! `icemelt._native`: the Python bindings of icemelt (pyo3). The pure-Python package
//! `icemelt` (`python/icemelt/`) wraps these in the documented API; see docs/python.md.
//!
//! A simulation from Python is the same [`Simulation`] the CLI runs, driven by the same
//! calls ([`icemelt::prepare`], [`icemelt::manifest`], `start`, `step`, `finish`), so a scene
//! run from Python writes the same files as `icemelt run`.
//!
//! # Field views without copies
//!
//! [`Simulation::field`] hands out a read-only numpy array that points into the store's own
//! column. Its base object holds the simulation, so the memory lives as long as the array. Before
//! anything changes the store (a step, a resume, a device download), every column that still has a
//! live view is [detached](icemelt::framework::Store::detach): the view keeps the old buffer, a
//! snapshot of the frame it was taken at, and the store goes on with a copy. A view costs no copy
//! while the simulation stands still, and one copy of its column if it is kept across a step.

mod stage;

use std::collections::HashMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex, Weak};

use icemelt::framework::error::Error;
use icemelt::framework::field::FieldKind;
use icemelt::framework::glam::Vec3;
use icemelt::framework::lattice::NONE;
use icemelt::SceneSource;
use numpy::ndarray::{ArrayView1, ArrayView2};
use numpy::{PyArray1, PyArray2};
use pyo3::exceptions::PyException;
use pyo3::prelude::*;
use pyo3::types::{PyDict, PyList};

pyo3::create_exception!(
    _native,
    IcemeltError,
    PyException,
    "Base of every icemelt error."
);
pyo3::create_exception!(
    _native,
    InputError,
    IcemeltError,
    "The input is unusable: a scene, a value, a path, a checkpoint (the CLI's exit code 2)."
);
pyo3::create_exception!(
    _native,
    RunError,
    IcemeltError,
    "The run failed inside a stage or while writing (the CLI's exit code 1)."
);

fn py_err(e: Error) -> PyErr {
    if e.is_bad_input() {
        InputError::new_err(e.to_string())
    } else {
        RunError::new_err(e.to_string())
    }
}

fn source_of(path: Option<PathBuf>) -> SceneSource {
    path.map(SceneSource::File).unwrap_or(SceneSource::BuiltIn)
}

/// Loads and validates a scene (`icemelt check`): returns its name, frames, frame time (s)
/// and the resolved scene text. `overrides` are `key.path=value` strings, as `--set`.
#[pyfunction]
#[pyo3(signature = (path, overrides))]
fn check_scene(
    path: Option<PathBuf>,
    overrides: Vec<String>,
) -> PyResult<(String, u32, f64, String, String)> {
    let registry = icemelt::registry();
    let loaded = icemelt::load(&source_of(path), &overrides, &registry).map_err(py_err)?;
    let resolved = icemelt::framework::scene::resolved_ron(&loaded.scene);
    Ok((
        loaded.scene.name.clone(),
        loaded.scene.frames,
        loaded.scene.frame_time,
        loaded.file.clone(),
        resolved,
    ))
}

/// Loads plugins (`--plugin`) into this process; returns their names.
#[pyfunction]
fn load_plugins(specs: Vec<String>) -> PyResult<Vec<String>> {
    icemelt::load_plugins(&specs).map_err(py_err)
}

/// Chooses the compute backend of this process: `"auto"`, `"cpu"` or `"gpu"` (once; a later
/// different choice is refused). `None` keeps the choice made, or makes the CLI's default, the
/// CPU. Returns the GPU adapter's name when one is used.
#[pyfunction]
#[pyo3(signature = (backend=None))]
fn use_backend(py: Python<'_>, backend: Option<&str>) -> PyResult<Option<String>> {
    static CHOSEN: Mutex<Option<String>> = Mutex::new(None);
    let mut chosen = CHOSEN.lock().expect("not poisoned");
    let backend = match (backend, chosen.as_deref()) {
        (None, Some(first)) => first.to_string(),
        (None, None) => "cpu".to_string(),
        (Some(b), Some(first)) if b != first => {
            return Err(InputError::new_err(format!(
                "backend: this process already uses '{first}'; the backend is chosen once per process (start a new Python process for '{b}')"
            )))
        }
        (Some(b), _) => b.to_string(),
    };
    let b = backend
        .parse()
        .map_err(|e: String| InputError::new_err(format!("backend: {e}")))?;
    // Opening a GPU adapter can take a while: without the GIL.
    let name = py.detach(|| icemelt::use_backend(b)).map_err(py_err)?;
    *chosen = Some(backend);
    Ok(name)
}

/// The buffer behind one generation of views of one column: `None` while it is the store's
/// own, then the detached buffer (a `ColumnData` or a `Vec`), kept only to stay allocated.
pub(crate) struct ViewState {
    pub(crate) detached: Mutex<Option<Box<dyn std::any::Any + Send>>>,
}

/// The base object of every numpy array the package hands out: keeps the simulation (and so
/// the store's buffer) alive, and, once detached, the buffer itself.
#[pyclass(frozen, module = "icemelt._native")]
pub(crate) struct ViewOwner {
    pub(crate) _state: Arc<ViewState>,
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Which {
    Column(&'static str),
    Cells,
    Ids,
}

/// A lattice's dims, origin (m) and spacing (m).
pub(crate) type Geometry = ([u32; 3], [f32; 3], f32);

/// A simulation: a prepared scene, its thread pool and its run directory.
#[pyclass(unsendable, module = "icemelt._native", name = "Simulation")]
struct PySimulation {
    sim: icemelt::framework::Simulation,
    pool: rayon::ThreadPool,
    threads: usize,
    overrides: Vec<String>,
    /// Live view generations, by what they view.
    views: HashMap<Which, Weak<ViewState>>,
    finished: bool,
    /// The run directory of a finished (released) run.
    out_dir: Option<PathBuf>,
    /// Why the run stopped, once a start, step or finish failed: it is not stepped again.
    failed: Option<String>,
}

impl Drop for PySimulation {
    /// Views outlive their simulation: each live one takes its column's buffer.
    fn drop(&mut self) {
        self.detach_views();
    }
}

fn pool(threads: usize) -> PyResult<rayon::ThreadPool> {
    let cores = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    if threads == 0 || threads > 4 * cores {
        return Err(InputError::new_err(format!(
            "threads: must be between 1 and {} (4 per core on this machine's {cores} cores; results are the same on any thread count); got {threads}",
            4 * cores
        )));
    }
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| RunError::new_err(format!("cannot start worker threads: {e}")))
}

impl PySimulation {
    /// Detaches every live view: call before anything that may change the store.
    fn detach_views(&mut self) {
        for (which, weak) in self.views.drain() {
            let Some(state) = weak.upgrade() else {
                continue;
            };
            let mut d = state.detached.lock().expect("not poisoned");
            if d.is_some() {
                continue;
            }
            let store = &mut self.sim.store;
            *d = Some(match which {
                Which::Column(name) => {
                    Box::new(store.detach(name).expect("a viewed column exists")) as _
                }
                Which::Cells => Box::new(store.detach_cells()) as _,
                Which::Ids => Box::new(store.detach_ids()) as _,
            });
        }
    }

    /// A failed start, step or finish leaves the run half-done: remember it, so it is not
    /// stepped or checkpointed again.
    fn note_failure(&mut self, r: Result<(), Error>) -> PyResult<()> {
        r.map_err(|e| {
            self.failed = Some(e.to_string());
            py_err(e)
        })
    }

    /// The shared state of the current generation of views of `which`.
    fn state(&mut self, which: Which) -> Arc<ViewState> {
        if let Some(s) = self.views.get(&which).and_then(Weak::upgrade) {
            return s;
        }
        let s = Arc::new(ViewState {
            detached: Mutex::new(None),
        });
        self.views.insert(which, Arc::downgrade(&s));
        s
    }

    fn check_not_finished(&self) -> PyResult<()> {
        if let Some(why) = &self.failed {
            return Err(InputError::new_err(format!(
                "scene '{}': the run stopped at frame {} ({why}); the files written before are whole; make a new Simulation (or resume from a checkpoint) to run again",
                self.sim.scene.name,
                self.sim.frame()
            )));
        }
        if self.finished {
            return Err(InputError::new_err(format!(
                "scene '{}': all {} frames are done and the run is finished",
                self.sim.scene.name, self.sim.scene.frames
            )));
        }
        Ok(())
    }

    fn start_in(&mut self, py: Python<'_>, out: PathBuf) -> PyResult<()> {
        if self.sim.is_started() {
            return Ok(());
        }
        self.detach_views();
        let manifest = icemelt::manifest(&self.sim, &self.overrides, self.threads);
        let (sim, pool) = (&mut self.sim, &self.pool);
        let r = py.detach(|| pool.install(|| sim.start(&out, manifest)));
        self.note_failure(r)
    }
}

/// Makes a read-only numpy array over `len` elements of `T` at `ptr` (`width` components
/// each), based on a new owner of `state`.
///
/// # Safety
/// `ptr` must point to `len * width` initialised elements that stay valid and unchanged while
/// `state` is not detached (the store's buffer) and, once detached, are the held buffer. The
/// simulation detaches every live generation before its store changes and when it is dropped.
unsafe fn view<'py, T: numpy::Element>(
    py: Python<'py>,
    state: Arc<ViewState>,
    ptr: *const T,
    len: usize,
    width: usize,
) -> PyResult<Bound<'py, PyAny>> {
    let owner = Bound::new(py, ViewOwner { _state: state })?.into_any();
    // An empty column's pointer may dangle; numpy needs none for zero elements.
    let arr = if width == 1 {
        // SAFETY: the caller guarantees `ptr` points to `len` valid elements.
        let v = unsafe { ArrayView1::from_shape_ptr(len, ptr) };
        // SAFETY: `owner` keeps the buffer alive (see the module doc) and nothing reallocates it.
        unsafe { PyArray1::borrow_from_array(&v, owner) }.into_any()
    } else {
        // SAFETY: as above, with `width` components per element.
        let v = unsafe { ArrayView2::from_shape_ptr((len, width), ptr) };
        // SAFETY: as above.
        unsafe { PyArray2::borrow_from_array(&v, owner) }.into_any()
    };
    let kwargs = PyDict::new(py);
    kwargs.set_item("write", false)?;
    arr.call_method("setflags", (), Some(&kwargs))?;
    Ok(arr)
}

// The `(n, 3)` views of vector columns rely on glam's `Vec3` being three packed `f32`.
const _: () = assert!(std::mem::size_of::<Vec3>() == 12 && std::mem::align_of::<Vec3>() == 4);

fn kind_name(k: FieldKind) -> &'static str {
    match k {
        FieldKind::F32 => "f32",
        FieldKind::Vec3 => "vec3",
        FieldKind::U32 => "u32",
    }
}

#[pymethods]
impl PySimulation {
    /// Prepares a scene (loads, plans, voxelises); writes nothing until the first step.
    #[new]
    #[pyo3(signature = (path, overrides, threads))]
    fn new(
        py: Python<'_>,
        path: Option<PathBuf>,
        overrides: Vec<String>,
        threads: usize,
    ) -> PyResult<Self> {
        let pool = pool(threads)?;
        let registry = icemelt::registry();
        let source = source_of(path);
        // The GIL is let go while Rust works: a Python stage's worker thread takes it.
        let sim = py
            .detach(|| pool.install(|| icemelt::prepare(&source, &overrides, &registry)))
            .map_err(py_err)?;
        Ok(PySimulation {
            sim,
            pool,
            threads,
            overrides,
            views: HashMap::new(),
            finished: false,
            out_dir: None,
            failed: None,
        })
    }

    /// Reopens the run in `dir` at its checkpoint (`icemelt run --resume`).
    #[staticmethod]
    fn resume(py: Python<'_>, dir: PathBuf, threads: usize) -> PyResult<Self> {
        let pool = pool(threads)?;
        let registry = icemelt::registry();
        let sim = py
            .detach(|| pool.install(|| icemelt::resume(&dir, &registry)))
            .map_err(py_err)?;
        Ok(PySimulation {
            sim,
            pool,
            threads,
            overrides: vec![],
            views: HashMap::new(),
            finished: false,
            out_dir: None,
            failed: None,
        })
    }

    /// Claims the run directory `out` and writes the frame-0 files (once).
    fn start(&mut self, py: Python<'_>, out: PathBuf) -> PyResult<()> {
        self.check_not_finished()?;
        self.start_in(py, out)
    }

    /// The default run directory, `out/<scene name>`.
    fn default_out(&self) -> PathBuf {
        icemelt::default_out_dir(&self.sim)
    }

    /// Simulates one frame (the run must be started); returns the frame's diagnostics.
    /// The last frame finishes the run (`timings.json`, the checkpoint removed).
    fn step(&mut self, py: Python<'_>) -> PyResult<Py<PyDict>> {
        self.check_not_finished()?;
        if !self.sim.is_started() {
            return Err(InputError::new_err("start the run before stepping it"));
        }
        self.detach_views();
        // The GIL is let go while Rust works: a Python stage's worker thread takes it.
        let (sim, pool) = (&mut self.sim, &self.pool);
        let r = py.detach(|| pool.install(|| sim.step().map(|_| ())));
        self.note_failure(r)?;
        if self.sim.frame() >= self.sim.scene.frames {
            let (sim, pool) = (&mut self.sim, &self.pool);
            let r = py.detach(|| pool.install(|| sim.finish().map(|_| ())));
            self.note_failure(r)?;
            self.out_dir = Some(self.sim.paths.out_dir.clone());
            // As the CLI's process ends: the run directory's lock goes, the files stay.
            self.sim.release();
            self.finished = true;
        }
        let d = PyDict::new(py);
        for (k, v, _) in self.sim.record().iter() {
            d.set_item(k, v)?;
        }
        py.check_signals()?;
        Ok(d.unbind())
    }

    /// Whether every frame is done and the run finished.
    #[getter]
    fn finished(&self) -> bool {
        self.finished
    }

    /// Writes the run's checkpoint (`checkpoint.bin` in the run directory); returns its path.
    fn checkpoint(&mut self, py: Python<'_>) -> PyResult<PathBuf> {
        self.check_not_finished()?;
        if !self.sim.is_started() {
            return Err(InputError::new_err(
                "a checkpoint belongs to a run directory: start the run (step or run) first",
            ));
        }
        self.detach_views();
        let (sim, pool) = (&mut self.sim, &self.pool);
        py.detach(|| pool.install(|| sim.write_checkpoint()))
            .map_err(py_err)?;
        Ok(self
            .sim
            .paths
            .out_dir
            .join(icemelt::framework::checkpoint::FILE))
    }

    /// Writes a checkpoint every `every` frames (0: never), as `--checkpoint-every`.
    fn set_checkpoint_every(&mut self, every: u32) {
        self.sim.set_checkpoint_every(every);
    }

    /// The run directory, once started.
    #[getter]
    fn out(&self) -> Option<PathBuf> {
        self.out_dir.clone().or_else(|| {
            self.sim
                .is_started()
                .then(|| self.sim.paths.out_dir.clone())
        })
    }

    #[getter]
    fn frame(&self) -> u32 {
        self.sim.frame()
    }

    #[getter]
    fn frames(&self) -> u32 {
        self.sim.scene.frames
    }

    #[getter]
    fn time(&self) -> f64 {
        self.sim.time_s()
    }

    #[getter]
    fn threads(&self) -> usize {
        self.threads
    }

    #[getter]
    fn scene_name(&self) -> String {
        self.sim.scene.name.clone()
    }

    #[getter]
    fn particles(&self) -> usize {
        self.sim.store.len()
    }

    #[getter]
    fn gpu_adapter(&self) -> Option<String> {
        self.sim.gpu_adapter().map(str::to_string)
    }

    /// The resolved scene text (`scene.ron`).
    #[getter]
    fn resolved_scene(&self) -> String {
        self.sim.resolved_scene().to_string()
    }

    /// Every field: (name, kind, unit, doc), in name order.
    fn field_specs(&self) -> Vec<(String, &'static str, String, String)> {
        self.sim
            .store
            .specs()
            .into_iter()
            .map(|s| {
                (
                    s.name.to_string(),
                    kind_name(s.kind),
                    s.unit.to_string(),
                    s.doc.to_string(),
                )
            })
            .collect()
    }

    /// A read-only numpy view of a field (no copy): shape (n,) for scalars, (n, 3) for
    /// vectors.
    fn field<'py>(slf: &Bound<'py, Self>, name: &str) -> PyResult<Bound<'py, PyAny>> {
        let py = slf.py();
        let mut this = slf.try_borrow_mut()?;
        let Some(name) = this
            .sim
            .store
            .field_names()
            .into_iter()
            .find(|n| *n == name)
        else {
            return Err(pyo3::exceptions::PyKeyError::new_err(format!(
                "no field '{name}'; this scene's fields: {}",
                this.sim.store.field_names().join(", ")
            )));
        };
        // A device-written column is brought back first (changes the store: detach first).
        if this
            .sim
            .store
            .freshness(name)
            .map(|f| f.host_stale())
            .unwrap_or(false)
        {
            this.detach_views();
            let this = &mut *this;
            let (sim, pool) = (&mut this.sim, &this.pool);
            py.detach(|| pool.install(|| sim.sync_host()))
                .map_err(py_err)?;
        }
        let state = this.state(Which::Column(name));
        let store = &this.sim.store;
        let len = store.len();
        let Some(kind) = store.kind_of(name) else {
            return Err(RunError::new_err(format!("field '{name}' vanished")));
        };
        // Each arm: the pointer is the store's own buffer of `len` elements, and `state` is
        // the live generation of this column's views, detached before the store changes.
        match kind {
            FieldKind::F32 => {
                let ptr = store
                    .read::<f32>(name)
                    .map_err(|e| RunError::new_err(e.to_string()))?
                    .as_ptr();
                drop(this);
                // SAFETY: the store's buffer of `len` elements, detached before it changes.
                unsafe { view(py, state, ptr, len, 1) }
            }
            FieldKind::U32 => {
                let ptr = store
                    .read::<u32>(name)
                    .map_err(|e| RunError::new_err(e.to_string()))?
                    .as_ptr();
                drop(this);
                // SAFETY: the store's buffer of `len` elements, detached before it changes.
                unsafe { view(py, state, ptr, len, 1) }
            }
            FieldKind::Vec3 => {
                let ptr = store
                    .read::<Vec3>(name)
                    .map_err(|e| RunError::new_err(e.to_string()))?
                    .as_ptr();
                drop(this);
                // SAFETY: `Vec3` is three packed `f32` (12 bytes, align 4): `3 len` of them.
                unsafe { view(py, state, ptr.cast::<f32>(), len, 3) }
            }
        }
    }

    /// Each particle's stable id, a read-only view (no copy).
    fn ids<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        let py = slf.py();
        let mut this = slf.try_borrow_mut()?;
        let state = this.state(Which::Ids);
        let ids = this.sim.store.ids();
        let (ptr, len) = (ids.as_ptr(), ids.len());
        drop(this);
        // SAFETY: the store's id buffer, detached before the store changes.
        unsafe { view(py, state, ptr, len, 1) }
    }

    /// The lattice: dims, origin (m), spacing (m), or `None` without one.
    fn lattice_geometry(&self) -> Option<Geometry> {
        self.sim
            .store
            .lattice()
            .map(|l| (l.dims, l.origin.to_array(), l.spacing))
    }

    /// Each particle's linear lattice cell (`x + nx (y + ny z)`), or 2^32 - 1 off the
    /// lattice: a read-only view (no copy).
    fn cells<'py>(slf: &Bound<'py, Self>) -> PyResult<Bound<'py, PyAny>> {
        let py = slf.py();
        let mut this = slf.try_borrow_mut()?;
        let state = this.state(Which::Cells);
        let cells = this.sim.store.cell_indices();
        let (ptr, len) = (cells.as_ptr(), cells.len());
        drop(this);
        // SAFETY: the store's cell buffer, detached before the store changes.
        unsafe { view(py, state, ptr, len, 1) }
    }

    /// The report so far: (columns, rows), one row per frame from frame 0, `None` where a
    /// frame did not report a column.
    fn diagnostics<'py>(&self, py: Python<'py>) -> PyResult<(Vec<String>, Bound<'py, PyList>)> {
        let (columns, rows) = self.sim.diagnostics();
        let list = PyList::empty(py);
        for r in rows {
            list.append(r)?;
        }
        Ok((columns, list))
    }

    /// The run's timings so far (`timings.json`'s text).
    fn summary_json(&self) -> String {
        self.sim.summary().to_json()
    }
}

/// `icemelt compare A B [C ...]`: runs the scenes with one seed into `out` (one run directory
/// each and `compare.md`, `compare.json`, `compare.png`); returns the comparison as JSON.
#[pyfunction]
#[pyo3(signature = (scenes, out, overrides, seed, threads))]
fn compare(
    py: Python<'_>,
    scenes: Vec<PathBuf>,
    out: PathBuf,
    overrides: Vec<String>,
    seed: Option<u64>,
    threads: usize,
) -> PyResult<String> {
    let pool = pool(threads)?;
    let opts = icemelt::compare::CompareOptions {
        overrides,
        seed,
        out_dir: out,
        threads,
    };
    let cmp = py
        .detach(|| pool.install(|| icemelt::compare::compare(&scenes, &opts, &mut |_, _, _| {})))
        .map_err(py_err)?;
    serde_json::to_string(&cmp).map_err(|e| RunError::new_err(e.to_string()))
}

/// `icemelt study FILE`: runs the sweep (or `shard` "i/n" of it, as `--shard`), `jobs` points at a time on
/// `threads` threads in all, writes `study.json`, `.csv`, `.md` (and `.png`) into `out`
/// (default `out/study/<name>`); returns the result as JSON and the directory.
#[pyfunction]
#[pyo3(signature = (path, out, shard, jobs, threads))]
fn study(
    py: Python<'_>,
    path: PathBuf,
    out: Option<PathBuf>,
    shard: Option<String>,
    jobs: usize,
    threads: usize,
) -> PyResult<(String, PathBuf)> {
    use icemelt::study;
    pool(threads)?;
    pool(jobs).map_err(|_| {
        InputError::new_err(format!(
            "jobs: must be at least 1 and at most 4 per core; got {jobs}"
        ))
    })?;
    let shard = shard
        .as_deref()
        .map(study::parse_shard)
        .transpose()
        .map_err(InputError::new_err)?;
    let spec = study::load(&path).map_err(py_err)?;
    let out = out.unwrap_or_else(|| study::default_out_dir(&spec.name, shard));
    let r = py
        .detach(|| study::run_file(&path, shard, jobs, threads, &|_, _| {}))
        .map_err(py_err)?;
    study::write(&r, &out).map_err(py_err)?;
    let json = serde_json::to_string(&r).map_err(|e| RunError::new_err(e.to_string()))?;
    Ok((json, out))
}

/// The sentinel cell of a particle off the lattice.
#[pyfunction]
fn no_cell() -> u32 {
    NONE
}

/// The icemelt version and git revision this module was built from.
#[pyfunction]
fn build_info() -> (&'static str, Option<String>) {
    (
        env!("CARGO_PKG_VERSION"),
        icemelt::git_revision().map(str::to_string),
    )
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("IcemeltError", py.get_type::<IcemeltError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("RunError", py.get_type::<RunError>())?;
    m.add_class::<PySimulation>()?;
    m.add_class::<ViewOwner>()?;
    m.add_function(wrap_pyfunction!(check_scene, m)?)?;
    m.add_function(wrap_pyfunction!(load_plugins, m)?)?;
    m.add_function(wrap_pyfunction!(use_backend, m)?)?;
    m.add_function(wrap_pyfunction!(no_cell, m)?)?;
    m.add_function(wrap_pyfunction!(compare, m)?)?;
    m.add_function(wrap_pyfunction!(study, m)?)?;
    m.add_function(wrap_pyfunction!(stage::register_stage, m)?)?;
    m.add_class::<stage::PyStageCtx>()?;
    m.add_function(wrap_pyfunction!(build_info, m)?)?;
    Ok(())
}
