//! A coverage controller as gatekeeper's [`NominalPolicy`]: the velocity command is the
//! single integrator's input, and the reference of a simple inner loop for the other models
//! (math.md §5: the controller's output is the velocity (or heading) reference of an inner loop).

use super::{CoverageController, CoverageError, CoverageMaps, FleetContext, positive};
use crate::gatekeeper::NominalPolicy;
use crate::model::{DoubleIntegrator, Drift, RobotModel, SingleIntegrator, Unicycle, di};
use nalgebra::{Vector2, Vector3, Vector4};

/// Models that can track a velocity reference with a proportional inner loop of gain k (1/s).
pub trait VelocityTracking: RobotModel {
    /// The input that steers state `x` towards the air velocity `v_ref`.
    fn track_velocity(&self, x: &Self::State, v_ref: Vector2<f64>, gain: f64) -> Self::Input;
}

impl<D: Drift> VelocityTracking for SingleIntegrator<D> {
    /// u = v_ref (the model saturates it to u_max).
    fn track_velocity(&self, _x: &Vector2<f64>, v_ref: Vector2<f64>, _gain: f64) -> Vector2<f64> {
        v_ref
    }
}

impl<D: Drift> VelocityTracking for DoubleIntegrator<D> {
    /// a = k (v_ref − v), saturated by the model.
    fn track_velocity(&self, x: &Vector4<f64>, v_ref: Vector2<f64>, gain: f64) -> Vector2<f64> {
        (v_ref - di::velocity(x)) * gain
    }
}

impl<D: Drift> VelocityTracking for Unicycle<D> {
    /// Heading error e = wrap(atan2(v_ref) − θ): ω = k e, v = ‖v_ref‖ max(cos e, 0) (slow down while
    /// turning), both saturated by the model; a zero reference keeps the heading at v_min.
    fn track_velocity(&self, x: &Vector3<f64>, v_ref: Vector2<f64>, gain: f64) -> Vector2<f64> {
        let speed = v_ref.norm();
        if !(speed.is_finite() && speed > 0.0) {
            return Vector2::new(self.v_min(), 0.0);
        }
        let want = v_ref.y.atan2(v_ref.x);
        let e = (want - x[2] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        Vector2::new(speed * e.cos().max(0.0), gain * e)
    }
}

/// A coverage controller bound to one map snapshot and fleet view, serving as a nominal policy.
pub struct CoveragePolicy<'a, M, C: ?Sized> {
    model: &'a M,
    controller: &'a mut C,
    maps: CoverageMaps<'a>,
    fleet: FleetContext<'a>,
    gain: f64,
}

impl<'a, M: VelocityTracking, C: CoverageController + ?Sized> CoveragePolicy<'a, M, C> {
    /// Checks the controller accepts the maps and fleet data; `gain` (1/s, > 0) is the inner loop's.
    pub fn new(
        model: &'a M,
        controller: &'a mut C,
        maps: CoverageMaps<'a>,
        fleet: FleetContext<'a>,
        gain: f64,
    ) -> Result<Self, CoverageError> {
        controller.check(&maps, &fleet)?;
        Ok(Self {
            model,
            controller,
            maps,
            fleet,
            gain: positive("inner_loop_gain", gain)?,
        })
    }
}

impl<M: VelocityTracking, C: CoverageController + ?Sized> NominalPolicy<M>
    for CoveragePolicy<'_, M, C>
{
    fn input(&mut self, t: f64, x: &M::State) -> M::Input {
        let p = self.model.position(x);
        let v_ref = self.controller.command(t, p, &self.maps, &self.fleet);
        self.model.track_velocity(x, v_ref, self.gain)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::rollout;

    /// Closing the inner loop on the planning model reaches the reference velocity (double
    /// integrator) or heading (unicycle): the higher-order models follow a coverage command.
    #[test]
    fn inner_loops_converge_to_the_velocity_reference() {
        let v_ref = Vector2::new(3.0, -4.0);
        let m = DoubleIntegrator::new(2.0, 10.0).unwrap();
        let mut xs = [Vector4::zeros(); 101];
        rollout(
            &m,
            |_, x| m.track_velocity(x, v_ref, 1.0),
            0.0,
            Vector4::zeros(),
            0.1,
            &mut xs,
        );
        let v = di::velocity(&xs[100]);
        assert!((v - v_ref).norm() < 1e-3 * v_ref.norm(), "{v}");

        let u = Unicycle::new(1.0, 8.0, 0.5).unwrap();
        let x0 = Vector3::new(0.0, 0.0, 2.5);
        let mut xs = [x0; 201];
        rollout(
            &u,
            |_, x| u.track_velocity(x, v_ref, 1.0),
            0.0,
            x0,
            0.1,
            &mut xs,
        );
        let last = xs[200];
        let want = v_ref.y.atan2(v_ref.x);
        let e = (want - last[2] + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
            - std::f64::consts::PI;
        assert!(e.abs() < 1e-3, "heading error {e}");
        // Speed commanded once aligned: ‖v_ref‖ = 5 within [v_min, v_max].
        assert!((u.track_velocity(&last, v_ref, 1.0).x - 5.0).abs() < 1e-3);
        // A zero reference keeps the unicycle at its minimum speed, straight.
        assert_eq!(
            u.track_velocity(&last, Vector2::zeros(), 1.0),
            Vector2::new(1.0, 0.0)
        );
    }
}
