//! The comparison plots: well-formed SVG with one line and one legend entry per run, robust to
//! empty and non-finite input.

use clarity_server::api::ControllerKind;
use clarity_sim::plot::{PlotError, plot_comparison, plot_series, run_label};
use clarity_sim::runner::{FinalMaps, FleetConfig, RunOptions, RunReport, StepRecord, Summary};
use clarity_sim::scenario::Scenario;
use std::path::PathBuf;

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clarity-plot-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Checks that every element is closed in order (a small XML well-formedness oracle: tags,
/// self-closing tags, declarations and quoted attributes), and returns the element names opened.
fn elements(svg: &str) -> Vec<String> {
    let mut stack: Vec<String> = Vec::new();
    let mut opened = Vec::new();
    let mut rest = svg;
    while let Some(start) = rest.find('<') {
        rest = &rest[start + 1..];
        // The tag ends at the first '>' outside quotes.
        let mut quote = None;
        let end = rest
            .char_indices()
            .find(|&(_, c)| match quote {
                Some(q) if c == q => {
                    quote = None;
                    false
                }
                Some(_) => false,
                None if c == '"' || c == '\'' => {
                    quote = Some(c);
                    false
                }
                None => c == '>',
            })
            .map(|(i, _)| i)
            .expect("unterminated tag");
        let tag = &rest[..end];
        rest = &rest[end + 1..];
        if tag.starts_with('?') || tag.starts_with('!') {
            continue;
        }
        let name = |t: &str| {
            t.split(|c: char| c.is_whitespace() || c == '/')
                .next()
                .unwrap()
                .to_string()
        };
        if let Some(closing) = tag.strip_prefix('/') {
            let open = stack.pop().expect("closing tag without an open one");
            assert_eq!(open, name(closing), "mismatched closing tag");
        } else {
            let n = name(tag);
            assert!(!n.is_empty(), "empty tag name");
            opened.push(n.clone());
            if !tag.ends_with('/') {
                stack.push(n);
            }
        }
    }
    assert!(stack.is_empty(), "unclosed elements: {stack:?}");
    opened
}

fn count(names: &[String], name: &str) -> usize {
    names.iter().filter(|n| *n == name).count()
}

fn ramp(rate: f64) -> Vec<(f64, f64)> {
    (0..=24)
        .map(|k| (k as f64 * 5.0, 1.0 - (-rate * k as f64).exp()))
        .collect()
}

#[test]
fn series_chart_is_well_formed_svg_with_a_line_and_legend_entry_per_run() {
    let path = scratch("series").join("clarity.svg");
    let runs = vec![
        ("direct ×4".to_string(), ramp(0.2)),
        ("ergodic ×4".to_string(), ramp(0.1)),
        ("lawnmower ×4".to_string(), ramp(0.05)),
    ];
    plot_series(
        &path,
        "thesis: mean clarity",
        "mean clarity",
        &runs,
        Some((0.0, 1.0)),
        Some((0.7, "target 0.7")),
    )
    .unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    assert!(svg.contains("<svg"));
    let names = elements(&svg);
    // Each run draws its line and its legend swatch; the reference line likewise.
    assert!(count(&names, "polyline") >= 2 * runs.len() + 2, "{names:?}");
    for (label, _) in &runs {
        assert!(svg.contains(label.as_str()), "legend lacks {label}");
    }
    assert!(svg.contains("target 0.7"));
    assert!(svg.contains("mission time (min)"));
}

#[test]
fn non_finite_points_are_skipped_and_break_the_line() {
    let path = scratch("nonfinite").join("rmse.svg");
    let mut gappy = ramp(0.1);
    gappy[5].1 = f64::NAN;
    gappy[10].1 = f64::INFINITY;
    gappy[12].0 = f64::NAN;
    let runs = vec![
        ("gappy".to_string(), gappy),
        (
            "all nan".to_string(),
            vec![(0.0, f64::NAN), (1.0, f64::NAN)],
        ),
        ("empty".to_string(), Vec::new()),
    ];
    plot_series(&path, "gaps", "rmse", &runs, None, None).unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    elements(&svg);
    assert!(
        !svg.contains("NaN") && !svg.contains("inf"),
        "non-finite coordinates leaked"
    );
    for label in ["gappy", "all nan", "empty"] {
        assert!(svg.contains(label), "legend lacks {label}");
    }
}

#[test]
fn no_runs_or_no_finite_data_is_an_error_not_a_panic() {
    let dir = scratch("errors");
    let none: Vec<(String, Vec<(f64, f64)>)> = Vec::new();
    assert!(matches!(
        plot_series(&dir.join("a.svg"), "t", "y", &none, None, None),
        Err(PlotError::NoRuns)
    ));
    let nan = vec![(
        "x".to_string(),
        vec![(f64::NAN, 1.0), (2.0, f64::NEG_INFINITY)],
    )];
    assert!(matches!(
        plot_series(
            &dir.join("b.svg"),
            "t",
            "y",
            &nan,
            None,
            Some((0.7, "target"))
        ),
        Err(PlotError::NoData { .. })
    ));
    assert!(matches!(
        plot_comparison(&dir, "thesis", &[]),
        Err(PlotError::NoRuns)
    ));
}

/// An axis's tick labels: (value, pixel position along the axis) each.
type Ticks = Vec<(f64, f64)>;

/// The numeric tick labels of a chart's axes (x, y), read from its SVG: the y axis's are
/// right-aligned (`text-anchor="end"`), the x axis's centred.
fn tick_labels(svg: &str) -> (Ticks, Ticks) {
    let (mut x_ticks, mut y_ticks) = (Vec::new(), Vec::new());
    for chunk in svg.split("<text").skip(1) {
        let Some((tag, rest)) = chunk.split_once('>') else {
            continue;
        };
        let Some((body, _)) = rest.split_once("</text>") else {
            continue;
        };
        let Ok(value) = body.trim().parse::<f64>() else {
            continue;
        };
        let attr = |name: &str| -> f64 {
            let key = format!(" {name}=\"");
            let start = tag.find(&key).expect("text without position") + key.len();
            tag[start..].split('"').next().unwrap().parse().unwrap()
        };
        if tag.contains("text-anchor=\"end\"") {
            y_ticks.push((value, attr("y")));
        } else if tag.contains("text-anchor=\"middle\"") && !tag.contains("rotate") {
            x_ticks.push((value, attr("x")));
        }
    }
    (x_ticks, y_ticks)
}

/// Asserts that an axis's ticks span a proper interval around `value`: at least two distinct tick
/// values at distinct positions, the lowest below `value` and the highest above it.
fn assert_spans(axis: &str, ticks: &[(f64, f64)], value: f64) {
    let lo = ticks.iter().map(|t| t.0).fold(f64::INFINITY, f64::min);
    let hi = ticks.iter().map(|t| t.0).fold(f64::NEG_INFINITY, f64::max);
    assert!(
        lo < value && value < hi,
        "{axis} axis ticks {ticks:?} do not span a proper interval around {value}"
    );
    let first = ticks.first().unwrap().1;
    assert!(
        ticks.iter().any(|t| t.1 != first),
        "{axis} axis ticks {ticks:?} all sit at one position"
    );
}

#[test]
fn a_constant_series_still_gets_a_non_degenerate_axis() {
    let path = scratch("constant").join("flat.svg");
    let runs = vec![("flat".to_string(), vec![(0.0, 0.5), (10.0, 0.5)])];
    plot_series(&path, "flat", "y", &runs, None, None).unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    elements(&svg);
    let (x_ticks, y_ticks) = tick_labels(&svg);
    // y is constant at 0.5: its axis is still an interval around it, not the point 0.5..0.5.
    assert_spans("y", &y_ticks, 0.5);
    assert_spans("x", &x_ticks, 5.0);

    // A single point is constant in both x and y: both axes get an interval around it.
    let path = scratch("constant").join("one.svg");
    let single = vec![("one".to_string(), vec![(3.0, 0.5)])];
    plot_series(&path, "one point", "y", &single, None, None).unwrap();
    let svg = std::fs::read_to_string(&path).unwrap();
    elements(&svg);
    let (x_ticks, y_ticks) = tick_labels(&svg);
    assert_spans("y", &y_ticks, 0.5);
    assert_spans("x", &x_ticks, 3.0);
}

fn record(t: f64, clarity: f64, rmse: f64) -> StepRecord {
    StepRecord {
        t,
        mean_clarity: clarity,
        p5_clarity: 0.8 * clarity,
        min_clarity: 0.5 * clarity,
        fraction_at_target: 0.0,
        rmse_u: rmse / 2f64.sqrt(),
        rmse_v: rmse / 2f64.sqrt(),
        rmse,
        rmse_speed: 0.8 * rmse,
        commits: 1,
        holds: 0,
        refused: 0,
        min_separation: 500.0,
        filter_ms: 1.0,
        agents_ms: 1.0,
        world_ms: 1.0,
        step_ms: 3.0,
    }
}

fn report(controller: ControllerKind, agents: usize, rate: f64) -> RunReport {
    let scenario = Scenario::thesis();
    let series: Vec<StepRecord> = (0..=120)
        .map(|k| {
            let t = k as f64 * 60.0;
            let q = 1.0 - (-rate * k as f64).exp();
            record(t, q, 3.0 * (1.0 - q) + 0.2)
        })
        .collect();
    let nan = f64::NAN;
    RunReport {
        options: RunOptions {
            agents,
            controller,
            duration: 7200.0,
            seed: 1,
            fleet: FleetConfig::default(),
        },
        summary: Summary {
            time_avg_mean_clarity: nan,
            time_avg_rmse: nan,
            mean_clarity_30min: nan,
            mean_clarity_60min: nan,
            mean_clarity_120min: nan,
            final_mean_clarity: nan,
            final_rmse: nan,
            commits: 0,
            holds: 0,
            refused: 0,
            steps_refused: 0,
            min_separation: nan,
            saturated_steps: 0,
            max_tracking_error: 0.0,
            min_planning_speed: nan,
            wall_s: 0.0,
            filter_s: 0.0,
            agents_s: 0.0,
            world_s: 0.0,
        },
        series,
        maps: FinalMaps {
            origin: scenario.domain.origin(),
            shape: [1, 1],
            cell: [1.0, 1.0],
            clarity: vec![0.0],
            variance: vec![1.0],
            mean_u: vec![0.0],
            mean_v: vec![0.0],
            truth_u: vec![0.0],
            truth_v: vec![0.0],
        },
        readings: Vec::new(),
        scenario,
    }
}

#[test]
fn comparison_writes_clarity_and_rmse_charts_labelled_by_controller_and_fleet_size() {
    let dir = scratch("comparison").join("out");
    let reports = [
        report(ControllerKind::Direct, 4, 0.08),
        report(ControllerKind::Ergodic, 4, 0.05),
        report(ControllerKind::Random, 2, 0.02),
    ];
    let refs: Vec<&RunReport> = reports.iter().collect();
    let written = plot_comparison(&dir, "thesis", &refs).unwrap();
    assert_eq!(
        written,
        vec![dir.join("thesis_clarity.svg"), dir.join("thesis_rmse.svg")]
    );
    assert_eq!(run_label(&reports[0]), "direct ×4");
    for path in &written {
        let svg = std::fs::read_to_string(path).unwrap();
        let names = elements(&svg);
        assert!(count(&names, "polyline") >= 2 * reports.len());
        for label in ["direct ×4", "ergodic ×4", "random ×2"] {
            assert!(svg.contains(label), "{} lacks {label}", path.display());
        }
    }
    let clarity = std::fs::read_to_string(&written[0]).unwrap();
    assert!(clarity.contains("target 0.7"));
}
