//! The analysis routes through the real server: a perceivability solve with its trajectory for
//! each robot, the dwell time with the thesis's numbers, the OpenAPI entries, and refusals (no or
//! wrong token, invalid fields named by their JSON path, grids over the budget, malformed JSON).

mod http_support;

use clarity_server::thesis::fig_5_1;
use http_support::Server;
use serde_json::{Value, json};

/// A small problem: a 1 × 1 m square in a uniform current, a 6 × 6 m grid.
fn small(robot: Value, heading_n: Option<usize>, start: Value) -> Value {
    json!({
        "robot": robot,
        "drift": {"kind": "uniform", "w_m_s": [0.5, 0.0]},
        "region": {"kind": "rectangle", "min_m": [0.0, 0.0], "max_m": [1.0, 1.0]},
        "measurement_noise": 1.0,
        "process_noise": 0.001,
        "horizon_s": 4.0,
        "target_clarity": 0.5,
        "grid": {
            "x": {"min_m": -3.0, "max_m": 3.0, "n": 25},
            "y": {"min_m": -3.0, "max_m": 3.0, "n": 25},
            "heading_n": heading_n,
            "clarity_n": 11
        },
        "start": start
    })
}

fn si() -> Value {
    small(
        json!({"kind": "single_integrator", "u_max_m_s": 2.0}),
        None,
        json!({"position_m": [-2.0, 0.5], "clarity": 0.0}),
    )
}

#[test]
fn perceivability_answers_the_domain_and_the_optimal_trajectory() {
    let server = Server::start(&[]);
    let v = server
        .admin("POST", "/api/analysis/perceivability", Some(&si()))
        .ok();
    assert_eq!(v["x_m"].as_array().unwrap().len(), 25);
    assert_eq!(v["heading_rad"].as_array().unwrap().len(), 0);
    assert_eq!(v["clarity"].as_array().unwrap().len(), 11);
    let required = v["required_clarity"].as_array().unwrap();
    assert_eq!(required.len(), 25 * 25);
    // Inside the square (node (13, 13) is (0.5, 0.5)) the robot can hold station: q* = 0.5 is
    // reachable from q₀ = 0 (4 s of sensing gives about 0.8).
    assert_eq!(required[13 * 25 + 13], json!(0.0));
    let start = &v["start"];
    assert!(start["perceivable"].as_bool().unwrap(), "{start}");
    assert!(start["reaches_target"].as_bool().unwrap(), "{start}");
    let tr = start["trajectory"].as_array().unwrap();
    assert!(tr.len() <= 1001 && tr.len() > 100, "{}", tr.len());
    assert_eq!(tr[0]["position_m"], json!([-2.0, 0.5]));
    assert_eq!(tr[0]["control"].as_array().unwrap().len(), 2);
    assert!((tr.last().unwrap()["t_s"].as_f64().unwrap() - 4.0).abs() < 1e-9);
    assert!(v["steps"].as_u64().unwrap() > 0 && v["solve_s"].as_f64().unwrap() >= 0.0);

    let dubins = small(
        json!({"kind": "dubins_boat", "speed_m_s": 1.0, "omega_max_rad_s": 1.0}),
        Some(8),
        json!({"position_m": [-2.0, 0.5], "heading_rad": 0.0, "clarity": 0.0}),
    );
    let v = server
        .admin("POST", "/api/analysis/perceivability", Some(&dubins))
        .ok();
    assert_eq!(v["heading_rad"].as_array().unwrap().len(), 8);
    assert_eq!(v["required_clarity"].as_array().unwrap().len(), 25 * 25 * 8);
    let tr = v["start"]["trajectory"].as_array().unwrap();
    assert_eq!(tr[0]["control"].as_array().unwrap().len(), 1);
    assert!(tr[0]["heading_rad"].is_number());

    // Without a start there is no trajectory.
    let mut no_start = si();
    no_start.as_object_mut().unwrap().remove("start");
    let v = server
        .admin("POST", "/api/analysis/perceivability", Some(&no_start))
        .ok();
    assert!(v["start"].is_null());
}

fn with(mut body: Value, path: &[&str], value: Value) -> Value {
    let mut v = &mut body;
    for p in &path[..path.len() - 1] {
        v = &mut v[*p];
    }
    v[path[path.len() - 1]] = value;
    body
}

#[test]
fn perceivability_refuses_invalid_problems_naming_the_field() {
    let server = Server::start(&[]);
    let route = "/api/analysis/perceivability";
    server
        .send("POST", route, None, Some(&si()))
        .refused(401, None);
    server
        .send(
            "POST",
            route,
            Some("0123456789abcdef0123456789abcdef"),
            Some(&si()),
        )
        .refused(403, None);
    let cases = [
        (with(si(), &["horizon_s"], json!(0.0)), "horizon_s"),
        (
            with(si(), &["measurement_noise"], json!(-1.0)),
            "measurement_noise",
        ),
        (with(si(), &["process_noise"], json!(0.0)), "process_noise"),
        (
            with(si(), &["target_clarity"], json!(1.5)),
            "target_clarity",
        ),
        (
            with(si(), &["region", "max_m"], json!([0.0, 1.0])),
            "region",
        ),
        (
            with(
                si(),
                &["region"],
                json!({"kind": "polygon", "vertices_m": [[0.0, 0.0], [1.0, 0.0]]}),
            ),
            "region.vertices_m",
        ),
        (
            with(si(), &["grid", "heading_n"], json!(16)),
            "grid.heading_n",
        ),
        (with(si(), &["grid", "x", "n"], json!(1)), "grid.x.n"),
        (
            with(si(), &["robot", "u_max_m_s"], json!(0.0)),
            "robot.u_max_m_s",
        ),
        (
            with(si(), &["start", "clarity"], json!(2.0)),
            "start.clarity",
        ),
        (
            with(si(), &["start", "position_m"], json!([10.0, 0.0])),
            "start.position_m",
        ),
        (with(si(), &["cfl"], json!(9.0)), "cfl"),
        (
            with(
                with(si(), &["cfl"], json!(1.5)),
                &["scheme"],
                json!("upwind"),
            ),
            "cfl",
        ),
        // 2000 × 2000 × 200 nodes: 12.8 GB, over the budget.
        (
            with(
                with(
                    with(si(), &["grid", "x", "n"], json!(2000)),
                    &["grid", "y", "n"],
                    json!(2000),
                ),
                &["grid", "clarity_n"],
                json!(200),
            ),
            "grid",
        ),
    ];
    for (body, field) in &cases {
        let a = server.admin("POST", route, Some(body));
        a.refused(422, Some(field));
    }
    let a = server.admin(
        "POST",
        route,
        Some(&with(
            with(si(), &["grid", "x", "n"], json!(2000)),
            &["grid", "y", "n"],
            json!(2000),
        )),
    );
    a.refused(422, Some("grid"));
    assert!(
        a.body["error"].as_str().unwrap().contains("bytes"),
        "{:?}",
        a
    );
    // Unknown fields and malformed JSON.
    server
        .admin("POST", route, Some(&with(si(), &["speed"], json!(1.0))))
        .refused(422, Some("speed"));
    server
        .admin(
            "POST",
            route,
            Some(&with(si(), &["robot"], json!({"kind": "rocket"}))),
        )
        .refused(422, Some("robot.kind"));
    let admin = server.admin.clone();
    server
        .send_text("POST", route, Some(&admin), "{\"robot\": ")
        .refused(400, None);
}

/// The dwell case of thesis Fig. 5.1 (math.md §9), C and q₀ left to their defaults.
fn thesis_dwell() -> Value {
    json!({
        "measurement_noise": fig_5_1::MEASUREMENT_NOISE,
        "process_noise": fig_5_1::PROCESS_NOISE,
        "fixed_energy_j": fig_5_1::FIXED_ENERGY_J,
        "hover_power_w": fig_5_1::HOVER_POWER_W
    })
}

#[test]
fn dwell_answers_the_thesis_optimum_and_front() {
    let server = Server::start(&[]);
    let v = server
        .admin("POST", "/api/analysis/dwell", Some(&thesis_dwell()))
        .ok();
    let t = v["optimal_dwell_s"].as_f64().unwrap();
    assert!((t - 57.33).abs() < 0.01, "{v}");
    let q = v["clarity_at_optimum"].as_f64().unwrap();
    let energy = fig_5_1::FIXED_ENERGY_J + fig_5_1::HOVER_POWER_W * t;
    assert!((v["energy_at_optimum_j"].as_f64().unwrap() - energy).abs() < 1e-6);
    assert!(q > 0.0 && q < v["hold_limit"].as_f64().unwrap());
    let front = v["front"].as_array().unwrap();
    assert_eq!(front.len(), 101);
    assert_eq!(front[0]["clarity"], json!(0.0));
    let v = server
        .admin(
            "POST",
            "/api/analysis/dwell",
            Some(&with(
                with(thesis_dwell(), &["front_points"], json!(33)),
                &["front_max_dwell_s"],
                json!(320.0),
            )),
        )
        .ok();
    let front = v["front"].as_array().unwrap();
    // From 10 to 20 s clarity rises 49.7%, from 160 to 320 s 2.6% (thesis 5.1.3.1).
    let q_at = |i: usize| front[i]["clarity"].as_f64().unwrap();
    assert!(((q_at(2) - q_at(1)) / q_at(1) - 0.497).abs() < 5e-4);
    assert!(((q_at(32) - q_at(16)) / q_at(16) - 0.026).abs() < 5e-4);

    let route = "/api/analysis/dwell";
    server
        .send("POST", route, None, Some(&thesis_dwell()))
        .refused(401, None);
    let cases = [
        (
            with(thesis_dwell(), &["measurement_noise"], json!(0.0)),
            "measurement_noise",
        ),
        (
            with(thesis_dwell(), &["process_noise"], json!(-1.0)),
            "process_noise",
        ),
        (
            with(thesis_dwell(), &["fixed_energy_j"], json!(0.0)),
            "fixed_energy_j",
        ),
        (
            with(thesis_dwell(), &["hover_power_w"], json!(-5.0)),
            "hover_power_w",
        ),
        (
            with(thesis_dwell(), &["start_clarity"], json!(0.95)),
            "start_clarity",
        ),
        (
            with(thesis_dwell(), &["front_points"], json!(1)),
            "front_points",
        ),
        (
            with(thesis_dwell(), &["front_points"], json!(10_000_000)),
            "front_points",
        ),
        (
            with(thesis_dwell(), &["sensing_gain"], json!(0.0)),
            "sensing_gain",
        ),
        (with(thesis_dwell(), &["power"], json!(1.0)), "power"),
    ];
    for (body, field) in &cases {
        server
            .admin("POST", route, Some(body))
            .refused(422, Some(field));
    }
}

#[test]
fn openapi_describes_the_analysis_routes() {
    let server = Server::start(&[]);
    let doc = server.get("/api/openapi.json").ok();
    for path in ["/api/analysis/perceivability", "/api/analysis/dwell"] {
        assert!(doc["paths"][path]["post"].is_object(), "{path} missing");
    }
    for schema in [
        "PerceivabilityRequest",
        "PerceivabilityView",
        "DwellRequest",
        "DwellView",
    ] {
        assert!(
            doc["components"]["schemas"][schema].is_object(),
            "{schema} missing"
        );
    }
}
