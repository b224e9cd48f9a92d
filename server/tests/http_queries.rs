//! Queries through the real server: maps (JSON and f32), the estimate at a point, statistics over
//! a rectangle, history, truth and error maps of a simulated mission, the SSE event stream, the
//! OpenAPI document and the Prometheus metrics.

mod http_support;

use std::io::{BufRead, BufReader};
use std::time::Duration;

use http_support::{AgentClient, Server, floats, spec};
use serde_json::{Value, json};

/// Runs one lockstep step for a lone agent: proposes `null` for k, reports k+1 with `readings`.
fn step(a: &AgentClient, k: u64, readings: &[(u64, f64, [f64; 2], [f64; 2])]) -> Value {
    a.step(k);
    a.propose(k, Value::Null).ok();
    a.measure(Some(k + 1), readings).ok();
    a.step(k + 1)
}

#[test]
fn maps_points_stats_and_history_answer_from_the_latest_step() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    step(&a, 0, &[(0, 5.0, [150.0, 150.0], [1.0, -1.0])]);
    let m = |p: &str| format!("/api/missions/{id}{p}");

    let clarity = server.get(&m("/maps/clarity")).ok();
    assert_eq!(
        clarity["grid"],
        json!({"x0_m": 0.0, "y0_m": 0.0, "nx": 10, "ny": 8, "dx_m": 100.0, "dy_m": 100.0})
    );
    assert_eq!(clarity["step"], 1);
    assert_eq!(clarity["time_s"], 5.0);
    let q = floats(&clarity["values"]);
    assert_eq!(q.len(), 80);
    // The cell at (150, 150) was measured: it is the clearest.
    let best = q.iter().cloned().fold(f64::MIN, f64::max);
    assert_eq!(q[11], best);

    let raw = server.get_raw(&m("/maps/clarity?format=f32"));
    assert_eq!(raw.status(), 200);
    assert_eq!(raw.headers()["content-type"], "application/octet-stream");
    assert_eq!(raw.headers()["x-grid-nx"], "10");
    assert_eq!(raw.headers()["x-grid-ny"], "8");
    assert_eq!(raw.headers()["x-step"], "1");
    let bytes = raw.bytes().unwrap();
    assert_eq!(bytes.len(), 320);
    let first = f32::from_le_bytes(bytes[44..48].try_into().unwrap());
    assert_eq!(first, q[11] as f32);

    let mean = server.get(&m("/maps/mean?component=1")).ok();
    assert!(floats(&mean["values"])[11] < 0.0);
    server
        .get(&m("/maps/mean?component=2"))
        .refused(422, Some("component"));
    let var = server.get(&m("/maps/variance")).ok();
    assert!(floats(&var["values"]).iter().all(|v| *v > 0.0 && *v <= 4.0));
    server
        .get(&m("/maps/clarity?format=png"))
        .refused(400, None);

    let p = server.get(&m("/point?x=150&y=150")).ok();
    assert!((p["clarity"].as_f64().unwrap() - q[11]).abs() < 1e-9, "{p}");
    assert_eq!(p["mean"].as_array().unwrap().len(), 2);
    assert_eq!(p["std"].as_array().unwrap().len(), 2);
    assert!(p["truth"].is_null());
    let off = server.get(&m("/point?x=123.4&y=567.8")).ok();
    assert!(off["clarity"].as_f64().unwrap() > 0.0);
    server.get(&m("/point?x=-5&y=0")).refused(422, None);
    server.get(&m("/point?x=abc&y=0")).refused(400, None);

    let all = server.get(&m("/stats")).ok();
    assert_eq!(all["cells"], 80);
    let corner = server.get(&m("/stats?x0=0&y0=0&x1=200&y1=200")).ok();
    assert_eq!(corner["cells"], 4);
    assert_eq!(
        corner["min"].as_f64().unwrap(),
        [q[0], q[1], q[10], q[11]]
            .iter()
            .cloned()
            .fold(f64::MAX, f64::min)
    );
    server
        .get(&m("/stats?x0=10&y0=10&x1=20&y1=20"))
        .refused(422, None);

    let history = server.get(&m("/history")).ok();
    let h = history.as_array().unwrap();
    assert_eq!(h.len(), 2);
    assert_eq!(h[1]["step"], 1);
    assert_eq!(h[1]["mean"], all["mean"]);
    assert!(h[1]["rmse"].is_null());

    // No truth for a mission that is not simulated.
    server.get(&m("/maps/truth")).refused(404, None);
    server.get(&m("/maps/error")).refused(404, None);
    a.send(
        "PUT",
        "/truth",
        &json!({"step": 1, "components": [[0.0], [0.0]]}),
    )
    .refused(409, None);
}

#[test]
fn a_simulated_mission_keeps_the_truth_its_agents_post() {
    let server = Server::start(&[]);
    let mut s = spec(20.0);
    s["source"] = json!({"scenario": "thesis", "seed": 7});
    let id = server.mission(&s);
    let a = server.agent(id);
    let s1 = step(&a, 0, &[(0, 5.0, [150.0, 150.0], [1.0, -1.0])]);
    assert_eq!(s1["truth_wanted"], 0);
    let m = |p: &str| format!("/api/missions/{id}{p}");
    server.get(&m("/maps/truth")).refused(404, None);
    let u: Vec<f64> = (0..80).map(|i| i as f64 * 0.01).collect();
    let v = vec![0.5; 80];
    // Wrong shapes are refused naming the field.
    a.send(
        "PUT",
        "/truth",
        &json!({"step": 1, "components": [u.clone()]}),
    )
    .refused(422, Some("components"));
    a.send(
        "PUT",
        "/truth",
        &json!({"step": 1, "components": [u.clone(), vec![0.0; 79]]}),
    )
    .refused(422, Some("components[1]"));
    a.send(
        "PUT",
        "/truth",
        &json!({"step": 9, "components": [u.clone(), v.clone()]}),
    )
    .refused(409, None);
    server
        .send(
            "PUT",
            &m("/truth"),
            None,
            Some(&json!({"step": 1, "components": [u, v]})),
        )
        .refused(401, None);
    let put = a.send("PUT", "/truth", &json!({"step": 1, "components": [u, v]}));
    assert_eq!(put.status.as_u16(), 204, "{put:?}");
    let truth = server.get(&m("/maps/truth?component=0")).ok();
    assert_eq!(floats(&truth["values"]), u);
    let mean = floats(&server.get(&m("/maps/mean?component=1")).ok()["values"]);
    let error = floats(&server.get(&m("/maps/error?component=1")).ok()["values"]);
    for i in 0..80 {
        assert_eq!(error[i], mean[i] - 0.5);
    }
    let p = server.get(&m("/point?x=150&y=150")).ok();
    assert_eq!(p["truth"], json!([u[11], 0.5]));
    let h = server.get(&m("/history")).ok();
    assert!(h[1]["rmse"].as_f64().unwrap() > 0.0);
}

#[test]
fn past_steps_answer_points_trajectories_and_a_rerun_recording() {
    use rerun::external::re_log_encoding::DecoderApp;
    use rerun::log::{Chunk, LogMsg};
    let server = Server::start(&[]);
    let mut s = spec(20.0);
    s["source"] = json!({"scenario": "thesis", "seed": 7});
    let id = server.mission(&s);
    let a = server.agent(id);
    let m = |p: &str| format!("/api/missions/{id}{p}");
    step(&a, 0, &[(0, 5.0, [150.0, 150.0], [1.0, -1.0])]);
    let (u, v): (Vec<f64>, Vec<f64>) = ((0..80).map(|i| i as f64 * 0.01).collect(), vec![0.5; 80]);
    let put = a.send("PUT", "/truth", &json!({"step": 1, "components": [u, v]}));
    assert_eq!(put.status.as_u16(), 204, "{put:?}");
    let q1 = floats(&server.get(&m("/maps/clarity")).ok()["values"]);
    step(&a, 1, &[(1, 10.0, [450.0, 350.0], [0.5, 0.5])]);

    // The point at step 1 is that step's map value at the nearest node (150, 150), with its truth.
    let p1 = server.get(&m("/point?x=160&y=140&step=1")).ok();
    assert_eq!(p1["step"], 1);
    assert_eq!(p1["clarity"].as_f64().unwrap(), q1[11], "{p1}");
    assert_eq!(p1["truth"], json!([0.11, 0.5]));
    let now = server.get(&m("/point?x=160&y=140")).ok();
    assert_eq!(now["step"], 2);
    server
        .get(&m("/point?x=160&y=140&step=9"))
        .refused(404, Some("step"));

    // Where the agent was at each step.
    let t1 = server.get(&m("/trajectories?step=1")).ok();
    assert_eq!(t1["step"], 1);
    assert_eq!(t1["agents"][0]["position"], json!([150.0, 150.0]));
    let t2 = server.get(&m("/trajectories")).ok();
    assert_eq!(t2["agents"][0]["position"], json!([450.0, 350.0]));
    server
        .get(&m("/trajectories?step=9"))
        .refused(404, Some("step"));

    // The recording holds every step's maps and the drone on the mission timeline.
    let raw = server.get_raw(&m("/recording.rrd"));
    assert_eq!(raw.status(), 200);
    assert_eq!(raw.headers()["content-type"], "application/octet-stream");
    let bytes = raw.bytes().unwrap();
    assert_eq!(&bytes[..4], b"RRF2");
    let mut rows = std::collections::BTreeMap::<String, usize>::new();
    for msg in DecoderApp::decode_lazy(std::io::Cursor::new(bytes.to_vec())) {
        if let LogMsg::ArrowMsg(store, arrow) = &msg.expect("decodable")
            && store.kind() == rerun::StoreKind::Recording
        {
            let chunk = Chunk::from_arrow_msg(arrow).expect("a valid chunk");
            *rows.entry(chunk.entity_path().to_string()).or_insert(0) += chunk.num_rows();
        }
    }
    for (entity, at_least) in [
        ("/maps/clarity", 3),
        ("/maps/sigma", 3),
        ("/maps/speed_error", 1),
        ("/world/drones", 3),
        ("/series/mean_clarity", 3),
        ("/series/rmse", 1),
    ] {
        let n = rows.get(entity).copied().unwrap_or(0);
        assert!(n >= at_least, "{entity}: {n} rows in {rows:?}");
    }
    server
        .get(&m("/recording.rrd?every=0"))
        .refused(422, Some("every"));
}

#[test]
fn the_event_stream_sends_a_step_event_per_step() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    let client = reqwest::blocking::Client::builder()
        .timeout(Duration::from_secs(30))
        .build()
        .unwrap();
    let res = client
        .get(server.url(&format!("/api/missions/{id}/events")))
        .send()
        .unwrap();
    assert_eq!(res.status(), 200);
    assert!(
        res.headers()["content-type"]
            .to_str()
            .unwrap()
            .starts_with("text/event-stream")
    );
    let driver = std::thread::spawn(move || {
        for k in 0..2 {
            step(
                &a,
                k,
                &[(k, (k + 1) as f64 * 5.0, [500.0, 400.0], [0.0, 0.0])],
            );
        }
    });
    let mut lines = BufReader::new(res).lines();
    let mut events: Vec<(String, Value)> = Vec::new();
    let mut name = String::new();
    while events.len() < 2 {
        let line = lines.next().expect("stream open").expect("line");
        if let Some(n) = line.strip_prefix("event: ") {
            name = n.to_string();
        } else if let Some(d) = line.strip_prefix("data: ") {
            events.push((name.clone(), serde_json::from_str(d).unwrap()));
        }
    }
    driver.join().unwrap();
    assert_eq!(events[0].0, "step");
    assert_eq!(events[0].1["step"], 1);
    assert_eq!(events[1].1["step"], 2);
    assert_eq!(events[1].1["time_s"], 10.0);
    assert_eq!(events[1].1["stats"]["cells"], 80);
    assert_eq!(events[1].1["agents"][0]["status"], "active");
    assert_eq!(
        events[1].1["commits"],
        json!([{"agent": 0, "accepted": false}])
    );
}

#[test]
fn openapi_lists_every_route_and_the_wire_types() {
    let server = Server::start(&[]);
    let doc = server.get("/api/openapi.json").ok();
    assert!(doc["openapi"].as_str().unwrap().starts_with('3'));
    let paths = doc["paths"].as_object().unwrap();
    for (path, method) in [
        ("/api/missions", "post"),
        ("/api/missions", "get"),
        ("/api/missions/{id}", "get"),
        ("/api/missions/{id}", "delete"),
        ("/api/missions/{id}/pause", "post"),
        ("/api/missions/{id}/resume", "post"),
        ("/api/missions/{id}/agents", "post"),
        ("/api/missions/{id}/agents", "get"),
        ("/api/missions/{id}/agents/{agent}/rejoin", "post"),
        ("/api/missions/{id}/agents/{agent}/heartbeat", "post"),
        ("/api/missions/{id}/agents/{agent}/proposals", "post"),
        ("/api/missions/{id}/measurements", "post"),
        ("/api/missions/{id}/steps/{k}", "get"),
        ("/api/missions/{id}/truth", "put"),
        ("/api/missions/{id}/maps/clarity", "get"),
        ("/api/missions/{id}/maps/mean", "get"),
        ("/api/missions/{id}/maps/variance", "get"),
        ("/api/missions/{id}/maps/truth", "get"),
        ("/api/missions/{id}/maps/error", "get"),
        ("/api/missions/{id}/point", "get"),
        ("/api/missions/{id}/stats", "get"),
        ("/api/missions/{id}/history", "get"),
        ("/api/missions/{id}/events", "get"),
        ("/api/missions/{id}/trajectories", "get"),
        ("/api/missions/{id}/recording.rrd", "get"),
        ("/api/missions/{id}/fleet", "post"),
        ("/api/missions/{id}/fleet", "get"),
        ("/api/missions/{id}/fleet", "delete"),
        ("/healthz", "get"),
        ("/metrics", "get"),
    ] {
        assert!(
            paths.get(path).and_then(|p| p.get(method)).is_some(),
            "{method} {path} missing from the OpenAPI document"
        );
    }
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    for name in [
        "MissionSpec",
        "MissionView",
        "FieldModel",
        "TemporalKernel",
        "DomainSpec",
        "Plan",
        "PositionTrack",
        "StepState",
        "MeasurementBatch",
        "Telemetry",
        "ErrorBody",
    ] {
        assert!(schemas.contains_key(name), "schema {name} missing");
    }
    let spec_props = schemas["MissionSpec"]["properties"].as_object().unwrap();
    assert!(spec_props.contains_key("sample_period_s"));
    // The assimilation: its three names, and the warning about `white`.
    assert!(spec_props.contains_key("assimilation"));
    let assimilation = &schemas["Assimilation"];
    assert_eq!(
        assimilation["enum"],
        json!(["exact", "conservative", "white"]),
        "{assimilation}"
    );
    assert!(
        assimilation["description"]
            .as_str()
            .unwrap_or_default()
            .contains("over-confident off the grid"),
        "{assimilation}"
    );
    let view_props = schemas["MissionView"]["properties"].as_object().unwrap();
    assert!(view_props.contains_key("steps_refused") && view_props.contains_key("last_refusal"));
}

#[test]
fn health_and_metrics() {
    let server = Server::start(&[]);
    let h = server.get("/healthz").ok();
    assert_eq!(h["status"], "ok");
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    step(&a, 0, &[(0, 5.0, [150.0, 150.0], [1.0, -1.0])]);
    let text = server.get_raw("/metrics").text().unwrap();
    for needle in [
        format!("clarity_steps_total{{mission=\"{id}\"}} 1"),
        format!("clarity_steps_refused_total{{mission=\"{id}\"}} 0"),
        format!("clarity_measurements_total{{mission=\"{id}\"}} 1"),
        format!("clarity_agents{{mission=\"{id}\",state=\"active\"}} 1"),
        format!("clarity_assimilation_seconds_count{{mission=\"{id}\"}} 1"),
        "# TYPE clarity_assimilation_seconds histogram".to_string(),
    ] {
        assert!(text.contains(&needle), "{needle} not in\n{text}");
    }
    let index = server.get_raw("/");
    assert_eq!(index.status(), 200);
    assert!(index.text().unwrap().contains("Clarity"));
}

#[test]
fn a_window_and_a_stride_return_part_of_a_map_and_say_which() {
    let server = Server::start(&[]);
    let id = server.mission(&spec(20.0));
    let a = server.agent(id);
    step(&a, 0, &[(0, 5.0, [150.0, 150.0], [1.0, -1.0])]);
    let m = |p: &str| format!("/api/missions/{id}/maps/clarity{p}");
    let full = floats(&server.get(&m("")).ok()["values"]); // 10 × 8, x fastest

    let window = server.get(&m("?i0=2&j0=1&ni=5&nj=4")).ok();
    assert_eq!(
        window["grid"],
        json!({"x0_m": 200.0, "y0_m": 100.0, "nx": 5, "ny": 4, "dx_m": 100.0, "dy_m": 100.0})
    );
    let w = floats(&window["values"]);
    assert_eq!(w.len(), 20);
    for b in 0..4 {
        for a in 0..5 {
            assert_eq!(w[b * 5 + a], full[(b + 1) * 10 + a + 2]);
        }
    }

    // Every other node: centres at 50, 250, … m, described as cells of 200 m from x0 = −50 m.
    let coarse = server.get(&m("?stride=2")).ok();
    assert_eq!(
        coarse["grid"],
        json!({"x0_m": -50.0, "y0_m": -50.0, "nx": 5, "ny": 4, "dx_m": 200.0, "dy_m": 200.0})
    );
    let c = floats(&coarse["values"]);
    for b in 0..4 {
        for a in 0..5 {
            assert_eq!(c[b * 5 + a], full[2 * b * 10 + 2 * a]);
        }
    }
    // A stride that does not divide the window keeps its last partial cell: 1, 4, 7 of 1..9.
    let odd = server.get(&m("?i0=1&ni=8&nj=1&stride=3")).ok();
    assert_eq!(odd["grid"]["nx"], 3);
    assert_eq!(floats(&odd["values"]), vec![full[1], full[4], full[7]]);

    let raw = server.get_raw(&m("?format=f32&i0=2&j0=1&ni=5&nj=4"));
    assert_eq!(raw.headers()["x-grid-nx"], "5");
    assert_eq!(raw.headers()["x-grid-x0"], "200");
    assert_eq!(raw.bytes().unwrap().len(), 80);

    server.get(&m("?stride=0")).refused(422, Some("stride"));
    server.get(&m("?i0=10")).refused(422, Some("i0"));
    server.get(&m("?j0=2&nj=7")).refused(422, Some("nj"));
    server.get(&m("?ni=0")).refused(422, Some("ni"));
    server
        .get(&m(&format!("?i0=1&ni={}", usize::MAX)))
        .refused(422, Some("ni"));
    server.get(&m("?i0=-1")).refused(400, None);
}
