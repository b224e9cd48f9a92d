//! What one mission step means, shared by the HTTP service and the headless runner in `clarity-sim`,
//! so that a multi-process mission and an in-process one are the same computation (design.md "Data flow"):
//!
//! - [`Reading`], [`assimilate_batch`] and [`filter_step`]: a step's measurements are put in one
//!   canonical order, (time, agent, sequence), each distinct time is assimilated in one batch update
//!   (math.md §3), then the filter is predicted to the step time; the order in which they arrived
//!   over the network does not change a single bit of the result, and the server and the headless
//!   runner call the same [`filter_step`].
//! - [`Arbiter`]: the fleet's committed plans; a new commitment is accepted only if it keeps
//!   separation from every other agent's current one (design.md "Safety, in layers"), so after every
//!   round of proposals all pairs are separated, whatever order they came in.
//! - [`ClarityStats`]: the summary of a clarity map both report (mean, 5th percentile, minimum,
//!   fraction at or above target).

use crate::error::{ModelError, Result};
use crate::mission::plan::{Conflict, Plan};
use crate::model::estimator::Measurement;
use crate::model::filter::Filter;
use serde::{Deserialize, Serialize};

/// Puts readings in the one order every step assimilates them in: (time, agent, sequence).
pub fn canonical_order(readings: &mut [Reading]) {
    readings.sort_by(|a, b| {
        a.time
            .total_cmp(&b.time)
            .then(a.agent.cmp(&b.agent))
            .then(a.sequence.cmp(&b.sequence))
    });
}

/// Most agents one mission takes (the server refuses more; the feasibility report's fleet bound
/// goes up to it).
pub const MAX_AGENTS: usize = 256;

/// One measurement as an agent reports it: who took it, its per-agent sequence number (for
/// idempotency), when and where.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reading {
    /// Agent index within the mission.
    pub agent: u32,
    /// Per-agent sequence number, strictly increasing for that agent.
    pub sequence: u64,
    /// Mission time (s).
    pub time: f64,
    /// Position (m).
    pub position: [f64; 2],
    /// One value per field component.
    pub values: Vec<f64>,
}

/// Most readings in one update of the filter. An update of m readings builds an m × m innovation
/// matrix and its Cholesky factor (O(m²) memory, O(m³) time); readings at one time beyond this go
/// in consecutive updates of at most this many at that same time. For independent noise (a
/// diagonal R) sequential updates are the batch update exactly (math.md §3: the posterior after
/// conditioning on y₁ then y₂ is the posterior given both), so under the exact and white
/// assimilations the block size changes rounding only (the conservative one treats the blocks as
/// it treats readings at distinct times of a step); batches of at most this many are assimilated bit for bit as before.
pub const ASSIMILATION_BLOCK: usize = 64;

/// Sorts `batch` into the canonical order and assimilates it: the filter is predicted to each distinct
/// time in turn and that time's readings go in updates of at most [`ASSIMILATION_BLOCK`]. On error the readings before the failing
/// time have been assimilated; callers validate readings first (the estimator refuses bad ones
/// without changing state, so a batch of valid readings never fails half way).
pub fn assimilate_batch(estimator: &mut Filter, batch: &mut [Reading]) -> Result<()> {
    if let Some(r) = batch.iter().find(|r| !r.time.is_finite()) {
        return Err(ModelError::NotFinite {
            field: "reading.time",
            value: r.time,
        });
    }
    canonical_order(batch);
    let mut scratch: Vec<Measurement> = Vec::new();
    for group in batch.chunk_by(|a, b| a.time == b.time) {
        for block in group.chunks(ASSIMILATION_BLOCK) {
            scratch.clear();
            scratch.extend(block.iter().map(|r| Measurement {
                position: r.position,
                values: r.values.clone(),
            }));
            estimator.assimilate(block[0].time, &scratch)?;
        }
    }
    Ok(())
}

/// Why (part of) a filter step was refused; the filter went on from its last good state.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StepRefused {
    /// The update at one of the step's times; its readings and the later ones were dropped.
    #[error("assimilating the step's readings: {0}")]
    Assimilation(ModelError),
    /// The prediction to the step time.
    #[error("predicting to the step time: {0}")]
    Prediction(ModelError),
    /// A refusal while step `step` was replayed for late readings ([`crate::mission::lag`]).
    #[error("replaying step {step}: {cause}")]
    Replay { step: u64, cause: Box<StepRefused> },
    /// Late readings older than the oldest kept copy of the filter.
    #[error(
        "{count} readings at or before {oldest_s} s, the oldest time the filter can go back to, were dropped"
    )]
    TooLate { count: usize, oldest_s: f64 },
}

/// The refusals of one step as one line, in the order they happened.
pub fn refusal_message(refusals: &[StepRefused]) -> Option<String> {
    (!refusals.is_empty()).then(|| {
        refusals
            .iter()
            .map(ToString::to_string)
            .collect::<Vec<_>>()
            .join("; ")
    })
}

/// One step of the filter, the one the server's missions and the headless runner both take:
/// `readings` in canonical order, one batch update per distinct time ([`assimilate_batch`]), then
/// the prediction to the step `time`. An update the filter refuses (a covariance no longer positive
/// definite, the exact assimilation's state over its memory budget) changes nothing in it: the
/// readings from the refused time on are dropped, the filter is still predicted to `time`, and the
/// reasons come back (none when the whole step was taken).
#[must_use = "a refused update must be counted or logged"]
pub fn filter_step(filter: &mut Filter, readings: &mut [Reading], time: f64) -> Vec<StepRefused> {
    let mut refused = Vec::new();
    if let Err(e) = assimilate_batch(filter, readings) {
        refused.push(StepRefused::Assimilation(e));
    }
    if let Err(e) = filter.predict_to(time) {
        refused.push(StepRefused::Prediction(e));
    }
    refused
}

/// The committed plan of every agent of a mission, and the separation they must keep.
#[derive(Debug, Clone, PartialEq)]
pub struct Arbiter {
    plans: Vec<Option<Plan>>,
    separation: f64,
}

/// Why the arbiter refused a commitment (a request the state machine refuses is a
/// [`crate::mission::refusal::Refusal`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CommitRefused {
    #[error("agent {agent} is not in this mission of {agents} agents")]
    UnknownAgent { agent: usize, agents: usize },
    #[error("conflicts with agent {other}'s committed plan: {conflict}")]
    Conflict { other: usize, conflict: Conflict },
}

impl Arbiter {
    /// `agents` slots, none committed yet; `separation` (m, ≥ 0) between tubes.
    pub fn new(agents: usize, separation: f64) -> Result<Self> {
        if !(separation.is_finite() && separation >= 0.0) {
            return Err(ModelError::OutOfRange {
                field: "separation",
                value: separation,
                range: "[0, inf)",
            });
        }
        Ok(Self {
            plans: vec![None; agents],
            separation,
        })
    }

    /// Adds a slot for a new agent; returns its index.
    pub fn add_agent(&mut self) -> usize {
        self.plans.push(None);
        self.plans.len() - 1
    }

    /// Every agent's current plan, by index.
    pub fn plans(&self) -> impl Iterator<Item = &Option<Plan>> {
        self.plans.iter()
    }

    /// Agent `agent`'s current plan.
    pub fn plan(&self, agent: usize) -> Option<&Plan> {
        self.plans.get(agent).and_then(Option::as_ref)
    }

    /// The separation (m).
    pub fn separation(&self) -> f64 {
        self.separation
    }

    /// Accepts `plan` as agent `agent`'s commitment from time `t` if, from `t` on, it keeps the
    /// separation from every other agent's current plan (the same test gatekeeper applied against
    /// them, so an agent that planned against the current plans is accepted). A refused plan changes
    /// nothing: the agent's previous commitment stays reserved.
    pub fn propose(&mut self, agent: usize, plan: Plan, t: f64) -> Result<(), CommitRefused> {
        let agents = self.plans.len();
        if agent >= agents {
            return Err(CommitRefused::UnknownAgent { agent, agents });
        }
        for (other, p) in self.plans.iter().enumerate() {
            if let (true, Some(p)) = (other != agent, p) {
                plan.separation_from(p, t, self.separation)
                    .map_err(|conflict| CommitRefused::Conflict { other, conflict })?;
            }
        }
        self.plans[agent] = Some(plan);
        Ok(())
    }
}

/// Mean squared difference between an estimate map and the truth on the same cells (0 when empty).
/// The wind-vector RMSE both the runner and the server report is √(Σ over components of this).
pub fn mean_squared_error(estimate: &[f64], truth: &[f64]) -> f64 {
    if estimate.is_empty() {
        return 0.0;
    }
    estimate
        .iter()
        .zip(truth)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f64>()
        / estimate.len() as f64
}

/// Summary of a clarity map against a target map.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ClarityStats {
    /// Mean clarity.
    pub mean: f64,
    /// 5th percentile (nearest rank).
    pub p5: f64,
    /// Minimum.
    pub min: f64,
    /// Fraction of cells whose clarity is at or above their target.
    pub fraction_at_target: f64,
}

impl ClarityStats {
    /// Statistics of `values` (cells) against `target` (one per cell), or `None` when empty or of
    /// different lengths.
    pub fn of(values: &[f64], target: &[f64]) -> Option<Self> {
        if values.is_empty() || values.len() != target.len() {
            return None;
        }
        let n = values.len();
        let mut sorted = values.to_vec();
        sorted.sort_by(f64::total_cmp);
        // Nearest rank: the smallest value with at least 5% of the cells at or below it.
        let rank = ((0.05 * n as f64).ceil() as usize).clamp(1, n);
        let met = values.iter().zip(target).filter(|(q, t)| q >= t).count();
        Some(Self {
            mean: values.iter().sum::<f64>() / n as f64,
            p5: sorted[rank - 1],
            min: sorted[0],
            fraction_at_target: met as f64 / n as f64,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_use_nearest_rank_and_count_targets_met() {
        let values: Vec<f64> = (0..40).map(|i| i as f64 / 40.0).collect();
        let target = vec![0.5; 40];
        let s = ClarityStats::of(&values, &target).unwrap();
        assert_eq!(s.min, 0.0);
        assert_eq!(s.p5, 1.0 / 40.0); // rank ceil(2) = 2
        assert!((s.mean - 19.5 / 40.0).abs() < 1e-15);
        assert_eq!(s.fraction_at_target, 0.5);
        assert!(ClarityStats::of(&[], &[]).is_none());
        assert!(ClarityStats::of(&[0.1], &[0.1, 0.2]).is_none());
    }
}
