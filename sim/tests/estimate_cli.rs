//! `clarity-sim estimate`: the real binary runs the server's filter over a readings CSV for a
//! mission spec and writes the posterior that the same filter gives in process, bit for bit, for
//! every assimilation method, in the API's grid order; and it refuses bad input with one line that
//! names the file, the line and the column, never a backtrace.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use clarity_server::api::MissionSpec;
use clarity_server::model::estimator::{
    Assimilation, DEFAULT_MEMORY_BUDGET, Estimator, EstimatorConfig, Measurement,
};
use clarity_sim::estimate::Posterior;
use serde_json::{Value, json};

/// σ of the test model: the prior variance is σ² = 4.
const SIGMA: f64 = 2.0;

/// 2 km × 1 km at 250 m: 8 × 4 cells, nodes at (125 + 250 i, 125 + 250 j).
fn spec(components: usize) -> Value {
    json!({
        "name": "estimate-cli",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": 2000.0, "height_m": 1000.0},
        "grid": {"dx_m": 250.0, "dy_m": 250.0},
        "model": {
            "temporal": {"kind": "matern32", "sigma": SIGMA, "lengthscale_s": 1800.0},
            "spatial": {"kind": "matern32", "lengthscale_m": 600.0},
            "noise_std": 0.5,
            "components": components
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7, "regions": []},
        "safety": {"no_fly": [], "separation_m": 50.0, "base": [1000.0, 100.0]},
        "clock": {"mode": "lockstep", "deadline_s": 30.0}
    })
}

/// (t, x, y, values): on the grid and off it, on the domain's corner and edge, batches of 2, 3 and
/// 1 readings. The last one sits exactly on node (3, 2) = (875, 625).
fn readings() -> Vec<(f64, [f64; 2], Vec<f64>)> {
    vec![
        (0.0, [125.0, 125.0], vec![1.5, -0.5]),
        (0.0, [1010.0, 333.3], vec![0.8, 0.2]),
        (30.0, [0.0, 0.0], vec![1.1, -0.1]),
        (30.0, [1999.9, 999.0], vec![-0.4, 0.9]),
        (30.0, [1625.0, 375.0], vec![-1.0, 0.5]),
        (90.5, [875.0, 625.0], vec![4.0, -3.0]),
    ]
}

/// The node the last reading is on, and its values.
const ON_NODE: (usize, usize) = (3, 2);

fn csv(rows: &[(f64, [f64; 2], Vec<f64>)], components: usize) -> String {
    let mut text = if components == 1 {
        "t,x,y,value\n".to_string()
    } else {
        let values: Vec<String> = (0..components).map(|c| format!("value{c}")).collect();
        format!("t,x,y,{}\n", values.join(","))
    };
    for (t, p, v) in rows {
        let v: Vec<String> = v[..components].iter().map(f64::to_string).collect();
        text.push_str(&format!("{t},{},{},{}\n", p[0], p[1], v.join(",")));
    }
    text
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clarity-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Writes the spec and the CSV into `dir` and runs `clarity-sim estimate` on them (with
/// RUST_BACKTRACE=1, so a backtrace would show if one were printed).
fn run(dir: &Path, spec: &Value, csv: &str, method: Option<&str>) -> (Output, PathBuf) {
    let (spec_path, csv_path, out) = (
        dir.join("mission.json"),
        dir.join("readings.csv"),
        dir.join("out/posterior.json"),
    );
    std::fs::write(&spec_path, spec.to_string()).unwrap();
    std::fs::write(&csv_path, csv).unwrap();
    let _ = std::fs::remove_file(&out);
    let mut args = vec![
        "estimate".to_string(),
        "--spec".into(),
        spec_path.display().to_string(),
        "--readings".into(),
        csv_path.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    if let Some(m) = method {
        args.extend(["--method".to_string(), m.to_string()]);
    }
    let output = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(&args)
        .env("RUST_BACKTRACE", "1")
        .output()
        .unwrap();
    (output, out)
}

/// The same filter in process: the spec's grid, `method`, t0 = 0, each time's readings in one
/// update.
fn in_process(spec: &Value, rows: &[(f64, [f64; 2], Vec<f64>)], method: Assimilation) -> Estimator {
    let spec: MissionSpec = serde_json::from_value(spec.clone()).unwrap();
    let grid = spec.grid(DEFAULT_MEMORY_BUDGET, 1).unwrap();
    let config = EstimatorConfig::for_model(&spec.model, method);
    let mut est = Estimator::new(grid, spec.model, config, 0.0).unwrap();
    for group in rows.chunk_by(|a, b| a.0 == b.0) {
        let batch: Vec<Measurement> = group
            .iter()
            .map(|(_, p, v)| Measurement {
                position: *p,
                values: v[..spec.model.components].to_vec(),
            })
            .collect();
        est.assimilate(group[0].0, &batch).unwrap();
    }
    est
}

#[test]
fn the_posterior_is_the_in_process_filters_in_grid_order_for_every_method() {
    let dir = temp_dir("estimate-cli-ok");
    for components in [2, 1] {
        let spec = spec(components);
        let text = csv(&readings(), components);
        for method in Assimilation::ALL {
            let name = method.name();
            let (output, out) = run(&dir, &spec, &text, Some(name));
            assert!(
                output.status.success(),
                "{name}: {}",
                String::from_utf8_lossy(&output.stderr)
            );
            let json = std::fs::read_to_string(&out).unwrap();
            let value: Value = serde_json::from_str(&json).unwrap();
            let mut keys: Vec<&str> = value.as_object().unwrap().keys().map(|k| &**k).collect();
            keys.sort_unstable();
            assert_eq!(
                keys,
                ["clarity", "grid", "mean", "method", "time_s", "variance"]
            );
            assert_eq!(
                value["grid"],
                json!({"x0_m": 0.0, "y0_m": 0.0, "nx": 8, "ny": 4, "dx_m": 250.0, "dy_m": 250.0})
            );
            assert_eq!(value["method"], name);
            let post: Posterior = serde_json::from_str(&json).unwrap();
            assert_eq!(post.time_s, 90.5);
            assert_eq!(post.method, method);
            assert_eq!(post.mean.len(), components);
            assert!(post.mean.iter().all(|m| m.len() == 32));
            assert_eq!((post.variance.len(), post.clarity.len()), (32, 32));

            // Bit for bit the in-process filter, whose maps are in the grid's point order, which
            // is x fastest from the cell centres (what the JSON's grid block describes).
            let est = in_process(&spec, &readings(), method);
            assert_eq!(est.time(), post.time_s);
            for (k, p) in est.grid().points().iter().enumerate() {
                assert_eq!(*p, post.grid.node(k), "node {k}");
                let (i, j) = (k % 8, k / 8);
                assert_eq!(*p, [125.0 + 250.0 * i as f64, 125.0 + 250.0 * j as f64]);
            }
            for c in 0..components {
                assert_eq!(post.mean[c], est.mean_map(c).unwrap(), "{name} mean {c}");
            }
            assert_eq!(post.variance, est.variance_map(), "{name} variance");
            assert_eq!(post.clarity, est.clarity_map(), "{name} clarity");
            for (v, q) in post.variance.iter().zip(&post.clarity) {
                assert!(*v > 0.0 && *v < SIGMA * SIGMA, "{name}: {v}");
                assert!((q - 1.0 / (1.0 + v)).abs() < 1e-15);
            }

            // The reading exactly on node (3, 2) pulls its mean toward the value and lowers its
            // variance, against the same readings without it.
            let k = post.grid.index(ON_NODE.0, ON_NODE.1);
            let (_, p, v) = readings().pop().unwrap();
            assert_eq!(post.grid.node(k), p);
            let mut without = readings();
            without.pop();
            let mut before = in_process(&spec, &without, method);
            before.predict_to(post.time_s).unwrap();
            assert!(
                post.variance[k] < before.variance_map()[k],
                "{name}: {} against {}",
                post.variance[k],
                before.variance_map()[k]
            );
            for (c, value) in v.iter().take(components).enumerate() {
                let (after, prior) = (post.mean[c][k], before.mean_map(c).unwrap()[k]);
                assert!(
                    (after - value).abs() < 0.5 * (prior - value).abs(),
                    "{name} component {c}: {prior} -> {after}, reading {value}"
                );
            }
        }
    }

    // Without --method: the spec's `assimilation` (conservative when the spec does not say).
    let spec2 = spec(2);
    let text = csv(&readings(), 2);
    let (output, out) = run(&dir, &spec2, &text, None);
    assert!(output.status.success());
    let post: Posterior = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(post.method, Assimilation::Conservative);
    let mut white = spec2.clone();
    white["assimilation"] = json!("white");
    let (output, out) = run(&dir, &white, &text, None);
    assert!(output.status.success());
    let post: Posterior = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    assert_eq!(post.method, Assimilation::White);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Runs a bad input and checks the refusal: non-zero exit, one line on stderr naming the file and
/// containing every piece of `expected`, no backtrace, no output file.
fn refused(dir: &Path, spec: &Value, csv: &str, file: &str, expected: &[&str]) {
    let (output, out) = run(dir, spec, csv, None);
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success(), "{csv:?} was accepted");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
    assert!(stderr.contains(file), "{stderr}");
    for piece in expected {
        assert!(stderr.contains(piece), "{piece:?} not in {stderr}");
    }
    assert!(
        !stderr.to_lowercase().contains("backtrace"),
        "backtrace in {stderr}"
    );
    assert!(!out.exists());
}

#[test]
fn bad_input_is_refused_naming_the_file_line_and_column() {
    let dir = temp_dir("estimate-cli-bad");
    let spec2 = spec(2);
    let good = csv(&readings(), 2);
    let with_line = |n: usize, line: &str| {
        let mut lines: Vec<&str> = good.lines().collect();
        lines[n - 1] = line;
        lines.join("\n") + "\n"
    };
    let csv_file = "readings.csv";

    // A wrong header, and a header for the wrong number of components.
    refused(
        &dir,
        &spec2,
        &good.replacen("value0", "u", 1),
        csv_file,
        &["line 1, column 4 (u)", "t,x,y,value0,value1"],
    );
    refused(
        &dir,
        &spec2,
        &csv(&readings(), 1),
        csv_file,
        &["line 1, column 4 (value)", "model.components = 2"],
    );
    let mut three = readings();
    for r in &mut three {
        r.2.push(0.0);
    }
    refused(
        &dir,
        &spec2,
        &csv(&three, 3),
        csv_file,
        &["line 1, column 6 (value2)", "model.components = 2"],
    );
    // A row with the wrong number of fields.
    refused(
        &dir,
        &spec2,
        &with_line(3, "0,10,10,1"),
        csv_file,
        &["line 3:", "expected 5", "got 4"],
    );
    // Not a number, and not finite.
    refused(
        &dir,
        &spec2,
        &with_line(4, "30,abc,10,1,2"),
        csv_file,
        &["line 4, column 2 (x)", "`abc` is not a number"],
    );
    refused(
        &dir,
        &spec2,
        &with_line(5, "30,10,10,1,inf"),
        csv_file,
        &["line 5, column 5 (value1)", "not a finite number"],
    );
    // Time going backwards, and before the mission start.
    refused(
        &dir,
        &spec2,
        &with_line(5, "20,10,10,1,2"),
        csv_file,
        &["line 5, column 1 (t)", "before 30 s on line 4"],
    );
    refused(
        &dir,
        &spec2,
        &with_line(2, "-1,10,10,1,2"),
        csv_file,
        &["line 2, column 1 (t)", "before the mission start"],
    );
    // Outside the domain: the estimator's own message, and the coordinate that is off.
    refused(
        &dir,
        &spec2,
        &with_line(6, "30,2500,10,1,2"),
        csv_file,
        &[
            "line 6, column 2 (x)",
            "outside the domain [0, 2000] x [0, 1000]",
        ],
    );
    refused(
        &dir,
        &spec2,
        &with_line(7, "90.5,10,-3,1,2"),
        csv_file,
        &["line 7, column 3 (y)", "outside the domain"],
    );
    // An empty file, and a header with no readings.
    refused(&dir, &spec2, "", csv_file, &["line 1:", "empty"]);
    refused(
        &dir,
        &spec2,
        "t,x,y,value0,value1\n",
        csv_file,
        &["line 2:", "no readings"],
    );
    // An invalid spec names the spec file and the field.
    let mut bad = spec2.clone();
    bad["model"]["noise_std"] = json!(-1.0);
    refused(&dir, &bad, &good, "mission.json", &["noise_std"]);
    refused(
        &dir,
        &json!({"name": "x"}),
        &good,
        "mission.json",
        &["not a valid mission spec"],
    );

    // An unknown method is clap's refusal, listing the values.
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args([
            "estimate",
            "--spec",
            "a",
            "--readings",
            "b",
            "--out",
            "c",
            "--method",
            "batch",
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("exact") && stderr.contains("conservative") && stderr.contains("white"),
        "{stderr}"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}
