//! The server keeps each agent's battery, state and counters at every archived step, so
//! that a page opened (or reloaded) mid-mission can draw the batteries from the start and replay
//! the fleet table of any step: `GET .../agents/series` (JSON, `?from=&to=`) and
//! `GET .../agents/series.csv` (server/docs/api.md, "Routes").
//!
//! Before: no such route (404); the batteries and counters of past steps were only in the SSE
//! events a page happened to receive.

use clarity_server::api::{MeasurementBatch, Proposal, ReadingIn, Telemetry};
use clarity_sim::client::{ClientError, Method, StatusCode};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::json;

const ADMIN: &str = "agent-series-admin";
/// Steps the test flies.
const STEPS: u64 = 6;
/// The step before which one reading is refused.
const REFUSED_AT: u64 = 3;

/// The battery the agent reports for step `j`.
fn battery(j: u64) -> f64 {
    1.0 - 0.1 * j as f64
}

/// Where the agent reads at step `j` (m; whole metres, exact in f32).
fn position(j: u64) -> [f64; 2] {
    [1000.0 + 10.0 * j as f64, 1000.0]
}

/// Agent 0's batch of one reading.
fn batch(step: Option<u64>, sequence: u64, time: f64, position: [f64; 2]) -> MeasurementBatch {
    MeasurementBatch {
        agent: 0,
        step,
        readings: vec![ReadingIn {
            agent: None,
            sequence,
            time,
            position,
            values: vec![0.5],
        }],
    }
}

#[test]
fn the_fleet_series_has_every_agents_battery_state_and_counters_at_each_archived_step()
-> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let reader = admin.without_token();
    let mut spec = small_mission_spec(
        "agent series",
        1,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        5.0 * (STEPS + 10) as f64,
    );
    spec["grid"] = json!({"dx_m": 500.0, "dy_m": 500.0});
    spec["safety"]["separation_m"] = json!(10.0);
    let id = create_mission(&admin, &spec)?.id;
    // Registered after step 0 was ready: step 0 has no agent.
    let c = register_agent(&admin, id)?;
    let agent = admin.with_token(&c.token);
    let ready = |k: u64| {
        reader
            .step(id, k)?
            .ok_or_else(|| anyhow::anyhow!("step {k} was not ready within the long poll"))
    };
    for k in 0..STEPS {
        let s = ready(k)?;
        assert_eq!(s.step, k);
        agent.propose(
            id,
            0,
            &Proposal {
                step: k,
                plan: None,
            },
        )?;
        let j = k + 1;
        let t = 5.0 * j as f64;
        // The heartbeat first: step j closes with the reading, and has this battery.
        agent.heartbeat(
            id,
            0,
            &Telemetry {
                time_s: t,
                position: position(j),
                velocity: [2.0, 0.0],
                battery: battery(j),
                nominal: Vec::new(),
                controller: "scripted".into(),
                commits: 0,
                holds: k + 1,
                switch_time_s: None,
            },
        )?;
        if j == REFUSED_AT {
            let r = agent.post_measurements(id, &batch(None, 999, f64::MAX, position(j)));
            assert_eq!(
                r.as_ref().err().and_then(ClientError::status),
                Some(StatusCode::UNPROCESSABLE_ENTITY),
                "{r:?}"
            );
        }
        agent.post_measurements(id, &batch(Some(j), j, t, position(j)))?;
    }
    let last = ready(STEPS)?;
    assert_eq!(last.step, STEPS);

    // Every archived step, in order; the agent at each with what it had at that step.
    let series = reader.agent_series(id, None, None)?;
    let steps: Vec<u64> = series.iter().map(|s| s.step).collect();
    assert_eq!(steps, (0..=STEPS).collect::<Vec<_>>());
    assert!(series[0].agents.is_empty(), "{:?}", series[0]);
    for s in &series[1..] {
        let j = s.step;
        assert_eq!(s.time_s, 5.0 * j as f64);
        assert_eq!(s.agents.len(), 1, "step {j}: {:?}", s.agents);
        let a = &s.agents[0];
        assert_eq!(a.agent, 0);
        assert_eq!(a.position, Some(position(j)), "step {j}");
        let b = a.battery.unwrap_or(f64::NAN);
        assert!((b - battery(j)).abs() < 1e-6, "step {j}: battery {b}");
        assert_eq!(serde_json::to_value(a.status)?, json!("active"), "step {j}");
        // One hold and one reading a step; the refused reading counts from the step it was
        // refused in.
        assert_eq!((a.commits, a.holds, a.readings), (0, j, j), "step {j}");
        let refused = u64::from(j >= REFUSED_AT);
        assert_eq!(
            (a.readings_refused, a.readings_late),
            (refused, 0),
            "step {j}"
        );
    }

    // Bounds.
    let some = reader.agent_series(id, Some(2), Some(3))?;
    assert_eq!(some.iter().map(|s| s.step).collect::<Vec<_>>(), vec![2, 3]);
    assert_eq!(some[..], series[2..=3]);
    let tail = reader.agent_series(id, Some(STEPS), None)?;
    assert_eq!(tail[..], series[STEPS as usize..]);

    // The CSV: a header and one row per (step, agent).
    let url = format!("/api/missions/{id}");
    let r = reader.raw(Method::GET, &format!("{url}/agents/series.csv"), None, None)?;
    assert_eq!(r.status.as_u16(), 200);
    assert!(
        r.header("content-type")
            .is_some_and(|v| v.starts_with("text/csv")),
        "{:?}",
        r.headers
    );
    assert_eq!(r.text(), reader.agent_series_csv(id, None, None)?);
    let csv = r.text();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some(
            "step,time_s,agent,x_m,y_m,battery,state,commits,holds,readings,readings_refused,readings_late"
        )
    );
    let rows: Vec<Vec<String>> = lines
        .map(|l| l.split(',').map(str::to_owned).collect())
        .collect();
    assert_eq!(rows.len(), STEPS as usize, "{csv}");
    for (row, j) in rows.iter().zip(1..) {
        let [x, y] = position(j);
        let refused = u64::from(j >= REFUSED_AT);
        let want = [
            j.to_string(),
            (5.0 * j as f64).to_string(),
            "0".into(),
            x.to_string(),
            y.to_string(),
        ];
        assert_eq!(row[..5], want, "{row:?}");
        let b: f64 = row[5].parse()?;
        assert!((b - battery(j)).abs() < 1e-6, "{row:?}");
        let rest = ["active", "0", &j.to_string(), &j.to_string()].map(str::to_owned);
        assert_eq!(row[6..10], rest, "{row:?}");
        assert_eq!(row[10..], [refused.to_string(), "0".into()], "{row:?}");
    }
    let csv_some = reader.agent_series_csv(id, Some(2), Some(3))?;
    assert_eq!(csv_some.lines().count(), 1 + 2, "{csv_some}");

    // Bad bounds: 400 naming the parameter, on both routes.
    for route in ["agents/series", "agents/series.csv"] {
        for (query, name) in [
            ("from=5&to=2", "from"),
            ("from=abc", "from"),
            ("to=-1", "to"),
            ("from=1.5", "from"),
            ("until=3", "until"),
        ] {
            let e = reader
                .get_bytes(&format!("{url}/{route}?{query}"))
                .expect_err("a bad bound is refused");
            assert_eq!(
                e.status(),
                Some(StatusCode::BAD_REQUEST),
                "{route}?{query}: {e}"
            );
            let body = e.error_body().expect("the JSON error body");
            let named = body.field.as_deref() == Some(name) || body.error.contains(name);
            assert!(named, "{route}?{query} does not name {name}: {e}");
        }
    }
    let e = reader
        .agent_series(id, Some(5), Some(2))
        .expect_err("from > to is refused");
    assert_eq!(
        e.error_body().and_then(|b| b.field.as_deref()),
        Some("from"),
        "{e}"
    );
    let e = reader
        .agent_series(999_999, None, None)
        .expect_err("no such mission");
    assert_eq!(e.status(), Some(StatusCode::NOT_FOUND), "{e}");
    Ok(())
}
