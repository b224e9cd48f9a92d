//! No work before authentication, and long-lived requests are bounded.
//!
//! - An agent route checks the token from the headers before it reads or parses the body: a body
//!   that is not even JSON, sent without a token or with a wrong one, is a 401 or 403 (it was a 400
//!   after parsing it), answered without the server reading 15 MiB of it.
//! - Long polls (`GET .../steps/{k}`) are bounded per client: 8 per valid token, 32 per address
//!   without one; past that 429 at once, while the client's other requests go on.

use clarity_server::api::{AgentCredentials, MeasurementBatch, ReadingIn};
use clarity_sim::client::{Client, ClientError, Method};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

const ADMIN: &str = "auth-first-admin";

fn spec() -> Value {
    small_mission_spec(
        "auth first",
        1,
        json!({"mode": "lockstep", "deadline_s": 600.0}),
        600.0,
    )
}

fn setup(admin: &Client) -> anyhow::Result<(u64, Vec<AgentCredentials>)> {
    let m = create_mission(admin, &spec())?;
    let agents = (0..2)
        .map(|_| register_agent(admin, m.id))
        .collect::<anyhow::Result<_>>()?;
    Ok((m.id, agents))
}

#[test]
fn agent_routes_check_the_token_before_they_read_the_body() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let reader = admin.without_token();
    let (id, agents) = setup(&admin)?;
    let garbage = vec![b'x'; 15 << 20];
    let routes = [
        format!("/api/missions/{id}/measurements"),
        format!("/api/missions/{id}/agents/0/heartbeat"),
        format!("/api/missions/{id}/agents/0/proposals"),
        format!("/api/missions/{id}/truth"),
    ];
    for path in &routes {
        let put = path.ends_with("/truth");
        for (token, status) in [(None, 401), (Some("not-a-token"), 403)] {
            let method = if put { Method::PUT } else { Method::POST };
            let client = match token {
                Some(t) => reader.with_token(t),
                None => reader.clone(),
            };
            let t = Instant::now();
            let r = client.raw(method, path, Some(&garbage), Some("application/json"))?;
            let took = t.elapsed();
            let got = r.status.as_u16();
            let body: Value = r.json().unwrap_or(Value::Null);
            assert_eq!(got, status, "{path} with token {token:?}: {body}");
            println!("{path} token {token:?}: {got} in {took:?}");
        }
    }
    // Agent 1's token on agent 0's route: 403 before the body, not naming the token's owner.
    let r = reader.with_token(&agents[1].token).raw(
        Method::POST,
        &routes[1],
        Some(&garbage),
        Some("application/json"),
    )?;
    let status = r.status.as_u16();
    let body: Value = r.json()?;
    assert_eq!(status, 403, "{body}");
    let error = body["error"].as_str().unwrap_or_default();
    assert!(
        !error.contains("agent 1"),
        "names the token's owner: {error}"
    );
    Ok(())
}

/// `n` concurrent `GET .../steps/{k}` of a step that will not be ready, with `token`; the statuses
/// (0 for a request still waiting when the client gave up after 3 s).
fn long_polls(url: &str, id: u64, token: Option<&str>, n: usize) -> anyhow::Result<Vec<u16>> {
    let threads: Vec<_> = (0..n)
        .map(|_| {
            let (url, token) = (url.to_string(), token.map(str::to_string));
            std::thread::spawn(move || -> anyhow::Result<u16> {
                let mut client = Client::builder(&url).timeout(Duration::from_secs(3));
                if let Some(t) = &token {
                    client = client.token(t);
                }
                Ok(match client.build()?.step(id, 5) {
                    Ok(Some(_)) => 200,
                    Ok(None) => 204,
                    Err(ClientError::Refused(r)) => r.status.as_u16(),
                    Err(e) if e.is_timeout() => 0,
                    Err(e) => return Err(e.into()),
                })
            })
        })
        .collect();
    threads
        .into_iter()
        .map(|t| t.join().map_err(|_| anyhow::anyhow!("a client panicked"))?)
        .collect()
}

#[test]
fn long_polls_are_bounded_per_client() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let (id, agents) = setup(&admin)?;

    // Without a token, from loopback: 32 wait, the rest are refused at once.
    let statuses = long_polls(&server.url, id, None, 40)?;
    let waiting = statuses.iter().filter(|s| **s == 0).count();
    let refused = statuses.iter().filter(|s| **s == 429).count();
    assert_eq!((waiting, refused), (32, 8), "{statuses:?}");

    // One agent's token: 8 wait, the rest are refused; meanwhile its writes go on.
    let url = server.url.clone();
    let token = agents[0].token.clone();
    let polls = std::thread::spawn(move || long_polls(&url, id, Some(&token), 10));
    std::thread::sleep(Duration::from_millis(1_000));
    let batch = MeasurementBatch {
        agent: 0,
        step: None,
        readings: vec![ReadingIn {
            agent: None,
            sequence: 0,
            time: 1.0,
            position: [100.0, 100.0],
            values: vec![0.5],
        }],
    };
    let r = admin.with_token(&agents[0].token).send_json(
        Method::POST,
        &format!("/api/missions/{id}/measurements"),
        Some(&batch),
    )?;
    assert_eq!(r.status.as_u16(), 200, "{}", r.text());
    let statuses = polls
        .join()
        .map_err(|_| anyhow::anyhow!("a client panicked"))??;
    let waiting = statuses.iter().filter(|s| **s == 0).count();
    let refused = statuses.iter().filter(|s| **s == 429).count();
    assert_eq!((waiting, refused), (8, 2), "{statuses:?}");
    // All given back: a new poll waits again.
    let statuses = long_polls(&server.url, id, Some(&agents[0].token), 1)?;
    assert_eq!(statuses, vec![0]);
    Ok(())
}
