//! One simulated agent of a mission served over HTTP: what the `clarity-agent` process runs.
//!
//! It reads the mission back from the server, rebuilds the scenario's world from the mission's
//! `source` ([`Scenario::from_mission_spec`]), builds its agent exactly as the headless runner does
//! ([`runner::build_agent`]) and then follows the lockstep protocol of server/docs/api.md: wait for
//! step k, post the truth when asked, propose ([`runner::propose_step`]), settle on the arbiter's
//! answer, fly to t_{k+1} and report the reading ([`runner::fly_step`]). Because every computation is
//! the runner's and the wire carries f64 exactly, a fleet of these processes produces the headless
//! run's maps bit for bit.
//!
//! Faults: every request goes through the [`Client`] retrying transport errors, 5xx and 429
//! answers for up to [`RemoteConfig::give_up`] (100 ms doubling to 5 s); requests are idempotent
//! (proposals and measurements by (agent, step) and (agent, sequence)), so a repeat after a lost
//! answer is safe. An agent the server marked lost rejoins; one whose process restarted joins again
//! at the current step from the position of the plan the server still reserves for it.

use crate::client::{Client, ClientError, StatusCode};
use crate::runner::{
    self, FleetAgent, FleetConfig, RunOptions, StepOutcome, fly_step, propose_step, settle_step,
};
use crate::scenario::Scenario;
use clarity_agents::coverage::ergodic::VisitHistory;
use clarity_agents::coverage::{ClarityView, CosineBasis, CoverageMaps, FleetContext};
use clarity_server::api::ControllerKind;
use clarity_server::api::{
    AgentStatus, MeasurementBatch, MissionStatus, Phase, Proposal, ReadingIn, StepState, Telemetry,
    TruthUpload,
};
use clarity_server::mission::plan::Plan;
use nalgebra::Vector2;
use std::time::Duration;
use thiserror::Error;

/// Why the agent stopped before the mission finished.
#[derive(Debug, Error)]
pub enum RemoteError {
    /// A request failed: no answer within `give_up`, or a refusal the agent cannot go on from.
    #[error(transparent)]
    Api(#[from] ClientError),
    #[error(transparent)]
    Scenario(#[from] crate::scenario::ScenarioError),
    #[error(transparent)]
    Run(#[from] runner::RunError),
    #[error("{0}")]
    Protocol(String),
}

/// Who the agent is and where its mission is.
#[derive(Debug, Clone)]
pub struct RemoteConfig {
    /// The server's base URL, e.g. `http://127.0.0.1:8080`.
    pub server: String,
    pub mission: u64,
    pub agent: u32,
    pub token: String,
    pub controller: ControllerKind,
    /// Start position (m); default: the fleet's "from base" line ([`runner::start_positions`]).
    pub start: Option<[f64; 2]>,
    /// Fleet size for the controllers that split work by index (lawnmower lanes); default: the
    /// number of agents registered in the mission when this one starts.
    pub fleet_size: Option<usize>,
    /// Drone speed (m/s); default: the scenario's.
    pub speed: Option<f64>,
    /// How long to keep retrying a request that gets no answer (server down or restarting).
    pub give_up: Duration,
}

/// What the agent did, for its exit message.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RemoteSummary {
    pub steps: u64,
    pub commits: u64,
    pub holds: u64,
    pub refused: u64,
    pub readings: u64,
}

/// The agent's client: its token, long-poll timeouts and the retry policy.
fn client(config: &RemoteConfig) -> Result<Client, ClientError> {
    // Long-polls hold a request up to 25 s (steps) or the lockstep deadline (proposals).
    Client::builder(&config.server)
        .token(&config.token)
        .timeout(Duration::from_secs(120))
        .connect_timeout(Duration::from_secs(5))
        .retry_for(config.give_up)
        .build()
}

/// Runs the agent until its mission finishes. `log` gets one line per notable event.
pub fn run(config: &RemoteConfig, log: &mut dyn FnMut(&str)) -> Result<RemoteSummary, RemoteError> {
    let api = client(config)?;
    let m = config.mission;
    let me = config.agent;
    let i = me as usize;

    let mission = api.mission(m)?;
    let (mut scenario, seed) = Scenario::from_mission_spec(&mission.spec)?;
    if let Some(speed) = config.speed {
        scenario.speed = speed;
    }
    let grid = scenario.grid()?;
    let target = mission.spec.target_map(&grid);
    // The world first (drawing a synthetic truth takes a while), then where the mission is now.
    let wind = scenario.wind(scenario.duration, seed)?;
    let mission = api.mission(m)?;
    let agents = api.agents(m)?;
    let view = agents.get(i).ok_or_else(|| {
        RemoteError::Protocol(format!("mission {} has no agent {me}", mission.id))
    })?;
    let n = config.fleet_size.unwrap_or(agents.len()).max(i + 1);

    // Where this process joins: at its first step, or, when it comes back (lost, or restarted while
    // the mission went on), at the first step whose proposals it can still make.
    let mut first_step = view.first_step;
    match view.status {
        AgentStatus::Finished => {
            log("the mission has finished; nothing to do");
            return Ok(RemoteSummary::default());
        }
        AgentStatus::Lost => {
            let r = api.rejoin(m, me)?;
            log(&format!("rejoined; taking part from step {}", r.first_step));
            first_step = r.first_step;
        }
        AgentStatus::Active => {}
    }
    let mut join = first_step.max(mission.step);
    if mission.step >= first_step && mission.phase != Phase::Proposing {
        // The step's proposals are closed without this process: report it empty so the barrier
        // need not wait for the deadline, and join at the next step.
        join = mission.step + 1;
        let empty = MeasurementBatch {
            agent: me,
            step: Some(join),
            readings: Vec::new(),
        };
        // Its answer does not matter, only that the server got it.
        match api.post_measurements(m, &empty) {
            Ok(_) | Err(ClientError::Refused(_) | ClientError::BadAnswer { .. }) => {}
            Err(e) => return Err(e.into()),
        }
    }
    let dt = scenario.sample_period;
    let t_join = join as f64 * dt;
    let start = match (&view.plan, config.start) {
        // The drone is somewhere in the tube of the plan the server still reserves for it.
        (Some(plan), _) if join > 0 => plan
            .track
            .position(t_join)
            .ok_or_else(|| RemoteError::Protocol("the reserved plan starts later".into()))?,
        (_, Some(p)) => Vector2::new(p[0], p[1]),
        _ => runner::start_positions(&scenario, n)[i],
    };
    let options = RunOptions {
        agents: n,
        controller: config.controller,
        duration: scenario.duration,
        seed,
        fleet: FleetConfig {
            separation: mission.spec.safety.separation_m,
            ..FleetConfig::default()
        },
    };
    let region = runner::safe_region(&scenario)?;
    // This agent, built (again) at step `step` from `at`.
    let build = |at: Vector2<f64>, step: u64| {
        runner::build_agent(&scenario, &grid, &options, i, at, step as f64 * dt)
    };
    // The drone flown on along its committed plan to step `step`.
    let fly_on = |agent: &mut FleetAgent, step: u64| {
        agent
            .vehicle_mut()
            .advance_to(step as f64 * dt, wind.as_ref())
            .map_err(|e| RemoteError::Protocol(format!("drone {me}: {e}")))
    };
    let mut agent = build(start, join)?;
    let basis = CosineBasis::new(&grid, runner::resolved_modes(options.fleet.modes, &grid))
        .map_err(runner::RunError::from)?;
    let use_history = config.controller == ControllerKind::Ergodic;
    let mut history = VisitHistory::new(&basis, Some(options.fleet.forgetting))
        .map_err(runner::RunError::from)?;
    let last_step = mission.spec.steps();
    let mut envelope = runner::wind_envelope(&scenario.model, &grid, &options.fleet)?;
    log(&format!(
        "agent {me} of {n} ({}) joins mission {} at step {join}, at ({:.0}, {:.0}) m",
        config.controller.name(),
        mission.id,
        start.x,
        start.y
    ));

    let mut summary = RemoteSummary::default();
    let (mut truth_u, mut truth_v) = (vec![0.0; grid.len()], vec![0.0; grid.len()]);
    let mut k = join;
    loop {
        let state = match wait_for_step(&api, m, k)? {
            Step::Ready(state) => state,
            Step::Finished => break,
            Step::Behind { latest } => {
                // A timed clock ran more steps ahead than the server keeps (a slow or suspended
                // process). The drone flew on along its committed plan meanwhile (gatekeeper's plan
                // is safe for all time and the server still reserves it), so fly it to t_latest
                // and take part from there; the readings of the missed steps were too late anyway.
                log(&format!(
                    "step {k} is gone: the mission is at step {latest}; flying on to it"
                ));
                if k == join {
                    join = latest;
                    agent = build(start, join)?;
                } else {
                    fly_on(&mut agent, latest)?;
                }
                k = latest;
                continue;
            }
        };
        if k != join && state.statuses.get(i) == Some(&AgentStatus::Lost) {
            // Marked lost while it went on (it stalled past a deadline or the timed clock's
            // silence): rejoin, and join again from where the drone is.
            let r = api.rejoin(m, me)?;
            join = r.first_step.max(k);
            log(&format!(
                "marked lost; rejoined, taking part from step {join}"
            ));
            fly_on(&mut agent, join)?;
            agent = build(agent.vehicle().position(), join)?;
            if join > k {
                k = join;
                continue;
            }
        }
        if state.clarity.len() != grid.len() {
            return Err(RemoteError::Protocol(format!(
                "step {k}: {} clarity values for a grid of {}",
                state.clarity.len(),
                grid.len()
            )));
        }
        let t = state.time_s;
        if use_history && !state.visits.is_empty() {
            let visits: Vec<Vector2<f64>> = state
                .visits
                .iter()
                .map(|p| Vector2::new(p[0], p[1]))
                .collect();
            history.record(&visits, dt);
        }
        if state.truth_wanted == Some(me) {
            wind.truth_map(t, &grid, &mut truth_u, &mut truth_v);
            let mut maps = vec![truth_u.clone(), truth_v.clone()];
            // The components the drones measure (`runner::fly_step`): the east wind alone for one.
            maps.truncate(scenario.model.components);
            post_truth(&api, m, k, maps)?;
        }
        if last_step.is_some_and(|last| k >= last) {
            break;
        }

        if let Some(e) = envelope.as_mut() {
            let [u, v] = state.mean.as_slice() else {
                return Err(RemoteError::Protocol(format!(
                    "step {k}: {} mean maps for a two-component field",
                    state.mean.len()
                )));
            };
            e.update(u, v, &state.clarity)
                .map_err(|e| RemoteError::Protocol(format!("step {k}: {e}")))?;
        }
        runner::plan_in_wind(&mut agent, envelope.as_ref(), &grid, &options.fleet)
            .map_err(|e| RemoteError::Protocol(e.to_string()))?;
        let maps = CoverageMaps::new(
            ClarityView::new("clarity", &grid, &state.clarity).map_err(runner::RunError::from)?,
            ClarityView::new("target clarity", &grid, &target).map_err(runner::RunError::from)?,
        )
        .map_err(runner::RunError::from)?;
        let others: Vec<Plan> = state
            .plans
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .filter_map(|(_, p)| p.clone())
            .collect();
        let fleet = FleetContext::new(i, n, use_history.then_some(&history))
            .map_err(runner::RunError::from)?;
        let joining = k == join;
        let plan = propose_step(&mut agent, joining, t, maps, fleet, &region, &others)
            .map_err(|source| runner::RunError::Agent { agent: i, source })?;
        let proposed = plan.is_some();
        let (accepted, closed) = match api.propose(m, me, &Proposal { step: k, plan }) {
            Ok(outcome) => (outcome.accepted, false),
            // The step's proposals closed without this one (a timed clock moved on, or a deadline
            // passed): not accepted, so the agent keeps what the server already holds for it.
            Err(ClientError::Refused(r)) if r.status == StatusCode::CONFLICT => {
                log(&format!(
                    "step {k}: proposal not taken ({}); keeping the previous plan",
                    r.text
                ));
                (false, true)
            }
            Err(e) => return Err(e.into()),
        };
        if joining && closed {
            // Too late to join at step k: join at the next one, from the same place.
            join = k + 1;
            agent = build(start, join)?;
            k += 1;
            continue;
        }
        match settle_step(&mut agent, joining, proposed, accepted)
            .map_err(|e| RemoteError::Protocol(e.to_string()))?
        {
            StepOutcome::Joined => {}
            StepOutcome::Committed => summary.commits += 1,
            StepOutcome::Held => summary.holds += 1,
            StepOutcome::Refused => summary.refused += 1,
        }

        let t_next = (k + 1) as f64 * dt;
        let reading = fly_step(
            agent.vehicle_mut(),
            me,
            k,
            t_next,
            wind.as_ref(),
            None,
            scenario.model.components,
        )
        .map_err(|e| RemoteError::Protocol(e.to_string()))?;
        summary.readings += report(&api, m, me, k + 1, reading, log)? as u64;
        heartbeat(&api, m, me, &agent, t_next, config.controller, &summary)?;
        summary.steps += 1;
        k += 1;
    }
    Ok(summary)
}

/// What waiting for a step found.
enum Step {
    Ready(StepState),
    /// The mission finished before reaching the step.
    Finished,
    /// The step is older than the server keeps; the mission is at step `latest`.
    Behind {
        latest: u64,
    },
}

/// Step k's state, long-polling.
fn wait_for_step(api: &Client, m: u64, k: u64) -> Result<Step, RemoteError> {
    loop {
        match api.step(m, k) {
            Ok(Some(state)) => return Ok(Step::Ready(state)),
            Ok(None) => continue,
            Err(ClientError::Refused(r)) if r.status == StatusCode::GONE => {
                let mission = api.mission(m)?;
                if mission.status == MissionStatus::Finished {
                    return Ok(Step::Finished);
                }
                if mission.step > k {
                    return Ok(Step::Behind {
                        latest: mission.step,
                    });
                }
                return Err(ClientError::Refused(r).into());
            }
            Err(e) => return Err(e.into()),
        }
    }
}

/// Posts the true field on the grid at t_k, one map per component (this agent was asked to,
/// `truth_wanted`).
fn post_truth(api: &Client, m: u64, k: u64, components: Vec<Vec<f64>>) -> Result<(), RemoteError> {
    let upload = TruthUpload {
        step: k,
        components,
    };
    match api.put_truth(m, &upload) {
        // A mission that finished at this step no longer takes truths (409), nor does a step the
        // server no longer keeps (410, this process fell behind): nothing is lost, the maps do not
        // use them.
        Ok(()) => Ok(()),
        Err(ClientError::Refused(r))
            if r.status == StatusCode::CONFLICT || r.status == StatusCode::GONE =>
        {
            Ok(())
        }
        Err(e) => Err(e.into()),
    }
}

/// Reports step `step`'s reading; whether the server holds it now. A reading the server already
/// holds with other content (a restarted process re-flew the step from another state) is dropped,
/// the server's copy stands; so is one a timed clock closed its step before (422 "too late").
fn report(
    api: &Client,
    m: u64,
    me: u32,
    step: u64,
    reading: Option<clarity_server::mission::step::Reading>,
    log: &mut dyn FnMut(&str),
) -> Result<bool, RemoteError> {
    let readings: Vec<ReadingIn> = reading
        .into_iter()
        .map(|r| ReadingIn {
            agent: None,
            sequence: r.sequence,
            time: r.time,
            position: r.position,
            values: r.values,
        })
        .collect();
    let mut batch = MeasurementBatch {
        agent: me,
        step: Some(step),
        readings,
    };
    let r = match api.post_measurements(m, &batch) {
        Ok(ack) => return Ok(ack.accepted + ack.duplicates > 0),
        Err(ClientError::Refused(r)) => r,
        Err(e) => return Err(e.into()),
    };
    // Only these two refusals drop the reading; any other (a reading the mission cannot take,
    // such as the wrong number of values) is the server's error, reported as it is.
    let too_late = r.text.contains("(too late)");
    let dropped = match r.status {
        StatusCode::CONFLICT => "the server holds another reading of this step",
        StatusCode::UNPROCESSABLE_ENTITY if too_late => "the step closed before it arrived",
        _ => return Err(ClientError::Refused(r).into()),
    };
    if batch.readings.is_empty() {
        return Err(ClientError::Refused(r).into());
    }
    log(&format!(
        "step {step}: reading dropped, {dropped}: {}",
        r.text
    ));
    batch.readings.clear();
    match api.post_measurements(m, &batch) {
        Ok(_) => Ok(false),
        Err(ClientError::Refused(r)) if r.status == StatusCode::CONFLICT => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// The agent's telemetry for the dashboard and the fleet table.
fn heartbeat(
    api: &Client,
    m: u64,
    me: u32,
    agent: &FleetAgent,
    t: f64,
    controller: ControllerKind,
    summary: &RemoteSummary,
) -> Result<(), RemoteError> {
    let drone = agent.vehicle();
    let (p, v) = (drone.position(), drone.ground_velocity());
    let telemetry = Telemetry {
        time_s: t,
        position: [p.x, p.y],
        velocity: [v.x, v.y],
        battery: drone.battery().clamp(0.0, 1.0),
        nominal: agent
            .gatekeeper()
            .nominal_positions()
            .iter()
            .map(|q| [q.x, q.y])
            .collect(),
        controller: controller.name().into(),
        commits: summary.commits,
        holds: summary.holds + summary.refused,
        switch_time_s: agent.gatekeeper().committed().map(|c| c.switch_at()),
    };
    match api.heartbeat(m, me, &telemetry) {
        // A heartbeat refused because the mission just finished is not an error of the agent.
        Ok(()) => Ok(()),
        Err(ClientError::Refused(r)) if r.status == StatusCode::CONFLICT => Ok(()),
        Err(e) => Err(e.into()),
    }
}
