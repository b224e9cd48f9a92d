//! The per-agent rate limit against a real `clarity-server` with a tiny budget
//! (`--agent-rate 0.2 --agent-burst 5`): an agent that floods gets 429 with `Retry-After` and the
//! JSON error body once its burst is spent, a 429 changes nothing (every kind of agent request is
//! refused while the mission's state stays byte-identical), another agent of the mission is not
//! slowed at all, reads are not limited, and the flooding agent is served again once its bucket
//! has refilled.

use clarity_server::api::{MeasurementBatch, Proposal, ReadingIn, Telemetry, TruthUpload};
use clarity_sim::client::{Client, ClientError, StatusCode};
use clarity_tests::{create_mission, register_agent, start_server_with};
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

/// What a request could change, as the server answers it.
fn state(reader: &Client, id: u64) -> anyhow::Result<Vec<Vec<u8>>> {
    [
        format!("/api/missions/{id}"),
        format!("/api/missions/{id}/agents"),
        format!("/api/missions/{id}/maps/clarity"),
        format!("/api/missions/{id}/history"),
        "/metrics".to_string(),
    ]
    .iter()
    .map(|p| Ok(reader.get_bytes(p)?))
    .collect()
}

/// Agent `agent`'s reading number `seq` of step 1 (times in (0, 5] s).
fn measurement(agent: u32, seq: u64) -> MeasurementBatch {
    MeasurementBatch {
        agent,
        step: None,
        readings: vec![ReadingIn {
            agent: None,
            sequence: seq,
            time: 0.01 * (seq + 1) as f64,
            position: [1000.0 + seq as f64, 1000.0],
            values: vec![0.5, -0.5],
        }],
    }
}

fn telemetry(battery: f64) -> Telemetry {
    Telemetry {
        time_s: 0.0,
        position: [1000.0, 1000.0],
        velocity: [0.0, 0.0],
        battery,
        nominal: Vec::new(),
        controller: "direct".into(),
        commits: 0,
        holds: 0,
        switch_time_s: None,
    }
}

/// A 429 as documented: `Retry-After` in whole seconds and the JSON error body.
fn refused<T: std::fmt::Debug>(answer: Result<T, ClientError>) -> anyhow::Result<u64> {
    let r = match answer {
        Err(ClientError::Refused(r)) => r,
        Err(e) => return Err(e.into()),
        Ok(v) => anyhow::bail!("expected 429, got a success: {v:?}"),
    };
    anyhow::ensure!(
        r.status == StatusCode::TOO_MANY_REQUESTS,
        "expected 429, got {}",
        r.status
    );
    let retry = r
        .retry_after
        .ok_or_else(|| anyhow::anyhow!("no Retry-After in whole seconds"))?;
    anyhow::ensure!(retry >= 1, "Retry-After {retry}");
    let body = r
        .body
        .as_ref()
        .ok_or_else(|| anyhow::anyhow!("not the JSON error body: {}", r.text))?;
    anyhow::ensure!(body.error.contains("rate limit"), "{}", r.text);
    anyhow::ensure!(body.field.is_none(), "{}", r.text);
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
    let admin = server.admin()?;
    let reader = admin.without_token();
    let id = create_mission(&admin, &spec())?.id;
    let mut agents = Vec::new();
    for _ in 0..2 {
        agents.push(admin.with_token(&register_agent(&admin, id)?.token));
    }

    // Agent 0 floods with new readings: its burst is taken, then 429.
    let mut accepted = 0u64;
    let mut seq = 0;
    let retry = loop {
        anyhow::ensure!(seq < 50, "no 429 after {seq} requests");
        let answer = agents[0].post_measurements(id, &measurement(0, seq));
        seq += 1;
        if answer
            .as_ref()
            .is_err_and(|e| e.status() == Some(StatusCode::TOO_MANY_REQUESTS))
        {
            break refused(answer)?;
        }
        answer?;
        accepted += 1;
    };
    // The burst, and at most one more refilled while it was spent.
    anyhow::ensure!(
        (BURST as u64..=BURST as u64 + 1).contains(&accepted),
        "{accepted} requests before the first 429"
    );

    // While it is limited, every kind of agent request is refused and nothing changes.
    let before = state(&reader, id)?;
    let a0 = &agents[0];
    type Attempt<'a> = Box<dyn Fn() -> Result<(), ClientError> + 'a>;
    let attempts: Vec<(&str, Attempt)> = vec![
        (
            "POST measurements",
            Box::new(|| a0.post_measurements(id, &measurement(0, 1000)).map(drop)),
        ),
        (
            "POST heartbeat",
            Box::new(|| a0.heartbeat(id, 0, &telemetry(0.5))),
        ),
        (
            "POST proposals",
            Box::new(|| {
                a0.propose(
                    id,
                    0,
                    &Proposal {
                        step: 0,
                        plan: None,
                    },
                )
                .map(drop)
            }),
        ),
        ("POST rejoin", Box::new(|| a0.rejoin(id, 0).map(drop))),
        (
            "PUT truth",
            Box::new(|| {
                a0.put_truth(
                    id,
                    &TruthUpload {
                        step: 0,
                        components: vec![vec![0.0; 192], vec![0.0; 192]],
                    },
                )
            }),
        ),
    ];
    for (what, attempt) in &attempts {
        for _ in 0..3 {
            refused(attempt()).map_err(|e| anyhow::anyhow!("{what}: {e}"))?;
        }
    }
    // Reads are not limited.
    let _ = reader.step(id, 0)?;
    let after = state(&reader, id)?;
    anyhow::ensure!(before == after, "a 429 changed the mission's state");

    // Agent 1 is not slowed by agent 0's flood: its whole burst goes through.
    for s in 0..BURST as u64 {
        agents[1]
            .post_measurements(id, &measurement(1, s))
            .map_err(|e| anyhow::anyhow!("agent 1: {e}"))?;
    }
    refused(agents[0].post_measurements(id, &measurement(0, 1001)))?;

    // After Retry-After, agent 0 is served again.
    std::thread::sleep(Duration::from_secs(retry));
    agents[0]
        .post_measurements(id, &measurement(0, seq))
        .map_err(|e| anyhow::anyhow!("after Retry-After: {e}"))?;
    accepted += 1;

    // Exactly the answered readings were kept.
    let views = reader.agents(id)?;
    anyhow::ensure!(
        views[0].readings == accepted,
        "agent 0 has {} readings, {accepted} answered",
        views[0].readings
    );
    anyhow::ensure!(views[1].readings == BURST as u64);
    Ok(())
}
