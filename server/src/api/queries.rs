//! Queries and events: the grid and maps a client reads, point queries, history, and the step
//! events of the stream.

use crate::model::grid::Grid;
use serde::Deserialize;
use serde::Serialize;
use utoipa::ToSchema;

use super::AgentStatus;

/// A regular grid: `nx` × `ny` cells of `dx_m` × `dy_m` from the corner (x0_m, y0_m); values are
/// row-major with x fastest, cell centres at (x0 + (i + ½) dx, y0 + (j + ½) dy).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GridInfo {
    pub x0_m: f64,
    pub y0_m: f64,
    pub nx: usize,
    pub ny: usize,
    pub dx_m: f64,
    pub dy_m: f64,
}

impl GridInfo {
    /// The shape of a regular grid; `None` for a point set.
    pub fn of(grid: &Grid) -> Option<Self> {
        let shape = grid.regular_shape()?;
        let [x0_m, y0_m] = grid.domain().origin();
        Some(GridInfo {
            x0_m,
            y0_m,
            nx: shape.nx,
            ny: shape.ny,
            dx_m: shape.dx,
            dy_m: shape.dy,
        })
    }

    /// The number of nodes, nx·ny.
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index of node (i, j): j·nx + i.
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    /// The position of node k, the centre of its cell.
    pub fn node(&self, k: usize) -> [f64; 2] {
        let (i, j) = (k % self.nx, k / self.nx);
        [
            self.x0_m + (i as f64 + 0.5) * self.dx_m,
            self.y0_m + (j as f64 + 0.5) * self.dy_m,
        ]
    }
}

/// A map on the grid at a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MapView {
    pub grid: GridInfo,
    pub step: u64,
    pub time_s: f64,
    pub values: Vec<f64>,
}

/// The estimate at a point (`GET .../point?x=&y=`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PointView {
    pub step: u64,
    pub time_s: f64,
    pub clarity: f64,
    /// Posterior mean of each component.
    pub mean: Vec<f64>,
    /// Posterior standard deviation of each component (shared by all components).
    pub std: Vec<f64>,
    /// The truth at the nearest grid point, for a simulated mission whose truth is known.
    pub truth: Option<Vec<f64>>,
}

/// Clarity statistics over the cells of a rectangle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StatsView {
    pub step: u64,
    pub time_s: f64,
    pub mean: f64,
    /// 5th percentile (nearest rank).
    pub p5: f64,
    pub min: f64,
    /// Fraction of cells at or above their target.
    pub fraction_at_target: f64,
    pub cells: usize,
}

/// One step of `GET .../history`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HistoryPoint {
    pub step: u64,
    pub time_s: f64,
    pub mean: f64,
    pub p5: f64,
    pub min: f64,
    pub fraction_at_target: f64,
    /// √(Σ_c mean over cells of (estimate_c − truth_c)²), once the truth of the step is known.
    pub rmse: Option<f64>,
}

/// The fleet at a step (`GET .../trajectories`, for replay): where each agent was and the plans it
/// held, from the mission's archive (f32 positions; plans thinned to every second point).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetAt {
    pub step: u64,
    pub time_s: f64,
    /// By agent id.
    pub agents: Vec<AgentAt>,
}

/// One agent in a [`FleetAt`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentAt {
    pub agent: u32,
    /// Its reading position at the step (m); `None` before its first reading.
    pub position: Option<[f64; 2]>,
    /// The committed plan's reference positions.
    pub committed: Vec<[f64; 2]>,
    /// The nominal plan of its last heartbeat.
    pub nominal: Vec<[f64; 2]>,
}

/// One archived step of the fleet's series (`GET .../agents/series`): what each agent was and had
/// done at the step, from the mission's archive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetSeriesStep {
    pub step: u64,
    pub time_s: f64,
    /// By agent id: the agents registered by then.
    pub agents: Vec<AgentSeriesPoint>,
}

/// One agent in a [`FleetSeriesStep`] (f32 position and battery, as archived).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentSeriesPoint {
    pub agent: u32,
    /// Its reading position at the step (m); `None` before its first reading.
    pub position: Option<[f64; 2]>,
    /// State of charge in [0, 1] of its latest telemetry at the step; `None` before its first.
    pub battery: Option<f64>,
    pub status: AgentStatus,
    /// Its proposals accepted so far, and the steps it proposed no new plan.
    pub commits: u64,
    pub holds: u64,
    /// Readings accepted so far.
    pub readings: u64,
    /// Readings refused so far, and of those the late ones.
    pub readings_refused: u64,
    pub readings_late: u64,
}

/// An agent in a [`StepEvent`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentBrief {
    pub agent: u32,
    pub status: AgentStatus,
    pub position: Option<[f64; 2]>,
    pub battery: Option<f64>,
    pub commits: u64,
    pub holds: u64,
}

/// The arbiter's decision on one agent's proposal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CommitBrief {
    pub agent: u32,
    pub accepted: bool,
}

/// The event sent on `GET .../events` after every step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepEvent {
    pub step: u64,
    pub time_s: f64,
    pub stats: StatsView,
    pub agents: Vec<AgentBrief>,
    /// The decisions on the proposals that led to this step.
    pub commits: Vec<CommitBrief>,
}
