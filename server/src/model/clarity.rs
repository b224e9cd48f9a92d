//! Clarity (math.md §1, §4; thesis 5.1.1, 5.2.3.2): the measure of how well a quantity is known,
//! q = 1/(1 + det Π) in [0, 1], its closed-form dynamics under Kalman filtering, and the clarity
//! dynamics at a point that the coverage controllers plan with.

use nalgebra::DMatrix;

use crate::error::{ModelError, Result, finite, in_range, positive};
use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

/// Clarity of a scalar Gaussian with variance σ²: 1/(1 + σ²).
pub fn clarity(variance: f64) -> f64 {
    1.0 / (1.0 + variance.max(0.0))
}

/// Clarity of an n-dimensional Gaussian with covariance Π: 1/(1 + det Π) (math.md §1).
pub fn clarity_of_covariance(cov: &DMatrix<f64>) -> Result<f64> {
    if !cov.is_square() {
        return Err(ModelError::WrongLength {
            field: "covariance",
            expected: cov.nrows() * cov.nrows(),
            got: cov.len(),
        });
    }
    if let Some(v) = cov.iter().find(|v| !v.is_finite()) {
        return Err(ModelError::NotFinite {
            field: "covariance",
            value: *v,
        });
    }
    let chol = cov
        .clone()
        .cholesky()
        .ok_or(ModelError::NotPositiveDefinite { what: "covariance" })?;
    let det: f64 = chol.l().diagonal().iter().map(|d| d * d).product();
    Ok(1.0 / (1.0 + det))
}

/// Variance of a scalar Gaussian of clarity q: 1/q − 1 (infinite at q = 0).
pub fn variance_of_clarity(q: f64) -> f64 {
    1.0 / q - 1.0
}

/// The scalar Riccati equation y' = −α y² − β y − γ (thesis Lemma 5.7), solved in closed form.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Riccati {
    alpha: f64,
    beta: f64,
    gamma: f64,
}

/// Below this |α| relative to the other coefficients the equation is treated as linear.
const LINEAR_TOL: f64 = 1e-12;

impl Riccati {
    /// y' = −α y² − β y − γ with finite coefficients and β² − 4αγ ≥ 0 (real roots), which holds for
    /// every clarity equation of math.md §1 and §4.
    pub fn new(alpha: f64, beta: f64, gamma: f64) -> Result<Self> {
        finite("riccati.alpha", alpha)?;
        finite("riccati.beta", beta)?;
        finite("riccati.gamma", gamma)?;
        let disc = beta * beta - 4.0 * alpha * gamma;
        if disc < -1e-12 * (beta * beta + (4.0 * alpha * gamma).abs()) {
            return Err(ModelError::OutOfRange {
                field: "riccati discriminant β²−4αγ",
                value: disc,
                range: "[0, ∞)",
            });
        }
        Ok(Riccati { alpha, beta, gamma })
    }

    fn is_linear(&self) -> bool {
        self.alpha.abs() <= LINEAR_TOL * (self.beta.abs() + self.gamma.abs()).max(f64::MIN_POSITIVE)
    }

    fn delta(&self) -> f64 {
        (self.beta * self.beta - 4.0 * self.alpha * self.gamma)
            .max(0.0)
            .sqrt()
    }

    /// The right-hand side −α y² − β y − γ.
    pub fn rate(&self, y: f64) -> f64 {
        -self.alpha * y * y - self.beta * y - self.gamma
    }

    /// y(t) from y(0) = y0, t ≥ 0 (Lemma 5.7; its linear and double-root limits separately).
    pub fn solve(&self, y0: f64, t: f64) -> f64 {
        let (a, b, g) = (self.alpha, self.beta, self.gamma);
        if self.is_linear() {
            // y' = −β y − γ.
            if b.abs() < f64::MIN_POSITIVE {
                return y0 - g * t;
            }
            let y_inf = -g / b;
            return y_inf + (y0 - y_inf) * (-b * t).exp();
        }
        let d = self.delta();
        if d <= 1e-12 * b.abs().max(f64::MIN_POSITIVE) {
            // Double root r = −β/(2α): y' = −α (y − r)².
            let r = -b / (2.0 * a);
            return r + (y0 - r) / (1.0 + a * (y0 - r) * t);
        }
        let rho0 = b - d + 2.0 * a * y0;
        let e = (-d * t).exp();
        // Lemma 5.7 with numerator and denominator multiplied by e^{−δt}, stable for large t.
        (-b + d + 2.0 * d * rho0 * e / ((2.0 * d + rho0) - rho0 * e)) / (2.0 * a)
    }

    /// lim y(t) as t → ∞ from y0: (δ − β)/(2α) (the stable root), for starts in its basin.
    pub fn limit(&self) -> f64 {
        if self.is_linear() {
            return if self.beta > 0.0 {
                -self.gamma / self.beta
            } else {
                f64::INFINITY
            };
        }
        (self.delta() - self.beta) / (2.0 * self.alpha)
    }

    /// The time t ≥ 0 at which y(t) = yf starting from y0 (thesis Cor. 5.9), or `None` when the
    /// trajectory never reaches yf (yf at or beyond the limit, or on the side of y0 it moves away from).
    pub fn time_to(&self, y0: f64, yf: f64) -> Option<f64> {
        if !(y0.is_finite() && yf.is_finite()) {
            return None;
        }
        if yf == y0 {
            return Some(0.0);
        }
        let (a, b, g) = (self.alpha, self.beta, self.gamma);
        let t = if self.is_linear() {
            if b.abs() < f64::MIN_POSITIVE {
                (y0 - yf) / g
            } else {
                let y_inf = -g / b;
                ((y0 - y_inf) / (yf - y_inf)).ln() / b
            }
        } else {
            let d = self.delta();
            if d <= 1e-12 * b.abs().max(f64::MIN_POSITIVE) {
                let r = -b / (2.0 * a);
                (1.0 / (yf - r) - 1.0 / (y0 - r)) / a
            } else {
                let rho0 = b - d + 2.0 * a * y0;
                let rhof = b - d + 2.0 * a * yf;
                (rho0 * (2.0 * d + rhof) / (rhof * (2.0 * d + rho0))).ln() / d
            }
        };
        // Each inverse above is also satisfied by unreachable targets on the far branch of the
        // solution; keep t only if the forward solution really arrives there.
        let reached = (self.solve(y0, t) - yf).abs() <= 1e-9 * (1.0 + yf.abs());
        (t.is_finite() && t >= 0.0 && reached).then_some(t)
    }
}

/// Clarity dynamics of one Kalman-filtered scalar (thesis 5.12): environment ṁ = w with intensity
/// Q, measurement y = C m + v with intensity R; q̇ = (C²/R)(1 − q)² − Q q².
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointClarity {
    c: f64,
    r: f64,
    q: f64,
}

impl PointClarity {
    /// C finite (0 means "not measuring"), R > 0, Q > 0.
    pub fn new(c: f64, r: f64, q: f64) -> Result<Self> {
        Ok(PointClarity {
            c: finite("C", c)?,
            r: positive("R", r)?,
            q: positive("Q", q)?,
        })
    }

    /// k = C/√(QR).
    pub fn k(&self) -> f64 {
        self.c.abs() / (self.q * self.r).sqrt()
    }

    /// q∞ = k/(k+1), the clarity held by measuring forever.
    pub fn limit(&self) -> f64 {
        let k = self.k();
        k / (k + 1.0)
    }

    /// q(t) from q0 by the closed form (thesis 5.13).
    pub fn clarity_at(&self, q0: f64, t: f64) -> f64 {
        let k = self.k();
        let q_inf = k / (k + 1.0);
        let g1 = q_inf - q0;
        let g2 = g1 * (k - 1.0);
        let g3 = (k - 1.0) * q0 - k;
        let e = (-2.0 * k * self.q * t).exp();
        // 5.13 with numerator and denominator multiplied by e^{−2kQt}: q∞(1 + 2γ1 e/(γ2 e + γ3)).
        q_inf * (1.0 + 2.0 * g1 * e / (g2 * e + g3))
    }

    /// The same dynamics as a general Riccati equation, for its inverse (time to a target).
    pub fn riccati(&self) -> Riccati {
        let s = self.c * self.c / self.r;
        Riccati {
            alpha: self.q - s,
            beta: 2.0 * s,
            gamma: -s,
        }
    }

    /// q̇ at clarity q.
    pub fn rate(&self, q: f64) -> f64 {
        let s = self.c * self.c / self.r;
        s * (1.0 - q) * (1.0 - q) - self.q * q * q
    }
}

/// The clarity dynamics at a point p of the field model, as seen by a robot at r that measures every
/// ΔT with noise σ_m (math.md §4, thesis 5.42 in physical units). This is what the coverage
/// controllers plan with; the estimator is the ground truth it approximates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensingModel {
    temporal: TemporalKernel,
    spatial: SpatialKernel,
    noise_std: f64,
    sample_period: f64,
}

impl SensingModel {
    /// σ_m > 0 (field units), ΔT > 0 (seconds).
    pub fn new(
        temporal: TemporalKernel,
        spatial: SpatialKernel,
        noise_std: f64,
        sample_period: f64,
    ) -> Result<Self> {
        Ok(SensingModel {
            temporal,
            spatial,
            noise_std: positive("noise_std", noise_std)?,
            sample_period: positive("sample_period_s", sample_period)?,
        })
    }

    pub fn temporal(&self) -> &TemporalKernel {
        &self.temporal
    }

    pub fn spatial(&self) -> &SpatialKernel {
        &self.spatial
    }

    pub fn noise_std(&self) -> f64 {
        self.noise_std
    }

    pub fn sample_period(&self) -> f64 {
        self.sample_period
    }

    /// The prior clarity 1/(1 + σ²) of a point nobody has measured.
    pub fn prior_clarity(&self) -> f64 {
        clarity(self.temporal.variance())
    }

    /// S as a function of the correlation ρ = ρ(r, p): ρ² / (ΔT (σ_m² + σ²(1 − ρ²))).
    pub fn sensing_of_correlation(&self, rho: f64) -> f64 {
        let s2 = self.temporal.variance();
        rho * rho
            / (self.sample_period * (self.noise_std * self.noise_std + s2 * (1.0 - rho * rho)))
    }

    /// The sensing function S(r, p) of math.md §4.
    pub fn sensing(&self, r: [f64; 2], p: [f64; 2]) -> f64 {
        self.sensing_of_correlation(self.spatial.correlation(r, p))
    }

    /// (∇_r S(r, p), ‖∇_r S(r, p)‖) in one pass: ∇_r ρ is dρ/dd along r − p, so the norm is
    /// |dS/dρ · dρ/dd| and needs no square root (the direct controller's inner loop, math.md §5).
    pub fn sensing_gradient_and_norm(&self, r: [f64; 2], p: [f64; 2]) -> ([f64; 2], f64) {
        let (dx, dy) = (r[0] - p[0], r[1] - p[1]);
        let d = (dx * dx + dy * dy).sqrt();
        if d == 0.0 {
            return ([0.0, 0.0], 0.0);
        }
        let (rho, drho_dd) = self.spatial.correlation_and_derivative_at(d);
        let s2 = self.temporal.variance();
        let m2 = self.noise_std * self.noise_std;
        let denom = m2 + s2 * (1.0 - rho * rho);
        let ds_dd = 2.0 * rho * (m2 + s2) / (self.sample_period * denom * denom) * drho_dd;
        let g = ds_dd / d;
        ([g * dx, g * dy], ds_dd.abs())
    }

    /// The distance from which every point's sensing gradient ‖∇_r S(r, p)‖ is below `relative` of
    /// the largest any point has: |dS/dd| = 2ρ (σ_m² + σ²) |dρ/dd| / (ΔT D²) with
    /// σ_m² ≤ D ≤ σ_m² + σ², so it is below that once ρ |dρ/dd| is below
    /// `relative` (σ_m²/(σ_m² + σ²))² of its largest value.
    pub fn gradient_reach(&self, relative: f64) -> f64 {
        let m2 = self.noise_std * self.noise_std;
        let ratio = m2 / (m2 + self.temporal.variance());
        self.reach_where(
            |rho, drho| (rho * drho).abs(),
            |largest| relative * ratio * ratio * largest,
        )
    }

    /// The distance past the last sample z = d/ℓ (every 1/64 out to 400 length scales) at which
    /// `f(ρ, dρ/dd)` exceeds `threshold(its largest sampled value)`.
    fn reach_where(&self, f: impl Fn(f64, f64) -> f64, threshold: impl Fn(f64) -> f64) -> f64 {
        const STEP: f64 = 1.0 / 64.0;
        let l = self.spatial.lengthscale();
        let f = |z: f64| {
            let (rho, drho) = self.spatial.correlation_and_derivative_at(z * l);
            f(rho, drho)
        };
        let zs = (1..=400 * 64).map(|k| k as f64 * STEP);
        let limit = threshold(zs.clone().map(&f).fold(0.0, f64::max));
        let last = zs.rev().find(|&z| f(z) > limit).unwrap_or(0.0);
        (last + STEP) * l
    }

    /// (Σ_c w_c ∇_r S(r, p_c), Σ_c |w_c| ‖∇_r S(r, p_c)‖) over `points` and `weights`: the direct
    /// controller's L and its L1 bound (math.md §5) in one pass. The same sums as
    /// [`SensingModel::sensing_gradient_and_norm`] cell by cell, with the kernel's shape resolved once
    /// and one division per cell (the loop is most of a headless mission's time).
    pub fn weighted_gradient_sum(
        &self,
        r: [f64; 2],
        points: &[[f64; 2]],
        weights: &[f64],
    ) -> ([f64; 2], f64) {
        let inv_l = 1.0 / self.spatial.lengthscale();
        match self.spatial.shape() {
            SpatialShape::Matern12 => self.gradient_sum(r, points, weights, inv_l, |z| {
                let e = (-z).exp();
                (e, -e)
            }),
            SpatialShape::Matern32 => self.gradient_sum(r, points, weights, inv_l, |z| {
                Matern::ThreeHalves.correlation_and_derivative(z)
            }),
            SpatialShape::Matern52 => self.gradient_sum(r, points, weights, inv_l, |z| {
                Matern::FiveHalves.correlation_and_derivative(z)
            }),
            SpatialShape::SquaredExponential => self.gradient_sum(r, points, weights, inv_l, |z| {
                let e = (-0.5 * z * z).exp();
                (e, -z * e)
            }),
        }
    }

    /// [`SensingModel::weighted_gradient_sum`] for one shape: `shape(z)` is (ρ, dρ/dz) at z = d/ℓ.
    #[inline(always)]
    fn gradient_sum(
        &self,
        r: [f64; 2],
        points: &[[f64; 2]],
        weights: &[f64],
        inv_l: f64,
        shape: impl Fn(f64) -> (f64, f64),
    ) -> ([f64; 2], f64) {
        let s2 = self.temporal.variance();
        let m2 = self.noise_std * self.noise_std;
        // dS/dd = 2ρ (σ_m² + σ²) dρ/dd / (ΔT (σ_m² + σ²(1 − ρ²))²), dρ/dd = dρ/dz / ℓ.
        let k = 2.0 * (m2 + s2) / self.sample_period * inv_l;
        let (mut gx, mut gy, mut bound) = (0.0, 0.0, 0.0);
        for (p, &w) in points.iter().zip(weights) {
            let (dx, dy) = (r[0] - p[0], r[1] - p[1]);
            let d2 = dx * dx + dy * dy;
            if w == 0.0 || d2 == 0.0 {
                continue;
            }
            let d = d2.sqrt();
            let (rho, drho_dz) = shape(d * inv_l);
            let denom = m2 + s2 * (1.0 - rho * rho);
            // w dS/dd / d: the gradient is that times (dx, dy), and its norm times d.
            let g = w * k * rho * drho_dz / (denom * denom * d);
            gx += g * dx;
            gy += g * dy;
            bound += g.abs() * d;
        }
        ([gx, gy], bound)
    }

    /// ∇_r S(r, p) = dS/dρ · ∇_r ρ(r, p).
    pub fn sensing_gradient(&self, r: [f64; 2], p: [f64; 2]) -> [f64; 2] {
        self.sensing_gradient_and_norm(r, p).0
    }

    /// S0 = 1/(ΔT σ_m²), the sensing rate of a robot dwelling at the point (ρ = 1).
    pub fn dwell_sensing(&self) -> f64 {
        self.sensing_of_correlation(1.0)
    }

    /// The decay D(q) of clarity at a point with no measurements, for ν = 1/2 in time:
    /// 2λ((1 + σ²) q² − q). For smoother temporal kernels the decay depends on the point's whole
    /// temporal covariance block: use [`SensingModel::decay_of_block`].
    pub fn decay(&self, q: f64) -> Option<f64> {
        (self.temporal.order() == 1).then(|| {
            let l = self.temporal.lambda();
            2.0 * l * ((1.0 + self.temporal.variance()) * q * q - q)
        })
    }

    /// The general decay D = q² H (FΣ + ΣFᵀ + L Qc Lᵀ) Hᵀ with q = 1/(1 + HΣHᵀ), from the point's
    /// n_k×n_k temporal covariance block Σ (math.md §4). An earlier statement of this formula had a
    /// leading minus; with q̇ = S(1−q)² − D the sign must be + so that it reduces to the ν = 1/2
    /// formula, which a test pins.
    pub fn decay_of_block(&self, sigma_block: &DMatrix<f64>) -> Result<f64> {
        let ss = self.temporal.state_space();
        let n = ss.order();
        if sigma_block.nrows() != n || sigma_block.ncols() != n {
            return Err(ModelError::WrongLength {
                field: "covariance block",
                expected: n * n,
                got: sigma_block.len(),
            });
        }
        let pi = (ss.h.transpose() * sigma_block * &ss.h)[(0, 0)];
        let q = clarity(pi);
        Ok(q * q * ss.variance_rate(sigma_block))
    }

    /// q̇ = S(1 − q)² − D(q) for ν = 1/2 (math.md §4).
    pub fn clarity_rate(&self, sensing: f64, q: f64) -> Option<f64> {
        self.decay(q).map(|d| sensing * (1.0 - q) * (1.0 - q) - d)
    }

    /// The clarity equation at a point under sensing rate S, for ν = 1/2, as a Riccati equation:
    /// α = 2λ(1 + σ²) − S, β = 2S − 2λ, γ = −S (math.md §4).
    pub fn riccati(&self, sensing: f64) -> Option<Riccati> {
        (self.temporal.order() == 1).then(|| {
            let l = self.temporal.lambda();
            Riccati {
                alpha: 2.0 * l * (1.0 + self.temporal.variance()) - sensing,
                beta: 2.0 * sensing - 2.0 * l,
                gamma: -sensing,
            }
        })
    }

    /// The highest clarity a robot dwelling at a point can hold, q∞(S0).
    pub fn dwell_limit(&self) -> Option<f64> {
        self.riccati(self.dwell_sensing()).map(|r| r.limit())
    }

    /// Time T(q, q̄) to raise clarity from q to q̄ by dwelling at the point (ρ = 1): 0 when q ≥ q̄,
    /// `None` when q̄ is at or above what dwelling can hold (unreachable), or when the temporal
    /// kernel is not ν = 1/2 (no closed form).
    pub fn time_to_target(&self, q: f64, target: f64) -> Result<Option<f64>> {
        in_range("clarity", q, 0.0, 1.0, "[0, 1]")?;
        in_range("target clarity", target, 0.0, 1.0, "[0, 1]")?;
        if q >= target {
            return Ok(Some(0.0));
        }
        Ok(self
            .riccati(self.dwell_sensing())
            .and_then(|r| r.time_to(q, target)))
    }
}
