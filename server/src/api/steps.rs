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

/// `?format=` of `GET .../steps/{k}`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum StepFormat {
    /// [`StepState`] as JSON.
    #[default]
    Json,
    /// [`StepState::to_f64_body`]: the maps as little-endian f64, the rest as JSON before them.
    /// The same values bit for bit, in a third of the bytes and without parsing a million
    /// decimal numbers a step (what a large mission's agents spent most of their time on).
    F64,
}

/// Query of `GET .../steps/{k}`.
#[derive(Debug, Clone, Copy, Default, Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StepQuery {
    /// `json` (default) or `f64`.
    #[serde(default)]
    pub format: StepFormat,
}

/// Why a `?format=f64` body could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepBodyError {
    #[error("the body has {0} bytes, fewer than its 4-byte header length")]
    NoHeader(usize),
    #[error("the header claims {claimed} bytes, the body has {available} after the length")]
    ShortHeader { claimed: usize, available: usize },
    #[error("the header is not a step state: {0}")]
    Header(String),
    #[error(
        "{bytes} bytes of maps are not whole maps of {points} f64 values for clarity and \
         {components} mean component(s)"
    )]
    Maps {
        bytes: usize,
        points: usize,
        components: usize,
    },
}

impl StepState {
    /// The `?format=f64` body: a little-endian u32 length L, L bytes of this state as JSON with
    /// `clarity: []` and one empty map per mean component, then N f64 (little-endian) of
    /// clarity and N of each mean component, N the grid's points.
    pub fn to_f64_body(&self) -> serde_json::Result<Vec<u8>> {
        let header = StepState {
            clarity: Vec::new(),
            mean: vec![Vec::new(); self.mean.len()],
            plans: self.plans.clone(),
            visits: self.visits.clone(),
            statuses: self.statuses.clone(),
            ..*self
        };
        let json = serde_json::to_vec(&header)?;
        let values = self.clarity.len() + self.mean.iter().map(Vec::len).sum::<usize>();
        let mut body = Vec::with_capacity(4 + json.len() + 8 * values);
        // A header past 4 GiB cannot be: plans and statuses are bounded by the agent limit.
        body.extend_from_slice(&(json.len() as u32).to_le_bytes());
        body.extend_from_slice(&json);
        for map in std::iter::once(&self.clarity).chain(&self.mean) {
            for v in map {
                body.extend_from_slice(&v.to_le_bytes());
            }
        }
        Ok(body)
    }

    /// Reads a [`StepState::to_f64_body`] body.
    pub fn from_f64_body(body: &[u8]) -> Result<StepState, StepBodyError> {
        let (len, rest) = body
            .split_first_chunk::<4>()
            .ok_or(StepBodyError::NoHeader(body.len()))?;
        let len = u32::from_le_bytes(*len) as usize;
        if rest.len() < len {
            return Err(StepBodyError::ShortHeader {
                claimed: len,
                available: rest.len(),
            });
        }
        let (json, maps) = rest.split_at(len);
        let mut state: StepState =
            serde_json::from_slice(json).map_err(|e| StepBodyError::Header(e.to_string()))?;
        let count = 1 + state.mean.len();
        let points = maps.len() / 8 / count;
        if maps.len() != 8 * points * count {
            return Err(StepBodyError::Maps {
                bytes: maps.len(),
                points,
                components: state.mean.len(),
            });
        }
        let mut values = maps
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap_or_default()));
        state.clarity = values.by_ref().take(points).collect();
        for map in &mut state.mean {
            *map = values.by_ref().take(points).collect();
        }
        Ok(state)
    }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn state() -> StepState {
        StepState {
            step: 7,
            time_s: 35.0,
            clarity: vec![0.25, 1.0 / 3.0, f64::MIN_POSITIVE],
            mean: vec![vec![-1.5, 0.1, 2e-300], vec![3.0, -0.0, 1e300]],
            plans: vec![None, None],
            visits: vec![[1.0, 2.0]],
            statuses: vec![AgentStatus::Active, AgentStatus::Lost],
            truth_wanted: Some(0),
        }
    }

    #[test]
    fn the_f64_body_round_trips_bit_for_bit() {
        let s = state();
        let body = s.to_f64_body().unwrap();
        let back = StepState::from_f64_body(&body).unwrap();
        assert_eq!(back, s);
        assert_eq!(back.mean[1][1].to_bits(), (-0.0f64).to_bits());
        // The maps are 9 values of 8 bytes after the header.
        let header = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
        assert_eq!(body.len(), 4 + header + 9 * 8);
    }

    #[test]
    fn a_broken_f64_body_says_what_is_wrong() {
        let body = state().to_f64_body().unwrap();
        assert_eq!(
            StepState::from_f64_body(&body[..3]),
            Err(StepBodyError::NoHeader(3))
        );
        let header = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
        assert!(matches!(
            StepState::from_f64_body(&body[..4 + header / 2]),
            Err(StepBodyError::ShortHeader { .. })
        ));
        assert!(matches!(
            StepState::from_f64_body(&body[..body.len() - 8]),
            Err(StepBodyError::Maps {
                bytes: 64,
                points: 2,
                components: 2
            })
        ));
        let mut bad = body.clone();
        bad[4] = b'[';
        assert!(matches!(
            StepState::from_f64_body(&bad),
            Err(StepBodyError::Header(_))
        ));
    }
}
