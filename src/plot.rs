//! The comparison plot (PNG, plotters): ice volume (fraction of the initial volume) and
//! water-particle count against time, both runs in each panel. Labels need a TrueType font:
//! `ICEMELT_FONT` names one (then only it is tried), else common system locations are; with none the plot is
//! drawn without text and the report says so.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::compare::{Comparison, Sample};
use crate::framework::error::Error;
use crate::framework::run_dir::RunDir;

/// How the plot came out.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Plotted {
    /// With axis labels, captions and a legend.
    WithText,
    /// Lines and axes only: no font was found.
    NoFont,
}

/// Fonts tried when `ICEMELT_FONT` is not set.
const FONT_CANDIDATES: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu-sans-fonts/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/usr/share/fonts/liberation-sans/LiberationSans-Regular.ttf",
    "/Library/Fonts/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers a sans-serif font with plotters once per process; whether one was found.
fn font() -> bool {
    static FOUND: OnceLock<bool> = OnceLock::new();
    *FOUND.get_or_init(|| {
        // ICEMELT_FONT, when set, is the only font tried.
        let paths: Vec<PathBuf> = match std::env::var_os("ICEMELT_FONT") {
            Some(p) => vec![PathBuf::from(p)],
            None => FONT_CANDIDATES.iter().map(PathBuf::from).collect(),
        };
        for p in paths {
            if let Ok(bytes) = std::fs::read(&p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

/// A drawing failure for the plot at `path`.
fn draw_error(path: &Path, e: &dyn std::fmt::Display) -> Error {
    Error::Output {
        path: path.to_path_buf(),
        message: format!("cannot draw the plot: {e}"),
    }
}

/// Encodes the drawn RGB buffer as PNG and writes it to `path` through the run directory
/// (whole or not at all); says whether it has text.
fn publish(
    rgb: &[u8],
    (w, h): (u32, u32),
    path: &Path,
    run: &RunDir,
    text: bool,
) -> Result<Plotted, Error> {
    let png = crate::stages::render::ray_tracer::encode_png(w, h, rgb)
        .map_err(|e| draw_error(path, &e))?;
    run.write(path, &png).map_err(|source| Error::Io {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(if text {
        Plotted::WithText
    } else {
        Plotted::NoFont
    })
}

type Series<'a> = (&'a str, &'a [Sample], RGBColor);

/// The comparison's line colours, side A first (matplotlib's "tab10"), repeating after ten.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The names of [`PALETTE`]'s colours, for a report whose plot has no legend.
pub const PALETTE_NAMES: [&str; 10] = [
    "blue", "red", "green", "orange", "purple", "brown", "pink", "grey", "olive", "cyan",
];

/// Draws the two panels into `path` (a file of run directory `run`).
pub fn ice_and_water(cmp: &Comparison, path: &Path, run: &RunDir) -> Result<Plotted, Error> {
    let text = font();
    const SIZE: (u32, u32) = (900, 700);
    let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    let fail = |e: &dyn std::fmt::Display| draw_error(path, e);
    let series: Vec<Series<'_>> = cmp
        .sides
        .iter()
        .zip(PALETTE.iter().cycle())
        .map(|(x, &c)| (x.scene.as_str(), x.series.as_slice(), c))
        .collect();
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&e))?;
        let panels = root.split_evenly((2, 1));
        let t_max = series
            .iter()
            .filter_map(|s| s.1.last().map(|x| x.time_s))
            .fold(1e-9, f64::max);
        let volume = |s: &Sample, v0: f64| s.ice_volume_m3 / v0;
        let water_max = series
            .iter()
            .flat_map(|s| s.1.iter().map(|x| x.water_particles))
            // At least 10, so that whole-number labels stay distinct with little or no water.
            .fold(10.0, f64::max);
        panel(
            &panels[0],
            text,
            "ice volume / initial",
            false,
            (0.0..t_max, 0.0..1.05),
            &series,
            &|s, all| volume(s, all[0].ice_volume_m3.max(f64::MIN_POSITIVE)),
        )
        .map_err(|e| fail(&e))?;
        panel(
            &panels[1],
            text,
            "water particles",
            true,
            (0.0..t_max, 0.0..water_max * 1.05),
            &series,
            &|s, _| s.water_particles,
        )
        .map_err(|e| fail(&e))?;
        root.present().map_err(|e| fail(&e))?;
    }
    publish(&rgb, SIZE, path, run, text)
}

/// The y value of a sample, given the whole series.
type Value<'a> = dyn Fn(&Sample, &[Sample]) -> f64 + 'a;

fn panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, plotters::coord::Shift>,
    text: bool,
    y_label: &str,
    whole: bool,
    (xr, yr): (std::ops::Range<f64>, std::ops::Range<f64>),
    series: &[Series<'_>],
    value: &Value<'_>,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    let mut b = ChartBuilder::on(area);
    b.margin(12);
    if text {
        b.x_label_area_size(40).y_label_area_size(70);
    } else {
        b.x_label_area_size(8).y_label_area_size(8);
    }
    let mut chart = b.build_cartesian_2d(xr, yr)?;
    let mut mesh = chart.configure_mesh();
    let integers = |v: &f64| format!("{v:.0}");
    if text {
        mesh.x_desc("time, s").y_desc(y_label);
        if whole {
            mesh.y_label_formatter(&integers);
        }
    } else {
        mesh.x_labels(0).y_labels(0);
    }
    mesh.draw()?;
    for &(name, samples, color) in series {
        let line = chart.draw_series(LineSeries::new(
            samples.iter().map(|s| (s.time_s, value(s, samples))),
            color.stroke_width(2),
        ))?;
        if text {
            line.label(name).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    Ok(())
}

/// The study plot: error against ms per frame, log-log, every point a dot with its knob
/// values, the Pareto front joined by a line.
pub fn error_vs_time(
    r: &crate::study::StudyResult,
    path: &Path,
    run: &RunDir,
) -> Result<Plotted, Error> {
    let text = font();
    const SIZE: (u32, u32) = (900, 650);
    let mut rgb = vec![0u8; (SIZE.0 * SIZE.1 * 3) as usize];
    let fail = |e: &dyn std::fmt::Display| draw_error(path, e);
    let pts: Vec<(f64, f64, String, bool)> = r
        .results
        .iter()
        .map(|p| {
            let label = r.study.shown(&p.point);
            (
                r.study.cost.of(p).max(1e-6),
                p.error.max(1e-16),
                label.join(", "),
                p.pareto,
            )
        })
        .collect();
    let range = |v: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = v.fold((f64::MAX, f64::MIN), |(a, b), x| (a.min(x), b.max(x)));
        (lo / 2.0)..(hi * 2.0)
    };
    let xr = range(&mut pts.iter().map(|p| p.0));
    let yr = range(&mut pts.iter().map(|p| p.1));
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(|e| fail(&e))?;
        let mut b = ChartBuilder::on(&root);
        b.margin(16);
        if text {
            b.caption(
                format!("{}: error against time", r.study.name),
                ("sans-serif", 22),
            )
            .x_label_area_size(45)
            .y_label_area_size(80);
        }
        let mut chart = b
            .build_cartesian_2d(xr.log_scale(), yr.log_scale())
            .map_err(|e| fail(&e))?;
        let mut mesh = chart.configure_mesh();
        if text {
            mesh.x_desc(format!("simulation {}", r.study.cost.label()))
                .y_desc(format!("error ({:?})", r.study.metric))
                .x_label_formatter(&tick)
                .y_label_formatter(&tick);
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(|e| fail(&e))?;
        let mut front: Vec<(f64, f64)> = pts.iter().filter(|p| p.3).map(|p| (p.0, p.1)).collect();
        front.sort_by(|a, b| a.0.total_cmp(&b.0));
        let red = RGBColor(214, 39, 40);
        chart
            .draw_series(LineSeries::new(front, red.stroke_width(2)))
            .map_err(|e| fail(&e))?;
        for (x, y, label, pareto) in &pts {
            let color = if *pareto { red } else { RGBColor(31, 119, 180) };
            chart
                .draw_series(std::iter::once(Circle::new((*x, *y), 5, color.filled())))
                .map_err(|e| fail(&e))?;
            if text {
                chart
                    .draw_series(std::iter::once(Text::new(
                        label.clone(),
                        (*x, *y),
                        ("sans-serif", 14),
                    )))
                    .map_err(|e| fail(&e))?;
            }
        }
        root.present().map_err(|e| fail(&e))?;
    }
    publish(&rgb, SIZE, path, run, text)
}

/// A log axis's tick label: three significant digits at most, without trailing zeros
/// (`0.30000000000000004` reads 0.3), in e-notation below 0.001.
fn tick(v: &f64) -> String {
    if *v != 0.0 && v.abs() < 1e-3 {
        return format!("{v:.1e}");
    }
    let digits = (2 - v.abs().log10().floor() as i32).max(0) as usize;
    let s = format!("{v:.digits$}");
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn tick_labels_are_short() {
        let t = |v: f64| super::tick(&v);
        assert_eq!(t(0.30000000000000004), "0.3");
        assert_eq!(t(10.0), "10");
        assert_eq!(t(9.0), "9");
        assert_eq!(t(0.0059), "0.0059");
        assert_eq!(t(123.456), "123");
        assert_eq!(t(2e-4), "2.0e-4");
    }
}
