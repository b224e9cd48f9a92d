//! The server's limits hold under concurrency. Each is reserved under the same
//! lock that applies the change, so requests released at the same instant cannot pass a limit
//! together: the memory budget (`--memory-budget`, and `--mission-budget` for one mission), the
//! mission count (64) and the agents of a mission (256, through concurrent fleet launches).

use clarity_sim::client::{Client, ClientError, Method, RawAnswer};
use clarity_tests::{create_mission, start_server_with};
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

/// `n` copies of `request` sent from `n` threads released at once, each with a client of its own
/// holding the admin token; their statuses.
fn at_once(
    url: &str,
    n: usize,
    request: impl Fn(&Client) -> Result<RawAnswer, ClientError> + Send + Sync + 'static,
) -> anyhow::Result<Vec<u16>> {
    let barrier = Arc::new(Barrier::new(n));
    let request = Arc::new(request);
    let threads: Vec<_> = (0..n)
        .map(|_| {
            let (barrier, request, url) = (barrier.clone(), request.clone(), url.to_string());
            std::thread::spawn(move || -> anyhow::Result<u16> {
                let client = Client::builder(&url)
                    .token(ADMIN)
                    .timeout(Duration::from_secs(120))
                    .build()?;
                barrier.wait();
                Ok(request(&client)?.status.as_u16())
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
    let statuses = at_once(&server.url, 4, move |c| {
        c.send_json(Method::POST, "/api/missions", Some(&spec(40, 30)))
    })?;
    assert_eq!(count(&statuses, 201), 1, "{statuses:?}");
    assert_eq!(count(&statuses, 422), 3, "{statuses:?}");
    let admin = server.admin()?;
    let list = admin.without_token().missions()?;
    assert_eq!(list.len(), 1);
    // Deleting it gives its bytes back.
    let path = format!("/api/missions/{}", list[0].id);
    let r = admin.raw(Method::DELETE, &path, None, None)?;
    assert_eq!(r.status.as_u16(), 204, "{}", r.text());
    let r = admin.send_json(Method::POST, "/api/missions", Some(&spec(40, 30)))?;
    assert_eq!(r.status.as_u16(), 201, "{}", r.text());
    Ok(())
}

#[test]
fn the_mission_budget_refuses_what_the_total_budget_would_hold() -> anyhow::Result<()> {
    // 1 200 points need 3 × 11.5 MB; 300 points 3 × 0.7 MB.
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--mission-budget",
        "20000000",
        "--memory-budget",
        "24000000",
    ])?;
    let admin = server.admin()?;
    let r = admin.send_json(Method::POST, "/api/missions", Some(&spec(40, 30)))?;
    assert_eq!(r.status.as_u16(), 422, "{}", r.text());
    assert!(r.text().contains("\"grid\""), "{}", r.text());
    let r = admin.send_json(Method::POST, "/api/missions", Some(&spec(20, 15)))?;
    assert_eq!(r.status.as_u16(), 201, "{}", r.text());
    // The same 1 200 points in 12 tiles of 10 × 10 with no halo: 3 × 12 × 80 kB and the maps. Both
    // budgets count the tiles, not the dense filter.
    let mut tiled = spec(40, 30);
    tiled["tiles"] = json!({"nodes_x": 10, "nodes_y": 10, "halo_m": 0.0});
    let r = admin.send_json(Method::POST, "/api/missions", Some(&tiled))?;
    assert_eq!(r.status.as_u16(), 201, "{}", r.text());
    let view: Value = serde_json::from_str(&r.text())?;
    assert_eq!(view["spec"]["tiles"]["nodes_x"], 10, "{view}");
    Ok(())
}

#[test]
fn concurrent_creates_never_pass_the_mission_limit() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let statuses = at_once(&server.url, 100, move |c| {
        c.send_json(Method::POST, "/api/missions", Some(&spec(8, 6)))
    })?;
    assert_eq!(count(&statuses, 201), 64, "{statuses:?}");
    assert_eq!(count(&statuses, 409), 36, "{statuses:?}");
    let list = server.client()?.missions()?;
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
    let admin = server.admin()?;
    let m = create_mission(&admin, &spec(8, 6))?;
    let path = format!("/api/missions/{}/fleet", m.id);
    let fleet = json!({"count": 64, "robot": "single_integrator", "controller": "direct",
                       "start": "from_base"});
    let statuses = at_once(&server.url, 5, move |c| {
        c.send_json(Method::POST, &path, Some(&fleet))
    })?;
    assert_eq!(count(&statuses, 201), 4, "{statuses:?}");
    assert_eq!(count(&statuses, 422), 1, "{statuses:?}");
    let agents = admin.without_token().agents(m.id)?;
    assert_eq!(agents.len(), 256);
    Ok(())
}
