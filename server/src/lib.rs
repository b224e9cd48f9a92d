//! `clarity-server`: the centre of Clarity. It holds the information model every other crate uses
//! and the estimator the server runs for every mission.
//!
//! The mathematics each module implements is stated, with units and the tests that pin it, in
//! server/docs/math.md, cited below and throughout the workspace by section (`math.md §3`); how
//! the crates and the service fit together is server/docs/design.md.
//!
//! - [`kernel`]: temporal Matérn kernels in state-space form and spatial correlations (math.md §2).
//! - [`clarity`]: clarity, its closed-form dynamics, and the point model the controllers plan with
//!   (math.md §1, §4).
//! - [`grid`]: the domain rectangle and the grid the field is estimated on.
//! - [`perceivability`]: the HJB of thesis (5.20) over (robot state, clarity): the (q*, T)
//!   perceivability domain, the optimal control and trajectory (math.md §8).
//! - [`dwell`]: the energy-aware dwell time (thesis 5.1.3.1) and the feasibility bounds of a
//!   mission's targets: one drone's hold limit q∞ and the fleet's mean-clarity bound (math.md §4).
//! - [`analysis`]: the perceivability and dwell requests and answers as the API speaks them, and
//!   the functions between them (the HTTP handlers and the CLI call the same).
//! - [`feasibility`]: a mission's feasibility report (math.md §4): each target against one drone's
//!   hold limit, the fleet's mean-clarity bound for 1..=10 drones, and warnings.
//! - [`estimator`]: the spatiotemporal GP as a Kalman filter in the field basis (math.md §3).
//! - [`plan`]: agents' committed plans (position tracks with tube radii) as the fleet shares them,
//!   and the separation arbiter that accepts or refuses each newly committed one (math.md §7).
//! - [`mission`]: what a mission step means — canonical batch assimilation, arbitration of
//!   commitments, clarity statistics — shared by the HTTP service and the headless runner.
//! - [`lag`]: readings that arrive after their step closed, assimilated at their own time by
//!   re-filtering from a kept copy of the filter (the server's fixed-lag buffer).
//! - [`api`]: the wire types of the HTTP API (plain serde data with OpenAPI schemas), so that an
//!   agent speaks exactly the shapes the server does.
//! - [`error`]: the one error type; every variant names the field that was wrong.
//! - `recording` (feature `recording`, on with `http`): Rerun recordings of a mission's steps.
//! - `http` (feature `http`, default on): the HTTP service (server/docs/api.md); the
//!   `clarity-server` binary serves it.
//!
//! The information model builds without the HTTP stack (`default-features = false`), so agents link
//! the same formulas the server runs.

pub mod analysis;
pub mod api;
pub mod clarity;
pub mod dwell;
pub mod error;
pub mod estimator;
pub mod feasibility;
pub mod grid;
pub mod kernel;
pub mod lag;
pub mod mission;
pub mod perceivability;
pub mod plan;

#[cfg(feature = "http")]
pub mod http;
#[cfg(feature = "recording")]
pub mod recording;

pub use error::{ModelError, Result};
