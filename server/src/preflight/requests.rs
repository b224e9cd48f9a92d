//! Pre-flight analysis as the API speaks it (thesis 5.1): the requests and answers of
//! `POST /api/analysis/perceivability` and `POST /api/analysis/dwell`, and the pure functions that
//! turn one into the other. The HTTP handlers (`http::analysis`) and the `clarity-sim
//! perceivability` / `clarity-sim dwell` subcommands both call these, so the CLI prints exactly the
//! API's answer.
//!
//! Plain data and computation: no I/O, no clocks but the solve's wall time.

use std::time::Instant;

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::ModelError;
use crate::preflight::dwell::{Dwell, EnergyModel, MAX_FRONT_POINTS};
use crate::preflight::perceivability::{
    Axis, Control, Drift, GridSpec, PerceivabilityError, PerceivabilityProblem, ProblemSpec,
    Region, Robot, Scheme, Sensing, SolverOptions, Start, fig_5_3,
};
use crate::thesis::fig_5_1;

/// The most memory one perceivability solve may take (bytes): V, the dynamics and the snapshots.
pub const MAX_MEMORY_BYTES: u64 = 256 << 20;
/// The most node updates (nodes × time steps) one solve may take: tens of seconds at most on two
/// cores (server/docs/perceivability.md has the rates).
pub const MAX_NODE_UPDATES: u64 = 1_000_000_000;
/// The most trajectory samples an answer carries (the closed loop is integrated finer).
pub const MAX_TRAJECTORY_POINTS: usize = 1001;
/// Pareto front points when the request gives none.
pub const DEFAULT_FRONT_POINTS: usize = 101;

// ---------------------------------------------------------------------------------------------
// Wire types
// ---------------------------------------------------------------------------------------------

/// The robot's kinematics (thesis 5.1.3.3).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobotWire {
    /// ẋ = u + w(x), |u_i| ≤ u_max on each axis.
    SingleIntegrator { u_max_m_s: f64 },
    /// ẋ = v (cos θ, sin θ) + w(x), θ̇ = ω, |ω| ≤ ω_max.
    DubinsBoat {
        speed_m_s: f64,
        omega_max_rad_s: f64,
    },
}

/// The drift w(x) (m/s) carrying the robot.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum DriftWire {
    /// No drift (the default).
    #[default]
    Still,
    /// The same drift everywhere.
    Uniform { w_m_s: [f64; 2] },
    /// w = (max(0, shear · x₂), cross); the thesis's current is shear 3 /s, cross −0.5 m/s.
    Shear { shear_per_s: f64, cross_m_s: f64 },
}

/// Where the quantity can be measured (C = 1 inside, 0 outside).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RegionWire {
    Rectangle {
        min_m: [f64; 2],
        max_m: [f64; 2],
    },
    /// Vertices in order, not repeated at the end.
    Polygon {
        vertices_m: Vec<[f64; 2]>,
    },
}

/// One grid axis: `n` nodes from `min_m` to `max_m` inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AxisWire {
    pub min_m: f64,
    pub max_m: f64,
    pub n: usize,
}

/// The grid over (position, heading, clarity).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GridWire {
    pub x: AxisWire,
    pub y: AxisWire,
    /// Heading nodes over [0, 2π): the Dubins boat only (≥ 8); leave out for the single integrator.
    #[serde(default)]
    pub heading_n: Option<usize>,
    /// Clarity nodes over [0, 1] (≥ 3).
    pub clarity_n: usize,
}

/// The scheme for the robot state (both monotone and consistent; server/docs/perceivability.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum SchemeWire {
    /// The default: stable at any Courant number (default 2).
    #[default]
    SemiLagrangian,
    /// First-order upwind under the CFL condition (Courant number ≤ 1, default 0.9).
    Upwind,
}

/// A start state for the optimal trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct StartWire {
    pub position_m: [f64; 2],
    /// The Dubins boat's heading (rad); leave out for the single integrator.
    #[serde(default)]
    pub heading_rad: Option<f64>,
    /// q₀ in [0, 1].
    pub clarity: f64,
}

/// `POST /api/analysis/perceivability`: a perceivability question (thesis 5.1.2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PerceivabilityRequest {
    pub robot: RobotWire,
    #[serde(default)]
    pub drift: DriftWire,
    pub region: RegionWire,
    /// R > 0: measurement noise intensity (math.md §1).
    pub measurement_noise: f64,
    /// Q > 0: process noise intensity of the quantity (math.md §1).
    pub process_noise: f64,
    /// T > 0 (s).
    pub horizon_s: f64,
    /// q* in [0, 1].
    pub target_clarity: f64,
    pub grid: GridWire,
    /// With a start, the answer carries the optimal closed-loop trajectory from it.
    #[serde(default)]
    pub start: Option<StartWire>,
    /// Default semi-Lagrangian.
    #[serde(default)]
    pub scheme: SchemeWire,
    /// Courant number: (0, 8] semi-Lagrangian (default 2), (0, 1] upwind (default 0.9).
    #[serde(default)]
    pub cfl: Option<f64>,
}

/// One sample of the optimal trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TrajectoryPointView {
    pub t_s: f64,
    pub position_m: [f64; 2],
    pub heading_rad: Option<f64>,
    pub clarity: f64,
    /// The control from this sample on: (u₁, u₂) m/s for the single integrator, (ω) rad/s for the
    /// Dubins boat.
    pub control: Vec<f64>,
}

/// The answer from the start state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StartView {
    /// V(0, x₀, q₀): the best clarity reachable at T.
    pub value: f64,
    /// V(0, x₀, q₀) ≥ q* (5.21).
    pub perceivable: bool,
    /// q(T) the closed loop reached.
    pub final_clarity: f64,
    pub reaches_target: bool,
    /// At most 1001 samples, evenly spaced in time.
    pub trajectory: Vec<TrajectoryPointView>,
}

/// The answer to a perceivability question.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PerceivabilityView {
    /// Grid nodes (m): x₁, x₂; heading nodes (rad, empty for the single integrator); clarity nodes.
    pub x_m: Vec<f64>,
    pub y_m: Vec<f64>,
    pub heading_rad: Vec<f64>,
    pub clarity: Vec<f64>,
    /// The (q*, T) domain (5.21): for each state node, index (ix·ny + iy)·nh + ih (nh = 1 without
    /// heading), the least start clarity from which q* is reachable; `null` where it is not
    /// reachable at all. V is non-decreasing in clarity, so the domain is {q ≥ required}.
    pub required_clarity: Vec<Option<f64>>,
    /// Δτ of the scheme (s) and the number of steps.
    pub time_step_s: f64,
    pub steps: u64,
    /// Wall time of the solve (s).
    pub solve_s: f64,
    pub start: Option<StartView>,
}

/// `POST /api/analysis/dwell`: the energy-aware dwell time (thesis 5.1.3.1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DwellRequest {
    /// C ≠ 0 (default 1).
    #[serde(default = "one")]
    pub sensing_gain: f64,
    /// R > 0.
    pub measurement_noise: f64,
    /// Q > 0.
    pub process_noise: f64,
    /// p₀ > 0 (J): flying to the target and back.
    pub fixed_energy_j: f64,
    /// p₁ > 0 (W): power drawn while dwelling.
    pub hover_power_w: f64,
    /// q₀ in [0, q∞) (default 0).
    #[serde(default)]
    pub start_clarity: f64,
    /// Points of the Pareto front, 2..=100000 (default 101).
    #[serde(default)]
    pub front_points: Option<usize>,
    /// The front's longest dwell (s); default the time to gain 99% of what dwelling can.
    #[serde(default)]
    pub front_max_dwell_s: Option<f64>,
}

fn one() -> f64 {
    1.0
}

/// One point of the clarity-energy Pareto front.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ParetoPointView {
    pub dwell_s: f64,
    pub energy_j: f64,
    pub clarity: f64,
}

/// The dwell answer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct DwellView {
    /// T* (s): maximises (q(T) − q₀)/E(T).
    pub optimal_dwell_s: f64,
    pub clarity_at_optimum: f64,
    pub energy_at_optimum_j: f64,
    /// (q(T*) − q₀)/E(T*), per J.
    pub gain_per_joule: f64,
    /// q∞: the clarity dwelling forever holds.
    pub hold_limit: f64,
    /// Dwell time (s) to gain 99% of (q∞ − q₀).
    pub saturation_time_s: f64,
    pub front: Vec<ParetoPointView>,
}

// ---------------------------------------------------------------------------------------------
// Conversions
// ---------------------------------------------------------------------------------------------

/// The field a model error names.
pub fn model_field(e: &ModelError) -> &'static str {
    PerceivabilityError::Model(e.clone()).field()
}

impl PerceivabilityRequest {
    /// The thesis case of Fig. 5.3 (math.md §9, [`fig_5_3`]) for `robot`, at `nodes_per_m` in x₁
    /// and x₂, `heading_n` headings (the Dubins boat only), 11 clarity nodes, from the common
    /// start.
    pub fn fig_5_3(robot: RobotWire, nodes_per_m: f64, heading_n: usize) -> Self {
        let model = robot.model();
        let g = fig_5_3::grid(model, nodes_per_m, heading_n, 11);
        let axis = |a: Axis| AxisWire {
            min_m: a.min,
            max_m: a.max,
            n: a.n,
        };
        let s = fig_5_3::start(model);
        // R, Q, T and q* as the solver's preset has them.
        let spec = fig_5_3::spec(model, g, SolverOptions::default());
        PerceivabilityRequest {
            robot,
            drift: spec.drift.into(),
            region: RegionWire::Rectangle {
                min_m: fig_5_3::SQUARE_MIN,
                max_m: fig_5_3::SQUARE_MAX,
            },
            measurement_noise: spec.sensing.measurement_noise,
            process_noise: spec.sensing.process_noise,
            horizon_s: spec.horizon_s,
            target_clarity: spec.target_clarity,
            grid: GridWire {
                x: axis(g.x),
                y: axis(g.y),
                heading_n: g.heading_n,
                clarity_n: g.clarity_n,
            },
            start: Some(StartWire {
                position_m: s.position,
                heading_rad: s.heading,
                clarity: s.clarity,
            }),
            scheme: SchemeWire::SemiLagrangian,
            cfl: None,
        }
    }

    /// The solver's problem, with the API's budgets ([`MAX_MEMORY_BYTES`], [`MAX_NODE_UPDATES`]).
    pub fn problem(&self) -> ProblemSpec {
        let drift = match self.drift {
            DriftWire::Still => Drift::Still,
            DriftWire::Uniform { w_m_s } => Drift::Uniform { w: w_m_s },
            DriftWire::Shear {
                shear_per_s,
                cross_m_s,
            } => Drift::Shear {
                shear_per_s,
                cross_m_s,
            },
        };
        let region = match &self.region {
            RegionWire::Rectangle { min_m, max_m } => Region::Rectangle {
                min: *min_m,
                max: *max_m,
            },
            RegionWire::Polygon { vertices_m } => Region::Polygon {
                vertices: vertices_m.clone(),
            },
        };
        let axis = |a: AxisWire| Axis::new(a.min_m, a.max_m, a.n);
        let scheme = match self.scheme {
            SchemeWire::SemiLagrangian => Scheme::SemiLagrangian,
            SchemeWire::Upwind => Scheme::Upwind,
        };
        ProblemSpec {
            robot: self.robot.model(),
            drift,
            sensing: Sensing {
                region,
                measurement_noise: self.measurement_noise,
                process_noise: self.process_noise,
            },
            horizon_s: self.horizon_s,
            target_clarity: self.target_clarity,
            grid: GridSpec {
                x: axis(self.grid.x),
                y: axis(self.grid.y),
                heading_n: self.grid.heading_n,
                clarity_n: self.grid.clarity_n,
            },
            options: SolverOptions {
                scheme,
                cfl: self.cfl.unwrap_or(scheme.default_cfl()),
                memory_budget_bytes: MAX_MEMORY_BYTES,
                max_node_updates: Some(MAX_NODE_UPDATES),
                ..SolverOptions::default()
            },
        }
    }

    /// The start state, if any.
    pub fn start_state(&self) -> Option<Start> {
        self.start.map(|s| Start {
            position: s.position_m,
            heading: s.heading_rad,
            clarity: s.clarity,
        })
    }

    /// Validates the request, the budgets included, before any work.
    pub fn validate(&self) -> Result<PerceivabilityProblem, PerceivabilityError> {
        PerceivabilityProblem::new(self.problem())
    }
}

impl From<Drift> for DriftWire {
    fn from(d: Drift) -> Self {
        match d {
            Drift::Still => DriftWire::Still,
            Drift::Uniform { w } => DriftWire::Uniform { w_m_s: w },
            Drift::Shear {
                shear_per_s,
                cross_m_s,
            } => DriftWire::Shear {
                shear_per_s,
                cross_m_s,
            },
        }
    }
}

impl RobotWire {
    fn model(self) -> Robot {
        match self {
            RobotWire::SingleIntegrator { u_max_m_s } => {
                Robot::SingleIntegrator { u_max: u_max_m_s }
            }
            RobotWire::DubinsBoat {
                speed_m_s,
                omega_max_rad_s,
            } => Robot::DubinsBoat {
                speed: speed_m_s,
                omega_max: omega_max_rad_s,
            },
        }
    }
}

/// Solves a validated problem (blocking, seconds for large grids) and answers as the API does.
pub fn solve_perceivability(
    problem: &PerceivabilityProblem,
    start: Option<Start>,
) -> Result<PerceivabilityView, PerceivabilityError> {
    let t0 = Instant::now();
    let sol = problem.solve(start.as_ref())?;
    let solve_s = t0.elapsed().as_secs_f64();
    let (x_m, y_m, heading_rad, clarity) = sol.axes();
    let start = sol.trajectory().map(|tr| {
        let stride = tr.points.len().div_ceil(MAX_TRAJECTORY_POINTS - 1).max(1);
        let last = tr.points.len().saturating_sub(1);
        let trajectory = tr
            .points
            .iter()
            .enumerate()
            .filter(|(i, _)| i % stride == 0 || *i == last)
            .map(|(_, p)| TrajectoryPointView {
                t_s: p.t_s,
                position_m: p.position_m,
                heading_rad: p.heading_rad,
                clarity: p.clarity,
                control: match p.control {
                    Control::Velocity(u) => u.to_vec(),
                    Control::TurnRate(w) => vec![w],
                },
            })
            .collect();
        StartView {
            value: tr.value_at_start,
            perceivable: tr.value_at_start >= sol.target_clarity(),
            final_clarity: tr.final_clarity,
            reaches_target: tr.reaches_target,
            trajectory,
        }
    });
    Ok(PerceivabilityView {
        x_m,
        y_m,
        heading_rad,
        clarity,
        required_clarity: sol.required_clarity(),
        time_step_s: sol.time_step_s(),
        steps: sol.steps(),
        solve_s,
        start,
    })
}

impl DwellRequest {
    /// The thesis's Fig. 5.1 case (math.md §9, [`fig_5_1`]): C = 1, R = 20, Q = 0.001, p₀ = 36 kJ,
    /// p₁ = 0.2 kW, q₀ = 0.
    pub fn thesis() -> Self {
        DwellRequest {
            sensing_gain: fig_5_1::SENSING_GAIN,
            measurement_noise: fig_5_1::MEASUREMENT_NOISE,
            process_noise: fig_5_1::PROCESS_NOISE,
            fixed_energy_j: fig_5_1::FIXED_ENERGY_J,
            hover_power_w: fig_5_1::HOVER_POWER_W,
            start_clarity: fig_5_1::START_CLARITY,
            front_points: None,
            front_max_dwell_s: None,
        }
    }
}

/// The dwell answer (closed-form arithmetic), or the first invalid field.
pub fn dwell(req: &DwellRequest) -> Result<DwellView, ModelError> {
    let energy = EnergyModel::new(req.fixed_energy_j, req.hover_power_w)?;
    let d = Dwell::for_measurement(
        req.sensing_gain,
        req.measurement_noise,
        req.process_noise,
        energy,
        req.start_clarity,
    )?;
    // Anything above the limit is refused by the front, naming `front_points`.
    let points = req
        .front_points
        .unwrap_or(DEFAULT_FRONT_POINTS)
        .min(MAX_FRONT_POINTS + 1);
    let front = d.pareto_front(req.front_max_dwell_s, points)?;
    let opt = d.optimum();
    Ok(DwellView {
        optimal_dwell_s: opt.dwell_s,
        clarity_at_optimum: opt.clarity,
        energy_at_optimum_j: opt.energy_j,
        gain_per_joule: opt.gain_per_joule,
        hold_limit: d.hold_limit(),
        saturation_time_s: d.saturation_time_s(),
        front: front
            .into_iter()
            .map(|p| ParetoPointView {
                dwell_s: p.dwell_s,
                energy_j: p.energy_j,
                clarity: p.clarity,
            })
            .collect(),
    })
}
