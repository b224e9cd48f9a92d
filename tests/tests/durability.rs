//! Crash durability: agents stream measurements into a real server, the server is killed with
//! SIGKILL at random moments and restarted on the same database and port, and every time
//! - the maps it serves after the restart equal, bit for bit, the ones it served just before the
//!   kill (the restart replays the journal: same readings, same order, same numbers), and
//! - at the end of each mission every agent's readings are all there: one per step it flew, none
//!   lost, none twice (an acknowledged reading that was not durable would be missing, because the
//!   agent never sends it again).

use clarity_server::api::{
    AgentCredentials, AgentStatus, AgentView, ClockSpec, MapView, MissionStatus, MissionView,
};
use clarity_sim::launch::{AdminClient, ServerProcess};
use clarity_tests::{small_scenario, spawn_agent, start_server_with};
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
