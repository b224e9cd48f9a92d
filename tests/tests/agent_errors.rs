//! `clarity-agent` flies a simulated mission of one component (its drone measures the east wind,
//! and the truth it posts is that component), and reports a refusal of its reading as the server
//! gave it: a mission of three components cannot take the simulated drone's two wind values, and
//! the agent stops with the server's 422 instead of logging "reading dropped" step after step.

use clarity_server::api::MissionView;
use clarity_sim::client::Client;
use clarity_sim::launch::sibling_binary;
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::json;
use std::io::Read;
use std::process::{Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

const ADMIN: &str = "agent-errors-admin";

/// A 100 s simulated thesis mission with `components` field components.
fn spec(components: usize) -> serde_json::Value {
    let mut spec = small_mission_spec(
        &format!("{components} components"),
        components,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        100.0,
    );
    spec["source"] = json!({"scenario": "thesis", "seed": 1});
    spec
}

/// Creates the mission, registers one agent and runs `clarity-agent` for it until it stops (at
/// most 90 s): the mission, its exit status and its log.
fn fly(
    admin: &Client,
    components: usize,
) -> anyhow::Result<(MissionView, Option<ExitStatus>, String)> {
    let url = admin.base();
    let m = create_mission(admin, &spec(components))?;
    let c = register_agent(admin, m.id)?;
    let mut agent = Command::new(sibling_binary("clarity-agent")?)
        .args(["--server", url, "--mission", &m.id.to_string()])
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
    Ok((m, status, log))
}

#[test]
fn the_agent_flies_a_one_component_mission_to_the_end() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let (m, status, log) = fly(&admin, 1)?;
    let status = status.ok_or_else(|| anyhow::anyhow!("the agent did not stop: {log}"))?;
    assert!(status.success(), "{log}");
    assert!(!log.contains("reading dropped"), "{log}");
    let agents = admin.agents(m.id)?;
    // 20 steps of 5 s, one reading each, none refused.
    assert_eq!((agents[0].readings, agents[0].readings_refused), (20, 0));
    // The truth it posted has the mission's one component: every step after the first is scored.
    let history = admin.history(m.id)?;
    let last = history
        .last()
        .ok_or_else(|| anyhow::anyhow!("no history"))?;
    assert!(last.rmse.is_some_and(f64::is_finite), "{history:?}");
    Ok(())
}

#[test]
fn the_agent_reports_the_servers_refusal_of_its_reading_as_it_is() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let (_, status, log) = fly(&server.admin()?, 3)?;
    assert!(!log.contains("reading dropped"), "{log}");
    let status = status.ok_or_else(|| anyhow::anyhow!("the agent did not stop: {log}"))?;
    assert!(!status.success(), "{log}");
    assert!(log.contains("422") && log.contains("expected 3"), "{log}");
    Ok(())
}
