//! The headless mission runner: the server's estimator, N agents and the simulated world in one
//! process, stepping exactly as a lockstep mission of the HTTP service does (design.md "Time"):
//!
//! at step k (t_k = k ΔT) every agent reads the clarity map q(t_k) and proposes a gatekeeper
//! commitment against the others' current ones (in parallel, rayon); the arbiter accepts them in
//! agent order ([`clarity_server::mission::step`]); the drones fly to t_{k+1} through the true wind and
//! measure; the step's readings are assimilated in one canonical batch. Deterministic for a seed:
//! nothing depends on thread timing.

use crate::drone::{DroneConfig, DroneError, SimDrone};
use crate::scenario::{Scenario, ScenarioError};
use crate::wind::WindField;
use clarity_agents::agent::{Agent, AgentError, Vehicle};
use clarity_agents::backup::{BackupError, HoverSingle};
use clarity_agents::coverage::baselines::{
    GreedyController, LawnmowerConfig, LawnmowerController, RandomWaypoints,
};
use clarity_agents::coverage::direct::{Deficit, DirectConfig, DirectController};
use clarity_agents::coverage::ergodic::{ErgodicConfig, ErgodicController, VisitHistory};
use clarity_agents::coverage::{
    ClarityView, CosineBasis, CoverageController, CoverageError, CoverageMaps, FleetContext,
    SafeCommand,
};
use clarity_agents::gatekeeper::{Decision, Gatekeeper, GatekeeperConfig, RobustMargins};
use clarity_agents::model::{RobotModelError, SingleIntegrator};
use clarity_agents::safe_set::{
    Boundary, CircularZone, Geofence, PolygonZone, SafeRegion, ZoneGeometry,
};
use clarity_agents::wind::WindEnvelope;
use clarity_server::api::{ClockSpec, ControllerKind, NoFlyZone};
use clarity_server::mission::plan::Plan;
use clarity_server::mission::step::{
    Arbiter, ClarityStats, Reading, filter_step, mean_squared_error,
};
use clarity_server::model::estimator::{EstimatorConfig, FieldModel};
use clarity_server::model::filter::Filter;
use clarity_server::model::grid::Grid;
use nalgebra::Vector2;
use rayon::prelude::*;
use serde::Serialize;
use std::time::{Duration, Instant};
use thiserror::Error;

/// Why a run failed.
#[derive(Debug, Error)]
pub enum RunError {
    #[error(transparent)]
    Scenario(#[from] ScenarioError),
    #[error(transparent)]
    Model(#[from] clarity_server::ModelError),
    #[error(transparent)]
    Coverage(#[from] CoverageError),
    #[error("agent {agent}: {source}")]
    Agent { agent: usize, source: AgentError },
    #[error("{0}")]
    Setup(String),
    /// The planning model for the wind around agent `agent` could not be built ([`plan_in_wind`]).
    #[error("agent {agent}: {error}")]
    Plan { agent: usize, error: PlanError },
    /// Agent `agent`'s initial commitment was refused ([`settle_step`]).
    #[error("agent {agent}: {error}")]
    Join { agent: usize, error: JoinRefused },
    #[error(transparent)]
    Fly(#[from] FlyError),
    /// The observer stopped the run.
    #[error("observer: {0}")]
    Observer(ObserverError),
}

/// A name that is none of the [`ControllerKind`]s.
/// Why [`plan_in_wind`] could not give an agent the planning model for the wind around it.
#[derive(Debug, Error)]
pub enum PlanError {
    #[error("planning model: {0}")]
    Model(RobotModelError),
    #[error("backup: {0}")]
    Backup(BackupError),
}

/// [`settle_step`]: the arbiter refused an agent's initial commitment.
#[derive(Debug, Error)]
#[error("its initial commitment conflicts with another agent's plan")]
pub struct JoinRefused;

/// [`fly_step`]: drone `agent` could not fly to the step's end.
#[derive(Debug, Error)]
#[error("drone {agent}: {error}")]
pub struct FlyError {
    pub agent: u32,
    pub error: DroneError,
}

/// Why an observer stopped a run: whatever its own error is.
pub type ObserverError = Box<dyn std::error::Error + Send + Sync>;

/// Any of the controllers, behind one type so a fleet is one `Vec`.
#[derive(Debug, Clone)]
pub enum AnyController {
    Direct(DirectController),
    Ergodic(ErgodicController),
    Lawnmower(LawnmowerController),
    Greedy(GreedyController),
    Random(RandomWaypoints),
}

macro_rules! each {
    ($self:expr, $c:ident => $e:expr) => {
        match $self {
            AnyController::Direct($c) => $e,
            AnyController::Ergodic($c) => $e,
            AnyController::Lawnmower($c) => $e,
            AnyController::Greedy($c) => $e,
            AnyController::Random($c) => $e,
        }
    };
}

impl CoverageController for AnyController {
    fn u_max(&self) -> f64 {
        each!(self, c => c.u_max())
    }
    fn check(
        &self,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        each!(self, c => c.check(maps, fleet))
    }
    fn command(
        &mut self,
        t: f64,
        position: Vector2<f64>,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        each!(self, c => c.command(t, position, maps, fleet))
    }
}

/// Fleet and planning parameters; the defaults are the demo's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct FleetConfig {
    /// gatekeeper's nominal horizon T_H (s), step (s) and candidates N.
    pub horizon: f64,
    pub plan_step: f64,
    pub candidates: usize,
    /// Minimum distance between drones (m).
    pub separation: f64,
    /// Cosine modes K of the direct and ergodic controllers (at most; capped at what the grid resolves).
    pub modes: usize,
    /// Forgetting time of the ergodic visit history (s).
    pub forgetting: f64,
    /// Random-waypoint period (s) and lawnmower lane spacing (m).
    pub waypoint_period: f64,
    pub lane_spacing: f64,
    /// An analysis idealisation, off by default: each reading is moved to the grid node nearest the
    /// drone, keeping its noise draw (value − truth(r) + truth(node)). With every reading on the grid
    /// the filter has no kriging residual (math.md §3), as in the thesis's results; sim/docs/runner.md
    /// measures how much of the clarity gap to the thesis this explains.
    pub readings_on_grid: bool,
    /// The deficit the direct controller weighs: one-sided (default) or the thesis's signed form.
    pub deficit: Deficit,
    pub drone: DroneConfig,
}

impl Default for FleetConfig {
    fn default() -> Self {
        Self {
            horizon: 30.0,
            plan_step: 5.0,
            candidates: 6,
            separation: 50.0,
            modes: 20,
            forgetting: 1_800.0,
            waypoint_period: 300.0,
            lane_spacing: 600.0,
            readings_on_grid: false,
            deficit: Deficit::OneSided,
            drone: DroneConfig::default(),
        }
    }
}

/// The headless filter's memory budget (bytes): 8 GiB, what the server's missions may take together
/// by default. A headless run keeps one filter, no copies for late readings.
pub const HEADLESS_MEMORY_BUDGET: u64 = 8 << 30;

/// What to run.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RunOptions {
    pub agents: usize,
    pub controller: ControllerKind,
    /// Mission length (s), a whole number of steps ΔT.
    pub duration: f64,
    pub seed: u64,
    pub fleet: FleetConfig,
}

/// One row of the time series, at the end of a step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepRecord {
    /// Mission time (s).
    pub t: f64,
    pub mean_clarity: f64,
    pub p5_clarity: f64,
    pub min_clarity: f64,
    pub fraction_at_target: f64,
    /// RMSE of the estimate against the truth on the grid (m/s): u, v, the wind vector and speed.
    pub rmse_u: f64,
    pub rmse_v: f64,
    pub rmse: f64,
    pub rmse_speed: f64,
    /// gatekeeper decisions in this step: commits the arbiter accepted, holds, commits it refused.
    pub commits: u32,
    pub holds: u32,
    pub refused: u32,
    /// Smallest distance between two drones at this time (m; ∞ for one drone).
    pub min_separation: f64,
    /// Wall time (ms): filter (predict, assimilate, maps), agents (controllers + gatekeeper, in
    /// parallel), world (drones and wind), whole step.
    pub filter_ms: f64,
    pub agents_ms: f64,
    pub world_ms: f64,
    pub step_ms: f64,
}

impl StepRecord {
    /// The CSV header matching [`StepRecord::csv_row`].
    pub const CSV_HEADER: &'static str = "t_s,mean_clarity,p5_clarity,min_clarity,fraction_at_target,\
rmse_u,rmse_v,rmse,rmse_speed,commits,holds,refused,min_separation_m,filter_ms,agents_ms,world_ms,step_ms";

    pub fn csv_row(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{:.4},{:.4},{:.4},{:.4}",
            self.t,
            self.mean_clarity,
            self.p5_clarity,
            self.min_clarity,
            self.fraction_at_target,
            self.rmse_u,
            self.rmse_v,
            self.rmse,
            self.rmse_speed,
            self.commits,
            self.holds,
            self.refused,
            self.min_separation,
            self.filter_ms,
            self.agents_ms,
            self.world_ms,
            self.step_ms
        )
    }
}

/// A drone as observers see it at a step.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DroneFrame {
    pub position: [f64; 2],
    pub velocity: [f64; 2],
    /// State of charge in [0, 1].
    pub battery: f64,
    /// The committed trajectory's reference positions from its start time, every `plan_dt` s.
    pub committed: Vec<[f64; 2]>,
    pub committed_t0: f64,
    pub plan_dt: f64,
    /// T_S: when the committed trajectory hands over to the backup (mission time, s).
    pub switch_at: f64,
    /// The last nominal plan gatekeeper rolled out (from the step time, every `plan_dt` s).
    pub nominal: Vec<[f64; 2]>,
    pub commits: u64,
    pub holds: u64,
}

/// Everything an observer (progress bar, recorder) can see after a step.
#[derive(Debug)]
pub struct Frame<'a> {
    pub step: usize,
    pub steps: usize,
    pub record: &'a StepRecord,
    pub grid: &'a Grid,
    pub clarity: &'a [f64],
    pub variance: &'a [f64],
    /// Estimated and true u and v, on the grid.
    pub mean: [&'a [f64]; 2],
    pub truth: [&'a [f64]; 2],
    pub drones: &'a [DroneFrame],
    pub zones: &'a [clarity_server::api::NoFlyZone],
    /// Wall time since the run started.
    pub elapsed: Duration,
}

/// Receives every frame of a run; an error stops the run ([`RunError::Observer`]).
pub trait Observer {
    fn observe(&mut self, frame: &Frame<'_>) -> Result<(), ObserverError>;
}

/// A closure is an observer, with any error that boxes into an [`ObserverError`].
impl<F, E> Observer for F
where
    F: FnMut(&Frame<'_>) -> Result<(), E>,
    E: Into<ObserverError>,
{
    fn observe(&mut self, frame: &Frame<'_>) -> Result<(), ObserverError> {
        self(frame).map_err(Into::into)
    }
}

/// Final maps on the grid (row-major, x fastest).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FinalMaps {
    pub origin: [f64; 2],
    pub shape: [usize; 2],
    pub cell: [f64; 2],
    pub clarity: Vec<f64>,
    pub variance: Vec<f64>,
    pub mean_u: Vec<f64>,
    pub mean_v: Vec<f64>,
    pub truth_u: Vec<f64>,
    pub truth_v: Vec<f64>,
}

/// Figures of a whole run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    /// Time averages over the mission (trapezoid rule).
    pub time_avg_mean_clarity: f64,
    pub time_avg_rmse: f64,
    /// Mean clarity at 30, 60 and 120 min (the last record at or before; NaN past the end).
    pub mean_clarity_30min: f64,
    pub mean_clarity_60min: f64,
    pub mean_clarity_120min: f64,
    pub final_mean_clarity: f64,
    pub final_rmse: f64,
    pub commits: u64,
    pub holds: u64,
    pub refused: u64,
    /// Steps whose update the filter refused (the run went on from its last good state).
    pub steps_refused: u64,
    pub min_separation: f64,
    /// Physics steps, over all drones, whose air velocity saturated (the wind beat the bound the
    /// plan was made for), and the largest distance of a drone from its committed reference (m).
    pub saturated_steps: u64,
    pub max_tracking_error: f64,
    /// The lowest planning speed any drone was given for the wind around it (m/s).
    pub min_planning_speed: f64,
    /// Total wall time (s) and its parts.
    pub wall_s: f64,
    pub filter_s: f64,
    pub agents_s: f64,
    pub world_s: f64,
}

/// The result of a run.
#[derive(Debug, Clone, Serialize)]
pub struct RunReport {
    pub scenario: Scenario,
    pub options: RunOptions,
    pub summary: Summary,
    pub series: Vec<StepRecord>,
    #[serde(skip)]
    pub maps: FinalMaps,
    /// Every reading the filter was given, in order: what `clarity-sim estimate` and other GP
    /// code can be scored on (`readings.csv`).
    #[serde(skip)]
    pub readings: Vec<Reading>,
}

/// An agent of the simulated fleet.
pub type FleetAgent = Agent<SingleIntegrator, HoverSingle, AnyController, SimDrone>;

/// The fleet's safe set: the domain as geofence and the scenario's no-fly zones.
pub fn safe_region(scenario: &Scenario) -> Result<SafeRegion, RunError> {
    let fence =
        Geofence::of_domain(&scenario.domain).map_err(|e| RunError::Setup(e.to_string()))?;
    let mut region = SafeRegion::new(Boundary::Rectangle(fence));
    let v = |p: &[f64; 2]| Vector2::new(p[0], p[1]);
    for (i, z) in scenario.zones.iter().enumerate() {
        let zone = match z {
            NoFlyZone::Circle { center, radius_m } => {
                CircularZone::new(v(center), *radius_m).map(ZoneGeometry::Circle)
            }
            NoFlyZone::Polygon { vertices } => {
                PolygonZone::new(vertices.iter().map(v).collect()).map(ZoneGeometry::Polygon)
            }
        }
        .map_err(|e| RunError::Setup(format!("no-fly zone {i}: {e}")))?;
        region = region.with_zone(zone);
    }
    Ok(region)
}

/// Start positions "from base": spread along the domain's southern edge, 5% of the height inside.
pub fn start_positions(scenario: &Scenario, n: usize) -> Vec<Vector2<f64>> {
    let [x0, y0] = scenario.domain.origin();
    let [w, h] = scenario.domain.size();
    (0..n)
        .map(|i| Vector2::new(x0 + (i as f64 + 0.5) * w / n as f64, y0 + 0.05 * h))
        .collect()
}

/// Builds agent `i` of `n`'s controller, whose commands keep `margin` (m) from the scenario's
/// walls and no-fly zones (gatekeeper's backup margin R + r: a nominal that keeps it passes the
/// tube and backup-set checks).
#[allow(clippy::too_many_arguments)]
pub fn controller(
    kind: ControllerKind,
    scenario: &Scenario,
    grid: &Grid,
    fleet: &FleetConfig,
    i: usize,
    n: usize,
    seed: u64,
    margin: f64,
) -> Result<AnyController, RunError> {
    let guard = SafeCommand::new(safe_region(scenario)?, margin, fleet.plan_step)?;
    let sensing = scenario.model.sensing(scenario.sample_period)?;
    let modes = resolved_modes(fleet.modes, grid);
    let u = scenario.speed;
    let tau = fleet.plan_step;
    Ok(match kind {
        ControllerKind::Direct => AnyController::Direct(
            DirectController::new(
                sensing,
                grid,
                DirectConfig {
                    u_max: u,
                    modes,
                    sobolev_length: None,
                    boundary_time: tau,
                    deficit: fleet.deficit,
                },
            )?
            .with_safe_command(guard),
        ),
        ControllerKind::Ergodic => AnyController::Ergodic(
            ErgodicController::new(
                sensing,
                grid,
                ErgodicConfig {
                    u_max: u,
                    modes,
                    sobolev_length: None,
                    boundary_time: tau,
                    unreachable_factor: 2.0,
                },
            )?
            .with_safe_command(guard),
        ),
        ControllerKind::Lawnmower => AnyController::Lawnmower(
            LawnmowerController::new(
                &scenario.domain,
                i,
                n,
                LawnmowerConfig {
                    u_max: u,
                    lane_spacing: fleet.lane_spacing,
                    lookahead: 2.0 * u * tau,
                    boundary_time: tau,
                },
            )?
            .with_safe_command(guard),
        ),
        ControllerKind::Greedy => AnyController::Greedy(
            GreedyController::new(&scenario.domain, u, tau)?.with_safe_command(guard),
        ),
        ControllerKind::Random => AnyController::Random(
            RandomWaypoints::new(&scenario.domain, u, fleet.waypoint_period, seed, tau)?
                .with_safe_command(guard),
        ),
    })
}

/// The seed of drone `i`'s noise in a mission seeded `seed`.
pub fn drone_seed(seed: u64, i: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add(i as u64)
}

/// Agent `i` of the fleet of `options` at `start` at mission time `t0`, not yet initialised: its
/// simulated drone, its controller and its gatekeeper with the drone's tube as margins. The headless
/// runner and the agent process (`clarity-agent`) both build agents here, so they fly the same fleet.
pub fn build_agent(
    scenario: &Scenario,
    grid: &Grid,
    options: &RunOptions,
    i: usize,
    start: Vector2<f64>,
    t0: f64,
) -> Result<FleetAgent, RunError> {
    let fleet = &options.fleet;
    let setup =
        |what: &str, e: &dyn std::fmt::Display| RunError::Setup(format!("agent {i}: {what}: {e}"));
    let drone_cfg = DroneConfig {
        planning_speed: scenario.speed,
        sensor_period: scenario.sample_period,
        sensor_noise: scenario.model.noise_std,
        seed: drone_seed(options.seed, i),
        ..fleet.drone
    };
    let drone = SimDrone::new(drone_cfg, start, t0).map_err(|e| setup("drone", &e))?;
    let model = SingleIntegrator::new(scenario.speed).map_err(|e| setup("model", &e))?;
    let margins = RobustMargins::new(drone.tube_radius(), drone_cfg.estimation_error)
        .map_err(|e| setup("margins", &e))?;
    let gk_cfg = GatekeeperConfig {
        horizon: fleet.horizon,
        backup_horizon: fleet.plan_step,
        dt: fleet.plan_step,
        candidates: fleet.candidates,
        margins,
        separation: fleet.separation,
    };
    let backup = HoverSingle::new(&model).map_err(|e| setup("backup", &e))?;
    let gk = Gatekeeper::new(model, backup, gk_cfg).map_err(|e| setup("gatekeeper", &e))?;
    let c = controller(
        options.controller,
        scenario,
        grid,
        fleet,
        i,
        options.agents,
        options.seed,
        margins.backup(),
    )?;
    Agent::new(gk, c, drone, 1.0 / fleet.plan_step)
        .map_err(|source| RunError::Agent { agent: i, source })
}

/// How one agent's step ended after the arbiter's answer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StepOutcome {
    /// Its first step: the initial commitment (the backup from where it stands) was accepted.
    Joined,
    Committed,
    Held,
    /// gatekeeper committed, the arbiter refused; the agent keeps its previous commitment.
    Refused,
}

/// The wind envelope ([`clarity_agents::wind`]) the fleet plans with, for plans of the fleet's
/// horizon; `None` for a field that is not the wind (not two components): its drones then plan
/// for their declared wind bound.
pub fn wind_envelope(
    model: &FieldModel,
    grid: &Grid,
    fleet: &FleetConfig,
) -> Result<Option<WindEnvelope>, RunError> {
    if model.components != 2 {
        return Ok(None);
    }
    WindEnvelope::new(model, grid, fleet.horizon)
        .map(Some)
        .map_err(|e| RunError::Setup(format!("wind envelope: {e}")))
}

/// Gives `agent` the planning speed the wind around it leaves for this step
/// ([`DroneConfig::planning_speed_in`] of the envelope's bound over the reach of one horizon) and
/// returns it. Before every [`propose_step`], in the headless runner and in `clarity-agent` alike.
pub fn plan_in_wind(
    agent: &mut FleetAgent,
    envelope: Option<&WindEnvelope>,
    grid: &Grid,
    fleet: &FleetConfig,
) -> Result<f64, PlanError> {
    let drone = *agent.vehicle().config();
    let reach = drone.planning_speed * fleet.horizon + drone.tube_radius();
    let wind = envelope.map_or(f64::INFINITY, |e| {
        e.around(grid, agent.vehicle().state(), reach)
    });
    let speed = drone.planning_speed_in(wind);
    if speed != agent.gatekeeper().model().u_max() {
        let model = SingleIntegrator::new(speed).map_err(PlanError::Model)?;
        let backup = HoverSingle::new(&model).map_err(PlanError::Backup)?;
        agent.set_planning_model(model, backup);
    }
    Ok(speed)
}

/// Agent's proposal at `t` for the arbiter. At the step it joins (`joining`) that is its initial
/// commitment, the backup from where it stands (Thm 3.8's p_0), against `others`; after that
/// gatekeeper's new commitment from the controller on `maps`, or `None` when it holds. The headless
/// runner and `clarity-agent` both step agents through [`propose_step`], [`settle_step`] and
/// [`fly_step`], so a fleet of processes flies exactly the headless fleet.
pub fn propose_step(
    agent: &mut FleetAgent,
    joining: bool,
    t: f64,
    maps: CoverageMaps<'_>,
    fleet: FleetContext<'_>,
    region: &SafeRegion,
    others: &[Plan],
) -> Result<Option<Plan>, AgentError> {
    if joining {
        agent.initialize(t, region, others)?;
        return Ok(agent.neighbour_plan());
    }
    let step = agent.propose(t, maps, fleet, region, others)?;
    Ok(match step.decision {
        Decision::Committed { .. } => agent.proposal(),
        Decision::Held | Decision::NoneValid => None,
    })
}

/// Applies the arbiter's answer to the proposal [`propose_step`] made (`proposed`: it was not
/// `None`). An initial commitment that is refused is an error: the agent has no plan the fleet
/// knows, so it must not fly.
pub fn settle_step(
    agent: &mut FleetAgent,
    joining: bool,
    proposed: bool,
    accepted: bool,
) -> Result<StepOutcome, JoinRefused> {
    if joining {
        return if accepted {
            Ok(StepOutcome::Joined)
        } else {
            Err(JoinRefused)
        };
    }
    agent.settle(proposed && accepted);
    Ok(match (proposed, accepted) {
        (false, _) => StepOutcome::Held,
        (true, true) => StepOutcome::Committed,
        (true, false) => StepOutcome::Refused,
    })
}

/// Flies agent `agent` through the true wind from t_k to `t_next` and returns the reading it took,
/// as the server receives it: sequence number k + 1, the step it ends, and the first `components`
/// of the wind's (east, north) components (a one-component mission measures the east wind). With
/// `on_grid` ([`FleetConfig::readings_on_grid`]) the reading is moved to the nearest node of that
/// grid.
pub fn fly_step(
    vehicle: &mut SimDrone,
    agent: u32,
    k: u64,
    t_next: f64,
    wind: &dyn WindField,
    on_grid: Option<&Grid>,
    components: usize,
) -> Result<Option<Reading>, FlyError> {
    vehicle
        .advance_to(t_next, wind)
        .map_err(|error| FlyError { agent, error })?;
    let Some(reading) = vehicle.read_sensor() else {
        return Ok(None);
    };
    let mut position = [reading.position.x, reading.position.y];
    let mut values = vec![reading.value.x, reading.value.y];
    if let Some(grid) = on_grid {
        let mut nearest = Vec::with_capacity(1);
        grid.nearest(position, 1, &mut nearest);
        let node = grid.points()[nearest[0]];
        let (at_r, at_node) = (
            wind.wind(reading.time, position),
            wind.wind(reading.time, node),
        );
        for (c, v) in values.iter_mut().enumerate() {
            *v += at_node[c] - at_r[c];
        }
        position = node;
    }
    values.truncate(components);
    Ok(Some(Reading {
        agent,
        sequence: k + 1,
        time: reading.time,
        position,
        values,
    }))
}

/// K capped at the smaller grid dimension: the DCT-II on the cell centres resolves no more modes.
pub fn resolved_modes(modes: usize, grid: &Grid) -> usize {
    grid.regular_shape()
        .map_or(modes, |s| modes.min(s.nx.min(s.ny)))
}

fn rmse(a: &[f64], b: &[f64]) -> f64 {
    mean_squared_error(a, b).sqrt()
}

/// Runs the mission, calling `observer` after the initial state and after every step.
pub fn run(
    scenario: &Scenario,
    options: &RunOptions,
    observer: &mut dyn Observer,
) -> Result<RunReport, RunError> {
    let started = Instant::now();
    let steps = mission_steps(scenario, options)?;
    let mut run = HeadlessRun::new(scenario, options, steps, started)?;
    for k in 0..=steps {
        run.observe(k, observer)?;
        if k == steps {
            break;
        }
        run.step(k)?;
    }
    run.finish()
}

/// The mission's number of steps ΔT, after checking what [`run`] needs of the options: a duration
/// of a positive whole number of steps, and at least one agent.
fn mission_steps(scenario: &Scenario, options: &RunOptions) -> Result<usize, RunError> {
    let dt = scenario.sample_period;
    let steps_f = options.duration / dt;
    if !(options.duration > 0.0 && (steps_f - steps_f.round()).abs() < 1e-9) {
        return Err(RunError::Setup(format!(
            "duration {} s must be a positive whole number of steps ΔT = {dt} s",
            options.duration
        )));
    }
    let steps = steps_f.round() as usize;
    if options.agents == 0 {
        return Err(RunError::Setup("agents must be >= 1".into()));
    }
    Ok(steps)
}

/// The maps on the grid (row-major, x fastest) at the latest step: the estimate's clarity `q`,
/// variance and mean u, v, and the true u, v. Refilled in place at every step; the last step's
/// become the run's [`FinalMaps`].
struct GridMaps {
    q: Vec<f64>,
    var: Vec<f64>,
    mu: Vec<f64>,
    mv: Vec<f64>,
    tu: Vec<f64>,
    tv: Vec<f64>,
}

impl GridMaps {
    /// Zero maps of `cells` nodes.
    fn zeros(cells: usize) -> Self {
        Self {
            q: vec![0.0; cells],
            var: vec![0.0; cells],
            mu: vec![0.0; cells],
            mv: vec![0.0; cells],
            tu: vec![0.0; cells],
            tv: vec![0.0; cells],
        }
    }
}

/// Agent i's proposal at a step (`None`: it holds) with the planning speed it was given (m/s), or
/// why it could not propose; in agent order.
type Proposals = Vec<Result<(Option<Plan>, f64), RunError>>;

/// A headless run in progress: the true world, the server's side (estimator, arbiter), the fleet,
/// and what the run has recorded so far. [`run`] observes it and steps it, one step at a time.
struct HeadlessRun<'a> {
    scenario: &'a Scenario,
    options: &'a RunOptions,
    /// When the run started (wall time).
    started: Instant,
    steps: usize,
    /// The step ΔT (s) and the number of agents.
    dt: f64,
    n: usize,
    grid: Grid,
    wind: Box<dyn WindField>,
    region: SafeRegion,
    estimator: Filter,
    agents: Vec<FleetAgent>,
    arbiter: Arbiter,
    /// The ergodic visit history; recorded and given to the controllers only with `use_history`
    /// (the ergodic controller).
    history: VisitHistory,
    use_history: bool,
    target: Vec<f64>,
    maps: GridMaps,
    envelope: Option<WindEnvelope>,
    series: Vec<StepRecord>,
    frames: Vec<DroneFrame>,
    totals: Decisions<u64>,
    counts: Vec<DroneDecisions>,
    parts_total: PartsMs,
    /// The lowest planning speed any agent was given so far (m/s).
    slowest: f64,
    /// The last step's decisions and parts; at step k the filter's part also counts the maps at
    /// t_k.
    step_counts: Decisions<u32>,
    timings: StepTimings,
    steps_refused: u64,
    readings: Vec<Reading>,
}

impl<'a> HeadlessRun<'a> {
    /// Sets the run up at t = 0, in this order: the grid, the true wind, the safe set, the
    /// estimator, the fleet at its start positions (every agent joins at step 0: its proposal
    /// there is its initial commitment), the arbiter, the visit history and the wind envelope.
    fn new(
        scenario: &'a Scenario,
        options: &'a RunOptions,
        steps: usize,
        started: Instant,
    ) -> Result<Self, RunError> {
        let n = options.agents;
        let fleet_cfg = &options.fleet;
        let grid = scenario.grid()?;
        let wind = scenario.wind(options.duration, options.seed)?;
        let region = safe_region(scenario)?;
        let tiles = scenario.tiles.map(|t| t.layout()).transpose()?;
        let config = EstimatorConfig {
            memory_budget: HEADLESS_MEMORY_BUDGET,
            ..EstimatorConfig::for_model(&scenario.model, scenario.assimilation)
        };
        let estimator = Filter::new(grid.clone(), scenario.model, config, 0.0, tiles)?;
        let agents: Vec<FleetAgent> = start_positions(scenario, n)
            .into_iter()
            .enumerate()
            .map(|(i, p)| build_agent(scenario, &grid, options, i, p, 0.0))
            .collect::<Result<_, _>>()?;
        let arbiter = Arbiter::new(n, fleet_cfg.separation)?;
        let basis = CosineBasis::new(&grid, resolved_modes(fleet_cfg.modes, &grid))?;
        let history = VisitHistory::new(&basis, Some(fleet_cfg.forgetting))?;
        let cells = grid.len();
        let envelope = wind_envelope(&scenario.model, &grid, fleet_cfg)?;
        Ok(Self {
            scenario,
            options,
            started,
            steps,
            dt: scenario.sample_period,
            n,
            use_history: options.controller == ControllerKind::Ergodic,
            target: vec![scenario.target; cells],
            maps: GridMaps::zeros(cells),
            grid,
            wind,
            region,
            estimator,
            agents,
            arbiter,
            history,
            envelope,
            series: Vec::with_capacity(steps + 1),
            frames: Vec::with_capacity(n),
            totals: Decisions::default(),
            counts: vec![DroneDecisions::default(); n],
            parts_total: PartsMs::default(),
            slowest: f64::INFINITY,
            step_counts: Decisions::default(),
            timings: StepTimings::default(),
            steps_refused: 0,
            readings: Vec::with_capacity(steps * n),
        })
    }

    /// The state at t_k (after the step's assimilation): reads the maps, appends the step's
    /// [`StepRecord`] to the series, adds the last step's parts to the totals and shows the
    /// observer the frame.
    fn observe(&mut self, k: usize, observer: &mut dyn Observer) -> Result<(), RunError> {
        let t = k as f64 * self.dt;
        let map_ms = self.read_maps(t)?;
        let record = self.step_record(t, map_ms)?;
        self.parts_total.filter_ms += self.timings.filter_ms;
        self.parts_total.agents_ms += self.timings.agents_ms;
        self.parts_total.world_ms += self.timings.world_ms;
        self.frames.clear();
        for (a, c) in self.agents.iter().zip(&self.counts) {
            self.frames.push(drone_frame(a, c));
        }
        self.series.push(record);
        let m = &self.maps;
        observer
            .observe(&Frame {
                step: k,
                steps: self.steps,
                record: &self.series[k],
                grid: &self.grid,
                clarity: &m.q,
                variance: &m.var,
                mean: [&m.mu, &m.mv],
                truth: [&m.tu, &m.tv],
                drones: &self.frames,
                zones: &self.scenario.zones,
                elapsed: self.started.elapsed(),
            })
            .map_err(RunError::Observer)
    }

    /// Fills the maps at `t`: the estimate's clarity, variance and mean, the wind envelope's
    /// update from them, then the truth. Returns the wall time (ms) of the estimate's part, which
    /// also counts in the last step's filter part.
    fn read_maps(&mut self, t: f64) -> Result<f64, RunError> {
        let m = &mut self.maps;
        let filter_start = Instant::now();
        self.estimator.clarity_map_into(&mut m.q)?;
        self.estimator.variance_map_into(&mut m.var)?;
        self.estimator.mean_map_into(0, &mut m.mu)?;
        self.estimator.mean_map_into(1, &mut m.mv)?;
        if let Some(e) = self.envelope.as_mut() {
            e.update(&m.mu, &m.mv, &m.q)
                .map_err(|e| RunError::Setup(format!("wind envelope: {e}")))?;
        }
        let map_ms = filter_start.elapsed().as_secs_f64() * 1e3;
        self.timings.filter_ms += map_ms;
        self.wind.truth_map(t, &self.grid, &mut m.tu, &mut m.tv);
        Ok(map_ms)
    }

    /// The record at `t` from the maps just read: the clarity statistics, the estimate's errors
    /// against the truth, the drones' smallest separation, and the last step's decisions and
    /// timings (its whole step plus `map_ms`, the maps' part).
    fn step_record(&self, t: f64, map_ms: f64) -> Result<StepRecord, RunError> {
        let m = &self.maps;
        let stats = ClarityStats::of(&m.q, &self.target)
            .ok_or_else(|| RunError::Setup("empty grid".into()))?;
        let speed = |a: &[f64], b: &[f64]| -> Vec<f64> {
            a.iter().zip(b).map(|(x, y)| x.hypot(*y)).collect()
        };
        let min_sep = self.min_separation();
        let (ru, rv) = (rmse(&m.mu, &m.tu), rmse(&m.mv, &m.tv));
        Ok(StepRecord {
            t,
            mean_clarity: stats.mean,
            p5_clarity: stats.p5,
            min_clarity: stats.min,
            fraction_at_target: stats.fraction_at_target,
            rmse_u: ru,
            rmse_v: rv,
            rmse: ru.hypot(rv),
            rmse_speed: rmse(&speed(&m.mu, &m.mv), &speed(&m.tu, &m.tv)),
            commits: self.step_counts.commits,
            holds: self.step_counts.holds,
            refused: self.step_counts.refused,
            min_separation: min_sep,
            filter_ms: self.timings.filter_ms,
            agents_ms: self.timings.agents_ms,
            world_ms: self.timings.world_ms,
            step_ms: self.timings.step_ms + map_ms,
        })
    }

    /// The smallest distance between two drones now (m; ∞ for one drone).
    fn min_separation(&self) -> f64 {
        let positions: Vec<Vector2<f64>> =
            self.agents.iter().map(|a| a.vehicle().position()).collect();
        let mut min_sep = f64::INFINITY;
        for i in 0..self.n {
            for j in 0..i {
                min_sep = min_sep.min((positions[i] - positions[j]).norm());
            }
        }
        min_sep
    }

    /// Step k, from t_k to t_{k+1}, timing each part: the agents propose and the arbiter settles
    /// ([`Self::propose_all`], [`Self::arbitrate`]), the drones fly and measure ([`Self::fly`]),
    /// then the server's filter step assimilates the step's readings.
    fn step(&mut self, k: usize) -> Result<(), RunError> {
        let t = k as f64 * self.dt;
        let joining = k == 0;
        let step_start = Instant::now();
        let proposals = self.propose_all(t, joining)?;
        self.arbitrate(t, joining, proposals)?;
        let agents_ms = step_start.elapsed().as_secs_f64() * 1e3;

        let world_start = Instant::now();
        let t_next = (k + 1) as f64 * self.dt;
        let mut batch = self.fly(k, t_next)?;
        let world_ms = world_start.elapsed().as_secs_f64() * 1e3;

        let filter_start = Instant::now();
        // The server's filter step: an update the filter refuses changes nothing in it, and the
        // step goes on from the last good state.
        if !filter_step(&mut self.estimator, &mut batch, t_next).is_empty() {
            self.steps_refused += 1;
        }
        self.readings.append(&mut batch);
        let filter_ms = filter_start.elapsed().as_secs_f64() * 1e3;
        self.timings = StepTimings {
            filter_ms,
            agents_ms,
            world_ms,
            step_ms: step_start.elapsed().as_secs_f64() * 1e3,
        };
        Ok(())
    }

    /// Every agent's proposal at `t` (its initial commitment when `joining`) on the clarity map
    /// q(t), with the planning speed the wind around it leaves: in parallel (rayon), each against a
    /// snapshot of the others' current commitments, so no agent sees another's new proposal.
    fn propose_all(&mut self, t: f64, joining: bool) -> Result<Proposals, RunError> {
        let grid = &self.grid;
        let maps = CoverageMaps::new(
            ClarityView::new("clarity", grid, &self.maps.q)?,
            ClarityView::new("target clarity", grid, &self.target)?,
        )?;
        let snapshot: Vec<Option<Plan>> = self.arbiter.plans().cloned().collect();
        let history_ref = self.use_history.then_some(&self.history);
        let wind_now = self.envelope.as_ref();
        let (n, region, fleet_cfg) = (self.n, &self.region, &self.options.fleet);
        Ok(self
            .agents
            .par_iter_mut()
            .enumerate()
            .map(|(i, agent)| {
                let others: Vec<Plan> = snapshot
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .filter_map(|(_, p)| p.clone())
                    .collect();
                let fleet = FleetContext::new(i, n, history_ref)?;
                let speed = plan_in_wind(agent, wind_now, grid, fleet_cfg)
                    .map_err(|error| RunError::Plan { agent: i, error })?;
                let plan = propose_step(agent, joining, t, maps, fleet, region, &others)
                    .map_err(|source| RunError::Agent { agent: i, source })?;
                Ok((plan, speed))
            })
            .collect())
    }

    /// Arbitration in agent order: a commit is accepted only if it keeps separation from every
    /// other agent's current commitment. Settles every agent on its answer, and counts the
    /// decisions for the step, the drone and the run.
    fn arbitrate(&mut self, t: f64, joining: bool, proposals: Proposals) -> Result<(), RunError> {
        self.step_counts = Decisions::default();
        for (i, proposal) in proposals.into_iter().enumerate() {
            let (plan, speed) = proposal?;
            self.slowest = self.slowest.min(speed);
            let proposed = plan.is_some();
            let accepted = plan.is_some_and(|p| self.arbiter.propose(i, p, t).is_ok());
            let outcome = settle_step(&mut self.agents[i], joining, proposed, accepted)
                .map_err(|error| RunError::Join { agent: i, error })?;
            match outcome {
                StepOutcome::Joined => {}
                StepOutcome::Committed => {
                    self.step_counts.commits += 1;
                    self.counts[i].commits += 1;
                }
                StepOutcome::Held => {
                    self.step_counts.holds += 1;
                    self.counts[i].holds += 1;
                }
                StepOutcome::Refused => {
                    self.step_counts.refused += 1;
                    self.counts[i].holds += 1;
                }
            }
        }
        self.totals.commits += self.step_counts.commits as u64;
        self.totals.holds += self.step_counts.holds as u64;
        self.totals.refused += self.step_counts.refused as u64;
        Ok(())
    }

    /// The world's part of step k: every drone flies to `t_next` through the true wind and
    /// measures (in parallel). Returns the step's readings in agent order, which the ergodic
    /// history also records in that order, as the server's `visits` gives them to agent processes.
    fn fly(&mut self, k: usize, t_next: f64) -> Result<Vec<Reading>, RunError> {
        let wind_ref: &dyn WindField = self.wind.as_ref();
        let on_grid = self.options.fleet.readings_on_grid.then_some(&self.grid);
        let components = self.scenario.model.components;
        let flown: Vec<Result<Option<Reading>, FlyError>> = self
            .agents
            .par_iter_mut()
            .enumerate()
            .map(|(i, a)| {
                fly_step(
                    a.vehicle_mut(),
                    i as u32,
                    k as u64,
                    t_next,
                    wind_ref,
                    on_grid,
                    components,
                )
            })
            .collect();
        let mut batch = Vec::with_capacity(self.n);
        for reading in flown {
            batch.extend(reading?);
        }
        if self.use_history && !batch.is_empty() {
            let measured: Vec<Vector2<f64>> = batch
                .iter()
                .map(|r| Vector2::new(r.position[0], r.position[1]))
                .collect();
            self.history.record(&measured, self.dt);
        }
        Ok(batch)
    }

    /// The run's report: the series' [`Summary`] completed with the counts only the run has (steps
    /// the filter refused, the lowest planning speed, the drones' saturated steps and largest
    /// tracking error), and the final maps.
    fn finish(self) -> Result<RunReport, RunError> {
        let mut summary = summarise(
            &self.series,
            self.totals,
            self.started.elapsed(),
            self.parts_total,
        );
        summary.steps_refused = self.steps_refused;
        summary.min_planning_speed = self.slowest;
        for a in &self.agents {
            let v = a.vehicle();
            summary.saturated_steps += v.saturated_steps();
            summary.max_tracking_error = summary.max_tracking_error.max(v.max_tracking_error());
        }
        let shape = self
            .grid
            .regular_shape()
            .ok_or_else(|| RunError::Setup("grid is not regular".into()))?;
        let m = self.maps;
        let maps = FinalMaps {
            origin: self.scenario.domain.origin(),
            shape: [shape.nx, shape.ny],
            cell: [shape.dx, shape.dy],
            clarity: m.q,
            variance: m.var,
            mean_u: m.mu,
            mean_v: m.mv,
            truth_u: m.tu,
            truth_v: m.tv,
        };
        Ok(RunReport {
            scenario: self.scenario.clone(),
            options: self.options.clone(),
            summary,
            series: self.series,
            maps,
            readings: self.readings,
        })
    }
}

/// Wall time (ms) of one step's parts, as [`StepRecord`] reports them.
#[derive(Debug, Clone, Copy, Default)]
struct StepTimings {
    filter_ms: f64,
    agents_ms: f64,
    world_ms: f64,
    /// The whole step.
    step_ms: f64,
}

/// Wall time (ms) of the parts of every step so far, as [`Summary`] reports them (in s).
#[derive(Debug, Clone, Copy, Default)]
struct PartsMs {
    filter_ms: f64,
    agents_ms: f64,
    world_ms: f64,
}

/// gatekeeper decisions of the fleet: commits the arbiter accepted, holds, commits it refused (in a
/// step as `u32`, over the run as `u64`).
#[derive(Debug, Clone, Copy, Default)]
struct Decisions<N> {
    commits: N,
    holds: N,
    refused: N,
}

/// One drone's decisions so far, as [`DroneFrame`] shows them: a commit the arbiter refused
/// counts as a hold (the drone keeps its previous commitment).
#[derive(Debug, Clone, Copy, Default)]
struct DroneDecisions {
    commits: u64,
    holds: u64,
}

fn drone_frame(a: &FleetAgent, counts: &DroneDecisions) -> DroneFrame {
    let v = a.vehicle();
    let p = v.position();
    let vel = v.ground_velocity();
    let (committed, committed_t0, plan_dt, switch_at) = match a.gatekeeper().committed() {
        Some(c) => (
            c.trajectory()
                .track()
                .positions()
                .iter()
                .map(|p| [p.x, p.y])
                .collect(),
            c.trajectory().t0(),
            c.trajectory().dt(),
            c.switch_at(),
        ),
        None => (Vec::new(), 0.0, 0.0, 0.0),
    };
    DroneFrame {
        position: [p.x, p.y],
        velocity: [vel.x, vel.y],
        battery: v.battery(),
        committed,
        committed_t0,
        plan_dt,
        switch_at,
        nominal: a
            .gatekeeper()
            .nominal_positions()
            .iter()
            .map(|p| [p.x, p.y])
            .collect(),
        commits: counts.commits,
        holds: counts.holds,
    }
}

fn summarise(
    series: &[StepRecord],
    totals: Decisions<u64>,
    wall: Duration,
    parts: PartsMs,
) -> Summary {
    let time_avg = |f: fn(&StepRecord) -> f64| -> f64 {
        if series.len() < 2 {
            return series.first().map_or(f64::NAN, f);
        }
        let mut area = 0.0;
        for w in series.windows(2) {
            area += 0.5 * (f(&w[0]) + f(&w[1])) * (w[1].t - w[0].t);
        }
        area / (series[series.len() - 1].t - series[0].t)
    };
    let at = |minutes: f64| -> f64 {
        let t = minutes * 60.0;
        match series.last() {
            Some(last) if last.t + 1e-9 >= t => series
                .iter()
                .rev()
                .find(|r| r.t <= t + 1e-9)
                .map_or(f64::NAN, |r| r.mean_clarity),
            _ => f64::NAN,
        }
    };
    let last = series.last();
    Summary {
        time_avg_mean_clarity: time_avg(|r| r.mean_clarity),
        time_avg_rmse: time_avg(|r| r.rmse),
        mean_clarity_30min: at(30.0),
        mean_clarity_60min: at(60.0),
        mean_clarity_120min: at(120.0),
        final_mean_clarity: last.map_or(f64::NAN, |r| r.mean_clarity),
        final_rmse: last.map_or(f64::NAN, |r| r.rmse),
        commits: totals.commits,
        holds: totals.holds,
        refused: totals.refused,
        steps_refused: 0,
        saturated_steps: 0,
        max_tracking_error: 0.0,
        min_planning_speed: f64::INFINITY,
        min_separation: series
            .iter()
            .map(|r| r.min_separation)
            .fold(f64::INFINITY, f64::min),
        wall_s: wall.as_secs_f64(),
        filter_s: parts.filter_ms / 1e3,
        agents_s: parts.agents_ms / 1e3,
        world_s: parts.world_ms / 1e3,
    }
}

impl RunReport {
    /// Writes `series.csv`, `report.json` (scenario, options, summary, series), `maps.json`
    /// (final clarity, variance, estimate and truth), `readings.csv` (every reading, the header
    /// `t,x,y,value0,value1,…` that `clarity-sim estimate` reads) and `spec.json` (the run as a
    /// mission spec, for the same command) into `dir`, creating it.
    pub fn write(&self, dir: &std::path::Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let mut csv = String::from(StepRecord::CSV_HEADER);
        csv.push('\n');
        for r in &self.series {
            csv.push_str(&r.csv_row());
            csv.push('\n');
        }
        std::fs::write(dir.join("series.csv"), csv)?;
        std::fs::write(dir.join("report.json"), to_json(self)?)?;
        std::fs::write(dir.join("maps.json"), to_json(&self.maps)?)?;
        std::fs::write(
            dir.join("readings.csv"),
            readings_csv(self.scenario.model.components, &self.readings),
        )?;
        let spec = self.scenario.mission_spec(
            self.options.seed,
            self.options.fleet.separation,
            ClockSpec::Lockstep { deadline_s: 30.0 },
        );
        std::fs::write(dir.join("spec.json"), to_json(&spec)?)?;
        Ok(())
    }
}

/// Readings as CSV under the header `estimate` reads ([`crate::estimate::header`]), mission time
/// in s and metres, in the order given; values in full precision (Rust's shortest round-trip form).
fn readings_csv(components: usize, readings: &[Reading]) -> String {
    let mut csv = crate::estimate::header(components).join(",");
    csv.push('\n');
    for r in readings {
        csv.push_str(&format!("{},{},{}", r.time, r.position[0], r.position[1]));
        for v in &r.values {
            csv.push_str(&format!(",{v}"));
        }
        csv.push('\n');
    }
    csv
}

/// Pretty JSON; non-finite numbers (an ∞ separation for one drone) become `null`, as serde_json does.
fn to_json<T: Serialize>(v: &T) -> std::io::Result<String> {
    serde_json::to_string_pretty(v).map_err(std::io::Error::other)
}
