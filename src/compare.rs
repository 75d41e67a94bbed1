//! `icemelt compare A.ron B.ron [C.ron ...]`: runs two or more scenes with the same seed and
//! reports them side by side: per-stage time, particle counts, mass and energy totals, and the
//! paper's Fig. 6 claims as numbers (where the water appears, how smoothly the ice shrinks, how
//! many water particles each method needs). Writes `compare.md`, `compare.json` and
//! `compare.png`. The sides are labelled A, B, C, ... in the order given; ratios are to A.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::framework::error::Error;
use crate::framework::report::{FrameRecord, RunSummary};
use crate::framework::run_dir::RunDir;
use crate::framework::Simulation;
use crate::stages::phase::births::{WATER_BORN, WATER_BORN_AT_FLOOR};
use crate::SceneSource;

/// The diagnostics of one frame that the comparison uses.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct Sample {
    /// Frame number (0 = initial state).
    pub frame: u32,
    /// Simulated time, s.
    pub time_s: f64,
    /// Total ice volume, m^3.
    pub ice_volume_m3: f64,
    /// Ice particles.
    pub ice_particles: f64,
    /// Water particles.
    pub water_particles: f64,
    /// Total mass (ice, virtual water, water particles), kg.
    pub total_mass_kg: f64,
    /// Heat absorbed so far, J.
    pub energy_absorbed_j: f64,
    /// Heat stored so far (sensible + latent, incl. converted), J.
    pub energy_stored_j: f64,
    /// Water particles born so far.
    pub born: f64,
    /// Of which within one voxel above a floor or table.
    pub born_at_floor: f64,
}

impl Sample {
    /// Reads a sample from a frame's diagnostics (missing values read as 0).
    pub fn from_record(frame: u32, time_s: f64, r: &FrameRecord) -> Self {
        let g = |k: &str| r.get(k).unwrap_or(0.0);
        Sample {
            frame,
            time_s,
            ice_volume_m3: g("ice_volume_m3"),
            ice_particles: g("ice_particles"),
            water_particles: g("water_particles"),
            total_mass_kg: g("total_mass_kg"),
            energy_absorbed_j: g("energy_absorbed_J"),
            energy_stored_j: g("energy_stored_J"),
            born: g(WATER_BORN),
            born_at_floor: g(WATER_BORN_AT_FLOOR),
        }
    }
}

/// The physics of one run, as numbers (deterministic for a seed: no wall times in here).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Physics {
    /// Ice particles after setup.
    pub ice_particles_initial: f64,
    /// Ice particles at the end.
    pub ice_particles_final: f64,
    /// Water particles at the end.
    pub water_particles_final: f64,
    /// Mean water particles over the frames.
    pub water_particles_mean: f64,
    /// Most water particles in any frame.
    pub water_particles_peak: f64,
    /// Water particles created over the run.
    pub water_born: f64,
    /// Of which within one voxel above a floor or table.
    pub water_born_at_floor: f64,
    /// `water_born_at_floor / water_born` (NaN when none was born): Fig. 6's "where the water
    /// appears".
    pub share_born_at_floor: f64,
    /// Ice volume at the start, m^3.
    pub ice_volume_initial_m3: f64,
    /// Ice volume at the end, m^3.
    pub ice_volume_final_m3: f64,
    /// Fraction of the ice volume melted.
    pub melted_fraction: f64,
    /// Largest one-frame loss of ice volume, as a fraction of the initial volume: Fig. 6's
    /// "how smoothly the ice shrinks".
    pub largest_frame_loss: f64,
    /// Mean loss per frame over the frames that lost ice, fraction of the initial volume.
    pub mean_frame_loss: f64,
    /// `largest_frame_loss / mean_frame_loss` (1 = perfectly even; NaN when nothing melted).
    pub loss_burstiness: f64,
    /// Frames in which the ice lost volume.
    pub frames_losing_ice: u32,
    /// Total mass at the start, kg.
    pub mass_initial_kg: f64,
    /// Total mass at the end, kg.
    pub mass_final_kg: f64,
    /// Largest |total mass - initial| / initial over the frames.
    pub mass_drift_max: f64,
    /// Heat absorbed over the run, J.
    pub energy_absorbed_j: f64,
    /// Heat stored over the run, J.
    pub energy_stored_j: f64,
    /// Largest |stored - absorbed| over the frames, relative to the heat absorbed at the end.
    pub energy_balance_max: f64,
}

impl Physics {
    /// The numbers of a run from its samples (frame 0 first).
    pub fn from_samples(s: &[Sample]) -> Self {
        let first = s.first().cloned().unwrap_or_default();
        let last = s.last().cloned().unwrap_or_default();
        let frames = &s[1.min(s.len())..];
        let v0 = first.ice_volume_m3;
        let losses: Vec<f64> = s
            .windows(2)
            .map(|w| (w[0].ice_volume_m3 - w[1].ice_volume_m3) / v0)
            .filter(|&d| d > 0.0)
            .collect();
        let largest = losses.iter().cloned().fold(0.0, f64::max);
        let mean_loss = if losses.is_empty() {
            f64::NAN
        } else {
            losses.iter().sum::<f64>() / losses.len() as f64
        };
        let m0 = first.total_mass_kg;
        let mean_water = if frames.is_empty() {
            0.0
        } else {
            frames.iter().map(|x| x.water_particles).sum::<f64>() / frames.len() as f64
        };
        let absorbed = last.energy_absorbed_j;
        Physics {
            ice_particles_initial: first.ice_particles,
            ice_particles_final: last.ice_particles,
            water_particles_final: last.water_particles,
            water_particles_mean: mean_water,
            water_particles_peak: s.iter().map(|x| x.water_particles).fold(0.0, f64::max),
            water_born: last.born,
            water_born_at_floor: last.born_at_floor,
            share_born_at_floor: last.born_at_floor / last.born,
            ice_volume_initial_m3: v0,
            ice_volume_final_m3: last.ice_volume_m3,
            melted_fraction: 1.0 - last.ice_volume_m3 / v0,
            largest_frame_loss: largest,
            mean_frame_loss: mean_loss,
            loss_burstiness: largest / mean_loss,
            frames_losing_ice: losses.len() as u32,
            mass_initial_kg: m0,
            mass_final_kg: last.total_mass_kg,
            mass_drift_max: s
                .iter()
                .map(|x| ((x.total_mass_kg - m0) / m0).abs())
                .fold(0.0, f64::max),
            energy_absorbed_j: absorbed,
            energy_stored_j: last.energy_stored_j,
            energy_balance_max: s
                .iter()
                .map(|x| (x.energy_stored_j - x.energy_absorbed_j).abs())
                .fold(0.0, f64::max)
                / absorbed.abs().max(f64::MIN_POSITIVE),
        }
    }
}

/// Wall time of one stage.
#[derive(Clone, Debug, Serialize)]
pub struct StageTime {
    /// Stage name.
    pub stage: String,
    /// Report group.
    pub group: String,
    /// Mean ms per frame.
    pub mean_ms: f64,
    /// Median ms per frame.
    pub median_ms: f64,
    /// Calls skipped (nothing to do).
    pub skipped: u64,
}

/// What a run cost (varies from run to run: not part of the deterministic physics).
#[derive(Clone, Debug, Serialize)]
pub struct Timing {
    /// Mean simulation ms per frame (all groups but output).
    pub simulation_ms_per_frame: f64,
    /// Mean ms per frame by report group.
    pub groups_ms: Vec<(String, f64)>,
    /// Per stage.
    pub stages: Vec<StageTime>,
    /// Wall time of the whole run, s.
    pub wall_s: f64,
}

impl Timing {
    /// From a run summary.
    pub fn from_summary(s: &RunSummary) -> Self {
        Timing {
            simulation_ms_per_frame: s.simulation_ms(),
            groups_ms: s.groups(),
            stages: s
                .stages
                .iter()
                .map(|st| StageTime {
                    stage: st.name.clone(),
                    group: st.group.clone(),
                    mean_ms: st.mean_ms(),
                    median_ms: st.median_ms(),
                    skipped: st.skipped_total(),
                })
                .collect(),
            wall_s: s.wall_s,
        }
    }
}

/// One side of the comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Side {
    /// Scene name.
    pub scene: String,
    /// Scene file.
    pub scene_file: String,
    /// Its run directory.
    pub run_dir: PathBuf,
    /// Frames run.
    pub frames: u32,
    /// Seed used.
    pub seed: u64,
    /// The physics as numbers.
    pub physics: Physics,
    /// What it cost.
    pub timing: Timing,
    /// Per-frame samples (frame 0 first).
    pub series: Vec<Sample>,
}

/// The whole comparison.
#[derive(Clone, Debug, Serialize)]
pub struct Comparison {
    /// The scenes in the order given (A, B, C, ...); at least two.
    pub sides: Vec<Side>,
}

impl Comparison {
    /// The label of side `i`: A, B, ..., Z, then S27, S28, ...
    pub fn label(i: usize) -> String {
        if i < 26 {
            char::from(b'A' + i as u8).to_string()
        } else {
            format!("S{}", i + 1)
        }
    }
}

/// The least number of scenes a comparison takes.
pub const LEAST_SCENES: usize = 2;

/// Settings of a comparison.
#[derive(Clone, Debug)]
pub struct CompareOptions {
    /// Overrides applied to both scenes (`key.path=value`).
    pub overrides: Vec<String>,
    /// Seed for both (default: the first scene's).
    pub seed: Option<u64>,
    /// Directory for the run directories and the report.
    pub out_dir: PathBuf,
    /// Worker threads (for the manifests).
    pub threads: usize,
}

/// Runs a prepared scene into `dir`, calling `progress(scene, frame, frames)` after each frame.
fn run_side(
    mut sim: Simulation,
    overrides: &[String],
    parent: &RunDir,
    dir: &Path,
    threads: usize,
    progress: &mut dyn FnMut(&str, u32, u32),
) -> Result<Side, Error> {
    let manifest = crate::manifest(&sim, overrides, threads);
    let dt = sim.scene.frame_time;
    let mut series = vec![Sample::from_record(0, 0.0, sim.record())];
    sim.start_in(parent.claim_nested(dir)?, manifest)?;
    let name = sim.scene.name.clone();
    let summary = sim.run(None, |p| {
        series.push(Sample::from_record(p.frame, p.frame as f64 * dt, p.record));
        progress(&name, p.frame, p.frames);
    })?;
    Ok(Side {
        scene: sim.scene.name.clone(),
        scene_file: sim.scene_file.clone(),
        run_dir: dir.to_path_buf(),
        frames: sim.scene.frames,
        seed: sim.scene.seed,
        physics: Physics::from_samples(&series),
        timing: Timing::from_summary(&summary),
        series,
    })
}

/// Runs the scenes with one seed and writes the report. All are loaded and set up before any
/// runs, so a bad later scene writes nothing. Each run goes into a subdirectory named after its
/// scene (`a_<name>`, `b_<name>`, ... when two scenes share a name).
pub fn compare(
    scenes: &[PathBuf],
    opts: &CompareOptions,
    progress: &mut dyn FnMut(&str, u32, u32),
) -> Result<Comparison, Error> {
    if scenes.len() < LEAST_SCENES {
        return Err(crate::framework::error::SceneError::Value {
            file: "<compare>".into(),
            field: "scenes".into(),
            message: format!(
                "compare takes at least {LEAST_SCENES} scenes, got {}",
                scenes.len()
            ),
        }
        .into());
    }
    let registry = crate::registry();
    let seed = match opts.seed {
        Some(s) => s,
        None => {
            crate::load(
                &SceneSource::File(scenes[0].clone()),
                &opts.overrides,
                &registry,
            )?
            .scene
            .seed
        }
    };
    let mut overrides = opts.overrides.clone();
    overrides.push(format!("seed={seed}"));
    let sims = scenes
        .iter()
        .map(|p| crate::prepare(&SceneSource::File(p.clone()), &overrides, &registry))
        .collect::<Result<Vec<_>, _>>()?;
    let names: Vec<String> = sims.iter().map(|s| s.scene.name.clone()).collect();
    let shared = |n: &String| names.iter().filter(|m| *m == n).count() > 1;
    let parent = RunDir::claim(&opts.out_dir)?;
    let mut sides = Vec::with_capacity(sims.len());
    for (i, sim) in sims.into_iter().enumerate() {
        let name = &names[i];
        let dir = if shared(name) {
            format!("{}_{name}", Comparison::label(i).to_lowercase())
        } else {
            name.clone()
        };
        sides.push(run_side(
            sim,
            &overrides,
            &parent,
            &opts.out_dir.join(dir),
            opts.threads,
            progress,
        )?);
    }
    let cmp = Comparison { sides };
    write_report(&cmp, &parent)?;
    Ok(cmp)
}

/// Writes `compare.md`, `compare.json` and `compare.png` into run directory `run` (each
/// whole or not at all, recorded in its file list).
pub fn write_report(cmp: &Comparison, run: &RunDir) -> Result<(), Error> {
    let dir = run.path();
    let io = |path: PathBuf| move |source| Error::Io { path, source };
    let md = dir.join("compare.md");
    let plot = dir.join("compare.png");
    let plotted = crate::plot::ice_and_water(cmp, &plot, run)?;
    run.write(&md, markdown(cmp, plotted).as_bytes())
        .map_err(io(md.clone()))?;
    let json = dir.join("compare.json");
    let text = serde_json::to_string_pretty(cmp).expect("serialisable");
    run.write(&json, text.as_bytes())
        .map_err(io(json.clone()))?;
    Ok(())
}

/// A fraction as a percentage with `digits` decimals; `-` where it is undefined (no water
/// born, nothing melted), never `NaN%`.
pub fn percent(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{:.digits$}%", 100.0 * x)
    } else {
        "-".into()
    }
}

/// A number with `digits` decimals; `-` where it is undefined (a ratio of nothing).
pub fn number(x: f64, digits: usize) -> String {
    if x.is_finite() {
        format!("{x:.digits$}")
    } else {
        "-".into()
    }
}

/// A number as `1.2e-5`; `-` where it is undefined.
fn scientific(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.1e}")
    } else {
        "-".into()
    }
}

fn ratio(b: f64, a: f64) -> String {
    if a != 0.0 && a.is_finite() && b.is_finite() {
        format!("{:.2}x", b / a)
    } else {
        "-".into()
    }
}

/// The side-by-side report as Markdown; `plot` says how the plot came out.
pub fn markdown(cmp: &Comparison, plot: crate::plot::Plotted) -> String {
    let sides = &cmp.sides;
    let labels: Vec<String> = (0..sides.len()).map(Comparison::label).collect();
    let ps: Vec<&Physics> = sides.iter().map(|x| &x.physics).collect();
    let mut s = String::new();
    let names: Vec<&str> = sides.iter().map(|x| x.scene.as_str()).collect();
    let _ = writeln!(s, "# {}\n", names.join(" vs "));
    let frames: Vec<String> = sides.iter().map(|x| x.frames.to_string()).collect();
    let _ = writeln!(
        s,
        "Same seed ({}), {} frames.\n",
        sides[0].seed,
        frames.join(", ")
    );
    let _ = writeln!(s, "| side | scene | file | run |\n|---|---|---|---|");
    for (l, x) in labels.iter().zip(sides) {
        let _ = writeln!(
            s,
            "| {l} | {} | `{}` | `{}` |",
            x.scene,
            x.scene_file,
            x.run_dir.display()
        );
    }
    s.push('\n');
    // A table header: the first column's title, then one column per side (and, with
    // `ratios`, one per side after A: its value over A's).
    let header = |s: &mut String, first: &str, named: bool, ratios: bool| {
        let mut h = if first.is_empty() {
            String::from("\n| |")
        } else {
            format!("\n| {first} |")
        };
        let mut rule = String::from("|---|");
        for (l, x) in labels.iter().zip(sides) {
            if named {
                let _ = write!(h, " {l}: {} |", x.scene);
            } else {
                let _ = write!(h, " {l} |");
            }
            rule.push_str("---:|");
        }
        if ratios {
            for l in &labels[1..] {
                let _ = write!(h, " {l} / A |");
                rule.push_str("---:|");
            }
        }
        let _ = writeln!(s, "{h}\n{rule}");
    };
    let row = |s: &mut String, name: &str, cells: Vec<String>| {
        let _ = writeln!(s, "| {name} | {} |", cells.join(" | "));
    };
    let each = |f: &dyn Fn(&Physics) -> String| ps.iter().map(|p| f(p)).collect::<Vec<_>>();
    let pct = |x: f64| percent(x, 1);
    let _ = writeln!(s, "## Where the water appears (Fig. 6)");
    header(&mut s, "", true, false);
    row(
        &mut s,
        "water particles born",
        each(&|p| format!("{:.0}", p.water_born)),
    );
    row(
        &mut s,
        "born within one voxel of the floor",
        each(&|p| pct(p.share_born_at_floor)),
    );
    row(
        &mut s,
        "born on the faces above it",
        each(&|p| pct(1.0 - p.share_born_at_floor)),
    );
    let _ = writeln!(s, "\n## How smoothly the ice shrinks");
    header(&mut s, "", false, false);
    row(&mut s, "ice melted", each(&|p| pct(p.melted_fraction)));
    row(
        &mut s,
        "largest one-frame loss (of initial volume)",
        each(&|p| percent(p.largest_frame_loss, 3)),
    );
    row(
        &mut s,
        "mean loss per melting frame",
        each(&|p| percent(p.mean_frame_loss, 3)),
    );
    row(
        &mut s,
        "largest / mean (1 = even)",
        each(&|p| number(p.loss_burstiness, 1)),
    );
    row(
        &mut s,
        "frames losing ice",
        each(&|p| p.frames_losing_ice.to_string()),
    );
    let _ = writeln!(s, "\n## Particles and what they cost");
    header(&mut s, "", false, true);
    let with_ratios = |s: &mut String, name: &str, xs: Vec<f64>, prec: usize| {
        let mut cells: Vec<String> = xs.iter().map(|x| format!("{x:.prec$}")).collect();
        cells.extend(xs[1..].iter().map(|&y| ratio(y, xs[0])));
        row(s, name, cells);
    };
    let of = |f: &dyn Fn(&Side) -> f64| sides.iter().map(f).collect::<Vec<_>>();
    with_ratios(
        &mut s,
        "ice particles at the start",
        of(&|x| x.physics.ice_particles_initial),
        0,
    );
    with_ratios(
        &mut s,
        "ice particles at the end",
        of(&|x| x.physics.ice_particles_final),
        0,
    );
    with_ratios(
        &mut s,
        "water particles, mean",
        of(&|x| x.physics.water_particles_mean),
        1,
    );
    with_ratios(
        &mut s,
        "water particles, peak",
        of(&|x| x.physics.water_particles_peak),
        0,
    );
    with_ratios(
        &mut s,
        "water particles at the end",
        of(&|x| x.physics.water_particles_final),
        0,
    );
    with_ratios(
        &mut s,
        "simulation ms per frame",
        of(&|x| x.timing.simulation_ms_per_frame),
        2,
    );
    let mut groups: Vec<String> = vec![];
    for g in sides.iter().flat_map(|x| &x.timing.groups_ms) {
        if !groups.contains(&g.0) {
            groups.push(g.0.clone());
        }
    }
    let gms = |t: &Timing, g: &str| {
        t.groups_ms
            .iter()
            .find(|x| x.0 == g)
            .map(|x| x.1)
            .unwrap_or(0.0)
    };
    for g in groups.iter().filter(|g| g.as_str() != "output") {
        with_ratios(
            &mut s,
            &format!("  {g}, ms per frame"),
            of(&|x| gms(&x.timing, g)),
            2,
        );
    }
    let _ = writeln!(s, "\n## Conservation");
    header(&mut s, "", false, false);
    row(
        &mut s,
        "total mass, kg (start -> end)",
        each(&|p| format!("{:.6} -> {:.6}", p.mass_initial_kg, p.mass_final_kg)),
    );
    row(
        &mut s,
        "largest relative mass drift",
        each(&|p| scientific(p.mass_drift_max)),
    );
    row(
        &mut s,
        "heat absorbed / stored, J",
        each(&|p| format!("{:.1} / {:.1}", p.energy_absorbed_j, p.energy_stored_j)),
    );
    row(
        &mut s,
        "largest |stored - absorbed| / absorbed",
        each(&|p| scientific(p.energy_balance_max)),
    );
    let _ = writeln!(s, "\n## Per stage (ms per frame, mean / median)");
    let mut h = String::from("\n| stage | group |");
    let mut rule = String::from("|---|---|");
    for l in &labels {
        let _ = write!(h, " {l} |");
        rule.push_str("---:|");
    }
    let _ = writeln!(s, "{h}\n{rule}");
    let mut stages: Vec<(String, String)> = vec![];
    for st in sides.iter().flat_map(|x| &x.timing.stages) {
        if !stages.iter().any(|(n, _)| *n == st.stage) {
            stages.push((st.stage.clone(), st.group.clone()));
        }
    }
    let cell = |t: &Timing, n: &str| {
        t.stages
            .iter()
            .find(|x| x.stage == n)
            .map(|x| format!("{:.3} / {:.3}", x.mean_ms, x.median_ms))
            .unwrap_or_else(|| "-".into())
    };
    for (n, g) in &stages {
        let cells: Vec<String> = sides.iter().map(|x| cell(&x.timing, n)).collect();
        let _ = writeln!(s, "| {n} | {g} | {} |", cells.join(" | "));
    }
    let _ = writeln!(s, "\n## Plot\n");
    match plot {
        crate::plot::Plotted::WithText => {
            let _ = writeln!(s, "![ice volume and water particles](compare.png)");
        }
        crate::plot::Plotted::NoFont => {
            let colours: Vec<String> = labels
                .iter()
                .zip(crate::plot::PALETTE_NAMES.iter().cycle())
                .map(|(l, c)| format!("{l} {c}"))
                .collect();
            let _ = writeln!(
                s,
                "![ice volume and water particles](compare.png)\n\nNo TrueType font was found \
                 (set ICEMELT_FONT to a .ttf file), so the plot has no labels: top, ice volume \
                 (fraction of initial) against time; bottom, water particles; {}.",
                colours.join(", ")
            );
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(frame: u32, volume: f64, born: f64, at_floor: f64) -> Sample {
        Sample {
            frame,
            time_s: frame as f64,
            ice_volume_m3: volume,
            water_particles: born,
            total_mass_kg: 2.0,
            energy_absorbed_j: 10.0 * frame as f64,
            energy_stored_j: 10.0 * frame as f64,
            born,
            born_at_floor: at_floor,
            ..Default::default()
        }
    }

    #[test]
    fn metrics_of_a_known_series() {
        // Volume 1.0 -> 0.9 -> 0.9 -> 0.6 -> 0.5: losses 0.1, 0.3, 0.1 in three frames.
        let s = [
            sample(0, 1.0, 0.0, 0.0),
            sample(1, 0.9, 4.0, 3.0),
            sample(2, 0.9, 4.0, 3.0),
            sample(3, 0.6, 8.0, 3.0),
            sample(4, 0.5, 10.0, 5.0),
        ];
        let p = Physics::from_samples(&s);
        assert!((p.largest_frame_loss - 0.3).abs() < 1e-12);
        assert!((p.mean_frame_loss - 0.5 / 3.0).abs() < 1e-12);
        assert!((p.loss_burstiness - 1.8).abs() < 1e-12);
        assert_eq!(p.frames_losing_ice, 3);
        assert!((p.melted_fraction - 0.5).abs() < 1e-12);
        assert_eq!(p.share_born_at_floor, 0.5);
        assert_eq!(p.water_particles_mean, 6.5);
        assert_eq!(p.water_particles_peak, 10.0);
        assert_eq!(p.mass_drift_max, 0.0);
        assert_eq!(p.energy_balance_max, 0.0);
    }

    #[test]
    fn undefined_shares_print_as_a_dash_never_as_nan_percent() {
        assert_eq!(percent(f64::NAN, 1), "-");
        assert_eq!(percent(f64::INFINITY, 3), "-");
        assert_eq!(percent(0.25, 1), "25.0%");
        assert_eq!(percent(0.001234, 3), "0.123%");
        assert_eq!(number(f64::NAN, 1), "-");
        assert_eq!(number(1.84, 1), "1.8");
        assert_eq!(scientific(f64::NAN), "-");
    }

    #[test]
    fn nothing_born_reads_as_not_a_number_not_as_zero() {
        let p = Physics::from_samples(&[sample(0, 1.0, 0.0, 0.0), sample(1, 1.0, 0.0, 0.0)]);
        assert!(p.share_born_at_floor.is_nan());
        assert!(p.loss_burstiness.is_nan());
        assert_eq!(p.frames_losing_ice, 0);
    }
}
