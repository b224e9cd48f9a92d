//! Smaller checks of the server, each pinned:
//!
//! - Plans through a no-fly zone or outside the domain are refused with the reason (422).
//! - A truth cannot be overwritten with other values (409); the same one again is fine.
//! - A non-finite RMSE is `null` in the JSON history and an empty cell in the CSV (one rule).
//! - `GET steps/18446744073709551615` is 410 at once, not a 25 s long poll.
//! - A mission whose filter no longer fits `--memory-budget` at restart is skipped and reported;
//!   the server starts and serves the others.
//! - `--web` serves only regular files inside the folder: no dotfiles, no symbolic links.
//! - A server bound to `[::]` sees `::ffff:127.0.0.1` as loopback.

use clarity_server::api::{AgentCredentials, MissionView, RegisterAgent};
use clarity_sim::client::{Client, Method, RawAnswer, StatusCode};
use clarity_tests::start_server_with;
use serde::Serialize;
use serde_json::{Value, json};
use std::time::{Duration, Instant};

const ADMIN: &str = "smaller-items-admin";

fn spec(cols: u32, rows: u32) -> Value {
    json!({
        "name": "smaller items",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": cols as f64 * 250.0, "height_m": rows as f64 * 250.0},
        "grid": {"dx_m": 250.0, "dy_m": 250.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 1610.0},
            "noise_std": 0.5, "components": 2
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7},
        "safety": {"separation_m": 50.0, "base": [500.0, 300.0],
                   "no_fly": [{"kind": "circle", "center": [2000.0, 1500.0], "radius_m": 300.0}]},
        "source": {"scenario": "thesis", "seed": 1},
        "clock": {"mode": "lockstep", "deadline_s": 600.0},
        "duration_s": 600.0
    })
}

/// An answer's status and body: JSON, else its text.
fn answer(r: RawAnswer) -> (u16, Value) {
    let status = r.status.as_u16();
    (status, r.json().unwrap_or_else(|_| Value::String(r.text())))
}

/// Every request with its exact status: a client holding the admin token.
struct Api {
    admin: Client,
}

impl Api {
    fn send(
        &self,
        client: &Client,
        method: Method,
        path: &str,
        body: Option<&impl Serialize>,
    ) -> anyhow::Result<(u16, Value)> {
        Ok(answer(client.send_json(method, path, body)?))
    }

    fn mission(&self, spec: &Value) -> anyhow::Result<MissionView> {
        let (s, v) = self.send(&self.admin, Method::POST, "/api/missions", Some(spec))?;
        anyhow::ensure!(s == 201, "{s} {v}");
        Ok(serde_json::from_value(v)?)
    }

    fn agent(&self, id: u64) -> anyhow::Result<AgentCredentials> {
        let (s, v) = self.send(
            &self.admin,
            Method::POST,
            &format!("/api/missions/{id}/agents"),
            Some(&RegisterAgent::default()),
        )?;
        anyhow::ensure!(s == 201, "{s} {v}");
        Ok(serde_json::from_value(v)?)
    }
}

fn plan(positions: &[[f64; 2]]) -> Value {
    let last = positions[positions.len() - 1];
    json!({"track": {"t0": 0.0, "dt": 1.0, "positions": positions,
                     "rest": {"center": last, "radius": 5.0}},
           "tube_radius": 5.0})
}

#[test]
fn plans_are_checked_against_the_domain_and_the_no_fly_zones() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let api = Api {
        admin: server.admin()?,
    };
    let m = api.mission(&spec(16, 12))?;
    let agent = api.admin.with_token(&api.agent(m.id)?.token);
    let propose = |p: Value| {
        api.send(
            &agent,
            Method::POST,
            &format!("/api/missions/{}/agents/0/proposals", m.id),
            Some(&json!({"step": 0, "plan": p})),
        )
    };
    // Through the zone at (2000, 1500) r 300, both ends outside it.
    let (s, v) = propose(plan(&[[1500.0, 1500.0], [2500.0, 1500.0]]))?;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"]
            .as_str()
            .is_some_and(|e| e.contains("no-fly zone 0")),
        "{v}"
    );
    assert_eq!(v["field"], "plan.track.positions[1]", "{v}");
    // 10 000 km outside the domain.
    let (s, v) = propose(plan(&[[1000.0, 1000.0], [1e10, 1000.0]]))?;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("outside")),
        "{v}"
    );
    assert_eq!(v["field"], "plan.track.positions[1]", "{v}");
    // A plan around the zone is proposed as usual (lockstep: decided with the others).
    let (s, v) = propose(plan(&[[1000.0, 1000.0], [1100.0, 1000.0]]))?;
    assert_eq!(s, 200, "{v}");
    assert_eq!(v["accepted"], true, "{v}");
    Ok(())
}

#[test]
fn truths_are_not_overwritten_and_a_non_finite_rmse_has_one_form() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let api = Api {
        admin: server.admin()?,
    };
    let reader = api.admin.without_token();
    let m = api.mission(&spec(16, 12))?;
    let agent = api.admin.with_token(&api.agent(m.id)?.token);
    let truth = |v: f64| json!({"step": 0, "components": [vec![v; 192], vec![v; 192]]});
    let put = |body: Value| {
        api.send(
            &agent,
            Method::PUT,
            &format!("/api/missions/{}/truth", m.id),
            Some(&body),
        )
    };
    // Finite, but its squared error is not: the RMSE is +inf.
    assert_eq!(put(truth(1e300))?.0, 204);
    assert_eq!(put(truth(1e300))?.0, 204, "the same truth again is fine");
    let (s, v) = put(truth(0.5))?;
    assert_eq!(s, 409, "{v}");
    assert_eq!(v["field"], "components", "{v}");
    // As JSON: the RMSE is there, as null.
    let history: Vec<Value> = reader.get(&format!("/api/missions/{}/history", m.id))?;
    assert_eq!(history[0]["rmse"], Value::Null, "{:?}", history[0]);
    let csv = reader.series_csv(m.id)?;
    let row = csv.lines().nth(1).unwrap_or_default();
    assert!(row.ends_with(','), "the RMSE cell is empty: {row:?}");
    assert!(!csv.contains("inf") && !csv.contains("NaN"), "{csv}");

    // A step no mission reaches is gone at once.
    let t = Instant::now();
    let e = reader.step(m.id, u64::MAX).expect_err("gone");
    assert_eq!(e.status(), Some(StatusCode::GONE), "{e}");
    assert!(t.elapsed() < Duration::from_secs(2));
    // So is one past the mission's last (600 s of 5 s steps).
    let e = reader.step(m.id, 121).expect_err("gone");
    assert_eq!(e.status(), Some(StatusCode::GONE), "{e}");
    Ok(())
}

#[test]
fn a_mission_that_no_longer_fits_the_budget_at_restart_is_skipped_and_the_rest_served()
-> anyhow::Result<()> {
    let db = std::env::temp_dir().join(format!(
        "clarity-smaller-items-{}.sqlite",
        std::process::id()
    ));
    let db_arg = db.display().to_string();
    let start = |budget: &str| {
        start_server_with(&[
            "--bind",
            "127.0.0.1:0",
            "--admin-token",
            ADMIN,
            "--db",
            &db_arg,
            "--memory-budget",
            budget,
        ])
    };
    let mut server = start("100000000")?;
    let api = Api {
        admin: server.admin()?,
    };
    // 192 points (3 × 0.3 MB of covariance) and 1 200 points (3 × 11.5 MB).
    let small = api.mission(&spec(16, 12))?;
    let big = api.mission(&spec(40, 30))?;
    server.stop(Duration::from_secs(10))?;

    let mut server = start("2000000")?;
    let list = server.client()?.missions()?;
    let ids: Vec<u64> = list.iter().map(|m| m.id).collect();
    assert_eq!(ids, vec![small.id], "the big mission is skipped");
    server.stop(Duration::from_secs(10))?;
    // Still in the file: with the budget back, it is restored.
    let mut server = start("100000000")?;
    let list = server.client()?.missions()?;
    let ids: Vec<u64> = list.iter().map(|m| m.id).collect();
    assert_eq!(ids, vec![small.id, big.id]);
    server.stop(Duration::from_secs(10))?;
    for suffix in ["", "-wal", "-shm"] {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        let _ = std::fs::remove_file(p);
    }
    Ok(())
}

#[test]
fn the_dashboard_folder_serves_only_its_regular_files() -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("clarity-web-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("js"))?;
    std::fs::write(dir.join("index.html"), "<!doctype html><title>ok</title>")?;
    std::fs::write(dir.join("js/app.js"), "// ok")?;
    std::fs::write(dir.join(".secret"), "secret")?;
    std::fs::create_dir_all(dir.join(".git"))?;
    std::fs::write(dir.join(".git/config"), "secret")?;
    let outside = std::env::temp_dir().join(format!("clarity-web-outside-{}", std::process::id()));
    std::fs::write(&outside, "secret")?;
    std::os::unix::fs::symlink(&outside, dir.join("link.txt"))?;
    std::os::unix::fs::symlink(std::env::temp_dir(), dir.join("tmp"))?;
    let web = dir.display().to_string();
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--web", &web])?;
    let reader = server.client()?;
    let get = |path: &str| -> anyhow::Result<(u16, String)> {
        let r = reader.raw(Method::GET, path, None, None)?;
        Ok((r.status.as_u16(), r.text()))
    };
    assert_eq!(get("/")?.0, 200);
    assert_eq!(get("/index.html")?.0, 200);
    assert_eq!(get("/js/app.js")?.0, 200);
    let name = outside
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    for path in [
        "/.secret".to_string(),
        "/%2esecret".to_string(),
        "/.git/config".to_string(),
        "/link.txt".to_string(),
        format!("/tmp/{name}"),
    ] {
        let (s, body) = get(&path)?;
        assert_eq!(s, 404, "{path}: {body}");
        assert!(!body.contains("secret"), "{path}: {body}");
    }
    let _ = std::fs::remove_dir_all(&dir);
    let _ = std::fs::remove_file(&outside);
    Ok(())
}

#[test]
fn a_server_bound_to_every_ipv6_address_sees_mapped_ipv4_loopback_as_loopback() -> anyhow::Result<()>
{
    if std::net::TcpListener::bind("[::]:0").is_err() {
        eprintln!("no IPv6 here: skipped");
        return Ok(());
    }
    let server = start_server_with(&["--bind", "[::]:0", "--admin-token", ADMIN])?;
    let port = server.url.rsplit(':').next().unwrap_or("0").to_string();
    // An IPv4 client of a dual-stack socket: the server sees ::ffff:127.0.0.1.
    let r = Client::new(&format!("http://127.0.0.1:{port}"))?.raw(
        Method::GET,
        "/api/missions",
        None,
        None,
    )?;
    assert_eq!(r.status.as_u16(), 200, "{}", r.text());
    Ok(())
}
