//! `clarity-tests`: end-to-end tests of Clarity across processes and the browser. The tests live in
//! `tests/tests/`; this library holds what they share: real servers on an ephemeral loopback port
//! (`clarity_sim::launch::ServerProcess`: the server crate's one launcher,
//! `clarity_server::process::ServerProcess`, with clients of it, `clarity_sim::client::Client`)
//! and small simulated scenarios that run in seconds.
//!
//! The binaries (`clarity-server`, `clarity-agent`) are the workspace's own, found next to the test
//! executable: `cargo test --workspace` builds them.

use clarity_server::api::NoFlyZone;
use clarity_server::api::{AgentCredentials, MissionSpec, MissionView, RegisterAgent};
use clarity_server::model::grid::Domain;
use clarity_sim::client::Client;
use clarity_sim::launch::{ServerProcess, sibling_binary};
use clarity_sim::scenario::Scenario;
use std::process::{Child, Command, Stdio};

/// A `clarity-server` on 127.0.0.1 with an ephemeral port. Its log goes to this stderr when
/// `CLARITY_TEST_LOG` is set.
pub fn start_server() -> anyhow::Result<ServerProcess> {
    start_server_with(&["--bind", "127.0.0.1:0"])
}

/// A `clarity-server` started with `args` (which must include `--bind`).
pub fn start_server_with(args: &[&str]) -> anyhow::Result<ServerProcess> {
    let quiet = std::env::var_os("CLARITY_TEST_LOG").is_none();
    let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
    Ok(ServerProcess::start(
        &sibling_binary("clarity-server")?,
        &args,
        quiet,
    )?)
}

/// Creates a mission from `spec` (JSON, as [`small_mission_spec`] builds it) with `admin` (a
/// client holding the admin token); its view.
pub fn create_mission(admin: &Client, spec: &serde_json::Value) -> anyhow::Result<MissionView> {
    let spec: MissionSpec = serde_json::from_value(spec.clone())?;
    Ok(admin.create(&spec)?)
}

/// Registers an agent (no name) in mission `id` with `admin`; its credentials.
pub fn register_agent(admin: &Client, id: u64) -> anyhow::Result<AgentCredentials> {
    Ok(admin.register(id, &RegisterAgent::default())?)
}

/// The thesis mission shrunk to 4 × 3 km on a 250 m grid (16 × 12 cells) for `duration` s, with the
/// thesis's model and synthetic truth, and optionally one no-fly zone in the middle.
pub fn small_scenario(duration: f64, zone: bool) -> anyhow::Result<Scenario> {
    let mut s = Scenario::thesis();
    s.name = "small".into();
    s.domain = Domain::from_size(4_000.0, 3_000.0)?;
    s.cell = [250.0, 250.0];
    s.duration = duration;
    s.zones = if zone {
        vec![NoFlyZone::Circle {
            center: [2_000.0, 1_600.0],
            radius_m: 400.0,
        }]
    } else {
        Vec::new()
    };
    Ok(s)
}

/// Starts one `clarity-agent` process by hand (as the fleet launcher would), with `extra` options.
pub fn spawn_agent(
    url: &str,
    mission: u64,
    agent: u32,
    token: &str,
    extra: &[&str],
) -> anyhow::Result<Child> {
    let quiet = std::env::var_os("CLARITY_TEST_LOG").is_none();
    Ok(Command::new(sibling_binary("clarity-agent")?)
        .args(["--server", url, "--mission", &mission.to_string()])
        .args(["--agent", &agent.to_string(), "--token", token])
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(if quiet {
            Stdio::null()
        } else {
            Stdio::inherit()
        })
        .spawn()?)
}

/// The small mission the API tests create: a 4 × 3 km domain at 250 m, the thesis kernels with
/// `components` components, 5 s steps, `clock` (the spec's `clock` object) and `duration_s`.
pub fn small_mission_spec(
    name: &str,
    components: usize,
    clock: serde_json::Value,
    duration_s: f64,
) -> serde_json::Value {
    serde_json::json!({
        "name": name,
        "domain": {"x0_m": 0.0, "y0_m": 0.0, "width_m": 4000.0, "height_m": 3000.0},
        "grid": {"dx_m": 250.0, "dy_m": 250.0},
        "model": {
            "temporal": {"kind": "matern12", "sigma": 2.11, "lengthscale_s": 10980.0},
            "spatial": {"kind": "matern12", "lengthscale_m": 1610.0},
            "noise_std": 0.5, "components": components
        },
        "sample_period_s": 5.0,
        "target": {"default": 0.7},
        "safety": {"separation_m": 50.0, "base": [500.0, 300.0]},
        "clock": clock,
        "duration_s": duration_s
    })
}
