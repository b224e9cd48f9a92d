//! An independent dense GP posterior, the oracle the filter is checked against. It shares no code
//! with the estimator: kernels are written out here from their textbook closed forms.
#![allow(dead_code)]

#[derive(Clone, Copy, Debug)]
pub enum Time {
    M12,
    M32,
    M52,
}

#[derive(Clone, Copy, Debug)]
pub enum Space {
    M12,
    M32,
    M52,
    Se,
}

#[derive(Clone, Copy, Debug)]
pub struct Kernel {
    pub time: Time,
    pub space: Space,
    pub sigma: f64,
    pub ell_t: f64,
    pub ell_s: f64,
}

impl Kernel {
    pub fn k(&self, t1: f64, p1: [f64; 2], t2: f64, p2: [f64; 2]) -> f64 {
        let tau = (t1 - t2).abs() / self.ell_t;
        let kt = match self.time {
            Time::M12 => (-tau).exp(),
            Time::M32 => (1.0 + 3f64.sqrt() * tau) * (-(3f64.sqrt()) * tau).exp(),
            Time::M52 => {
                let a = 5f64.sqrt() * tau;
                (1.0 + a + 5.0 * tau * tau / 3.0) * (-a).exp()
            }
        };
        let d = ((p1[0] - p2[0]).powi(2) + (p1[1] - p2[1]).powi(2)).sqrt() / self.ell_s;
        let ks = match self.space {
            Space::M12 => (-d).exp(),
            Space::M32 => (1.0 + 3f64.sqrt() * d) * (-(3f64.sqrt()) * d).exp(),
            Space::M52 => {
                let a = 5f64.sqrt() * d;
                (1.0 + a + 5.0 * d * d / 3.0) * (-a).exp()
            }
            Space::Se => (-0.5 * d * d).exp(),
        };
        self.sigma * self.sigma * kt * ks
    }
}

/// One scalar observation y = f(t, p) + ε of one component.
pub struct Obs {
    pub t: f64,
    pub p: [f64; 2],
    pub y: Vec<f64>,
}

/// Posterior mean (per component) and variance of f(t, q) for each query point q.
pub struct Posterior {
    pub mean: Vec<Vec<f64>>,
    pub variance: Vec<f64>,
}

impl Posterior {
    /// The largest |mean| of any component at any point: the scale mean differences are
    /// measured against (a pointwise relative difference is meaningless where the mean is ~0).
    pub fn mean_scale(&self) -> f64 {
        self.mean
            .iter()
            .flatten()
            .fold(0.0f64, |a, b| a.max(b.abs()))
    }
}

/// The Cholesky factor of K = k(X, X) + σ_m² I over the observations.
fn observation_factor(
    kernel: &Kernel,
    noise_std: f64,
    obs: &[Obs],
) -> faer::linalg::solvers::Llt<f64> {
    let n = obs.len();
    let k = faer::Mat::from_fn(n, n, |i, j| {
        kernel.k(obs[i].t, obs[i].p, obs[j].t, obs[j].p)
            + if i == j { noise_std * noise_std } else { 0.0 }
    });
    k.llt(faer::Side::Lower)
        .expect("K + σ²I is positive definite")
}

/// The dense GP posterior: K = k(X, X) + σ_m² I = L Lᵀ, mean = k_*ᵀ K⁻¹ y,
/// variance = k(q, q) − ‖L⁻¹ k_*‖². faer does the dense algebra so that thousands of observations
/// stay cheap; the kernel and the formulas are this file's own.
pub fn posterior(
    kernel: &Kernel,
    noise_std: f64,
    obs: &[Obs],
    t: f64,
    queries: &[[f64; 2]],
) -> Posterior {
    use faer::linalg::solvers::Solve;
    let n = obs.len();
    let nc = obs.first().map_or(1, |o| o.y.len());
    if n == 0 {
        return Posterior {
            mean: vec![vec![0.0; nc]; queries.len()],
            variance: vec![kernel.sigma * kernel.sigma; queries.len()],
        };
    }
    let chol = observation_factor(kernel, noise_std, obs);
    let mut alpha = faer::Mat::from_fn(n, nc, |i, c| obs[i].y[c]);
    chol.solve_in_place(alpha.as_mut());
    let mut ks = faer::Mat::from_fn(n, queries.len(), |i, q| {
        kernel.k(t, queries[q], obs[i].t, obs[i].p)
    });
    let mean = (0..queries.len())
        .map(|q| {
            (0..nc)
                .map(|c| (0..n).map(|i| ks[(i, q)] * alpha[(i, c)]).sum())
                .collect()
        })
        .collect();
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(
        chol.L(),
        ks.as_mut(),
        faer::Par::Seq,
    );
    let variance = (0..queries.len())
        .map(|q| {
            kernel.k(t, queries[q], t, queries[q]) - (0..n).map(|i| ks[(i, q)].powi(2)).sum::<f64>()
        })
        .collect();
    Posterior { mean, variance }
}

/// The dense GP posterior covariance between the `queries` at time `t`:
/// k(Q, Q) − k_*ᵀ K⁻¹ k_* (|Q| × |Q|), with K as in [`posterior`].
pub fn posterior_covariance(
    kernel: &Kernel,
    noise_std: f64,
    obs: &[Obs],
    t: f64,
    queries: &[[f64; 2]],
) -> faer::Mat<f64> {
    let n = obs.len();
    let prior = faer::Mat::from_fn(queries.len(), queries.len(), |a, b| {
        kernel.k(t, queries[a], t, queries[b])
    });
    if n == 0 {
        return prior;
    }
    let chol = observation_factor(kernel, noise_std, obs);
    let mut ks = faer::Mat::from_fn(n, queries.len(), |i, q| {
        kernel.k(t, queries[q], obs[i].t, obs[i].p)
    });
    faer::linalg::triangular_solve::solve_lower_triangular_in_place(
        chol.L(),
        ks.as_mut(),
        faer::Par::rayon(0),
    );
    &prior - ks.transpose() * &ks
}

/// A draw of the observations from the model itself: y = L z with L Lᵀ = k(X, X) + σ_m² I.
pub fn sample_observations(
    kernel: &Kernel,
    noise_std: f64,
    points: &[(f64, [f64; 2])],
    components: usize,
    normal: &mut impl FnMut() -> f64,
) -> Vec<Obs> {
    let n = points.len();
    let k = faer::Mat::from_fn(n, n, |i, j| {
        kernel.k(points[i].0, points[i].1, points[j].0, points[j].1)
            + if i == j { noise_std * noise_std } else { 0.0 }
    });
    let chol = k
        .llt(faer::Side::Lower)
        .expect("K + σ²I is positive definite");
    let z = faer::Mat::from_fn(n, components, |_, _| normal());
    let y = chol.L() * &z;
    (0..n)
        .map(|i| Obs {
            t: points[i].0,
            p: points[i].1,
            y: (0..components).map(|c| y[(i, c)]).collect(),
        })
        .collect()
}
