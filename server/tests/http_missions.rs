//! Mission setup through the real server: creation and validation (a refused spec names its field
//! and changes nothing), reading, pausing, deleting, access control, and fleet launch.

mod http_support;

use std::time::{Duration, Instant};

use http_support::{Server, spec};
use serde_json::{Value, json};

fn mission_count(server: &Server) -> usize {
    server.get("/api/missions").ok().as_array().unwrap().len()
}

#[test]
fn a_valid_mission_is_created_with_step_zero_ready() {
    let server = Server::start(&[]);
    let v = server
        .admin("POST", "/api/missions", Some(&spec(10.0)))
        .ok();
    assert_eq!(v["status"], "running");
    assert_eq!(v["step"], 0);
    assert_eq!(v["phase"], "proposing");
    assert_eq!(v["spec"]["model"]["temporal"]["lengthscale_s"], 600.0);
    // No `assimilation` in the request: the default, reported with no refused step yet.
    assert_eq!(v["spec"]["assimilation"], "conservative");
    assert_eq!(v["steps_refused"], 0);
    assert_eq!(v["last_refusal"], Value::Null);
    let id = v["id"].as_u64().unwrap();
    let got = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(got["id"], id);
    assert_eq!(mission_count(&server), 1);
}

#[test]
fn a_mission_with_an_unreachable_target_is_created_with_a_warning_naming_it() {
    let server = Server::start(&[]);
    // The test spec: σ = 2, ℓ_t = 600 s, σ_m = 0.5, ΔT = 5 s, so one dwelling drone holds at most
    // q∞ ≈ 0.887 (math.md §4); its region asks 0.9, the rest 0.7.
    let created = server
        .admin("POST", "/api/missions", Some(&spec(10.0)))
        .ok();
    let f = &created["feasibility"];
    let limit = f["hold_limit"].as_f64().unwrap();
    assert!((0.88..0.89).contains(&limit), "{f}");
    let warnings = f["warnings"].as_array().unwrap();
    assert_eq!(warnings.len(), 1, "{f}");
    assert_eq!(warnings[0]["field"], "target.regions[0].target");
    assert!(
        warnings[0]["message"].as_str().unwrap().contains("0.900"),
        "{f}"
    );
    let targets = f["targets"].as_array().unwrap();
    assert_eq!(targets[0]["field"], "target.default");
    assert_eq!(targets[0]["unreachable_by_one_drone"], false);
    assert_eq!(targets[1]["unreachable_by_one_drone"], true);
    assert_eq!(targets[1]["dwell_time_from_prior_s"], Value::Null);
    assert_eq!(f["fleet"].as_array().unwrap().len(), 10);
    // The same report on every read.
    let id = created["id"].as_u64().unwrap();
    let got = server.get(&format!("/api/missions/{id}")).ok();
    assert_eq!(got["feasibility"], *f);

    // A reachable target: no warning.
    let mut ok = spec(10.0);
    ok["target"]["regions"][0]["target"] = json!(0.8);
    let v = server.admin("POST", "/api/missions", Some(&ok)).ok();
    assert_eq!(v["feasibility"]["warnings"], json!([]), "{v}");

    // The report's schema is in the OpenAPI document.
    let doc = server.get("/api/openapi.json").ok();
    let schemas = &doc["components"]["schemas"];
    for name in [
        "FeasibilityReport",
        "TargetCheck",
        "FleetRow",
        "FeasibilityWarning",
    ] {
        assert!(schemas[name].is_object(), "{name} missing");
    }
    assert!(
        schemas["MissionView"]["required"]
            .as_array()
            .unwrap()
            .contains(&json!("feasibility"))
    );
}

#[test]
fn malformed_specs_are_refused_naming_the_field_and_change_nothing() {
    let server = Server::start(&[]);
    server.mission(&spec(10.0));
    type Case = (Box<dyn Fn(&mut Value)>, u16, &'static str);
    let cases: Vec<Case> = vec![
        (
            Box::new(|s| s["model"]["temporal"]["lengthscale_s"] = json!(-1.0)),
            422,
            "model.temporal.lengthscale_s",
        ),
        (
            Box::new(|s| s["model"]["spatial"]["lengthscale_m"] = json!(0.0)),
            422,
            "model.spatial.lengthscale_m",
        ),
        (
            Box::new(|s| s["target"]["default"] = json!(1.5)),
            422,
            "target.default",
        ),
        (
            Box::new(|s| s["target"]["regions"][0]["target"] = json!(-0.1)),
            422,
            "target.regions[0].target",
        ),
        (
            Box::new(|s| s["sample_period_s"] = json!("NaN")),
            422,
            "sample_period_s",
        ),
        (
            Box::new(|s| s["model"]["noise_std"] = json!(0.0)),
            422,
            "model.noise_std",
        ),
        (
            Box::new(|s| s["domain"]["width_m"] = json!(-5.0)),
            422,
            "domain.width_m",
        ),
        (
            Box::new(|s| s["safety"]["base"] = json!([5000.0, 0.0])),
            422,
            "safety.base",
        ),
        (
            Box::new(|s| s["safety"]["no_fly"][0]["radius_m"] = json!(-3.0)),
            422,
            "safety.no_fly[0].radius_m",
        ),
        (
            Box::new(|s| s["clock"] = json!({"mode": "lockstep", "deadline_s": 0.0})),
            422,
            "clock.deadline_s",
        ),
        (
            Box::new(|s| s["duration_s"] = json!(12.0)),
            422,
            "duration_s",
        ),
        (
            Box::new(|s| {
                s["domain"]["width_m"] = json!(1e6);
                s["domain"]["height_m"] = json!(1e6);
                s["grid"] = json!({"dx_m": 10.0, "dy_m": 10.0});
            }),
            422,
            "grid",
        ),
        (
            Box::new(|s| {
                s.as_object_mut()
                    .unwrap()
                    .remove("name")
                    .map(|_| ())
                    .unwrap()
            }),
            422,
            "name",
        ),
        (Box::new(|s| s["unexpected"] = json!(1)), 422, "unexpected"),
        (
            Box::new(|s| s["assimilation"] = json!("kalman")),
            422,
            "assimilation",
        ),
        (
            Box::new(|s| s["assimilation"] = json!(1)),
            422,
            "assimilation",
        ),
    ];
    for (mutate, status, field) in cases {
        let mut s = spec(10.0);
        mutate(&mut s);
        let a = server.admin("POST", "/api/missions", Some(&s));
        a.refused(status, Some(field));
    }
    // A literal NaN is not JSON at all: 400, naming where parsing stopped.
    let text = serde_json::to_string(&spec(10.0))
        .unwrap()
        .replace("\"sample_period_s\":5.0", "\"sample_period_s\":NaN");
    let a = server.send_text("POST", "/api/missions", Some(&server.admin), &text);
    a.refused(400, Some("sample_period_s"));
    server
        .send_text("POST", "/api/missions", Some(&server.admin), "{\"name\": ")
        .refused(400, None);
    // The over-budget refusal says how many bytes the filter would need.
    let mut big = spec(10.0);
    big["domain"]["width_m"] = json!(1e6);
    big["domain"]["height_m"] = json!(1e6);
    let a = server.admin("POST", "/api/missions", Some(&big));
    assert!(a.body["error"].as_str().unwrap().contains("bytes"), "{a:?}");
    assert_eq!(mission_count(&server), 1);
}

#[test]
fn setup_needs_the_admin_token_and_agents_their_own() {
    let server = Server::start(&[]);
    server
        .send("POST", "/api/missions", None, Some(&spec(10.0)))
        .refused(401, None);
    server
        .send("POST", "/api/missions", Some("0123"), Some(&spec(10.0)))
        .refused(403, None);
    assert_eq!(mission_count(&server), 0);
    let id = server.mission(&spec(10.0));
    let a = server.agent(id);
    let b = server.agent(id);
    // An agent token is not an admin token, and agent b cannot act as agent a.
    server
        .send("POST", "/api/missions", Some(&a.token), Some(&spec(10.0)))
        .refused(403, None);
    let as_a = http_support::AgentClient {
        token: b.token.clone(),
        ..a.clone()
    };
    as_a.measure(Some(1), &[(0, 5.0, [100.0, 100.0], [0.0, 0.0])])
        .refused(403, None);
    as_a.propose(0, Value::Null).refused(403, None);
    // A token of another mission does not work here.
    let other = server.mission(&spec(10.0));
    let c = server.agent(other);
    let c_here = http_support::AgentClient {
        mission: id,
        agent: 0,
        ..c
    };
    c_here
        .measure(Some(1), &[(0, 5.0, [100.0, 100.0], [0.0, 0.0])])
        .refused(403, None);
    let agents = server.get(&format!("/api/missions/{id}/agents")).ok();
    assert_eq!(agents[0]["readings"], 0);
}

#[test]
fn missions_pause_resume_and_delete() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(10.0));
    let p = server
        .admin("POST", &format!("/api/missions/{id}/pause"), None)
        .ok();
    assert_eq!(p["status"], "paused");
    let r = server
        .admin("POST", &format!("/api/missions/{id}/resume"), None)
        .ok();
    assert_eq!(r["status"], "running");
    server
        .send("DELETE", &format!("/api/missions/{id}"), None, None)
        .refused(401, None);
    let d = server.admin("DELETE", &format!("/api/missions/{id}"), None);
    assert_eq!(d.status.as_u16(), 204);
    server
        .get(&format!("/api/missions/{id}"))
        .refused(404, None);
    server.get("/api/missions/abc").refused(400, None);
    server.get("/api/nope").refused(404, None);
    assert_eq!(mission_count(&server), 0);
}

#[test]
fn fleet_launch_without_the_agent_binary_says_how_to_build_it() {
    let server = Server::start(&["--agent-bin", "/nonexistent/clarity-agent"]);
    let id = server.mission(&spec(10.0));
    let body = json!({"count": 2, "robot": "single_integrator", "controller": "direct", "start": "from_base"});
    let a = server.admin("POST", &format!("/api/missions/{id}/fleet"), Some(&body));
    a.refused(503, None);
    assert!(
        a.body["error"].as_str().unwrap().contains("cargo build"),
        "{a:?}"
    );
    // Nothing was registered.
    let agents = server.get(&format!("/api/missions/{id}/agents")).ok();
    assert_eq!(agents.as_array().unwrap().len(), 0);
    let bad = json!({"count": 1, "robot": "single_integrator", "controller": "direct",
                     "start": {"positions": [[1e9, 0.0]]}});
    server
        .admin("POST", &format!("/api/missions/{id}/fleet"), Some(&bad))
        .refused(422, Some("start.positions[0]"));
}

#[test]
fn fleet_processes_get_their_command_line_and_are_stopped_cleanly() {
    let dir = std::env::temp_dir().join(format!("clarity-fleet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let script = dir.join("fake-agent");
    // Records its arguments, then waits to be stopped.
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\necho \"$@\" > {}/args-$$\nexec sleep 60\n",
            dir.display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let server = Server::start(&["--agent-bin", script.to_str().unwrap()]);
    let id = server.mission(&spec(10.0));
    let body = json!({"count": 2, "robot": "single_integrator", "controller": "ergodic",
                      "start": {"positions": [[100.0, 100.0], [900.0, 100.0]]}});
    let launched = server
        .admin("POST", &format!("/api/missions/{id}/fleet"), Some(&body))
        .ok();
    let procs = launched["processes"].as_array().unwrap();
    assert_eq!(procs.len(), 2);
    assert!(procs.iter().all(|p| p["state"] == "running"));
    // Both agents were registered, and each process got its own command line.
    let agents = server.get(&format!("/api/missions/{id}/agents")).ok();
    assert_eq!(agents.as_array().unwrap().len(), 2);
    let deadline = Instant::now() + Duration::from_secs(10);
    let args = loop {
        let files: Vec<String> = std::fs::read_dir(&dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with("args-"))
            .filter_map(|e| std::fs::read_to_string(e.path()).ok())
            .filter(|s| s.ends_with('\n'))
            .collect();
        if files.len() == 2 || Instant::now() > deadline {
            break files;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert_eq!(args.len(), 2, "{args:?}");
    for a in &args {
        assert!(a.contains(&format!("--server {}", server.base)), "{a}");
        assert!(a.contains(&format!("--mission {id}")), "{a}");
        assert!(a.contains("--controller ergodic"), "{a}");
        // The token goes in the environment (CLARITY_AGENT_TOKEN), never on the command line.
        assert!(!a.contains("--token"), "{a}");
    }
    assert!(
        args.iter()
            .any(|a| a.contains("--agent 0") && a.contains("--start 100,100"))
    );
    assert!(
        args.iter()
            .any(|a| a.contains("--agent 1") && a.contains("--start 900,100"))
    );
    let started = Instant::now();
    let stopped = server
        .admin("DELETE", &format!("/api/missions/{id}/fleet"), None)
        .ok();
    // `sleep` dies of SIGTERM at once: no SIGKILL grace needed.
    assert!(started.elapsed() < Duration::from_secs(4));
    let procs = stopped["processes"].as_array().unwrap();
    assert!(procs.iter().all(|p| p["state"] == "exited"), "{procs:?}");
    let listed = server.get(&format!("/api/missions/{id}/fleet")).ok();
    assert!(
        listed["processes"]
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["state"] == "exited")
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn shutting_the_server_down_stops_its_agent_processes() {
    let dir = std::env::temp_dir().join(format!("clarity-orphans-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let script = dir.join("fake-agent");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\necho $$ > {}/pid-$$\nexec sleep 60\n",
            dir.display()
        ),
    )
    .unwrap();
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&script, std::fs::Permissions::from_mode(0o755)).unwrap();
    let server = Server::start(&["--agent-bin", script.to_str().unwrap()]);
    let id = server.mission(&spec(10.0));
    let body = json!({"count": 2, "robot": "single_integrator", "controller": "direct", "start": "from_base"});
    let launched = server
        .admin("POST", &format!("/api/missions/{id}/fleet"), Some(&body))
        .ok();
    let pids: Vec<u64> = launched["processes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["pid"].as_u64().unwrap())
        .collect();
    let alive = |pid: u64| {
        std::path::Path::new(&format!("/proc/{pid}")).exists()
            && !std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .unwrap_or_default()
                .contains(") Z ")
    };
    assert!(pids.iter().all(|&p| alive(p)));
    // SIGTERM to the server: it stops its children before exiting.
    let status = std::process::Command::new("kill")
        .args(["-TERM", &server.pid().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let deadline = Instant::now() + Duration::from_secs(15);
    while pids.iter().any(|&p| alive(p)) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(50));
    }
    assert!(pids.iter().all(|&p| !alive(p)), "orphans left: {pids:?}");
    let _ = std::fs::remove_dir_all(&dir);
}
