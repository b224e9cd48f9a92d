//! Comparison plots of runs: SVG line charts drawn with `plotters`, without Python or system fonts
//! (SVG text is laid out by the viewer; plotters only estimates its extent for the legend box).
//!
//! [`plot_series`] draws any set of named time series; [`plot_comparison`] draws the two figures
//! that compare controllers on one scenario: mean clarity against the target, and the RMSE of the
//! wind-vector estimate; [`plot_pareto_front`] draws the clarity-energy front of a dwell answer
//! (thesis Fig. 5.1).

use crate::runner::RunReport;
use clarity_server::preflight::requests::DwellView;
use plotters::drawing::DrawingAreaErrorKind;
use plotters::prelude::*;
use std::ops::Range;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// Why a plot could not be drawn.
#[derive(Debug, Error)]
pub enum PlotError {
    #[error("no runs to plot")]
    NoRuns,
    #[error("{path}: no finite point in any run")]
    NoData { path: PathBuf },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("drawing {path}: {error}")]
    Draw { path: PathBuf, error: DrawError },
}

/// What plotters reports when the SVG backend fails to draw.
pub type DrawError = DrawingAreaErrorKind<std::io::Error>;

/// Line colours of runs, in order (Tableau 10); a run past the tenth reuses them.
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// The colour of the reference line.
const REFERENCE: RGBColor = RGBColor(60, 60, 60);

/// Pixel size of every chart.
const SIZE: (u32, u32) = (960, 540);

/// Draws an SVG line chart at `path`: x is mission time in minutes, one coloured line per run
/// (name, points (minutes, value)) with a legend, and optionally a horizontal reference line
/// `hline = (value, label)`. The y range is `y_range`, or the data's (and the reference's) with a 5%
/// margin. Non-finite points are skipped, breaking the run's line there; a run with none left keeps
/// its legend entry.
pub fn plot_series(
    path: &Path,
    title: &str,
    y_label: &str,
    runs: &[(String, Vec<(f64, f64)>)],
    y_range: Option<(f64, f64)>,
    hline: Option<(f64, &str)>,
) -> Result<(), PlotError> {
    let axes = Axes {
        title,
        x_label: "mission time (min)",
        y_label,
    };
    plot_lines(path, &axes, runs, y_range, hline)
}

/// A chart's title and axis labels.
struct Axes<'a> {
    title: &'a str,
    x_label: &'a str,
    y_label: &'a str,
}

/// [`plot_series`] with any x axis.
fn plot_lines(
    path: &Path,
    axes: &Axes<'_>,
    runs: &[(String, Vec<(f64, f64)>)],
    y_range: Option<(f64, f64)>,
    hline: Option<(f64, &str)>,
) -> Result<(), PlotError> {
    if runs.is_empty() {
        return Err(PlotError::NoRuns);
    }
    let finite = |p: &&(f64, f64)| p.0.is_finite() && p.1.is_finite();
    let (mut x, mut y) = (Bounds::default(), Bounds::default());
    for (_, points) in runs {
        for p in points.iter().filter(finite) {
            x.add(p.0);
            y.add(p.1);
        }
    }
    if x.is_empty() {
        return Err(PlotError::NoData {
            path: path.to_path_buf(),
        });
    }
    if let Some((value, _)) = hline.filter(|h| h.0.is_finite()) {
        y.add(value);
    }
    let y_axis = match y_range {
        Some((lo, hi)) if lo.is_finite() && hi.is_finite() && lo < hi => lo..hi,
        _ => y.padded(0.05),
    };
    let x_axis = x.padded(0.0);
    draw(path, axes, runs, x_axis, y_axis, hline).map_err(|error| PlotError::Draw {
        path: path.to_path_buf(),
        error,
    })
}

fn draw(
    path: &Path,
    axes: &Axes<'_>,
    runs: &[(String, Vec<(f64, f64)>)],
    x_axis: Range<f64>,
    y_axis: Range<f64>,
    hline: Option<(f64, &str)>,
) -> Result<(), DrawError> {
    let root = SVGBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let (x0, x1) = (x_axis.start, x_axis.end);
    let mut chart = ChartBuilder::on(&root)
        .caption(axes.title, ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(64)
        .build_cartesian_2d(x_axis, y_axis)?;
    chart
        .configure_mesh()
        .x_desc(axes.x_label)
        .x_label_formatter(&|m| format!("{m:.0}"))
        .y_desc(axes.y_label)
        .light_line_style(RGBColor(235, 235, 235))
        .draw()?;

    for (i, (name, points)) in runs.iter().enumerate() {
        let style = PALETTE[i % PALETTE.len()].stroke_width(2);
        let mut segments = segments(points);
        // An empty first segment keeps the run's legend entry when it has no finite point.
        if segments.is_empty() {
            segments.push(Vec::new());
        }
        for (s, segment) in segments.into_iter().enumerate() {
            let drawn = chart.draw_series(LineSeries::new(segment, style))?;
            if s == 0 {
                drawn
                    .label(name.as_str())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
            }
        }
    }
    if let Some((value, label)) = hline.filter(|h| h.0.is_finite()) {
        let style = REFERENCE.stroke_width(1);
        chart
            .draw_series(LineSeries::new([(x0, value), (x1, value)], style))?
            .label(label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 24, y)], style));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 15))
        .draw()?;
    root.present()
}

/// The runs of consecutive finite points.
fn segments(points: &[(f64, f64)]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut current = Vec::new();
    for &p in points {
        if p.0.is_finite() && p.1.is_finite() {
            current.push(p);
        } else if !current.is_empty() {
            out.push(std::mem::take(&mut current));
        }
    }
    if !current.is_empty() {
        out.push(current);
    }
    out
}

/// The smallest interval holding some values.
#[derive(Debug, Clone, Copy)]
struct Bounds {
    lo: f64,
    hi: f64,
}

impl Default for Bounds {
    fn default() -> Self {
        Self {
            lo: f64::INFINITY,
            hi: f64::NEG_INFINITY,
        }
    }
}

impl Bounds {
    fn add(&mut self, v: f64) {
        self.lo = self.lo.min(v);
        self.hi = self.hi.max(v);
    }
    fn is_empty(&self) -> bool {
        self.lo > self.hi
    }
    /// The interval widened by `fraction` of its length on each side; a single value becomes a unit
    /// interval around it so the axis is never degenerate.
    fn padded(&self, fraction: f64) -> Range<f64> {
        let span = self.hi - self.lo;
        if span > 0.0 {
            (self.lo - fraction * span)..(self.hi + fraction * span)
        } else {
            let half = 0.5 * self.lo.abs().max(1.0);
            (self.lo - half)..(self.hi + half)
        }
    }
}

/// The legend label of a run: "<controller> ×<agents>".
pub fn run_label(report: &RunReport) -> String {
    format!(
        "{} ×{}",
        report.options.controller.name(),
        report.options.agents
    )
}

/// Writes `<scenario>_clarity.svg` (mean clarity against mission time, clarity axis 0..1, the
/// scenario's target as reference) and `<scenario>_rmse.svg` (RMSE of the wind-vector estimate,
/// m/s) into `dir`, creating it, and returns their paths.
pub fn plot_comparison(
    dir: &Path,
    scenario: &str,
    reports: &[&RunReport],
) -> Result<Vec<PathBuf>, PlotError> {
    if reports.is_empty() {
        return Err(PlotError::NoRuns);
    }
    std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let series = |f: fn(&crate::runner::StepRecord) -> f64| -> Vec<(String, Vec<(f64, f64)>)> {
        reports
            .iter()
            .map(|r| {
                let points = r.series.iter().map(|s| (s.t / 60.0, f(s))).collect();
                (run_label(r), points)
            })
            .collect()
    };
    let target = reports[0].scenario.target;
    let target_label = format!("target {target}");
    let clarity = dir.join(format!("{scenario}_clarity.svg"));
    plot_series(
        &clarity,
        &format!("{scenario}: mean clarity"),
        "mean clarity",
        &series(|s| s.mean_clarity),
        Some((0.0, 1.0)),
        Some((target, &target_label)),
    )?;
    let rmse = dir.join(format!("{scenario}_rmse.svg"));
    let rmse_series = series(|s| s.rmse);
    // From zero, so runs compare by proportion; an all-NaN set falls back to the data range.
    let rmse_max = rmse_series
        .iter()
        .flat_map(|(_, p)| p.iter().map(|p| p.1))
        .filter(|v| v.is_finite())
        .fold(0.0, f64::max);
    plot_series(
        &rmse,
        &format!("{scenario}: RMSE of the wind estimate"),
        "vector RMSE (m/s)",
        &rmse_series,
        (rmse_max > 0.0).then_some((0.0, 1.05 * rmse_max)),
        None,
    )?;
    Ok(vec![clarity, rmse])
}

/// Writes the clarity-energy Pareto front of a dwell answer as an SVG at `path` (thesis Fig. 5.1):
/// clarity q(T) against the sortie's energy E(T) = p₀ + p₁T (kJ); the tangent from (0, q₀) whose
/// slope is the best clarity gained per joule, touching the front at the optimal dwell T*; and
/// the hold limit q∞ as the reference line.
pub fn plot_pareto_front(
    path: &Path,
    view: &DwellView,
    start_clarity: f64,
) -> Result<(), PlotError> {
    let kj = 1e-3;
    let front: Vec<(f64, f64)> = view
        .front
        .iter()
        .map(|p| (p.energy_j * kj, p.clarity))
        .collect();
    // Past T* a little, so the tangent visibly touches the front there.
    let e_end = 1.25 * view.energy_at_optimum_j;
    let tangent = vec![
        (0.0, start_clarity),
        (e_end * kj, start_clarity + view.gain_per_joule * e_end),
    ];
    let runs = vec![
        ("Pareto front q(T) vs E(T)".to_string(), front),
        (
            format!(
                "best clarity per energy: T* = {:.1} s, q = {:.3}, E = {:.1} kJ",
                view.optimal_dwell_s,
                view.clarity_at_optimum,
                view.energy_at_optimum_j * kj
            ),
            tangent,
        ),
    ];
    let limit = format!("hold limit q∞ = {:.3}", view.hold_limit);
    let axes = Axes {
        title: "dwell: clarity against energy",
        x_label: "energy E = p₀ + p₁T (kJ)",
        y_label: "clarity",
    };
    plot_lines(
        path,
        &axes,
        &runs,
        Some((0.0, 1.0)),
        Some((view.hold_limit, &limit)),
    )
}
