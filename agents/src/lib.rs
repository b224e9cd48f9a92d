//! `clarity-agents`: one robot's autonomy stack. Robot models, coverage controllers, gatekeeper and
//! the agent loop; it links the information model of `clarity-server` without its HTTP stack.
//!
//! How the modules fit (coverage controllers propose, the safety layer disposes, the agent loop runs both):
//! - [`coverage`]: the direct and ergodic coverage controllers of thesis Ch. 5.2.4 (math.md §5-§6)
//!   and the baselines, on the fleet's clarity map; any of them is gatekeeper's nominal policy;
//! - [`agent`]: one robot's loop (controller → gatekeeper → commit → track) over a [`agent::Vehicle`];
//! - [`model`]: planning models ẋ = f(t, x, u) with input bounds and a known drift field, integrated by
//!   zero-order-hold RK4 into caller-owned buffers;
//! - [`trajectory`]: uniformly sampled trajectories; the piecewise-linear reference between samples and
//!   the rest region after the end are what every safety check refers to;
//! - [`safe_set`]: geofences, no-fly zones and time windows, queried by interval clearances;
//! - [`backup`]: backup controllers π_B and their backup sets C_k;
//! - [`gatekeeper`]: Algorithm 3.1 with robust validity (thesis Def. 3.13, math.md §7) and
//!   inter-agent separation; a coverage controller is its [`gatekeeper::NominalPolicy`];
//! - [`mpc_filter`]: the MPC safety-filter baseline of thesis 3.2.5.2 (clarabel), for comparison;
//! - [`wind`]: the wind a plan must be flyable in, a bound from the fleet's wind estimate.
//!
//! Invariants: gatekeeper never exposes an unvalidated trajectory; `Gatekeeper::committed` is always a
//! robustly valid trajectory (or `None` before the first commit), and an [`agent::Agent`] hands its
//! vehicle nothing else. A coverage command is always finite with ‖u‖ ≤ u_max, never points out of the
//! domain, and depends only on its arguments (controllers cache, they do not keep progress state).

pub mod agent;
pub mod backup;
pub mod coverage;
pub mod gatekeeper;
pub mod model;
pub mod mpc_filter;
pub mod safe_set;
pub mod trajectory;
pub mod wind;
