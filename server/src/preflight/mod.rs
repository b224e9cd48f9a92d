//! The pre-flight analysis (thesis 5.1): what a robot, a drone's battery and a fleet can achieve,
//! answered before a mission flies.
//!
//! - [`perceivability`]: the HJB of thesis (5.20) over (robot state, clarity): the (q*, T)
//!   perceivability domain, the optimal control and trajectory (math.md §8).
//! - [`dwell`]: the energy-aware dwell time (thesis 5.1.3.1) and the feasibility bounds of a
//!   mission's targets: one drone's hold limit q∞ and the fleet's mean-clarity bound (math.md §4).
//! - [`feasibility`]: a mission's feasibility report: each target against one drone's hold limit,
//!   the fleet's mean-clarity bound for 1..=10 drones, and warnings.
//! - [`requests`]: the perceivability and dwell requests and answers as the API speaks them, and
//!   the functions between them (the HTTP handlers and the CLI call the same).

pub mod dwell;
pub mod feasibility;
pub mod perceivability;
pub mod requests;
