//! The per-agent rate limit against a real `clarity-server` with a tiny budget
//! (`--agent-rate 0.2 --agent-burst 5`): an agent that floods gets 429 with `Retry-After` and the
//! JSON error body once its burst is spent, a 429 changes nothing (every kind of agent request is
//! refused while the mission's state stays byte-identical), another agent of the mission is not
//! slowed at all, reads are not limited, and the flooding agent is served again once its bucket
//! has refilled.

use clarity_server::api::{AgentCredentials, AgentView, MissionView};
use clarity_tests::start_server_with;
use reqwest::StatusCode;
use reqwest::blocking::{Client, RequestBuilder, Response};
use serde_json::{Value, json};
use std::time::Duration;

const RATE: &str = "0.2";
const BURST: usize = 5;

fn spec() -> Value {
    json!({
        "name": "rate limit",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": 4000.0, "height_m": 3000.0},
        "grid": {"dx_m": 250.0, "dy_m": 250.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 1610.0},
            "noise_std": 0.5, "components": 2
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7},
        "safety": {"separation_m": 50.0, "base": [500.0, 300.0]},
        "source": {"scenario": "thesis", "seed": 1},
        "clock": {"mode": "lockstep", "deadline_s": 30.0},
        "duration_s": 600.0
    })
}

struct Api {
    http: Client,
    url: String,
    admin: String,
}

impl Api {
    fn req(&self, method: reqwest::Method, path: &str, token: &str) -> RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.url))
            .bearer_auth(token)
    }

    fn get(&self, path: &str) -> anyhow::Result<Vec<u8>> {
        let resp = self.http.get(format!("{}{path}", self.url)).send()?;
        anyhow::ensure!(resp.status().is_success(), "GET {path}: {}", resp.status());
        Ok(resp.bytes()?.to_vec())
    }

    /// What a request could change, as the server answers it.
    fn state(&self, id: u64) -> anyhow::Result<Vec<Vec<u8>>> {
        [
            format!("/api/missions/{id}"),
            format!("/api/missions/{id}/agents"),
            format!("/api/missions/{id}/maps/clarity"),
            format!("/api/missions/{id}/history"),
            "/metrics".to_string(),
        ]
        .iter()
        .map(|p| self.get(p))
        .collect()
    }
}

/// Agent `agent`'s reading number `seq` of step 1 (times in (0, 5] s).
fn measurement(agent: u32, seq: u64) -> Value {
    json!({"agent": agent, "readings": [{"sequence": seq, "time": 0.01 * (seq + 1) as f64,
           "position": [1000.0 + seq as f64, 1000.0], "values": [0.5, -0.5]}]})
}

fn telemetry(battery: f64) -> Value {
    json!({"time_s": 0.0, "position": [1000.0, 1000.0], "velocity": [0.0, 0.0],
           "battery": battery, "controller": "direct", "commits": 0, "holds": 0})
}

/// A 429 as documented: `Retry-After` in whole seconds and the JSON error body.
fn refused(resp: Response) -> anyhow::Result<u64> {
    anyhow::ensure!(
        resp.status() == StatusCode::TOO_MANY_REQUESTS,
        "expected 429, got {}",
        resp.status()
    );
    let retry: u64 = resp
        .headers()
        .get("retry-after")
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no Retry-After in whole seconds"))?;
    anyhow::ensure!(retry >= 1, "Retry-After {retry}");
    let body: Value = resp.json()?;
    anyhow::ensure!(
        body["error"]
            .as_str()
            .is_some_and(|e| e.contains("rate limit")),
        "{body}"
    );
    anyhow::ensure!(body["field"].is_null(), "{body}");
    Ok(retry)
}

#[test]
fn a_flooding_agent_is_refused_with_429_and_changes_nothing_while_others_go_on()
-> anyhow::Result<()> {
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--agent-rate",
        RATE,
        "--agent-burst",
        &BURST.to_string(),
    ])?;
    let api = Api {
        http: Client::builder().timeout(Duration::from_secs(30)).build()?,
        url: server.url.clone(),
        admin: server.admin_token.clone(),
    };
    let post = reqwest::Method::POST;
    let m: MissionView = api
        .req(post.clone(), "/api/missions", &api.admin)
        .json(&spec())
        .send()?
        .error_for_status()?
        .json()?;
    let id = m.id;
    let mut tokens = Vec::new();
    for _ in 0..2 {
        let c: AgentCredentials = api
            .req(
                post.clone(),
                &format!("/api/missions/{id}/agents"),
                &api.admin,
            )
            .json(&json!({}))
            .send()?
            .error_for_status()?
            .json()?;
        tokens.push(c.token);
    }
    let mpath = format!("/api/missions/{id}/measurements");

    // Agent 0 floods with new readings: its burst is taken, then 429.
    let mut accepted = 0u64;
    let mut seq = 0;
    let retry = loop {
        anyhow::ensure!(seq < 50, "no 429 after {seq} requests");
        let resp = api
            .req(post.clone(), &mpath, &tokens[0])
            .json(&measurement(0, seq))
            .send()?;
        seq += 1;
        if resp.status() == StatusCode::TOO_MANY_REQUESTS {
            break refused(resp)?;
        }
        anyhow::ensure!(resp.status().is_success(), "{}", resp.status());
        accepted += 1;
    };
    // The burst, and at most one more refilled while it was spent.
    anyhow::ensure!(
        (BURST as u64..=BURST as u64 + 1).contains(&accepted),
        "{accepted} requests before the first 429"
    );

    // While it is limited, every kind of agent request is refused and nothing changes.
    let before = api.state(id)?;
    let a0 = format!("/api/missions/{id}/agents/0");
    let attempts: Vec<(reqwest::Method, String, Value)> = vec![
        (post.clone(), mpath.clone(), measurement(0, 1000)),
        (post.clone(), format!("{a0}/heartbeat"), telemetry(0.5)),
        (
            post.clone(),
            format!("{a0}/proposals"),
            json!({"step": 0, "plan": null}),
        ),
        (post.clone(), format!("{a0}/rejoin"), json!({})),
        (
            reqwest::Method::PUT,
            format!("/api/missions/{id}/truth"),
            json!({"step": 0, "components": [vec![0.0; 192], vec![0.0; 192]]}),
        ),
    ];
    for (method, path, body) in &attempts {
        for _ in 0..3 {
            let resp = api
                .req(method.clone(), path, &tokens[0])
                .json(body)
                .send()?;
            refused(resp).map_err(|e| anyhow::anyhow!("{method} {path}: {e}"))?;
        }
    }
    // Reads are not limited.
    api.get(&format!("/api/missions/{id}/steps/0"))?;
    let after = api.state(id)?;
    anyhow::ensure!(before == after, "a 429 changed the mission's state");

    // Agent 1 is not slowed by agent 0's flood: its whole burst goes through.
    for s in 0..BURST as u64 {
        let resp = api
            .req(post.clone(), &mpath, &tokens[1])
            .json(&measurement(1, s))
            .send()?;
        anyhow::ensure!(resp.status().is_success(), "agent 1: {}", resp.status());
    }
    let resp = api
        .req(post.clone(), &mpath, &tokens[0])
        .json(&measurement(0, 1001))
        .send()?;
    refused(resp)?;

    // After Retry-After, agent 0 is served again.
    std::thread::sleep(Duration::from_secs(retry));
    let resp = api
        .req(post.clone(), &mpath, &tokens[0])
        .json(&measurement(0, seq))
        .send()?;
    anyhow::ensure!(
        resp.status().is_success(),
        "after Retry-After: {}",
        resp.status()
    );
    accepted += 1;

    // Exactly the answered readings were kept.
    let agents: Vec<AgentView> =
        serde_json::from_slice(&api.get(&format!("/api/missions/{id}/agents"))?)?;
    anyhow::ensure!(
        agents[0].readings == accepted,
        "agent 0 has {} readings, {accepted} answered",
        agents[0].readings
    );
    anyhow::ensure!(agents[1].readings == BURST as u64);
    Ok(())
}
