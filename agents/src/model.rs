//! Robot models for planning: single integrator, double integrator and unicycle (Dubins), each with an
//! optional known drift field (the estimated wind), behind one [`RobotModel`] trait.
//!
//! Conventions shared by every model (and relied on by `gatekeeper`):
//! - positions are metres in the mission's planar frame, times seconds, velocities m/s;
//! - inputs are held constant over one integration step (zero-order hold, the way a discrete
//!   controller drives a vehicle) and saturated to the model's admissible set *before* the step, so a
//!   rollout never uses an input outside its bounds;
//! - one step is classical fixed-step RK4 of `ẋ = f(t, x, u)`; with zero or uniform drift every model
//!   here except the unicycle is linear in `x` with constant `u`, for which RK4 is exact up to rounding
//!   (the tests pin this against closed forms).

use nalgebra::{Vector2, Vector3, Vector4};
use std::fmt::Debug;
use std::ops::{Add, Mul};
use thiserror::Error;

/// A validation failure of a model parameter; names the field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RobotModelError {
    /// The named parameter must be finite and strictly positive.
    #[error("{field} must be finite and > 0, got {value}")]
    NotPositive {
        /// Parameter name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The named parameter must be finite and non-negative.
    #[error("{field} must be finite and >= 0, got {value}")]
    Negative {
        /// Parameter name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// Two parameters are inconsistent (e.g. a minimum above a maximum).
    #[error("{field}: {reason}")]
    Inconsistent {
        /// Parameter name.
        field: &'static str,
        /// What is wrong.
        reason: &'static str,
    },
}

/// [`clarity_server::error::positive`], its refusal (not finite or not > 0) as
/// [`RobotModelError::NotPositive`].
pub(crate) fn positive(field: &'static str, value: f64) -> Result<f64, RobotModelError> {
    clarity_server::error::positive(field, value)
        .map_err(|_| RobotModelError::NotPositive { field, value })
}

pub(crate) fn non_negative(field: &'static str, value: f64) -> Result<f64, RobotModelError> {
    if value.is_finite() && value >= 0.0 {
        Ok(value)
    } else {
        Err(RobotModelError::Negative { field, value })
    }
}

/// A known drift velocity field w(t, p) in m/s (e.g. the estimated wind) added to the kinematics.
pub trait Drift {
    /// Drift velocity at time `t` [s] and position `p` [m].
    fn velocity(&self, t: f64, p: &Vector2<f64>) -> Vector2<f64>;
    /// A declared bound w̄ ≥ sup ‖w(t, p)‖ over all t, p (m/s). Backup controllers use it to decide
    /// whether hovering is feasible; an implementation must not under-declare it.
    fn speed_bound(&self) -> f64;
    /// `Some(w)` when the field is the same vector at every time and place. Some backup sets are only
    /// exactly invariant under such a field (see `backup`).
    fn uniform(&self) -> Option<Vector2<f64>> {
        None
    }
}

/// No drift: w ≡ 0.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct NoDrift;

impl Drift for NoDrift {
    fn velocity(&self, _t: f64, _p: &Vector2<f64>) -> Vector2<f64> {
        Vector2::zeros()
    }
    fn speed_bound(&self) -> f64 {
        0.0
    }
    fn uniform(&self) -> Option<Vector2<f64>> {
        Some(Vector2::zeros())
    }
}

/// A steady, spatially uniform drift (m/s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UniformDrift {
    w: Vector2<f64>,
}

impl UniformDrift {
    /// Validates that both components are finite.
    pub fn new(w: Vector2<f64>) -> Result<Self, RobotModelError> {
        if w.iter().all(|c| c.is_finite()) {
            Ok(Self { w })
        } else {
            Err(RobotModelError::Inconsistent {
                field: "drift",
                reason: "components must be finite",
            })
        }
    }
}

impl Drift for UniformDrift {
    fn velocity(&self, _t: f64, _p: &Vector2<f64>) -> Vector2<f64> {
        self.w
    }
    fn speed_bound(&self) -> f64 {
        self.w.norm()
    }
    fn uniform(&self) -> Option<Vector2<f64>> {
        Some(self.w)
    }
}

/// A drift given by a closure, with a declared speed bound. The closure's output is clamped to the
/// declared bound so that the declaration is true by construction.
#[derive(Clone)]
pub struct FieldDrift<F> {
    field: F,
    bound: f64,
}

impl<F: Fn(f64, &Vector2<f64>) -> Vector2<f64>> FieldDrift<F> {
    /// `bound` is the declared w̄ (m/s, finite, ≥ 0).
    pub fn new(field: F, bound: f64) -> Result<Self, RobotModelError> {
        Ok(Self {
            field,
            bound: non_negative("drift.bound", bound)?,
        })
    }
}

impl<F: Fn(f64, &Vector2<f64>) -> Vector2<f64>> Drift for FieldDrift<F> {
    fn velocity(&self, t: f64, p: &Vector2<f64>) -> Vector2<f64> {
        let w = (self.field)(t, p);
        if !w.iter().all(|c| c.is_finite()) {
            return Vector2::zeros();
        }
        clamp_norm(w, self.bound)
    }
    fn speed_bound(&self) -> f64 {
        self.bound
    }
}

impl<F> Debug for FieldDrift<F> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FieldDrift")
            .field("bound", &self.bound)
            .finish()
    }
}

/// Scales `v` onto the ball of radius `max` if it lies outside (the Euclidean projection).
/// Non-finite input maps to zero so that no NaN can enter a rollout through an input.
pub fn clamp_norm(v: Vector2<f64>, max: f64) -> Vector2<f64> {
    if !v.iter().all(|c| c.is_finite()) {
        return Vector2::zeros();
    }
    let n = v.norm();
    if n > max { v * (max / n) } else { v }
}

/// A planning model ẋ = f(t, x, u) with input bounds, integrated by zero-order-hold RK4.
pub trait RobotModel {
    /// State vector (fixed size).
    type State: Copy
        + Debug
        + PartialEq
        + Add<Output = Self::State>
        + Mul<f64, Output = Self::State>;
    /// Input vector (fixed size).
    type Input: Copy + Debug + PartialEq;

    /// Position part of the state (m).
    fn position(&self, x: &Self::State) -> Vector2<f64>;
    /// Projection of `u` onto the admissible inputs at state `x` for a step of length `dt`
    /// (non-finite components become a safe value). Every rollout applies it before a step.
    fn saturate(&self, x: &Self::State, u: Self::Input, dt: f64) -> Self::Input;
    /// The vector field f(t, x, u) including the drift.
    fn derivative(&self, t: f64, x: &Self::State, u: &Self::Input) -> Self::State;
    /// An upper bound on the ground speed ‖ṗ‖ (m/s) under admissible inputs, drift included.
    fn max_ground_speed(&self) -> f64;
    /// True when every component is finite.
    fn is_finite(&self, x: &Self::State) -> bool;

    /// One RK4 step of length `dt` from (t, x) with `u` held constant (after saturation).
    fn step(&self, t: f64, x: &Self::State, u: Self::Input, dt: f64) -> Self::State {
        let u = self.saturate(x, u, dt);
        rk4(|tt, xx| self.derivative(tt, xx, &u), t, x, dt)
    }
}

/// Classical fourth-order Runge–Kutta step of ẋ = f(t, x).
#[inline]
pub fn rk4<S, F>(f: F, t: f64, x: &S, dt: f64) -> S
where
    S: Copy + Add<Output = S> + Mul<f64, Output = S>,
    F: Fn(f64, &S) -> S,
{
    let h2 = 0.5 * dt;
    let k1 = f(t, x);
    let k2 = f(t + h2, &(*x + k1 * h2));
    let k3 = f(t + h2, &(*x + k2 * h2));
    let k4 = f(t + dt, &(*x + k3 * dt));
    *x + (k1 + k2 * 2.0 + k3 * 2.0 + k4) * (dt / 6.0)
}

/// Rolls `policy` out on `model` from `(t0, x0)` with step `dt`, writing `out.len()` states:
/// `out[0] = x0`, `out[k+1] = step(t0 + k dt, out[k], policy(t0 + k dt, out[k]))`.
/// Allocates nothing; the caller owns the buffer.
pub fn rollout<M, F>(model: &M, mut policy: F, t0: f64, x0: M::State, dt: f64, out: &mut [M::State])
where
    M: RobotModel + ?Sized,
    F: FnMut(f64, &M::State) -> M::Input,
{
    let Some(first) = out.first_mut() else {
        return;
    };
    *first = x0;
    for k in 1..out.len() {
        let t = t0 + (k - 1) as f64 * dt;
        let x = out[k - 1];
        let u = policy(t, &x);
        out[k] = model.step(t, &x, u, dt);
    }
}

/// Single integrator ṗ = u + w(t, p), ‖u‖ ≤ u_max. State = position (m), input = air velocity (m/s).
#[derive(Debug, Clone)]
pub struct SingleIntegrator<D = NoDrift> {
    u_max: f64,
    drift: D,
}

impl SingleIntegrator<NoDrift> {
    /// Without drift; `u_max` in m/s.
    pub fn new(u_max: f64) -> Result<Self, RobotModelError> {
        Self::with_drift(u_max, NoDrift)
    }
}

impl<D: Drift> SingleIntegrator<D> {
    /// With a known drift field.
    pub fn with_drift(u_max: f64, drift: D) -> Result<Self, RobotModelError> {
        Ok(Self {
            u_max: positive("u_max", u_max)?,
            drift,
        })
    }
    /// Speed bound (m/s).
    pub fn u_max(&self) -> f64 {
        self.u_max
    }
    /// The drift field.
    pub fn drift(&self) -> &D {
        &self.drift
    }
}

impl<D: Drift> RobotModel for SingleIntegrator<D> {
    type State = Vector2<f64>;
    type Input = Vector2<f64>;

    fn position(&self, x: &Vector2<f64>) -> Vector2<f64> {
        *x
    }
    fn saturate(&self, _x: &Vector2<f64>, u: Vector2<f64>, _dt: f64) -> Vector2<f64> {
        clamp_norm(u, self.u_max)
    }
    fn derivative(&self, t: f64, x: &Vector2<f64>, u: &Vector2<f64>) -> Vector2<f64> {
        u + self.drift.velocity(t, x)
    }
    fn max_ground_speed(&self) -> f64 {
        self.u_max + self.drift.speed_bound()
    }
    fn is_finite(&self, x: &Vector2<f64>) -> bool {
        x.iter().all(|c| c.is_finite())
    }
}

/// Double integrator ṗ = v + w(t, p), v̇ = a, ‖a‖ ≤ a_max, ‖v‖ ≤ v_max.
/// State = (p_x, p_y, v_x, v_y) with v the air-relative velocity; input = acceleration (m/s²).
#[derive(Debug, Clone)]
pub struct DoubleIntegrator<D = NoDrift> {
    a_max: f64,
    v_max: f64,
    drift: D,
}

impl DoubleIntegrator<NoDrift> {
    /// Without drift; `a_max` in m/s², `v_max` in m/s.
    pub fn new(a_max: f64, v_max: f64) -> Result<Self, RobotModelError> {
        Self::with_drift(a_max, v_max, NoDrift)
    }
}

impl<D: Drift> DoubleIntegrator<D> {
    /// With a known drift field.
    pub fn with_drift(a_max: f64, v_max: f64, drift: D) -> Result<Self, RobotModelError> {
        Ok(Self {
            a_max: positive("a_max", a_max)?,
            v_max: positive("v_max", v_max)?,
            drift,
        })
    }
    /// Acceleration bound (m/s²).
    pub fn a_max(&self) -> f64 {
        self.a_max
    }
    /// Speed bound (m/s).
    pub fn v_max(&self) -> f64 {
        self.v_max
    }
    /// The drift field.
    pub fn drift(&self) -> &D {
        &self.drift
    }
}

/// Double-integrator state layout (p_x, p_y, v_x, v_y), independent of the drift type.
pub mod di {
    use nalgebra::{Vector2, Vector4};
    /// Builds a state from position (m) and air velocity (m/s).
    pub fn state(p: Vector2<f64>, v: Vector2<f64>) -> Vector4<f64> {
        Vector4::new(p.x, p.y, v.x, v.y)
    }
    /// Position part (m).
    pub fn position(x: &Vector4<f64>) -> Vector2<f64> {
        Vector2::new(x[0], x[1])
    }
    /// Velocity part (m/s).
    pub fn velocity(x: &Vector4<f64>) -> Vector2<f64> {
        Vector2::new(x[2], x[3])
    }
}

impl<D: Drift> RobotModel for DoubleIntegrator<D> {
    type State = Vector4<f64>;
    type Input = Vector2<f64>;

    fn position(&self, x: &Vector4<f64>) -> Vector2<f64> {
        Vector2::new(x[0], x[1])
    }
    /// ‖a‖ ≤ a_max, then the speed bound: since v̇ = a is constant over the step, v(t+dt) = v + a dt;
    /// if that leaves the ball ‖v‖ ≤ v_max, a is replaced by (Π(v + a dt) − v)/dt with Π the projection
    /// onto the ball. Projection onto a convex set is non-expansive and v is inside, so the new a is no
    /// longer than the old one, and ‖v‖ ≤ v_max holds along the whole step (the segment stays in the ball).
    fn saturate(&self, x: &Vector4<f64>, u: Vector2<f64>, dt: f64) -> Vector2<f64> {
        let a = clamp_norm(u, self.a_max);
        let v = di::velocity(x);
        if dt.is_nan() || dt <= 0.0 || !v.iter().all(|c| c.is_finite()) {
            return a;
        }
        let v_next = v + a * dt;
        if v_next.norm() > self.v_max {
            clamp_norm((clamp_norm(v_next, self.v_max) - v) / dt, self.a_max)
        } else {
            a
        }
    }
    fn derivative(&self, t: f64, x: &Vector4<f64>, u: &Vector2<f64>) -> Vector4<f64> {
        let p = Vector2::new(x[0], x[1]);
        let w = self.drift.velocity(t, &p);
        Vector4::new(x[2] + w.x, x[3] + w.y, u.x, u.y)
    }
    fn max_ground_speed(&self) -> f64 {
        self.v_max + self.drift.speed_bound()
    }
    fn is_finite(&self, x: &Vector4<f64>) -> bool {
        x.iter().all(|c| c.is_finite())
    }
}

/// Unicycle ṗ = v (cos θ, sin θ) + w(t, p), θ̇ = ω, with v ∈ [v_min, v_max], |ω| ≤ ω_max.
/// `v_min = v_max` is the Dubins vehicle (fixed-wing at constant airspeed).
/// State = (p_x, p_y, θ) (θ in rad, not wrapped, so interpolation stays continuous); input = (v, ω).
#[derive(Debug, Clone)]
pub struct Unicycle<D = NoDrift> {
    v_min: f64,
    v_max: f64,
    omega_max: f64,
    drift: D,
}

impl Unicycle<NoDrift> {
    /// Without drift.
    pub fn new(v_min: f64, v_max: f64, omega_max: f64) -> Result<Self, RobotModelError> {
        Self::with_drift(v_min, v_max, omega_max, NoDrift)
    }
}

impl<D: Drift> Unicycle<D> {
    /// With a known drift field. Requires 0 ≤ v_min ≤ v_max, v_max > 0, ω_max > 0.
    pub fn with_drift(
        v_min: f64,
        v_max: f64,
        omega_max: f64,
        drift: D,
    ) -> Result<Self, RobotModelError> {
        let v_min = non_negative("v_min", v_min)?;
        let v_max = positive("v_max", v_max)?;
        if v_min > v_max {
            return Err(RobotModelError::Inconsistent {
                field: "v_min",
                reason: "must not exceed v_max",
            });
        }
        Ok(Self {
            v_min,
            v_max,
            omega_max: positive("omega_max", omega_max)?,
            drift,
        })
    }
    /// Minimum airspeed (m/s).
    pub fn v_min(&self) -> f64 {
        self.v_min
    }
    /// Maximum airspeed (m/s).
    pub fn v_max(&self) -> f64 {
        self.v_max
    }
    /// Turn-rate bound (rad/s).
    pub fn omega_max(&self) -> f64 {
        self.omega_max
    }
    /// The drift field.
    pub fn drift(&self) -> &D {
        &self.drift
    }
}

impl<D: Drift> RobotModel for Unicycle<D> {
    type State = Vector3<f64>;
    type Input = Vector2<f64>;

    fn position(&self, x: &Vector3<f64>) -> Vector2<f64> {
        Vector2::new(x[0], x[1])
    }
    fn saturate(&self, _x: &Vector3<f64>, u: Vector2<f64>, _dt: f64) -> Vector2<f64> {
        let v = if u.x.is_finite() {
            u.x.clamp(self.v_min, self.v_max)
        } else {
            self.v_min
        };
        let w = if u.y.is_finite() {
            u.y.clamp(-self.omega_max, self.omega_max)
        } else {
            0.0
        };
        Vector2::new(v, w)
    }
    fn derivative(&self, t: f64, x: &Vector3<f64>, u: &Vector2<f64>) -> Vector3<f64> {
        let p = Vector2::new(x[0], x[1]);
        let w = self.drift.velocity(t, &p);
        let (s, c) = x[2].sin_cos();
        Vector3::new(u.x * c + w.x, u.x * s + w.y, u.y)
    }
    fn max_ground_speed(&self) -> f64 {
        self.v_max + self.drift.speed_bound()
    }
    fn is_finite(&self, x: &Vector3<f64>) -> bool {
        x.iter().all(|c| c.is_finite())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn single_integrator_rollout_matches_closed_form_with_uniform_drift() {
        let w = Vector2::new(0.3, -0.2);
        let m = SingleIntegrator::with_drift(2.0, UniformDrift::new(w).unwrap()).unwrap();
        let u = Vector2::new(1.0, 0.5);
        let mut out = [Vector2::zeros(); 11];
        rollout(&m, |_, _| u, 0.0, Vector2::new(1.0, 2.0), 0.1, &mut out);
        for (k, x) in out.iter().enumerate() {
            let t = k as f64 * 0.1;
            let exact = Vector2::new(1.0, 2.0) + (u + w) * t;
            assert!((x - exact).norm() < 1e-12, "k={k}: {x:?} vs {exact:?}");
        }
    }

    #[test]
    fn double_integrator_rollout_matches_closed_form() {
        let m = DoubleIntegrator::new(3.0, 100.0).unwrap();
        let a = Vector2::new(1.0, -2.0);
        let (p0, v0) = (Vector2::new(0.5, 0.0), Vector2::new(1.0, 1.0));
        let mut out = [Vector4::zeros(); 21];
        rollout(&m, |_, _| a, 0.0, di::state(p0, v0), 0.05, &mut out);
        for (k, x) in out.iter().enumerate() {
            let t = k as f64 * 0.05;
            let p = p0 + v0 * t + a * (0.5 * t * t);
            let v = v0 + a * t;
            assert!((m.position(x) - p).norm() < 1e-12);
            assert!((di::velocity(x) - v).norm() < 1e-12);
        }
    }

    #[test]
    fn unicycle_constant_turn_stays_on_the_analytic_circle() {
        let m = Unicycle::new(1.0, 2.0, 0.5).unwrap();
        let u = Vector2::new(2.0, 0.5); // radius 4, centre left of (0,0) heading +x: (0, 4)
        let mut out = [Vector3::zeros(); 200];
        rollout(&m, |_, _| u, 0.0, Vector3::zeros(), 0.05, &mut out);
        for (k, x) in out.iter().enumerate() {
            let r = (m.position(x) - Vector2::new(0.0, 4.0)).norm();
            assert!((r - 4.0).abs() < 1e-7, "k={k}: r={r}");
            assert!((x[2] - 0.5 * 0.05 * k as f64).abs() < 1e-12);
        }
    }

    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            -1e6..1e6f64,
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY)
        ]
    }

    proptest! {
        #[test]
        fn saturated_inputs_respect_every_bound_and_are_finite(
            ux in any_f64(), uy in any_f64(), vx in -5.0..5.0f64, vy in -5.0..5.0f64, dt in 0.001..1.0f64
        ) {
            let u = Vector2::new(ux, uy);
            let si = SingleIntegrator::new(2.0).unwrap();
            let s = si.saturate(&Vector2::zeros(), u, dt);
            prop_assert!(s.norm() <= 2.0 + 1e-12 && s.iter().all(|c| c.is_finite()));

            let di = DoubleIntegrator::new(1.5, 5.0).unwrap();
            let v = clamp_norm(Vector2::new(vx, vy), 5.0);
            let x = di::state(Vector2::zeros(), v);
            let a = di.saturate(&x, u, dt);
            prop_assert!(a.norm() <= 1.5 + 1e-12 && a.iter().all(|c| c.is_finite()));
            let next = di.step(0.0, &x, u, dt);
            prop_assert!(di::velocity(&next).norm() <= 5.0 + 1e-9);

            let uni = Unicycle::new(0.5, 2.0, 0.7).unwrap();
            let su = uni.saturate(&Vector3::zeros(), u, dt);
            prop_assert!((0.5..=2.0).contains(&su.x) && su.y.abs() <= 0.7);
        }

        #[test]
        fn double_integrator_speed_bound_holds_along_random_rollouts(
            seed in any::<u64>(), v0 in 0.0..4.0f64
        ) {
            let di = DoubleIntegrator::new(2.0, 4.0).unwrap();
            let mut out = [Vector4::zeros(); 100];
            let mut s = seed;
            let policy = |_t: f64, _x: &Vector4<f64>| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                let a = (s >> 11) as f64 / (1u64 << 53) as f64 * std::f64::consts::TAU;
                Vector2::new(a.cos(), a.sin()) * 10.0
            };
            rollout(&di, policy, 0.0, di::state(Vector2::zeros(), Vector2::new(v0, 0.0)), 0.1, &mut out);
            for x in &out {
                prop_assert!(di::velocity(x).norm() <= 4.0 + 1e-9);
            }
        }
    }

    #[test]
    fn constructors_name_the_bad_field() {
        assert_eq!(
            SingleIntegrator::new(-1.0).unwrap_err(),
            RobotModelError::NotPositive {
                field: "u_max",
                value: -1.0
            }
        );
        assert!(matches!(
            DoubleIntegrator::new(1.0, f64::NAN),
            Err(RobotModelError::NotPositive { field: "v_max", .. })
        ));
        assert!(matches!(
            Unicycle::new(3.0, 2.0, 1.0),
            Err(RobotModelError::Inconsistent { field: "v_min", .. })
        ));
        assert!(FieldDrift::new(|_, _: &Vector2<f64>| Vector2::zeros(), -0.1).is_err());
    }

    #[test]
    fn field_drift_is_clamped_to_its_declared_bound() {
        let d = FieldDrift::new(|_, p: &Vector2<f64>| p * 10.0, 1.0).unwrap();
        assert!((d.velocity(0.0, &Vector2::new(3.0, 4.0)).norm() - 1.0).abs() < 1e-12);
        let nan = FieldDrift::new(|_, _: &Vector2<f64>| Vector2::new(f64::NAN, 0.0), 1.0).unwrap();
        assert_eq!(nan.velocity(0.0, &Vector2::zeros()), Vector2::zeros());
    }
}
