//! The work of one step is bounded per agent and per mission, and a restore
//! survives what it cannot apply.
//!
//! - A batch that alone passes an agent's per-step limit is refused with 413, one that would pass
//!   the agent's or the mission's pending readings with 429, each naming the limit and changing
//!   nothing; up to the limits every reading is accepted, and the step that holds them all closes
//!   in seconds while queries keep answering.
//! - A database whose journal holds an entry the server cannot apply (an older server's readings
//!   past the limits, an entry that does not read) and a mission whose spec does not read: the
//!   server starts anyway, quarantines the entries (moved to the `quarantine` table with their
//!   reason), skips the unreadable mission, and serves the rest as before.

use clarity_server::api::{
    AgentCredentials, ErrorBody, MeasurementAck, MeasurementBatch, MissionView, ReadingIn,
};
use clarity_sim::client::{Client, ClientError, StatusCode};
use clarity_tests::{create_mission, register_agent, start_server_with};
use serde_json::{Value, json};
use std::path::PathBuf;
use std::time::{Duration, Instant};

const ADMIN: &str = "step-limits-admin";
const PER_AGENT: usize = 1_000;
const PER_MISSION: usize = 10_000;

/// A 16 × 12 grid, one component, an accelerated clock (step 1 closes 5 s after creation).
fn spec(clock: Value) -> Value {
    json!({
        "name": "step limits",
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
        "clock": clock,
        "duration_s": 600.0
    })
}

/// The server's clients: `admin` with the admin token.
struct Api {
    admin: Client,
}

impl Api {
    fn new(url: &str) -> anyhow::Result<Self> {
        Ok(Self {
            admin: Client::new(url)?.with_token(ADMIN),
        })
    }

    fn post(
        &self,
        id: u64,
        token: &str,
        batch: &MeasurementBatch,
    ) -> Result<MeasurementAck, ClientError> {
        self.admin.with_token(token).post_measurements(id, batch)
    }

    fn mission(&self, clock: Value) -> anyhow::Result<MissionView> {
        create_mission(&self.admin, &spec(clock))
    }

    fn agent(&self, id: u64) -> anyhow::Result<AgentCredentials> {
        register_agent(&self.admin, id)
    }
}

/// `n` readings of `agent` from sequence `first`, all at mission time 4 s (inside step 1).
fn batch(agent: u32, first: u64, n: usize) -> MeasurementBatch {
    let readings = (0..n as u64)
        .map(|i| {
            let s = first + i;
            ReadingIn {
                agent: None,
                sequence: s,
                time: 4.0,
                position: [
                    10.0 + (s % 397) as f64 * 10.0,
                    10.0 + (s / 397 % 297) as f64 * 10.0,
                ],
                values: vec![0.25],
            }
        })
        .collect();
    MeasurementBatch {
        agent,
        step: None,
        readings,
    }
}

/// The refusal's status and its JSON body.
fn refusal(r: Result<MeasurementAck, ClientError>) -> anyhow::Result<(u16, ErrorBody)> {
    match r {
        Err(ClientError::Refused(r)) => {
            let body = r
                .body
                .clone()
                .ok_or_else(|| anyhow::anyhow!("{}: not the JSON error body", r))?;
            Ok((r.status.as_u16(), body))
        }
        Err(e) => Err(e.into()),
        Ok(ack) => anyhow::bail!("accepted: {ack:?}"),
    }
}

#[test]
fn readings_past_the_per_step_limits_are_refused_naming_the_limit_and_the_rest_assimilate()
-> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let api = Api::new(&server.url)?;
    let m = api.mission(json!({"mode": "accelerated", "factor": 1.0}))?;
    let created = Instant::now();
    let id = m.id;
    let agents: Vec<AgentCredentials> = (0..11)
        .map(|_| api.agent(id))
        .collect::<anyhow::Result<_>>()?;

    // One request of the documented maximum batch, all at one time: more than a step may take.
    let (status, body) = refusal(api.post(id, &agents[0].token, &batch(0, 0, 10_000)))?;
    assert_eq!(status, 413, "{body:?}");
    assert_eq!(body.field.as_deref(), Some("readings"), "{body:?}");
    let error = body.error.as_str();
    assert!(
        error.contains(&PER_AGENT.to_string()) && error.contains("per agent per step"),
        "{error}"
    );

    // Up to the agent's limit in two requests, then one more is refused with 429.
    for (first, n) in [(0, 600), (600, 400)] {
        api.post(id, &agents[0].token, &batch(0, first, n))?;
    }
    let (status, body) = refusal(api.post(id, &agents[0].token, &batch(0, 1_000, 1)))?;
    assert_eq!(status, 429, "{body:?}");
    assert_eq!(body.field.as_deref(), Some("readings"), "{body:?}");
    assert!(body.error.contains("per agent per step"), "{body:?}");

    // Nine more agents fill the mission's limit; the eleventh is refused naming the mission's.
    for (a, c) in agents.iter().enumerate().take(10).skip(1) {
        api.post(id, &c.token, &batch(a as u32, 0, PER_AGENT))
            .map_err(|e| anyhow::anyhow!("agent {a}: {e}"))?;
    }
    let (status, body) = refusal(api.post(id, &agents[10].token, &batch(10, 0, 1)))?;
    assert_eq!(status, 429, "{body:?}");
    assert!(
        body.error
            .contains(&format!("limit of {PER_MISSION} readings per step")),
        "{body:?}"
    );

    // The refusals changed nothing: exactly the accepted readings are counted.
    let views = api.admin.agents(id)?;
    let counts: Vec<u64> = views.iter().map(|v| v.readings).collect();
    let mut expected = vec![PER_AGENT as u64; 10];
    expected.push(0);
    assert_eq!(counts, expected);

    // Step 1 holds all 10,000 readings at one time: it closes at 5 s and is assimilated in
    // bounded blocks within seconds, while a point query answers throughout.
    let until = created + Duration::from_secs(60);
    loop {
        let t = Instant::now();
        let _ = api.admin.point(id, 2000.0, 1500.0, None)?;
        assert!(
            t.elapsed() < Duration::from_secs(5),
            "a point query took {:?}",
            t.elapsed()
        );
        let v = api.admin.mission(id)?;
        if v.step >= 1 {
            break;
        }
        anyhow::ensure!(Instant::now() < until, "step 1 was not assimilated in 60 s");
        std::thread::sleep(Duration::from_millis(200));
    }
    let metrics = api.admin.without_token().metrics()?;
    assert!(
        metrics.contains(&format!(
            "clarity_measurements_total{{mission=\"{id}\"}} {PER_MISSION}"
        )),
        "{metrics}"
    );
    let filter_s = metrics
        .lines()
        .find_map(|l| {
            l.strip_prefix(&format!(
                "clarity_assimilation_seconds_sum{{mission=\"{id}\"}} "
            ))
        })
        .and_then(|v| v.parse::<f64>().ok());
    println!("step 1 with {PER_MISSION} readings at one time: filter {filter_s:?} s");
    Ok(())
}

fn temp_db(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!(
        "clarity-step-limits-{tag}-{}-{}.sqlite",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ))
}

fn remove_db(db: &std::path::Path) {
    for suffix in ["", "-wal", "-shm"] {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        let _ = std::fs::remove_file(p);
    }
}

#[test]
fn a_restore_quarantines_entries_it_cannot_apply_and_skips_missions_it_cannot_read()
-> anyhow::Result<()> {
    let db = temp_db("restore");
    let db_arg = db.display().to_string();
    let args = [
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--db",
        &db_arg,
    ];
    let lockstep = json!({"mode": "lockstep", "deadline_s": 600.0});
    let mut server = start_server_with(&args)?;
    let api = Api::new(&server.url)?;
    let m = api.mission(lockstep.clone())?;
    let c = api.agent(m.id)?;
    api.post(m.id, &c.token, &batch(0, 0, 5))?;
    let clarity = format!("/api/missions/{}/maps/clarity", m.id);
    let before = api.admin.without_token().get_bytes(&clarity)?;
    server.stop(Duration::from_secs(10))?;

    // What an older server journaled: 20,000 readings in one step, and an entry that does not
    // read; and a mission whose spec does not read.
    {
        let conn = rusqlite::Connection::open(&db)?;
        let next: i64 = conn.query_row(
            "SELECT next_seq FROM missions WHERE id = ?1",
            [m.id as i64],
            |r| r.get(0),
        )?;
        let readings: Vec<Value> = (0..20_000u64)
            .map(|s| {
                json!({"agent": 0, "sequence": 100 + s, "time": 4.0,
                       "position": [1000.0, 1000.0], "values": [0.5]})
            })
            .collect();
        let huge = json!({"change": "readings", "agent": 0, "step": null,
                          "readings": readings, "duplicates": 0});
        conn.execute(
            "INSERT INTO journal (mission, seq, change) VALUES (?1, ?2, ?3)",
            rusqlite::params![m.id as i64, next, huge.to_string()],
        )?;
        conn.execute(
            "INSERT INTO journal (mission, seq, change) VALUES (?1, ?2, ?3)",
            rusqlite::params![m.id as i64, next + 1, "{\"change\": \"no such change\"}"],
        )?;
        conn.execute(
            "UPDATE missions SET next_seq = ?2 WHERE id = ?1",
            rusqlite::params![m.id as i64, next + 2],
        )?;
        conn.execute(
            "INSERT INTO missions (id, spec, next_seq) VALUES (?1, 'not a spec', 0)",
            [m.id as i64 + 1],
        )?;
    }

    let started = Instant::now();
    let mut server = start_server_with(&args)?;
    assert!(
        started.elapsed() < Duration::from_secs(30),
        "the restore took {:?}",
        started.elapsed()
    );
    let api = Api::new(&server.url)?;
    let v = api.admin.mission(m.id)?;
    assert_eq!(v.error, None);
    let views = api.admin.agents(m.id)?;
    assert_eq!(
        views[0].readings, 5,
        "the quarantined readings are not counted"
    );
    let after = api.admin.without_token().get_bytes(&clarity)?;
    assert_eq!(after, before, "the maps are those before the restart");
    let skipped = api.admin.mission(m.id + 1).expect_err("skipped");
    assert_eq!(skipped.status(), Some(StatusCode::NOT_FOUND), "{skipped}");
    // A new mission does not take the skipped one's id.
    let fresh = api.mission(lockstep)?;
    assert!(fresh.id > m.id + 1, "new mission {}", fresh.id);
    // The agent goes on where it was.
    api.post(m.id, &c.token, &batch(0, 5, 5))?;
    server.stop(Duration::from_secs(10))?;

    let conn = rusqlite::Connection::open(&db)?;
    let mut stmt = conn.prepare("SELECT seq, reason FROM quarantine WHERE mission = ?1")?;
    let quarantined: Vec<(i64, String)> = stmt
        .query_map([m.id as i64], |r| Ok((r.get(0)?, r.get(1)?)))?
        .collect::<Result<_, _>>()?;
    assert_eq!(quarantined.len(), 2, "{quarantined:?}");
    assert!(
        quarantined[0].1.contains("per agent per step"),
        "{quarantined:?}"
    );
    assert!(
        quarantined[1].1.contains("does not read"),
        "{quarantined:?}"
    );
    let left: i64 = conn.query_row(
        "SELECT COUNT(*) FROM journal WHERE mission = ?1 AND seq IN (SELECT seq FROM quarantine WHERE mission = ?1)",
        [m.id as i64],
        |r| r.get(0),
    )?;
    assert_eq!(left, 0, "quarantined entries leave the journal");
    drop(stmt);
    drop(conn);
    remove_db(&db);
    Ok(())
}
