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
//! - [`plot`]: comparison plots of runs (SVG line charts: mean clarity, RMSE against mission time).
//! - [`record`]: a Rerun `.rrd` recording of a run (maps, drones, plans and series on mission time).
//!
//! The `clarity-sim` binary is thin glue over these (`clarity-sim fit-kernel FILE`).

pub mod compare;
pub mod drone;
pub mod plot;
pub mod record;
pub mod runner;
pub mod scenario;
pub mod synthetic;
pub mod variogram;
pub mod wind;
