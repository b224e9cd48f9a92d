//! `clarity-sim`: the simulated world that lets the whole system run without hardware.
//!
//! - [`wind`]: the true wind — CF netCDF-3 wind files, their placement onto a mission's domain and
//!   clock, and the trilinear truth every simulated drone flies through.
//! - [`synthetic`]: a field drawn exactly from the separable GP, for scenarios where the model is right.
//! - [`variogram`]: kernel hyperparameters from data by the empirical semi-variogram.
//! - [`drone`]: simulated drones implementing the agents' `Vehicle`: tracking, wind, sensor, battery.
//! - [`scenario`]: mission presets (`thesis`, `demo`) and scenarios from any wind file.
//! - [`runner`]: the headless mission runner: estimator, fleet and world stepping as a lockstep
//!   mission does, with its time series, final maps and observers.
//! - [`compare`]: the controller comparison table.
//! - [`estimate`]: the offline estimate: a mission spec and a readings CSV through the server's
//!   estimator, and the posterior on the grid as JSON, to score the filter against other GP code.
//! - [`plot`]: comparison plots of runs (SVG line charts: mean clarity, RMSE against mission time)
//!   and the dwell's clarity-energy Pareto front.
//! - [`preflight`]: the human summaries of the perceivability, dwell and feasibility answers.
//! - [`record`]: a Rerun `.rrd` recording of a run (maps, drones, plans and series on mission time).
//! - [`remote`]: one simulated agent of a mission served over HTTP, stepping as the runner does.
//! - [`client`]: the one blocking client of the server's HTTP API (agents, launcher, tests).
//! - [`launch`]: starting a server process, a simulated mission on it and its fleet (the demo and the
//!   end-to-end tests).
//!
//! The binaries are thin glue over these: `clarity-sim` (fit-kernel, run, compare, demo,
//! perceivability, dwell, feasibility, estimate) and `clarity-agent` (one agent process, [`remote`]).

pub mod client;
pub mod compare;
pub mod drone;
pub mod estimate;
pub mod launch;
pub mod plot;
pub mod preflight;
pub mod record;
pub mod remote;
pub mod runner;
pub mod scenario;
pub mod synthetic;
pub mod variogram;
pub mod wind;
