//! The server's limits hold under concurrency. Each is reserved under the same
//! lock that applies the change, so requests released at the same instant cannot pass a limit
//! together: the memory budget (`--memory-budget`), the mission count (64) and the agents of a
//! mission (256, through concurrent fleet launches).

use clarity_server::api::{AgentView, MissionView};
use clarity_tests::start_server_with;
use reqwest::blocking::Client;
use serde_json::{Value, json};
use std::sync::{Arc, Barrier};
use std::time::Duration;

const ADMIN: &str = "concurrent-limits-admin";

/// A mission on a `cols` × `rows` grid of 100 m cells (one component, Matérn-1/2: the filter's
/// dense covariance is (cols·rows)² × 8 bytes, held three times: the live filter and the two
/// copies kept for late readings).
fn spec(cols: u32, rows: u32) -> Value {
    json!({
        "name": "concurrent limits",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": cols as f64 * 100.0, "height_m": rows as f64 * 100.0},
        "grid": {"dx_m": 100.0, "dy_m": 100.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 1610.0},
            "noise_std": 0.5, "components": 1
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7},
        "safety": {"separation_m": 50.0, "base": [50.0, 50.0]},
        "clock": {"mode": "lockstep", "deadline_s": 600.0},
        "duration_s": 600.0
    })
}

/// `n` copies of `request` sent from `n` threads released at once; their statuses.
fn at_once(
    n: usize,
    request: impl Fn(&Client) -> reqwest::Result<reqwest::blocking::Response> + Send + Sync + 'static,
) -> anyhow::Result<Vec<u16>> {
    let barrier = Arc::new(Barrier::new(n));
    let request = Arc::new(request);
    let threads: Vec<_> = (0..n)
        .map(|_| {
            let (barrier, request) = (barrier.clone(), request.clone());
            std::thread::spawn(move || -> anyhow::Result<u16> {
                let http = Client::builder()
                    .timeout(Duration::from_secs(120))
                    .build()?;
                barrier.wait();
                Ok(request(&http)?.status().as_u16())
            })
        })
        .collect();
    threads
        .into_iter()
        .map(|t| t.join().map_err(|_| anyhow::anyhow!("a client panicked"))?)
        .collect()
}

fn count(statuses: &[u16], status: u16) -> usize {
    statuses.iter().filter(|s| **s == status).count()
}

#[test]
fn concurrent_creates_never_pass_the_memory_budget() -> anyhow::Result<()> {
    // 1 200 points: 3 × 11.5 MB of covariance each; the budget holds one, not two.
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--memory-budget",
        "60000000",
    ])?;
    let url = format!("{}/api/missions", server.url);
    let statuses = at_once(4, move |http| {
        http.post(&url)
            .bearer_auth(ADMIN)
            .json(&spec(40, 30))
            .send()
    })?;
    assert_eq!(count(&statuses, 201), 1, "{statuses:?}");
    assert_eq!(count(&statuses, 422), 3, "{statuses:?}");
    let http = Client::new();
    let list: Vec<MissionView> = http
        .get(format!("{}/api/missions", server.url))
        .send()?
        .json()?;
    assert_eq!(list.len(), 1);
    // Deleting it gives its bytes back.
    let r = http
        .delete(format!("{}/api/missions/{}", server.url, list[0].id))
        .bearer_auth(ADMIN)
        .send()?;
    assert_eq!(r.status().as_u16(), 204);
    let r = http
        .post(format!("{}/api/missions", server.url))
        .bearer_auth(ADMIN)
        .json(&spec(40, 30))
        .send()?;
    assert_eq!(r.status().as_u16(), 201);
    Ok(())
}

#[test]
fn concurrent_creates_never_pass_the_mission_limit() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let url = format!("{}/api/missions", server.url);
    let statuses = at_once(100, move |http| {
        http.post(&url).bearer_auth(ADMIN).json(&spec(8, 6)).send()
    })?;
    assert_eq!(count(&statuses, 201), 64, "{statuses:?}");
    assert_eq!(count(&statuses, 409), 36, "{statuses:?}");
    let list: Vec<MissionView> = Client::new()
        .get(format!("{}/api/missions", server.url))
        .send()?
        .json()?;
    assert_eq!(list.len(), 64);
    Ok(())
}

#[test]
fn concurrent_fleet_launches_never_pass_the_agent_limit() -> anyhow::Result<()> {
    // The launched "agents" are /bin/true: registered, started, and gone at once.
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--agent-bin",
        "/bin/true",
    ])?;
    let http = Client::new();
    let m: MissionView = http
        .post(format!("{}/api/missions", server.url))
        .bearer_auth(ADMIN)
        .json(&spec(8, 6))
        .send()?
        .error_for_status()?
        .json()?;
    let url = format!("{}/api/missions/{}/fleet", server.url, m.id);
    let fleet = json!({"count": 64, "robot": "single_integrator", "controller": "direct",
                       "start": "from_base"});
    let statuses = at_once(5, move |http| {
        http.post(&url).bearer_auth(ADMIN).json(&fleet).send()
    })?;
    assert_eq!(count(&statuses, 201), 4, "{statuses:?}");
    assert_eq!(count(&statuses, 422), 1, "{statuses:?}");
    let agents: Vec<AgentView> = http
        .get(format!("{}/api/missions/{}/agents", server.url, m.id))
        .send()?
        .json()?;
    assert_eq!(agents.len(), 256);
    Ok(())
}
