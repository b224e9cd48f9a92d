//! Crash durability: agents stream measurements into a real server, the server is killed with
//! SIGKILL at random moments and restarted on the same database and port, and every time
//! - the maps it serves after the restart equal, bit for bit, the ones it served just before the
//!   kill (the restart replays the journal: same readings, same order, same numbers), and
//! - at the end of each mission every agent's readings are all there: one per step it flew, none
//!   lost, none twice (an acknowledged reading that was not durable would be missing, because the
//!   agent never sends it again).
//!
//! And the counts of refused readings (`AgentView.readings_refused`, `readings_late`) survive a
//! kill: a refused request writes nothing, the counts go into the journal with the next step close
//! (before, they started again from zero at every restart).

use clarity_server::api::{
    AgentStatus, ClockSpec, MeasurementAck, MeasurementBatch, MissionStatus, Proposal, ReadingIn,
};
use clarity_sim::client::{Client, ClientError, MapKind, StatusCode};
use clarity_sim::launch::ServerProcess;
use clarity_tests::{
    create_mission, register_agent, small_mission_spec, small_scenario, spawn_agent,
    start_server_with,
};
use serde_json::json;
use std::path::Path;
use std::process::Child;
use std::time::{Duration, Instant};

const ADMIN: &str = "durability-test-admin-token";

fn start(db: &Path, bind: &str) -> anyhow::Result<ServerProcess> {
    let db = db.display().to_string();
    start_server_with(&["--bind", bind, "--db", &db, "--admin-token", ADMIN])
}

/// A small deterministic generator (the test needs no cryptographic randomness).
struct Lcg(u64);
impl Lcg {
    fn below(&mut self, n: u64) -> u64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 33) % n
    }
}

/// A mission with two agent processes of its own: not launched by the server (its fleet dies with
/// it) but started here, so they outlive every kill and reconnect by themselves.
fn launch(admin: &Client, url: &str, steps: u64, agents: &mut Vec<Child>) -> anyhow::Result<u64> {
    let scenario = small_scenario(steps as f64 * 5.0, false)?;
    let clock = ClockSpec::Lockstep { deadline_s: 30.0 };
    let m = admin.create_mission(&scenario, 11, 50.0, clock)?;
    for _ in 0..2 {
        let c = register_agent(admin, m.id)?;
        agents.push(spawn_agent(
            url,
            m.id,
            c.agent,
            &c.token,
            &["--fleet-size", "2"],
        )?);
    }
    Ok(m.id)
}

/// A folder of the test's own, removed when the test ends, passed or failed (the server is killed,
/// so it cannot remove its database itself).
struct TempDir(std::path::PathBuf);

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn kill_and_restart(kills: usize) -> anyhow::Result<()> {
    let dir = TempDir(
        std::env::temp_dir().join(format!("clarity-durability-{}-{kills}", std::process::id())),
    );
    let _ = std::fs::remove_dir_all(&dir.0);
    std::fs::create_dir_all(&dir.0)?;
    let db = dir.0.join("missions.sqlite");
    let mut server = start(&db, "127.0.0.1:0")?;
    let bind = server.url.trim_start_matches("http://").to_string();
    let mut admin = server.admin()?;
    let steps = 400;
    let url = server.url.clone();
    let mut agents = Vec::new();
    let mut mission = launch(&admin, &url, steps, &mut agents)?;
    let mut rng = Lcg(2026);
    let (mut done, mut checked_missions, mut compared) = (0, 0, 0);
    while done < kills {
        std::thread::sleep(Duration::from_millis(50 + rng.below(350)));
        // The maps just before the kill.
        let before = admin.map(mission, MapKind::Clarity, None)?;
        // The same step's mean (the mission may have moved on since).
        let before_u = admin.map(mission, MapKind::Mean(0), Some(before.step))?;
        server.kill()?;
        done += 1;
        server = start(&db, &bind)?;
        admin = server.admin()?;
        let k = before.step;
        let after = admin.map(mission, MapKind::Clarity, Some(k))?;
        let after_u = admin.map(mission, MapKind::Mean(0), Some(k))?;
        assert_eq!(
            after.step, k,
            "kill {done}: step {k} is not served after the restart"
        );
        let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(
            bits(&after.values),
            bits(&before.values),
            "kill {done}: clarity at step {k}"
        );
        assert_eq!(
            bits(&after_u.values),
            bits(&before_u.values),
            "kill {done}: mean at step {k}"
        );
        compared += 1;
        let view = admin.mission(mission)?;
        if view.status == MissionStatus::Finished {
            check_readings(&admin, mission, steps)?;
            checked_missions += 1;
            mission = launch(&admin, &url, steps, &mut agents)?;
        }
    }
    // Let the last mission finish, then check it too.
    admin.wait_finished(mission, Duration::from_secs(300))?;
    check_readings(&admin, mission, steps)?;
    checked_missions += 1;
    eprintln!(
        "{done} kills survived: maps equal across {compared} restarts, readings complete in {checked_missions} missions"
    );
    for mut a in agents {
        let status = a.wait()?;
        assert!(status.success(), "an agent process failed: {status}");
    }
    server.stop(Duration::from_secs(10))?;
    Ok(())
}

/// Every agent flew every step: its readings are exactly sequences 1..=steps.
fn check_readings(admin: &Client, mission: u64, steps: u64) -> anyhow::Result<()> {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let agents = admin.agents(mission)?;
        if agents.iter().all(|a| a.status == AgentStatus::Finished) {
            for a in &agents {
                assert_eq!(
                    a.readings, steps,
                    "mission {mission} agent {}: {} readings of {steps} steps",
                    a.agent, a.readings
                );
            }
            return Ok(());
        }
        anyhow::ensure!(
            Instant::now() < until,
            "mission {mission}: agents not finished: {agents:?}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

#[test]
fn twenty_kills_lose_no_acknowledged_measurement() -> anyhow::Result<()> {
    kill_and_restart(20)
}

#[test]
#[ignore = "long: 100 kills (cargo test -p clarity-tests --test durability -- --ignored)"]
fn a_hundred_kills_lose_no_acknowledged_measurement() -> anyhow::Result<()> {
    kill_and_restart(100)
}

/// Readings refused in steps 1 and 2 (too late, outside the domain) and one accepted late (within
/// the horizon), each step then closed: after a SIGKILL and a restart on the same database the
/// agent's refusal counts are the same, and so is step 2's clarity (the late reading re-filtered).
#[test]
fn refusal_counts_survive_a_kill() -> anyhow::Result<()> {
    let dir = TempDir(std::env::temp_dir().join(format!(
        "clarity-durability-{}-refusals",
        std::process::id()
    )));
    let _ = std::fs::remove_dir_all(&dir.0);
    std::fs::create_dir_all(&dir.0)?;
    let db = dir.0.join("missions.sqlite");
    let mut server = start(&db, "127.0.0.1:0")?;
    let bind = server.url.trim_start_matches("http://").to_string();
    let mut spec = small_mission_spec(
        "refusal counts",
        1,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        100.0,
    );
    spec["grid"] = json!({"dx_m": 500.0, "dy_m": 500.0});
    spec["safety"]["separation_m"] = json!(10.0);
    let admin = server.admin()?;
    let m = create_mission(&admin, &spec)?;
    let c = register_agent(&admin, m.id)?;
    // The restarted server has the same address: the clients go on with it.
    let reader = admin.without_token();
    let agent = admin.with_token(&c.token);
    let post = |step: Option<u64>, readings: Vec<ReadingIn>| {
        agent.post_measurements(
            m.id,
            &MeasurementBatch {
                agent: 0,
                step,
                readings,
            },
        )
    };
    let status = |r: Result<MeasurementAck, ClientError>| r.err().and_then(|e| e.status());
    let reading = |sequence: u64, time: f64, x: f64| ReadingIn {
        agent: None,
        sequence,
        time,
        position: [x, 1000.0],
        values: vec![0.5],
    };
    let counts = || -> anyhow::Result<(u64, u64)> {
        let agents = reader.agents(m.id)?;
        Ok((agents[0].readings_refused, agents[0].readings_late))
    };
    for k in 0..2u64 {
        let s = reader.mission(m.id)?;
        anyhow::ensure!(s.step == k, "step {} ready, expected {k}", s.step);
        agent.propose(
            m.id,
            0,
            &Proposal {
                step: k,
                plan: None,
            },
        )?;
        let t = 5.0 * k as f64;
        // Too late: at the horizon (mission time 0 until step 8 closes). Then outside the domain.
        let late = vec![reading(100 + k, 0.0, 1000.0), reading(200 + k, 0.0, 1000.0)];
        assert_eq!(
            status(post(None, late)),
            Some(StatusCode::UNPROCESSABLE_ENTITY)
        );
        let outside = vec![reading(300 + k, t + 1.0, -5.0)];
        assert_eq!(
            status(post(None, outside)),
            Some(StatusCode::UNPROCESSABLE_ENTITY)
        );
        if k == 1 {
            // Late but after the horizon: accepted, assimilated at its own time (2.5 s) with step 2.
            post(None, vec![reading(400, 2.5, 1500.0)])?;
        }
        // The step's one reading closes it.
        post(Some(k + 1), vec![reading(k + 1, t + 5.0, 1000.0)])?;
        let s = reader
            .step(m.id, k + 1)?
            .ok_or_else(|| anyhow::anyhow!("step {} was not ready", k + 1))?;
        assert_eq!(s.step, k + 1);
    }
    let before = counts()?;
    assert_eq!(before, (6, 4), "3 readings refused a step, 2 of them late");
    let map = || -> anyhow::Result<Vec<u64>> {
        let map = reader.map(m.id, MapKind::Clarity, Some(2))?;
        Ok(map.values.iter().map(|x| x.to_bits()).collect())
    };
    let clarity = map()?;
    server.kill()?;
    server = start(&db, &bind)?;
    // The replay re-filters the late reading the same way.
    assert_eq!(map()?, clarity, "step 2's clarity after the restart");
    assert_eq!(counts()?, before, "the refusal counts after the restart");
    let metrics = reader.metrics()?;
    let line = format!(
        "clarity_readings_refused_total{{mission=\"{}\",agent=\"0\"}} 6",
        m.id
    );
    assert!(metrics.contains(&line), "{metrics}");
    server.stop(Duration::from_secs(10))?;
    Ok(())
}
