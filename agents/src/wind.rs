//! The wind a plan must be flyable in: from the fleet's estimate of the wind (the filter's mean and
//! variance at t_k), an upper bound W on the wind speed a drone can meet over its next planning
//! horizon, so that the ground speed it plans with leaves the airframe enough airspeed to fly it
//! (agents/docs/gatekeeper.md, "Wind in the plan").
//!
//! At node i the true wind is w = μ_i + δ_node + δ_space + δ_time: the filter's error at the node
//! (per-component variance P_i), the difference to any point of the node's cell (variance at most
//! 2σ²(1 − ρ(h)), h the largest distance from a point of the domain to its nearest node), and the
//! change over the horizon T (variance 2σ²(1 − k_t(T)) under the prior). The three are correlated,
//! so their standard deviations add (Minkowski in L²): s_i = √P_i + σ√(2(1 − ρ(h))) + σ√(2(1 − k_t(T))).
//! The two wind components are independent with the same kernel, so ‖δ‖ ≤ z s_i except with
//! probability at most exp(−z²/2) (a Rayleigh tail): z = 4 leaves 3.4e-4. The bound at node i is
//! b_i = ‖μ_i‖ + z s_i, and a drone takes the largest b_i over every node whose cell its reach
//! touches.

use clarity_server::model::estimator::FieldModel;
use clarity_server::model::grid::Grid;
use nalgebra::Vector2;
use thiserror::Error;

/// Standard deviations of the wind error a bound covers: exp(−z²/2) = 3.4e-4 per node and step.
pub const Z: f64 = 4.0;

/// Why a wind envelope cannot be built or evaluated.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum WindError {
    /// The field is not a horizontal wind (two components).
    #[error("a wind envelope needs a two-component field (u, v), this one has {0}")]
    NotWind(usize),
    /// A map does not match the grid.
    #[error("{what}: {got} values for a grid of {want}")]
    Length {
        what: &'static str,
        got: usize,
        want: usize,
    },
    /// The horizon is not finite and ≥ 0.
    #[error("horizon must be finite and >= 0, got {0}")]
    Horizon(f64),
}

/// The per-node wind-speed bounds of the module note for one mission (grid, model, horizon), as
/// of the last [`WindEnvelope::update`].
#[derive(Debug, Clone, PartialEq)]
pub struct WindEnvelope {
    /// σ√(2(1 − ρ(h))) + σ√(2(1 − k_t(T))) (m/s): the error terms that do not depend on the data.
    offset_std: f64,
    /// h (m): every point of the domain is within h of a node.
    cell_reach: f64,
    /// b_i (m/s), grid order; infinite before the first update.
    bounds: Vec<f64>,
}

impl WindEnvelope {
    /// The envelope of `model` on `grid` for plans of `horizon` s.
    pub fn new(model: &FieldModel, grid: &Grid, horizon: f64) -> Result<Self, WindError> {
        if model.components != 2 {
            return Err(WindError::NotWind(model.components));
        }
        if !(horizon.is_finite() && horizon >= 0.0) {
            return Err(WindError::Horizon(horizon));
        }
        let sigma = model.temporal.sigma();
        let h = cell_reach(grid);
        let spatial = (2.0 * (1.0 - model.spatial.correlation_at(h)))
            .max(0.0)
            .sqrt();
        let k = model.temporal.covariance(horizon) / model.temporal.variance();
        let temporal = (2.0 * (1.0 - k)).max(0.0).sqrt();
        Ok(Self {
            offset_std: sigma * (spatial + temporal),
            cell_reach: h,
            bounds: vec![f64::INFINITY; grid.len()],
        })
    }

    /// b_i = ‖μ_i‖ + z s_i at every node, from the filter's mean maps of u and v and its clarity
    /// map at t_k (P_i = 1/q_i − 1; a clarity of 0 gives an infinite bound). On an error nothing
    /// changes.
    pub fn update(
        &mut self,
        mean_u: &[f64],
        mean_v: &[f64],
        clarity: &[f64],
    ) -> Result<(), WindError> {
        let n = self.bounds.len();
        for (what, m) in [("mean u", mean_u), ("mean v", mean_v), ("clarity", clarity)] {
            if m.len() != n {
                return Err(WindError::Length {
                    what,
                    got: m.len(),
                    want: n,
                });
            }
        }
        for (i, b) in self.bounds.iter_mut().enumerate() {
            let p = (1.0 / clarity[i] - 1.0).max(0.0);
            let s = p.sqrt() + self.offset_std;
            // sqrt of the sum of squares, not libm's slower hypot: the means are a few m/s.
            let bound = (mean_u[i] * mean_u[i] + mean_v[i] * mean_v[i]).sqrt() + Z * s;
            // A NaN map entry must not hide as a small bound.
            *b = if bound.is_nan() { f64::INFINITY } else { bound };
        }
        Ok(())
    }

    /// The node bounds b_i (m/s), grid order.
    pub fn bounds(&self) -> &[f64] {
        &self.bounds
    }

    /// W: the largest node bound over every node within `reach` + h of `p` (the nodes nearest to
    /// some point within `reach` of p); `grid` is the one the envelope was made for.
    pub fn around(&self, grid: &Grid, p: Vector2<f64>, reach: f64) -> f64 {
        let r = reach.max(0.0) + self.cell_reach;
        let r2 = r * r;
        grid.points()
            .iter()
            .zip(&self.bounds)
            .filter(|(q, _)| (q[0] - p.x).powi(2) + (q[1] - p.y).powi(2) <= r2)
            .map(|(_, &b)| b)
            .reduce(f64::max)
            // A reach that touches no node (p far outside the grid) knows nothing.
            .unwrap_or(f64::INFINITY)
    }
}

/// h: the largest distance from a point of the domain to its nearest node. For a regular grid of
/// cell centres it is half the cell diagonal; for scattered nodes, the domain's diagonal (nothing
/// tighter is known without a Voronoi diagram, and the bound only grows with h).
fn cell_reach(grid: &Grid) -> f64 {
    match grid.regular_shape() {
        Some(g) => 0.5 * g.dx.hypot(g.dy),
        None => {
            let [w, h] = grid.domain().size();
            w.hypot(h)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clarity_server::thesis::{
        self, NOISE_STD_M_S, SIGMA_M_S, SPATIAL_LENGTHSCALE_M, TEMPORAL_LENGTHSCALE_S,
    };

    fn thesis() -> (FieldModel, Grid) {
        (thesis::field_model(), thesis::grid())
    }

    /// The bound is the mean speed plus z standard deviations of the three error terms, each term
    /// computed from its own formula.
    #[test]
    fn node_bound_is_mean_speed_plus_z_sigmas() {
        let (model, grid) = thesis();
        let mut env = WindEnvelope::new(&model, &grid, 30.0).unwrap();
        assert!(env.bounds().iter().all(|b| *b == f64::INFINITY));
        let n = grid.len();
        let (u, v) = (vec![3.0; n], vec![4.0; n]);
        let q = vec![0.8; n]; // P = 0.25
        env.update(&u, &v, &q).unwrap();
        let h = 0.5 * (317.5f64).hypot(157.5);
        let spatial = SIGMA_M_S * (2.0 * (1.0 - (-h / SPATIAL_LENGTHSCALE_M).exp())).sqrt();
        let temporal = SIGMA_M_S * (2.0 * (1.0 - (-30.0 / TEMPORAL_LENGTHSCALE_S).exp())).sqrt();
        let want = 5.0 + Z * (NOISE_STD_M_S + spatial + temporal);
        let b = env.bounds()[0];
        assert!((b - want).abs() < 1e-12, "{b} vs {want}");
        // Less known, a larger bound; a longer horizon, a larger bound.
        let mut less = env.clone();
        less.update(&u, &v, &vec![0.5; n]).unwrap();
        assert!(less.bounds()[0] > b);
        let mut long = WindEnvelope::new(&model, &grid, 600.0).unwrap();
        long.update(&u, &v, &q).unwrap();
        assert!(long.bounds()[0] > b);
    }

    /// `around` takes the largest bound over the nodes the reach (plus the cell reach) touches and
    /// no farther one.
    #[test]
    fn around_takes_the_largest_bound_in_reach() {
        let (model, grid) = thesis();
        let mut env = WindEnvelope::new(&model, &grid, 30.0).unwrap();
        let n = grid.len();
        let mut u = vec![0.0; n];
        let node = |p: [f64; 2]| {
            let mut v = Vec::new();
            grid.nearest(p, 1, &mut v);
            v[0]
        };
        let far = node([12_000.0, 6_000.0]);
        u[far] = 50.0;
        env.update(&u, &vec![0.0; n], &vec![1.0; n]).unwrap();
        let base = Z * env.offset_std;
        let p = Vector2::new(1_000.0, 1_000.0);
        assert_eq!(env.around(&grid, p, 450.0), base);
        let near = node([1_300.0, 1_000.0]);
        u[near] = 9.0;
        env.update(&u, &vec![0.0; n], &vec![1.0; n]).unwrap();
        assert_eq!(env.around(&grid, p, 450.0), 9.0 + base);
        assert_eq!(env.around(&grid, p, 20_000.0), 50.0 + base);
        // Nowhere near a node: nothing is known.
        assert_eq!(
            env.around(&grid, Vector2::new(1e7, 0.0), 10.0),
            f64::INFINITY
        );
    }

    /// Bad input is an error that changes nothing; a NaN in a map is an infinite bound, never a
    /// small one.
    #[test]
    fn bad_maps_are_errors_or_infinite_bounds() {
        let (model, grid) = thesis();
        let one = FieldModel::new(model.temporal, model.spatial, 0.5, 1).unwrap();
        assert_eq!(
            WindEnvelope::new(&one, &grid, 30.0),
            Err(WindError::NotWind(1))
        );
        assert!(WindEnvelope::new(&model, &grid, f64::NAN).is_err());
        let mut env = WindEnvelope::new(&model, &grid, 30.0).unwrap();
        let n = grid.len();
        assert!(env.update(&[0.0], &vec![0.0; n], &vec![1.0; n]).is_err());
        assert!(env.bounds().iter().all(|b| *b == f64::INFINITY));
        let mut u = vec![0.0; n];
        u[7] = f64::NAN;
        env.update(&u, &vec![0.0; n], &vec![1.0; n]).unwrap();
        assert_eq!(env.bounds()[7], f64::INFINITY);
        assert_eq!(env.bounds()[0], Z * env.offset_std);
    }
}
