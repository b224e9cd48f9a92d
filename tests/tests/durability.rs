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
    AgentCredentials, AgentStatus, AgentView, ClockSpec, MapView, MissionStatus, MissionView,
};
use clarity_sim::launch::{AdminClient, ServerProcess};
use clarity_tests::{
    create_mission, register_agent, small_mission_spec, small_scenario, spawn_agent,
    start_server_with,
};
use reqwest::blocking::Client;
use serde_json::{Value, json};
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
fn launch(
    admin: &AdminClient,
    url: &str,
    steps: u64,
    agents: &mut Vec<Child>,
) -> anyhow::Result<u64> {
    let scenario = small_scenario(steps as f64 * 5.0, false)?;
    let clock = ClockSpec::Lockstep { deadline_s: 30.0 };
    let m = admin.create_mission(&scenario, 11, 50.0, clock)?;
    for _ in 0..2 {
        let c: AgentCredentials = admin.post(
            &format!("/api/missions/{}/agents", m.id),
            &serde_json::json!({}),
        )?;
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
    let mut admin = AdminClient::new(&server.url, ADMIN)?;
    let steps = 400;
    let url = server.url.clone();
    let mut agents = Vec::new();
    let mut mission = launch(&admin, &url, steps, &mut agents)?;
    let mut rng = Lcg(2026);
    let (mut done, mut checked_missions, mut compared) = (0, 0, 0);
    while done < kills {
        std::thread::sleep(Duration::from_millis(50 + rng.below(350)));
        // The maps just before the kill.
        let before: MapView = admin.get(&format!("/api/missions/{mission}/maps/clarity"))?;
        // The same step's mean (the mission may have moved on since).
        let before_u: MapView = admin.get(&format!(
            "/api/missions/{mission}/maps/mean?component=0&step={}",
            before.step
        ))?;
        server.kill()?;
        done += 1;
        server = start(&db, &bind)?;
        admin = AdminClient::new(&server.url, ADMIN)?;
        let k = before.step;
        let after: MapView =
            admin.get(&format!("/api/missions/{mission}/maps/clarity?step={k}"))?;
        let after_u: MapView = admin.get(&format!(
            "/api/missions/{mission}/maps/mean?component=0&step={k}"
        ))?;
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
        let view: MissionView = admin.get(&format!("/api/missions/{mission}"))?;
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
fn check_readings(admin: &AdminClient, mission: u64, steps: u64) -> anyhow::Result<()> {
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        let agents: Vec<AgentView> = admin.get(&format!("/api/missions/{mission}/agents"))?;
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
    let http = Client::builder().timeout(Duration::from_secs(60)).build()?;
    let mut spec = small_mission_spec(
        "refusal counts",
        1,
        json!({"mode": "lockstep", "deadline_s": 30.0}),
        100.0,
    );
    spec["grid"] = json!({"dx_m": 500.0, "dy_m": 500.0});
    spec["safety"]["separation_m"] = json!(10.0);
    let m = create_mission(&http, &server.url, ADMIN, &spec)?;
    let c = register_agent(
        &http,
        &format!("{}/api/missions/{}", server.url, m.id),
        ADMIN,
    )?;
    let url = |server: &ServerProcess| format!("{}/api/missions/{}", server.url, m.id);
    let post = |server: &ServerProcess, step: Option<u64>, readings: Value| {
        http.post(format!("{}/measurements", url(server)))
            .bearer_auth(&c.token)
            .json(&json!({"agent": 0, "step": step, "readings": readings}))
            .send()
    };
    let reading = |sequence: u64, time: f64, x: f64| json!({"sequence": sequence, "time": time, "position": [x, 1000.0], "values": [0.5]});
    let counts = |server: &ServerProcess| -> anyhow::Result<(u64, u64)> {
        let agents: Vec<AgentView> = http
            .get(format!("{}/agents", url(server)))
            .send()?
            .error_for_status()?
            .json()?;
        Ok((agents[0].readings_refused, agents[0].readings_late))
    };
    for k in 0..2u64 {
        let s: MissionView = http.get(url(&server)).send()?.error_for_status()?.json()?;
        anyhow::ensure!(s.step == k, "step {} ready, expected {k}", s.step);
        http.post(format!("{}/agents/0/proposals", url(&server)))
            .bearer_auth(&c.token)
            .json(&json!({"step": k, "plan": null}))
            .send()?
            .error_for_status()?;
        let t = 5.0 * k as f64;
        // Too late: at the horizon (mission time 0 until step 8 closes). Then outside the domain.
        let late = json!([reading(100 + k, 0.0, 1000.0), reading(200 + k, 0.0, 1000.0)]);
        assert_eq!(post(&server, None, late)?.status().as_u16(), 422);
        let outside = json!([reading(300 + k, t + 1.0, -5.0)]);
        assert_eq!(post(&server, None, outside)?.status().as_u16(), 422);
        if k == 1 {
            // Late but after the horizon: accepted, assimilated at its own time (2.5 s) with step 2.
            let late = json!([reading(400, 2.5, 1500.0)]);
            post(&server, None, late)?.error_for_status()?;
        }
        // The step's one reading closes it.
        post(
            &server,
            Some(k + 1),
            json!([reading(k + 1, t + 5.0, 1000.0)]),
        )?
        .error_for_status()?;
        let s: Value = http
            .get(format!("{}/steps/{}", url(&server), k + 1))
            .send()?
            .error_for_status()?
            .json()?;
        assert_eq!(s["step"], k + 1);
    }
    let before = counts(&server)?;
    assert_eq!(before, (6, 4), "3 readings refused a step, 2 of them late");
    let map = |server: &ServerProcess| -> anyhow::Result<Vec<u64>> {
        let m: MapView = http
            .get(format!("{}/maps/clarity?step=2", url(server)))
            .send()?
            .error_for_status()?
            .json()?;
        Ok(m.values.iter().map(|x| x.to_bits()).collect())
    };
    let clarity = map(&server)?;
    server.kill()?;
    server = start(&db, &bind)?;
    // The replay re-filters the late reading the same way.
    assert_eq!(map(&server)?, clarity, "step 2's clarity after the restart");
    assert_eq!(
        counts(&server)?,
        before,
        "the refusal counts after the restart"
    );
    let metrics = http.get(format!("{}/metrics", server.url)).send()?.text()?;
    let line = format!(
        "clarity_readings_refused_total{{mission=\"{}\",agent=\"0\"}} 6",
        m.id
    );
    assert!(metrics.contains(&line), "{metrics}");
    server.stop(Duration::from_secs(10))?;
    Ok(())
}
