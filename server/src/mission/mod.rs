//! The mission: what one step of a mission means, the same for the HTTP service and the headless
//! runner in `clarity-sim`, built on the information model.
//!
//! - [`step`]: a step's readings in canonical order, assimilated in batches and predicted to the
//!   step time ([`step::filter_step`], the one filter step both callers run); the clarity
//!   statistics of a map.
//! - [`plan`]: agents' committed plans (position tracks with tube radii) as the fleet shares them,
//!   and the separation arbiter that accepts or refuses each newly committed one (math.md §7).
//! - [`lag`]: readings that arrive after their step closed, assimilated at their own time by
//!   re-filtering from a kept copy of the filter.
//! - [`lockstep`]: one mission's state and every change to it, in one place: the lockstep barrier,
//!   the timed clocks, readings accepted or refused ([`refusal`] says why); plain data, no I/O.
//! - [`archive`]: every past step's maps and agents, for replay.

pub mod archive;
pub mod lag;
pub mod lockstep;
pub mod plan;
pub mod refusal;
pub mod step;
