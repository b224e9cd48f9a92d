//! The `clarity-sim` command line on the shipped dataset.

use std::process::Command;

#[test]
fn fit_kernel_prints_every_kernel_pair_and_the_best() {
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args([
            "fit-kernel",
            clarity_sim::wind::blizzard_1996_path().to_str().unwrap(),
            "--pairs",
            "200000",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    // Kernels by their mission-spec names, and why a mission may fly another pair.
    let rows = text.lines().filter(|l| l.starts_with("| matern"));
    assert_eq!(rows.count(), 12, "{text}");
    assert!(text.contains("best: "), "{text}");
    assert!(text.contains("a mission built from this file"), "{text}");
}

#[test]
fn fit_kernel_refuses_a_file_that_is_not_netcdf() {
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args([
            "fit-kernel",
            concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml"),
        ])
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot read as netCDF-3"));
}

fn sim(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(args)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn run_writes_series_maps_and_a_recording_and_compare_writes_table_and_plots() {
    let dir = std::env::temp_dir().join(format!("clarity-cli-test-{}", std::process::id()));
    let out = dir.join("run");
    let rrd = dir.join("run.rrd");
    let text = sim(&[
        "run",
        "--scenario",
        "demo",
        "--agents",
        "2",
        "--duration",
        "60",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
        "--record",
        rrd.to_str().unwrap(),
    ]);
    assert!(
        text.contains("direct x2 on demo, conservative assimilation"),
        "{text}"
    );
    for f in ["series.csv", "report.json", "maps.json"] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["scenario"]["assimilation"], "conservative");
    assert_eq!(report["summary"]["steps_refused"], 0);
    assert!(std::fs::read(&rrd).unwrap().starts_with(b"RRF2"));

    let cmp = dir.join("compare");
    let text = sim(&[
        "compare",
        "--scenarios",
        "thesis",
        "--agents",
        "2",
        "--controllers",
        "direct,random",
        "--duration",
        "30",
        "--quiet",
        "--out",
        cmp.to_str().unwrap(),
    ]);
    assert!(
        text.contains("| direct | 2 |")
            && text.contains("| random | 2 |")
            && text.contains("conservative assimilation"),
        "{text}"
    );
    for f in ["comparison.md", "thesis_clarity.svg", "thesis_rmse.svg"] {
        assert!(cmp.join(f).is_file(), "{f} missing");
    }
    assert!(sim(&["run", "--help"]).contains("--controller"));
    // --assimilation overrides the scenario's; white says it is over-confident; a wrong name is
    // refused.
    let white = dir.join("white");
    let text = sim(&[
        "run",
        "--scenario",
        "thesis",
        "--agents",
        "1",
        "--duration",
        "10",
        "--quiet",
        "--assimilation",
        "white",
        "--out",
        white.to_str().unwrap(),
    ]);
    assert!(
        text.contains("white assimilation (over-confident off the grid)"),
        "{text}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(white.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["scenario"]["assimilation"], "white");
    for command in ["run", "compare", "demo"] {
        assert!(
            sim(&[command, "--help"]).contains("--assimilation"),
            "{command}"
        );
    }
    let bad = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(["run", "--assimilation", "kalman"])
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(
        String::from_utf8_lossy(&bad.stderr).contains("unknown assimilation"),
        "{}",
        String::from_utf8_lossy(&bad.stderr)
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_run_writes_its_readings_and_spec_and_estimate_reproduces_its_map_from_them() {
    // What a run wrote is enough to score its filter with any GP code: the same filter over
    // `readings.csv` for `spec.json` gives the run's final variance and mean maps.
    let dir = std::env::temp_dir().join(format!("clarity-cli-readings-{}", std::process::id()));
    let out = dir.join("run");
    sim(&[
        "run",
        "--scenario",
        "thesis",
        "--agents",
        "3",
        "--duration",
        "60",
        "--quiet",
        "--out",
        out.to_str().unwrap(),
    ]);
    let csv = std::fs::read_to_string(out.join("readings.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,value0,value1"));
    // 3 drones × 12 steps, one reading each a step.
    assert_eq!(lines.count(), 36);
    let posterior = dir.join("posterior.json");
    sim(&[
        "estimate",
        "--spec",
        out.join("spec.json").to_str().unwrap(),
        "--readings",
        out.join("readings.csv").to_str().unwrap(),
        "--out",
        posterior.to_str().unwrap(),
    ]);
    let read = |p: &std::path::Path| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
    };
    let (post, maps) = (read(&posterior), read(&out.join("maps.json")));
    assert_eq!(post["time_s"], 60.0);
    assert_eq!(post["method"], "conservative");
    let close = |a: &serde_json::Value, b: &serde_json::Value| {
        let (a, b) = (a.as_array().unwrap(), b.as_array().unwrap());
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * (1.0 + y.abs()), "{x} vs {y}");
        }
    };
    close(&post["variance"], &maps["variance"]);
    close(&post["mean"][0], &maps["mean_u"]);
    close(&post["mean"][1], &maps["mean_v"]);
    std::fs::remove_dir_all(&dir).ok();
}
