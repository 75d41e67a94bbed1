//! The `icemelt` command line: `run`, `check`, `compare`, `stages`, `bench`; no arguments runs the built-in
//! default scene. Exit codes: 0 ok, 2 bad input, 1 internal failure.

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use icemelt::framework::error::Error as SimError;
use icemelt::{describe_plan, describe_stages, SceneSource};
use indicatif::{ProgressBar, ProgressStyle};

#[derive(Parser)]
#[command(
    name = "icemelt",
    version,
    about = "Particle-based ice-melting simulation with virtual water (Lii & Wong 2014)"
)]
struct Cli {
    /// Load a stage plugin: a path to its library, or a name found on ICEMELT_PLUGIN_PATH
    /// (repeatable; scenes can then name its stages).
    #[arg(long = "plugin", value_name = "PATH|NAME", global = true)]
    plugins: Vec<String>,
    /// Compute backend: auto (a GPU adapter if there is one), cpu, or gpu (required).
    #[arg(
        long,
        value_name = "auto|cpu|gpu",
        default_value = "cpu",
        global = true
    )]
    backend: icemelt::framework::gpu::Backend,
    /// Most memory a scene may need (estimated before anything is allocated): bytes, or a
    /// number with KB, MB, GB, KiB, MiB or GiB; default: the memory available on this machine.
    #[arg(long, value_name = "SIZE", global = true, value_parser = icemelt::parse_size)]
    max_memory: Option<u64>,
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scene and write its run directory.
    Run(RunArgs),
    /// Validate a scene and print the pruned, ordered stage graph (writes nothing).
    Check {
        /// Scene file (RON).
        scene: PathBuf,
        /// Override a value: key.path=value (value in RON), repeatable.
        #[arg(long = "set", value_name = "KEY=VALUE")]
        set: Vec<String>,
    },
    /// List every registered stage with its parameters, defaults and units.
    Stages {
        /// Write the stage reference as Markdown (docs/stage-reference.md is this output).
        #[arg(long)]
        markdown: bool,
    },
    /// Run two or more scenes with the same seed and write a side-by-side report (Markdown, JSON, PNG).
    Compare(CompareArgs),
    /// Reconstruct the surface of one phase of a particle file (.vtp) as the ParticleSurface
    /// stage does, timed; optionally write the mesh (OBJ) and the particles as binary XYZ for
    /// splashsurf (docs/surfaces.md).
    Surface(SurfaceArgs),
    /// Sweep knobs over a scene, measure each point's error and time, and write a table and
    /// an error-against-time plot with the Pareto front (see configs/studies/).
    Study(StudyArgs),
    /// Run the paper's benchmark scenes and print our times beside its Table 2.
    Bench {
        /// Frames per scene (default 100, 10 for --scaling; --full runs the paper's 1000).
        #[arg(long)]
        frames: Option<u32>,
        /// Run the paper's 1000 frames.
        #[arg(long)]
        full: bool,
        /// Only these benchmarks (cube, sphere, bunny, armadillo, mpm_cube, mpm_sphere), comma-separated.
        #[arg(long, value_delimiter = ',')]
        only: Vec<String>,
        /// Directory of the benchmark scenes.
        #[arg(long, default_value = "configs")]
        configs: PathBuf,
        /// Also write the rows as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Instead of Table 2: ray trace this many of the frames of each scene and print the
        /// rendering times beside the paper's Table 3.
        #[arg(long, value_name = "FRAMES_RENDERED")]
        render: Option<u32>,
        /// Instead of Table 2: run each scene on the CPU and on the GPU (an adapter is
        /// required; lavapipe on a machine without one) and print the per-stage times of the
        /// stages with a device path side by side.
        #[arg(long)]
        cpu_vs_gpu: bool,
        /// Instead of Table 2: the cube scene at grid resolutions 16^3 to 128^3 (`--grids`),
        /// ms per frame and peak memory against particle count (default 10 frames each).
        #[arg(long)]
        scaling: bool,
        /// Grid resolutions of `--scaling`, comma-separated.
        #[arg(long, value_delimiter = ',', default_values_t = [16u32, 32, 64, 128])]
        grids: Vec<u32>,
    },
}

#[derive(clap::Args)]
struct SurfaceArgs {
    /// Particle file (.vtp), e.g. a run's particles/particles_00300.vtp.
    particles: PathBuf,
    /// Which particles: water or ice.
    #[arg(long, default_value = "water", value_parser = ["water", "ice"])]
    phase: String,
    /// Particle radius, m (default: half the cube root of the median particle volume).
    #[arg(long)]
    particle_radius: Option<f32>,
    /// Smoothing length in radii (the kernel's support is twice this).
    #[arg(long, default_value_t = 2.0)]
    smoothing_length: f32,
    /// Grid cube edge in radii.
    #[arg(long, default_value_t = 0.5)]
    cube_size: f32,
    /// Iso-level of the colour field.
    #[arg(long, default_value_t = 0.6)]
    threshold: f32,
    /// Reconstructions to time (the median is printed).
    #[arg(long, default_value_t = 5)]
    repeat: usize,
    /// Write the mesh here (Wavefront OBJ; an existing file is not replaced).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write the particles of the phase here as binary f32 XYZ, splashsurf's input (an
    /// existing file is not replaced).
    #[arg(long)]
    xyz: Option<PathBuf>,
}

#[derive(clap::Args)]
struct CompareArgs {
    /// Two or more scenes (RON), e.g. the paper's method, its [IUDN10] twin and the MPM
    /// strategy; labelled A, B, C, ... in this order, ratios to A.
    #[arg(required = true, num_args = 2.., value_name = "SCENE")]
    scenes: Vec<PathBuf>,
    /// Number of frames for all (overrides the scenes' `frames`).
    #[arg(long)]
    frames: Option<u32>,
    /// Seed for all (default: the first scene's).
    #[arg(long)]
    seed: Option<u64>,
    /// Report directory (default out/compare/<a>_vs_<b>[_vs_<c>...]); the runs go in subdirectories.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override a value in every scene: key.path=value (value in RON), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// No progress output.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(clap::Args)]
struct StudyArgs {
    /// Study file (RON).
    #[arg(required_unless_present = "merge")]
    study: Option<PathBuf>,
    /// Points run at once.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Worker threads in all (default: all cores), shared by the jobs.
    #[arg(long)]
    threads: Option<usize>,
    /// Run only shard i of n (the points whose index is i modulo n).
    #[arg(long, value_name = "i/n")]
    shard: Option<String>,
    /// Join the study.json files of finished shards into one result.
    #[arg(long, value_name = "STUDY_JSON", num_args = 1.., conflicts_with_all = ["study", "shard"])]
    merge: Vec<PathBuf>,
    /// Output directory (default out/study/<name>, or .../shard_<i>_of_<n>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// No progress output.
    #[arg(long, short)]
    quiet: bool,
}

#[derive(clap::Args, Default)]
struct RunArgs {
    /// Scene file (RON); omitted: the built-in default scene.
    scene: Option<PathBuf>,
    /// Number of frames (overrides the scene's `frames`).
    #[arg(long)]
    frames: Option<u32>,
    /// Run directory (default out/<scene name>).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Override a value: key.path=value (value in RON), repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    threads: Option<usize>,
    /// No progress output.
    #[arg(long, short)]
    quiet: bool,
    /// Write the whole state to `checkpoint.bin` in the run directory every N frames
    /// (atomically; removed when the run completes), so `--resume` can continue it.
    #[arg(long, value_name = "N")]
    checkpoint_every: Option<u32>,
    /// Continue the run in DIR from its last checkpoint, with the run's own scene, frames
    /// and checkpoint interval; the result is the same as an uninterrupted run's.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["scene", "frames", "out", "set"])]
    resume: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    icemelt::set_max_memory(cli.max_memory);
    let result = icemelt::load_plugins(&cli.plugins)
        .and_then(|_| icemelt::use_backend(cli.backend))
        .map_err(anyhow::Error::from)
        .and_then(|adapter| {
            if let Some(a) = adapter {
                eprintln!("icemelt: GPU adapter {a}");
            }
            dispatch(cli.command)
        });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) if e.downcast_ref::<Interrupted>().is_some() => ExitCode::from(130),
        Err(e) => {
            let bad_input = e
                .downcast_ref::<SimError>()
                .is_some_and(SimError::is_bad_input);
            match e.downcast_ref::<SimError>() {
                // Our messages carry their causes already.
                Some(sim) => eprintln!("error: {sim}"),
                None => eprintln!("error: {e:#}"),
            }
            ExitCode::from(if bad_input { 2 } else { 1 })
        }
    }
}

fn dispatch(command: Option<Command>) -> Result<()> {
    match command {
        None => run(RunArgs::default()),
        Some(Command::Run(args)) => run(args),
        Some(Command::Check { scene, set }) => check(scene, set),
        Some(Command::Compare(args)) => compare(args),
        Some(Command::Surface(args)) => surface(args),
        Some(Command::Study(args)) => study(args),
        Some(Command::Bench {
            frames,
            full,
            only,
            configs,
            json,
            render,
            cpu_vs_gpu,
            scaling,
            grids,
        }) => {
            if scaling {
                return bench_scaling(frames.unwrap_or(10), &grids, configs, json);
            }
            let frames = if full { 1000 } else { frames.unwrap_or(100) };
            match (render, cpu_vs_gpu) {
                (Some(n), _) => bench_render(frames, n, only, configs),
                (None, true) => bench_backends(frames, only, configs, json),
                (None, false) => bench(frames, only, configs, json),
            }
        }
        Some(Command::Stages { markdown }) => {
            let r = icemelt::registry();
            if markdown {
                print!("{}", icemelt::describe_stages_markdown(&r));
            } else {
                print!("{}", describe_stages(&r));
            }
            Ok(())
        }
    }
}

fn bench_scaling(
    frames: u32,
    grids: &[u32],
    configs: PathBuf,
    json: Option<PathBuf>,
) -> Result<()> {
    eprintln!("bench: scaling, cube.ron at grids {grids:?} ({frames} frames each)");
    let rows = icemelt::bench::scaling(&configs, grids, frames)?;
    print!("{}", icemelt::bench::scaling_table(&rows, frames));
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&rows)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

/// Refuses a `--only` name that is none of `rows` (bad input: exit 2), naming those accepted.
fn surface(a: SurfaceArgs) -> Result<()> {
    use icemelt::stages::surface::particle_surface::{ParticleSurface, Phases};
    let stage = ParticleSurface {
        phases: Phases::Water,
        particle_radius: a.particle_radius.unwrap_or(0.0),
        smoothing_length: a.smoothing_length,
        cube_size: a.cube_size,
        threshold: a.threshold,
    };
    if let Err(errors) = icemelt::framework::Stage::validate(&stage) {
        let message = errors
            .iter()
            .map(|e| e.to_string())
            .collect::<Vec<_>>()
            .join("; ");
        return Err(
            SimError::from(icemelt::framework::error::SceneError::Value {
                file: "surface".into(),
                field: "parameters".into(),
                message,
            })
            .into(),
        );
    }
    let job = icemelt::surface::SurfaceJob {
        particles: a.particles,
        phase: if a.phase == "ice" { 0 } else { 1 },
        stage,
        repeat: a.repeat,
        out: a.out,
        xyz: a.xyz,
    };
    let r = icemelt::surface::run(&job)?;
    let p = r.reconstruction;
    println!(
        "{} particles, radius {} m, smoothing length {}, cube size {}, threshold {}",
        r.particles, p.radius, p.smoothing_length, p.cube_size, p.threshold
    );
    println!(
        "{} triangles, {} vertices, volume {:.6e} m^3",
        r.triangles, r.vertices, r.volume
    );
    let all: Vec<String> = r.ms.iter().map(|m| format!("{m:.2}")).collect();
    println!(
        "reconstruction: median {:.2} ms of {} ({} ms)",
        r.median_ms(),
        r.ms.len(),
        all.join(", ")
    );
    Ok(())
}

fn check_only<'a>(
    only: &[String],
    rows: impl Iterator<Item = &'a icemelt::bench::PaperRow>,
) -> Result<()> {
    let known: Vec<String> = rows.map(|r| r.key()).collect();
    if let Some(bad) = only.iter().find(|o| !known.contains(o)) {
        return Err(
            SimError::from(icemelt::framework::error::SceneError::Value {
                file: "bench".into(),
                field: "--only".into(),
                message: format!(
                    "unknown benchmark '{bad}' (accepted here: {})",
                    known.join(", ")
                ),
            })
            .into(),
        );
    }
    Ok(())
}

fn bench(frames: u32, only: Vec<String>, configs: PathBuf, json: Option<PathBuf>) -> Result<()> {
    let mut rows = vec![];
    let mut records = vec![];
    check_only(&only, icemelt::bench::rows())?;
    for row in icemelt::bench::rows() {
        if !only.is_empty() && !only.contains(&row.key()) {
            continue;
        }
        eprintln!("bench: {} ({frames} frames)", row.scene);
        let r = icemelt::bench::run_one(&configs, row, frames)?;
        records.push(serde_json::json!({
            "bench": row.name, "scene": row.scene, "frames": frames, "particles": r.particles,
            "simulation_ms_per_frame": r.summary.simulation_ms(),
            "groups_ms_per_frame": r.summary.groups().into_iter().collect::<std::collections::BTreeMap<_, _>>(),
            "average_counts": r.summary.counts.iter().cloned().collect::<std::collections::BTreeMap<_, _>>(),
            "paper_ms": row.ms, "paper_water_particles": row.water,
        }));
        rows.push(r);
    }
    print!("{}", icemelt::bench::table(&rows, frames));
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&records)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

fn bench_backends(
    frames: u32,
    only: Vec<String>,
    configs: PathBuf,
    json: Option<PathBuf>,
) -> Result<()> {
    use icemelt::framework::gpu::{Backend, Gpu};
    check_only(&only, icemelt::bench::TABLE_2.iter())?;
    let gpu =
        std::sync::Arc::new(Gpu::open(Backend::Gpu)?.context("--cpu-vs-gpu needs a GPU adapter")?);
    let mut text = format!(
        "CPU ({} threads) vs GPU ({}), median ms per frame over {frames} frames; copies are timed with the stage that needs them.\n\n| bench | stage | CPU ms | GPU ms | GPU / CPU |\n|---|---|---:|---:|---:|\n",
        rayon::current_num_threads(),
        gpu.adapter_name()
    );
    let mut records = vec![];
    for row in icemelt::bench::TABLE_2.iter() {
        if !only.is_empty() && !only.contains(&row.key()) {
            continue;
        }
        eprintln!("bench: {} ({frames} frames, CPU then GPU)", row.scene);
        let cpu = icemelt::bench::run_on(&configs, row, frames, Some(None))?;
        let dev = icemelt::bench::run_on(&configs, row, frames, Some(Some(gpu.clone())))?;
        text.push_str(&icemelt::bench::backend_rows(&cpu, &dev));
        let stages = |r: &icemelt::bench::BenchRow| {
            r.summary
                .stages
                .iter()
                .map(|s| (s.name.clone(), (s.side, s.median_ms())))
                .collect::<std::collections::BTreeMap<_, _>>()
        };
        records.push(serde_json::json!({
            "bench": row.name, "frames": frames, "adapter": gpu.adapter_name(),
            "cpu_stages_median_ms": stages(&cpu), "gpu_stages_median_ms": stages(&dev),
            "cpu_simulation_ms": cpu.summary.simulation_ms(),
            "gpu_simulation_ms": dev.summary.simulation_ms(),
            "gpu_transfers": dev.summary.transfers,
        }));
    }
    print!("{text}");
    if let Some(p) = json {
        std::fs::write(&p, serde_json::to_string_pretty(&records)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

fn bench_render(frames: u32, renders: u32, only: Vec<String>, configs: PathBuf) -> Result<()> {
    let mut rows = vec![];
    check_only(&only, icemelt::bench::TABLE_2.iter())?;
    for (i, row) in icemelt::bench::TABLE_2.iter().enumerate() {
        if !only.is_empty() && !only.contains(&row.key()) {
            continue;
        }
        eprintln!("bench: {} ({frames} frames, {renders} rendered)", row.scene);
        rows.push(icemelt::bench::render_one(&configs, i, frames, renders)?);
    }
    print!("{}", icemelt::bench::render_table(&rows, frames));
    Ok(())
}

fn compare(args: CompareArgs) -> Result<()> {
    let threads = args.threads.unwrap_or_else(default_threads);
    let pool = thread_pool(threads)?;
    let mut overrides = args.set.clone();
    if let Some(f) = args.frames {
        overrides.push(format!("frames={f}"));
    }
    let stem = |p: &PathBuf| {
        p.file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let out = args.out.clone().unwrap_or_else(|| {
        let stems: Vec<String> = args.scenes.iter().map(stem).collect();
        PathBuf::from("out/compare").join(stems.join("_vs_"))
    });
    let opts = icemelt::compare::CompareOptions {
        overrides,
        seed: args.seed,
        out_dir: out.clone(),
        threads,
    };
    let quiet = args.quiet;
    let mut last = (String::new(), 0u32);
    let cmp = pool.install(|| {
        icemelt::compare::compare(&args.scenes, &opts, &mut |scene, frame, frames| {
            let step = (frames / 10).max(1);
            if !quiet
                && (frame % step == 0 || frame == frames)
                && (scene, frame) != (&last.0, last.1)
            {
                eprintln!("compare: {scene} frame {frame}/{frames}");
                last = (scene.to_string(), frame);
            }
        })
    })?;
    if !quiet {
        for side in &cmp.sides {
            let p = &side.physics;
            let floor = if p.share_born_at_floor.is_finite() {
                format!(
                    "{} of new water at the floor",
                    icemelt::compare::percent(p.share_born_at_floor, 1)
                )
            } else {
                "no water particles born".to_string()
            };
            println!(
                "{}: {floor}, largest frame loss {}, {:.2} ms/frame",
                side.scene,
                icemelt::compare::percent(p.largest_frame_loss, 3),
                side.timing.simulation_ms_per_frame
            );
        }
    }
    println!("report written to {}", out.join("compare.md").display());
    Ok(())
}

fn study(args: StudyArgs) -> Result<()> {
    use icemelt::study;
    if !args.merge.is_empty() {
        let r = study::merge(&args.merge)?;
        let out = args
            .out
            .unwrap_or_else(|| PathBuf::from("out/study").join(&r.study.name));
        study::write(&r, &out)?;
        print!("{}", study::markdown(&r));
        println!("merged {} shards -> {}", args.merge.len(), out.display());
        return Ok(());
    }
    let file = args.study.expect("clap requires it");
    let shard = args
        .shard
        .as_deref()
        .map(study::parse_shard)
        .transpose()
        .map_err(|m| SimError::Output {
            path: PathBuf::from("--shard"),
            message: m,
        })?;
    if args.jobs == 0 {
        anyhow::bail!(SimError::Output {
            path: PathBuf::from("--jobs"),
            message: "must be at least 1".into()
        });
    }
    let threads = args.threads.unwrap_or_else(default_threads);
    check_threads(threads, "--threads")?;
    check_threads(args.jobs, "--jobs")?;
    let spec = study::load(&file)?;
    let out = args
        .out
        .unwrap_or_else(|| study::default_out_dir(&spec.name, shard));
    let quiet = args.quiet;
    if !quiet {
        let total = study::points(&spec).len();
        let mine = shard.map_or(total, |s| study::shard(study::points(&spec), s).len());
        eprintln!(
            "study '{}': {mine} of {total} points, {} at a time on {} threads each -> {}",
            spec.name,
            args.jobs,
            (threads / args.jobs).max(1),
            out.display()
        );
    }
    let r = study::run_file(&file, shard, args.jobs, threads, &|done, n| {
        if !quiet {
            eprintln!("study: {done}/{n} points done");
        }
    })?;
    study::write(&r, &out)?;
    print!("{}", study::markdown(&r));
    println!("study written to {}", out.display());
    Ok(())
}

fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// Most worker threads accepted: 4 per core. Results are the same on any thread count, so
/// more only costs: on 2 cores, 8 threads already take 1.5x the time of 2, and 256 threads 75x
/// (the idle workers spin before they sleep).
fn max_threads() -> usize {
    4 * default_threads()
}

fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    check_threads(threads, "--threads")?;
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("cannot start worker threads")
}

fn check_threads(threads: usize, flag: &str) -> Result<()> {
    if threads == 0 || threads > max_threads() {
        anyhow::bail!(SimError::Output {
            path: PathBuf::from(flag),
            message: format!(
                "must be between 1 and {} (4 per core on this machine's {} cores; results are the same on any thread count); got {threads}",
                max_threads(),
                default_threads()
            )
        });
    }
    Ok(())
}

fn check(scene: PathBuf, set: Vec<String>) -> Result<()> {
    let sim = icemelt::prepare(&SceneSource::File(scene), &set, &icemelt::registry())?;
    print!("{}", describe_plan(&sim));
    Ok(())
}

fn run(args: RunArgs) -> Result<()> {
    let source = args
        .scene
        .clone()
        .map(SceneSource::File)
        .unwrap_or(SceneSource::BuiltIn);
    let threads = args.threads.unwrap_or_else(default_threads);
    let pool = thread_pool(threads)?;
    pool.install(|| run_in_pool(args, source, threads))
}

fn run_in_pool(args: RunArgs, source: SceneSource, threads: usize) -> Result<()> {
    let registry = icemelt::registry();
    if args.checkpoint_every == Some(0) {
        anyhow::bail!(SimError::Output {
            path: PathBuf::from("--checkpoint-every"),
            message: "must be at least 1 frame".into()
        });
    }
    let (mut sim, out) = match &args.resume {
        Some(dir) => {
            let mut sim = icemelt::resume(dir, &registry)?;
            if let Some(n) = args.checkpoint_every {
                sim.set_checkpoint_every(n);
            }
            if !args.quiet {
                eprintln!(
                    "icemelt: resuming '{}' at frame {}/{}, {} particles, {} threads -> {}",
                    sim.scene.name,
                    sim.frame(),
                    sim.scene.frames,
                    sim.store.len(),
                    threads,
                    dir.display()
                );
            }
            (sim, dir.clone())
        }
        None => {
            let mut overrides = args.set.clone();
            if let Some(f) = args.frames {
                overrides.push(format!("frames={f}"));
            }
            let mut sim = icemelt::prepare(&source, &overrides, &registry)?;
            sim.set_checkpoint_every(args.checkpoint_every.unwrap_or(0));
            let out = args
                .out
                .clone()
                .unwrap_or_else(|| icemelt::default_out_dir(&sim));
            let manifest = icemelt::manifest(&sim, &overrides, threads);
            if !args.quiet {
                eprintln!(
                    "icemelt: scene '{}' ({}), {} particles, {} frames, {} threads -> {}",
                    sim.scene.name,
                    sim.scene_file,
                    sim.store.len(),
                    sim.scene.frames,
                    threads,
                    out.display()
                );
            }
            sim.start(&out, manifest)?;
            (sim, out)
        }
    };
    let frames = sim.scene.frames;
    let progress = Progress::new(frames as u64, args.quiet);
    let stop = interrupt_flag()?;
    let result = sim.run_until(None, &|| stop.load(Ordering::SeqCst), |p| {
        let counts = ["ice_particles", "water_particles"]
            .iter()
            .filter_map(|k| {
                p.record
                    .get(k)
                    .map(|v| format!("{}: {}", k.replace('_', " "), v))
            })
            .collect::<Vec<_>>()
            .join(", ");
        progress.frame(p.frame as u64, &counts);
    });
    progress.done();
    let (summary, interrupted) = result?;
    let shown = std::fs::canonicalize(&out).unwrap_or(out.clone());
    if interrupted {
        eprintln!(
            "icemelt: interrupted after frame {} of {frames}; every file in {} is whole (timings.json covers the frames done){}",
            sim.frame(),
            shown.display(),
            if sim.checkpoint_every() > 0 {
                format!(
                    "; continue with: icemelt run --resume {}",
                    shown.display()
                )
            } else {
                String::new()
            }
        );
        anyhow::bail!(Interrupted);
    }
    if !args.quiet {
        println!("{}", summary.table());
    }
    println!("output written to {}", shown.display());
    Ok(())
}

/// A run stopped by SIGINT or SIGTERM after finishing its frame (exit code 130).
#[derive(Debug)]
struct Interrupted;

impl std::fmt::Display for Interrupted {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("interrupted")
    }
}

impl std::error::Error for Interrupted {}

/// A flag that SIGINT and SIGTERM set; a second signal while it is set ends the process at
/// once with exit code 130 (every file is still whole: each is written atomically).
fn interrupt_flag() -> Result<Arc<AtomicBool>> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let flag = Arc::new(AtomicBool::new(false));
    for sig in [SIGINT, SIGTERM] {
        signal_hook::flag::register_conditional_shutdown(sig, 130, flag.clone())
            .context("cannot install the interrupt handler")?;
        signal_hook::flag::register(sig, flag.clone())
            .context("cannot install the interrupt handler")?;
    }
    Ok(flag)
}

/// A progress bar on a terminal, plain lines (about every 10%) elsewhere, nothing with -q.
struct Progress {
    bar: Option<ProgressBar>,
    plain: bool,
    total: u64,
}

impl Progress {
    fn new(total: u64, quiet: bool) -> Self {
        if quiet {
            return Progress {
                bar: None,
                plain: false,
                total,
            };
        }
        if std::io::stderr().is_terminal() {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "frame {pos}/{len} [{bar:30}] {elapsed_precise} ETA {eta} {msg}",
                )
                .expect("valid template")
                .progress_chars("=> "),
            );
            bar.enable_steady_tick(Duration::from_millis(200));
            Progress {
                bar: Some(bar),
                plain: false,
                total,
            }
        } else {
            Progress {
                bar: None,
                plain: true,
                total,
            }
        }
    }
    fn frame(&self, frame: u64, counts: &str) {
        if let Some(b) = &self.bar {
            b.set_position(frame);
            b.set_message(counts.to_string());
        } else if self.plain
            && (frame.is_multiple_of((self.total / 10).max(1)) || frame == self.total)
        {
            eprintln!("frame {frame}/{}: {counts}", self.total);
        }
    }
    fn done(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
