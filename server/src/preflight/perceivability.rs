//! Perceivability (thesis 5.1.2, math.md §8): can a robot with given actuation and sensing raise
//! the clarity of a quantity to q* within a horizon T, from where, and how should it move?
//!
//! The robot state x (single integrator: position; Dubins boat: position and heading) and the
//! clarity q of one scalar quantity (math.md §1) form the augmented system of thesis (5.18):
//! ẋ = f(x, u), q̇ = g(x, q) = C(x)²(1 − q)²/R − Q q², with C(x) = 1 inside a measurable region and 0
//! outside. The value V(t, x, q) = max over controls of q(T) solves the HJB equation (5.20)
//!
//! ∂V/∂t + max_u ∂V/∂x · f(x, u) + ∂V/∂q · g(x, q) = 0,   V(T, x, q) = q,
//!
//! the (q*, T) perceivability domain is {V(0, x, q) ≥ q*} (5.21), and the optimal control is
//! argmax_u ∂V/∂x · f(x, u) (5.22).
//!
//! # The scheme
//! In backward time τ = T − t, V_τ = max_u ∇ₓV · f(x, u) + g(x, q) V_q. The clarity term does not
//! involve the control, so each step of length Δτ splits (Lie) into a robot-state step and a
//! clarity step:
//!
//! 1. *Robot state*, for every clarity node at once, by one of two monotone, consistent schemes
//!    ([`Scheme`]):
//!    - **semi-Lagrangian** (default): V(x) ← max over a finite control set U_d of V at the foot
//!      x + f(x, u) Δτ of the characteristic (midpoint rule), interpolated multilinearly in
//!      (x₁, x₂, θ). Interpolation weights are non-negative and sum to 1 and the maximum of
//!      monotone maps is monotone, so the step is monotone and keeps V in [0, 1]; it is
//!      consistent because U_d holds the extreme points of the admissible set (the box corners;
//!      ±ω_max) that maximise the Hamiltonian, which is linear in u. It is stable at any Courant
//!      number; Δτ is set by [`SolverOptions::cfl`] = Δτ max Σ_i |f_i|/Δ_i (default 2).
//!    - **upwind**: both robot models have a Hamiltonian that separates by axis: along axis i the
//!      velocity ranges over an interval [lo_i, hi_i] (single integrator: w_i ± u_max, the
//!      thesis's box |u_i| ≤ u_max; Dubins boat: v cos θ + w_x and v sin θ + w_y fixed by the
//!      heading, θ̇ ∈ [−ω_max, ω_max]). Each axis gets the "max of upwind schemes" (the
//!      Markov-chain approximation of Kushner and Dupuis)
//!      Ĥ_i(p⁻, p⁺) = max over s ∈ {lo_i, hi_i} (and 0 when lo_i < 0 < hi_i) of s⁺p⁺ + s⁻p⁻,
//!      with p± the one-sided differences, and forward Euler: V ← V + Δτ Σ_i Ĥ_i. Each candidate
//!      is non-decreasing in every neighbour and the node's own weight is 1 − Δτ Σ_i |s_i|/Δ_i ≥ 0
//!      under the CFL condition Δτ max Σ_i max(|lo_i|, |hi_i|)/Δ_i ≤ 1: monotone; Ĥ_i(p, p) =
//!      max over s of s p: consistent.
//! 2. *Clarity*: along q the characteristics are the clarity flow itself, solved exactly by the
//!    Riccati closed form of math.md §1 ([`PointClarity`]): V(x, q) ← V(x, Φ_Δτ(q)), interpolated
//!    between clarity nodes by the monotone cubic (Fritsch–Carlson PCHIP). V is smooth in q, so a
//!    few clarity nodes suffice (11 reproduce 21 to 1e-4), and the step keeps V monotone in q and
//!    in [0, 1]. It needs no boundary condition: the flow maps [0, 1] into itself.
//!
//! By Barles–Souganidis a monotone, stable, consistent scheme converges to the viscosity solution
//! as the grid is refined. Here the error is first order in Δx and is dominated by the region's
//! edges: the optimal paths ride the edge where the current is weakest.
//!
//! Sensing on the grid: C² at a node is the fraction of its cell inside the region ([`coverage`]).
//!
//! Boundaries: the heading is periodic; outside the spatial grid the robot is assumed never to
//! measure again, V = q/(1 + Q q τ) (the pure-decay solution of math.md §1 with C = 0). That is a
//! lower bound on the true value, so the computed domain errs on the side of "not perceivable".
//!
//! # Layout and cost
//! V is stored as f64 in the order (x, y, heading, clarity), clarity fastest. One step costs
//! O(nodes · |U_d|) (semi-Lagrangian) or O(nodes) (upwind); a solve takes T/Δτ steps and runs over
//! x-slabs on rayon when [`SolverOptions::parallel`] is set. The closed-loop trajectory needs V at
//! every time: the solver then keeps f32 snapshots of V every
//! [`SolverOptions::snapshot_interval_s`]; the memory all this takes is checked against
//! [`SolverOptions::memory_budget_bytes`] before anything is allocated.

use std::f64::consts::PI;

use rayon::prelude::*;

use crate::error::{ModelError, finite, positive};
use crate::model::clarity::PointClarity;

/// Default memory budget of one solve (1 GiB).
pub const DEFAULT_MEMORY_BUDGET_BYTES: u64 = 1 << 30;

/// What was wrong with a perceivability problem. Every variant names the field.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PerceivabilityError {
    /// A number that is not finite, not positive or out of its range.
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{field} is empty: {reason}")]
    EmptyRegion {
        field: &'static str,
        reason: &'static str,
    },
    #[error("region covers no part of the grid: make the grid finer or the region larger")]
    RegionMissesGrid,
    #[error("{field} must be at least {min}, got {got}")]
    TooFewNodes {
        field: &'static str,
        min: usize,
        got: usize,
    },
    #[error("{field}: {reason}")]
    NotForThisRobot {
        field: &'static str,
        reason: &'static str,
    },
    #[error(
        "the grid of {nodes} nodes needs {bytes_needed} bytes ({detail}), over the memory budget of \
         {budget} bytes"
    )]
    OverMemoryBudget {
        nodes: u64,
        bytes_needed: u64,
        budget: u64,
        detail: String,
    },
    #[error(
        "the solve needs {updates} node updates ({nodes} nodes x {steps} time steps), over the work \
         budget of {budget}"
    )]
    OverWorkBudget {
        nodes: u64,
        steps: u64,
        updates: u64,
        budget: u64,
    },
    #[error("{field} = ({x}, {y}) lies outside the grid [{x0}, {x1}] x [{y0}, {y1}]")]
    OutsideGrid {
        field: &'static str,
        x: f64,
        y: f64,
        x0: f64,
        x1: f64,
        y0: f64,
        y1: f64,
    },
}

impl PerceivabilityError {
    /// The field the error is about, as named in the problem (and in the HTTP request).
    pub fn field(&self) -> &'static str {
        match self {
            PerceivabilityError::Model(e) => e.field(),
            PerceivabilityError::EmptyRegion { field, .. }
            | PerceivabilityError::TooFewNodes { field, .. }
            | PerceivabilityError::NotForThisRobot { field, .. }
            | PerceivabilityError::OutsideGrid { field, .. } => field,
            PerceivabilityError::RegionMissesGrid => "region",
            PerceivabilityError::OverMemoryBudget { .. }
            | PerceivabilityError::OverWorkBudget { .. } => "grid",
        }
    }
}

pub type Result<T, E = PerceivabilityError> = std::result::Result<T, E>;

fn unit(field: &'static str, v: f64) -> crate::error::Result<f64> {
    crate::error::in_range(field, v, 0.0, 1.0, "[0, 1]")
}

/// The robot's kinematics (thesis 5.1.3.3), both in the drift field w(x).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Robot {
    /// ẋ₁ = u₁ + w_x(x), ẋ₂ = u₂ + w_y(x) with |u_i| ≤ `u_max` (m/s) on each axis, the thesis's box
    /// u₁, u₂ ∈ [−2, 2] m/s. State (x₁, x₂) in metres.
    SingleIntegrator { u_max: f64 },
    /// ẋ₁ = v cos θ + w_x(x), ẋ₂ = v sin θ + w_y(x), θ̇ = ω with constant water speed `speed` = v
    /// (m/s) and |ω| ≤ `omega_max` (rad/s). State (x₁, x₂, θ), θ in radians, periodic.
    DubinsBoat { speed: f64, omega_max: f64 },
}

impl Robot {
    /// Dimension of the robot state: 2 or 3.
    pub fn state_dim(&self) -> usize {
        match self {
            Robot::SingleIntegrator { .. } => 2,
            Robot::DubinsBoat { .. } => 3,
        }
    }

    fn validate(&self) -> Result<()> {
        match *self {
            Robot::SingleIntegrator { u_max } => {
                positive("robot.u_max_m_s", u_max)?;
            }
            Robot::DubinsBoat { speed, omega_max } => {
                positive("robot.speed_m_s", speed)?;
                positive("robot.omega_max_rad_s", omega_max)?;
            }
        }
        Ok(())
    }
}

/// The drift (current or wind) w(x) in m/s that carries the robot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Drift {
    /// No drift.
    Still,
    /// The same drift everywhere.
    Uniform { w: [f64; 2] },
    /// w(x) = (max(0, shear · x₂), cross): a current along x₁ growing with x₂ above x₂ = 0, plus a
    /// constant cross current. The thesis's current (5.1.3.3) is shear = 3 /s, cross = −0.5 m/s:
    /// [`Drift::THESIS`].
    Shear { shear_per_s: f64, cross_m_s: f64 },
}

impl Drift {
    /// The ocean current of thesis 5.1.3.3: w = (max(0, 3 x₂), −0.5) m/s.
    pub const THESIS: Drift = Drift::Shear {
        shear_per_s: 3.0,
        cross_m_s: -0.5,
    };

    /// w(p) in m/s.
    pub fn at(&self, p: [f64; 2]) -> [f64; 2] {
        match *self {
            Drift::Still => [0.0, 0.0],
            Drift::Uniform { w } => w,
            Drift::Shear {
                shear_per_s,
                cross_m_s,
            } => [(shear_per_s * p[1]).max(0.0), cross_m_s],
        }
    }

    fn validate(&self) -> Result<()> {
        match *self {
            Drift::Still => {}
            Drift::Uniform { w } => {
                finite("drift.w_m_s", w[0])?;
                finite("drift.w_m_s", w[1])?;
            }
            Drift::Shear {
                shear_per_s,
                cross_m_s,
            } => {
                finite("drift.shear_per_s", shear_per_s)?;
                finite("drift.cross_m_s", cross_m_s)?;
            }
        }
        Ok(())
    }
}

/// Where the quantity can be measured: C(x) = 1 inside (boundary included), 0 outside.
#[derive(Debug, Clone, PartialEq)]
pub enum Region {
    /// The rectangle [min₁, max₁] × [min₂, max₂] (m).
    Rectangle { min: [f64; 2], max: [f64; 2] },
    /// A simple polygon (m), vertices in order, not repeated at the end; inside by the even-odd
    /// rule.
    Polygon { vertices: Vec<[f64; 2]> },
}

impl Region {
    /// Whether p lies in the region.
    pub fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            Region::Rectangle { min, max } => {
                (min[0]..=max[0]).contains(&p[0]) && (min[1]..=max[1]).contains(&p[1])
            }
            Region::Polygon { vertices } => {
                // Even-odd rule: count crossings of the ray from p towards +x.
                let mut inside = false;
                let n = vertices.len();
                for i in 0..n {
                    let a = vertices[i];
                    let b = vertices[(i + 1) % n];
                    if (a[1] > p[1]) != (b[1] > p[1]) {
                        let x = a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0]);
                        if p[0] < x {
                            inside = !inside;
                        }
                    }
                }
                inside
            }
        }
    }

    fn validate(&self) -> Result<()> {
        match self {
            Region::Rectangle { min, max } => {
                for v in min.iter().chain(max) {
                    finite("region", *v)?;
                }
                if !(max[0] > min[0] && max[1] > min[1]) {
                    return Err(PerceivabilityError::EmptyRegion {
                        field: "region",
                        reason: "a rectangle needs max > min on both axes",
                    });
                }
            }
            Region::Polygon { vertices } => {
                for v in vertices.iter().flatten() {
                    finite("region.vertices_m", *v)?;
                }
                if vertices.len() < 3 {
                    return Err(PerceivabilityError::EmptyRegion {
                        field: "region.vertices_m",
                        reason: "a polygon needs at least 3 vertices",
                    });
                }
                let n = vertices.len();
                let twice_area: f64 = (0..n)
                    .map(|i| {
                        let (a, b) = (vertices[i], vertices[(i + 1) % n]);
                        a[0] * b[1] - b[0] * a[1]
                    })
                    .sum();
                if !(twice_area.abs() > 0.0 && twice_area.is_finite()) {
                    return Err(PerceivabilityError::EmptyRegion {
                        field: "region.vertices_m",
                        reason: "the polygon has zero area",
                    });
                }
            }
        }
        Ok(())
    }
}

/// The measurement (math.md §1, thesis 5.10-5.12): y = C(x) m + v with noise intensity R, the
/// quantity a random walk ṁ = w with intensity Q, C(x) = 1 in the region.
#[derive(Debug, Clone, PartialEq)]
pub struct Sensing {
    pub region: Region,
    /// R > 0: measurement noise intensity.
    pub measurement_noise: f64,
    /// Q > 0: process noise intensity of the quantity.
    pub process_noise: f64,
}

/// One grid axis: `n` nodes from `min` to `max` inclusive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Axis {
    pub min: f64,
    pub max: f64,
    pub n: usize,
}

impl Axis {
    pub fn new(min: f64, max: f64, n: usize) -> Axis {
        Axis { min, max, n }
    }

    fn step(&self) -> f64 {
        (self.max - self.min) / (self.n - 1) as f64
    }

    fn validate(&self, field: &'static str, n_field: &'static str) -> Result<()> {
        finite(field, self.min)?;
        finite(field, self.max)?;
        if self.n < 3 {
            return Err(PerceivabilityError::TooFewNodes {
                field: n_field,
                min: 3,
                got: self.n,
            });
        }
        if self.max <= self.min {
            return Err(PerceivabilityError::EmptyRegion {
                field,
                reason: "the axis needs max > min",
            });
        }
        Ok(())
    }
}

/// The grid over (robot state, clarity). Heading nodes (Dubins boat only) cover [0, 2π)
/// periodically, spacing 2π/n; clarity nodes cover [0, 1], spacing 1/(n − 1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GridSpec {
    pub x: Axis,
    pub y: Axis,
    /// Heading nodes: `Some(n)` for the Dubins boat, `None` for the single integrator.
    pub heading_n: Option<usize>,
    pub clarity_n: usize,
}

/// The discretisation of the robot-state part of the HJB (module doc). Both are monotone and
/// consistent; the clarity part is the same exact flow for both.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scheme {
    /// First-order upwind (max of upwind schemes) with forward Euler under the CFL condition
    /// Courant number ≤ 1. Diffusive: its error scales with |f| Δx.
    Upwind,
    /// Semi-Lagrangian: V(x) ← max over a finite control set of V at the foot of the
    /// characteristic, multilinearly interpolated. Stable at any Courant number; its diffusion
    /// scales with Δx²/Δτ, far less than upwind's at the Courant numbers used (default 2).
    #[default]
    SemiLagrangian,
}

impl Scheme {
    /// The default Courant number of the scheme.
    pub fn default_cfl(self) -> f64 {
        match self {
            Scheme::Upwind => 0.9,
            Scheme::SemiLagrangian => 2.0,
        }
    }

    /// The largest admissible Courant number.
    fn max_cfl(self) -> f64 {
        match self {
            Scheme::Upwind => 1.0,
            Scheme::SemiLagrangian => 8.0,
        }
    }
}

/// How the solver runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolverOptions {
    /// The scheme (default semi-Lagrangian).
    pub scheme: Scheme,
    /// Courant number: Δτ = cfl / max Σ_i |f_i|/Δ_i; at most 1 for the upwind scheme, 8 for the
    /// semi-Lagrangian one. Use [`Scheme::default_cfl`] when changing the scheme.
    pub cfl: f64,
    /// Refuse solves that would need more memory than this (bytes).
    pub memory_budget_bytes: u64,
    /// Refuse solves that would need more node updates (nodes × time steps) than this.
    pub max_node_updates: Option<u64>,
    /// Interval (s) of the V snapshots kept for the closed-loop trajectory.
    pub snapshot_interval_s: f64,
    /// Integration step (s) of the closed-loop trajectory (RK4, control held over the step).
    pub trajectory_step_s: f64,
    /// Run the time steps over x-slabs on the current rayon pool, or on the calling thread.
    pub parallel: bool,
}

impl Default for SolverOptions {
    fn default() -> Self {
        SolverOptions {
            scheme: Scheme::default(),
            cfl: Scheme::default().default_cfl(),
            memory_budget_bytes: DEFAULT_MEMORY_BUDGET_BYTES,
            max_node_updates: None,
            snapshot_interval_s: 0.1,
            trajectory_step_s: 0.005,
            parallel: true,
        }
    }
}

/// Everything that defines a perceivability question.
#[derive(Debug, Clone, PartialEq)]
pub struct ProblemSpec {
    pub robot: Robot,
    pub drift: Drift,
    pub sensing: Sensing,
    /// T > 0 (s).
    pub horizon_s: f64,
    /// q* in [0, 1].
    pub target_clarity: f64,
    pub grid: GridSpec,
    pub options: SolverOptions,
}

/// A start state for the closed-loop trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Start {
    /// Position (m).
    pub position: [f64; 2],
    /// Heading (rad): `Some` for the Dubins boat, `None` for the single integrator.
    pub heading: Option<f64>,
    /// Clarity q₀ in [0, 1].
    pub clarity: f64,
}

/// The node lattice: sizes, origins, spacings. Index ((ix·ny + iy)·nh + ih)·nq + iq.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Lattice {
    nx: usize,
    ny: usize,
    nh: usize,
    nq: usize,
    x0: f64,
    y0: f64,
    dx: f64,
    dy: f64,
    dh: f64,
    dq: f64,
}

impl Lattice {
    fn nodes(&self) -> usize {
        self.nx * self.ny * self.nh * self.nq
    }

    fn state_nodes(&self) -> usize {
        self.nx * self.ny * self.nh
    }

    fn x(&self, i: usize) -> f64 {
        self.x0 + i as f64 * self.dx
    }

    fn y(&self, i: usize) -> f64 {
        self.y0 + i as f64 * self.dy
    }

    fn q(&self, i: usize) -> f64 {
        i as f64 * self.dq
    }

    /// Multilinear interpolation of `v` (any float type) at (x, y, heading, q) and its gradient
    /// with respect to (x, y, heading): the interpolant's own derivative in the cell. Positions
    /// outside the grid are clamped to it; the heading wraps.
    fn interpolate<T: Copy + Into<f64>>(
        &self,
        v: &[T],
        x: f64,
        y: f64,
        h: f64,
        q: f64,
    ) -> (f64, [f64; 3]) {
        let locate = |u: f64, n: usize| -> (usize, f64) {
            let u = u.clamp(0.0, (n - 1) as f64);
            let i = (u.floor() as usize).min(n - 2);
            (i, u - i as f64)
        };
        let (ix, fx) = locate((x - self.x0) / self.dx, self.nx);
        let (iy, fy) = locate((y - self.y0) / self.dy, self.ny);
        let (iq, fq) = locate(q / self.dq, self.nq);
        let (ih0, ih1, fh) = if self.nh > 1 {
            let u = (h / self.dh).rem_euclid(self.nh as f64);
            let i = (u.floor() as usize).min(self.nh - 1);
            (i, (i + 1) % self.nh, u - i as f64)
        } else {
            (0, 0, 0.0)
        };
        let idx = |a: usize, b: usize, c: usize, d: usize| {
            ((a * self.ny + b) * self.nh + c) * self.nq + d
        };
        let mut value = 0.0;
        let mut grad = [0.0; 3];
        for corner in 0..16u32 {
            let bx = (corner & 1) as usize;
            let by = ((corner >> 1) & 1) as usize;
            let bh = ((corner >> 2) & 1) as usize;
            let bq = ((corner >> 3) & 1) as usize;
            if self.nh == 1 && bh == 1 {
                continue;
            }
            let wx = if bx == 1 { fx } else { 1.0 - fx };
            let wy = if by == 1 { fy } else { 1.0 - fy };
            let wh = if self.nh == 1 {
                1.0
            } else if bh == 1 {
                fh
            } else {
                1.0 - fh
            };
            let wq = if bq == 1 { fq } else { 1.0 - fq };
            let ih = if bh == 1 { ih1 } else { ih0 };
            let val: f64 = v[idx(ix + bx, iy + by, ih, iq + bq)].into();
            let sx = (if bx == 1 { 1.0 } else { -1.0 }) / self.dx;
            let sy = (if by == 1 { 1.0 } else { -1.0 }) / self.dy;
            let sh = (if bh == 1 { 1.0 } else { -1.0 }) / self.dh;
            value += wx * wy * wh * wq * val;
            grad[0] += sx * wy * wh * wq * val;
            grad[1] += wx * sy * wh * wq * val;
            if self.nh > 1 {
                grad[2] += wx * wy * sh * wq * val;
            }
        }
        (value, grad)
    }
}

/// Subsamples per cell side for [`coverage`]: C² takes the values k/64, k = 0..=64.
const COVERAGE_SAMPLES: usize = 8;
const COVERAGE_CLASSES: usize = COVERAGE_SAMPLES * COVERAGE_SAMPLES + 1;

/// C² on the grid, as the number k of 8 × 8 sample points of the node's cell
/// [x ± Δx/2] × [y ± Δy/2] that lie in the region: C² = k/64, the cell mean of C² (1 inside, 0
/// outside). A step in C would put the region's edge anywhere within a cell; the cell mean puts it
/// where it is, to first order. The optimal paths ride the region's edge (where the current is
/// weakest), and a robot chattering about an edge node really is inside about the fraction of the
/// time its cell is, so the closed loop under the true C(x) collects what V promises.
fn coverage(region: &Region, l: &Lattice, ix: usize, iy: usize) -> usize {
    let (x, y) = (l.x(ix), l.y(iy));
    let n = COVERAGE_SAMPLES;
    let mut inside = 0usize;
    for a in 0..n {
        for b in 0..n {
            let u = (a as f64 + 0.5) / n as f64 - 0.5;
            let v = (b as f64 + 0.5) / n as f64 - 0.5;
            if region.contains([x + u * l.dx, y + v * l.dy]) {
                inside += 1;
            }
        }
    }
    inside
}

/// Velocity interval [lo, hi] along one axis at one node line.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Span {
    lo: f64,
    hi: f64,
}

impl Span {
    fn fixed(s: f64) -> Span {
        Span { lo: s, hi: s }
    }

    fn speed(&self) -> f64 {
        self.lo.abs().max(self.hi.abs())
    }
}

/// Ĥ(p⁻, p⁺) = max over s ∈ {lo, hi} (and 0 if lo < 0 < hi) of s⁺p⁺ + s⁻p⁻: the upwind numerical
/// Hamiltonian of max over s ∈ [lo, hi] of s·p (module doc), with its coefficients precomputed so
/// that the inner loop has no branches.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Upwind {
    hi_plus: f64,
    hi_minus: f64,
    lo_plus: f64,
    lo_minus: f64,
    /// 0 when s = 0 is admissible, −∞ otherwise.
    zero: f64,
}

impl Upwind {
    fn of(s: Span) -> Upwind {
        Upwind {
            hi_plus: s.hi.max(0.0),
            hi_minus: s.hi.min(0.0),
            lo_plus: s.lo.max(0.0),
            lo_minus: s.lo.min(0.0),
            zero: if s.lo < 0.0 && s.hi > 0.0 {
                0.0
            } else {
                f64::NEG_INFINITY
            },
        }
    }

    #[inline(always)]
    fn eval(&self, pm: f64, pp: f64) -> f64 {
        let a = self.hi_plus * pp + self.hi_minus * pm;
        let b = self.lo_plus * pp + self.lo_minus * pm;
        a.max(b).max(self.zero)
    }
}

/// Per node line (x, y, heading): the velocity intervals and C² = class/64 (the cell's coverage).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Line {
    x: Span,
    y: Span,
    h: Span,
    class: usize,
}

/// A validated perceivability problem, ready to solve.
#[derive(Debug, Clone, PartialEq)]
pub struct PerceivabilityProblem {
    spec: ProblemSpec,
    lattice: Lattice,
    inside: PointClarity,
    outside: PointClarity,
}

/// What the solver needs in memory: (bytes, a description).
fn memory_needed(
    nodes: u64,
    state_nodes: u64,
    snapshots: u64,
    scheme: Scheme,
    controls: u64,
) -> (u64, String) {
    let work = nodes.saturating_mul(16);
    let per_line = std::mem::size_of::<Line>() as u64
        + match scheme {
            Scheme::Upwind => 0,
            Scheme::SemiLagrangian => controls * std::mem::size_of::<Foot>() as u64,
        };
    let lines = state_nodes.saturating_mul(per_line);
    let snaps = nodes.saturating_mul(4).saturating_mul(snapshots);
    let total = work.saturating_add(lines).saturating_add(snaps);
    let detail = if snapshots > 0 {
        format!("{work} for V, {lines} for the dynamics, {snaps} for {snapshots} f32 snapshots")
    } else {
        format!("{work} for V, {lines} for the dynamics")
    };
    (total, detail)
}

impl PerceivabilityProblem {
    /// Checks every field (finite, R, Q, T > 0, q* in [0, 1], a non-empty region that covers a grid
    /// node, grids of at least 3 nodes per axis and 8 headings, the heading axis exactly for the
    /// Dubins boat) and that the value function fits the memory budget.
    pub fn new(spec: ProblemSpec) -> Result<Self> {
        spec.robot.validate()?;
        spec.drift.validate()?;
        spec.sensing.region.validate()?;
        positive("measurement_noise", spec.sensing.measurement_noise)?;
        positive("process_noise", spec.sensing.process_noise)?;
        positive("horizon_s", spec.horizon_s)?;
        unit("target_clarity", spec.target_clarity)?;
        let o = &spec.options;
        if !(o.cfl > 0.0 && o.cfl <= o.scheme.max_cfl()) {
            return Err(ModelError::OutOfRange {
                field: "cfl",
                value: o.cfl,
                range: match o.scheme {
                    Scheme::Upwind => "(0, 1] for the upwind scheme",
                    Scheme::SemiLagrangian => "(0, 8] for the semi-Lagrangian scheme",
                },
            }
            .into());
        }
        positive("snapshot_interval_s", o.snapshot_interval_s)?;
        positive("trajectory_step_s", o.trajectory_step_s)?;
        let g = &spec.grid;
        g.x.validate("grid.x", "grid.x.n")?;
        g.y.validate("grid.y", "grid.y.n")?;
        if g.clarity_n < 3 {
            return Err(PerceivabilityError::TooFewNodes {
                field: "grid.clarity_n",
                min: 3,
                got: g.clarity_n,
            });
        }
        let nh = match (spec.robot, g.heading_n) {
            (Robot::SingleIntegrator { .. }, None) => 1,
            (Robot::SingleIntegrator { .. }, Some(_)) => {
                return Err(PerceivabilityError::NotForThisRobot {
                    field: "grid.heading_n",
                    reason: "the single integrator has no heading: leave it out",
                });
            }
            (Robot::DubinsBoat { .. }, None) => {
                return Err(PerceivabilityError::NotForThisRobot {
                    field: "grid.heading_n",
                    reason: "the Dubins boat needs heading nodes",
                });
            }
            (Robot::DubinsBoat { .. }, Some(n)) if n < 8 => {
                return Err(PerceivabilityError::TooFewNodes {
                    field: "grid.heading_n",
                    min: 8,
                    got: n,
                });
            }
            (Robot::DubinsBoat { .. }, Some(n)) => n,
        };
        let nodes = [g.x.n, g.y.n, nh, g.clarity_n]
            .iter()
            .try_fold(1u64, |acc, &n| acc.checked_mul(n as u64))
            .unwrap_or(u64::MAX);
        let state_nodes = (g.x.n as u64)
            .saturating_mul(g.y.n as u64)
            .saturating_mul(nh as u64);
        let (bytes, detail) = memory_needed(
            nodes,
            state_nodes,
            0,
            o.scheme,
            controls_of(spec.robot) as u64,
        );
        if bytes > o.memory_budget_bytes || nodes > usize::MAX as u64 / 16 {
            return Err(PerceivabilityError::OverMemoryBudget {
                nodes,
                bytes_needed: bytes,
                budget: o.memory_budget_bytes,
                detail,
            });
        }
        let lattice = Lattice {
            nx: g.x.n,
            ny: g.y.n,
            nh,
            nq: g.clarity_n,
            x0: g.x.min,
            y0: g.y.min,
            dx: g.x.step(),
            dy: g.y.step(),
            dh: 2.0 * PI / nh as f64,
            dq: 1.0 / (g.clarity_n - 1) as f64,
        };
        let covers = (0..lattice.nx)
            .any(|i| (0..lattice.ny).any(|j| coverage(&spec.sensing.region, &lattice, i, j) > 0));
        if !covers {
            return Err(PerceivabilityError::RegionMissesGrid);
        }
        let r = spec.sensing.measurement_noise;
        let q = spec.sensing.process_noise;
        Ok(PerceivabilityProblem {
            inside: PointClarity::new(1.0, r, q)?,
            outside: PointClarity::new(0.0, r, q)?,
            lattice,
            spec,
        })
    }

    pub fn spec(&self) -> &ProblemSpec {
        &self.spec
    }

    /// Number of grid nodes (state nodes × clarity nodes).
    pub fn nodes(&self) -> usize {
        self.lattice.nodes()
    }

    /// The velocity intervals of every node line and its sensing (C = 1 or 0).
    fn lines(&self) -> Vec<Line> {
        let l = &self.lattice;
        let mut out = Vec::with_capacity(l.state_nodes());
        for ix in 0..l.nx {
            for iy in 0..l.ny {
                let p = [l.x(ix), l.y(iy)];
                let w = self.spec.drift.at(p);
                let class = coverage(&self.spec.sensing.region, l, ix, iy);
                for ih in 0..l.nh {
                    let line = match self.spec.robot {
                        Robot::SingleIntegrator { u_max } => Line {
                            x: Span {
                                lo: w[0] - u_max,
                                hi: w[0] + u_max,
                            },
                            y: Span {
                                lo: w[1] - u_max,
                                hi: w[1] + u_max,
                            },
                            h: Span::fixed(0.0),
                            class,
                        },
                        Robot::DubinsBoat { speed, omega_max } => {
                            let th = ih as f64 * l.dh;
                            Line {
                                x: Span::fixed(speed * th.cos() + w[0]),
                                y: Span::fixed(speed * th.sin() + w[1]),
                                h: Span {
                                    lo: -omega_max,
                                    hi: omega_max,
                                },
                                class,
                            }
                        }
                    };
                    out.push(line);
                }
            }
        }
        out
    }

    /// The clarity half of the splitting (module doc): for each coverage class (C² = k/64) and
    /// clarity node q_j, where the exact flow of q̇ = C²(1 − q)²/R − Q q² (math.md §1, the Riccati
    /// closed form of [`PointClarity`]) carries q_j in Δτ, as (interval index, fraction).
    fn clarity_flows(&self, dt: f64) -> Result<Vec<Vec<(usize, f64)>>> {
        let l = &self.lattice;
        let (r, q) = (
            self.spec.sensing.measurement_noise,
            self.spec.sensing.process_noise,
        );
        (0..COVERAGE_CLASSES)
            .map(|k| {
                let c = (k as f64 / (COVERAGE_CLASSES - 1) as f64).sqrt();
                let flow = PointClarity::new(c, r, q)?.riccati();
                Ok((0..l.nq)
                    .map(|j| {
                        let to = flow.solve(l.q(j), dt).clamp(0.0, 1.0) / l.dq;
                        let i = (to.floor() as usize).min(l.nq - 2);
                        (i, (to - i as f64).clamp(0.0, 1.0))
                    })
                    .collect())
            })
            .collect()
    }

    /// (Δτ, steps, snapshot every k steps): the largest CFL-stable step that divides T into whole
    /// steps (and, with snapshots, whole snapshot intervals).
    fn time_steps(&self, lines: &[Line], snapshots: bool) -> (f64, u64, u64) {
        let l = &self.lattice;
        let rate = lines
            .iter()
            .map(|c| {
                let mut r = c.x.speed() / l.dx + c.y.speed() / l.dy;
                if l.nh > 1 {
                    r += c.h.speed() / l.dh;
                }
                r
            })
            .fold(0.0f64, f64::max)
            .max(f64::MIN_POSITIVE);
        let t = self.spec.horizon_s;
        let dt_max = self.spec.options.cfl / rate;
        let raw = (t / dt_max).ceil().max(1.0);
        if snapshots {
            let n_snap = (t / self.spec.options.snapshot_interval_s).ceil().max(1.0);
            let per = (raw / n_snap).ceil().max(1.0);
            let steps = n_snap * per;
            (t / steps, steps as u64, per as u64)
        } else {
            (t / raw, raw as u64, 0)
        }
    }

    /// Solves the HJB (5.20) backwards from V(T) = q to V(0); with `start`, also keeps the
    /// snapshots and integrates the closed loop (5.22) from it.
    pub fn solve(&self, start: Option<&Start>) -> Result<Solution> {
        if let Some(s) = start {
            self.check_start(s)?;
        }
        let l = self.lattice;
        let lines = self.lines();
        let (dt, steps, snap_every) = self.time_steps(&lines, start.is_some());
        let flows = self.clarity_flows(dt)?;
        let nodes = l.nodes() as u64;
        let n_snapshots = if start.is_some() {
            steps / snap_every + 1
        } else {
            0
        };
        let o = &self.spec.options;
        let (bytes, detail) = memory_needed(
            nodes,
            l.state_nodes() as u64,
            n_snapshots,
            o.scheme,
            controls_of(self.spec.robot) as u64,
        );
        if bytes > o.memory_budget_bytes {
            return Err(PerceivabilityError::OverMemoryBudget {
                nodes,
                bytes_needed: bytes,
                budget: o.memory_budget_bytes,
                detail,
            });
        }
        let updates = nodes.saturating_mul(steps);
        if let Some(budget) = o.max_node_updates
            && updates > budget
        {
            return Err(PerceivabilityError::OverWorkBudget {
                nodes,
                steps,
                updates,
                budget,
            });
        }

        // V(T, x, q) = q (5.20b).
        let n = l.nodes();
        let mut v: Vec<f64> = (0..n).map(|i| l.q(i % l.nq)).collect();
        let mut next = vec![0.0; n];
        let mut ghost = vec![0.0; l.nq];
        let mut snapshots: Vec<Vec<f32>> = Vec::new();
        let keep =
            |v: &[f64], out: &mut Vec<Vec<f32>>| out.push(v.iter().map(|x| *x as f32).collect());
        if start.is_some() {
            keep(&v, &mut snapshots);
        }
        let feet = match o.scheme {
            Scheme::Upwind => Vec::new(),
            Scheme::SemiLagrangian => self.feet(&lines, dt),
        };
        let scheme_step = SchemeStep {
            l,
            lines: &lines,
            flows: &flows,
            feet: &feet,
            controls: controls_of(self.spec.robot),
        };
        let q_noise = self.spec.sensing.process_noise;
        for k in 0..steps {
            // Outside the grid: no more measurements, V = q/(1 + Q q τ) (math.md §1 with C = 0).
            let tau = k as f64 * dt;
            for (j, g) in ghost.iter_mut().enumerate() {
                let q = l.q(j);
                *g = q / (1.0 + q_noise * q * tau);
            }
            scheme_step.step(&v, &mut next, &ghost, dt, o.scheme, o.parallel);
            std::mem::swap(&mut v, &mut next);
            if start.is_some() && (k + 1) % snap_every == 0 {
                keep(&v, &mut snapshots);
            }
        }

        let mut solution = Solution {
            lattice: l,
            robot: self.spec.robot,
            target_clarity: self.spec.target_clarity,
            horizon_s: self.spec.horizon_s,
            value: v,
            time_step_s: dt,
            steps,
            trajectory: None,
        };
        if let Some(s) = start {
            let tr = self.rollout(s, &snapshots, snap_every as f64 * dt, &solution);
            solution.trajectory = Some(tr);
        }
        Ok(solution)
    }

    fn check_start(&self, s: &Start) -> Result<()> {
        let g = &self.spec.grid;
        let [x, y] = s.position;
        finite("start.position_m", x)?;
        finite("start.position_m", y)?;
        if !((g.x.min..=g.x.max).contains(&x) && (g.y.min..=g.y.max).contains(&y)) {
            return Err(PerceivabilityError::OutsideGrid {
                field: "start.position_m",
                x,
                y,
                x0: g.x.min,
                x1: g.x.max,
                y0: g.y.min,
                y1: g.y.max,
            });
        }
        match (self.spec.robot, s.heading) {
            (Robot::SingleIntegrator { .. }, Some(_)) => {
                return Err(PerceivabilityError::NotForThisRobot {
                    field: "start.heading_rad",
                    reason: "the single integrator has no heading: leave it out",
                });
            }
            (Robot::DubinsBoat { .. }, None) => {
                return Err(PerceivabilityError::NotForThisRobot {
                    field: "start.heading_rad",
                    reason: "the Dubins boat needs a start heading",
                });
            }
            (_, Some(h)) => {
                finite("start.heading_rad", h)?;
            }
            _ => {}
        }
        unit("start.clarity", s.clarity)?;
        Ok(())
    }

    /// The robot's velocity ẋ (and θ̇) under control u, and q̇, at state (x, y, θ, q).
    fn dynamics(&self, s: [f64; 4], u: Control) -> [f64; 4] {
        let w = self.spec.drift.at([s[0], s[1]]);
        let c = if self.spec.sensing.region.contains([s[0], s[1]]) {
            &self.inside
        } else {
            &self.outside
        };
        let qdot = c.rate(s[3]);
        match (self.spec.robot, u) {
            (Robot::DubinsBoat { speed, .. }, Control::TurnRate(om)) => [
                speed * s[2].cos() + w[0],
                speed * s[2].sin() + w[1],
                om,
                qdot,
            ],
            (_, Control::Velocity(v)) => [v[0] + w[0], v[1] + w[1], 0.0, qdot],
            (_, Control::TurnRate(_)) => [w[0], w[1], 0.0, qdot],
        }
    }

    /// The optimal control (5.22) from the gradient p of V: bang-bang, u_i = u_max sgn(p_i) (single
    /// integrator), ω = ω_max sgn(p_θ) (Dubins), 0 where the gradient is flat to within f32 rounding.
    fn control(&self, grad: [f64; 3]) -> Control {
        let l = &self.lattice;
        let sgn = |p: f64, step: f64| {
            if (p * step).abs() <= 1e-6 {
                0.0
            } else {
                p.signum()
            }
        };
        match self.spec.robot {
            Robot::SingleIntegrator { u_max } => {
                Control::Velocity([u_max * sgn(grad[0], l.dx), u_max * sgn(grad[1], l.dy)])
            }
            Robot::DubinsBoat { omega_max, .. } => {
                Control::TurnRate(omega_max * sgn(grad[2], l.dh))
            }
        }
    }

    /// Integrates the closed loop (5.18) with the control (5.22) from the snapshots of V, linear in
    /// time between snapshots; RK4 with the control held over each step.
    fn rollout(
        &self,
        start: &Start,
        snaps: &[Vec<f32>],
        snap_dt: f64,
        sol: &Solution,
    ) -> Trajectory {
        let l = &self.lattice;
        let t_end = self.spec.horizon_s;
        let n = (t_end / self.spec.options.trajectory_step_s)
            .ceil()
            .max(1.0) as usize;
        let h = t_end / n as f64;
        let heading = start.heading.unwrap_or(0.0);
        let mut s = [start.position[0], start.position[1], heading, start.clarity];
        let gradient_at = |t: f64, s: &[f64; 4]| -> [f64; 3] {
            // Snapshot k holds V at τ = k·snap_dt, i.e. t = T − k·snap_dt.
            let tau = (t_end - t).clamp(0.0, t_end);
            let u = tau / snap_dt;
            let k = (u.floor() as usize).min(snaps.len().saturating_sub(2));
            let f = (u - k as f64).clamp(0.0, 1.0);
            let (_, g0) = l.interpolate(&snaps[k], s[0], s[1], s[2], s[3]);
            if snaps.len() < 2 {
                return g0;
            }
            let (_, g1) = l.interpolate(&snaps[k + 1], s[0], s[1], s[2], s[3]);
            [0, 1, 2].map(|i| (1.0 - f) * g0[i] + f * g1[i])
        };
        let point = |t: f64, s: &[f64; 4], u: Control| TrajectoryPoint {
            t_s: t,
            position_m: [s[0], s[1]],
            heading_rad: start.heading.map(|_| s[2]),
            clarity: s[3],
            control: u,
        };
        let mut points = Vec::with_capacity(n + 1);
        for i in 0..n {
            let t = i as f64 * h;
            let u = self.control(gradient_at(t, &s));
            points.push(point(t, &s, u));
            let add = |a: [f64; 4], b: [f64; 4], c: f64| [0, 1, 2, 3].map(|j| a[j] + c * b[j]);
            let k1 = self.dynamics(s, u);
            let k2 = self.dynamics(add(s, k1, h / 2.0), u);
            let k3 = self.dynamics(add(s, k2, h / 2.0), u);
            let k4 = self.dynamics(add(s, k3, h), u);
            s = [0, 1, 2, 3].map(|j| s[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]));
            s[3] = s[3].clamp(0.0, 1.0);
        }
        let last = self.control(gradient_at(t_end, &s));
        points.push(point(t_end, &s, last));
        let value_at_start = sol.value_at(start.position, start.heading, start.clarity);
        Trajectory {
            final_clarity: s[3],
            value_at_start,
            reaches_target: s[3] >= self.spec.target_clarity,
            points,
        }
    }
}

/// The finite control set of the semi-Lagrangian scheme: the single integrator's box corners, edge
/// midpoints and centre (3 × 3 values per axis) plus station keeping (−w, when the box holds it);
/// the Dubins boat's turn rates {−ω_max, 0, ω_max}. The Hamiltonian is linear in u, so in continuous
/// time the extreme points suffice; the others keep the discrete-time step from chattering.
fn controls_of(robot: Robot) -> usize {
    match robot {
        Robot::SingleIntegrator { .. } => 10,
        Robot::DubinsBoat { .. } => 3,
    }
}

/// The foot of one characteristic: the eight (x, y, heading) corner lines around it and their
/// multilinear weights, or the ghost when it lies outside the grid.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Foot {
    lines: [u32; 8],
    weights: [f64; 8],
    outside: bool,
}

impl PerceivabilityProblem {
    /// The feet x + f(x, u) Δτ of the characteristics of every node line and control (midpoint
    /// rule, second order along the characteristic).
    fn feet(&self, lines: &[Line], dt: f64) -> Vec<Foot> {
        let l = &self.lattice;
        let nc = controls_of(self.spec.robot);
        let mut out = Vec::with_capacity(lines.len() * nc);
        let drift = &self.spec.drift;
        for ix in 0..l.nx {
            for iy in 0..l.ny {
                for ih in 0..l.nh {
                    let (x, y, th) = (l.x(ix), l.y(iy), ih as f64 * l.dh);
                    for c in 0..nc {
                        // ẋ for control c at (x, y, θ), as (ẋ, ẏ, θ̇).
                        let f = |x: f64, y: f64, th: f64| -> [f64; 3] {
                            let w = drift.at([x, y]);
                            match self.spec.robot {
                                Robot::SingleIntegrator { u_max } => {
                                    let u = if c < 9 {
                                        let a = [-u_max, 0.0, u_max];
                                        [a[c % 3], a[c / 3]]
                                    } else {
                                        // Station keeping, clipped to the box.
                                        let w0 = drift.at([l.x(ix), l.y(iy)]);
                                        [
                                            (-w0[0]).clamp(-u_max, u_max),
                                            (-w0[1]).clamp(-u_max, u_max),
                                        ]
                                    };
                                    [u[0] + w[0], u[1] + w[1], 0.0]
                                }
                                Robot::DubinsBoat { speed, omega_max } => {
                                    let om = [-omega_max, 0.0, omega_max][c];
                                    [speed * th.cos() + w[0], speed * th.sin() + w[1], om]
                                }
                            }
                        };
                        let k1 = f(x, y, th);
                        let k2 = f(
                            x + 0.5 * dt * k1[0],
                            y + 0.5 * dt * k1[1],
                            th + 0.5 * dt * k1[2],
                        );
                        out.push(self.foot(x + dt * k2[0], y + dt * k2[1], th + dt * k2[2]));
                    }
                }
            }
        }
        out
    }

    fn foot(&self, x: f64, y: f64, th: f64) -> Foot {
        let l = &self.lattice;
        let u = (x - l.x0) / l.dx;
        let v = (y - l.y0) / l.dy;
        let eps = 1e-9;
        if !(u >= -eps && u <= (l.nx - 1) as f64 + eps && v >= -eps && v <= (l.ny - 1) as f64 + eps)
        {
            return Foot {
                lines: [0; 8],
                weights: [0.0; 8],
                outside: true,
            };
        }
        let locate = |u: f64, n: usize| {
            let u = u.clamp(0.0, (n - 1) as f64);
            let i = (u.floor() as usize).min(n - 2);
            (i, u - i as f64)
        };
        let (ix, fx) = locate(u, l.nx);
        let (iy, fy) = locate(v, l.ny);
        let (h0, h1, fh) = if l.nh > 1 {
            let w = (th / l.dh).rem_euclid(l.nh as f64);
            let i = (w.floor() as usize).min(l.nh - 1);
            (i, (i + 1) % l.nh, w - i as f64)
        } else {
            (0, 0, 0.0)
        };
        let mut lines = [0u32; 8];
        let mut weights = [0.0; 8];
        for k in 0..8 {
            let (bx, by, bh) = (k & 1, (k >> 1) & 1, (k >> 2) & 1);
            let wx = if bx == 1 { fx } else { 1.0 - fx };
            let wy = if by == 1 { fy } else { 1.0 - fy };
            let wh = match (l.nh > 1, bh) {
                (false, 0) => 1.0,
                (false, _) => 0.0,
                (true, 1) => fh,
                (true, _) => 1.0 - fh,
            };
            let ih = if bh == 1 { h1 } else { h0 };
            lines[k] = (((ix + bx) * l.ny + iy + by) * l.nh + ih) as u32;
            weights[k] = wx * wy * wh;
        }
        Foot {
            lines,
            weights,
            outside: false,
        }
    }
}

/// One time step of the scheme over the whole grid (module doc): the lattice, its node lines and
/// the precomputed flows and feet the step reads.
struct SchemeStep<'a> {
    l: Lattice,
    lines: &'a [Line],
    /// Per coverage class and clarity node: where the clarity flow carries it in Δτ.
    flows: &'a [Vec<(usize, f64)>],
    /// Semi-Lagrangian only: `controls` feet per node line.
    feet: &'a [Foot],
    controls: usize,
}

/// Fritsch–Carlson slopes (per node spacing) of the monotone cubic interpolant of equally spaced
/// values: zero at local extrema, the harmonic mean of the neighbouring differences elsewhere, the
/// shape-preserving three-point formula at the ends.
fn pchip_slopes(y: &[f64], d: &mut [f64]) {
    let n = y.len();
    for k in 1..n - 1 {
        let (a, b) = (y[k] - y[k - 1], y[k + 1] - y[k]);
        d[k] = if a * b > 0.0 {
            2.0 * a * b / (a + b)
        } else {
            0.0
        };
    }
    let end = |d0: f64, d1: f64| {
        let s = (3.0 * d0 - d1) / 2.0;
        if s * d0 <= 0.0 {
            0.0
        } else if d0 * d1 <= 0.0 && s.abs() > 3.0 * d0.abs() {
            3.0 * d0
        } else {
            s
        }
    };
    d[0] = end(y[1] - y[0], y[2] - y[1]);
    d[n - 1] = end(y[n - 1] - y[n - 2], y[n - 2] - y[n - 3]);
}

/// The cubic Hermite interpolant on [0, 1] with end values a, b and slopes da, db.
#[inline(always)]
fn hermite(a: f64, b: f64, da: f64, db: f64, t: f64) -> f64 {
    let (t2, t3) = (t * t, t * t * t);
    (2.0 * t3 - 3.0 * t2 + 1.0) * a
        + (t3 - 2.0 * t2 + t) * da
        + (3.0 * t2 - 2.0 * t3) * b
        + (t3 - t2) * db
}

/// Adds Ĥ along one axis to every node of a line, from the lines before and after it. Slices of
/// equal length and a plain loop: no bounds checks, vectorisable.
#[inline(always)]
fn accumulate(h: &mut [f64], m1: &[f64], c0: &[f64], p1: &[f64], u: Upwind, inv_h: f64) {
    let len = h.len();
    let (m1, c0, p1) = (&m1[..len], &c0[..len], &p1[..len]);
    for j in 0..len {
        h[j] += u.eval((c0[j] - m1[j]) * inv_h, (p1[j] - c0[j]) * inv_h);
    }
}

/// Scratch buffers of one x-slab.
struct Scratch {
    acc: Vec<f64>,
    best: Vec<f64>,
    slopes: Vec<f64>,
}

impl SchemeStep<'_> {
    fn step(
        &self,
        old: &[f64],
        out: &mut [f64],
        ghost: &[f64],
        dt: f64,
        scheme: Scheme,
        parallel: bool,
    ) {
        let slab = self.l.ny * self.l.nh * self.l.nq;
        let run = |(ix, o): (usize, &mut [f64])| self.slab(ix, old, ghost, dt, scheme, o);
        if parallel {
            out.par_chunks_mut(slab).enumerate().for_each(run);
        } else {
            out.chunks_mut(slab).enumerate().for_each(run);
        }
    }

    /// The nodes with x index `ix`: the robot-state step, then the clarity step.
    fn slab(
        &self,
        ix: usize,
        old: &[f64],
        ghost: &[f64],
        dt: f64,
        scheme: Scheme,
        out: &mut [f64],
    ) {
        let Lattice { ny, nh, nq, .. } = self.l;
        let mut s = Scratch {
            acc: vec![0.0; nq],
            best: vec![0.0; nq],
            slopes: vec![0.0; nq],
        };
        for iy in 0..ny {
            for ih in 0..nh {
                let li = (ix * ny + iy) * nh + ih;
                let o0 = (iy * nh + ih) * nq;
                let o = &mut out[o0..o0 + nq];
                match scheme {
                    Scheme::Upwind => self.upwind_line(ix, iy, ih, old, ghost, dt, o),
                    Scheme::SemiLagrangian => self.lagrangian_line(li, old, ghost, &mut s, o),
                }
                // V(τ + Δτ, x, q) = V(τ, x, Φ_Δτ(q)) along the clarity flow, by monotone cubic
                // interpolation (PCHIP) between clarity nodes: it keeps V monotone in q and in
                // [0, 1].
                s.best.copy_from_slice(o);
                pchip_slopes(&s.best, &mut s.slopes);
                let y = &s.best;
                for (o, &(i, t)) in o.iter_mut().zip(&self.flows[self.lines[li].class]) {
                    *o = hermite(y[i], y[i + 1], s.slopes[i], s.slopes[i + 1], t);
                }
            }
        }
    }

    /// First-order upwind: V + Δτ Σ_i Ĥ_i over x, y (and heading).
    #[allow(clippy::too_many_arguments)]
    fn upwind_line(
        &self,
        ix: usize,
        iy: usize,
        ih: usize,
        old: &[f64],
        ghost: &[f64],
        dt: f64,
        o: &mut [f64],
    ) {
        let Lattice { nx, ny, nh, nq, .. } = self.l;
        let (idx, idy, idh) = (1.0 / self.l.dx, 1.0 / self.l.dy, 1.0 / self.l.dh);
        let line = |ix: usize, iy: usize, ih: usize| {
            let b = ((ix * ny + iy) * nh + ih) * nq;
            &old[b..b + nq]
        };
        let c = self.lines[(ix * ny + iy) * nh + ih];
        let cur = line(ix, iy, ih);
        o.fill(0.0);
        let xm = if ix > 0 { line(ix - 1, iy, ih) } else { ghost };
        let xp = if ix + 1 < nx {
            line(ix + 1, iy, ih)
        } else {
            ghost
        };
        accumulate(o, xm, cur, xp, Upwind::of(c.x), idx);
        let ym = if iy > 0 { line(ix, iy - 1, ih) } else { ghost };
        let yp = if iy + 1 < ny {
            line(ix, iy + 1, ih)
        } else {
            ghost
        };
        accumulate(o, ym, cur, yp, Upwind::of(c.y), idy);
        if nh > 1 {
            let hm = line(ix, iy, (ih + nh - 1) % nh);
            let hp = line(ix, iy, (ih + 1) % nh);
            accumulate(o, hm, cur, hp, Upwind::of(c.h), idh);
        }
        for (o, &v) in o.iter_mut().zip(cur) {
            *o = v + dt * *o;
        }
    }

    /// Semi-Lagrangian: the largest over the controls of V interpolated at the feet.
    fn lagrangian_line(
        &self,
        li: usize,
        old: &[f64],
        ghost: &[f64],
        s: &mut Scratch,
        o: &mut [f64],
    ) {
        let nq = self.l.nq;
        let feet = &self.feet[li * self.controls..(li + 1) * self.controls];
        s.best.fill(f64::NEG_INFINITY);
        for foot in feet {
            if foot.outside {
                for (b, &g) in s.best.iter_mut().zip(ghost) {
                    *b = b.max(g);
                }
                continue;
            }
            s.acc.fill(0.0);
            for (&line, &w) in foot.lines.iter().zip(&foot.weights) {
                if w == 0.0 {
                    continue;
                }
                let b = line as usize * nq;
                for (a, &v) in s.acc.iter_mut().zip(&old[b..b + nq]) {
                    *a += w * v;
                }
            }
            for (b, &a) in s.best.iter_mut().zip(&s.acc) {
                *b = b.max(a);
            }
        }
        o.copy_from_slice(&s.best);
    }
}

/// A control input: the single integrator's velocity (m/s) or the Dubins boat's turn rate (rad/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Control {
    Velocity([f64; 2]),
    TurnRate(f64),
}

/// One sample of the closed-loop trajectory.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryPoint {
    pub t_s: f64,
    pub position_m: [f64; 2],
    /// Heading (rad) of the Dubins boat, unwrapped.
    pub heading_rad: Option<f64>,
    pub clarity: f64,
    /// The control applied from this sample to the next.
    pub control: Control,
}

/// The closed-loop trajectory under the optimal control (5.22) from a start state.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub points: Vec<TrajectoryPoint>,
    /// q(T) reached by the closed loop.
    pub final_clarity: f64,
    /// V(0, x₀, q₀): the best q(T) the value function promises from the start.
    pub value_at_start: f64,
    /// Whether the closed loop reached q(T) ≥ q*.
    pub reaches_target: bool,
}

/// V(0, ·) on the grid, and the trajectory if one was asked for.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    lattice: Lattice,
    robot: Robot,
    target_clarity: f64,
    horizon_s: f64,
    value: Vec<f64>,
    time_step_s: f64,
    steps: u64,
    trajectory: Option<Trajectory>,
}

impl Solution {
    /// V(0, x, q) at every node, index ((ix·ny + iy)·nh + ih)·nq + iq (nh = 1 for the single
    /// integrator).
    pub fn value(&self) -> &[f64] {
        &self.value
    }

    /// (nx, ny, nh, nq).
    pub fn shape(&self) -> [usize; 4] {
        let l = &self.lattice;
        [l.nx, l.ny, l.nh, l.nq]
    }

    /// Δτ of the scheme (s).
    pub fn time_step_s(&self) -> f64 {
        self.time_step_s
    }

    /// Number of time steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn horizon_s(&self) -> f64 {
        self.horizon_s
    }

    pub fn target_clarity(&self) -> f64 {
        self.target_clarity
    }

    pub fn robot(&self) -> Robot {
        self.robot
    }

    /// V(0, x, q) at a node.
    pub fn value_at_node(&self, ix: usize, iy: usize, ih: usize, iq: usize) -> f64 {
        let l = &self.lattice;
        self.value[((ix * l.ny + iy) * l.nh + ih) * l.nq + iq]
    }

    /// V(0, x, q) at any state by multilinear interpolation (clamped to the grid; the heading
    /// wraps, and is ignored for the single integrator).
    pub fn value_at(&self, position: [f64; 2], heading: Option<f64>, clarity: f64) -> f64 {
        self.lattice
            .interpolate(
                &self.value,
                position[0],
                position[1],
                heading.unwrap_or(0.0),
                clarity,
            )
            .0
    }

    /// Whether (x, q) lies in the (q*, T) perceivability domain (5.21): V(0, x, q) ≥ q*.
    pub fn is_perceivable(&self, position: [f64; 2], heading: Option<f64>, clarity: f64) -> bool {
        self.value_at(position, heading, clarity) >= self.target_clarity
    }

    /// The domain (5.21) as one number per state node: the least start clarity q₀ with
    /// V(0, x, q₀) ≥ q* (linear between clarity nodes), `None` where even q₀ = 1 does not reach q*.
    /// V is non-decreasing in q (the clarity flow preserves order), so the domain is exactly
    /// {(x, q) : q ≥ required(x)}: the surface of thesis Fig. 5.3a. Index (ix·ny + iy)·nh + ih.
    pub fn required_clarity(&self) -> Vec<Option<f64>> {
        let l = &self.lattice;
        let target = self.target_clarity;
        self.value
            .chunks(l.nq)
            .map(|v| {
                let j = v.iter().position(|x| *x >= target)?;
                if j == 0 {
                    return Some(0.0);
                }
                let (a, b) = (v[j - 1], v[j]);
                let f = if b > a { (target - a) / (b - a) } else { 1.0 };
                Some(l.q(j - 1) + f.clamp(0.0, 1.0) * l.dq)
            })
            .collect()
    }

    /// The node coordinates: (x nodes, y nodes, heading nodes, clarity nodes).
    pub fn axes(&self) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<f64>) {
        let l = &self.lattice;
        (
            (0..l.nx).map(|i| l.x(i)).collect(),
            (0..l.ny).map(|i| l.y(i)).collect(),
            (0..l.nh)
                .map(|i| i as f64 * l.dh)
                .filter(|_| l.nh > 1)
                .collect(),
            (0..l.nq).map(|i| l.q(i)).collect(),
        )
    }

    pub fn trajectory(&self) -> Option<&Trajectory> {
        self.trajectory.as_ref()
    }
}

/// The thesis case of Fig. 5.3 (5.1.3.3, math.md §9): R = 1, Q = 0.001, q* = 0.7, T = 10 s, the
/// current w = (max(0, 3 x₂), −0.5) m/s; single integrator |u_i| ≤ 2 m/s, Dubins boat v = 2 m/s,
/// |ω| ≤ 1 rad/s.
///
/// The thesis text gives neither the square's position nor the start state (only the figure
/// shows them). Chosen here, and documented in server/docs/perceivability.md: the unit square
/// [`fig_5_3::SQUARE_MIN`]–[`fig_5_3::SQUARE_MAX`] lies where the current (3 to 6 m/s) exceeds
/// what either vehicle can stem, so that, as the thesis says, neither can stay in it; the start
/// is [`fig_5_3::START`], below and to the left of it, the boat heading along x₁ (θ = 0), q₀ = 0.
pub mod fig_5_3 {
    use super::*;

    /// Lower-left corner of the measurable square (m).
    pub const SQUARE_MIN: [f64; 2] = [0.0, 1.0];
    /// Upper-right corner of the measurable square (m).
    pub const SQUARE_MAX: [f64; 2] = [1.0, 2.0];
    /// The computational domain (m): x₁ ∈ [X_MIN, X_MAX], x₂ ∈ [Y_MIN, Y_MAX].
    pub const X_MIN: f64 = -4.0;
    pub const X_MAX: f64 = 6.0;
    pub const Y_MIN: f64 = -3.0;
    pub const Y_MAX: f64 = 2.5;
    /// Start position (m), heading of the Dubins boat (rad) and clarity.
    pub const START: [f64; 2] = [-1.0, 0.0];
    pub const START_HEADING: f64 = 0.0;
    pub const START_CLARITY: f64 = 0.0;

    pub fn single_integrator() -> Robot {
        Robot::SingleIntegrator { u_max: 2.0 }
    }

    pub fn dubins_boat() -> Robot {
        Robot::DubinsBoat {
            speed: 2.0,
            omega_max: 1.0,
        }
    }

    /// The grid at `cells_per_m` nodes per metre in x₁ and x₂, `heading_n` headings (Dubins only)
    /// and `clarity_n` clarity nodes.
    pub fn grid(robot: Robot, cells_per_m: f64, heading_n: usize, clarity_n: usize) -> GridSpec {
        let n = |a: f64, b: f64| ((b - a) * cells_per_m).round() as usize + 1;
        GridSpec {
            x: Axis::new(X_MIN, X_MAX, n(X_MIN, X_MAX)),
            y: Axis::new(Y_MIN, Y_MAX, n(Y_MIN, Y_MAX)),
            heading_n: matches!(robot, Robot::DubinsBoat { .. }).then_some(heading_n),
            clarity_n,
        }
    }

    /// The problem for `robot` on `grid`.
    pub fn spec(robot: Robot, grid: GridSpec, options: SolverOptions) -> ProblemSpec {
        ProblemSpec {
            robot,
            drift: Drift::THESIS,
            sensing: Sensing {
                region: Region::Rectangle {
                    min: SQUARE_MIN,
                    max: SQUARE_MAX,
                },
                measurement_noise: 1.0,
                process_noise: 0.001,
            },
            horizon_s: 10.0,
            target_clarity: 0.7,
            grid,
            options,
        }
    }

    /// The common start, with the heading for the Dubins boat.
    pub fn start(robot: Robot) -> Start {
        Start {
            position: START,
            heading: matches!(robot, Robot::DubinsBoat { .. }).then_some(START_HEADING),
            clarity: START_CLARITY,
        }
    }
}
