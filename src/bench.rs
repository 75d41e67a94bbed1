//! `icemelt bench`: runs the paper's benchmark scenes and prints our per-stage times beside the
//! paper's Table 2 (GTX 670 + i7-2600, 1000 frames each), with the ratio.

use std::fmt::Write as _;
use std::path::Path;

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
    },
    PaperRow {
        name: "Sphere",
        scene: "sphere.ron",
        particles: 7_399,
        water: 3795.6,
        triangles: 6770.7,
        ms: [6.43, 0.98, 0.38, 15.99, 21.94, 45.72],
    },
    PaperRow {
        name: "Bunny",
        scene: "bunny.ron",
        particles: 22_795,
        water: 6211.6,
        triangles: 25777.0,
        ms: [33.25, 1.40, 1.15, 54.62, 124.54, 214.96],
    },
    PaperRow {
        name: "Dragon (armadillo)",
        scene: "armadillo.ron",
        particles: 53_351,
        water: 17390.1,
        triangles: 35161.0,
        ms: [144.58, 3.87, 4.14, 263.81, 268.86, 685.26],
    },
];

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

/// Runs one benchmark scene for `frames` frames with no file outputs.
pub fn run_one(configs: &Path, row: &'static PaperRow, frames: u32) -> Result<BenchRow, Error> {
    let registry = crate::registry();
    let overrides = vec![format!("frames={frames}"), "outputs=[]".to_string()];
    let mut sim = crate::prepare(
        &SceneSource::File(configs.join(row.scene)),
        &overrides,
        &registry,
    )?;
    let particles = sim.store.len();
    let summary = sim.run(None, |_| {})?;
    Ok(BenchRow {
        paper: row,
        particles,
        summary,
    })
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
