//! Credentials are kept out of sight and out of reach.
//!
//! - A launched agent gets its token in its environment (`CLARITY_AGENT_TOKEN`), never on its
//!   command line (readable by every local user in /proc).
//! - Reads without a token from loopback must name this server in `Host` (DNS rebinding:
//!   `Host: evil.example` is refused).
//! - The rate limit is keyed on the routed, decoded mission id: `/api/missions/%31/...` is mission
//!   1's and is limited like it.
//! - A refusal never says which agent owns the token presented.

use clarity_server::api::{AgentCredentials, MeasurementBatch};
use clarity_sim::client::{Client, ClientError, Method, StatusCode};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::{Value, json};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::time::{Duration, Instant};

const ADMIN: &str = "credentials-admin";

fn spec() -> Value {
    small_mission_spec(
        "credentials",
        1,
        json!({"mode": "lockstep", "deadline_s": 600.0}),
        600.0,
    )
}

fn mission(admin: &Client) -> anyhow::Result<u64> {
    Ok(create_mission(admin, &spec())?.id)
}

fn agent(admin: &Client, id: u64) -> anyhow::Result<AgentCredentials> {
    register_agent(admin, id)
}

/// One raw HTTP/1.1 request; the status code of the answer.
fn raw(url: &str, request: &str) -> anyhow::Result<u16> {
    let mut s = TcpStream::connect(url.trim_start_matches("http://"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    s.write_all(request.as_bytes())?;
    let mut answer = String::new();
    s.read_to_string(&mut answer)?;
    answer
        .split(' ')
        .nth(1)
        .and_then(|c| c.parse().ok())
        .ok_or_else(|| anyhow::anyhow!("no status in {answer:?}"))
}

#[test]
fn launched_agents_get_their_token_in_the_environment_not_on_the_command_line() -> anyhow::Result<()>
{
    let dir = std::env::temp_dir().join(format!("clarity-credentials-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    // A stand-in agent binary that records its arguments and its environment.
    let bin: PathBuf = dir.join("agent.sh");
    std::fs::write(
        &bin,
        format!(
            "#!/bin/sh\necho \"$@\" > {0}/args.$$\nenv > {0}/env.$$\n",
            dir.display()
        ),
    )?;
    std::fs::set_permissions(&bin, std::os::unix::fs::PermissionsExt::from_mode(0o700))?;
    let bin_arg = bin.display().to_string();
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--agent-bin",
        &bin_arg,
    ])?;
    let admin = server.admin()?;
    let id = mission(&admin)?;
    let r = admin.send_json(
        Method::POST,
        &format!("/api/missions/{id}/fleet"),
        Some(
            &json!({"count": 2, "robot": "single_integrator", "controller": "direct",
                     "start": "from_base"}),
        ),
    )?;
    assert_eq!(r.status.as_u16(), 201, "{}", r.text());
    // Both processes wrote their files.
    let until = Instant::now() + Duration::from_secs(10);
    // Each file is named for the process that wrote it; sorting by that name pairs a
    // process's arguments with its environment (directory order pairs nothing).
    let files = |prefix: &str| -> anyhow::Result<Vec<String>> {
        let mut named = Vec::new();
        for e in std::fs::read_dir(&dir)? {
            let e = e?;
            let name = e.file_name().to_string_lossy().into_owned();
            if let Some(pid) = name.strip_prefix(prefix) {
                named.push((pid.to_string(), std::fs::read_to_string(e.path())?));
            }
        }
        named.sort();
        Ok(named.into_iter().map(|(_, text)| text).collect())
    };
    while (files("args.")?.len() < 2 || files("env.")?.len() < 2) && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(50));
    }
    std::thread::sleep(Duration::from_millis(200));
    let args = files("args.")?;
    let envs = files("env.")?;
    assert_eq!((args.len(), envs.len()), (2, 2));
    let mut tokens = Vec::new();
    for env in &envs {
        let token = env
            .lines()
            .find_map(|l| l.strip_prefix("CLARITY_AGENT_TOKEN="))
            .ok_or_else(|| anyhow::anyhow!("no CLARITY_AGENT_TOKEN in the environment"))?;
        tokens.push(token.to_string());
    }
    for a in &args {
        assert!(!a.contains("--token"), "{a}");
        for t in &tokens {
            assert!(
                !a.contains(t.as_str()),
                "the token is on the command line: {a}"
            );
        }
    }
    // The tokens handed over are the agents' own.
    for (i, t) in tokens.iter().enumerate() {
        let agent: u32 = args
            .iter()
            .zip(&envs)
            .find(|(_, e)| e.contains(t.as_str()))
            .and_then(|(a, _)| {
                let words: Vec<&str> = a.split_whitespace().collect();
                let at = words.iter().position(|w| *w == "--agent")?;
                words.get(at + 1)?.parse().ok()
            })
            .ok_or_else(|| anyhow::anyhow!("token {i}: no --agent"))?;
        let r = admin.with_token(t).raw(
            Method::POST,
            &format!("/api/missions/{id}/agents/{agent}/rejoin"),
            None,
            None,
        )?;
        assert_eq!(r.status.as_u16(), 200, "agent {agent}: {}", r.text());
    }
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[test]
fn loopback_reads_without_a_token_must_name_this_server() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let id = mission(&server.admin()?)?;
    let port = server.url.rsplit(':').next().unwrap_or("0").to_string();
    let get = |host: &str| {
        raw(
            &server.url,
            &format!(
                "GET /api/missions/{id}/maps/clarity HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
            ),
        )
    };
    assert_eq!(get("evil.example")?, 403);
    assert_eq!(get(&format!("evil.example:{port}"))?, 403);
    assert_eq!(get(&format!("localhost.evil.example:{port}"))?, 403);
    assert_eq!(get(&format!("localhost:{port}"))?, 200);
    assert_eq!(get(&format!("127.0.0.1:{port}"))?, 200);
    // With a token the Host does not matter (a browser page of another site has none).
    let status = raw(
        &server.url,
        &format!(
            "GET /api/missions/{id}/maps/clarity HTTP/1.1\r\nHost: evil.example\r\n\
             Authorization: Bearer {ADMIN}\r\nConnection: close\r\n\r\n"
        ),
    )?;
    assert_eq!(status, 200);
    Ok(())
}

#[test]
fn the_rate_limit_applies_to_the_decoded_mission_id() -> anyhow::Result<()> {
    let server = start_server_with(&[
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--agent-rate",
        "0.2",
        "--agent-burst",
        "5",
    ])?;
    let admin = server.admin()?;
    let id = mission(&admin)?;
    assert_eq!(id, 1);
    let c = agent(&admin, id)?;
    let mut statuses = Vec::new();
    for _ in 0..8 {
        statuses.push(raw(
            &server.url,
            &format!(
                "POST /api/missions/%31/agents/0/rejoin HTTP/1.1\r\nHost: 127.0.0.1\r\n\
                 Authorization: Bearer {}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n",
                c.token
            ),
        )?);
    }
    assert_eq!(&statuses[..5], &[200; 5], "{statuses:?}");
    assert_eq!(&statuses[5..], &[429; 3], "{statuses:?}");
    Ok(())
}

#[test]
fn a_refusal_never_names_the_owner_of_the_token() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let id = mission(&admin)?;
    let _zero = agent(&admin, id)?;
    let one = admin.with_token(&agent(&admin, id)?.token);
    let empty = MeasurementBatch {
        agent: 0,
        step: None,
        readings: Vec::new(),
    };
    let answers: [ClientError; 2] = [
        one.post_measurements(id, &empty)
            .expect_err("another agent's measurements"),
        one.rejoin(id, 0).expect_err("another agent's rejoin"),
    ];
    for e in answers {
        assert_eq!(e.status(), Some(StatusCode::FORBIDDEN), "{e}");
        let body = e
            .error_body()
            .ok_or_else(|| anyhow::anyhow!("not the JSON error body: {e}"))?;
        let error = body.error.as_str();
        assert!(
            !error.contains("agent 1") && !error.contains("agent 1's"),
            "{error}"
        );
    }
    Ok(())
}
