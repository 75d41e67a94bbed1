//! # icemelt
//!
//! Particle-based ice-melting simulation with virtual water (Lii & Wong 2014), as a framework:
//! a scheduler runs a RON-configured graph of [`Stage`](framework::Stage) trait objects over one
//! shared particle store. This crate is the facade and the command-line tool; the machinery is
//! in [`framework`], the physics in [`stages`].

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub mod bench;
pub mod compare;
pub mod plot;
pub mod study;
pub mod surface;

pub use icemelt_framework as framework;
pub use icemelt_stages as stages;

use framework::error::Error;
use framework::report::Manifest;
use framework::scene::{load_scene, load_text, LoadedScene};
use framework::{Registry, Simulation};

/// The built-in default scene, run by `icemelt` with no arguments.
pub const DEFAULT_SCENE: &str = include_str!("../configs/default.ron");

/// How the default scene is named in messages.
pub const DEFAULT_SCENE_LABEL: &str = "<built-in default scene>";

/// Every stage known: the framework's, the built-in ones, those of the plugins loaded with
/// [`load_plugins`], and those a host defined at run time (Python classes).
pub fn registry() -> Registry {
    let mut r = stages::registry();
    framework::plugin::register_loaded(&mut r)
        .expect("plugins were checked for clashes when they were loaded");
    framework::registry::with_hosted(&mut r)
        .expect("hosted stages are checked for clashes when they are registered");
    r
}

/// The GPU device chosen by [`use_backend`], handed to every simulation [`prepare`] makes.
static GPU: std::sync::OnceLock<Option<std::sync::Arc<framework::gpu::Gpu>>> =
    std::sync::OnceLock::new();

/// Chooses the compute backend for this process (once; later calls keep the first choice):
/// returns the GPU adapter's name when one is used.
pub fn use_backend(backend: framework::gpu::Backend) -> Result<Option<String>, Error> {
    if let Some(g) = GPU.get() {
        return Ok(g.as_ref().map(|g| g.adapter_name().to_string()));
    }
    let gpu = framework::gpu::Gpu::open(backend)?.map(std::sync::Arc::new);
    let name = gpu.as_ref().map(|g| g.adapter_name().to_string());
    let _ = GPU.set(gpu);
    Ok(name)
}

/// Loads plugins: each spec is a path to a library, or a bare name looked up on
/// `ICEMELT_PLUGIN_PATH` (`lib<name>.so` in its directories). Returns their names. A scene
/// cannot load a plugin by itself: only the user, through this call (`--plugin`), can.
pub fn load_plugins(specs: &[String]) -> Result<Vec<String>, Error> {
    let search = std::env::var("ICEMELT_PLUGIN_PATH").ok();
    let mut names = vec![];
    for spec in specs {
        let path = framework::plugin::resolve(spec, search.as_deref())?;
        let mut r = registry();
        names.push(framework::plugin::load(&path, &mut r)?);
    }
    Ok(names)
}

/// The `--max-memory` of this process, handed to every simulation [`prepare`] makes.
static MAX_MEMORY: std::sync::OnceLock<u64> = std::sync::OnceLock::new();

/// Sets the most memory a scene may need (`--max-memory`, bytes); `None` keeps the default,
/// the memory available on the machine. Once per process.
pub fn set_max_memory(bytes: Option<u64>) {
    if let Some(b) = bytes {
        let _ = MAX_MEMORY.set(b);
    }
}

/// Parses a memory size: bytes, or a number with KB, MB, GB (powers of 1000) or KiB, MiB,
/// GiB (powers of 1024), e.g. `512MiB`, `1.5GB`.
pub fn parse_size(text: &str) -> Result<u64, String> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let scale: f64 = match unit.trim().to_ascii_lowercase().as_str() {
        "" | "b" => 1.0,
        "kb" | "k" => 1e3,
        "mb" | "m" => 1e6,
        "gb" | "g" => 1e9,
        "kib" => 1024.0,
        "mib" => 1024.0 * 1024.0,
        "gib" => 1024.0 * 1024.0 * 1024.0,
        _ => {
            return Err(format!(
                "'{text}': the unit must be B, KB, MB, GB, KiB, MiB or GiB"
            ))
        }
    };
    let n: f64 = num
        .parse()
        .map_err(|_| format!("'{text}' is not a size such as 512MiB or 2GB"))?;
    let bytes = n * scale;
    if !(1.0..1.8e19).contains(&bytes) {
        return Err(format!("'{text}': must be at least 1 byte"));
    }
    Ok(bytes as u64)
}

/// Directory holding mesh files: `ICEMELT_MODELS`, default `models/`.
pub fn model_dir() -> PathBuf {
    std::env::var_os("ICEMELT_MODELS")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("models"))
}

/// Where a scene comes from.
#[derive(Clone, Debug)]
pub enum SceneSource {
    /// A RON file.
    File(PathBuf),
    /// [`DEFAULT_SCENE`].
    BuiltIn,
}

/// Loads, overrides and validates a scene.
pub fn load(
    source: &SceneSource,
    overrides: &[String],
    registry: &Registry,
) -> Result<LoadedScene, Error> {
    Ok(match source {
        SceneSource::File(p) => load_scene(p, overrides, registry)?,
        SceneSource::BuiltIn => load_text(
            DEFAULT_SCENE,
            DEFAULT_SCENE_LABEL,
            PathBuf::from("."),
            overrides,
            registry,
        )?,
    })
}

/// Loads a scene, plans it and runs every stage's `init` (voxelisation). Writes nothing.
pub fn prepare(
    source: &SceneSource,
    overrides: &[String],
    registry: &Registry,
) -> Result<Simulation, Error> {
    let loaded = load(source, overrides, registry)?;
    let mut sim = Simulation::new(loaded, registry, model_dir())?;
    sim.set_gpu(GPU.get().cloned().flatten());
    if let Some(&b) = MAX_MEMORY.get() {
        sim.set_max_memory(Some(b));
    }
    sim.init()?;
    Ok(sim)
}

/// Reopens the run in `dir` at its last checkpoint (`icemelt run --resume`), on the backend
/// chosen by [`use_backend`].
pub fn resume(dir: &Path, registry: &Registry) -> Result<Simulation, Error> {
    Simulation::resume(dir, registry, GPU.get().cloned().flatten())
}

/// The git revision this build was made from, when known.
pub fn git_revision() -> Option<&'static str> {
    let rev = env!("ICEMELT_GIT_REV");
    (!rev.is_empty()).then_some(rev)
}

/// The manifest of a run.
pub fn manifest(sim: &Simulation, overrides: &[String], threads: usize) -> Manifest {
    Manifest {
        icemelt_version: env!("CARGO_PKG_VERSION").into(),
        git_revision: git_revision().map(str::to_string),
        scene_file: sim.scene_file.clone(),
        scene_name: sim.scene.name.clone(),
        scene_sha256: framework::report::sha256_hex(sim.resolved_scene()),
        seed: sim.scene.seed,
        threads,
        frames: sim.scene.frames,
        overrides: overrides.to_vec(),
        gpu_adapter: sim.gpu_adapter().map(str::to_string),
        plugins: framework::plugin::loaded(),
    }
}

/// The default run directory of a scene: `out/<name>`.
pub fn default_out_dir(sim: &Simulation) -> PathBuf {
    Path::new("out").join(&sim.scene.name)
}

/// `icemelt check` text: the ordered graph with each stage's rate, effect, reads and writes,
/// the ordering edges, and what was dropped or added and why.
pub fn describe_plan(sim: &Simulation) -> String {
    let plan = &sim.plan;
    let mut s = String::new();
    let _ = writeln!(s, "scene '{}' ({}): valid", sim.scene.name, sim.scene_file);
    let _ = writeln!(
        s,
        "  {} frames x {} s, {} substeps; effects: [{}]; outputs: [report{}]",
        sim.scene.frames,
        sim.scene.frame_time,
        sim.scene.substeps,
        sim.scene.effects.join(", "),
        sim.scene
            .outputs
            .iter()
            .filter(|o| *o != framework::graph::REPORT)
            .map(|o| format!(", {o}"))
            .collect::<String>()
    );
    let _ = writeln!(s, "  {} particles after setup", sim.store.len());
    let _ = writeln!(s, "\nstages in execution order:");
    let list = |keys: &[framework::Key]| {
        if keys.is_empty() {
            "-".to_string()
        } else {
            keys.iter()
                .map(|k| k.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    for (i, p) in plan.stages.iter().enumerate() {
        let what = match (p.info.effect, p.info.output) {
            (_, Some(o)) => format!("output {o}"),
            (Some(e), None) => format!("effect {e}"),
            (None, None) => "core".into(),
        };
        let _ = writeln!(
            s,
            "  {}. {} [{}; {}; group '{}']",
            i + 1,
            p.name,
            what,
            p.info.rate,
            p.info.group
        );
        let _ = writeln!(s, "       reads:  {}", list(&p.info.reads));
        let _ = writeln!(s, "       writes: {}", list(&p.info.writes));
    }
    if !plan.edges.is_empty() {
        let _ = writeln!(s, "\nordering edges:");
        for e in &plan.edges {
            let _ = writeln!(
                s,
                "  {} -> {} (via {})",
                plan.stages[e.from].name, plan.stages[e.to].name, e.via
            );
        }
    }
    if !plan.added.is_empty() {
        let _ = writeln!(
            s,
            "\nadded for requested outputs: {}",
            plan.added.join(", ")
        );
    }
    let _ = writeln!(s, "\ndropped:");
    if plan.dropped.is_empty() {
        let _ = writeln!(s, "  (none)");
    }
    for d in &plan.dropped {
        let _ = writeln!(s, "  stages[{}] {}: {}", d.index, d.name, d.reason);
    }
    s.push_str(&describe_copies(sim));
    s
}

/// Where the stages run and the host-device copies of a steady-state frame, when a GPU is in
/// use (`--backend auto|gpu`); one line saying so otherwise.
fn describe_copies(sim: &Simulation) -> String {
    let mut s = String::new();
    let Some(adapter) = sim.gpu_adapter() else {
        let _ = writeln!(
            s,
            "\nbackend: CPU (every stage on the host, no copies; --backend gpu shows the device placement and its copies)"
        );
        return s;
    };
    let on_device: Vec<&str> = sim
        .plan
        .stages
        .iter()
        .zip(sim.sides())
        .filter(|(_, side)| **side == framework::residency::Side::Device)
        .map(|(p, _)| p.name.as_str())
        .collect();
    let _ = writeln!(
        s,
        "\nbackend: GPU {adapter}; on the device: {}",
        if on_device.is_empty() {
            "(none)".to_string()
        } else {
            on_device.join(", ")
        }
    );
    let copies = sim.planned_copies();
    let _ = writeln!(
        s,
        "copies in a steady-state frame (at most: structural stages are assumed to change the particle set):"
    );
    if copies.is_empty() {
        let _ = writeln!(s, "  (none)");
    }
    for c in copies {
        let dir = match c.to {
            framework::residency::Side::Device => "upload  ",
            framework::residency::Side::Host => "download",
        };
        let _ = writeln!(
            s,
            "  {dir} before {} ({}): {}",
            c.before,
            c.when,
            c.columns.join(", ")
        );
    }
    s
}

/// `icemelt stages` text: every registered stage with its origin, effect or output, rate,
/// parameters with defaults and units.
pub fn describe_stages(registry: &Registry) -> String {
    let mut s = String::new();
    for e in registry.entries() {
        let what = match (e.info.effect, e.info.output) {
            (_, Some(o)) => format!("output {o}"),
            (Some(x), None) => format!("effect {x}"),
            (None, None) => "core".into(),
        };
        let _ = writeln!(s, "{} ({}; {}; {})", e.name, e.origin, what, e.info.rate);
        let _ = writeln!(s, "    {}", e.summary);
        for (p, d) in params_with_defaults(e) {
            let range = match accepts(p) {
                a if a.is_empty() => String::new(),
                a => format!("; accepts {a}"),
            };
            let _ = writeln!(
                s,
                "    - {} = {}  [{}]  {}{range}",
                p.name, d, p.unit, p.doc
            );
        }
    }
    let _ = writeln!(s, "\neffects: {}", registry.effects().join(", "));
    let _ = writeln!(s, "outputs: {}", registry.outputs().join(", "));
    s
}

/// `icemelt stages --markdown`: the stage reference of `docs/stage-reference.md`, generated
/// from the registry (a test checks the committed file equals it): every stage with its
/// group, effect or output, rate, device path, the fields it reads and writes, and a table of
/// its parameters with defaults, units and accepted ranges.
pub fn describe_stages_markdown(registry: &Registry) -> String {
    let mut s = String::from(
        "# Stage reference\n\nGenerated by `icemelt stages --markdown` from the registry; do not edit \
         (`tests/integration/cli.rs` checks that this file equals the binary's output). What each stage \
         implements of the paper: [method.md](method.md) and [stages.md](stages.md).\n",
    );
    let list = |keys: &[icemelt_framework::Key]| -> String {
        if keys.is_empty() {
            "-".into()
        } else {
            keys.iter()
                .map(|k| format!("`{k}`"))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    for e in registry.entries() {
        let what = match (e.info.effect, e.info.output) {
            (_, Some(o)) => format!("output `{o}`"),
            (Some(x), None) => format!("effect `{x}`"),
            (None, None) => "always".into(),
        };
        let _ = writeln!(s, "\n## {}\n\n{}\n", e.name, e.summary);
        let _ = writeln!(
            s,
            "- {}; {}; runs {}; report group: {}; {}",
            e.origin,
            what,
            e.info.rate,
            e.info.group,
            if e.info.gpu {
                "CPU and device paths"
            } else {
                "CPU"
            }
        );
        let _ = writeln!(s, "- reads: {}", list(&e.info.reads));
        let _ = writeln!(s, "- writes: {}", list(&e.info.writes));
        if e.params.is_empty() {
            let _ = writeln!(s, "\nNo parameters.");
            continue;
        }
        let _ = writeln!(
            s,
            "\n| parameter | default | unit | accepts | meaning |\n|---|---|---|---|---|"
        );
        let cell = |t: &str| t.replace('|', "\\|");
        for (p, d) in params_with_defaults(e) {
            let _ = writeln!(
                s,
                "| `{}` | `{}` | {} | {} | {} |",
                p.name,
                cell(&d),
                cell(p.unit),
                cell(&accepts(p)),
                cell(p.doc)
            );
        }
    }
    let _ = writeln!(
        s,
        "\n## Effects and outputs\n\n- effects: {}\n- outputs: {}",
        registry.effects().join(", "),
        registry.outputs().join(", ")
    );
    s
}

/// A registered stage's parameter docs, each with its default as RON text (`-` where the
/// default does not hold it: a field of a variant other than the default one).
fn params_with_defaults(
    e: &framework::registry::Entry,
) -> Vec<(&'static framework::ParamDoc, String)> {
    e.params
        .iter()
        .map(|p| {
            (
                p,
                default_at(&e.defaults, p.name).unwrap_or_else(|| "-".into()),
            )
        })
        .collect()
}

/// The default at a parameter path (`a`, `a.b`, `a.Variant.b`) of a parameter struct's RON.
fn default_at(ron_text: &str, path: &str) -> Option<String> {
    let mut text = ron_text.to_string();
    let mut segments = path.split('.').peekable();
    while let Some(segment) = segments.next() {
        text = default_values(&text)
            .into_iter()
            .find(|(k, _)| k == segment)?
            .1;
        if let Some(variant) = segments.next_if(|s| s.starts_with(char::is_uppercase)) {
            text = text
                .strip_prefix(variant)?
                .strip_prefix('(')?
                .strip_suffix(')')?
                .to_string();
        }
    }
    Some(text)
}

/// The values a parameter accepts, as `icemelt stages` shows them (empty: any of its type).
fn accepts(p: &framework::ParamDoc) -> String {
    match p.accepts {
        framework::Accepts::Any => String::new(),
        framework::Accepts::Range(lo, hi) => format!("[{lo}, {hi}]"),
        framework::Accepts::Above(lo) => format!("> {lo}"),
    }
}

/// Splits the RON of a default parameter struct `(a: 1, b: Some(2))` into (name, value) pairs.
fn default_values(ron_text: &str) -> Vec<(String, String)> {
    let t = ron_text.trim();
    let inner = t
        .strip_prefix('(')
        .and_then(|t| t.strip_suffix(')'))
        .unwrap_or(t);
    let mut out = vec![];
    let (mut depth, mut start) = (0i32, 0usize);
    let bytes = inner.as_bytes();
    for i in 0..=bytes.len() {
        let c = bytes.get(i).copied().unwrap_or(b',');
        match c {
            b'(' | b'[' | b'{' => depth += 1,
            b')' | b']' | b'}' => depth -= 1,
            b',' if depth == 0 => {
                if let Some((k, v)) = inner[start..i].split_once(':') {
                    out.push((k.trim().to_string(), v.trim().to_string()));
                }
                start = i + 1;
            }
            _ => {}
        }
    }
    out
}
