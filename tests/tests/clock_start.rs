//! A timed mission's clock starts with its first agent: a mission created and left without drones
//! stays at step 0 (before, an accelerated mission had passed step 17 before anyone launched), and
//! once an agent registers its steps come at the clock's pace.

use clarity_tests::{create_mission, register_agent, small_mission_spec, start_server_with};
use serde_json::json;
use std::time::{Duration, Instant};

const ADMIN: &str = "clock-start-admin";

#[test]
fn a_timed_clock_stands_until_the_first_agent_registers() -> anyhow::Result<()> {
    let server = start_server_with(&["--bind", "127.0.0.1:0", "--admin-token", ADMIN])?;
    let admin = server.admin()?;
    // ΔT 5 s at ×10: a step every half second of wall time once the clock runs.
    let spec = small_mission_spec(
        "clock start",
        1,
        json!({"mode": "accelerated", "factor": 10.0}),
        600.0,
    );
    let m = create_mission(&admin, &spec)?;
    // Four steps' worth of wall time with nobody flying: still step 0.
    std::thread::sleep(Duration::from_secs(2));
    assert_eq!(admin.mission(m.id)?.step, 0, "the clock ran without agents");

    register_agent(&admin, m.id)?;
    let registered = Instant::now();
    let until = registered + Duration::from_secs(20);
    let step = loop {
        let step = admin.mission(m.id)?.step;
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
