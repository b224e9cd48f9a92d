//! A timed mission's clock starts with its first agent: a mission created and left without drones
//! stays at step 0 (before, an accelerated mission had passed step 17 before anyone launched), and
//! once an agent registers its steps come at the clock's pace.

use clarity_server::api::MissionView;
use clarity_tests::{create_mission, small_mission_spec, start_server_with};
use reqwest::blocking::Client;
use serde_json::json;
use std::time::{Duration, Instant};

const ADMIN: &str = "clock-start-admin";

#[test]
fn a_timed_clock_stands_until_the_first_agent_registers() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let http = Client::builder().timeout(Duration::from_secs(30)).build()?;
    // ΔT 5 s at ×10: a step every half second of wall time once the clock runs.
    let spec = small_mission_spec(
        "clock start",
        1,
        json!({"mode": "accelerated", "factor": 10.0}),
        600.0,
    );
    let m = create_mission(&http, &server.url, ADMIN, &spec)?;
    let view = |http: &Client| -> anyhow::Result<MissionView> {
        Ok(http
            .get(format!("{}/api/missions/{}", server.url, m.id))
            .send()?
            .error_for_status()?
            .json()?)
    };
    // Four steps' worth of wall time with nobody flying: still step 0.
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(view(&http)?.step, 0, "the clock ran without agents");

    http.post(format!("{}/api/missions/{}/agents", server.url, m.id))
        .bearer_auth(ADMIN)
        .json(&json!({}))
        .send()?
        .error_for_status()?;
    let registered = Instant::now();
    let until = registered + Duration::from_secs(20);
    let step = loop {
        let step = view(&http)?.step;
        if step >= 3 || Instant::now() > until {
            break step;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(
        step >= 3,
        "the clock did not start with the agent: step {step}"
    );
    // Step 3 is due 1.5 s after the registration (plus its lag): it cannot be earlier.
    assert!(
        registered.elapsed() >= Duration::from_millis(1_400),
        "step 3 came {:?} after the first agent",
        registered.elapsed()
    );
    Ok(())
}
