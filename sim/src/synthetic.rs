//! A wind field drawn exactly from the separable GP of the information model (math.md §3), for
//! tests and scenarios where the model is exactly right. Each component is an independent draw of
//! k_T(t − t') ρ(p, p') on a regular grid finer than the mission grid, sampled in time by the exact
//! state-space recursion s ← Φ s + w, w ~ N(0, R ⊗ Qd), and interpolated linearly in between.

use clarity_server::model::estimator::FieldModel;
use clarity_server::model::grid::Domain;
use faer::{Mat, Side};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

use crate::wind::{WindDataset, WindError};

/// Draws a two-component field on the nodes of a lattice over `domain` (edges included, spacing at
/// most `spacing` m) at times 0, dt, 2 dt, …, ≥ `duration`, returned as a [`WindDataset`] in mission
/// coordinates: lay it on the mission with an identity [`crate::wind::Placement`].
pub fn sample_gp_wind(
    model: &FieldModel,
    domain: Domain,
    spacing: f64,
    dt: f64,
    duration: f64,
    seed: u64,
) -> Result<WindDataset, WindError> {
    for (field, v) in [("spacing", spacing), ("dt", dt), ("duration", duration)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(WindError::NotPositive { field, value: v });
        }
    }
    let [x0, y0] = domain.origin();
    let [w, h] = domain.size();
    let nodes = |o: f64, len: f64| -> Vec<f64> {
        let cells = (len / spacing).ceil().max(1.0) as usize;
        (0..=cells)
            .map(|i| o + len * i as f64 / cells as f64)
            .collect()
    };
    let (xs, ys) = (nodes(x0, w), nodes(y0, h));
    let pts: Vec<[f64; 2]> = ys
        .iter()
        .flat_map(|y| xs.iter().map(move |x| [*x, *y]))
        .collect();
    let n = pts.len();
    let spatial = model.spatial;
    let jitter = if spatial.shape().is_smooth() {
        1e-10 * n as f64
    } else {
        0.0
    };
    let r = Mat::from_fn(n, n, |i, j| {
        spatial.correlation(pts[i], pts[j]) + if i == j { jitter } else { 0.0 }
    });
    let ls = r.llt(Side::Lower).map_err(|_| WindError::Missing {
        what: "positive definite spatial correlation",
        looked_for: "a coarser grid or a rougher kernel",
    })?;
    let ls = ls.L().to_owned();
    let ss = model.temporal.state_space();
    let nk = ss.order();
    let phi = ss.transition(dt);
    let chol = |m: &nalgebra::DMatrix<f64>| {
        m.clone()
            .cholesky()
            .map(|c| c.l())
            .ok_or(WindError::Missing {
                what: "positive definite temporal covariance",
                looked_for: "dt > 0",
            })
    };
    let lp = chol(&ss.p_inf)?;
    let lq = chol(&ss.process_noise(dt))?;
    let steps = (duration / dt).ceil() as usize;
    let mut rng = StdRng::seed_from_u64(seed);
    // Correlated draw: L_s Z L_tᵀ, Z standard normal (N × n_k): Cov = R ⊗ L_t L_tᵀ. Every draw's
    // L_s Z is computed in one product: the N × N factor is read once for the whole mission
    // instead of once per component and step (those reads were seconds of a 2 h run).
    let small = |l: &nalgebra::DMatrix<f64>| Mat::from_fn(nk, nk, |a, b| l[(a, b)]);
    let (lp, lq) = (small(&lp), small(&lq));
    let phi_t = Mat::from_fn(nk, nk, |a, b| phi[(b, a)]);
    // Columns: component 0 then 1 at step 0, then at step 1, …; n_k columns each.
    let draws = 2 * (steps + 1);
    let z = Mat::<f64>::from_fn(n, draws * nk, |_, _| StandardNormal.sample(&mut rng));
    let lz = &ls * &z;
    let draw = |d: usize| lz.subcols(d * nk, nk);
    let mut states: Vec<Mat<f64>> = (0..2).map(|c| draw(c) * lp.transpose()).collect();
    let mut u = Vec::with_capacity((steps + 1) * n);
    let mut v = Vec::with_capacity((steps + 1) * n);
    for k in 0..=steps {
        if k > 0 {
            for (c, s) in states.iter_mut().enumerate() {
                *s = &*s * &phi_t + draw(2 * k + c) * lq.transpose();
            }
        }
        u.extend((0..n).map(|i| states[0][(i, 0)] as f32));
        v.extend((0..n).map(|i| states[1][(i, 0)] as f32));
    }
    Ok(WindDataset {
        times: (0..=steps).map(|k| k as f64 * dt).collect(),
        description: format!(
            "synthetic GP draw (seed {seed}): {:?} x {:?}, {} x {} nodes, dt {dt} s",
            model.temporal,
            model.spatial,
            xs.len(),
            ys.len()
        ),
        x: xs,
        y: ys,
        u,
        v,
    })
}
