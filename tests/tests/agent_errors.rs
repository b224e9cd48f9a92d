//! Issue 16, item 9 (last): `clarity-agent` reports a refusal of its reading as the server gave
//! it. A simulated mission of one component cannot take the simulated drone's wind readings (two
//! values): the agent stops with the server's 422 ("expected 1 values, got 2") instead of logging
//! "reading dropped ... the step closed before it arrived" step after step.
//!
//! Not done: flying such a mission (the simulated sensor measures both wind components).

use clarity_server::api::{AgentCredentials, MissionView};
use clarity_sim::launch::sibling_binary;
use clarity_tests::start_server_with;
use reqwest::blocking::Client;
use serde_json::json;
use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const ADMIN: &str = "agent-errors-admin";

#[test]
fn the_agent_reports_the_servers_refusal_of_its_reading_as_it_is() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let http = Client::builder().timeout(Duration::from_secs(30)).build()?;
    let spec = json!({
        "name": "one component",
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": 4000.0, "height_m": 3000.0},
        "grid": {"dx_m": 250.0, "dy_m": 250.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 1610.0},
            "noise_std": 0.5, "components": 1
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7},
        "safety": {"separation_m": 50.0, "base": [500.0, 300.0]},
        "source": {"scenario": "thesis", "seed": 1},
        "clock": {"mode": "lockstep", "deadline_s": 30.0},
        "duration_s": 100.0
    });
    let m: MissionView = http
        .post(format!("{}/api/missions", server.url))
        .bearer_auth(ADMIN)
        .json(&spec)
        .send()?
        .error_for_status()?
        .json()?;
    let c: AgentCredentials = http
        .post(format!("{}/api/missions/{}/agents", server.url, m.id))
        .bearer_auth(ADMIN)
        .json(&json!({}))
        .send()?
        .error_for_status()?
        .json()?;
    let mut agent = Command::new(sibling_binary("clarity-agent")?)
        .args(["--server", &server.url, "--mission", &m.id.to_string()])
        .args(["--agent", &c.agent.to_string(), "--fleet-size", "1"])
        .env("CLARITY_AGENT_TOKEN", &c.token)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()?;
    let until = Instant::now() + Duration::from_secs(90);
    let status = loop {
        if let Some(s) = agent.try_wait()? {
            break Some(s);
        }
        if Instant::now() > until {
            let _ = agent.kill();
            let _ = agent.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(100));
    };
    let mut log = String::new();
    if let Some(mut e) = agent.stderr.take() {
        e.read_to_string(&mut log)?;
    }
    assert!(!log.contains("reading dropped"), "{log}");
    let status = status.ok_or_else(|| anyhow::anyhow!("the agent did not stop: {log}"))?;
    assert!(!status.success(), "{log}");
    assert!(log.contains("422") && log.contains("expected 1"), "{log}");
    Ok(())
}
