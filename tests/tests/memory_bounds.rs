//! Memory outside the filter budget is bounded. Plans: at most 10 000 positions
//! each and 100 000 for all committed plans of a mission together (before: 850 000 positions in 8
//! steps took 382 MiB and 11 MiB per `steps/k` answer). Pending readings are bounded by the
//! per-step limits (tests/tests/step_limits.rs).

use clarity_server::api::AgentCredentials;
use clarity_sim::client::Method;
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::{Value, json};

const ADMIN: &str = "memory-bounds-admin";

/// A stationary plan at `spot` with `n` positions.
fn plan(spot: [f64; 2], n: usize) -> Value {
    json!({"track": {"t0": 0.0, "dt": 1.0, "positions": vec![spot; n],
                     "rest": {"center": spot, "radius": 1.0}},
           "tube_radius": 1.0})
}

#[test]
fn plans_are_bounded_per_plan_and_per_mission() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    // Accelerated ×1 with 60 s steps: every proposal below is decided on arrival in step 0.
    let mut spec = small_mission_spec(
        "memory bounds",
        1,
        json!({"mode": "accelerated", "factor": 1.0}),
        6000.0,
    );
    spec["sample_period_s"] = json!(60.0);
    spec["safety"]["separation_m"] = json!(10.0);
    let m = create_mission(&admin, &spec)?;
    let agents: Vec<AgentCredentials> = (0..11)
        .map(|_| register_agent(&admin, m.id))
        .collect::<anyhow::Result<_>>()?;
    // Any answer, with its exact status and body.
    let propose = |a: usize, p: Value| -> anyhow::Result<(u16, Value)> {
        let r = admin.with_token(&agents[a].token).send_json(
            Method::POST,
            &format!("/api/missions/{}/agents/{a}/proposals", m.id),
            Some(&json!({"step": 0, "plan": p})),
        )?;
        Ok((r.status.as_u16(), r.json().unwrap_or(Value::Null)))
    };
    let spot = |a: usize| [200.0 + 300.0 * a as f64, 1500.0];
    let (s, v) = propose(0, plan(spot(0), 10_001))?;
    assert_eq!(s, 422, "{v}");
    assert_eq!(v["field"], "plan.track.positions", "{v}");
    for a in 0..10 {
        let (s, v) = propose(a, plan(spot(a), 10_000))?;
        assert_eq!(s, 200, "agent {a}: {v}");
        assert_eq!(v["accepted"], true, "agent {a}: {v}");
    }
    let (s, v) = propose(10, plan(spot(10), 1))?;
    assert_eq!(s, 413, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("100000")),
        "{v}"
    );
    // An agent replacing its own plan is measured without it.
    let (s, v) = propose(0, plan(spot(0), 10_000))?;
    assert!(s == 200 || s == 409, "{s} {v}");
    assert_ne!(s, 413, "{v}");
    Ok(())
}
