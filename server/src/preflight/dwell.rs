//! How long it pays to look, and what a fleet can hold at all: the energy-aware dwell time of
//! thesis 5.1.3.1 (Fig. 5.1) and the feasibility bounds of math.md §4 that a mission's targets are
//! checked against.
//!
//! # Dwell time (thesis 5.1.3.1)
//! A drone flies to a target, measures it for T seconds and flies back, spending
//! E(T) = p₀ + p₁ T (p₀ the flight there and back, J; p₁ the hovering power, W). While it dwells, the
//! clarity follows a scalar Riccati equation — math.md §1 (thesis 5.12, 5.13) for y = C m + v with
//! intensities R, Q, or math.md §4 at a point of the field model — so q(T) has a closed form, and
//! [`Dwell`] reuses [`crate::model::clarity`]'s. The dwell time T* maximises the clarity gained per
//! energy, (q(T) − q₀)/E(T): with q₀ = 0 this is the thesis's clarity/energy ratio, the tangent from
//! the origin in Fig. 5.1. Because q is increasing and concave in T while q < q∞, the ratio is
//! quasi-concave and T* is the unique root of q̇(T) E(T) = p₁ (q(T) − q₀), found by bisection.
//! Every point (E(T), q(T)) is Pareto-optimal (more clarity always costs more energy), so the Pareto
//! front is the curve itself, sampled by [`Dwell::pareto_front`].
//!
//! # Feasibility (math.md §4)
//! For the field model with a Matérn-1/2 temporal kernel:
//! - [`hold_limit`]: the highest clarity one drone dwelling at a point can hold, q∞(S₀); a target at
//!   or above it is unreachable by one drone however long it stays (math.md §4: "the mission must
//!   say so").
//! - [`fleet_bound`]: an upper bound on the mean clarity over the grid that N drones can ever hold
//!   against the decay, q_ss(NΓ/M), with Γ the largest total sensing rate one drone can spread over
//!   the M grid points. The argument is in its documentation.

use rayon::prelude::*;

use crate::error::{ModelError, Result, finite, in_range, positive};
use crate::model::clarity::{PointClarity, Riccati, SensingModel};
use crate::model::grid::Grid;
use crate::thesis::fig_5_1;

/// E(T) = p₀ + p₁ T: the energy (J) of a sortie that dwells T seconds (thesis 5.1.3.1).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnergyModel {
    fixed_j: f64,
    power_w: f64,
}

impl EnergyModel {
    /// p₀ > 0 (J): flying to the target and back; p₁ > 0 (W): the power drawn while dwelling.
    pub fn new(fixed_j: f64, power_w: f64) -> Result<Self> {
        Ok(EnergyModel {
            fixed_j: positive("fixed_energy_j", fixed_j)?,
            power_w: positive("hover_power_w", power_w)?,
        })
    }

    /// The thesis's Fig. 5.1 model: p₀ = 36 kJ, p₁ = 0.2 kW ([`fig_5_1`]).
    pub fn thesis() -> Self {
        EnergyModel {
            fixed_j: fig_5_1::FIXED_ENERGY_J,
            power_w: fig_5_1::HOVER_POWER_W,
        }
    }

    pub fn fixed_j(&self) -> f64 {
        self.fixed_j
    }

    pub fn power_w(&self) -> f64 {
        self.power_w
    }

    /// E(T) in J.
    pub fn energy_j(&self, dwell_s: f64) -> f64 {
        self.fixed_j + self.power_w * dwell_s
    }
}

/// The best dwell time and what it buys.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DwellOptimum {
    /// T* (s).
    pub dwell_s: f64,
    /// q(T*).
    pub clarity: f64,
    /// E(T*) (J).
    pub energy_j: f64,
    /// (q(T*) − q₀)/E(T*), per J.
    pub gain_per_joule: f64,
}

/// One point of the clarity-energy Pareto front.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParetoPoint {
    pub dwell_s: f64,
    pub energy_j: f64,
    pub clarity: f64,
}

/// Most points a Pareto front may have.
pub const MAX_FRONT_POINTS: usize = 100_000;

/// A dwelling drone's clarity q(T) from q₀, and its energy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dwell {
    dynamics: Riccati,
    energy: EnergyModel,
    start: f64,
    limit: f64,
}

impl Dwell {
    /// Clarity dynamics q̇ = −αq² − βq − γ of the dwelling drone, the energy model and q₀ in [0, 1],
    /// which must lie below the clarity dwelling holds (else dwelling gains nothing).
    pub fn new(dynamics: Riccati, energy: EnergyModel, start_clarity: f64) -> Result<Self> {
        in_range("start_clarity", start_clarity, 0.0, 1.0, "[0, 1]")?;
        let limit = dynamics.limit();
        if !(dynamics.rate(start_clarity) > 0.0 && limit.is_finite() && limit > start_clarity) {
            return Err(ModelError::OutOfRange {
                field: "start_clarity",
                value: start_clarity,
                range: "[0, q∞): below the clarity dwelling holds",
            });
        }
        Ok(Dwell {
            dynamics,
            energy,
            start: start_clarity,
            limit,
        })
    }

    /// math.md §1 (thesis 5.12): measuring y = C m + v, noise intensity R > 0, the quantity a
    /// random walk of intensity Q > 0; C ≠ 0.
    pub fn for_measurement(
        sensing_gain: f64,
        measurement_noise: f64,
        process_noise: f64,
        energy: EnergyModel,
        start_clarity: f64,
    ) -> Result<Self> {
        positive("sensing_gain", finite("sensing_gain", sensing_gain)?.abs())?;
        positive("measurement_noise", measurement_noise)?;
        positive("process_noise", process_noise)?;
        let point = PointClarity::new(sensing_gain, measurement_noise, process_noise)?;
        Dwell::new(point.riccati(), energy, start_clarity)
    }

    /// math.md §4: a drone dwelling at a point of the field model (ρ = 1, S₀ = 1/(ΔT σ_m²)); needs
    /// a Matérn-1/2 temporal kernel (the closed form).
    pub fn for_field(
        model: &SensingModel,
        energy: EnergyModel,
        start_clarity: f64,
    ) -> Result<Self> {
        let dynamics = dwell_dynamics(model, model.dwell_sensing())?;
        Dwell::new(dynamics, energy, start_clarity)
    }

    /// The thesis's Fig. 5.1 case: C = 1, R = 20, Q = 0.001, p₀ = 36 kJ, p₁ = 0.2 kW, q₀ = 0
    /// ([`fig_5_1`]).
    pub fn thesis() -> Self {
        // Fixed valid constants: the constructor cannot fail on them.
        Dwell::for_measurement(
            fig_5_1::SENSING_GAIN,
            fig_5_1::MEASUREMENT_NOISE,
            fig_5_1::PROCESS_NOISE,
            EnergyModel::thesis(),
            fig_5_1::START_CLARITY,
        )
        .unwrap_or_else(|e| unreachable!("the thesis constants are valid: {e}"))
    }

    pub fn energy(&self) -> &EnergyModel {
        &self.energy
    }

    pub fn start_clarity(&self) -> f64 {
        self.start
    }

    /// q∞: the clarity dwelling forever holds.
    pub fn hold_limit(&self) -> f64 {
        self.limit
    }

    /// q(T) after dwelling T ≥ 0 s (closed form); exactly q₀ at T = 0, where the closed form
    /// rounds (the front's first point printed as −0.0000).
    pub fn clarity_at(&self, dwell_s: f64) -> f64 {
        if dwell_s > 0.0 {
            self.dynamics.solve(self.start, dwell_s)
        } else {
            self.start
        }
    }

    /// (q(T) − q₀)/E(T), per J.
    pub fn gain_per_joule(&self, dwell_s: f64) -> f64 {
        (self.clarity_at(dwell_s) - self.start) / self.energy.energy_j(dwell_s)
    }

    /// T* = argmax (q(T) − q₀)/E(T): the root of q̇(T) E(T) − p₁ (q(T) − q₀), which is positive at
    /// T = 0, decreasing (its derivative is q̈ E < 0) and negative for large T.
    pub fn optimum(&self) -> DwellOptimum {
        let h = |t: f64| {
            let q = self.clarity_at(t);
            self.dynamics.rate(q) * self.energy.energy_j(t) - self.energy.power_w * (q - self.start)
        };
        let mut hi = 1.0;
        while h(hi) > 0.0 && hi < 1e300 {
            hi *= 2.0;
        }
        let mut lo = 0.0;
        for _ in 0..2000 {
            let mid = 0.5 * (lo + hi);
            if h(mid) > 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi - lo <= 1e-13 * hi {
                break;
            }
        }
        let t = 0.5 * (lo + hi);
        DwellOptimum {
            dwell_s: t,
            clarity: self.clarity_at(t),
            energy_j: self.energy.energy_j(t),
            gain_per_joule: self.gain_per_joule(t),
        }
    }

    /// The time (s) dwelling takes to gain 99% of what it can, q₀ + 0.99 (q∞ − q₀).
    pub fn saturation_time_s(&self) -> f64 {
        let target = self.start + 0.99 * (self.limit - self.start);
        self.dynamics
            .time_to(self.start, target)
            .unwrap_or_else(|| 10.0 * self.optimum().dwell_s)
    }

    /// `points` ≥ 2 evenly spaced dwell times from 0 to `max_dwell_s` (default: the saturation
    /// time), as (T, E(T), q(T)).
    pub fn pareto_front(
        &self,
        max_dwell_s: Option<f64>,
        points: usize,
    ) -> Result<Vec<ParetoPoint>> {
        let t_max = match max_dwell_s {
            Some(t) => positive("front_max_dwell_s", t)?,
            None => self.saturation_time_s(),
        };
        if !(2..=MAX_FRONT_POINTS).contains(&points) {
            return Err(ModelError::OutOfRange {
                field: "front_points",
                value: points as f64,
                range: "[2, 100000]",
            });
        }
        Ok((0..points)
            .map(|k| {
                let t = t_max * k as f64 / (points - 1) as f64;
                ParetoPoint {
                    dwell_s: t,
                    energy_j: self.energy.energy_j(t),
                    clarity: self.clarity_at(t),
                }
            })
            .collect())
    }
}

// ---------------------------------------------------------------------------------------------
// Feasibility (math.md §4)
// ---------------------------------------------------------------------------------------------

/// The clarity equation at a point under a constant sensing rate S (math.md §4, ν = 1/2), or an
/// error naming the temporal kernel when it is smoother (no closed form).
fn dwell_dynamics(model: &SensingModel, sensing: f64) -> Result<Riccati> {
    model.riccati(sensing).ok_or_else(|| no_closed_form(model))
}

fn no_closed_form(model: &SensingModel) -> ModelError {
    ModelError::OutOfRange {
        field: "temporal_kernel.kind",
        value: model.temporal().smoothness().nu(),
        range: "{1/2}: the closed form needs a Matern-1/2 temporal kernel",
    }
}

/// q_ss(S): the clarity a point holds in the long run under a constant sensing rate S ≥ 0 (1/s),
/// the stable root of q̇ = S(1 − q)² − D(q) (math.md §4, ν = 1/2). Concave and increasing in S.
pub fn held_clarity(model: &SensingModel, sensing_rate: f64) -> Result<f64> {
    let s = in_range("sensing_rate", sensing_rate, 0.0, f64::MAX, "[0, inf)")?;
    Ok(dwell_dynamics(model, s)?.limit())
}

/// q∞(S₀): the highest clarity one drone dwelling at a point can hold (math.md §4),
/// S₀ = 1/(ΔT σ_m²). A target at or above it is unreachable by one drone: the time to reach it is
/// infinite.
pub fn hold_limit(model: &SensingModel) -> Result<f64> {
    held_clarity(model, model.dwell_sensing())
}

/// Γ = max over robot positions r of Σ_p S(r, p): the largest total sensing rate (1/s, summed over
/// the grid points) one drone can spread. The maximum is taken over r at the grid points: S peaks
/// sharply at ρ = 1, so that is the supremum to within the grid's resolution. O(M) on a regular
/// grid ([`lattice_sensing_rate`]), O(M²) over rayon otherwise.
pub fn total_sensing_rate(model: &SensingModel, grid: &Grid) -> f64 {
    if let Some(gamma) = lattice_sensing_rate(model, grid) {
        return gamma;
    }
    let points = grid.points();
    points
        .par_iter()
        .map(|r| points.iter().map(|p| model.sensing(*r, *p)).sum::<f64>())
        .reduce(|| 0.0, f64::max)
}

/// Γ on a regular grid, exactly, in O(M): S(r, p) depends only on the offset between two nodes,
/// T(|a|, |b|) for offsets of a columns and b rows, so node (i, j)'s sum runs over the offsets
/// a ∈ [−i, nx − 1 − i], b ∈ [−j, ny − 1 − j]. With Q(x, y) = Σ_{a ≤ x, b ≤ y} T(a, b) over the
/// quadrant (M evaluations of S) and c(y) = Q(i, y) + Q(u, y) − Q(0, y), u = nx − 1 − i, the
/// sum is c(j) + c(v) − c(0), v = ny − 1 − j: each half-range counted from offset 0, the offset-0
/// row and column once. None on an irregular grid.
fn lattice_sensing_rate(model: &SensingModel, grid: &Grid) -> Option<f64> {
    let shape = grid.regular_shape()?;
    let (nx, ny) = (shape.nx, shape.ny);
    let origin = *grid.points().first()?;
    let mut q = vec![0.0; nx * ny];
    for b in 0..ny {
        let mut row = 0.0;
        for a in 0..nx {
            let p = [
                origin[0] + a as f64 * shape.dx,
                origin[1] + b as f64 * shape.dy,
            ];
            row += model.sensing(origin, p);
            q[b * nx + a] = row + if b > 0 { q[(b - 1) * nx + a] } else { 0.0 };
        }
    }
    let at = |a: usize, b: usize| q[b * nx + a];
    let mut gamma = 0.0f64;
    for j in 0..ny {
        for i in 0..nx {
            let (u, v) = (nx - 1 - i, ny - 1 - j);
            let c = |y: usize| at(i, y) + at(u, y) - at(0, y);
            gamma = gamma.max(c(j) + c(v) - c(0));
        }
    }
    Some(gamma)
}

/// An upper bound on the mean clarity a fleet can hold (see [`fleet_bound`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FleetBound {
    pub agents: usize,
    /// M: grid points the mean is over.
    pub points: usize,
    /// Γ (1/s): the largest total sensing rate of one drone.
    pub per_agent_sensing_per_s: f64,
    /// NΓ/M (1/s): the fleet's sensing spread evenly.
    pub mean_sensing_per_s: f64,
    /// q_ss(NΓ/M): no fleet of N can hold a higher mean clarity over the grid.
    pub mean_clarity_bound: f64,
    /// The prior clarity 1/(1 + σ²) every point starts from and decays to.
    pub prior_clarity: f64,
}

/// Upper bound on the mean clarity over the grid that N drones can hold at any time, starting from
/// the prior, in the point model of math.md §4 (ν = 1/2): q̄(t) ≤ q_ss(NΓ/M).
///
/// Why: write each point's clarity through its precision I = 1/P = q/(1 − q). math.md §4 gives
/// İ_p = S_p(t) − φ(I_p) with φ(I) = 2λσ² I² − 2λ I convex, S_p the sum of the drones' sensing
/// rates at p, and Σ_p S_p(t) ≤ NΓ at every instant. Averaging over the M points and using Jensen,
/// the mean precision Ī obeys dĪ/dt ≤ NΓ/M − φ(Ī), so by comparison Ī(t) stays below the stable
/// equilibrium I_ss(NΓ/M) of J' = NΓ/M − φ(J) whenever it starts there (the prior 1/σ² does).
/// Clarity I/(1 + I) is concave in I, so the mean clarity is at most I_ss/(1 + I_ss) = q_ss(NΓ/M).
/// The bound is the model's, not the filter's: the filter couples points through the spatial
/// correlation, which the point model leaves out.
pub fn fleet_bound(model: &SensingModel, grid: &Grid, agents: usize) -> Result<FleetBound> {
    if agents == 0 {
        return Err(ModelError::NotPositive {
            field: "agents",
            value: 0.0,
        });
    }
    let gamma = total_sensing_rate(model, grid);
    fleet_bound_of_rate(model, gamma, grid.len(), agents)
}

/// [`fleet_bound`] from a known Γ = [`total_sensing_rate`] over `points` grid points: the O(M²)
/// part done once for many fleet sizes.
pub fn fleet_bound_of_rate(
    model: &SensingModel,
    per_agent_sensing_per_s: f64,
    points: usize,
    agents: usize,
) -> Result<FleetBound> {
    if agents == 0 {
        return Err(ModelError::NotPositive {
            field: "agents",
            value: 0.0,
        });
    }
    if points == 0 {
        return Err(ModelError::Empty { what: "grid" });
    }
    let gamma = in_range(
        "per_agent_sensing_per_s",
        per_agent_sensing_per_s,
        0.0,
        f64::MAX,
        "[0, inf)",
    )?;
    let mean = agents as f64 * gamma / points as f64;
    Ok(FleetBound {
        agents,
        points,
        per_agent_sensing_per_s: gamma,
        mean_sensing_per_s: mean,
        mean_clarity_bound: held_clarity(model, mean)?,
        prior_clarity: model.prior_clarity(),
    })
}

/// The constant sensing rate S (1/s) under which a point holds clarity q̄ in the long run, the
/// inverse of [`held_clarity`]: S(1 − q̄)² = D(q̄) (math.md §4, ν = 1/2), so S = D(q̄)/(1 − q̄)²;
/// 0 at or below the prior (no sensing needed), infinite at q̄ = 1.
pub fn sensing_to_hold(model: &SensingModel, target: f64) -> Result<f64> {
    in_range("target_clarity", target, 0.0, 1.0, "[0, 1]")?;
    let decay = model.decay(target).ok_or_else(|| no_closed_form(model))?;
    if target >= 1.0 {
        return Ok(f64::INFINITY);
    }
    Ok((decay / ((1.0 - target) * (1.0 - target))).max(0.0))
}

/// A target clarity checked against what the fleet can hold.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetFeasibility {
    pub target: f64,
    /// q∞(S₀) of one dwelling drone.
    pub hold_limit: f64,
    /// Time (s) one drone dwelling at a point takes from the prior to the target; `None` when the
    /// target is at or above the hold limit (unreachable by one drone, math.md §4).
    pub dwell_time_from_prior_s: Option<f64>,
    pub fleet: FleetBound,
    /// The target as a mean over the grid is above what the fleet can hold: warn.
    pub above_fleet_bound: bool,
}

impl TargetFeasibility {
    /// One drone can never reach the target at a point: a mission warns about it
    /// ([`crate::preflight::feasibility`]).
    pub fn unreachable(&self) -> bool {
        self.dwell_time_from_prior_s.is_none()
    }
}

/// Checks a target clarity q̄ in [0, 1] for a fleet of `agents` on `grid` (math.md §4).
pub fn check_target(
    model: &SensingModel,
    grid: &Grid,
    agents: usize,
    target: f64,
) -> Result<TargetFeasibility> {
    in_range("target_clarity", target, 0.0, 1.0, "[0, 1]")?;
    let limit = hold_limit(model)?;
    let prior = model.prior_clarity();
    let dwell = if target >= limit {
        None
    } else {
        model.time_to_target(prior, target)?
    };
    let fleet = fleet_bound(model, grid, agents)?;
    Ok(TargetFeasibility {
        target,
        hold_limit: limit,
        dwell_time_from_prior_s: dwell,
        above_fleet_bound: target > fleet.mean_clarity_bound,
        fleet,
    })
}
