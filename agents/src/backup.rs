//! Backup controllers π_B and their backup sets C_k (thesis Assumption 3.7, math.md §7).
//!
//! A backup controller drives the planning model into a state from which it can stay forever inside a
//! known *rest region* (a [`Disc`]): hovering at a point, or loitering on a circle. Its backup set is
//!
//!   C_k = { x : `is_settled(x)` and rest_region(x) ⊕ 𝔹(R + r) ⊂ S(t) for all t ≥ t_{k,B} },
//!
//! so that (3.61) "the candidate ends in C_k" and (3.62) "C_k is R + r inside S" are checked together by
//! [`BackupController::in_backup_set`] for the state the candidate actually reaches.
//!
//! Each controller states the drift fields under which its rest region is truly invariant and refuses
//! (at construction) models whose drift breaks that: e.g. a loiter circle drifts away in a uniform wind.

use crate::model::{
    DoubleIntegrator, Drift, RobotModel, RobotModelError, SingleIntegrator, Unicycle, clamp_norm,
};
use crate::safe_set::SafeSet;
use crate::trajectory::Disc;
use nalgebra::{Vector2, Vector3, Vector4};
use thiserror::Error;

/// A backup controller cannot be used with this model.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum BackupError {
    /// Hovering needs the air speed to beat the wind everywhere: w̄ < u_max (or v_max).
    #[error(
        "drift bound {drift} m/s is not below the speed bound {speed} m/s: cannot hold position"
    )]
    DriftTooStrong {
        /// Declared drift bound w̄.
        drift: f64,
        /// The model's speed bound.
        speed: f64,
    },
    /// The rest region is only invariant under a steady uniform (or zero) drift.
    #[error("{controller} needs a {needed} drift field")]
    DriftNotSupported {
        /// The backup controller.
        controller: &'static str,
        /// What drift it needs.
        needed: &'static str,
    },
    /// A parameter is invalid.
    #[error(transparent)]
    Parameter(#[from] RobotModelError),
}

/// A backup controller π_B for model `M` together with its backup set.
pub trait BackupController<M: RobotModel> {
    /// The input at (t, x), held over one step of length `dt` (zero-order hold).
    fn input(&self, model: &M, t: f64, x: &M::State, dt: f64) -> M::Input;
    /// Whether x is a state from which this controller keeps the agent in `rest_region(x)` forever.
    fn is_settled(&self, model: &M, x: &M::State) -> bool;
    /// Where the agent stays for all later time once settled at x.
    fn rest_region(&self, model: &M, x: &M::State) -> Disc;

    /// Membership of x in the backup set C_k at time `t` (the time the candidate ends), with robust
    /// margin `margin` = R + r (thesis 3.61-3.62).
    fn in_backup_set<S: SafeSet + ?Sized>(
        &self,
        model: &M,
        t: f64,
        x: &M::State,
        safe: &S,
        margin: f64,
    ) -> bool {
        self.backup_set_clearance(model, t, x, safe) >= margin && self.is_settled(model, x)
    }

    /// How far the rest region reached from x stays from the unsafe set for all t' ≥ t.
    fn backup_set_clearance<S: SafeSet + ?Sized>(
        &self,
        model: &M,
        t: f64,
        x: &M::State,
        safe: &S,
    ) -> f64 {
        let rest = self.rest_region(model, x);
        safe.clearance_over(t, f64::INFINITY, &rest.center) - rest.radius
    }
}

fn hover_feasible(drift: f64, speed: f64) -> Result<(), BackupError> {
    if drift < speed {
        Ok(())
    } else {
        Err(BackupError::DriftTooStrong { drift, speed })
    }
}

/// Stop and hover for the single integrator: u = −w(t, p), so ṗ = 0. Backup set: every position
/// (the model stops instantly); rest region: the point itself. Needs w̄ < u_max.
#[derive(Debug, Clone, Copy)]
pub struct HoverSingle;

impl HoverSingle {
    /// Checks that hovering is feasible under the model's drift bound.
    pub fn new<D: Drift>(model: &SingleIntegrator<D>) -> Result<Self, BackupError> {
        hover_feasible(model.drift().speed_bound(), model.u_max())?;
        Ok(Self)
    }
}

impl<D: Drift> BackupController<SingleIntegrator<D>> for HoverSingle {
    fn input(
        &self,
        model: &SingleIntegrator<D>,
        t: f64,
        x: &Vector2<f64>,
        _dt: f64,
    ) -> Vector2<f64> {
        -model.drift().velocity(t, x)
    }
    fn is_settled(&self, _model: &SingleIntegrator<D>, _x: &Vector2<f64>) -> bool {
        true
    }
    fn rest_region(&self, _model: &SingleIntegrator<D>, x: &Vector2<f64>) -> Disc {
        Disc::point(*x)
    }
}

/// Stop and hover for the double integrator: brake at up to a_max along a straight line in velocity
/// space towards the hover velocity v* = −w (ground speed zero), landing on it exactly in the final
/// step ((v* − v)/dt when that is within a_max; exact because v̇ = a is linear and RK4 is exact there).
/// Backup set: ‖v − v*‖ ≤ `tolerance`; rest region: the point reached. Needs a steady uniform drift
/// (incl. none) with ‖w‖ < v_max: under a varying drift the hover velocity changes and the agent
/// would have to keep moving.
#[derive(Debug, Clone, Copy)]
pub struct StopDouble {
    hover_velocity: Vector2<f64>,
    tolerance: f64,
}

impl StopDouble {
    /// Default settle tolerance on the velocity (m/s): rounding level, not a physical slack.
    pub const DEFAULT_TOLERANCE: f64 = 1e-9;

    /// Checks the drift and takes the settle tolerance (m/s, ≥ 0).
    pub fn new<D: Drift>(model: &DoubleIntegrator<D>, tolerance: f64) -> Result<Self, BackupError> {
        let w = model
            .drift()
            .uniform()
            .ok_or(BackupError::DriftNotSupported {
                controller: "StopDouble",
                needed: "steady uniform",
            })?;
        hover_feasible(w.norm(), model.v_max())?;
        Ok(Self {
            hover_velocity: -w,
            tolerance: crate::model::non_negative("tolerance", tolerance)?,
        })
    }
}

impl<D: Drift> BackupController<DoubleIntegrator<D>> for StopDouble {
    fn input(
        &self,
        model: &DoubleIntegrator<D>,
        _t: f64,
        x: &Vector4<f64>,
        dt: f64,
    ) -> Vector2<f64> {
        let dv = self.hover_velocity - crate::model::di::velocity(x);
        clamp_norm(dv / dt, model.a_max())
    }
    fn is_settled(&self, _model: &DoubleIntegrator<D>, x: &Vector4<f64>) -> bool {
        (crate::model::di::velocity(x) - self.hover_velocity).norm() <= self.tolerance
    }
    fn rest_region(&self, model: &DoubleIntegrator<D>, x: &Vector4<f64>) -> Disc {
        Disc::point(model.position(x))
    }
}

/// Turn direction of a loiter circle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turn {
    /// Counter-clockwise (ω > 0).
    Left,
    /// Clockwise (ω < 0).
    Right,
}

/// Loiter for the unicycle: fly at v_min with ω = ±ω_max, tracing the circle of radius ρ = v_min/ω_max
/// about c = p + ρ(∓sin θ, ±cos θ). Every state is settled (a constant (v, ω) puts any state on its
/// circle); the rest region is the disc of radius ρ about c. Needs zero drift: a wind carries the circle.
#[derive(Debug, Clone, Copy)]
pub struct LoiterCircle {
    turn: Turn,
    speed: f64,
    omega: f64,
}

impl LoiterCircle {
    /// Checks the drift is zero.
    pub fn new<D: Drift>(model: &Unicycle<D>, turn: Turn) -> Result<Self, BackupError> {
        if model.drift().speed_bound() != 0.0 {
            return Err(BackupError::DriftNotSupported {
                controller: "LoiterCircle",
                needed: "zero",
            });
        }
        let omega = match turn {
            Turn::Left => model.omega_max(),
            Turn::Right => -model.omega_max(),
        };
        Ok(Self {
            turn,
            speed: model.v_min(),
            omega,
        })
    }
    /// Loiter radius ρ (m).
    pub fn radius(&self) -> f64 {
        self.speed / self.omega.abs()
    }
    /// Centre of the loiter circle entered from x.
    pub fn center(&self, x: &Vector3<f64>) -> Vector2<f64> {
        let rho = self.radius();
        let (s, c) = x[2].sin_cos();
        match self.turn {
            Turn::Left => Vector2::new(x[0] - rho * s, x[1] + rho * c),
            Turn::Right => Vector2::new(x[0] + rho * s, x[1] - rho * c),
        }
    }
}

impl<D: Drift> BackupController<Unicycle<D>> for LoiterCircle {
    fn input(&self, _model: &Unicycle<D>, _t: f64, _x: &Vector3<f64>, _dt: f64) -> Vector2<f64> {
        Vector2::new(self.speed, self.omega)
    }
    fn is_settled(&self, _model: &Unicycle<D>, _x: &Vector3<f64>) -> bool {
        true
    }
    fn rest_region(&self, _model: &Unicycle<D>, x: &Vector3<f64>) -> Disc {
        Disc {
            center: self.center(x),
            // RK4 keeps the numerical circle to ~dt⁵ per step; a micrometre covers it for any sane dt.
            radius: self.radius() + 1e-6,
        }
    }
}

/// Return to base for the single integrator: fly straight to `base` at ground speed up to
/// u_max − w̄ (compensating the drift), then hover there. Backup set: within `tolerance` of the base;
/// rest region: the point reached. Needs w̄ < u_max.
#[derive(Debug, Clone, Copy)]
pub struct ReturnToBase {
    base: Vector2<f64>,
    tolerance: f64,
    ground_speed: f64,
}

impl ReturnToBase {
    /// `base` (m), arrival `tolerance` (m, ≥ 0).
    pub fn new<D: Drift>(
        model: &SingleIntegrator<D>,
        base: Vector2<f64>,
        tolerance: f64,
    ) -> Result<Self, BackupError> {
        let w = model.drift().speed_bound();
        hover_feasible(w, model.u_max())?;
        if !(base.x.is_finite() && base.y.is_finite()) {
            return Err(BackupError::Parameter(RobotModelError::Inconsistent {
                field: "base",
                reason: "must be finite",
            }));
        }
        Ok(Self {
            base,
            tolerance: crate::model::non_negative("tolerance", tolerance)?,
            ground_speed: model.u_max() - w,
        })
    }
    /// The base (m).
    pub fn base(&self) -> Vector2<f64> {
        self.base
    }
}

impl<D: Drift> BackupController<SingleIntegrator<D>> for ReturnToBase {
    fn input(
        &self,
        model: &SingleIntegrator<D>,
        t: f64,
        x: &Vector2<f64>,
        dt: f64,
    ) -> Vector2<f64> {
        // Dead-beat on the last step: (base − p)/dt lands on the base when within reach.
        let g = clamp_norm((self.base - x) / dt, self.ground_speed);
        g - model.drift().velocity(t, x)
    }
    fn is_settled(&self, _model: &SingleIntegrator<D>, x: &Vector2<f64>) -> bool {
        (x - self.base).norm() <= self.tolerance
    }
    fn rest_region(&self, _model: &SingleIntegrator<D>, x: &Vector2<f64>) -> Disc {
        Disc::point(*x)
    }
}
