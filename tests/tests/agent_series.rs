//! The server keeps each agent's battery, state and counters at every archived step, so
//! that a page opened (or reloaded) mid-mission can draw the batteries from the start and replay
//! the fleet table of any step: `GET .../agents/series` (JSON, `?from=&to=`) and
//! `GET .../agents/series.csv` (server/docs/api.md, "Routes").
//!
//! Before: no such route (404); the batteries and counters of past steps were only in the SSE
//! events a page happened to receive.

use clarity_server::api::{FleetSeriesStep, StepState};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use reqwest::blocking::Client;
use serde_json::{Value, json};
use std::time::Duration;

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

#[test]
fn the_fleet_series_has_every_agents_battery_state_and_counters_at_each_archived_step()
-> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let http = Client::builder().timeout(Duration::from_secs(30)).build()?;
    let mut spec = small_mission_spec(
        "agent series",
        1,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        5.0 * (STEPS + 10) as f64,
    );
    spec["grid"] = json!({"dx_m": 500.0, "dy_m": 500.0});
    spec["safety"]["separation_m"] = json!(10.0);
    let m = create_mission(&http, &server.url, ADMIN, &spec)?;
    let url = format!("{}/api/missions/{}", server.url, m.id);
    // Registered after step 0 was ready: step 0 has no agent.
    let c = register_agent(&http, &url, ADMIN)?;
    for k in 0..STEPS {
        let s: StepState = http
            .get(format!("{url}/steps/{k}"))
            .send()?
            .error_for_status()?
            .json()?;
        assert_eq!(s.step, k);
        http.post(format!("{url}/agents/0/proposals"))
            .bearer_auth(&c.token)
            .json(&json!({"step": k, "plan": null}))
            .send()?
            .error_for_status()?;
        let j = k + 1;
        let t = 5.0 * j as f64;
        // The heartbeat first: step j closes with the reading, and has this battery.
        http.post(format!("{url}/agents/0/heartbeat"))
            .bearer_auth(&c.token)
            .json(&json!({
                "time_s": t, "position": position(j), "velocity": [2.0, 0.0],
                "battery": battery(j), "controller": "scripted", "commits": 0, "holds": k + 1,
            }))
            .send()?
            .error_for_status()?;
        if j == REFUSED_AT {
            let r = http
                .post(format!("{url}/measurements"))
                .bearer_auth(&c.token)
                .json(&json!({"agent": 0, "readings": [
                    {"sequence": 999, "time": f64::MAX, "position": position(j), "values": [0.5]}]}))
                .send()?;
            assert_eq!(r.status().as_u16(), 422, "{}", r.text()?);
        }
        http.post(format!("{url}/measurements"))
            .bearer_auth(&c.token)
            .json(&json!({"agent": 0, "step": j, "readings": [
                {"sequence": j, "time": t, "position": position(j), "values": [0.5]}]}))
            .send()?
            .error_for_status()?;
    }
    let last: StepState = http
        .get(format!("{url}/steps/{STEPS}"))
        .send()?
        .error_for_status()?
        .json()?;
    assert_eq!(last.step, STEPS);

    // Every archived step, in order; the agent at each with what it had at that step.
    let series: Vec<FleetSeriesStep> = http
        .get(format!("{url}/agents/series"))
        .send()?
        .error_for_status()?
        .json()?;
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
    let some: Vec<FleetSeriesStep> = http
        .get(format!("{url}/agents/series?from=2&to=3"))
        .send()?
        .error_for_status()?
        .json()?;
    assert_eq!(some.iter().map(|s| s.step).collect::<Vec<_>>(), vec![2, 3]);
    assert_eq!(some[..], series[2..=3]);
    let tail: Vec<FleetSeriesStep> = http
        .get(format!("{url}/agents/series?from={STEPS}"))
        .send()?
        .error_for_status()?
        .json()?;
    assert_eq!(tail[..], series[STEPS as usize..]);

    // The CSV: a header and one row per (step, agent).
    let r = http.get(format!("{url}/agents/series.csv")).send()?;
    assert_eq!(r.status().as_u16(), 200);
    assert!(
        r.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .is_some_and(|v| v.starts_with("text/csv")),
        "{:?}",
        r.headers()
    );
    let csv = r.text()?;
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
    let csv_some = http
        .get(format!("{url}/agents/series.csv?from=2&to=3"))
        .send()?
        .error_for_status()?
        .text()?;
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
            let r = http.get(format!("{url}/{route}?{query}")).send()?;
            let status = r.status().as_u16();
            let body: Value = r.json()?;
            assert_eq!(status, 400, "{route}?{query}: {body}");
            let named =
                body["field"] == name || body["error"].as_str().is_some_and(|e| e.contains(name));
            assert!(named, "{route}?{query} does not name {name}: {body}");
        }
    }
    let r: Value = http
        .get(format!("{url}/agents/series?from=5&to=2"))
        .send()?
        .json()?;
    assert_eq!(r["field"], "from", "{r}");
    let r = http
        .get(format!("{}/api/missions/999999/agents/series", server.url))
        .send()?;
    assert_eq!(r.status().as_u16(), 404);
    Ok(())
}
