//! `clarity-sim perceivability`, `dwell` and `feasibility`: the real binary prints the API's own
//! answers (`--json` byte for byte the library's, which the API serves) and readable summaries of
//! the thesis cases, and refuses invalid requests with the API's error body.

use std::io::Write;
use std::path::PathBuf;
use std::process::{Command, Output, Stdio};

use clarity_server::api::{FeasibilityReport, MissionSpec};
use clarity_server::preflight::requests::{self, DwellRequest, PerceivabilityRequest};
use serde_json::{Value, json};

/// Runs `clarity-sim args`, with `stdin` piped in if given.
fn run(args: &[&str], stdin: Option<&str>) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_clarity-sim"))
        .args(args)
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    if let Some(text) = stdin {
        child
            .stdin
            .take()
            .unwrap()
            .write_all(text.as_bytes())
            .unwrap();
    }
    child.wait_with_output().unwrap()
}

fn ok(args: &[&str], stdin: Option<&str>) -> String {
    let out = run(args, stdin);
    assert!(
        out.status.success(),
        "{args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("clarity-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn dwell_prints_the_thesis_optimum_and_plots_its_pareto_front() {
    let dir = temp_dir("dwell-cli");
    let svg = dir.join("front.svg");
    let text = ok(&["dwell", "--plot", svg.to_str().unwrap()], None);
    // math.md §9 / server/docs/perceivability.md: T* = 57.33 s, q(T*) = 0.7311, E = 47.47 kJ.
    assert!(text.contains("T* = 57.33 s"), "{text}");
    assert!(text.contains("clarity 0.7311 for 47.47 kJ"), "{text}");
    assert!(text.contains("q∞ = 0.8761"), "{text}");
    let plot = std::fs::read_to_string(&svg).unwrap();
    assert!(
        plot.starts_with("<svg") && plot.contains("Pareto front"),
        "{plot:.200}"
    );
    assert!(plot.contains("hold limit"));

    // --json is the API's answer exactly; the printed request read back from stdin gives it too.
    let expected = serde_json::to_value(requests::dwell(&DwellRequest::thesis()).unwrap()).unwrap();
    let answer: Value = serde_json::from_str(&ok(&["dwell", "--json"], None)).unwrap();
    assert_eq!(answer, expected);
    let request = ok(&["dwell", "--print-request"], None);
    let again: Value =
        serde_json::from_str(&ok(&["dwell", "-", "--json"], Some(&request))).unwrap();
    assert_eq!(again, expected);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn invalid_requests_are_refused_with_the_api_error_body() {
    let mut req = serde_json::to_value(DwellRequest::thesis()).unwrap();
    req["measurement_noise"] = json!(-1.0);
    let out = run(&["dwell", "-", "--json"], Some(&req.to_string()));
    assert!(!out.status.success());
    let body: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(body["field"], "measurement_noise", "{body}");
    assert!(body["error"].is_string());
    let out = run(&["dwell", "-"], Some(&req.to_string()));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("measurement_noise"));

    let mut req =
        serde_json::to_value(PerceivabilityRequest::fig_5_3(single_integrator(), 4.0, 0)).unwrap();
    req["horizon_s"] = json!(0.0);
    let out = run(&["perceivability", "-", "--json"], Some(&req.to_string()));
    assert!(!out.status.success());
    let body: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(body["field"], "horizon_s", "{body}");

    let out = run(&["dwell", "-"], Some("{not json"));
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("not a valid dwell request"));
}

fn single_integrator() -> requests::RobotWire {
    requests::RobotWire::SingleIntegrator { u_max_m_s: 2.0 }
}

#[test]
fn perceivability_reproduces_fig_5_3_the_single_integrator_reaches_the_target_the_boat_does_not() {
    let si = ok(&["perceivability", "--nodes-per-m", "4"], None);
    assert!(
        si.contains("V = 0.70") && si.contains(": perceivable"),
        "{si}"
    );
    assert!(si.contains("(reaches the target)"), "{si}");
    let boat = ok(
        &[
            "perceivability",
            "--robot",
            "dubins-boat",
            "--nodes-per-m",
            "3",
            "--headings",
            "16",
        ],
        None,
    );
    assert!(boat.contains("not perceivable"), "{boat}");
    assert!(boat.contains("short of the target"), "{boat}");
    assert!(boat.contains("× 16 headings"), "{boat}");

    // --json from a request file is the API's answer (but for the solve's wall time).
    let dir = temp_dir("perceivability-cli");
    let req = PerceivabilityRequest::fig_5_3(single_integrator(), 4.0, 0);
    let path = dir.join("request.json");
    std::fs::write(&path, serde_json::to_string(&req).unwrap()).unwrap();
    let mut answer: Value = serde_json::from_str(&ok(
        &["perceivability", path.to_str().unwrap(), "--json"],
        None,
    ))
    .unwrap();
    let problem = req.validate().unwrap();
    let mut expected =
        serde_json::to_value(requests::solve_perceivability(&problem, req.start_state()).unwrap())
            .unwrap();
    for v in [&mut answer, &mut expected] {
        v.as_object_mut().unwrap().remove("solve_s");
    }
    assert_eq!(answer, expected);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn feasibility_reports_the_thesis_mission_and_warns_on_an_unreachable_target() {
    let text = ok(&["feasibility"], None);
    assert!(text.contains("q∞ = 0.9693"), "{text}");
    assert!(text.contains("| 10 | 0.870 |"), "{text}");
    assert!(text.contains("no warnings"), "{text}");

    let report: FeasibilityReport =
        serde_json::from_str(&ok(&["feasibility", "--json"], None)).unwrap();
    assert!(report.warnings.is_empty());
    assert_eq!(report.fleet.len(), 10);

    // The thesis mission's spec with a region asking more than one drone can hold.
    let spec = clarity_sim::scenario::Scenario::thesis().mission_spec(
        1,
        50.0,
        clarity_server::api::ClockSpec::Lockstep { deadline_s: 30.0 },
    );
    let mut spec = serde_json::to_value(&spec).unwrap();
    spec["target"]["regions"] = json!([
        {"x0_m": 0.0, "y0_m": 0.0, "width_m": 4000.0, "height_m": 3000.0, "target": 0.99}
    ]);
    let _: MissionSpec = serde_json::from_value(spec.clone()).unwrap();
    let text = ok(&["feasibility", "-"], Some(&spec.to_string()));
    assert!(text.contains("warnings:"), "{text}");
    assert!(
        text.contains("target.regions[0].target: target 0.990"),
        "{text}"
    );
    assert!(text.contains("UNREACHABLE by one drone"), "{text}");
}
