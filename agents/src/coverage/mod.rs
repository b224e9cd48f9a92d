//! Coverage controllers (thesis Ch. 5.2.4, math.md §5-§6): from the time, the robot position, the
//! fleet's clarity map q(t, ·), the target map q̄(·) and fleet-shared data, a 2-D velocity command
//! with ‖u‖ ≤ u_max. For the single integrator it is the input; for higher-order models it is the
//! reference of an inner loop ([`policy`]).
//!
//! - [`basis`]: the normalised cosine basis on the cell centres (DCT-II) and its Sobolev weights;
//! - [`direct`]: the direct method (thesis 5.43-5.48, math.md §5);
//! - [`ergodic`]: the indirect method: time-to-target TSD and Mathew–Mezić spectral multiscale
//!   coverage with a shared [`ergodic::VisitHistory`] (thesis 5.49-5.50, math.md §6);
//! - [`guard`]: the closest command that keeps gatekeeper's margin from walls and no-fly zones;
//! - [`baselines`]: lawnmower, greedy and random-waypoint controllers to compare against;
//! - [`policy`]: any controller as gatekeeper's [`crate::gatekeeper::NominalPolicy`].
//!
//! Contract of [`CoverageController::command`]: the command is a function of its arguments only.
//! Controllers may cache work (basis coefficients of the maps) but never advance internal state, so
//! gatekeeper can call them along a hypothetical rollout without disturbing the real agent.

pub mod baselines;
pub mod basis;
pub mod direct;
pub mod ergodic;
pub mod guard;
pub mod policy;

use clarity_server::ModelError;
use clarity_server::model::grid::{Domain, Grid, RegularGrid};
use nalgebra::Vector2;
use thiserror::Error;

pub use basis::CosineBasis;
pub use guard::SafeCommand;

/// A coverage input or configuration is invalid; names the field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CoverageError {
    /// A scalar parameter is out of range.
    #[error("{field}: {reason} (got {value})")]
    Parameter {
        /// Parameter name.
        field: &'static str,
        /// What is required.
        reason: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A map has the wrong number of values.
    #[error("{field}: expected {expected} values, got {got}")]
    WrongLength {
        /// Which map.
        field: &'static str,
        /// Grid size.
        expected: usize,
        /// Values given.
        got: usize,
    },
    /// The controllers need a regular grid of cell centres (the DCT-II is defined on it).
    #[error("{field}: the grid must be a regular grid of cell centres")]
    NotRegular {
        /// Which grid.
        field: &'static str,
    },
    /// A clarity value is not a finite number in [0, 1].
    #[error("{field}[{index}] = {value} is not a clarity in [0, 1]")]
    NotClarity {
        /// Which map.
        field: &'static str,
        /// Cell index.
        index: usize,
        /// Offending value.
        value: f64,
    },
    /// Two things that must share a grid (or basis) do not.
    #[error("{field}: does not match the controller's grid or basis")]
    Mismatch {
        /// What did not match.
        field: &'static str,
    },
    /// An error from the information model.
    #[error(transparent)]
    Model(#[from] ModelError),
}

pub(crate) fn param(field: &'static str, reason: &'static str, value: f64) -> CoverageError {
    CoverageError::Parameter {
        field,
        reason,
        value,
    }
}

/// [`clarity_server::error::positive`], its refusal (not finite or not > 0) as a
/// [`CoverageError::Parameter`].
pub(crate) fn positive(field: &'static str, value: f64) -> Result<f64, CoverageError> {
    clarity_server::error::positive(field, value)
        .map_err(|_| param(field, "must be finite and > 0", value))
}

/// A read-only, validated view of a clarity map: a regular grid and one value in [0, 1] per cell
/// (row-major, x fastest, as [`Grid::regular`] lays them out).
#[derive(Debug, Clone, Copy)]
pub struct ClarityView<'a> {
    grid: &'a Grid,
    shape: RegularGrid,
    values: &'a [f64],
}

impl<'a> ClarityView<'a> {
    /// Checks that `grid` is regular, that there is one value per cell, and that each is in [0, 1].
    /// `field` names the map in errors ("clarity", "target clarity").
    pub fn new(
        field: &'static str,
        grid: &'a Grid,
        values: &'a [f64],
    ) -> Result<Self, CoverageError> {
        let shape = grid
            .regular_shape()
            .ok_or(CoverageError::NotRegular { field })?;
        if values.len() != grid.len() {
            return Err(CoverageError::WrongLength {
                field,
                expected: grid.len(),
                got: values.len(),
            });
        }
        if let Some((index, &value)) = values
            .iter()
            .enumerate()
            .find(|(_, v)| !(0.0..=1.0).contains(*v))
        {
            return Err(CoverageError::NotClarity {
                field,
                index,
                value,
            });
        }
        Ok(Self {
            grid,
            shape,
            values,
        })
    }
    /// The grid.
    pub fn grid(&self) -> &'a Grid {
        self.grid
    }
    /// Its regular shape.
    pub fn shape(&self) -> RegularGrid {
        self.shape
    }
    /// The values, one per cell.
    pub fn values(&self) -> &'a [f64] {
        self.values
    }
}

/// The clarity map q(t, ·) and the target map q̄(·) on the same grid.
#[derive(Debug, Clone, Copy)]
pub struct CoverageMaps<'a> {
    clarity: ClarityView<'a>,
    target: ClarityView<'a>,
}

impl<'a> CoverageMaps<'a> {
    /// Both maps must be on the same grid (same domain and shape).
    pub fn new(clarity: ClarityView<'a>, target: ClarityView<'a>) -> Result<Self, CoverageError> {
        if !same_grid(clarity.grid, target.grid) {
            return Err(CoverageError::Mismatch {
                field: "target clarity grid",
            });
        }
        Ok(Self { clarity, target })
    }
    /// q(t, ·).
    pub fn clarity(&self) -> &ClarityView<'a> {
        &self.clarity
    }
    /// q̄(·).
    pub fn target(&self) -> &ClarityView<'a> {
        &self.target
    }
    /// The grid both share.
    pub fn grid(&self) -> &'a Grid {
        self.clarity.grid
    }
    /// The domain.
    pub fn domain(&self) -> &'a Domain {
        self.clarity.grid.domain()
    }
}

/// What changed in the maps since a controller last prepared for them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum MapsChanged {
    /// Neither map: the prepared work still holds.
    Neither,
    /// The clarity map only: work that depends on the target alone still holds.
    ClarityOnly,
    /// The target map (or nothing was prepared yet): everything is redone.
    Target,
}

/// The clarity and target maps a controller last prepared for, so that a command on the same
/// maps (every agent of a step, every nominal rollout step) skips the per-map work.
#[derive(Debug, Clone, Default)]
pub(crate) struct PreparedMaps {
    clarity: Vec<f64>,
    target: Vec<f64>,
    prepared: bool,
}

impl PreparedMaps {
    /// What changed between the maps last [`PreparedMaps::record`]ed and `maps` (compared
    /// value by value, so a NaN always counts as changed).
    pub(crate) fn changed(&self, maps: &CoverageMaps<'_>) -> MapsChanged {
        if !(self.prepared && self.target == maps.target().values()) {
            MapsChanged::Target
        } else if self.clarity == maps.clarity().values() {
            MapsChanged::Neither
        } else {
            MapsChanged::ClarityOnly
        }
    }

    /// The controller has prepared for `maps`.
    pub(crate) fn record(&mut self, maps: &CoverageMaps<'_>) {
        self.clarity.clear();
        self.clarity.extend_from_slice(maps.clarity().values());
        self.target.clear();
        self.target.extend_from_slice(maps.target().values());
        self.prepared = true;
    }
}

pub(crate) fn same_grid(a: &Grid, b: &Grid) -> bool {
    std::ptr::eq(a, b) || (a.domain() == b.domain() && a.regular_shape() == b.regular_shape())
}

/// What the fleet shares with every agent's controller.
#[derive(Debug, Clone, Copy)]
pub struct FleetContext<'a> {
    agent_index: usize,
    fleet_size: usize,
    history: Option<&'a ergodic::VisitHistory>,
}

impl<'a> FleetContext<'a> {
    /// Agent `agent_index` of `fleet_size` (≥ 1), with the shared visit history if the fleet keeps one.
    pub fn new(
        agent_index: usize,
        fleet_size: usize,
        history: Option<&'a ergodic::VisitHistory>,
    ) -> Result<Self, CoverageError> {
        if fleet_size == 0 {
            return Err(param("fleet_size", "must be >= 1", 0.0));
        }
        if agent_index >= fleet_size {
            return Err(param(
                "agent_index",
                "must be < fleet_size",
                agent_index as f64,
            ));
        }
        Ok(Self {
            agent_index,
            fleet_size,
            history,
        })
    }
    /// A fleet of one without history.
    pub fn single() -> Self {
        Self {
            agent_index: 0,
            fleet_size: 1,
            history: None,
        }
    }
    /// This agent's index.
    pub fn agent_index(&self) -> usize {
        self.agent_index
    }
    /// Number of agents.
    pub fn fleet_size(&self) -> usize {
        self.fleet_size
    }
    /// The shared visit history.
    pub fn history(&self) -> Option<&'a ergodic::VisitHistory> {
        self.history
    }
}

/// A coverage controller: a velocity command with ‖u‖ ≤ [`CoverageController::u_max`].
pub trait CoverageController {
    /// The command bound (m/s).
    fn u_max(&self) -> f64;
    /// Whether this controller can serve these maps and fleet data (same grid as it was built for).
    fn check(&self, maps: &CoverageMaps<'_>, fleet: &FleetContext<'_>)
    -> Result<(), CoverageError>;
    /// The command at (t, position). Total: finite, ‖u‖ ≤ u_max for every input; zero (hold) when
    /// the inputs are unusable (non-finite position, maps that fail [`CoverageController::check`]).
    fn command(
        &mut self,
        t: f64,
        position: Vector2<f64>,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Vector2<f64>;
}

/// Below this fraction of the desired command's norm, the safe command counts as much weaker: a
/// wall or a zone takes most of it away, and the greedy direction is tried instead.
pub(crate) const WEAK_COMMAND: f64 = 0.5;

/// The safe version of `u_des` ([`SafeCommand`]); when that keeps less than [`WEAK_COMMAND`] of it
/// and there is a greedy `goal`, the safe command towards the goal if that one is stronger.
pub(crate) fn safe_or_greedy(
    guard: &mut SafeCommand,
    t: f64,
    p: Vector2<f64>,
    u_des: Option<Vector2<f64>>,
    goal: Option<Vector2<f64>>,
    u_max: f64,
) -> Vector2<f64> {
    let safe = u_des.map(|u| (guard.apply(t, p, u, u_max), u.norm()));
    if let Some((u, want)) = safe
        && u.norm() >= WEAK_COMMAND * want
    {
        return u;
    }
    let greedy = goal.map(|g| guard.apply(t, p, go_to(p, g, u_max, guard.tau()), u_max));
    match (safe, greedy) {
        (Some((u, _)), Some(g)) => {
            if g.norm() > u.norm() {
                g
            } else {
                u
            }
        }
        (Some((u, _)), None) => u,
        (None, Some(g)) => g,
        (None, None) => Vector2::zeros(),
    }
}

/// Unit vector along `v`, or `None` when ‖v‖ ≤ `threshold` (or not finite).
pub(crate) fn direction(v: Vector2<f64>, threshold: f64) -> Option<Vector2<f64>> {
    let n = v.norm();
    (n.is_finite() && n > threshold && n > 0.0).then(|| v / n)
}

/// Index of the cell with the largest clarity deficit q̄ − q, if any deficit is positive
/// (ties: the lowest index, so the choice is deterministic).
pub(crate) fn largest_deficit(maps: &CoverageMaps<'_>) -> Option<usize> {
    let q = maps.clarity.values;
    let qb = maps.target.values;
    let mut best: Option<(usize, f64)> = None;
    for (i, (a, b)) in q.iter().zip(qb).enumerate() {
        let d = b - a;
        if d > 0.0 && best.is_none_or(|(_, bd)| d > bd) {
            best = Some((i, d));
        }
    }
    best.map(|(i, _)| i)
}

/// Velocity that flies to `goal` at u_max and slows to arrive (speed ≤ distance/τ), so it does not
/// overshoot a zero-order-hold step of length ≤ τ.
pub(crate) fn go_to(p: Vector2<f64>, goal: Vector2<f64>, u_max: f64, tau: f64) -> Vector2<f64> {
    let d = goal - p;
    let n = d.norm();
    if !(n.is_finite() && n > 0.0) {
        return Vector2::zeros();
    }
    d * (u_max.min(n / tau) / n)
}

pub(crate) fn point(p: [f64; 2]) -> Vector2<f64> {
    Vector2::new(p[0], p[1])
}
