//! The state of one mission and every change to it (DESIGN "Data flow of one mission", "Time").
//!
//! [`MissionCore`] is plain data behind the mission's lock: no I/O, no awaiting, nothing slow. Every
//! change of state is a [`Change`] passed to [`MissionCore::apply`], the one place a store will
//! journal (issue 6), and only after a `check_*` function validated the request against the current
//! state: a refused request builds no change and so changes nothing.
//!
//! The estimator is not here. When a step closes, [`Change::CloseStep`] hands the runtime the
//! step's readings as a [`StepJob`]; the runtime steps the filter off the async workers and brings
//! back the maps as [`Change::StepReady`], which publishes an immutable [`StepSnapshot`] that every
//! query reads.
//!
//! # The lockstep barrier
//!
//! Step k (t_k = k ΔT) is *ready* when its snapshot is published. Then:
//! 1. **Proposing k**: every participant (an active agent whose `first_step` ≤ k) proposes once for
//!    step k. When all have, or `deadline_s` after the *first* proposal, the silent ones are marked
//!    lost and all proposals are arbitrated in agent-index order with `Arbiter::propose(i, plan, t_k)`.
//! 2. **Measuring k+1**: every participant reports step k+1 (a measurement batch with
//!    `step: Some(k+1)`). When all have, or `deadline_s` after the arbitration, the silent ones are
//!    marked lost and the step closes: the pending readings with time ≤ t_{k+1} are taken.
//! 3. **Assimilating k+1**: the runtime runs the filter; the snapshot of step k+1 makes it ready.
//!
//! A phase with no participant waits (no deadline runs): a mission whose agents have not yet
//! proposed is not pushed forward by the clock. An agent that registers or rejoins takes part from
//! the current step if its proposals are still being collected, else from the next one.
//!
//! # The timed clocks
//!
//! `realtime` and `accelerated`: step k closes at wall time t_k / factor after the start (pauses
//! excluded), plus a lag of min(ΔT / (2 factor), 2 s) for readings still on their way, with the
//! readings of time ≤ t_k that have arrived; proposals are arbitrated on arrival
//! at t_k of the current step; an agent silent for max(3 ΔT / factor, 10 s) is marked lost.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::api::{
    AgentBrief, AgentStatus, AgentSummary, AgentView, ClockSpec, CommitBrief, GridInfo,
    HistoryPoint, MeasurementAck, MeasurementBatch, MissionSpec, MissionStatus, MissionView, Phase,
    ProposalOutcome, StatsView, StepEvent, StepRefusal, StepState, Telemetry, TruthUpload,
};
use crate::feasibility::FeasibilityReport;
use crate::grid::Grid;
use crate::mission::{Arbiter, ClarityStats, Reading};
use crate::plan::Plan;

use super::archive::{ARCHIVE_BUDGET, Archive, ArchivedAgent};
use super::error::{ApiError, ApiResult};

/// Positions kept in an agent's trail.
pub const TRAIL: usize = 200;
/// Step snapshots (and truths) kept for `GET .../steps/{k}` and the error maps; older steps answer
/// 410.
pub const KEPT_STEPS: usize = 16;
pub use crate::mission::MAX_AGENTS;
/// What the refusal of a reading that came after its step closed says.
pub const TOO_LATE: &str = "(too late)";

/// Timed clocks: how long after its due time a step stays open for readings still on their way,
/// as a fraction of a step's wall time, and at most [`MAX_LAG_S`] seconds.
pub const LAG_FRACTION: f64 = 0.5;
pub const MAX_LAG_S: f64 = 2.0;

/// Most seconds a reading may lie beyond the next step time.
pub const MAX_FUTURE_S: f64 = 1.0;

/// Most readings one agent may have waiting for assimilation: accepted and not yet taken by a
/// closed step (they span the step being measured and at most the first second of the next, so
/// this bounds one agent's readings per step). A batch larger than this alone is refused with 413,
/// one that would pass it with 429 until the step closes (server/docs/api.md "Limits").
pub const MAX_PENDING_PER_AGENT: usize = 1_000;
/// The work one step's update may take, as readings × (filter state dimension)²: a dense update
/// costs about 4 n² flops per reading whatever the block size ([`crate::mission::ASSIMILATION_BLOCK`]),
/// so this bounds a step to a few seconds of one core at the largest grids the budget allows.
pub const STEP_WORK: f64 = 2.5e10;
/// Most readings one mission may have waiting for assimilation, whatever its grid.
pub const MAX_PENDING_PER_MISSION: usize = 10_000;

/// The most readings a mission whose filter has `state` dimensions may have waiting for
/// assimilation: [`STEP_WORK`] / state², between [`MAX_PENDING_PER_AGENT`] and
/// [`MAX_PENDING_PER_MISSION`].
pub fn pending_limit(state: usize) -> usize {
    let n = state.max(1) as f64;
    let by_work = (STEP_WORK / (n * n)).floor();
    if by_work >= MAX_PENDING_PER_MISSION as f64 {
        MAX_PENDING_PER_MISSION
    } else {
        (by_work as usize).max(MAX_PENDING_PER_AGENT)
    }
}

/// One agent of the mission.
#[derive(Debug, Clone)]
pub struct AgentRecord {
    pub name: Option<String>,
    /// SHA-256 of the agent's bearer token, hex: the token itself is never kept.
    pub token_hash: String,
    pub status: AgentStatus,
    /// The first step whose proposal the agent takes part in.
    pub first_step: u64,
    pub telemetry: Option<Telemetry>,
    pub trail: VecDeque<[f64; 2]>,
    pub readings: u64,
    pub commits: u64,
    pub refusals: u64,
    pub holds: u64,
    /// Readings refused, and of those the late ones (runtime only: counted since the server
    /// started, not journaled, so a refused request still writes nothing).
    pub readings_refused: u64,
    pub readings_late: u64,
    /// Last request from the agent (runtime only: not state, not journaled).
    pub last_contact: Instant,
}

/// The filter's maps after a step, computed by the runtime.
#[derive(Debug, Clone, PartialEq)]
pub struct StepMaps {
    pub step: u64,
    pub time_s: f64,
    pub clarity: Vec<f64>,
    pub variance: Vec<f64>,
    /// One map per component.
    pub mean: Vec<Vec<f64>>,
    /// Positions of the readings assimilated, in canonical order.
    pub visits: Vec<[f64; 2]>,
    /// Wall time of the filter work (s).
    pub seconds: f64,
    /// The filter refused the step's update (its error): the maps are the last good state's.
    pub refused: Option<String>,
}

/// Everything known about a ready step; immutable once published.
#[derive(Debug, Clone, PartialEq)]
pub struct StepSnapshot {
    pub step: u64,
    pub time_s: f64,
    pub clarity: Vec<f64>,
    pub variance: Vec<f64>,
    pub mean: Vec<Vec<f64>>,
    pub stats: ClarityStats,
    pub plans: Vec<Option<Plan>>,
    pub visits: Vec<[f64; 2]>,
    pub statuses: Vec<AgentStatus>,
    pub truth_wanted: Option<u32>,
    /// The decisions on the proposals that led to this step.
    pub commits: Vec<CommitBrief>,
}

impl StepSnapshot {
    pub fn state(&self) -> StepState {
        StepState {
            step: self.step,
            time_s: self.time_s,
            clarity: self.clarity.clone(),
            mean: self.mean.clone(),
            plans: self.plans.clone(),
            visits: self.visits.clone(),
            statuses: self.statuses.clone(),
            truth_wanted: self.truth_wanted,
        }
    }
}

/// The true field at a step, one map per component (grid order).
pub type TruthMaps = Arc<Vec<Vec<f64>>>;

/// The readings of a closed step, for the runtime to assimilate.
#[derive(Debug, Clone, PartialEq)]
pub struct StepJob {
    pub step: u64,
    pub time_s: f64,
    pub batch: Vec<Reading>,
}

/// Every change of a mission's state. The journaled ones ([`super::store::journaled`]) are what
/// the store writes and a restart replays, so their serialised form is the storage format.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
#[serde(tag = "change", rename_all = "snake_case")]
pub enum Change {
    RegisterAgent {
        name: Option<String>,
        /// SHA-256 of the agent's token, hex ([`super::auth::hash_token`]).
        token_hash: String,
    },
    Heartbeat {
        agent: u32,
        telemetry: Telemetry,
    },
    /// New readings only (the check filtered out the `duplicates`).
    Readings {
        agent: u32,
        step: Option<u64>,
        readings: Vec<Reading>,
        duplicates: u32,
    },
    /// Contact from an agent that changes nothing else (a repeated proposal).
    Touch {
        agent: u32,
    },
    Propose {
        agent: u32,
        step: u64,
        plan: Option<Plan>,
    },
    /// Lockstep: arbitrate every proposal of the current step.
    Arbitrate,
    MarkLost {
        agents: Vec<u32>,
    },
    Rejoin {
        agent: u32,
    },
    /// Take the pending readings up to the next step time.
    CloseStep,
    /// Derived (the filter's maps): never stored, recomputed by a replay. The journal records
    /// where it happened as [`Change::Assimilated`].
    #[serde(skip)]
    StepReady(StepMaps),
    /// Journal marker: the maps of `step` were published here (a replay applies the recomputed
    /// [`Change::StepReady`] at this point). Applying it changes nothing.
    Assimilated {
        step: u64,
    },
    Truth {
        step: u64,
        components: Vec<Vec<f64>>,
    },
    Pause,
    Resume,
    Finish {
        error: Option<String>,
    },
}

/// What a change produced.
#[derive(Debug, Clone)]
pub enum Effect {
    Nothing,
    /// The new agent's index and first step (the caller holds its token).
    Registered {
        agent: u32,
        first_step: u64,
    },
    Ack(MeasurementAck),
    /// The proposal's outcome if it was decided at once (timed clocks).
    Proposed(Option<ProposalOutcome>),
    /// The first step the rejoined agent takes part in.
    Rejoined(u64),
    Job(StepJob),
    Ready(Arc<StepSnapshot>, StepEvent),
}

/// What the runtime should do next.
#[derive(Debug)]
pub enum Poll {
    /// Nothing until something changes or the instant passes.
    Wait(Option<Instant>),
    /// Assimilate this step.
    Run(StepJob),
}

/// What a proposal check found.
#[derive(Debug, Clone, PartialEq)]
pub enum ProposalCheck {
    /// A new proposal to apply.
    New,
    /// The same proposal is already waiting for arbitration.
    Waiting,
    /// Already decided: the same answer again.
    Decided(ProposalOutcome),
}

/// Per-mission counters for `/metrics`.
#[derive(Debug, Clone, Default)]
pub struct MissionMetrics {
    pub steps: u64,
    pub measurements: u64,
    pub duplicates: u64,
    pub assimilated: u64,
    /// Filter seconds per step: histogram counts per bucket of [`BUCKETS`], sum and count.
    pub buckets: [u64; BUCKETS.len()],
    pub seconds_sum: f64,
    pub seconds_count: u64,
    /// Steps whose update the filter refused, and the latest refusal.
    pub steps_refused: u64,
    pub last_refusal: Option<StepRefusal>,
}

/// Upper bounds (s) of the assimilation histogram's buckets.
pub const BUCKETS: [f64; 9] = [0.001, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 1.0, 5.0];

impl MissionMetrics {
    fn observe(&mut self, seconds: f64) {
        for (b, le) in self.buckets.iter_mut().zip(BUCKETS) {
            if seconds <= le {
                *b += 1;
            }
        }
        self.seconds_sum += seconds;
        self.seconds_count += 1;
    }
}

/// One mission's state.
pub struct MissionCore {
    pub id: u64,
    pub spec: MissionSpec,
    pub grid: Grid,
    pub grid_info: GridInfo,
    pub target: Vec<f64>,
    /// Derived from the spec when the mission is built (not journaled).
    pub feasibility: FeasibilityReport,
    pub status: MissionStatus,
    pub error: Option<String>,
    pub agents: Vec<AgentRecord>,
    arbiter: Arbiter,
    /// The latest ready step.
    pub step: u64,
    pub phase: Phase,
    /// Proposals for the current step (lockstep), by agent.
    proposals: BTreeMap<u32, Option<Plan>>,
    /// Decided proposals of the last steps, for idempotent answers.
    outcomes: BTreeMap<u64, BTreeMap<u32, (Option<Plan>, ProposalOutcome)>>,
    /// Agents that reported step `step + 1`.
    reported: BTreeSet<u32>,
    deadline: Option<Instant>,
    /// Readings must be later than this: the time of the latest closed step.
    closed_time: f64,
    /// Every accepted reading, by (agent, sequence).
    known: HashMap<(u32, u64), Reading>,
    /// Accepted, not yet assimilated.
    pending: Vec<Reading>,
    /// How many of `pending` each agent sent (by agent index).
    pending_per_agent: Vec<usize>,
    /// The most readings the mission may have pending ([`pending_limit`] of its state dimension).
    pub pending_limit: usize,
    snapshots: VecDeque<Arc<StepSnapshot>>,
    truths: BTreeMap<u64, TruthMaps>,
    /// Every step's maps as f32, for replay.
    pub archive: Archive,
    /// Journaled changes applied since the runtime last took them for the store.
    pub journal: Vec<Change>,
    pub history: Vec<HistoryPoint>,
    last_commits: Vec<CommitBrief>,
    /// Timed clocks: wall instant of mission time 0 (moved on by pauses).
    origin: Instant,
    paused_at: Option<Instant>,
    pub metrics: MissionMetrics,
}

/// `s` seconds as a duration, saturating (never panics: NaN and negatives are zero, huge values a
/// century).
pub fn seconds(s: f64) -> Duration {
    const CENTURY: f64 = 100.0 * 365.25 * 86_400.0;
    if s.is_nan() || s <= 0.0 {
        Duration::ZERO
    } else {
        Duration::from_secs_f64(s.min(CENTURY))
    }
}

/// Most reference positions one plan may hold (as many as a nominal trajectory in telemetry).
pub const MAX_PLAN_POSITIONS: usize = crate::api::MAX_NOMINAL;
/// Most reference positions all committed plans of a mission may hold together (every kept step's
/// snapshot copies them: 16 × 100 000 × 16 bytes = 26 MB at most).
pub const MAX_MISSION_PLAN_POSITIONS: usize = 100_000;

/// Whether the segment a–b meets the zone (closed).
fn crosses(zone: &crate::api::NoFlyZone, a: [f64; 2], b: [f64; 2]) -> bool {
    use crate::api::NoFlyZone;
    match zone {
        NoFlyZone::Circle { center, radius_m } => {
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let len2 = dx * dx + dy * dy;
            let s = if len2 > 0.0 {
                (((center[0] - a[0]) * dx + (center[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (px, py) = (a[0] + s * dx, a[1] + s * dy);
            (px - center[0]).hypot(py - center[1]) <= *radius_m
        }
        NoFlyZone::Polygon { vertices } => {
            if zone.contains(a) || zone.contains(b) {
                return true;
            }
            let n = vertices.len();
            (0..n).any(|i| segments_cross(a, b, vertices[i], vertices[(i + 1) % n]))
        }
    }
}

/// Whether segments p1–p2 and q1–q2 intersect (touching counts).
fn segments_cross(p1: [f64; 2], p2: [f64; 2], q1: [f64; 2], q2: [f64; 2]) -> bool {
    let orient = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
    };
    let on = |a: [f64; 2], b: [f64; 2], c: [f64; 2]| {
        c[0] >= a[0].min(b[0])
            && c[0] <= a[0].max(b[0])
            && c[1] >= a[1].min(b[1])
            && c[1] <= a[1].max(b[1])
    };
    let (d1, d2) = (orient(q1, q2, p1), orient(q1, q2, p2));
    let (d3, d4) = (orient(p1, p2, q1), orient(p1, p2, q2));
    if ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0))
        && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
    {
        return true;
    }
    (d1 == 0.0 && on(q1, q2, p1))
        || (d2 == 0.0 && on(q1, q2, p2))
        || (d3 == 0.0 && on(p1, p2, q1))
        || (d4 == 0.0 && on(p1, p2, q2))
}

/// Bitwise equality of two sets of maps.
fn same_maps(a: &[Vec<f64>], b: &[Vec<f64>]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.len() == y.len() && x.iter().zip(y).all(|(u, v)| u.to_bits() == v.to_bits())
        })
}

fn same_reading(a: &Reading, b: &Reading) -> bool {
    a.agent == b.agent
        && a.sequence == b.sequence
        && a.time.to_bits() == b.time.to_bits()
        && a.position[0].to_bits() == b.position[0].to_bits()
        && a.position[1].to_bits() == b.position[1].to_bits()
        && a.values.len() == b.values.len()
        && a.values
            .iter()
            .zip(&b.values)
            .all(|(x, y)| x.to_bits() == y.to_bits())
}

impl MissionCore {
    /// A new mission waiting for its step-0 maps (phase `Assimilating`). `spec` is validated,
    /// `grid` is `spec.grid(..)` and `feasibility` is `feasibility::report(&spec, &grid)`.
    pub fn new(
        id: u64,
        spec: MissionSpec,
        grid: Grid,
        feasibility: FeasibilityReport,
        now: Instant,
    ) -> ApiResult<Self> {
        let grid_info =
            GridInfo::of(&grid).ok_or_else(|| ApiError::internal("mission grids are regular"))?;
        let arbiter = Arbiter::new(0, spec.safety.separation_m)
            .map_err(|e| ApiError::invalid("safety.separation_m", e.to_string()))?;
        let limit = pending_limit(grid.len() * spec.model.temporal.order());
        Ok(Self {
            id,
            target: spec.target_map(&grid),
            feasibility,
            grid_info,
            grid,
            spec,
            status: MissionStatus::Running,
            error: None,
            agents: Vec::new(),
            arbiter,
            step: 0,
            phase: Phase::Assimilating,
            proposals: BTreeMap::new(),
            outcomes: BTreeMap::new(),
            reported: BTreeSet::new(),
            deadline: None,
            closed_time: 0.0,
            known: HashMap::new(),
            pending: Vec::new(),
            pending_per_agent: Vec::new(),
            pending_limit: limit,
            snapshots: VecDeque::new(),
            truths: BTreeMap::new(),
            archive: Archive::new(ARCHIVE_BUDGET),
            journal: Vec::new(),
            history: Vec::new(),
            last_commits: Vec::new(),
            origin: now,
            paused_at: None,
            metrics: MissionMetrics::default(),
        })
    }

    fn dt(&self) -> f64 {
        self.spec.sample_period_s
    }

    /// After a replay at `now`: the clock goes on from the restored step (timed clocks: mission
    /// time t_step now; a paused mission stays paused) and every agent gets a full deadline to
    /// reconnect before it can be marked lost.
    pub fn restarted(&mut self, now: Instant) {
        if let Some(factor) = self.spec.clock.factor() {
            let elapsed = seconds(self.time_of(self.step) / factor);
            self.origin = now.checked_sub(elapsed).unwrap_or(now);
        }
        if self.status == MissionStatus::Paused {
            self.paused_at = Some(now);
        }
        for a in &mut self.agents {
            a.last_contact = now;
        }
        self.deadline = match self.status {
            MissionStatus::Running => self.lockstep_deadline().and_then(|d| now.checked_add(d)),
            _ => None,
        };
    }

    fn lockstep_deadline(&self) -> Option<Duration> {
        match self.spec.clock {
            ClockSpec::Lockstep { deadline_s } => Some(seconds(deadline_s)),
            _ => None,
        }
    }

    fn time_of(&self, step: u64) -> f64 {
        step as f64 * self.dt()
    }

    /// The latest snapshot (there is one once the mission is in the registry).
    pub fn latest(&self) -> Option<Arc<StepSnapshot>> {
        self.snapshots.back().cloned()
    }

    /// The snapshot of step `k`: `Ok(None)` if not ready yet, 410 if no longer kept.
    pub fn snapshot(&self, k: u64) -> ApiResult<Option<Arc<StepSnapshot>>> {
        match (self.snapshots.front(), self.snapshots.back()) {
            (Some(first), _) if k < first.step => Err(ApiError::gone(format!(
                "step {k} is no longer kept (oldest kept: {})",
                first.step
            ))),
            (_, Some(last)) if k <= last.step => {
                Ok(self.snapshots.iter().find(|s| s.step == k).cloned())
            }
            _ => {
                if let Some(n) = self.spec.steps()
                    && k > n
                {
                    return Err(ApiError::gone(format!(
                        "the mission ends at step {n}; step {k} will never be ready"
                    )));
                }
                if k as f64 > crate::api::MAX_STEPS {
                    return Err(ApiError::gone(format!(
                        "step {k} is past the most steps a mission may have ({})",
                        crate::api::MAX_STEPS
                    )));
                }
                if let (MissionStatus::Finished, Some(n)) = (self.status, self.spec.steps())
                    && k > n
                {
                    return Err(ApiError::gone(format!(
                        "the mission finished at step {n}; step {k} will never be ready"
                    )));
                }
                if self.status == MissionStatus::Finished && k > self.step {
                    return Err(ApiError::gone(format!(
                        "the mission finished at step {}; step {k} will never be ready",
                        self.step
                    )));
                }
                Ok(None)
            }
        }
    }

    /// The truth of step `k`, if posted and still kept.
    pub fn truth(&self, k: u64) -> Option<TruthMaps> {
        self.truths.get(&k).cloned()
    }

    /// The latest step with both a kept snapshot and its truth.
    pub fn latest_with_truth(&self) -> Option<(Arc<StepSnapshot>, TruthMaps)> {
        self.snapshots
            .iter()
            .rev()
            .find_map(|s| self.truths.get(&s.step).map(|t| (s.clone(), t.clone())))
    }

    pub fn view(&self) -> MissionView {
        MissionView {
            id: self.id,
            spec: self.spec.clone(),
            status: self.status,
            step: self.step,
            time_s: self.time_of(self.step),
            phase: self.phase,
            agents: self
                .agents
                .iter()
                .enumerate()
                .map(|(i, a)| AgentSummary {
                    agent: i as u32,
                    name: a.name.clone(),
                    status: a.status,
                    first_step: a.first_step,
                })
                .collect(),
            error: self.error.clone(),
            feasibility: self.feasibility.clone(),
            steps_refused: self.metrics.steps_refused,
            last_refusal: self.metrics.last_refusal.clone(),
        }
    }

    pub fn agent_views(&self) -> Vec<AgentView> {
        self.agents
            .iter()
            .enumerate()
            .map(|(i, a)| AgentView {
                agent: i as u32,
                name: a.name.clone(),
                status: a.status,
                first_step: a.first_step,
                telemetry: a.telemetry.clone(),
                plan: self.arbiter.plan(i).cloned(),
                trail: a.trail.iter().copied().collect(),
                readings: a.readings,
                commits: a.commits,
                refusals: a.refusals,
                holds: a.holds,
                readings_refused: a.readings_refused,
                readings_late: a.readings_late,
            })
            .collect()
    }

    fn agent(&self, agent: u32) -> ApiResult<&AgentRecord> {
        self.agents.get(agent as usize).ok_or_else(|| {
            ApiError::not_found(format!(
                "mission {} has no agent {agent} ({} registered)",
                self.id,
                self.agents.len()
            ))
        })
    }

    /// The hash of `agent`'s token, if the agent exists.
    pub fn token_hash(&self, agent: u32) -> Option<&str> {
        self.agents
            .get(agent as usize)
            .map(|a| a.token_hash.as_str())
    }

    /// Counts `n` refused readings of `agent` (`late`: they came after their step closed).
    pub fn count_refused(&mut self, agent: u32, n: u64, late: bool) {
        if let Some(a) = self.agents.get_mut(agent as usize) {
            a.readings_refused += n;
            if late {
                a.readings_late += n;
            }
        }
    }

    /// Marks contact from `agent` (runtime bookkeeping for the timed clocks' silence rule).
    pub fn touch(&mut self, agent: u32, now: Instant) {
        if let Some(a) = self.agents.get_mut(agent as usize) {
            a.last_contact = now;
        }
    }

    pub fn not_finished(&self) -> ApiResult<()> {
        if self.status == MissionStatus::Finished {
            Err(ApiError::conflict(format!(
                "mission {} is finished",
                self.id
            )))
        } else {
            Ok(())
        }
    }

    /// The step a newly (re)joining agent first takes part in.
    fn joining_step(&self) -> u64 {
        match (self.lockstep_deadline(), self.phase) {
            (Some(_), Phase::Proposing) => self.step,
            _ => self.step + 1,
        }
    }

    fn participants(&self) -> Vec<u32> {
        self.agents
            .iter()
            .enumerate()
            .filter(|(_, a)| a.status == AgentStatus::Active && a.first_step <= self.step)
            .map(|(i, _)| i as u32)
            .collect()
    }

    // -----------------------------------------------------------------------------------------
    // Checks: validate a request against the current state; they change nothing.
    // -----------------------------------------------------------------------------------------

    pub fn check_register(&self, name: Option<&str>) -> ApiResult<()> {
        self.not_finished()?;
        if self.agents.len() >= MAX_AGENTS {
            return Err(ApiError::conflict(format!(
                "mission {} already has the maximum of {MAX_AGENTS} agents",
                self.id
            )));
        }
        if let Some(n) = name
            && (n.chars().count() > 200 || n.chars().any(char::is_control))
        {
            return Err(ApiError::invalid(
                "name",
                "at most 200 characters, no control characters",
            ));
        }
        Ok(())
    }

    pub fn check_heartbeat(&self, agent: u32, telemetry: &Telemetry) -> ApiResult<()> {
        self.not_finished()?;
        if self.agent(agent)?.status == AgentStatus::Finished {
            return Err(ApiError::conflict(format!("agent {agent} has finished")));
        }
        telemetry.validate().map_err(ApiError::from)
    }

    /// Validates a batch; returns its new readings (in batch order) and the number of duplicates.
    pub fn check_readings(&self, batch: &MeasurementBatch) -> ApiResult<(Vec<Reading>, u32)> {
        self.not_finished()?;
        let agent = batch.agent;
        let record = self.agent(agent)?;
        if record.status == AgentStatus::Finished {
            return Err(ApiError::conflict(format!("agent {agent} has finished")));
        }
        if batch.readings.len() > crate::api::MAX_BATCH {
            return Err(ApiError::invalid(
                "readings",
                format!("at most {} readings per batch", crate::api::MAX_BATCH),
            ));
        }
        if let (Some(s), Some(_)) = (batch.step, self.lockstep_deadline())
            && s > self.step + 1
        {
            return Err(ApiError::invalid(
                "step",
                format!(
                    "step {s} is beyond the step being measured ({})",
                    self.step + 1
                ),
            ));
        }
        let components = self.spec.model.components;
        let domain = self.grid.domain();
        let latest = self.closed_time + self.dt() + MAX_FUTURE_S.min(0.5 * self.dt());
        let mut fresh: Vec<Reading> = Vec::new();
        let mut in_batch: HashMap<u64, usize> = HashMap::new();
        let mut duplicates = 0;
        for (i, r) in batch.readings.iter().enumerate() {
            let f = |name: &str| format!("readings[{i}].{name}");
            if let Some(a) = r.agent
                && a != agent
            {
                return Err(ApiError::invalid(
                    f("agent"),
                    format!("reading of agent {a} in a batch of agent {agent}"),
                ));
            }
            let reading = Reading {
                agent,
                sequence: r.sequence,
                time: r.time,
                position: r.position,
                values: r.values.clone(),
            };
            // A duplicate is a duplicate whatever the state: retries must stay idempotent.
            let earlier = self
                .known
                .get(&(agent, r.sequence))
                .or_else(|| in_batch.get(&r.sequence).map(|&j| &fresh[j]));
            if let Some(known) = earlier {
                if same_reading(known, &reading) {
                    duplicates += 1;
                    continue;
                }
                return Err(ApiError::conflict(format!(
                    "reading ({agent}, {}) was already received with different content",
                    r.sequence
                ))
                .with_field(f("sequence")));
            }
            if !r.time.is_finite() {
                return Err(ApiError::invalid(f("time"), "must be finite"));
            }
            domain
                .check("position", r.position)
                .map_err(|e| ApiError::invalid(f("position"), e.to_string()))?;
            if r.values.len() != components {
                return Err(ApiError::invalid(
                    f("values"),
                    format!("expected {components} values, got {}", r.values.len()),
                ));
            }
            if let Some(j) = r.values.iter().position(|v| !v.is_finite()) {
                return Err(ApiError::invalid(
                    format!("readings[{i}].values[{j}]"),
                    "must be finite",
                ));
            }
            if r.time <= self.closed_time {
                return Err(ApiError::invalid(
                    f("time"),
                    format!(
                        "time {} s is not after the last closed step time {} s {TOO_LATE}",
                        r.time, self.closed_time
                    ),
                ));
            }
            if r.time > latest {
                return Err(ApiError::invalid(
                    f("time"),
                    format!(
                        "time {} s is in the future (latest accepted now: {latest} s)",
                        r.time
                    ),
                ));
            }
            in_batch.insert(r.sequence, fresh.len());
            fresh.push(reading);
        }
        self.check_pending(agent, fresh.len())?;
        Ok((fresh, duplicates))
    }

    /// Whether `agent` may add `fresh` readings to the pending ones: 413 when no step could ever
    /// hold them, 429 (until the step closes) when the agent's or the mission's pending readings
    /// would pass their limit. Named by `field: "readings"`.
    pub fn check_pending(&self, agent: u32, fresh: usize) -> ApiResult<()> {
        use axum::http::StatusCode;
        let limit = MAX_PENDING_PER_AGENT.min(self.pending_limit);
        if fresh > limit {
            return Err(ApiError::new(
                StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "{fresh} new readings exceed the limit of {limit} readings per agent per step"
                ),
            )
            .with_field("readings"));
        }
        let mine = self
            .pending_per_agent
            .get(agent as usize)
            .copied()
            .unwrap_or(0);
        if mine + fresh > limit {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "agent {agent} has {mine} readings waiting for the step to close; {fresh} more \
                     would pass the limit of {limit} readings per agent per step (retry after the step closes)"
                ),
            )
            .with_field("readings"));
        }
        let all = self.pending.len();
        if all + fresh > self.pending_limit {
            return Err(ApiError::new(
                StatusCode::TOO_MANY_REQUESTS,
                format!(
                    "mission {} has {all} readings waiting for the step to close; {fresh} more \
                     would pass its limit of {} readings per step (retry after the step closes)",
                    self.id, self.pending_limit
                ),
            )
            .with_field("readings"));
        }
        Ok(())
    }

    /// Whether a journaled change can be replayed: the limits a live request is checked against
    /// (an older server may have journaled readings past them, whose update could not be run).
    pub fn check_replay(&self, change: &Change) -> Result<(), String> {
        match change {
            Change::Readings {
                agent, readings, ..
            } => {
                if *agent as usize >= self.agents.len() {
                    return Err(format!("readings of agent {agent}, who is not registered"));
                }
                if readings.iter().any(|r| r.agent != *agent) {
                    return Err(format!(
                        "readings of another agent in agent {agent}'s batch"
                    ));
                }
                self.check_pending(*agent, readings.len())
                    .map_err(|e| e.message)
            }
            _ => Ok(()),
        }
    }

    pub fn check_propose(
        &self,
        agent: u32,
        step: u64,
        plan: &Option<Plan>,
    ) -> ApiResult<ProposalCheck> {
        let record = self.agent(agent)?;
        if let Some((p, outcome)) = self.outcomes.get(&step).and_then(|m| m.get(&agent)) {
            return if p == plan {
                Ok(ProposalCheck::Decided(outcome.clone()))
            } else {
                Err(ApiError::conflict(format!(
                    "agent {agent} already proposed a different plan for step {step}"
                )))
            };
        }
        self.not_finished()?;
        match record.status {
            AgentStatus::Active => {}
            AgentStatus::Lost => {
                return Err(ApiError::conflict(format!(
                    "agent {agent} is lost; POST .../agents/{agent}/rejoin first"
                )));
            }
            AgentStatus::Finished => {
                return Err(ApiError::conflict(format!("agent {agent} has finished")));
            }
        }
        let lockstep = self.lockstep_deadline().is_some();
        if step > self.step || (lockstep && step == self.step && self.phase == Phase::Assimilating)
        {
            return Err(ApiError::conflict(format!(
                "step {step} is not ready (latest ready: {})",
                self.step
            )));
        }
        if step < self.step || (lockstep && self.phase != Phase::Proposing) {
            return Err(ApiError::conflict(format!(
                "the proposals of step {step} were already arbitrated without agent {agent}'s"
            )));
        }
        if lockstep {
            if record.first_step > step {
                return Err(ApiError::conflict(format!(
                    "agent {agent} takes part from step {}",
                    record.first_step
                )));
            }
            if let Some(p) = self.proposals.get(&agent) {
                return if p == plan {
                    Ok(ProposalCheck::Waiting)
                } else {
                    Err(ApiError::conflict(format!(
                        "agent {agent} already proposed a different plan for step {step}"
                    )))
                };
            }
        }
        if let Some(p) = plan {
            self.check_plan(agent, p)?;
        }
        Ok(ProposalCheck::New)
    }

    /// A plan the fleet may hold: at most [`MAX_PLAN_POSITIONS`] positions, every reference
    /// position and its rest disc's centre inside the domain (the geofence), and no segment of the
    /// reference (nor the rest centre) inside a no-fly zone. 422 naming the position and the reason.
    pub fn check_plan(&self, agent: u32, plan: &Plan) -> ApiResult<()> {
        let positions = plan.track.positions();
        if positions.len() > MAX_PLAN_POSITIONS {
            return Err(ApiError::invalid(
                "plan.track.positions",
                format!(
                    "{} positions; at most {MAX_PLAN_POSITIONS} per plan",
                    positions.len()
                ),
            ));
        }
        // The other agents' plans, committed or waiting for arbitration: this agent's own is
        // replaced.
        let held: usize = (0..self.agents.len())
            .filter(|i| *i != agent as usize)
            .filter_map(|i| self.arbiter.plan(i))
            .chain(
                self.proposals
                    .iter()
                    .filter(|(a, _)| **a != agent)
                    .filter_map(|(_, p)| p.as_ref()),
            )
            .map(|p| p.track.positions().len())
            .sum();
        if held + positions.len() > MAX_MISSION_PLAN_POSITIONS {
            return Err(ApiError::new(
                axum::http::StatusCode::PAYLOAD_TOO_LARGE,
                format!(
                    "the mission's committed plans hold {held} positions; {} more would pass its \
                     limit of {MAX_MISSION_PLAN_POSITIONS}",
                    positions.len()
                ),
            )
            .with_field("plan.track.positions"));
        }
        let domain = self.grid.domain();
        let rest = plan.track.rest().center;
        let points: Vec<[f64; 2]> = positions.iter().map(|q| [q.x, q.y]).collect();
        for (i, p) in points.iter().enumerate() {
            if !domain.contains(*p) {
                return Err(ApiError::invalid(
                    format!("plan.track.positions[{i}]"),
                    format!(
                        "({}, {}) is outside the mission's domain (the geofence)",
                        p[0], p[1]
                    ),
                ));
            }
        }
        if !domain.contains([rest.x, rest.y]) {
            return Err(ApiError::invalid(
                "plan.track.rest.center",
                format!(
                    "({}, {}) is outside the mission's domain (the geofence)",
                    rest.x, rest.y
                ),
            ));
        }
        for (z, zone) in self.spec.safety.no_fly.iter().enumerate() {
            if zone.contains([rest.x, rest.y]) {
                return Err(ApiError::invalid(
                    "plan.track.rest.center",
                    format!("the rest position is inside no-fly zone {z}"),
                ));
            }
            for (i, w) in points.windows(2).enumerate() {
                if crosses(zone, w[0], w[1]) {
                    return Err(ApiError::invalid(
                        format!("plan.track.positions[{}]", i + 1),
                        format!(
                            "the plan's segment {i}-{} passes through no-fly zone {z}",
                            i + 1
                        ),
                    ));
                }
            }
            if let [only] = points[..]
                && zone.contains(only)
            {
                return Err(ApiError::invalid(
                    "plan.track.positions[0]",
                    format!("the plan's position is inside no-fly zone {z}"),
                ));
            }
        }
        Ok(())
    }

    /// The decision on `agent`'s proposal for `step`, once made.
    pub fn outcome(&self, agent: u32, step: u64) -> Option<ProposalOutcome> {
        self.outcomes
            .get(&step)
            .and_then(|m| m.get(&agent))
            .map(|(_, o)| o.clone())
    }

    /// Whether `agent`'s proposal for `step` will never be decided (the mission finished or moved
    /// on without it).
    pub fn proposal_dropped(&self, agent: u32, step: u64) -> bool {
        self.outcome(agent, step).is_none()
            && (self.step > step || self.status == MissionStatus::Finished)
    }

    pub fn check_rejoin(&self, agent: u32) -> ApiResult<()> {
        self.not_finished()?;
        if self.agent(agent)?.status == AgentStatus::Finished {
            return Err(ApiError::conflict(format!("agent {agent} has finished")));
        }
        Ok(())
    }

    pub fn check_truth(&self, upload: &TruthUpload) -> ApiResult<()> {
        if !self.spec.is_simulated() {
            return Err(ApiError::conflict(format!(
                "mission {} is not simulated (it has no source): it has no truth",
                self.id
            )));
        }
        if self.snapshot(upload.step)?.is_none() {
            return Err(
                ApiError::conflict(format!("step {} is not ready yet", upload.step))
                    .with_field("step"),
            );
        }
        let n = self.spec.model.components;
        if upload.components.len() != n {
            return Err(ApiError::invalid(
                "components",
                format!("expected {n} maps, got {}", upload.components.len()),
            ));
        }
        for (c, map) in upload.components.iter().enumerate() {
            if map.len() != self.grid.len() {
                return Err(ApiError::invalid(
                    format!("components[{c}]"),
                    format!("expected {} values, got {}", self.grid.len(), map.len()),
                ));
            }
            if let Some(j) = map.iter().position(|v| !v.is_finite()) {
                return Err(ApiError::invalid(
                    format!("components[{c}][{j}]"),
                    "must be finite",
                ));
            }
        }
        if let Some(known) = self.truths.get(&upload.step)
            && !same_maps(known, &upload.components)
        {
            return Err(ApiError::conflict(format!(
                "the truth of step {} was already received with other values",
                upload.step
            ))
            .with_field("components"));
        }
        Ok(())
    }

    pub fn check_pause(&self) -> ApiResult<()> {
        self.not_finished()
    }

    // -----------------------------------------------------------------------------------------
    // The one place the state changes.
    // -----------------------------------------------------------------------------------------

    /// Applies a checked change, and queues it for the store if it is journaled.
    pub fn apply(&mut self, change: Change, now: Instant) -> Effect {
        if let Change::StepReady(maps) = &change {
            self.journal.push(Change::Assimilated { step: maps.step });
        } else if super::store::journaled(&change) {
            self.journal.push(change.clone());
        }
        match change {
            Change::RegisterAgent { name, token_hash } => {
                let first_step = self.joining_step();
                let index = self.arbiter.add_agent() as u32;
                self.agents.push(AgentRecord {
                    name,
                    token_hash,
                    status: AgentStatus::Active,
                    first_step,
                    telemetry: None,
                    trail: VecDeque::with_capacity(TRAIL),
                    readings: 0,
                    commits: 0,
                    refusals: 0,
                    holds: 0,
                    readings_refused: 0,
                    readings_late: 0,
                    last_contact: now,
                });
                Effect::Registered {
                    agent: index,
                    first_step,
                }
            }
            Change::Heartbeat { agent, telemetry } => {
                if let Some(a) = self.agents.get_mut(agent as usize) {
                    a.telemetry = Some(telemetry);
                    a.last_contact = now;
                }
                Effect::Nothing
            }
            Change::Touch { agent } => {
                self.touch(agent, now);
                Effect::Nothing
            }
            Change::Readings {
                agent,
                step,
                readings,
                duplicates,
            } => {
                self.metrics.duplicates += u64::from(duplicates);
                let accepted = readings.len() as u32;
                if let Some(a) = self.agents.get_mut(agent as usize) {
                    a.last_contact = now;
                    a.readings += readings.len() as u64;
                    for r in &readings {
                        if a.trail.len() == TRAIL {
                            a.trail.pop_front();
                        }
                        a.trail.push_back(r.position);
                    }
                }
                self.metrics.measurements += readings.len() as u64;
                if self.pending_per_agent.len() <= agent as usize {
                    self.pending_per_agent.resize(agent as usize + 1, 0);
                }
                self.pending_per_agent[agent as usize] += readings.len();
                for r in readings {
                    self.known.insert((r.agent, r.sequence), r.clone());
                    self.pending.push(r);
                }
                if step == Some(self.step + 1) && self.phase != Phase::Assimilating {
                    self.reported.insert(agent);
                }
                Effect::Ack(MeasurementAck {
                    accepted,
                    duplicates,
                })
            }
            Change::Propose { agent, step, plan } => {
                if let Some(a) = self.agents.get_mut(agent as usize) {
                    a.last_contact = now;
                }
                if self.lockstep_deadline().is_some() {
                    if self.deadline.is_none() {
                        self.deadline = self.lockstep_deadline().and_then(|d| now.checked_add(d));
                    }
                    self.proposals.insert(agent, plan);
                    Effect::Proposed(None)
                } else {
                    // Timed clocks: decided on arrival, from the later of t_k and the plan's start.
                    let t = plan
                        .as_ref()
                        .map_or(0.0, |p| p.track.t0())
                        .max(self.time_of(step));
                    let outcome = self.decide(agent, step, plan, t);
                    self.last_commits.push(CommitBrief {
                        agent,
                        accepted: outcome.accepted,
                    });
                    Effect::Proposed(Some(outcome))
                }
            }
            Change::Arbitrate => {
                let proposals = std::mem::take(&mut self.proposals);
                let step = self.step;
                self.last_commits.clear();
                let t = self.time_of(step);
                for (agent, plan) in proposals {
                    let outcome = self.decide(agent, step, plan, t);
                    self.last_commits.push(CommitBrief {
                        agent,
                        accepted: outcome.accepted,
                    });
                }
                self.phase = Phase::Measuring;
                self.deadline = self.lockstep_deadline().and_then(|d| now.checked_add(d));
                Effect::Nothing
            }
            Change::MarkLost { agents } => {
                for i in agents {
                    if let Some(a) = self.agents.get_mut(i as usize)
                        && a.status == AgentStatus::Active
                    {
                        a.status = AgentStatus::Lost;
                    }
                }
                Effect::Nothing
            }
            Change::Rejoin { agent } => {
                let first = self.joining_step();
                match self.agents.get_mut(agent as usize) {
                    Some(a) if a.status == AgentStatus::Lost => {
                        a.status = AgentStatus::Active;
                        a.first_step = first;
                        a.last_contact = now;
                        Effect::Rejoined(first)
                    }
                    Some(a) => {
                        a.last_contact = now;
                        Effect::Rejoined(a.first_step.max(self.step))
                    }
                    None => Effect::Nothing,
                }
            }
            Change::CloseStep => {
                let step = self.step + 1;
                let time_s = self.time_of(step);
                let (batch, rest): (Vec<Reading>, Vec<Reading>) = std::mem::take(&mut self.pending)
                    .into_iter()
                    .partition(|r| r.time <= time_s);
                self.pending = rest;
                self.pending_per_agent.iter_mut().for_each(|n| *n = 0);
                for r in &self.pending {
                    if let Some(n) = self.pending_per_agent.get_mut(r.agent as usize) {
                        *n += 1;
                    }
                }
                self.closed_time = time_s;
                self.phase = Phase::Assimilating;
                self.reported.clear();
                self.deadline = None;
                Effect::Job(StepJob {
                    step,
                    time_s,
                    batch,
                })
            }
            Change::StepReady(maps) => self.step_ready(maps, now),
            Change::Assimilated { .. } => Effect::Nothing,
            Change::Truth { step, components } => {
                let rmse = self.snapshots.iter().find(|s| s.step == step).map(|s| {
                    s.mean
                        .iter()
                        .zip(&components)
                        .map(|(m, t)| crate::mission::mean_squared_error(m, t))
                        .sum::<f64>()
                        .sqrt()
                });
                if let Some(h) = self.history.get_mut(step as usize) {
                    h.rmse = rmse;
                }
                self.archive.put_truth(step, &components);
                self.truths.insert(step, Arc::new(components));
                Effect::Nothing
            }
            Change::Pause => {
                if self.status == MissionStatus::Running {
                    self.status = MissionStatus::Paused;
                    self.paused_at = Some(now);
                }
                Effect::Nothing
            }
            Change::Resume => {
                if self.status == MissionStatus::Paused {
                    self.status = MissionStatus::Running;
                    if let Some(p) = self.paused_at.take() {
                        self.origin += now.saturating_duration_since(p);
                    }
                    if self.deadline.is_some() {
                        self.deadline = self.lockstep_deadline().and_then(|d| now.checked_add(d));
                    }
                    for a in &mut self.agents {
                        a.last_contact = now;
                    }
                }
                Effect::Nothing
            }
            Change::Finish { error } => {
                self.finish(error);
                Effect::Nothing
            }
        }
    }

    fn finish(&mut self, error: Option<String>) {
        self.status = MissionStatus::Finished;
        if error.is_some() {
            self.error = error;
        }
        self.deadline = None;
        for a in &mut self.agents {
            a.status = AgentStatus::Finished;
        }
    }

    /// The arbiter's decision on one proposal, recorded for idempotent answers.
    fn decide(&mut self, agent: u32, step: u64, plan: Option<Plan>, t: f64) -> ProposalOutcome {
        let outcome = match &plan {
            None => ProposalOutcome {
                accepted: false,
                reason: Some("held: no new plan proposed".into()),
            },
            Some(p) => match self.arbiter.propose(agent as usize, p.clone(), t) {
                Ok(()) => ProposalOutcome {
                    accepted: true,
                    reason: None,
                },
                Err(r) => ProposalOutcome {
                    accepted: false,
                    reason: Some(r.to_string()),
                },
            },
        };
        if let Some(a) = self.agents.get_mut(agent as usize) {
            match (&plan, outcome.accepted) {
                (None, _) => a.holds += 1,
                (Some(_), true) => a.commits += 1,
                (Some(_), false) => a.refusals += 1,
            }
        }
        self.outcomes
            .entry(step)
            .or_default()
            .insert(agent, (plan, outcome.clone()));
        outcome
    }

    fn step_ready(&mut self, maps: StepMaps, _now: Instant) -> Effect {
        let stats = ClarityStats::of(&maps.clarity, &self.target).unwrap_or(ClarityStats {
            mean: f64::NAN,
            p5: f64::NAN,
            min: f64::NAN,
            fraction_at_target: f64::NAN,
        });
        let statuses: Vec<AgentStatus> = self.agents.iter().map(|a| a.status).collect();
        let truth_wanted = self
            .spec
            .is_simulated()
            .then(|| statuses.iter().position(|s| *s == AgentStatus::Active))
            .flatten()
            .map(|i| i as u32);
        let commits = std::mem::take(&mut self.last_commits);
        self.metrics.steps += u64::from(maps.step > 0);
        if maps.step > 0 {
            self.metrics.observe(maps.seconds);
        }
        self.metrics.assimilated += maps.visits.len() as u64;
        if let Some(message) = maps.refused {
            self.metrics.steps_refused += 1;
            self.metrics.last_refusal = Some(StepRefusal {
                step: maps.step,
                message,
            });
        }
        let snapshot = Arc::new(StepSnapshot {
            step: maps.step,
            time_s: maps.time_s,
            clarity: maps.clarity,
            variance: maps.variance,
            mean: maps.mean,
            stats,
            plans: self.arbiter.plans().cloned().collect(),
            visits: maps.visits,
            statuses,
            truth_wanted,
            commits: commits.clone(),
        });
        let archived = self
            .agents
            .iter()
            .enumerate()
            .map(|(i, a)| {
                let plan = snapshot.plans.get(i).and_then(Option::as_ref);
                let committed: Vec<[f64; 2]> = plan.map_or_else(Vec::new, |p| {
                    p.track.positions().iter().map(|q| [q.x, q.y]).collect()
                });
                let nominal = a.telemetry.as_ref().map_or(&[][..], |t| &t.nominal[..]);
                ArchivedAgent::new(a.trail.back().copied(), &committed, nominal)
            })
            .collect();
        self.archive.push(
            snapshot.step,
            snapshot.time_s,
            &snapshot.clarity,
            &snapshot.mean,
            archived,
        );
        self.step = snapshot.step;
        self.phase = Phase::Proposing;
        self.proposals.clear();
        self.deadline = None;
        self.snapshots.push_back(snapshot.clone());
        while self.snapshots.len() > KEPT_STEPS {
            self.snapshots.pop_front();
        }
        let oldest = self.snapshots.front().map_or(0, |s| s.step);
        self.truths.retain(|k, _| *k >= oldest);
        self.outcomes
            .retain(|k, _| *k + KEPT_STEPS as u64 >= self.step);
        self.history.push(HistoryPoint {
            step: snapshot.step,
            time_s: snapshot.time_s,
            mean: stats.mean,
            p5: stats.p5,
            min: stats.min,
            fraction_at_target: stats.fraction_at_target,
            rmse: None,
        });
        let event = StepEvent {
            step: snapshot.step,
            time_s: snapshot.time_s,
            stats: self.stats_view(&snapshot, stats, snapshot.clarity.len()),
            agents: self
                .agents
                .iter()
                .enumerate()
                .map(|(i, a)| AgentBrief {
                    agent: i as u32,
                    status: a.status,
                    position: a.telemetry.as_ref().map(|t| t.position),
                    battery: a.telemetry.as_ref().map(|t| t.battery),
                    commits: a.commits,
                    holds: a.holds,
                })
                .collect(),
            commits,
        };
        if let Some(n) = self.spec.steps()
            && self.step >= n
        {
            self.finish(None);
        }
        Effect::Ready(snapshot, event)
    }

    pub fn stats_view(&self, s: &StepSnapshot, stats: ClarityStats, cells: usize) -> StatsView {
        StatsView {
            step: s.step,
            time_s: s.time_s,
            mean: stats.mean,
            p5: stats.p5,
            min: stats.min,
            fraction_at_target: stats.fraction_at_target,
            cells,
        }
    }

    /// Advances the clock as far as it can go now: marks silent agents lost, arbitrates, closes
    /// the step. Returns the step to assimilate, or when to look again.
    pub fn poll(&mut self, now: Instant) -> Poll {
        if self.status != MissionStatus::Running || self.phase == Phase::Assimilating {
            return Poll::Wait(None);
        }
        match self.spec.clock.factor() {
            None => self.poll_lockstep(now),
            Some(factor) => self.poll_timed(now, factor),
        }
    }

    fn poll_lockstep(&mut self, now: Instant) -> Poll {
        let expired = self.deadline.is_some_and(|d| now >= d);
        if self.phase == Phase::Proposing {
            let participants = self.participants();
            if participants.is_empty() {
                return Poll::Wait(None);
            }
            let missing: Vec<u32> = participants
                .into_iter()
                .filter(|a| !self.proposals.contains_key(a))
                .collect();
            if !missing.is_empty() {
                if !expired {
                    return Poll::Wait(self.deadline);
                }
                self.apply(Change::MarkLost { agents: missing }, now);
            }
            self.apply(Change::Arbitrate, now);
        }
        let expired = self.deadline.is_some_and(|d| now >= d);
        let participants = self.participants();
        let missing: Vec<u32> = participants
            .iter()
            .copied()
            .filter(|a| !self.reported.contains(a))
            .collect();
        if !missing.is_empty() {
            if !expired {
                return Poll::Wait(self.deadline);
            }
            self.apply(Change::MarkLost { agents: missing }, now);
        } else if participants.is_empty()
            && !self.agents.iter().any(|a| a.status == AgentStatus::Active)
        {
            return Poll::Wait(None);
        }
        match self.apply(Change::CloseStep, now) {
            Effect::Job(job) => Poll::Run(job),
            _ => Poll::Wait(None),
        }
    }

    fn poll_timed(&mut self, now: Instant, factor: f64) -> Poll {
        let dt = self.dt();
        let silence = seconds((3.0 * dt / factor).max(10.0));
        let silent: Vec<u32> = self
            .agents
            .iter()
            .enumerate()
            .filter(|(_, a)| {
                a.status == AgentStatus::Active
                    && now.saturating_duration_since(a.last_contact) > silence
            })
            .map(|(i, _)| i as u32)
            .collect();
        if !silent.is_empty() {
            self.apply(Change::MarkLost { agents: silent }, now);
        }
        // A due time past what an Instant can hold never comes. The step closes a lag after it
        // is due, so readings still on their way (a busy server, a slow network) make it in.
        let lag = (LAG_FRACTION * dt / factor).min(MAX_LAG_S);
        let Some(due) = self
            .origin
            .checked_add(seconds(self.time_of(self.step + 1) / factor + lag))
        else {
            return Poll::Wait(None);
        };
        if now >= due {
            return match self.apply(Change::CloseStep, now) {
                Effect::Job(job) => Poll::Run(job),
                _ => Poll::Wait(None),
            };
        }
        let next_silence = self
            .agents
            .iter()
            .filter(|a| a.status == AgentStatus::Active)
            .filter_map(|a| a.last_contact.checked_add(silence))
            .min();
        Poll::Wait(Some(next_silence.map_or(due, |s| s.min(due))))
    }

    /// Pending readings (accepted, not yet assimilated).
    pub fn pending(&self) -> usize {
        self.pending.len()
    }

    /// Agents by status: (active, lost, finished).
    pub fn agent_counts(&self) -> [usize; 3] {
        let mut c = [0; 3];
        for a in &self.agents {
            c[match a.status {
                AgentStatus::Active => 0,
                AgentStatus::Lost => 1,
                AgentStatus::Finished => 2,
            }] += 1;
        }
        c
    }
}
