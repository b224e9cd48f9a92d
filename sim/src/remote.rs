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
use crate::wind::WindField;
use clarity_agents::coverage::ergodic::VisitHistory;
use clarity_agents::coverage::{ClarityView, CosineBasis, CoverageMaps, FleetContext};
use clarity_agents::safe_set::SafeRegion;
use clarity_agents::wind::WindEnvelope;
use clarity_server::api::ControllerKind;
use clarity_server::api::{
    AgentStatus, AgentView, MeasurementBatch, MissionStatus, MissionView, Phase, Proposal,
    ReadingIn, StepState, Telemetry, TruthUpload,
};
use clarity_server::mission::plan::Plan;
use clarity_server::model::grid::Grid;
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
    let Some(mut session) = Session::open(config, log)? else {
        return Ok(RemoteSummary::default());
    };
    let mut k = session.join;
    loop {
        let state = match wait_for_step(&session.api, session.m, k)? {
            Step::Ready(state) => state,
            Step::Finished => break,
            Step::Behind { latest } => {
                session.catch_up(k, latest, log)?;
                k = latest;
                continue;
            }
        };
        match session.take_part(k, &state, log)? {
            Next::Step(next) => k = next,
            Next::Done => break,
        }
    }
    Ok(session.summary)
}

/// Where [`Session::take_part`] leaves the agent.
enum Next {
    /// Wait for this step.
    Step(u64),
    /// The mission ends at the step it took part in.
    Done,
}

/// The agent process's side of a mission: the server, the world and the agent rebuilt from the
/// mission, the step it joins at and what it did so far. [`run`] takes part in one step after
/// another with it.
struct Session {
    api: Client,
    /// The mission, this agent's id and its index in a fleet of `n`.
    m: u64,
    me: u32,
    i: usize,
    n: usize,
    controller: ControllerKind,
    scenario: Scenario,
    grid: Grid,
    target: Vec<f64>,
    wind: Box<dyn WindField>,
    options: RunOptions,
    region: SafeRegion,
    /// The step ΔT (s).
    dt: f64,
    /// Where the drone starts when the agent is built afresh at the step it joins.
    start: Vector2<f64>,
    /// The step the agent joins (or joined last) at: its proposal there is its initial commitment.
    join: u64,
    agent: FleetAgent,
    /// The ergodic visit history; recorded and given to the controller only with `use_history`.
    history: VisitHistory,
    use_history: bool,
    /// The mission's last step, if it has one.
    last_step: Option<u64>,
    envelope: Option<WindEnvelope>,
    /// The true u and v on the grid, for a step whose truth the server asks of this agent.
    truth_u: Vec<f64>,
    truth_v: Vec<f64>,
    summary: RemoteSummary,
}

impl Session {
    /// Reads the mission back and rebuilds its world from it, decides the step to join at
    /// ([`join_step`]) and builds the agent there as the headless runner does, so that it flies the
    /// headless fleet's agent. `None` when the mission has finished.
    fn open(config: &RemoteConfig, log: &mut dyn FnMut(&str)) -> Result<Option<Self>, RemoteError> {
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
        let Some(join) = join_step(&api, m, me, &mission, view, log)? else {
            return Ok(None);
        };
        let dt = scenario.sample_period;
        let start = start_position(config, view, join, join as f64 * dt, &scenario, n)?;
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
        let agent = runner::build_agent(&scenario, &grid, &options, i, start, join as f64 * dt)?;
        let basis = CosineBasis::new(&grid, runner::resolved_modes(options.fleet.modes, &grid))
            .map_err(runner::RunError::from)?;
        let use_history = config.controller == ControllerKind::Ergodic;
        let history = VisitHistory::new(&basis, Some(options.fleet.forgetting))
            .map_err(runner::RunError::from)?;
        let last_step = mission.spec.steps();
        let envelope = runner::wind_envelope(&scenario.model, &grid, &options.fleet)?;
        log(&format!(
            "agent {me} of {n} ({}) joins mission {} at step {join}, at ({:.0}, {:.0}) m",
            config.controller.name(),
            mission.id,
            start.x,
            start.y
        ));
        let cells = grid.len();
        Ok(Some(Self {
            api,
            m,
            me,
            i,
            n,
            controller: config.controller,
            scenario,
            grid,
            target,
            wind,
            options,
            region,
            dt,
            start,
            join,
            agent,
            history,
            use_history,
            last_step,
            envelope,
            truth_u: vec![0.0; cells],
            truth_v: vec![0.0; cells],
            summary: RemoteSummary::default(),
        }))
    }

    /// This agent built (again) at step `step` from `at`, as the headless runner builds it.
    fn build(&self, at: Vector2<f64>, step: u64) -> Result<FleetAgent, runner::RunError> {
        runner::build_agent(
            &self.scenario,
            &self.grid,
            &self.options,
            self.i,
            at,
            step as f64 * self.dt,
        )
    }

    /// Flies the drone on along its committed plan to step `step`.
    fn fly_on(&mut self, step: u64) -> Result<(), RemoteError> {
        let me = self.me;
        self.agent
            .vehicle_mut()
            .advance_to(step as f64 * self.dt, self.wind.as_ref())
            .map_err(|e| RemoteError::Protocol(format!("drone {me}: {e}")))
    }

    /// Step k is gone: a timed clock ran more steps ahead than the server keeps (a slow or
    /// suspended process), and the mission is at step `latest`. The drone flew on along its
    /// committed plan meanwhile (gatekeeper's plan is safe for all time and the server still
    /// reserves it), so fly it to t_latest and take part from there (an agent that had not joined
    /// yet joins there afresh); the readings of the missed steps were too late anyway.
    fn catch_up(
        &mut self,
        k: u64,
        latest: u64,
        log: &mut dyn FnMut(&str),
    ) -> Result<(), RemoteError> {
        log(&format!(
            "step {k} is gone: the mission is at step {latest}; flying on to it"
        ));
        if k == self.join {
            self.join = latest;
            self.agent = self.build(self.start, self.join)?;
        } else {
            self.fly_on(latest)?;
        }
        Ok(())
    }

    /// Takes part in step k, whose state the server gave: rejoins if the server marked the agent
    /// lost, reads the step and, unless the mission ends at it, proposes, settles on the answer,
    /// flies to t_{k+1} and reports. Says which step to wait for next.
    fn take_part(
        &mut self,
        k: u64,
        state: &StepState,
        log: &mut dyn FnMut(&str),
    ) -> Result<Next, RemoteError> {
        if let Some(later) = self.rejoin_if_lost(k, state, log)? {
            return Ok(Next::Step(later));
        }
        self.read_step(k, state)?;
        if self.last_step.is_some_and(|last| k >= last) {
            return Ok(Next::Done);
        }
        let Some(outcome) = self.propose_and_settle(k, state, log)? else {
            return Ok(Next::Step(k + 1));
        };
        match outcome {
            StepOutcome::Joined => {}
            StepOutcome::Committed => self.summary.commits += 1,
            StepOutcome::Held => self.summary.holds += 1,
            StepOutcome::Refused => self.summary.refused += 1,
        }
        self.fly_and_report(k, log)?;
        Ok(Next::Step(k + 1))
    }

    /// Marked lost while it went on (it stalled past a deadline or the timed clock's silence):
    /// rejoins, and joins again from where the drone is. `Some` step to wait for when the rejoin
    /// starts after step k.
    fn rejoin_if_lost(
        &mut self,
        k: u64,
        state: &StepState,
        log: &mut dyn FnMut(&str),
    ) -> Result<Option<u64>, RemoteError> {
        if k == self.join || state.statuses.get(self.i) != Some(&AgentStatus::Lost) {
            return Ok(None);
        }
        let r = self.api.rejoin(self.m, self.me)?;
        self.join = r.first_step.max(k);
        log(&format!(
            "marked lost; rejoined, taking part from step {}",
            self.join
        ));
        self.fly_on(self.join)?;
        self.agent = self.build(self.agent.vehicle().position(), self.join)?;
        Ok((self.join > k).then_some(self.join))
    }

    /// Reads step k's state: checks its clarity map fits the grid, records the fleet's visits in
    /// the ergodic history, and posts the truth at t_k if the server asks this agent for it.
    fn read_step(&mut self, k: u64, state: &StepState) -> Result<(), RemoteError> {
        if state.clarity.len() != self.grid.len() {
            return Err(RemoteError::Protocol(format!(
                "step {k}: {} clarity values for a grid of {}",
                state.clarity.len(),
                self.grid.len()
            )));
        }
        let t = state.time_s;
        if self.use_history && !state.visits.is_empty() {
            let visits: Vec<Vector2<f64>> = state
                .visits
                .iter()
                .map(|p| Vector2::new(p[0], p[1]))
                .collect();
            self.history.record(&visits, self.dt);
        }
        if state.truth_wanted == Some(self.me) {
            self.wind
                .truth_map(t, &self.grid, &mut self.truth_u, &mut self.truth_v);
            let mut maps = vec![self.truth_u.clone(), self.truth_v.clone()];
            // The components the drones measure (`runner::fly_step`): the east wind alone for one.
            maps.truncate(self.scenario.model.components);
            post_truth(&self.api, self.m, k, maps)?;
        }
        Ok(())
    }

    /// Proposes at step k ([`Self::propose`]) and settles on the arbiter's answer. `None` when the
    /// step's proposals closed before the initial commitment got there: too late to join at step
    /// k, the agent joins at the next one, from the same place.
    fn propose_and_settle(
        &mut self,
        k: u64,
        state: &StepState,
        log: &mut dyn FnMut(&str),
    ) -> Result<Option<StepOutcome>, RemoteError> {
        let joining = k == self.join;
        let plan = self.propose(k, joining, state)?;
        let proposed = plan.is_some();
        let (accepted, closed) =
            match self
                .api
                .propose(self.m, self.me, &Proposal { step: k, plan })
            {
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
            self.join = k + 1;
            self.agent = self.build(self.start, self.join)?;
            return Ok(None);
        }
        settle_step(&mut self.agent, joining, proposed, accepted)
            .map(Some)
            .map_err(|e| RemoteError::Protocol(e.to_string()))
    }

    /// The agent's proposal at step k (its initial commitment when `joining`): the wind envelope
    /// updated from the step's mean and clarity, the planning speed for the wind around the drone,
    /// then [`propose_step`] on the step's clarity against the other agents' plans.
    fn propose(
        &mut self,
        k: u64,
        joining: bool,
        state: &StepState,
    ) -> Result<Option<Plan>, RemoteError> {
        if let Some(e) = self.envelope.as_mut() {
            let [u, v] = state.mean.as_slice() else {
                return Err(RemoteError::Protocol(format!(
                    "step {k}: {} mean maps for a two-component field",
                    state.mean.len()
                )));
            };
            e.update(u, v, &state.clarity)
                .map_err(|e| RemoteError::Protocol(format!("step {k}: {e}")))?;
        }
        runner::plan_in_wind(
            &mut self.agent,
            self.envelope.as_ref(),
            &self.grid,
            &self.options.fleet,
        )
        .map_err(|e| RemoteError::Protocol(e.to_string()))?;
        let grid = &self.grid;
        let maps = CoverageMaps::new(
            ClarityView::new("clarity", grid, &state.clarity).map_err(runner::RunError::from)?,
            ClarityView::new("target clarity", grid, &self.target)
                .map_err(runner::RunError::from)?,
        )
        .map_err(runner::RunError::from)?;
        let i = self.i;
        let others: Vec<Plan> = state
            .plans
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .filter_map(|(_, p)| p.clone())
            .collect();
        let fleet = FleetContext::new(i, self.n, self.use_history.then_some(&self.history))
            .map_err(runner::RunError::from)?;
        let t = state.time_s;
        let plan = propose_step(
            &mut self.agent,
            joining,
            t,
            maps,
            fleet,
            &self.region,
            &others,
        )
        .map_err(|source| runner::RunError::Agent { agent: i, source })?;
        Ok(plan)
    }

    /// Flies the drone through the true wind to t_{k+1}, reports the reading it took and sends
    /// the telemetry: the agent's step k is done.
    fn fly_and_report(&mut self, k: u64, log: &mut dyn FnMut(&str)) -> Result<(), RemoteError> {
        let t_next = (k + 1) as f64 * self.dt;
        let reading = fly_step(
            self.agent.vehicle_mut(),
            self.me,
            k,
            t_next,
            self.wind.as_ref(),
            None,
            self.scenario.model.components,
        )
        .map_err(|e| RemoteError::Protocol(e.to_string()))?;
        self.summary.readings += report(&self.api, self.m, self.me, k + 1, reading, log)? as u64;
        heartbeat(
            &self.api,
            self.m,
            self.me,
            &self.agent,
            t_next,
            self.controller,
            &self.summary,
        )?;
        self.summary.steps += 1;
        Ok(())
    }
}

/// The step this process takes part from, or `None` when the mission has finished: its first
/// step, or, when it comes back (lost, or restarted while the mission went on), the first step
/// whose proposals it can still make. A lost agent rejoins first.
fn join_step(
    api: &Client,
    m: u64,
    me: u32,
    mission: &MissionView,
    view: &AgentView,
    log: &mut dyn FnMut(&str),
) -> Result<Option<u64>, RemoteError> {
    let mut first_step = view.first_step;
    match view.status {
        AgentStatus::Finished => {
            log("the mission has finished; nothing to do");
            return Ok(None);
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
    Ok(Some(join))
}

/// Where the drone starts at step `join` (time `t_join`): in the tube of the plan the server still
/// reserves for it when it comes back, else the configured start, else its place on the fleet's
/// "from base" line.
fn start_position(
    config: &RemoteConfig,
    view: &AgentView,
    join: u64,
    t_join: f64,
    scenario: &Scenario,
    n: usize,
) -> Result<Vector2<f64>, RemoteError> {
    Ok(match (&view.plan, config.start) {
        // The drone is somewhere in the tube of the plan the server still reserves for it.
        (Some(plan), _) if join > 0 => plan
            .track
            .position(t_join)
            .ok_or_else(|| RemoteError::Protocol("the reserved plan starts later".into()))?,
        (_, Some(p)) => Vector2::new(p[0], p[1]),
        _ => runner::start_positions(scenario, n)[config.agent as usize],
    })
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
