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
//! Faults: every request is retried with exponential backoff (100 ms doubling to 5 s) on transport
//! errors, 5xx and 429 answers, for up to [`RemoteConfig::give_up`]; requests are idempotent (proposals and
//! measurements by (agent, step) and (agent, sequence)), so a repeat after a lost answer is safe. An
//! agent the server marked lost rejoins; one whose process restarted joins again at the current step
//! from the position of the plan the server still reserves for it.

use crate::runner::{
    self, ControllerKind, FleetAgent, FleetConfig, RunOptions, StepOutcome, fly_step, propose_step,
    settle_step,
};
use crate::scenario::Scenario;
use clarity_agents::coverage::ergodic::VisitHistory;
use clarity_agents::coverage::{ClarityView, CosineBasis, CoverageMaps, FleetView};
use clarity_agents::gatekeeper::NeighbourPlan;
use clarity_server::api::{
    AgentStatus, AgentView, MeasurementAck, MeasurementBatch, MissionStatus, MissionView, Phase,
    Proposal, ProposalOutcome, ReadingIn, Rejoined, StepState, Telemetry, TruthUpload,
};
use nalgebra::Vector2;
use reqwest::StatusCode;
use reqwest::blocking::Client;
use serde::Serialize;
use serde::de::DeserializeOwned;
use std::time::{Duration, Instant};
use thiserror::Error;

/// Why the agent stopped before the mission finished.
#[derive(Debug, Error)]
pub enum RemoteError {
    #[error("{method} {path}: no answer for {seconds:.0} s: {last}")]
    Unreachable {
        method: &'static str,
        path: String,
        seconds: f64,
        last: String,
    },
    #[error("{method} {path}: {status}: {body}")]
    Refused {
        method: &'static str,
        path: String,
        status: StatusCode,
        body: String,
    },
    #[error("{path}: the answer is not the expected JSON: {reason}")]
    BadAnswer { path: String, reason: String },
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

/// The blocking HTTP client with the agent's token and the retry policy.
struct Api {
    http: Client,
    base: String,
    token: String,
    give_up: Duration,
}

/// An answer that is not a success: its status and body.
struct Answer {
    status: StatusCode,
    body: Vec<u8>,
}

impl Api {
    fn new(config: &RemoteConfig) -> Result<Self, RemoteError> {
        // Long-polls hold a request up to 25 s (steps) or the lockstep deadline (proposals).
        let http = Client::builder()
            .timeout(Duration::from_secs(120))
            .connect_timeout(Duration::from_secs(5))
            .build()
            .map_err(|e| RemoteError::Protocol(format!("HTTP client: {e}")))?;
        Ok(Self {
            http,
            base: config.server.trim_end_matches('/').to_string(),
            token: config.token.clone(),
            give_up: config.give_up,
        })
    }

    /// Sends until an answer that is not a transport error or a 5xx arrives, or `give_up` passes.
    fn send(
        &self,
        method: &'static str,
        path: &str,
        body: Option<&[u8]>,
    ) -> Result<Answer, RemoteError> {
        let url = format!("{}{path}", self.base);
        let started = Instant::now();
        let mut wait = Duration::from_millis(100);
        loop {
            let mut req = match method {
                "GET" => self.http.get(&url),
                "PUT" => self.http.put(&url),
                _ => self.http.post(&url),
            }
            .bearer_auth(&self.token);
            if let Some(b) = body {
                req = req
                    .header(reqwest::header::CONTENT_TYPE, "application/json")
                    .body(b.to_vec());
            }
            let last = match req.send() {
                // 5xx and 429 (the server's per-agent rate limit) are waited out like a lost answer.
                Ok(resp)
                    if !resp.status().is_server_error()
                        && resp.status() != StatusCode::TOO_MANY_REQUESTS =>
                {
                    let status = resp.status();
                    let body = resp
                        .bytes()
                        .map_err(|e| RemoteError::BadAnswer {
                            path: path.to_string(),
                            reason: e.to_string(),
                        })?
                        .to_vec();
                    return Ok(Answer { status, body });
                }
                Ok(resp) => format!("{}", resp.status()),
                Err(e) => e.to_string(),
            };
            if started.elapsed() >= self.give_up {
                return Err(RemoteError::Unreachable {
                    method,
                    path: path.to_string(),
                    seconds: started.elapsed().as_secs_f64(),
                    last,
                });
            }
            std::thread::sleep(wait);
            wait = (wait * 2).min(Duration::from_secs(5));
        }
    }

    /// A request whose success is JSON `T`; any other 4xx is [`RemoteError::Refused`].
    fn call<T: DeserializeOwned>(
        &self,
        method: &'static str,
        path: &str,
        body: Option<&impl Serialize>,
    ) -> Result<T, RemoteError> {
        let answer = self.call_raw(method, path, body)?;
        if !answer.status.is_success() {
            return Err(refused(method, path, &answer));
        }
        parse(path, &answer.body)
    }

    fn call_raw(
        &self,
        method: &'static str,
        path: &str,
        body: Option<&impl Serialize>,
    ) -> Result<Answer, RemoteError> {
        let bytes = match body {
            Some(b) => Some(serde_json::to_vec(b).map_err(|e| RemoteError::BadAnswer {
                path: path.to_string(),
                reason: e.to_string(),
            })?),
            None => None,
        };
        self.send(method, path, bytes.as_deref())
    }
}

fn refused(method: &'static str, path: &str, answer: &Answer) -> RemoteError {
    RemoteError::Refused {
        method,
        path: path.to_string(),
        status: answer.status,
        body: String::from_utf8_lossy(&answer.body).into_owned(),
    }
}

fn parse<T: DeserializeOwned>(path: &str, body: &[u8]) -> Result<T, RemoteError> {
    serde_json::from_slice(body).map_err(|e| RemoteError::BadAnswer {
        path: path.to_string(),
        reason: e.to_string(),
    })
}

const NO_BODY: Option<&()> = None;

/// Runs the agent until its mission finishes. `log` gets one line per notable event.
pub fn run(config: &RemoteConfig, log: &mut dyn FnMut(&str)) -> Result<RemoteSummary, RemoteError> {
    let api = Api::new(config)?;
    let m = format!("/api/missions/{}", config.mission);
    let me = config.agent;
    let i = me as usize;

    let mission: MissionView = api.call("GET", &m, NO_BODY)?;
    let (mut scenario, seed) = Scenario::from_mission_spec(&mission.spec)?;
    if let Some(speed) = config.speed {
        scenario.speed = speed;
    }
    let grid = scenario.grid()?;
    let target = mission.spec.target_map(&grid);
    // The world first (drawing a synthetic truth takes a while), then where the mission is now.
    let wind = scenario.wind(scenario.duration, seed)?;
    let mission: MissionView = api.call("GET", &m, NO_BODY)?;
    let agents: Vec<AgentView> = api.call("GET", &format!("{m}/agents"), NO_BODY)?;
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
            let r: Rejoined = api.call("POST", &format!("{m}/agents/{me}/rejoin"), NO_BODY)?;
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
        let _ = api.call_raw("POST", &format!("{m}/measurements"), Some(&empty))?;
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
        let state = match wait_for_step(&api, &m, k)? {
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
            let r: Rejoined = api.call("POST", &format!("{m}/agents/{me}/rejoin"), NO_BODY)?;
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
            post_truth(&api, &m, k, maps)?;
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
            .map_err(RemoteError::Protocol)?;
        let maps = CoverageMaps::new(
            ClarityView::new("clarity", &grid, &state.clarity).map_err(runner::RunError::from)?,
            ClarityView::new("target clarity", &grid, &target).map_err(runner::RunError::from)?,
        )
        .map_err(runner::RunError::from)?;
        let others: Vec<NeighbourPlan> = state
            .plans
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .filter_map(|(_, p)| p.clone())
            .collect();
        let fleet = FleetView::new(i, n, use_history.then_some(&history))
            .map_err(runner::RunError::from)?;
        let joining = k == join;
        let plan = propose_step(&mut agent, joining, t, maps, fleet, &region, &others)
            .map_err(|source| runner::RunError::Agent { agent: i, source })?;
        let proposed = plan.is_some();
        let path = format!("{m}/agents/{me}/proposals");
        let answer = api.call_raw("POST", &path, Some(&Proposal { step: k, plan }))?;
        let accepted = match answer.status {
            s if s.is_success() => parse::<ProposalOutcome>(&path, &answer.body)?.accepted,
            // The step's proposals closed without this one (a timed clock moved on, or a deadline
            // passed): not accepted, so the agent keeps what the server already holds for it.
            StatusCode::CONFLICT => {
                log(&format!(
                    "step {k}: proposal not taken ({}); keeping the previous plan",
                    String::from_utf8_lossy(&answer.body)
                ));
                false
            }
            _ => return Err(refused("POST", &path, &answer)),
        };
        if joining && !accepted && answer.status == StatusCode::CONFLICT {
            // Too late to join at step k: join at the next one, from the same place.
            join = k + 1;
            agent = build(start, join)?;
            k += 1;
            continue;
        }
        match settle_step(&mut agent, joining, proposed, accepted).map_err(RemoteError::Protocol)? {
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
        .map_err(RemoteError::Protocol)?;
        summary.readings += report(&api, &m, me, k + 1, reading, log)? as u64;
        heartbeat(&api, &m, me, &agent, t_next, config.controller, &summary)?;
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
fn wait_for_step(api: &Api, m: &str, k: u64) -> Result<Step, RemoteError> {
    let path = format!("{m}/steps/{k}");
    loop {
        let answer = api.call_raw("GET", &path, NO_BODY)?;
        match answer.status {
            StatusCode::OK => return parse(&path, &answer.body).map(Step::Ready),
            StatusCode::NO_CONTENT => continue,
            StatusCode::GONE => {
                let mission: MissionView = api.call("GET", m, NO_BODY)?;
                if mission.status == MissionStatus::Finished {
                    return Ok(Step::Finished);
                }
                if mission.step > k {
                    return Ok(Step::Behind {
                        latest: mission.step,
                    });
                }
                return Err(refused("GET", &path, &answer));
            }
            _ => return Err(refused("GET", &path, &answer)),
        }
    }
}

/// Posts the true field on the grid at t_k, one map per component (this agent was asked to,
/// `truth_wanted`).
fn post_truth(api: &Api, m: &str, k: u64, components: Vec<Vec<f64>>) -> Result<(), RemoteError> {
    let upload = TruthUpload {
        step: k,
        components,
    };
    let answer = api.call_raw("PUT", &format!("{m}/truth"), Some(&upload))?;
    // A mission that finished at this step no longer takes truths (409), nor does a step the server
    // no longer keeps (410, this process fell behind): nothing is lost, the maps do not use them.
    if answer.status.is_success()
        || answer.status == StatusCode::CONFLICT
        || answer.status == StatusCode::GONE
    {
        Ok(())
    } else {
        Err(refused("PUT", &format!("{m}/truth"), &answer))
    }
}

/// Reports step `step`'s reading; whether the server holds it now. A reading the server already
/// holds with other content (a restarted process re-flew the step from another state) is dropped,
/// the server's copy stands; so is one a timed clock closed its step before (422 "too late").
fn report(
    api: &Api,
    m: &str,
    me: u32,
    step: u64,
    reading: Option<clarity_server::mission::step::Reading>,
    log: &mut dyn FnMut(&str),
) -> Result<bool, RemoteError> {
    let path = format!("{m}/measurements");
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
    let answer = api.call_raw("POST", &path, Some(&batch))?;
    if answer.status.is_success() {
        let ack: MeasurementAck = parse(&path, &answer.body)?;
        return Ok(ack.accepted + ack.duplicates > 0);
    }
    // Only these two refusals drop the reading; any other (a reading the mission cannot take,
    // such as the wrong number of values) is the server's error, reported as it is.
    let too_late = String::from_utf8_lossy(&answer.body).contains("(too late)");
    let dropped = match answer.status {
        StatusCode::CONFLICT => "the server holds another reading of this step",
        StatusCode::UNPROCESSABLE_ENTITY if too_late => "the step closed before it arrived",
        _ => return Err(refused("POST", &path, &answer)),
    };
    if batch.readings.is_empty() {
        return Err(refused("POST", &path, &answer));
    }
    log(&format!(
        "step {step}: reading dropped, {dropped}: {}",
        String::from_utf8_lossy(&answer.body)
    ));
    batch.readings.clear();
    let answer = api.call_raw("POST", &path, Some(&batch))?;
    if answer.status.is_success() || answer.status == StatusCode::CONFLICT {
        return Ok(false);
    }
    Err(refused("POST", &path, &answer))
}

/// The agent's telemetry for the dashboard and the fleet table.
fn heartbeat(
    api: &Api,
    m: &str,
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
    let path = format!("{m}/agents/{me}/heartbeat");
    let answer = api.call_raw("POST", &path, Some(&telemetry))?;
    // A heartbeat refused because the mission just finished is not an error of the agent.
    if answer.status.is_success() || answer.status == StatusCode::CONFLICT {
        Ok(())
    } else {
        Err(refused("POST", &path, &answer))
    }
}
