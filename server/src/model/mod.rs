//! The information model: what the field is believed to be and how well it is known.
//!
//! - [`kernel`]: temporal Matérn kernels in state-space form and spatial correlations (math.md §2).
//! - [`grid`]: the domain rectangle and the grid the field is estimated on.
//! - [`clarity`]: clarity, its closed-form dynamics, and the point model the controllers plan with
//!   (math.md §1, §4).
//! - [`estimator`]: the spatiotemporal GP as a Kalman filter in the field basis (math.md §3), built
//!   from a kernel and a grid.
//! - `revisits`: the conservative filter's memory of readings whose residual clones it dropped, so
//!   that a place read again pays for the repetition (server/docs/estimator.md).
//! - [`tiles`]: the same filter over a large regular grid, cut into tiles with halos whose memory
//!   grows with the area.
//! - [`filter`]: a mission's filter, dense or tiled, behind one type.
//!
//! Nothing here knows of missions, agents or the wire: the mission layer and the agents call it.

pub mod clarity;
pub mod estimator;
pub mod filter;
pub mod grid;
pub mod kernel;
mod revisits;
pub mod tiles;
