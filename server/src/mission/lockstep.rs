//! The state of one mission and every change to it (design.md "Data flow", "Time").
//!
//! [`MissionCore`] is plain data behind the mission's lock: no I/O, no awaiting, nothing slow. Every
//! change of state is a [`Change`] passed to [`MissionCore::apply`], the one place a store will
//! journal, and only after a `check_*` function validated the request against the current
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
//!
//! # Late readings
//!
//! Under every clock a reading that comes after its step closed is still accepted while it is later
//! than the horizon, the time of [`crate::mission::lag::horizon_step`] of the latest closed step (at least
//! 4 steps back): it goes with the next step's readings, and the runtime's fixed-lag buffer
//! assimilates it at its own time. Only an older one is refused as too late, and counted.

use std::collections::{BTreeMap, BTreeSet, HashMap, VecDeque};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use crate::api::{
    AgentBrief, AgentStatus, AgentSummary, AgentView, ClockSpec, CommitBrief, FeasibilityReport,
    GridInfo, HistoryPoint, MeasurementAck, MeasurementBatch, MissionSpec, MissionStatus,
    MissionView, Phase, ProposalOutcome, ReadingIn, StatsView, StepEvent, StepFormat, StepRefusal,
    StepState, Telemetry, TruthUpload,
};
use crate::mission::plan::Plan;
use crate::mission::step::{Arbiter, ClarityStats, Reading, StepRefused, refusal_message};
use crate::model::grid::Grid;

use super::archive::{ARCHIVE_BUDGET, AgentCounts, Archive, ArchivedAgent};
use super::refusal::{Checked, Refusal, RefusalKind};

/// Positions kept in an agent's trail.
pub const TRAIL: usize = 200;
/// Step snapshots (and truths) kept for `GET .../steps/{k}` and the error maps; older steps answer
/// 410.
pub const KEPT_STEPS: usize = 16;
pub use crate::mission::step::MAX_AGENTS;
/// What the refusal of a reading that came after its step closed says.
pub const TOO_LATE: &str = "(too late)";

/// Timed clocks: how long after its due time a step stays open for readings still on their way,
/// as a fraction of a step's wall time, and at most [`MAX_LAG_S`] seconds.
pub const LAG_FRACTION: f64 = 0.5;
pub const MAX_LAG_S: f64 = 2.0;

/// Most seconds a reading may lie beyond the next step time.
pub const MAX_FUTURE_S: f64 = 1.0;

/// Closed steps whose readings are always remembered whole (with the pending ones) for
/// idempotency: as many as the step snapshots kept, the steps an agent that lags or retries can
/// still fetch (`GET .../steps/{k}`) and so still resend the readings of. Older steps are
/// remembered whole too while the mission remembers at most [`REMEMBERED_READINGS`]; past that
/// the oldest are forgotten, their readings remembered only by their sequences, in their agents'
/// [`SequenceSet`]s. So at most 17 × the mission's per-step limit are remembered whole (the
/// pending readings and 16 steps of them; [`REMEMBERED_READINGS`] is below that).
pub const REMEMBERED_STEPS: usize = KEPT_STEPS;
// A late reading within the horizon must still be recognised as a duplicate when resent.
const _: () = assert!(REMEMBERED_STEPS as u64 >= 2 * crate::mission::lag::CHECKPOINT_PERIOD);
/// Readings a mission remembers whole, whatever their age, before it forgets old steps' content:
/// a mission that never passes it answers a resend with other content with 409 at any time.
pub const REMEMBERED_READINGS: usize = 10_000;
/// Most points the per-step history keeps (`GET .../history`; 64 bytes each, 6.4 MB). Past it
/// every other point before the last [`KEPT_STEPS`] is dropped (the first stays), as the archive
/// thins its maps, so a long mission keeps an evenly thinned series.
pub const MAX_HISTORY: usize = 100_000;
/// Most intervals of forgotten sequences remembered per agent. An agent that numbers its readings
/// contiguously (as `clarity-agent` does) needs one; past this the two closest are merged.
pub const MAX_SEQUENCE_INTERVALS: usize = 64;

/// Most readings one agent may have waiting for assimilation: accepted and not yet taken by a
/// closed step (they span the step being measured and at most the first second of the next, so
/// this bounds one agent's readings per step). A batch larger than this alone is refused with 413,
/// one that would pass it with 429 until the step closes (server/docs/api.md "Limits").
pub const MAX_PENDING_PER_AGENT: usize = 1_000;
/// The work one step's update may take, as readings × (filter state dimension)²: a dense update
/// costs about 4 n² flops per reading whatever the block size ([`crate::mission::step::ASSIMILATION_BLOCK`]),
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
    /// Readings refused, and of those the late ones. A refused request writes nothing: the
    /// counts are journaled with the next step close ([`Change::CloseStep`]).
    pub readings_refused: u64,
    pub readings_late: u64,
    /// `(readings_refused, readings_late)` as last journaled.
    pub refused_journaled: (u64, u64),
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
    /// Why the filter refused (part of) the step's update, in order: the maps are the last good
    /// state's.
    pub refused: Vec<StepRefused>,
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
    /// [`StepSnapshot::state`] as JSON, written once for all the agents that ask for it.
    pub encoded: EncodedState,
}

/// A step's [`StepState`] in its wire forms ([`StepFormat`]), each written once and shared by
/// every request for it: every agent reads the whole maps every step (a large mission's are 10 MB
/// of JSON, which 50 agents each serialising took the server a second a step, and gigabytes of
/// buffers). Not part of a snapshot's value: two snapshots are equal whether or not either has
/// been encoded.
#[derive(Default, Clone)]
pub struct EncodedState {
    json: OnceLock<Result<Arc<[u8]>, String>>,
    f64: OnceLock<Result<Arc<[u8]>, String>>,
}

impl PartialEq for EncodedState {
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

impl std::fmt::Debug for EncodedState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let written = |c: &OnceLock<_>| c.get().is_some();
        f.debug_struct("EncodedState")
            .field("json", &written(&self.json))
            .field("f64", &written(&self.f64))
            .finish()
    }
}

impl StepSnapshot {
    /// The step's state in `format`, written by the first call; a call while it is being written
    /// waits for it (so call it off the async runtime's threads).
    pub fn state_body(&self, format: StepFormat) -> Result<Arc<[u8]>, String> {
        let cell = match format {
            StepFormat::Json => &self.encoded.json,
            StepFormat::F64 => &self.encoded.f64,
        };
        cell.get_or_init(|| {
            let state = self.state();
            match format {
                StepFormat::Json => serde_json::to_vec(&state),
                StepFormat::F64 => state.to_f64_body(),
            }
            .map(Arc::from)
            .map_err(|e| e.to_string())
        })
        .clone()
    }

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

/// Every change of a mission's state. The journaled ones ([`Change::is_journaled`]) are what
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
    /// Take the pending readings up to the next step time. Carries the refusal counts of the
    /// agents whose counts changed since they were last journaled (a refused request writes
    /// nothing); a replay restores them from here.
    CloseStep {
        #[serde(default, skip_serializing_if = "Vec::is_empty")]
        refused: Vec<RefusedCount>,
    },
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

impl Change {
    /// Whether the change goes into the journal: everything but the derived maps and heartbeats.
    pub fn is_journaled(&self) -> bool {
        !matches!(
            self,
            Change::StepReady(_) | Change::Heartbeat { .. } | Change::Touch { .. }
        )
    }
}

/// An agent's refused readings so far, and of them the late ones.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RefusedCount {
    pub agent: u32,
    pub refused: u64,
    pub late: u64,
}

/// A set of sequence numbers as sorted, disjoint, non-adjacent closed intervals, at most
/// [`MAX_SEQUENCE_INTERVALS`] of them: the sequences of one agent's readings whose content the
/// mission no longer remembers. Contiguous numbering is one interval whatever its length. Past the
/// cap the two intervals with the smallest gap between them are merged, so the set then holds
/// sequences that were never accepted (see [`MissionCore::check_readings`] for why that is safe).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SequenceSet {
    intervals: Vec<(u64, u64)>,
}

impl SequenceSet {
    /// How many intervals it holds.
    pub fn len(&self) -> usize {
        self.intervals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.intervals.is_empty()
    }

    /// The intervals, lowest first.
    pub fn intervals(&self) -> &[(u64, u64)] {
        &self.intervals
    }

    /// The first interval whose lower end is above `s`.
    fn after(&self, s: u64) -> usize {
        self.intervals.partition_point(|&(lo, _)| lo <= s)
    }

    pub fn contains(&self, s: u64) -> bool {
        let i = self.after(s);
        i > 0 && self.intervals[i - 1].1 >= s
    }

    pub fn insert(&mut self, s: u64) {
        let i = self.after(s);
        if i > 0 && self.intervals[i - 1].1 >= s {
            return;
        }
        // Below: every interval before i ends below s, the one at i starts above it, so neither
        // `hi + 1` nor `s + 1` overflows.
        let left = i > 0 && self.intervals[i - 1].1 + 1 == s;
        let right = i < self.intervals.len() && s + 1 == self.intervals[i].0;
        match (left, right) {
            (true, true) => {
                self.intervals[i - 1].1 = self.intervals[i].1;
                self.intervals.remove(i);
            }
            (true, false) => self.intervals[i - 1].1 = s,
            (false, true) => self.intervals[i].0 = s,
            (false, false) => {
                self.intervals.insert(i, (s, s));
                if self.intervals.len() > MAX_SEQUENCE_INTERVALS {
                    self.merge_closest();
                }
            }
        }
    }

    /// Merges the two neighbours with the smallest gap (the lowest such pair on ties).
    fn merge_closest(&mut self) {
        let gap = |j: usize| self.intervals[j + 1].0 - self.intervals[j].1;
        if let Some(j) = (0..self.intervals.len().saturating_sub(1)).min_by_key(|&j| gap(j)) {
            self.intervals[j].1 = self.intervals[j + 1].1;
            self.intervals.remove(j + 1);
        }
    }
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
    /// The time of the latest closed step.
    closed_time: f64,
    /// Readings must be later than this: the time of the oldest step the filter can go back to
    /// once the latest closed step is assimilated ([`crate::mission::lag::horizon_step`]).
    horizon: f64,
    /// The accepted readings remembered whole, by (agent, sequence): the pending ones and those
    /// of the last [`REMEMBERED_STEPS`] closed steps, and of older steps while there are at most
    /// [`REMEMBERED_READINGS`].
    known: HashMap<(u32, u64), Reading>,
    /// The keys in `known` of each of those closed steps, with the step's time, oldest first.
    remembered_steps: VecDeque<(f64, Vec<(u32, u64)>)>,
    /// Per agent, the sequences of its older readings, whose content is forgotten.
    forgotten: Vec<SequenceSet>,
    /// The time of the newest step whose readings were forgotten: every forgotten reading's time
    /// is at or before it.
    forgotten_until: f64,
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
    /// One point a step, sorted by step; thinned past [`MAX_HISTORY`] points.
    pub history: Vec<HistoryPoint>,
    last_commits: Vec<CommitBrief>,
    /// Timed clocks: wall instant of mission time 0 (moved on by pauses); the clock stands at 0 until
    /// the first agent registers, and then starts from that instant.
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
            let v = |p: [f64; 2]| nalgebra::Vector2::new(p[0], p[1]);
            crate::mission::plan::segment_distance(&v(*center), &v(a), &v(b)) <= *radius_m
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

/// Drops every other point of `history` but the first and the last `recent` ones (those of the
/// kept steps, whose truth may still come).
fn thin(history: &mut Vec<HistoryPoint>, recent: usize) {
    let old = history.len().saturating_sub(recent);
    let mut i = 0;
    history.retain(|_| {
        let keep = i % 2 == 0 || i >= old;
        i += 1;
        keep
    });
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

/// `r`, the `i`th reading of a batch of `agent`, as the agent's own: a batch speaks for one agent
/// only, so a reading that names another is refused.
fn reading_of(agent: u32, i: usize, r: &ReadingIn) -> Checked<Reading> {
    if let Some(a) = r.agent
        && a != agent
    {
        return Err(Refusal::invalid(
            reading_field(i, "agent"),
            format!("reading of agent {a} in a batch of agent {agent}"),
        ));
    }
    Ok(Reading {
        agent,
        sequence: r.sequence,
        time: r.time,
        position: r.position,
        values: r.values.clone(),
    })
}

/// The field `name` of a batch's `i`th reading, as a refusal names it (its JSON path).
fn reading_field(i: usize, name: &str) -> String {
    format!("readings[{i}].{name}")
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
    ) -> Checked<Self> {
        let grid_info =
            GridInfo::of(&grid).ok_or_else(|| Refusal::internal("mission grids are regular"))?;
        let arbiter = Arbiter::new(0, spec.safety.separation_m)
            .map_err(|e| Refusal::invalid("safety.separation_m", e.to_string()))?;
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
            horizon: 0.0,
            known: HashMap::new(),
            remembered_steps: VecDeque::new(),
            forgotten: Vec::new(),
            forgotten_until: 0.0,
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
    pub fn snapshot(&self, k: u64) -> Checked<Option<Arc<StepSnapshot>>> {
        match (self.snapshots.front(), self.snapshots.back()) {
            (Some(first), _) if k < first.step => Err(Refusal::gone(format!(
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
                    return Err(Refusal::gone(format!(
                        "the mission ends at step {n}; step {k} will never be ready"
                    )));
                }
                if k as f64 > crate::api::MAX_STEPS {
                    return Err(Refusal::gone(format!(
                        "step {k} is past the most steps a mission may have ({})",
                        crate::api::MAX_STEPS
                    )));
                }
                if let (MissionStatus::Finished, Some(n)) = (self.status, self.spec.steps())
                    && k > n
                {
                    return Err(Refusal::gone(format!(
                        "the mission finished at step {n}; step {k} will never be ready"
                    )));
                }
                if self.status == MissionStatus::Finished && k > self.step {
                    return Err(Refusal::gone(format!(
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
            remembered_readings: self.known.len() as u64,
            remembered_intervals: self.forgotten.iter().map(|s| s.len() as u64).sum(),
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

    fn agent(&self, agent: u32) -> Checked<&AgentRecord> {
        self.agents.get(agent as usize).ok_or_else(|| {
            Refusal::not_found(format!(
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

    pub fn not_finished(&self) -> Checked<()> {
        if self.status == MissionStatus::Finished {
            Err(Refusal::conflict(format!(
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

    pub fn check_register(&self, name: Option<&str>) -> Checked<()> {
        self.not_finished()?;
        if self.agents.len() >= MAX_AGENTS {
            return Err(Refusal::conflict(format!(
                "mission {} already has the maximum of {MAX_AGENTS} agents",
                self.id
            )));
        }
        if let Some(n) = name
            && (n.chars().count() > 200 || n.chars().any(char::is_control))
        {
            return Err(Refusal::invalid(
                "name",
                "at most 200 characters, no control characters",
            ));
        }
        Ok(())
    }

    pub fn check_heartbeat(&self, agent: u32, telemetry: &Telemetry) -> Checked<()> {
        self.not_finished()?;
        if self.agent(agent)?.status == AgentStatus::Finished {
            return Err(Refusal::conflict(format!("agent {agent} has finished")));
        }
        telemetry.validate().map_err(Refusal::from)
    }

    /// Validates a batch; returns its new readings (in batch order) and the number of duplicates.
    pub fn check_readings(&self, batch: &MeasurementBatch) -> Checked<(Vec<Reading>, u32)> {
        self.check_batch(batch)?;
        let agent = batch.agent;
        let latest = self.latest_reading_time();
        let mut fresh: Vec<Reading> = Vec::new();
        let mut in_batch: HashMap<u64, usize> = HashMap::new();
        let mut duplicates = 0;
        for (i, r) in batch.readings.iter().enumerate() {
            let reading = reading_of(agent, i, r)?;
            // A duplicate is a duplicate whatever the state: retries must stay idempotent.
            let earlier = self
                .known
                .get(&(agent, r.sequence))
                .or_else(|| in_batch.get(&r.sequence).map(|&j| &fresh[j]));
            if self.check_resend(i, &reading, earlier)? || self.check_forgotten(i, &reading)? {
                duplicates += 1;
                continue;
            }
            self.check_values(i, &reading)?;
            self.check_time(i, reading.time, latest)?;
            in_batch.insert(r.sequence, fresh.len());
            fresh.push(reading);
        }
        self.check_pending(agent, fresh.len())?;
        Ok((fresh, duplicates))
    }

    /// What refuses a batch whole, before any of its readings is looked at: a finished mission or
    /// agent, too many readings, or a step that is not being measured yet.
    fn check_batch(&self, batch: &MeasurementBatch) -> Checked<()> {
        self.not_finished()?;
        let agent = batch.agent;
        if self.agent(agent)?.status == AgentStatus::Finished {
            return Err(Refusal::conflict(format!("agent {agent} has finished")));
        }
        if batch.readings.len() > crate::api::MAX_BATCH {
            return Err(Refusal::invalid(
                "readings",
                format!("at most {} readings per batch", crate::api::MAX_BATCH),
            ));
        }
        if let (Some(s), Some(_)) = (batch.step, self.lockstep_deadline())
            && s > self.step + 1
        {
            return Err(Refusal::invalid(
                "step",
                format!(
                    "step {s} is beyond the step being measured ({})",
                    self.step + 1
                ),
            ));
        }
        Ok(())
    }

    /// The latest time a reading may have now: the next step time, plus the little an agent's
    /// clock may run ahead ([`MAX_FUTURE_S`], at most half a step).
    fn latest_reading_time(&self) -> f64 {
        self.closed_time + self.dt() + MAX_FUTURE_S.min(0.5 * self.dt())
    }

    /// Whether `reading` (the `i`th of its batch) resends `earlier`, the reading remembered whole
    /// under its sequence: the same content is a duplicate, other content a conflict (409), so a
    /// retry stays idempotent and a sequence is never reused.
    fn check_resend(
        &self,
        i: usize,
        reading: &Reading,
        earlier: Option<&Reading>,
    ) -> Checked<bool> {
        let Some(known) = earlier else {
            return Ok(false);
        };
        if same_reading(known, reading) {
            return Ok(true);
        }
        Err(Refusal::conflict(format!(
            "reading ({}, {}) was already received with different content",
            reading.agent, reading.sequence
        ))
        .with_field(reading_field(i, "sequence")))
    }

    /// Whether `reading` (the `i`th of its batch) resends one of the agent's readings whose
    /// content is forgotten, known by its sequence only.
    ///
    /// Its time was at or before `forgotten_until`, so a resend of it is a duplicate (its content
    /// is no longer compared), and a reading with its sequence and a later time is another reading
    /// reusing the sequence (409). Where merging made the set hold sequences never accepted (an
    /// agent numbering sparsely, in more than MAX_SEQUENCE_INTERVALS runs), a reading of one at or
    /// before `forgotten_until` lies before the horizon (remembered steps reach further back) and
    /// would be refused as too late anyway: answering "duplicate" loses nothing.
    fn check_forgotten(&self, i: usize, reading: &Reading) -> Checked<bool> {
        let agent = reading.agent;
        if !self
            .forgotten
            .get(agent as usize)
            .is_some_and(|s| s.contains(reading.sequence))
        {
            return Ok(false);
        }
        if reading.time <= self.forgotten_until {
            return Ok(true);
        }
        Err(Refusal::conflict(format!(
            "sequence {} of agent {agent} was already taken by a reading at or before {} s",
            reading.sequence, self.forgotten_until
        ))
        .with_field(reading_field(i, "sequence")))
    }

    /// What makes `reading` (the `i`th of its batch) a measurement at all: a finite time, a
    /// position in the domain, one finite value per component. Checked after the resend checks,
    /// so a duplicate is answered as one whatever the mission's state.
    fn check_values(&self, i: usize, reading: &Reading) -> Checked<()> {
        if !reading.time.is_finite() {
            return Err(Refusal::invalid(reading_field(i, "time"), "must be finite"));
        }
        self.grid
            .domain()
            .check("position", reading.position)
            .map_err(|e| Refusal::invalid(reading_field(i, "position"), e.to_string()))?;
        let components = self.spec.model.components;
        if reading.values.len() != components {
            return Err(Refusal::invalid(
                reading_field(i, "values"),
                format!("expected {components} values, got {}", reading.values.len()),
            ));
        }
        if let Some(j) = reading.values.iter().position(|v| !v.is_finite()) {
            return Err(Refusal::invalid(
                format!("readings[{i}].values[{j}]"),
                "must be finite",
            ));
        }
        Ok(())
    }

    /// Whether the filter can still take a reading of `time` (the `i`th of its batch): after the
    /// horizon, the oldest step it can go back to (older is refused as [`TOO_LATE`], which the
    /// runtime counts as late), and no later than `latest` ([`Self::latest_reading_time`]).
    fn check_time(&self, i: usize, time: f64, latest: f64) -> Checked<()> {
        if time <= self.horizon {
            return Err(Refusal::invalid(
                reading_field(i, "time"),
                format!(
                    "time {time} s is not after {} s, the oldest step time the filter can still \
                     go back to {TOO_LATE}",
                    self.horizon
                ),
            ));
        }
        if time > latest {
            return Err(Refusal::invalid(
                reading_field(i, "time"),
                format!("time {time} s is in the future (latest accepted now: {latest} s)"),
            ));
        }
        Ok(())
    }

    /// Whether `agent` may add `fresh` readings to the pending ones: 413 when no step could ever
    /// hold them, 429 (until the step closes) when the agent's or the mission's pending readings
    /// would pass their limit. Named by `field: "readings"`.
    pub fn check_pending(&self, agent: u32, fresh: usize) -> Checked<()> {
        let limit = MAX_PENDING_PER_AGENT.min(self.pending_limit);
        if fresh > limit {
            return Err(Refusal::new(
                RefusalKind::TooLarge,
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
            return Err(Refusal::new(RefusalKind::Busy,
                format!(
                    "agent {agent} has {mine} readings waiting for the step to close; {fresh} more \
                     would pass the limit of {limit} readings per agent per step (retry after the step closes)"
                ),
            )
            .with_field("readings"));
        }
        let all = self.pending.len();
        if all + fresh > self.pending_limit {
            return Err(Refusal::new(
                RefusalKind::Busy,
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
    pub fn check_replay(&self, change: &Change) -> Checked<()> {
        match change {
            Change::Readings {
                agent, readings, ..
            } => {
                if *agent as usize >= self.agents.len() {
                    return Err(Refusal::not_found(format!(
                        "readings of agent {agent}, who is not registered"
                    )));
                }
                if readings.iter().any(|r| r.agent != *agent) {
                    return Err(Refusal::invalid(
                        "readings",
                        format!("readings of another agent in agent {agent}'s batch"),
                    ));
                }
                self.check_pending(*agent, readings.len())
            }
            _ => Ok(()),
        }
    }

    pub fn check_propose(
        &self,
        agent: u32,
        step: u64,
        plan: &Option<Plan>,
    ) -> Checked<ProposalCheck> {
        let record = self.agent(agent)?;
        if let Some((p, outcome)) = self.outcomes.get(&step).and_then(|m| m.get(&agent)) {
            return if p == plan {
                Ok(ProposalCheck::Decided(outcome.clone()))
            } else {
                Err(Refusal::conflict(format!(
                    "agent {agent} already proposed a different plan for step {step}"
                )))
            };
        }
        self.not_finished()?;
        match record.status {
            AgentStatus::Active => {}
            AgentStatus::Lost => {
                return Err(Refusal::conflict(format!(
                    "agent {agent} is lost; POST .../agents/{agent}/rejoin first"
                )));
            }
            AgentStatus::Finished => {
                return Err(Refusal::conflict(format!("agent {agent} has finished")));
            }
        }
        let lockstep = self.lockstep_deadline().is_some();
        if step > self.step || (lockstep && step == self.step && self.phase == Phase::Assimilating)
        {
            return Err(Refusal::conflict(format!(
                "step {step} is not ready (latest ready: {})",
                self.step
            )));
        }
        if step < self.step || (lockstep && self.phase != Phase::Proposing) {
            return Err(Refusal::conflict(format!(
                "the proposals of step {step} were already arbitrated without agent {agent}'s"
            )));
        }
        if lockstep {
            if record.first_step > step {
                return Err(Refusal::conflict(format!(
                    "agent {agent} takes part from step {}",
                    record.first_step
                )));
            }
            if let Some(p) = self.proposals.get(&agent) {
                return if p == plan {
                    Ok(ProposalCheck::Waiting)
                } else {
                    Err(Refusal::conflict(format!(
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
    pub fn check_plan(&self, agent: u32, plan: &Plan) -> Checked<()> {
        self.check_plan_size(agent, plan)?;
        let rest = plan.track.rest().center;
        let rest = [rest.x, rest.y];
        let points: Vec<[f64; 2]> = plan.track.positions().iter().map(|q| [q.x, q.y]).collect();
        self.check_geofence(&points, rest)?;
        self.check_no_fly(&points, rest)
    }

    /// Every kept step's snapshot copies the committed plans, so one plan and all of them
    /// together are bounded: 422 past [`MAX_PLAN_POSITIONS`], 413 past
    /// [`MAX_MISSION_PLAN_POSITIONS`] with the other agents' plans.
    fn check_plan_size(&self, agent: u32, plan: &Plan) -> Checked<()> {
        let positions = plan.track.positions();
        if positions.len() > MAX_PLAN_POSITIONS {
            return Err(Refusal::invalid(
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
            return Err(Refusal::new(
                RefusalKind::TooLarge,
                format!(
                    "the mission's committed plans hold {held} positions; {} more would pass its \
                     limit of {MAX_MISSION_PLAN_POSITIONS}",
                    positions.len()
                ),
            )
            .with_field("plan.track.positions"));
        }
        Ok(())
    }

    /// The plan's reference positions and its rest centre stay inside the domain: the geofence
    /// no agent may be sent past.
    fn check_geofence(&self, points: &[[f64; 2]], rest: [f64; 2]) -> Checked<()> {
        let domain = self.grid.domain();
        for (i, p) in points.iter().enumerate() {
            if !domain.contains(*p) {
                return Err(Refusal::invalid(
                    format!("plan.track.positions[{i}]"),
                    format!(
                        "({}, {}) is outside the mission's domain (the geofence)",
                        p[0], p[1]
                    ),
                ));
            }
        }
        if !domain.contains(rest) {
            return Err(Refusal::invalid(
                "plan.track.rest.center",
                format!(
                    "({}, {}) is outside the mission's domain (the geofence)",
                    rest[0], rest[1]
                ),
            ));
        }
        Ok(())
    }

    /// No segment of the reference (nor a lone position, nor the rest centre) meets a no-fly
    /// zone: checked zone by zone, so the first zone met is the one named.
    fn check_no_fly(&self, points: &[[f64; 2]], rest: [f64; 2]) -> Checked<()> {
        for (z, zone) in self.spec.safety.no_fly.iter().enumerate() {
            if zone.contains(rest) {
                return Err(Refusal::invalid(
                    "plan.track.rest.center",
                    format!("the rest position is inside no-fly zone {z}"),
                ));
            }
            for (i, w) in points.windows(2).enumerate() {
                if crosses(zone, w[0], w[1]) {
                    return Err(Refusal::invalid(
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
                return Err(Refusal::invalid(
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

    pub fn check_rejoin(&self, agent: u32) -> Checked<()> {
        self.not_finished()?;
        if self.agent(agent)?.status == AgentStatus::Finished {
            return Err(Refusal::conflict(format!("agent {agent} has finished")));
        }
        Ok(())
    }

    pub fn check_truth(&self, upload: &TruthUpload) -> Checked<()> {
        if !self.spec.is_simulated() {
            return Err(Refusal::conflict(format!(
                "mission {} is not simulated (it has no source): it has no truth",
                self.id
            )));
        }
        if self.snapshot(upload.step)?.is_none() {
            return Err(
                Refusal::conflict(format!("step {} is not ready yet", upload.step))
                    .with_field("step"),
            );
        }
        let n = self.spec.model.components;
        if upload.components.len() != n {
            return Err(Refusal::invalid(
                "components",
                format!("expected {n} maps, got {}", upload.components.len()),
            ));
        }
        for (c, map) in upload.components.iter().enumerate() {
            if map.len() != self.grid.len() {
                return Err(Refusal::invalid(
                    format!("components[{c}]"),
                    format!("expected {} values, got {}", self.grid.len(), map.len()),
                ));
            }
            if let Some(j) = map.iter().position(|v| !v.is_finite()) {
                return Err(Refusal::invalid(
                    format!("components[{c}][{j}]"),
                    "must be finite",
                ));
            }
        }
        if let Some(known) = self.truths.get(&upload.step)
            && !same_maps(known, &upload.components)
        {
            return Err(Refusal::conflict(format!(
                "the truth of step {} was already received with other values",
                upload.step
            ))
            .with_field("components"));
        }
        Ok(())
    }

    pub fn check_pause(&self) -> Checked<()> {
        self.not_finished()
    }

    // -----------------------------------------------------------------------------------------
    // The one place the state changes.
    // -----------------------------------------------------------------------------------------

    /// Applies a checked change, and queues it for the store if it is journaled.
    pub fn apply(&mut self, change: Change, now: Instant) -> Effect {
        if let Change::StepReady(maps) = &change {
            self.journal.push(Change::Assimilated { step: maps.step });
        } else if change.is_journaled() {
            self.journal.push(change.clone());
        }
        match change {
            Change::RegisterAgent { name, token_hash } => {
                self.apply_register(name, token_hash, now)
            }
            Change::Heartbeat { agent, telemetry } => {
                self.apply_heartbeat(agent, telemetry, now);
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
            } => self.apply_readings(agent, step, readings, duplicates, now),
            Change::Propose { agent, step, plan } => self.apply_propose(agent, step, plan, now),
            Change::Arbitrate => {
                self.apply_arbitrate(now);
                Effect::Nothing
            }
            Change::MarkLost { agents } => {
                self.apply_mark_lost(&agents);
                Effect::Nothing
            }
            Change::Rejoin { agent } => self.apply_rejoin(agent, now),
            Change::CloseStep { refused } => Effect::Job(self.apply_close_step(&refused)),
            Change::StepReady(maps) => self.apply_step_ready(maps),
            Change::Assimilated { .. } => Effect::Nothing,
            Change::Truth { step, components } => {
                self.apply_truth(step, components);
                Effect::Nothing
            }
            Change::Pause => {
                self.apply_pause(now);
                Effect::Nothing
            }
            Change::Resume => {
                self.apply_resume(now);
                Effect::Nothing
            }
            Change::Finish { error } => {
                self.finish(error);
                Effect::Nothing
            }
        }
    }

    /// A new agent, taking part from the step it can still join. A timed mission's clock starts
    /// with its first agent: steps nobody flies are empty.
    fn apply_register(&mut self, name: Option<String>, token_hash: String, now: Instant) -> Effect {
        if self.agents.is_empty() && self.step == 0 {
            self.origin = now;
        }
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
            refused_journaled: (0, 0),
            last_contact: now,
        });
        Effect::Registered {
            agent: index,
            first_step,
        }
    }

    /// Telemetry is kept as the latest only: it is shown, never journaled.
    fn apply_heartbeat(&mut self, agent: u32, telemetry: Telemetry, now: Instant) {
        if let Some(a) = self.agents.get_mut(agent as usize) {
            a.telemetry = Some(telemetry);
            a.last_contact = now;
        }
    }

    /// New readings wait for their step to close; they are remembered at once, so a resend
    /// before the close is already a duplicate. A batch for the step being measured counts as
    /// the agent's report for the lockstep barrier.
    fn apply_readings(
        &mut self,
        agent: u32,
        step: Option<u64>,
        readings: Vec<Reading>,
        duplicates: u32,
        now: Instant,
    ) -> Effect {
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

    /// Lockstep: the proposal waits for the barrier (the first one starts its deadline). Timed
    /// clocks: it is decided on arrival, from the later of t_k and the plan's start.
    fn apply_propose(&mut self, agent: u32, step: u64, plan: Option<Plan>, now: Instant) -> Effect {
        if let Some(a) = self.agents.get_mut(agent as usize) {
            a.last_contact = now;
        }
        if self.lockstep_deadline().is_some() {
            if self.deadline.is_none() {
                self.deadline = self.lockstep_deadline().and_then(|d| now.checked_add(d));
            }
            self.proposals.insert(agent, plan);
            return Effect::Proposed(None);
        }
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

    /// Lockstep: every waiting proposal is decided at t_k in agent-index order (the order makes
    /// the arbitration deterministic), and the measuring phase's deadline starts.
    fn apply_arbitrate(&mut self, now: Instant) {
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
    }

    /// Only an active agent becomes lost: a finished one stays finished.
    fn apply_mark_lost(&mut self, agents: &[u32]) {
        for &i in agents {
            if let Some(a) = self.agents.get_mut(i as usize)
                && a.status == AgentStatus::Active
            {
                a.status = AgentStatus::Lost;
            }
        }
    }

    /// A lost agent takes part again from the step it can still join; rejoining when not lost
    /// changes nothing but the contact, and answers the step the agent already takes part from.
    fn apply_rejoin(&mut self, agent: u32, now: Instant) -> Effect {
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

    /// Takes the pending readings up to the next step time for the runtime to assimilate; later
    /// ones (clocks run a little ahead) wait for the step after. Restores the refusal counts the
    /// close carries, which is how a replay gets them back.
    fn apply_close_step(&mut self, refused: &[RefusedCount]) -> StepJob {
        for c in refused {
            if let Some(a) = self.agents.get_mut(c.agent as usize) {
                a.readings_refused = c.refused;
                a.readings_late = c.late;
                a.refused_journaled = (c.refused, c.late);
            }
        }
        let step = self.step + 1;
        let time_s = self.time_of(step);
        let (batch, rest): (Vec<Reading>, Vec<Reading>) = std::mem::take(&mut self.pending)
            .into_iter()
            .partition(|r| r.time <= time_s);
        self.remember(time_s, &batch);
        self.pending = rest;
        self.pending_per_agent.iter_mut().for_each(|n| *n = 0);
        for r in &self.pending {
            if let Some(n) = self.pending_per_agent.get_mut(r.agent as usize) {
                *n += 1;
            }
        }
        self.closed_time = time_s;
        self.horizon = self.time_of(crate::mission::lag::horizon_step(step));
        self.phase = Phase::Assimilating;
        self.reported.clear();
        self.deadline = None;
        StepJob {
            step,
            time_s,
            batch,
        }
    }

    /// The truth of a step, kept as long as its snapshot; the step's history point gets its
    /// error if the snapshot is still kept (a truth is compared with the mean it was posted for).
    fn apply_truth(&mut self, step: u64, components: Vec<Vec<f64>>) {
        let rmse = self.snapshots.iter().find(|s| s.step == step).map(|s| {
            s.mean
                .iter()
                .zip(&components)
                .map(|(m, t)| crate::mission::step::mean_squared_error(m, t))
                .sum::<f64>()
                .sqrt()
        });
        if let Ok(i) = self.history.binary_search_by_key(&step, |h| h.step) {
            self.history[i].rmse = rmse;
        }
        self.archive.put_truth(step, &components);
        self.truths.insert(step, Arc::new(components));
    }

    /// Only a running mission pauses; the instant is kept so the timed clock skips the pause.
    fn apply_pause(&mut self, now: Instant) {
        if self.status == MissionStatus::Running {
            self.status = MissionStatus::Paused;
            self.paused_at = Some(now);
        }
    }

    /// The clock goes on as if the pause never was: the timed origin moves by its length, a
    /// lockstep deadline running restarts whole, and no agent is lost for the silence the pause
    /// imposed.
    fn apply_resume(&mut self, now: Instant) {
        if self.status != MissionStatus::Paused {
            return;
        }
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

    /// Remembers whole the readings of the step of `time_s` just closed and, while more than
    /// [`REMEMBERED_READINGS`] are remembered, forgets the content of the oldest steps but the
    /// last [`REMEMBERED_STEPS`], keeping their readings' sequences.
    fn remember(&mut self, time_s: f64, batch: &[Reading]) {
        let keys = batch.iter().map(|r| (r.agent, r.sequence)).collect();
        self.remembered_steps.push_back((time_s, keys));
        while self.remembered_steps.len() > REMEMBERED_STEPS
            && self.known.len() > REMEMBERED_READINGS
        {
            let Some((time, keys)) = self.remembered_steps.pop_front() else {
                break;
            };
            for (agent, sequence) in keys {
                self.known.remove(&(agent, sequence));
                if self.forgotten.len() <= agent as usize {
                    self.forgotten
                        .resize_with(agent as usize + 1, SequenceSet::default);
                }
                self.forgotten[agent as usize].insert(sequence);
            }
            self.forgotten_until = time;
        }
    }

    /// The step close, carrying the refusal counts not yet journaled.
    fn close_step(&self) -> Change {
        let refused = self
            .agents
            .iter()
            .enumerate()
            .filter(|(_, a)| (a.readings_refused, a.readings_late) != a.refused_journaled)
            .map(|(i, a)| RefusedCount {
                agent: i as u32,
                refused: a.readings_refused,
                late: a.readings_late,
            })
            .collect();
        Change::CloseStep { refused }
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

    /// Publishes a step's maps as the immutable snapshot every query reads and opens the step's
    /// proposals; the mission finishes with its last step.
    fn apply_step_ready(&mut self, maps: StepMaps) -> Effect {
        let stats = ClarityStats::of(&maps.clarity, &self.target).unwrap_or(ClarityStats {
            mean: f64::NAN,
            p5: f64::NAN,
            min: f64::NAN,
            fraction_at_target: f64::NAN,
        });
        let commits = std::mem::take(&mut self.last_commits);
        self.count_step(&maps);
        let snapshot = Arc::new(self.snapshot_of(maps, stats, commits.clone()));
        self.archive_step(&snapshot);
        self.make_ready(snapshot.clone());
        self.push_history(&snapshot, stats);
        let event = self.step_event(&snapshot, stats, commits);
        if let Some(n) = self.spec.steps()
            && self.step >= n
        {
            self.finish(None);
        }
        Effect::Ready(snapshot, event)
    }

    /// The step's share of `/metrics` and of the view's refusals (step 0, the prior, ran no
    /// filter step and is not timed).
    fn count_step(&mut self, maps: &StepMaps) {
        self.metrics.steps += u64::from(maps.step > 0);
        if maps.step > 0 {
            self.metrics.observe(maps.seconds);
        }
        self.metrics.assimilated += maps.visits.len() as u64;
        if let Some(message) = refusal_message(&maps.refused) {
            self.metrics.steps_refused += 1;
            self.metrics.last_refusal = Some(StepRefusal {
                step: maps.step,
                message,
            });
        }
    }

    /// The snapshot of a step: its maps with the fleet as it stands when they are published (the
    /// committed plans, the statuses) and the decisions that led to it. A simulated mission asks
    /// its first active agent for the step's truth.
    fn snapshot_of(
        &self,
        maps: StepMaps,
        stats: ClarityStats,
        commits: Vec<CommitBrief>,
    ) -> StepSnapshot {
        let statuses: Vec<AgentStatus> = self.agents.iter().map(|a| a.status).collect();
        let truth_wanted = self
            .spec
            .is_simulated()
            .then(|| statuses.iter().position(|s| *s == AgentStatus::Active))
            .flatten()
            .map(|i| i as u32);
        StepSnapshot {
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
            commits,
            encoded: EncodedState::default(),
        }
    }

    /// Every step goes into the archive (thinned, as f32) for replay, long after its snapshot is
    /// no longer kept.
    fn archive_step(&mut self, snapshot: &StepSnapshot) {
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
                ArchivedAgent::new(
                    a.trail.back().copied(),
                    &committed,
                    nominal,
                    a.telemetry.as_ref().map(|t| t.battery),
                    a.status,
                    AgentCounts {
                        commits: a.commits,
                        holds: a.holds,
                        readings: a.readings,
                        readings_refused: a.readings_refused,
                        readings_late: a.readings_late,
                    },
                )
            })
            .collect();
        self.archive.push(
            snapshot.step,
            snapshot.time_s,
            &snapshot.clarity,
            &snapshot.mean,
            archived,
        );
    }

    /// The step becomes the latest ready one and its proposals open. Only the last
    /// [`KEPT_STEPS`] snapshots are kept, and with them their truths and the decided proposals an
    /// agent may still ask for again.
    fn make_ready(&mut self, snapshot: Arc<StepSnapshot>) {
        self.step = snapshot.step;
        self.phase = Phase::Proposing;
        self.proposals.clear();
        self.deadline = None;
        self.snapshots.push_back(snapshot);
        while self.snapshots.len() > KEPT_STEPS {
            self.snapshots.pop_front();
        }
        let oldest = self.snapshots.front().map_or(0, |s| s.step);
        self.truths.retain(|k, _| *k >= oldest);
        self.outcomes
            .retain(|k, _| *k + KEPT_STEPS as u64 >= self.step);
    }

    /// One history point a step, kept past the snapshots (thinned past [`MAX_HISTORY`]).
    fn push_history(&mut self, snapshot: &StepSnapshot, stats: ClarityStats) {
        self.history.push(HistoryPoint {
            step: snapshot.step,
            time_s: snapshot.time_s,
            mean: stats.mean,
            p5: stats.p5,
            min: stats.min,
            fraction_at_target: stats.fraction_at_target,
            rmse: None,
        });
        if self.history.len() > MAX_HISTORY {
            thin(&mut self.history, KEPT_STEPS);
        }
    }

    /// What the event stream says of a ready step: small enough to send to every subscriber (the
    /// maps stay in the snapshot).
    fn step_event(
        &self,
        snapshot: &StepSnapshot,
        stats: ClarityStats,
        commits: Vec<CommitBrief>,
    ) -> StepEvent {
        StepEvent {
            step: snapshot.step,
            time_s: snapshot.time_s,
            stats: self.stats_view(snapshot, stats, snapshot.clarity.len()),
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
        }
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
        match self.apply(self.close_step(), now) {
            Effect::Job(job) => Poll::Run(job),
            _ => Poll::Wait(None),
        }
    }

    fn poll_timed(&mut self, now: Instant, factor: f64) -> Poll {
        if self.agents.is_empty() {
            // Not started: the first registration starts the clock (and polls again).
            return Poll::Wait(None);
        }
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
            return match self.apply(self.close_step(), now) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::api::tests_support::example_spec;
    use crate::mission::lag::FILTER_COPIES;
    use proptest::prelude::*;

    fn core(steps: u64) -> MissionCore {
        let mut spec = example_spec();
        spec.duration_s = Some(steps as f64 * spec.sample_period_s);
        let grid = spec.grid(1 << 30, FILTER_COPIES).unwrap();
        let feasibility = crate::preflight::feasibility::report(&spec, &grid).unwrap();
        let now = Instant::now();
        let mut core = MissionCore::new(1, spec, grid, feasibility, now).unwrap();
        core.apply(Change::StepReady(maps(&core, 0)), now);
        // Step 0 is part of creation, not of the journal.
        core.journal.clear();
        core
    }

    /// Stand-in maps for step `k` (the core only stores them).
    fn maps(core: &MissionCore, k: u64) -> StepMaps {
        let n = core.grid.len();
        StepMaps {
            step: k,
            time_s: core.time_of(k),
            clarity: vec![0.5; n],
            variance: vec![1.0; n],
            mean: vec![vec![0.0; n]; core.spec.model.components],
            visits: Vec::new(),
            seconds: 0.0,
            refused: Vec::new(),
        }
    }

    fn reading(sequence: u64, time: f64, value: f64) -> ReadingIn {
        ReadingIn {
            agent: None,
            sequence,
            time,
            position: [120.0, 130.0],
            values: vec![value, -value],
        }
    }

    /// Checks and applies `agent`'s batch as the measurements route does; the refusal counted.
    fn post(
        core: &mut MissionCore,
        agent: u32,
        readings: Vec<ReadingIn>,
    ) -> Checked<MeasurementAck> {
        let batch = MeasurementBatch {
            agent,
            step: None,
            readings,
        };
        let now = Instant::now();
        match core.check_readings(&batch) {
            Ok((readings, duplicates)) => {
                let change = Change::Readings {
                    agent,
                    step: None,
                    readings,
                    duplicates,
                };
                match core.apply(change, now) {
                    Effect::Ack(ack) => Ok(ack),
                    e => panic!("no acknowledgement: {e:?}"),
                }
            }
            Err(e) => {
                let late = e.message.contains(TOO_LATE);
                core.count_refused(agent, batch.readings.len() as u64, late);
                Err(e)
            }
        }
    }

    /// Closes the next step and publishes stand-in maps for it, as the driver would.
    fn step(core: &mut MissionCore) {
        let now = Instant::now();
        let close = core.close_step();
        let Effect::Job(job) = core.apply(close, now) else {
            panic!("the step did not close");
        };
        let ready = maps(core, job.step);
        core.apply(Change::StepReady(ready), now);
    }

    fn register(core: &mut MissionCore) {
        core.apply(
            Change::RegisterAgent {
                name: None,
                token_hash: String::new(),
            },
            Instant::now(),
        );
    }

    #[test]
    fn contiguous_sequences_are_one_interval_whatever_their_order() {
        let mut s = SequenceSet::default();
        for q in [5, 3, 4, 7, 6, 2, 1, 0, 9, 8, 8, 3] {
            s.insert(q);
        }
        assert_eq!(s.intervals(), &[(0, 9)]);
        assert!(s.contains(0) && s.contains(9) && !s.contains(10));
        s.insert(u64::MAX);
        s.insert(u64::MAX - 1);
        assert_eq!(s.intervals(), &[(0, 9), (u64::MAX - 1, u64::MAX)]);
    }

    #[test]
    fn past_the_cap_the_closest_intervals_are_merged() {
        let mut s = SequenceSet::default();
        // Every third sequence: 100 runs, and one pair of runs closer than the rest.
        for q in (0..100).map(|i| 3 * i) {
            s.insert(q);
        }
        assert_eq!(s.len(), MAX_SEQUENCE_INTERVALS);
        for q in (0..100).map(|i| 3 * i) {
            assert!(s.contains(q), "{q} was inserted");
        }
        // Merging fills the lowest gaps first (all gaps are equal here).
        assert!(s.contains(1));
        assert!(!s.contains(3 * 99 - 1));
        assert!(!s.contains(3 * 99 + 1));
    }

    proptest! {
        /// While what was inserted never needed more than the cap (no merging), the set is
        /// exactly what was inserted; else a superset held in at most the cap; its intervals
        /// always sorted, disjoint and not adjacent.
        #[test]
        fn a_sequence_set_holds_what_was_inserted_within_its_cap(
            seqs in proptest::collection::vec(0u64..400, 0..300)
        ) {
            let runs = |set: &BTreeSet<u64>| {
                set.iter().zip(set.iter().skip(1)).filter(|(a, b)| **a + 1 != **b).count()
                    + usize::from(!set.is_empty())
            };
            let mut s = SequenceSet::default();
            let mut prefix = BTreeSet::new();
            let mut merged = false;
            for &q in &seqs {
                s.insert(q);
                prefix.insert(q);
                merged |= runs(&prefix) > MAX_SEQUENCE_INTERVALS;
            }
            prop_assert!(s.len() <= MAX_SEQUENCE_INTERVALS);
            for w in s.intervals().windows(2) {
                prop_assert!(w[0].0 <= w[0].1 && w[0].1 + 1 < w[1].0, "{:?}", s.intervals());
            }
            let inserted: BTreeSet<u64> = seqs.iter().copied().collect();
            for q in &inserted {
                prop_assert!(s.contains(*q));
            }
            if !merged {
                prop_assert_eq!(s.len(), runs(&inserted));
                for q in 0..400 {
                    prop_assert_eq!(s.contains(q), inserted.contains(&q));
                }
            }
        }
    }

    #[test]
    fn remembered_readings_are_bounded_and_old_resends_stay_duplicates() {
        let steps = 200;
        let mut core = core(steps);
        register(&mut core);
        let per_step = 100;
        let old = || (0..per_step).map(|i| reading(per_step + i, 5.0 - i as f64 * 0.04, 1.0));
        for k in 1..steps {
            let t = core.time_of(k);
            let batch = (0..per_step)
                .map(|i| reading(k * per_step + i, t - i as f64 * 0.04, 1.0))
                .collect();
            assert_eq!(post(&mut core, 0, batch).unwrap().accepted, per_step as u32);
            step(&mut core);
            let view = core.view();
            // 16 steps of 100 readings are fewer than REMEMBERED_READINGS: that is the bound.
            assert!(
                view.remembered_readings <= REMEMBERED_READINGS as u64,
                "{view:?}"
            );
            let forgetting = k * per_step > REMEMBERED_READINGS as u64;
            assert_eq!(view.remembered_intervals, u64::from(forgetting));
            if k == 50 {
                // Nothing forgotten yet: other content is a 409 at any age.
                let changed = old().map(|mut r| {
                    r.values[0] = 3.0;
                    r
                });
                let e = post(&mut core, 0, changed.collect()).unwrap_err();
                assert_eq!(e.kind, RefusalKind::Conflict, "{e:?}");
            }
        }
        // A resend of step 1's readings: duplicates, though their content is forgotten.
        let ack = post(&mut core, 0, old().collect()).unwrap();
        assert_eq!((ack.accepted, ack.duplicates), (0, per_step as u32));
        // A forgotten sequence with a time after the forgotten steps is another reading: 409.
        let t = core.time_of(core.step);
        let e = post(&mut core, 0, vec![reading(per_step, t + 1.0, 1.0)]).unwrap_err();
        assert_eq!(e.kind, RefusalKind::Conflict, "{e:?}");
        // Inside the window the content is compared.
        let k = core.step - 3;
        let t = core.time_of(k);
        let e = post(&mut core, 0, vec![reading(k * per_step, t, 2.0)]).unwrap_err();
        assert_eq!(e.kind, RefusalKind::Conflict, "{e:?}");
        let ack = post(&mut core, 0, vec![reading(k * per_step, t, 1.0)]).unwrap();
        assert_eq!((ack.accepted, ack.duplicates), (0, 1));
    }

    /// A reading of a closed step later than the horizon is accepted and handed to the runtime
    /// with the next step's readings (which assimilates it at its own time); one at the horizon
    /// is too late.
    #[test]
    fn a_reading_after_the_horizon_goes_with_the_next_step_and_one_at_it_is_too_late() {
        let mut core = core(40);
        register(&mut core);
        for _ in 1..=9 {
            step(&mut core);
        }
        let dt = core.dt();
        let horizon = core.time_of(crate::mission::lag::horizon_step(9));
        assert_eq!(horizon, 4.0 * dt);
        let ack = post(&mut core, 0, vec![reading(1, horizon + 0.5 * dt, 1.0)]).unwrap();
        assert_eq!(ack.accepted, 1);
        let e = post(&mut core, 0, vec![reading(2, horizon, 1.0)]).unwrap_err();
        assert!(e.message.contains(TOO_LATE), "{e:?}");
        let close = core.close_step();
        let Effect::Job(job) = core.apply(close, Instant::now()) else {
            panic!("the step did not close");
        };
        assert_eq!(job.step, 10);
        let sequences: Vec<u64> = job.batch.iter().map(|r| r.sequence).collect();
        assert_eq!(sequences, vec![1]);
    }

    /// Memory and file agree: a replay of the journal (through its stored form) rebuilds the
    /// remembered readings, the forgotten sequences and the refusal counts the live core had.
    #[test]
    fn a_replay_rebuilds_the_remembered_readings_and_the_refusal_counts() {
        let steps = 60;
        let mut live = core(steps);
        register(&mut live);
        register(&mut live);
        for k in 1..50 {
            let t = live.time_of(k);
            // Agent 0 numbers contiguously, 400 readings a step: the mission passes
            // REMEMBERED_READINGS and forgets its oldest steps.
            let bulk = (0..400).map(|i| reading(400 * k + i, t - i as f64 * 0.01, 1.0));
            post(&mut live, 0, bulk.collect()).unwrap();
            // Agent 1 numbers sparsely, in 3 runs a step: its forgotten sequences pass the cap
            // and merge.
            let sparse = (0..3).map(|j| reading(1000 * k * k + 10 * j, t, 1.0));
            post(&mut live, 1, sparse.collect()).unwrap();
            if k % 7 == 0 {
                // Too late (at the horizon or before), and invalid: refused, counted, not
                // journaled until the step closes.
                assert!(post(&mut live, 0, vec![reading(u64::MAX, 0.0, 1.0)]).is_err());
                assert!(post(&mut live, 1, vec![reading(u64::MAX, t, f64::INFINITY)]).is_err());
            }
            step(&mut live);
        }
        let stored: Vec<String> = live
            .journal
            .iter()
            .map(|c| serde_json::to_string(c).unwrap())
            .collect();
        let mut replayed = core(steps);
        let now = Instant::now();
        for text in &stored {
            match serde_json::from_str::<Change>(text).unwrap() {
                Change::Assimilated { step } => {
                    let ready = maps(&replayed, step);
                    replayed.apply(Change::StepReady(ready), now);
                }
                change => {
                    replayed.apply(change, now);
                }
            }
        }
        let state = |c: &MissionCore| {
            let mut known: Vec<_> = c.known.keys().copied().collect();
            known.sort();
            let refused: Vec<_> = c
                .agents
                .iter()
                .map(|a| (a.readings_refused, a.readings_late))
                .collect();
            (
                known,
                c.forgotten.clone(),
                c.forgotten_until.to_bits(),
                refused,
            )
        };
        assert_eq!(state(&replayed), state(&live));
        assert_eq!(
            state(&live).3,
            vec![(7, 7), (7, 0)],
            "7 refusals each, agent 0's too late"
        );
        assert_eq!(live.forgotten[1].len(), MAX_SEQUENCE_INTERVALS);
        assert_eq!(live.forgotten[0].len(), 1);
    }

    #[test]
    fn a_thinned_history_keeps_its_first_and_recent_points_in_step_order() {
        let point = |step: u64| HistoryPoint {
            step,
            time_s: 5.0 * step as f64,
            mean: 0.5,
            p5: 0.1,
            min: 0.0,
            fraction_at_target: 0.0,
            rmse: None,
        };
        let mut h: Vec<HistoryPoint> = (0..=100).map(point).collect();
        thin(&mut h, KEPT_STEPS);
        let steps: Vec<u64> = h.iter().map(|p| p.step).collect();
        let old = 101 - KEPT_STEPS as u64;
        let mut expected: Vec<u64> = (0..old).step_by(2).collect();
        expected.extend(old..=100);
        assert_eq!(steps, expected);
        // Thinned again later: still sorted, the first and the recent ones still there.
        h.extend((101..=150).map(point));
        thin(&mut h, KEPT_STEPS);
        let steps: Vec<u64> = h.iter().map(|p| p.step).collect();
        assert!(steps.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(steps[0], 0);
        assert!(steps.ends_with(&(135..=150).collect::<Vec<u64>>()));
    }

    /// The reasons a replay quarantines readings with (stored verbatim in the database).
    #[test]
    fn a_replay_refuses_readings_past_the_live_limits_with_their_reasons() {
        let mut core = core(10);
        register(&mut core);
        let readings = |agent: u32, n: usize| Change::Readings {
            agent,
            step: None,
            readings: (0..n as u64)
                .map(|q| Reading {
                    agent: 0,
                    sequence: q,
                    time: 1.0,
                    position: [120.0, 130.0],
                    values: vec![1.0, -1.0],
                })
                .collect(),
            duplicates: 0,
        };
        assert_eq!(core.check_replay(&readings(0, 3)), Ok(()));
        let e = core.check_replay(&readings(1, 0)).unwrap_err();
        assert_eq!(e.kind, RefusalKind::NotFound);
        assert_eq!(e.message, "readings of agent 1, who is not registered");
        register(&mut core);
        let e = core.check_replay(&readings(1, 1)).unwrap_err();
        assert_eq!(e.kind, RefusalKind::Invalid);
        assert_eq!(e.message, "readings of another agent in agent 1's batch");
        let e = core
            .check_replay(&readings(0, MAX_PENDING_PER_AGENT + 1))
            .unwrap_err();
        assert_eq!(e.kind, RefusalKind::TooLarge);
        assert_eq!(e.to_string(), e.message);
    }

    /// A journal written before the step close carried refusal counts reads as it did, and a close
    /// without counts is written as before.
    #[test]
    fn a_step_close_without_refusals_keeps_its_stored_form() {
        let old: Change = serde_json::from_str(r#"{"change":"close_step"}"#).unwrap();
        assert!(matches!(old, Change::CloseStep { refused } if refused.is_empty()));
        let text = serde_json::to_string(&Change::CloseStep {
            refused: Vec::new(),
        })
        .unwrap();
        assert_eq!(text, r#"{"change":"close_step"}"#);
    }
}
