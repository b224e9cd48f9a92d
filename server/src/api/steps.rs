//! What agents send every step: measurement batches, proposals of committed plans and their
//! outcomes, the truth of simulated missions.

use crate::mission::plan::Plan;
use serde::Deserialize;
use serde::Serialize;
use utoipa::ToSchema;

use super::AgentStatus;

/// One reading in a [`MeasurementBatch`]: the batch names the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReadingIn {
    /// If present, must be the batch's agent (so a `mission::Reading` can be sent as it is).
    #[serde(default)]
    pub agent: Option<u32>,
    /// Per-agent sequence number: (agent, sequence) identifies the reading.
    pub sequence: u64,
    /// Mission time (s).
    pub time: f64,
    pub position: [f64; 2],
    /// One value per field component.
    pub values: Vec<f64>,
}

/// `POST /api/missions/{id}/measurements`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MeasurementBatch {
    pub agent: u32,
    /// Lockstep: "these are my readings of step `step`" (the barrier counts the agent as reported).
    #[serde(default)]
    pub step: Option<u64>,
    pub readings: Vec<ReadingIn>,
}

/// The most readings a batch may carry.
pub const MAX_BATCH: usize = 10_000;

/// The answer to a measurement batch: new readings kept, and readings already known (same
/// (agent, sequence), same content) that were ignored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct MeasurementAck {
    pub accepted: u32,
    pub duplicates: u32,
}

/// `GET /api/missions/{id}/steps/{k}`: everything an agent needs to plan step k.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepState {
    pub step: u64,
    pub time_s: f64,
    /// q(t_k) on the grid (grid order), exact.
    pub clarity: Vec<f64>,
    /// The filter's mean at t_k, one map per component (grid order), exact: with the clarity, what
    /// an agent bounds the wind it plans for with.
    pub mean: Vec<Vec<f64>>,
    /// Every agent's committed plan after the arbitration of step k − 1, by agent index.
    pub plans: Vec<Option<Plan>>,
    /// Positions of the readings assimilated at step k, in canonical (time, agent, sequence) order.
    pub visits: Vec<[f64; 2]>,
    /// Every agent's status when step k became ready.
    pub statuses: Vec<AgentStatus>,
    /// Simulated missions: the agent that posts the truth map of this step (the lowest live index).
    pub truth_wanted: Option<u32>,
}

/// `POST .../agents/{agent}/proposals`: the plan gatekeeper committed at step k, or `None` if it
/// held the previous one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Proposal {
    pub step: u64,
    pub plan: Option<Plan>,
}

/// The arbiter's decision on a proposal.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ProposalOutcome {
    pub accepted: bool,
    pub reason: Option<String>,
}

/// `PUT /api/missions/{id}/truth`: the true field at step `step`, one map per component (grid
/// order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TruthUpload {
    pub step: u64,
    pub components: Vec<Vec<f64>>,
}
