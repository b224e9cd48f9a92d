//! Under a timed clock a step stays open a lag after it is due, so a reading
//! still on its way is assimilated in its step; one that comes after its step closed is still
//! accepted while it is later than the horizon (at least 4 steps back) and assimilated at its own
//! time by the server's fixed-lag re-filter (its exactness is the unit test in server/src/mission/lag.rs);
//! an older one is refused as too late, and every refused reading is counted per agent
//! (`GET .../agents`: `readings_refused`, `readings_late`; `/metrics`) and shown in the dashboard's
//! fleet table.

use clarity_server::api::{MeasurementBatch, ReadingIn};
use clarity_sim::client::{ClientError, Method};
use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

const ADMIN: &str = "late-readings-admin";

#[test]
fn a_reading_within_the_lag_is_assimilated_and_a_later_one_is_counted_as_refused()
-> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    let reader = admin.without_token();
    // ΔT 5 s at ×5: a step every second of wall time, open 0.5 s more for late readings.
    let spec = small_mission_spec(
        "late readings",
        1,
        json!({"mode": "accelerated", "factor": 5.0}),
        600.0,
    );
    let m = create_mission(&admin, &spec)?;
    // The clock starts when the first agent registers.
    let t0 = Instant::now();
    let c = register_agent(&admin, m.id)?;
    let agent = admin.with_token(&c.token);
    let path = format!("/api/missions/{}/measurements", m.id);
    let post = |seq: u64, time: f64| -> Result<(u16, Value), ClientError> {
        let batch = MeasurementBatch {
            agent: 0,
            step: None,
            readings: vec![ReadingIn {
                agent: None,
                sequence: seq,
                time,
                position: [1000.0, 1000.0],
                values: vec![0.5],
            }],
        };
        let r = agent.send_json(Method::POST, &path, Some(&batch))?;
        Ok((r.status.as_u16(), r.json().unwrap_or(Value::Null)))
    };
    // Step 1 is due 1 s after the registration; 150 ms later a reading of it arrives.
    std::thread::sleep(Duration::from_millis(1_150).saturating_sub(t0.elapsed()));
    let (s, v) = post(0, 4.9)?;
    assert_eq!(s, 200, "a reading within the lag was refused: {v}");
    let step1 = reader
        .step(m.id, 1)?
        .ok_or_else(|| anyhow::anyhow!("step 1 is not ready"))?;
    assert_eq!(
        step1.visits,
        vec![[1000.0, 1000.0]],
        "the late reading is in its step"
    );

    let wait_for_step = |k: u64| -> anyhow::Result<()> {
        let until = Instant::now() + Duration::from_secs(30);
        loop {
            let v = reader.mission(m.id)?;
            if v.step >= k {
                return Ok(());
            }
            anyhow::ensure!(Instant::now() < until, "step {k} never came");
            std::thread::sleep(Duration::from_millis(50));
        }
    };
    // Once step 3 is ready, a reading of step 1 is late but within the horizon: accepted, and
    // assimilated with a later step (its position is among that step's visits).
    wait_for_step(3)?;
    let (s, v) = post(1, 4.95)?;
    assert_eq!(s, 200, "a reading two steps late was refused: {v}");
    let ready = reader.mission(m.id)?;
    let after = ready.step + 1;
    wait_for_step(after + 1)?;
    let visited = (after..=after + 1).any(|k| {
        reader
            .step(m.id, k)
            .is_ok_and(|st| st.is_some_and(|st| st.visits.contains(&[1000.0, 1000.0])))
    });
    assert!(visited, "the late reading was not assimilated");

    // Once step 9 is closed the horizon is step 4 (20 s): a reading of step 1 is too late,
    // refused and counted.
    wait_for_step(9)?;
    let (s, v) = post(3, 4.97)?;
    assert_eq!(s, 422, "{v}");
    assert!(
        v["error"].as_str().is_some_and(|e| e.contains("too late")),
        "{v}"
    );
    // And a batch refused for another reason: counted, not late.
    let (s, v) = post(2, f64::MAX)?;
    assert_eq!(s, 422, "{v}");
    let agents = reader.agents(m.id)?;
    assert_eq!(agents[0].readings, 2);
    assert_eq!(
        (agents[0].readings_refused, agents[0].readings_late),
        (2, 1)
    );
    let metrics = reader.metrics()?;
    assert!(
        metrics.contains(&format!(
            "clarity_readings_refused_total{{mission=\"{}\",agent=\"0\"}} 2",
            m.id
        )),
        "{metrics}"
    );
    assert!(
        metrics.contains(&format!(
            "clarity_readings_late_total{{mission=\"{}\",agent=\"0\"}} 1",
            m.id
        )),
        "{metrics}"
    );
    Ok(())
}
