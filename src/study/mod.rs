//! `icemelt study STUDY.ron`: what accuracy costs in time. A study sweeps knobs (any scene
//! value, as `--set` paths, or whole scene files) over one scene, runs every point of the
//! cross product, measures its error with a [`Metric`] and its wall time per stage, and
//! writes `study.csv`, `study.json`, `study.md` and `study.png` (error against ms per frame,
//! the Pareto front marked). `--jobs N` runs N points at once; `--shard i/n` runs the points
//! whose index is `i` modulo `n`, so a scheduler can spread a study over machines, and
//! `--merge` joins the shards' `study.json` files into one result.

pub mod metric;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::framework::error::{Error, SceneError};
use crate::framework::report::FrameRecord;
use crate::SceneSource;
pub use metric::Metric;

/// A study file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Study {
    /// Name, used for the default output directory `out/study/<name>`.
    pub name: String,
    /// Scene file, relative to the study file.
    pub scene: String,
    /// The error measure.
    pub metric: Metric,
    /// Frames per point (default: the scene's).
    #[serde(default)]
    pub frames: Option<u32>,
    /// Overrides applied to every point (`key.path=value`, as `--set`).
    #[serde(default)]
    pub set: Vec<String>,
    /// Knobs swept as a cross product; order values from coarse to fine (the finest point,
    /// which [`Metric::Finest`] compares against, takes the last value of every knob).
    pub knobs: Vec<Knob>,
    /// What a point's time is measured in (default: ms per frame).
    #[serde(default)]
    pub cost: Cost,
}

/// The time measure of a study's points (its table column, plot axis and Pareto front).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum Cost {
    /// Simulation ms per frame: for points whose frames are alike.
    #[default]
    PerFrame,
    /// Simulation ms of the whole run: for points that cover the same motion time in
    /// different frames (a frame-time knob).
    Run,
}

impl Cost {
    /// The point's time in this measure, ms.
    pub fn of(&self, p: &PointResult) -> f64 {
        match self {
            Cost::PerFrame => p.ms_per_frame,
            Cost::Run => p.ms_per_frame * p.frames as f64,
        }
    }

    /// Its name in tables and on the plot's axis.
    pub fn label(&self) -> &'static str {
        match self {
            Cost::PerFrame => "ms per frame",
            Cost::Run => "ms per run",
        }
    }
}

/// One swept knob.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Knob {
    /// Column name in the results.
    pub name: String,
    /// Scene path as for `--set` (e.g. `stages.Voxelize.cell`); `scene` to swap the scene
    /// file itself (values are paths relative to the study file); or `set` for values that
    /// each set several paths at once (`"substeps=4; stages.Voxelize.cell=Size(0.001)"`), to
    /// refine coupled knobs together; an item `scene=PATH` there swaps the scene file, so one
    /// value can pick a strategy and its own resolution knob.
    pub key: String,
    /// Values in RON, e.g. `"Cells(16)"`, `"0.5"`.
    pub values: Vec<String>,
    /// Short names of the values for tables and the plot (default: the values themselves);
    /// as many as `values` when given.
    #[serde(default)]
    pub labels: Vec<String>,
}

impl Study {
    /// How a point's knob values are shown in tables and on the plot: each value's label
    /// where its knob has labels.
    pub fn shown<'a>(&'a self, p: &'a Point) -> Vec<&'a str> {
        p.values
            .iter()
            .map(|(name, v)| {
                self.knobs
                    .iter()
                    .find(|k| &k.name == name)
                    .and_then(|k| {
                        let i = k.values.iter().position(|x| x == v)?;
                        k.labels.get(i)
                    })
                    .map_or(v.as_str(), String::as_str)
            })
            .collect()
    }
}

/// One point of a sweep: the knob values, by knob.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Point {
    /// Index in the full sweep (row-major over the knobs, the last knob fastest).
    pub index: usize,
    /// Knob name -> value.
    pub values: Vec<(String, String)>,
}

/// What one point gave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointResult {
    /// The point.
    pub point: Point,
    /// Its error (see the study's metric).
    pub error: f64,
    /// Simulation wall time per frame, ms (mean over the frames).
    pub ms_per_frame: f64,
    /// Mean ms per frame by stage.
    pub stage_ms: BTreeMap<String, f64>,
    /// Particles after setup.
    pub particles: usize,
    /// Frames run.
    pub frames: u32,
    /// Whether no other point is both faster and more accurate.
    pub pareto: bool,
}

/// A study's results (or one shard's).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyResult {
    /// The study.
    pub study: Study,
    /// Points in the whole sweep.
    pub points_total: usize,
    /// `i/n` when this is one shard.
    pub shard: Option<String>,
    /// Results, by point index.
    pub results: Vec<PointResult>,
}

fn bad(path: &Path, message: impl Into<String>) -> Error {
    Error::Output {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Reads and checks a study file.
pub fn load(path: &Path) -> Result<Study, Error> {
    let text = std::fs::read_to_string(path).map_err(|e| bad(path, format!("cannot read: {e}")))?;
    let study: Study = ron::Options::default().from_str(&text).map_err(|e| {
        Error::Scene(SceneError::Parse {
            file: path.display().to_string(),
            line: e.span.start.line,
            col: e.span.start.col,
            message: e.code.to_string(),
        })
    })?;
    if let Some(k) = study
        .knobs
        .iter()
        .find(|k| !k.labels.is_empty() && k.labels.len() != k.values.len())
    {
        return Err(bad(
            path,
            format!(
                "knob '{}': {} labels for {} values; give one label per value or none",
                k.name,
                k.labels.len(),
                k.values.len()
            ),
        ));
    }
    if study.knobs.is_empty() || study.knobs.iter().any(|k| k.values.is_empty()) {
        return Err(bad(
            path,
            "knobs: give at least one knob, each with at least one value",
        ));
    }
    Ok(study)
}

/// Every point of the sweep, in index order.
pub fn points(study: &Study) -> Vec<Point> {
    let mut out = vec![Point {
        index: 0,
        values: vec![],
    }];
    for k in &study.knobs {
        out = out
            .into_iter()
            .flat_map(|p| {
                k.values.iter().map(move |v| {
                    let mut values = p.values.clone();
                    values.push((k.name.clone(), v.clone()));
                    Point { index: 0, values }
                })
            })
            .collect();
    }
    for (i, p) in out.iter_mut().enumerate() {
        p.index = i;
    }
    out
}

/// Parses `i/n` (0 <= i < n).
pub fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (i, n) = s
        .split_once('/')
        .ok_or_else(|| format!("--shard {s}: expected i/n, e.g. 0/4"))?;
    let (i, n): (usize, usize) = (
        i.trim()
            .parse()
            .map_err(|_| format!("--shard {s}: i is not a number"))?,
        n.trim()
            .parse()
            .map_err(|_| format!("--shard {s}: n is not a number"))?,
    );
    if n == 0 || i >= n {
        return Err(format!("--shard {s}: needs 0 <= i < n"));
    }
    Ok((i, n))
}

/// The points of shard `i` of `n`: every index that is `i` modulo `n`.
pub fn shard(points: Vec<Point>, (i, n): (usize, usize)) -> Vec<Point> {
    points.into_iter().filter(|p| p.index % n == i).collect()
}

/// A point's scene file and overrides.
fn setup(study: &Study, dir: &Path, p: &Point) -> (PathBuf, Vec<String>) {
    let mut scene = dir.join(&study.scene);
    let mut overrides = study.set.clone();
    for (k, (_, v)) in study.knobs.iter().zip(&p.values) {
        if k.key == "scene" {
            scene = dir.join(v);
        } else if k.key == "set" {
            for item in v.split(';').map(str::trim).filter(|x| !x.is_empty()) {
                // `scene=PATH` swaps the scene within a set: a point that changes the
                // strategy and the knob that refines it together (`method.ron`).
                match item.strip_prefix("scene=") {
                    Some(path) => scene = dir.join(path.trim()),
                    None => overrides.push(item.to_string()),
                }
            }
        } else {
            overrides.push(format!("{}={v}", k.key));
        }
    }
    if let Some(f) = study.frames {
        overrides.push(format!("frames={f}"));
    }
    overrides.push("outputs=[]".into());
    (scene, overrides)
}

/// A finished run of one point, before the metric.
struct Run {
    scene: crate::framework::scene::Scene,
    series: Vec<FrameRecord>,
    summary: crate::framework::report::RunSummary,
    particles: usize,
}

fn run_point(study: &Study, dir: &Path, p: &Point) -> Result<Run, Error> {
    let (scene, mut overrides) = setup(study, dir, p);
    let registry = crate::registry();
    // A surface is built only for an output that asks for it: its statistics (the mesh's
    // volume in the report, no file).
    if study.metric.needs_surface() {
        overrides.push(r#"outputs=["surface_stats"]"#.into());
    }
    let mut sim = crate::prepare(&SceneSource::File(scene), &overrides, &registry)?;
    let particles = sim.store.len();
    let mut series = vec![sim.record().clone()];
    let result = sim.run(None, |f| series.push(f.record.clone()));
    let summary = result?;
    Ok(Run {
        scene: sim.scene,
        series,
        summary,
        particles,
    })
}

/// Runs `points` of `study` (its file in `dir`), `jobs` at a time, each on
/// `threads_per_job` threads; `progress(done, total)` after each.
pub fn run(
    study: &Study,
    dir: &Path,
    points: &[Point],
    jobs: usize,
    threads_per_job: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<PointResult>, Error> {
    // The finest point is run first when the metric needs it (and kept even if this shard
    // does not own it).
    let all = self::points(study);
    let finest = match study.metric.needs_finest() {
        true => Some(run_point(study, dir, all.last().expect("non-empty"))?.series),
        false => None,
    };
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let out: Mutex<Vec<Result<PointResult, Error>>> = Mutex::new(vec![]);
    std::thread::scope(|s| {
        for _ in 0..jobs.max(1).min(points.len().max(1)) {
            s.spawn(|| {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads_per_job.max(1))
                    .build()
                    .expect("worker threads");
                loop {
                    let k = next.fetch_add(1, Ordering::SeqCst);
                    let Some(p) = points.get(k) else { break };
                    let r = pool.install(|| run_point(study, dir, p)).and_then(|run| {
                        let error = study
                            .metric
                            .error(&run.scene, &run.series, finest.as_deref())
                            .map_err(|m| bad(&dir.join(&study.scene), format!("metric: {m}")))?;
                        Ok(PointResult {
                            point: p.clone(),
                            error,
                            ms_per_frame: run.summary.simulation_ms(),
                            stage_ms: run
                                .summary
                                .stages
                                .iter()
                                .filter(|s| s.rate != "setup")
                                .map(|s| (s.name.clone(), s.mean_ms()))
                                .collect(),
                            particles: run.particles,
                            frames: run.summary.frames,
                            pareto: false,
                        })
                    });
                    out.lock().expect("results").push(r);
                    progress(done.fetch_add(1, Ordering::SeqCst) + 1, points.len());
                }
            });
        }
    });
    let mut results = vec![];
    for r in out.into_inner().expect("results") {
        results.push(r?);
    }
    results.sort_by_key(|r| r.point.index);
    mark_pareto(&mut results, study.cost);
    Ok(results)
}

/// A whole study file run as `icemelt study` runs it: loads `file`, runs its points (or one
/// `shard` `(i, n)` of them) `jobs` at a time on `threads` threads in all, and returns the
/// result (not yet written: see [`write`]).
pub fn run_file(
    file: &Path,
    shard: Option<(usize, usize)>,
    jobs: usize,
    threads: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<StudyResult, Error> {
    let spec = load(file)?;
    let dir = file.parent().map(PathBuf::from).unwrap_or_default();
    let all = points(&spec);
    let total = all.len();
    let points = match shard {
        Some(s) => self::shard(all, s),
        None => all,
    };
    let per_job = (threads / jobs.max(1)).max(1);
    let results = run(&spec, &dir, &points, jobs, per_job, progress)?;
    Ok(StudyResult {
        study: spec,
        points_total: total,
        shard: shard.map(|(i, n)| format!("{i}/{n}")),
        results,
    })
}

/// Where `icemelt study` writes a study by default: `out/study/<name>` (a shard in
/// `shard_<i>_of_<n>` below it).
pub fn default_out_dir(name: &str, shard: Option<(usize, usize)>) -> PathBuf {
    let base = PathBuf::from("out/study").join(name);
    match shard {
        Some((i, n)) => base.join(format!("shard_{i}_of_{n}")),
        None => base,
    }
}

/// Marks the points no other point beats in both error and time.
pub fn mark_pareto(results: &mut [PointResult], cost: Cost) {
    let pts: Vec<(f64, f64)> = results.iter().map(|r| (cost.of(r), r.error)).collect();
    for (i, r) in results.iter_mut().enumerate() {
        let (t, e) = pts[i];
        r.pareto = !pts
            .iter()
            .enumerate()
            .any(|(j, &(tj, ej))| j != i && tj <= t && ej <= e && (tj < t || ej < e));
    }
}

/// Joins shards of one study. Refuses shards of different studies, duplicated points or a
/// missing point, naming the file.
pub fn merge(files: &[PathBuf]) -> Result<StudyResult, Error> {
    let mut merged: Option<StudyResult> = None;
    for f in files {
        let text = std::fs::read_to_string(f).map_err(|e| bad(f, format!("cannot read: {e}")))?;
        let r: StudyResult =
            serde_json::from_str(&text).map_err(|e| bad(f, format!("not a study result: {e}")))?;
        match &mut merged {
            None => merged = Some(r),
            Some(m) => {
                if m.study != r.study || m.points_total != r.points_total {
                    return Err(bad(
                        f,
                        "a shard of another study (or another version of it)",
                    ));
                }
                for p in r.results {
                    if m.results.iter().any(|q| q.point.index == p.point.index) {
                        return Err(bad(f, format!("point {} is in two shards", p.point.index)));
                    }
                    m.results.push(p);
                }
            }
        }
    }
    let mut m = merged.ok_or_else(|| bad(Path::new("--merge"), "no shard files given"))?;
    m.results.sort_by_key(|r| r.point.index);
    let missing: Vec<usize> = (0..m.points_total)
        .filter(|i| !m.results.iter().any(|r| r.point.index == *i))
        .collect();
    if !missing.is_empty() {
        return Err(bad(
            files.last().expect("one"),
            format!("points {missing:?} are in no shard; run the missing shards first"),
        ));
    }
    m.shard = None;
    mark_pareto(&mut m.results, m.study.cost);
    Ok(m)
}

/// `study.csv`: one row per point: knob values, error, ms per frame, particles, Pareto mark.
pub fn csv(r: &StudyResult) -> String {
    let mut s: Vec<String> = r.study.knobs.iter().map(|k| k.name.clone()).collect();
    s.extend(["error", "ms_per_frame", "particles", "frames", "pareto"].map(String::from));
    let mut out = s.join(",") + "\n";
    for p in &r.results {
        let mut row: Vec<String> = r
            .study
            .shown(&p.point)
            .iter()
            .map(|v| format!("\"{v}\""))
            .collect();
        row.push(format!("{:e}", p.error));
        row.push(format!("{:.4}", p.ms_per_frame));
        row.push(p.particles.to_string());
        row.push(p.frames.to_string());
        row.push(p.pareto.to_string());
        out += &(row.join(",") + "\n");
    }
    out
}

/// `study.md`: the table, Pareto points marked.
pub fn markdown(r: &StudyResult) -> String {
    let knobs: Vec<&str> = r.study.knobs.iter().map(|k| k.name.as_str()).collect();
    let mut s = format!(
        "# Study `{}`: {:?} on `{}`\n\n| {} | particles | error | {} | Pareto |\n|{}---:|---:|---:|:---:|\n",
        r.study.name,
        r.study.metric,
        r.study.scene,
        knobs.join(" | "),
        r.study.cost.label(),
        "---|".repeat(knobs.len())
    );
    for p in &r.results {
        let vals = r.study.shown(&p.point);
        s += &format!(
            "| {} | {} | {:.3e} | {:.2} | {} |\n",
            vals.join(" | "),
            p.particles,
            p.error,
            r.study.cost.of(p),
            if p.pareto { "*" } else { "" }
        );
    }
    s
}

/// Writes `study.json`, `study.csv`, `study.md` (and `study.png` for a whole study) into
/// `dir`, each atomically.
pub fn write(r: &StudyResult, dir: &Path) -> Result<(), Error> {
    let run = crate::framework::run_dir::RunDir::keep(dir)?;
    let io = |p: PathBuf| move |source| Error::Io { path: p, source };
    let json = serde_json::to_string_pretty(r).expect("serialisable");
    for (name, text) in [
        ("study.json", json),
        ("study.csv", csv(r)),
        ("study.md", markdown(r)),
    ] {
        let p = dir.join(name);
        run.write(&p, text.as_bytes()).map_err(io(p.clone()))?;
    }
    if r.shard.is_none() {
        crate::plot::error_vs_time(r, &dir.join("study.png"), &run)?;
    }
    Ok(())
}
