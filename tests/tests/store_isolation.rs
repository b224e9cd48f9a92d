//! One mission's failure in the store's group commit never touches another, and
//! memory and file agree.
//!
//! Mission 1 writes to the journal all the time (four clients repeat a reading: every answer is a
//! journaled duplicate). Mission 2, on a timed clock, closes a step of 10 000 readings and is
//! deleted while the filter runs it; when the step is done its driver publishes it. Before the fix
//! the publication's journal entry, for a mission already deleted from the file, failed the whole
//! group commit it shared with mission 1's entries, and mission 1 finished (503, then 409) in memory
//! while the file still had it running. Now mission 1 answers every request, and after a restart
//! on the same database it is running as before.

use clarity_server::api::{AgentCredentials, MissionStatus, MissionView, Phase};
use clarity_sim::client::{Client, Method};
use clarity_tests::{create_mission, register_agent, start_server_with};
use serde_json::{Value, json};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

const ADMIN: &str = "store-isolation-admin";

fn spec(clock: Value) -> Value {
    json!({
        "name": "store isolation",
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

/// Any answer to `POST body` with `client`'s token: its exact status and text.
fn post(client: &Client, path: &str, body: &Value) -> anyhow::Result<(u16, String)> {
    let r = client.send_json(Method::POST, path, Some(body))?;
    Ok((r.status.as_u16(), r.text()))
}

fn readings(agent: u32, n: u64) -> Value {
    let r: Vec<Value> = (0..n)
        .map(|s| {
            json!({"sequence": s, "time": 4.0,
                   "position": [10.0 + (s % 397) as f64 * 10.0, 10.0 + (s / 397) as f64 * 10.0],
                   "values": [0.25]})
        })
        .collect();
    json!({"agent": agent, "readings": r})
}

#[test]
fn deleting_a_mission_mid_step_never_finishes_another_and_memory_and_file_agree()
-> anyhow::Result<()> {
    let db = std::env::temp_dir().join(format!(
        "clarity-store-isolation-{}.sqlite",
        std::process::id()
    ));
    let db_arg = db.display().to_string();
    let args = [
        "--bind",
        "127.0.0.1:0",
        "--admin-token",
        ADMIN,
        "--db",
        &db_arg,
    ];
    let mut server = start_server_with(&args)?;
    let admin = server.admin()?;
    let reader = admin.without_token();
    let missions = "/api/missions";
    let lockstep = json!({"mode": "lockstep", "deadline_s": 600.0});
    let one: MissionView = create_mission(&admin, &spec(lockstep))?;
    let writers: Vec<AgentCredentials> = (0..4)
        .map(|_| register_agent(&admin, one.id))
        .collect::<anyhow::Result<_>>()?;

    // Mission 1's writers: the same reading again and again, each a journaled duplicate.
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = writers
        .iter()
        .map(|c| {
            let stop = stop.clone();
            let path = format!("{missions}/{}/measurements", one.id);
            let (agent, client) = (c.agent, admin.with_token(&c.token));
            std::thread::spawn(move || -> Vec<String> {
                let body = json!({"agent": agent, "readings": [
                    {"sequence": 0, "time": 1.0, "position": [100.0, 100.0], "values": [0.5]}]});
                let mut failures = Vec::new();
                let until = Instant::now() + Duration::from_secs(120);
                while !stop.load(Ordering::Relaxed) && Instant::now() < until {
                    match post(&client, &path, &body) {
                        Ok((200, _)) => {}
                        Ok((s, text)) => failures.push(format!("{s} {text}")),
                        Err(e) => failures.push(e.to_string()),
                    }
                }
                failures
            })
        })
        .collect();

    for round in 0..3 {
        let accelerated = json!({"mode": "accelerated", "factor": 1.0});
        let two = create_mission(&admin, &spec(accelerated))?;
        let born = Instant::now();
        for a in 0..10u32 {
            let c = register_agent(&admin, two.id)?;
            let (s, text) = post(
                &admin.with_token(&c.token),
                &format!("{missions}/{}/measurements", two.id),
                &readings(a, 1_000),
            )?;
            anyhow::ensure!(s == 200, "round {round}: {s} {text}");
        }
        // Step 1 closes 5 s after creation; delete mission 2 while the filter runs it.
        loop {
            let v = reader.mission(two.id)?;
            if v.step == 0 && v.phase == Phase::Assimilating {
                break;
            }
            anyhow::ensure!(
                v.step == 0 && born.elapsed() < Duration::from_secs(30),
                "round {round}: step 1 was over before it could be caught (step {}, {:?})",
                v.step,
                v.phase
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let r = admin.raw(
            Method::DELETE,
            &format!("{missions}/{}", two.id),
            None,
            None,
        )?;
        anyhow::ensure!(r.status.as_u16() == 204, "delete: {}", r.status);
        // The step's filter work ends (about 1.6 s) and its driver publishes it.
        std::thread::sleep(Duration::from_secs(3));
    }
    stop.store(true, Ordering::Relaxed);
    let mut failures = Vec::new();
    for t in threads {
        failures.extend(t.join().map_err(|_| anyhow::anyhow!("a writer panicked"))?);
    }
    let v = reader.mission(one.id)?;
    assert!(
        failures.is_empty(),
        "mission 1's writers were refused {} times, first: {:?}",
        failures.len(),
        failures.first()
    );
    assert_eq!(v.status, MissionStatus::Running, "{:?}", v.error);
    assert_eq!(v.error, None);

    // Memory and file agree: restarted on the same database, mission 1 is running as it was.
    server.stop(Duration::from_secs(10))?;
    let mut server = start_server_with(&args)?;
    let list = server.client()?.missions()?;
    let ids: Vec<u64> = list.iter().map(|m| m.id).collect();
    assert_eq!(ids, vec![one.id], "only mission 1 is stored");
    assert_eq!(
        list[0].status,
        MissionStatus::Running,
        "{:?}",
        list[0].error
    );
    server.stop(Duration::from_secs(10))?;
    for suffix in ["", "-wal", "-shm"] {
        let mut p = db.as_os_str().to_owned();
        p.push(suffix);
        let _ = std::fs::remove_file(p);
    }
    Ok(())
}
