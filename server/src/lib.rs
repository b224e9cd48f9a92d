//! `clarity-server`: the centre of Clarity. It holds the information model every other crate uses
//! and the estimator the server runs for every mission.
//!
//! The mathematics each module implements is stated, with units and the tests that pin it, in
//! server/docs/math.md, cited below and throughout the workspace by section (`math.md §3`); how
//! the crates and the service fit together is server/docs/design.md.
//!
//! The layers, each a folder. A module uses only the modules listed before it; the mission folder
//! comes twice, because its state machine takes the wire's requests while the wire carries its
//! plans:
//!
//! - [`model`]: the information model: kernels, the grid, clarity and the estimator; [`error`]
//!   beside it is their one error type, and every variant names the field that was wrong.
//! - [`thesis`]: the thesis's numbers (the wind mission of thesis 5.2.5, the dwell case of
//!   Fig. 5.1) as named constants and the model values built from them; everything that means the
//!   thesis scenario uses it.
//! - [`mission`], what one mission step means: `step` (the filter step, the separation arbiter),
//!   `plan` (committed plans) and `lag` (late readings), shared by the HTTP service and the
//!   headless runner.
//! - [`api`]: the wire types of the HTTP API (plain serde data with OpenAPI schemas), so that an
//!   agent speaks exactly the shapes the server does.
//! - [`preflight`]: the pre-flight analysis: perceivability, dwell time and a mission's
//!   feasibility.
//! - `recording` (feature `recording`, on with `http`): Rerun recordings of a mission's steps.
//! - [`mission`], one mission's state machine: `lockstep` (every change through one `apply`),
//!   `refusal` (its error type) and `archive` (past steps), plain data without I/O.
//! - [`process`]: starting a `clarity-server` process and reading its address and admin token;
//!   the one launcher of the workspace (the server's HTTP tests, the sim's demo, the end-to-end
//!   tests).
//! - `http` (feature `http`, default on): the HTTP service (server/docs/api.md); the
//!   `clarity-server` binary serves it.
//!
//! The information model builds without the HTTP stack (`default-features = false`), so agents link
//! the same formulas the server runs.

pub mod api;
pub mod error;
pub mod mission;
pub mod model;
pub mod preflight;
pub mod process;
pub mod thesis;

#[cfg(feature = "http")]
pub mod http;
#[cfg(feature = "recording")]
pub mod recording;

pub use error::{ModelError, Result};
