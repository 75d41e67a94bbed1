//! `icemelt bench`: runs the paper's benchmark scenes and prints our per-stage times beside the
//! paper's Table 2 (GTX 670 + i7-2600, 1000 frames each), with the ratio.

use std::fmt::Write as _;
use std::path::Path;
use std::sync::Arc;

use icemelt_framework::gpu::Gpu;

use crate::framework::error::Error;
use crate::framework::report::RunSummary;
use crate::SceneSource;

/// One row of the paper's Table 2.
pub struct PaperRow {
    /// Benchmark name in the paper.
    pub name: &'static str,
    /// Our scene file (in `configs/`).
    pub scene: &'static str,
    /// Ice particles.
    pub particles: u32,
    /// Average water particles.
    pub water: f64,
    /// Average marching-cubes triangles.
    pub triangles: f64,
    /// ms per frame: heat transfer, phase transition, virtual-water transfer, motion, MC, total.
    pub ms: [f64; 6],
    /// Whether our scene builds a surface (the paper's MC construction) to be timed: the
    /// lattice strategies' by marching cubes over Eq. 4, the MPM scenes by `ParticleSurface`.
    pub surface: bool,
}

impl PaperRow {
    /// The name `--only` selects it by: the scene file without `.ron`, `/` as `_` (`cube`,
    /// `mpm_cube`).
    pub fn key(&self) -> String {
        self.scene.trim_end_matches(".ron").replace('/', "_")
    }
}

/// The paper's Table 2 (the dragon row is run on the armadillo at the dragon's particle count).
pub const TABLE_2: [PaperRow; 4] = [
    PaperRow {
        name: "Cube",
        scene: "cube.ron",
        particles: 13_248,
        water: 3348.5,
        triangles: 9190.6,
        ms: [12.24, 1.01, 0.57, 23.16, 29.54, 66.52],
        surface: true,
    },
    PaperRow {
        name: "Sphere",
        scene: "sphere.ron",
        particles: 7_399,
        water: 3795.6,
        triangles: 6770.7,
        ms: [6.43, 0.98, 0.38, 15.99, 21.94, 45.72],
        surface: true,
    },
    PaperRow {
        name: "Bunny",
        scene: "bunny.ron",
        particles: 22_795,
        water: 6211.6,
        triangles: 25777.0,
        ms: [33.25, 1.40, 1.15, 54.62, 124.54, 214.96],
        surface: true,
    },
    PaperRow {
        name: "Dragon (armadillo)",
        scene: "armadillo.ron",
        particles: 53_351,
        water: 17390.1,
        triangles: 35161.0,
        ms: [144.58, 3.87, 4.14, 263.81, 268.86, 685.26],
        surface: true,
    },
];

/// The MPM strategy (`configs/mpm/`) on the paper's cube and sphere, beside the same rows of
/// Table 2. Its stages report as heat transfer (`MpmHeat`) and motion of particles
/// (`MpmMotion`), and its ice surface (`ParticleSurface`, the ice particles' colour field) as
/// MC construction; it has no phase-transition or virtual-water column.
pub const MPM_ROWS: [PaperRow; 2] = [
    PaperRow {
        name: "Cube (MPM)",
        scene: "mpm/cube.ron",
        surface: true,
        ..TABLE_2[0]
    },
    PaperRow {
        name: "Sphere (MPM)",
        scene: "mpm/sphere.ron",
        surface: true,
        ..TABLE_2[1]
    },
];

/// Every benchmark row: Table 2's four, then the MPM strategy's two.
pub fn rows() -> impl Iterator<Item = &'static PaperRow> {
    TABLE_2.iter().chain(MPM_ROWS.iter())
}

/// Our report groups, in the order of the paper's columns.
pub const GROUPS: [&str; 5] = [
    "heat transfer",
    "phase transition",
    "transfer of virtual water",
    "motion of particles",
    "MC construction",
];

/// Result of one benchmark scene.
pub struct BenchRow {
    /// The paper's row.
    pub paper: &'static PaperRow,
    /// Our ice particles after setup.
    pub particles: usize,
    /// Our run summary.
    pub summary: RunSummary,
}

/// Runs one benchmark scene for `frames` frames with no file outputs, on the process's backend
/// ([`crate::use_backend`]).
pub fn run_one(configs: &Path, row: &'static PaperRow, frames: u32) -> Result<BenchRow, Error> {
    run_on(configs, row, frames, None)
}

/// [`run_one`] with the device chosen here: `Some(None)` forces the CPU, `Some(Some(gpu))` the
/// GPU, `None` keeps the process's backend.
pub fn run_on(
    configs: &Path,
    row: &'static PaperRow,
    frames: u32,
    gpu: Option<Option<Arc<Gpu>>>,
) -> Result<BenchRow, Error> {
    let registry = crate::registry();
    // The surface on every frame as in the paper (MC construction), but no file written.
    let outputs = if row.surface {
        r#"outputs=["surface_stats"]"#
    } else {
        "outputs=[]"
    };
    let overrides = vec![
        format!("frames={frames}"),
        outputs.to_string(),
        "output_every=1".to_string(),
    ];
    let mut sim = crate::prepare(
        &SceneSource::File(configs.join(row.scene)),
        &overrides,
        &registry,
    )?;
    if let Some(g) = gpu {
        sim.set_gpu(g);
    }
    let particles = sim.store.len();
    let summary = sim.run(None, |_| {})?;
    Ok(BenchRow {
        paper: row,
        particles,
        summary,
    })
}

/// Per-stage CPU and GPU times of one scene, for the stages with a device path, as Markdown
/// rows `| bench | stage | CPU ms | GPU ms | GPU / CPU |` (medians per frame), then the
/// simulation totals (means) with the bytes copied per frame.
pub fn backend_rows(cpu: &BenchRow, gpu: &BenchRow) -> String {
    let mut s = String::new();
    for g in gpu.summary.stages.iter().filter(|st| st.side == "device") {
        let Some(c) = cpu.summary.stages.iter().find(|st| st.name == g.name) else {
            continue;
        };
        let (a, b) = (c.median_ms(), g.median_ms());
        // A stage the CPU skipped on most frames has a median of 0: no ratio.
        let ratio = if a >= 0.01 {
            format!("{:.2}x", b / a)
        } else {
            "-".into()
        };
        let _ = writeln!(
            s,
            "| {} | {} | {a:.2} | {b:.2} | {ratio} |",
            cpu.paper.name, g.name
        );
    }
    let (a, b) = (cpu.summary.simulation_ms(), gpu.summary.simulation_ms());
    let copies = gpu
        .summary
        .transfers
        .map(|t| {
            format!(
                ", {:.0} KiB copied per frame",
                (t.upload_bytes + t.download_bytes) as f64
                    / gpu.summary.frames.max(1) as f64
                    / 1024.0
            )
        })
        .unwrap_or_default();
    let _ = writeln!(
        s,
        "| {} | simulation total (mean{copies}) | {a:.2} | {b:.2} | {:.2}x |",
        cpu.paper.name,
        b / a.max(1e-9)
    );
    s
}

/// The Table-2 comparison as Markdown.
pub fn table(rows: &[BenchRow], frames: u32) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "ms per frame, mean over {frames} frames (paper: 1000 frames, GTX 670 + i7-2600). ours / paper (ratio).\n");
    let _ = writeln!(
        s,
        "| bench | ice particles | # water particles | # MC tri. | heat transfer | phase transition | transfer of VW | motion of particles | MC construction | total |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        let groups = r.summary.groups();
        let ms = |g: &str| groups.iter().find(|(n, _)| n == g).map(|(_, v)| *v);
        let count = |k: &str| {
            r.summary
                .counts
                .iter()
                .find(|(n, _)| n == k)
                .map(|(_, v)| *v)
        };
        let cell = |ours: Option<f64>, paper: f64| match ours {
            Some(o) => format!("{o:.2} / {paper:.2} ({:.2}x)", o / paper),
            None => format!("- / {paper:.2}"),
        };
        let mut line = format!(
            "| {} | {} / {} | {} | {} |",
            r.paper.name,
            r.particles,
            r.paper.particles,
            match count("water_particles") {
                Some(w) => format!("{w:.1} / {:.1}", r.paper.water),
                None => format!("- / {:.1}", r.paper.water),
            },
            match count("triangles") {
                Some(t) => format!("{t:.1} / {:.1}", r.paper.triangles),
                None => format!("- / {:.1}", r.paper.triangles),
            }
        );
        for (i, g) in GROUPS.iter().enumerate() {
            line.push_str(&format!(" {} |", cell(ms(g), r.paper.ms[i])));
        }
        line.push_str(&format!(
            " {} |",
            cell(Some(r.summary.simulation_ms()), r.paper.ms[5])
        ));
        let _ = writeln!(s, "{line}");
    }
    s
}

/// The paper's Table 3 (720 x 720, ms per frame): mesh BVH build, metaball BVH build, tracing,
/// total; rows in the order of [`TABLE_2`].
pub const TABLE_3: [[f64; 4]; 4] = [
    [87.72, 75.83, 258.52, 422.07],
    [95.75, 70.43, 593.44, 759.62],
    [84.60, 53.62, 642.01, 780.23],
    [109.59, 79.33, 1086.67, 1275.59],
];

/// Rendering times of one benchmark scene.
pub struct RenderRow {
    /// The paper's Table-2 row (names the bench).
    pub paper: &'static PaperRow,
    /// The paper's Table-3 numbers.
    pub paper_ms: [f64; 4],
    /// Frames rendered and timed.
    pub rendered: usize,
    /// Medians over the rendered frames: mesh BVH, metaball BVH, tracing, ms.
    pub ms: [f64; 3],
    /// Mean triangles and water particles of the rendered frames.
    pub triangles: f64,
    /// Mean water particles of the rendered frames.
    pub water: f64,
}

/// Simulates `frames` frames of benchmark `index` (of [`TABLE_2`]) and ray traces `renders`
/// of them at the scene's image size; the images go to a temporary directory that is removed.
pub fn render_one(
    configs: &Path,
    index: usize,
    frames: u32,
    renders: u32,
) -> Result<RenderRow, Error> {
    let row = &TABLE_2[index];
    let every = (frames / renders.max(1)).max(1);
    let overrides = vec![
        format!("frames={frames}"),
        "outputs=[\"images\"]".to_string(),
        format!("output_every={every}"),
    ];
    let registry = crate::registry();
    let mut sim = crate::prepare(
        &SceneSource::File(configs.join(row.scene)),
        &overrides,
        &registry,
    )?;
    let dir = std::env::temp_dir().join(format!(
        "icemelt-bench-{}-{}",
        std::process::id(),
        row.scene.trim_end_matches(".ron")
    ));
    let manifest = crate::manifest(&sim, &overrides, rayon::current_num_threads());
    let run = crate::framework::run_dir::RunDir::claim(&dir)?;
    sim.start_in(run.clone(), manifest)?;
    let mut samples: Vec<[f64; 5]> = vec![];
    let result = sim.run(None, |p| {
        let r = p.record;
        if let (Some(a), Some(b), Some(c)) = (
            r.get("render_mesh_bvh_ms"),
            r.get("render_metaball_bvh_ms"),
            r.get("render_trace_ms"),
        ) {
            let tris = r.get("triangles").unwrap_or(0.0);
            let water = r.get("water_particles").unwrap_or(0.0);
            samples.push([a, b, c, tris, water]);
        }
    });
    drop(sim);
    // Only what this run wrote there (proved by its file list), then the empty directory.
    run.remove_all()?;
    result?;
    let col = |k: usize| samples.iter().map(|s| s[k]).collect::<Vec<_>>();
    Ok(RenderRow {
        paper: row,
        paper_ms: TABLE_3[index],
        rendered: samples.len(),
        ms: [
            crate::framework::report::median(&col(0)),
            crate::framework::report::median(&col(1)),
            crate::framework::report::median(&col(2)),
        ],
        triangles: crate::framework::report::mean(&col(3)),
        water: crate::framework::report::mean(&col(4)),
    })
}

/// The Table-3 comparison as Markdown.
pub fn render_table(rows: &[RenderRow], frames: u32) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Ray tracing, ms per rendered frame, median (paper: 720 x 720 on a GTX 670). ours / paper (ratio); {frames} frames simulated per scene.\n"
    );
    let _ = writeln!(
        s,
        "| bench | frames rendered | # MC tri. | # water particles | mesh BVH | metaball BVH | tracing | total |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in rows {
        let cell = |o: f64, p: f64| format!("{o:.2} / {p:.2} ({:.2}x)", o / p);
        let total: f64 = r.ms.iter().sum();
        let _ = writeln!(
            s,
            "| {} | {} | {:.0} | {:.0} | {} | {} | {} | {} |",
            r.paper.name,
            r.rendered,
            r.triangles,
            r.water,
            cell(r.ms[0], r.paper_ms[0]),
            cell(r.ms[1], r.paper_ms[1]),
            cell(r.ms[2], r.paper_ms[2]),
            cell(total, r.paper_ms[3]),
        );
    }
    s
}

/// One size of the scaling sweep.
#[derive(Clone, Debug, serde::Serialize)]
pub struct ScalingRow {
    /// Grid resolution: cells along the domain's longest side.
    pub grid: u32,
    /// Ice particles after setup.
    pub particles: usize,
    /// Simulation ms per frame (mean), the surface included.
    pub ms_per_frame: f64,
    /// Mean ms per frame by Table-2 column.
    pub groups_ms: Vec<(String, f64)>,
    /// Conduction's internal substeps per frame (mean): the explicit heat equation's step
    /// shrinks with the cell squared.
    pub conduction_substeps: Option<f64>,
    /// Peak resident memory of the run above the process's before it, bytes (`None` where
    /// `/proc` cannot tell).
    pub peak_bytes: Option<u64>,
}

/// A `/proc/self/status` value in bytes (`VmRSS`, `VmHWM`).
fn proc_status_bytes(key: &str) -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = s.lines().find(|l| l.starts_with(key))?;
    let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib * 1024)
}

/// Runs `scene` (the cube benchmark) at each grid resolution for `frames` frames and measures
/// time and peak memory. Memory: the process's peak resident set is reset before each run
/// (`/proc/self/clear_refs`) and read after it, less the resident set before it.
pub fn scaling(configs: &Path, grids: &[u32], frames: u32) -> Result<Vec<ScalingRow>, Error> {
    let registry = crate::registry();
    let mut rows = vec![];
    for &grid in grids {
        let overrides = vec![
            format!("frames={frames}"),
            r#"outputs=["surface_stats"]"#.to_string(),
            "output_every=1".to_string(),
            format!("stages.Voxelize.cell=Cells({grid})"),
        ];
        let reset = std::fs::write("/proc/self/clear_refs", "5").is_ok();
        let before = proc_status_bytes("VmRSS");
        let (particles, summary) = {
            let mut sim = crate::prepare(
                &SceneSource::File(configs.join("cube.ron")),
                &overrides,
                &registry,
            )?;
            let particles = sim.store.len();
            (particles, sim.run(None, |_| {})?)
        };
        let peak = proc_status_bytes("VmHWM");
        rows.push(ScalingRow {
            grid,
            particles,
            ms_per_frame: summary.simulation_ms(),
            groups_ms: summary.groups(),
            conduction_substeps: summary
                .counts
                .iter()
                .find(|(n, _)| n == "conduction_substeps")
                .map(|(_, v)| *v),
            peak_bytes: match (reset, before, peak) {
                (true, Some(b), Some(p)) => Some(p.saturating_sub(b)),
                _ => None,
            },
        });
    }
    Ok(rows)
}

/// The scaling sweep as Markdown: time and memory against particle count.
pub fn scaling_table(rows: &[ScalingRow], frames: u32) -> String {
    let mut s = format!(
        "Cube benchmark scene at each grid resolution, {frames} frames, surface every frame, no files.\n\n| grid | ice particles | ms per frame | heat transfer | phase transition | transfer of VW | motion of particles | MC construction | conduction substeps per frame | us per frame per particle | peak MiB | bytes per particle |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n"
    );
    for r in rows {
        let g = |name: &str| {
            r.groups_ms
                .iter()
                .find(|(n, _)| n == name)
                .map_or("-".to_string(), |(_, v)| format!("{v:.2}"))
        };
        let _ = writeln!(
            s,
            "| {}^3 | {} | {:.2} | {} | {} | {} | {} | {} | {} | {:.3} | {} | {} |",
            r.grid,
            r.particles,
            r.ms_per_frame,
            g("heat transfer"),
            g("phase transition"),
            g("transfer of virtual water"),
            g("motion of particles"),
            g("MC construction"),
            r.conduction_substeps
                .map_or("-".into(), |v| format!("{v:.0}")),
            1e3 * r.ms_per_frame / r.particles.max(1) as f64,
            r.peak_bytes.map_or("-".into(), |b| format!(
                "{:.1}",
                b as f64 / (1 << 20) as f64
            )),
            r.peak_bytes.map_or("-".into(), |b| format!(
                "{:.0}",
                b as f64 / r.particles.max(1) as f64
            )),
        );
    }
    s
}
