//! Covariance kernels of the field model (math.md §2-§3): temporal Matérn kernels in state-space
//! form and spatial correlation functions. The separable field kernel is k_T(t−t')·ρ(p,p'); the
//! variance σ² lives in the temporal kernel, the spatial correlation has ρ(p,p) = 1.

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{Result, positive};

/// Smoothness ν of a Matérn kernel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Matern {
    #[serde(rename = "matern12")]
    Half,
    #[serde(rename = "matern32")]
    ThreeHalves,
    #[serde(rename = "matern52")]
    FiveHalves,
}

impl Matern {
    /// ν as a number.
    pub fn nu(self) -> f64 {
        match self {
            Matern::Half => 0.5,
            Matern::ThreeHalves => 1.5,
            Matern::FiveHalves => 2.5,
        }
    }

    /// Dimension n_k of the state-space form: ν + 1/2.
    pub fn order(self) -> usize {
        match self {
            Matern::Half => 1,
            Matern::ThreeHalves => 2,
            Matern::FiveHalves => 3,
        }
    }

    /// The Matérn correlation at scaled distance z = d/ℓ (unit variance).
    fn correlation(self, z: f64) -> f64 {
        self.correlation_and_derivative(z).0
    }

    /// The correlation and its z-derivative d/dz, sharing one exponential (the controllers' inner
    /// loop needs both).
    pub(crate) fn correlation_and_derivative(self, z: f64) -> (f64, f64) {
        match self {
            Matern::Half => {
                let e = (-z).exp();
                (e, -e)
            }
            Matern::ThreeHalves => {
                let s = 3f64.sqrt();
                let e = (-s * z).exp();
                ((1.0 + s * z) * e, -3.0 * z * e)
            }
            Matern::FiveHalves => {
                let s = 5f64.sqrt();
                let a = s * z;
                let e = (-a).exp();
                (
                    (1.0 + a + a * a / 3.0) * e,
                    -(5.0 / 3.0) * z * (1.0 + a) * e,
                )
            }
        }
    }
}

/// A stationary temporal Matérn kernel k_T(τ) with variance σ² and lengthscale ℓ (seconds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TemporalKernelSpec", into = "TemporalKernelSpec")]
pub struct TemporalKernel {
    smoothness: Matern,
    sigma: f64,
    lengthscale: f64,
}

/// The wire form of [`TemporalKernel`], validated on the way in.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TemporalKernelSpec {
    pub kind: Matern,
    /// Standard deviation σ of the field, in field units (m/s for wind).
    pub sigma: f64,
    /// Temporal lengthscale ℓ_t in seconds.
    pub lengthscale_s: f64,
}

impl TryFrom<TemporalKernelSpec> for TemporalKernel {
    type Error = crate::error::ModelError;
    fn try_from(s: TemporalKernelSpec) -> Result<Self> {
        TemporalKernel::new(s.kind, s.sigma, s.lengthscale_s)
    }
}

impl From<TemporalKernel> for TemporalKernelSpec {
    fn from(k: TemporalKernel) -> Self {
        TemporalKernelSpec {
            kind: k.smoothness,
            sigma: k.sigma,
            lengthscale_s: k.lengthscale,
        }
    }
}

/// The linear SDE ds = F s dt + L dβ, f = H s, with white-noise spectral density Qc and stationary
/// covariance P∞ (solving F P + P Fᵀ + L Qc Lᵀ = 0), of a temporal Matérn kernel
/// (math.md §2 table).
#[derive(Debug, Clone, PartialEq)]
pub struct StateSpace {
    pub f: DMatrix<f64>,
    pub l: DVector<f64>,
    pub qc: f64,
    pub h: DVector<f64>,
    pub p_inf: DMatrix<f64>,
}

impl StateSpace {
    /// State dimension n_k.
    pub fn order(&self) -> usize {
        self.f.nrows()
    }

    /// Φ(Δt) = exp(F Δt): the exact transition over Δt.
    pub fn transition(&self, dt: f64) -> DMatrix<f64> {
        (&self.f * dt).exp()
    }

    /// Qd(Δt) = ∫₀^Δt Φ(s) L Qc Lᵀ Φ(s)ᵀ ds, the exact process noise over Δt (equal to
    /// P∞ − Φ P∞ Φᵀ for a stationary model, math.md §2). Computed with Van Loan's block exponential
    /// exp([[−F, L Qc Lᵀ], [0, Fᵀ]] Δt) = [[·, M₁₂], [0, M₂₂]], Qd = M₂₂ᵀ M₁₂: the difference form
    /// cancels to a few digits in the small entries of a smooth kernel over a short step (37 % of
    /// one for ν = 5/2, Δt = 5 s, ℓ = 3 h); this form never subtracts.
    pub fn process_noise(&self, dt: f64) -> DMatrix<f64> {
        let k = self.order();
        let q = &self.l * self.l.transpose() * self.qc;
        let mut c = DMatrix::zeros(2 * k, 2 * k);
        c.view_mut((0, 0), (k, k)).copy_from(&(-&self.f * dt));
        c.view_mut((0, k), (k, k)).copy_from(&(q * dt));
        c.view_mut((k, k), (k, k))
            .copy_from(&(self.f.transpose() * dt));
        let e = c.exp();
        let m12 = e.view((0, k), (k, k));
        let m22 = e.view((k, k), (k, k));
        let qd = m22.transpose() * m12;
        // Symmetrise: the product above is symmetric only up to rounding.
        (&qd + qd.transpose()) * 0.5
    }

    /// Π̇ = H (F Σ + Σ Fᵀ + L Qc Lᵀ) Hᵀ: the rate of change of the field variance of a point whose
    /// temporal state has covariance Σ, when nothing is measured (math.md §4).
    pub fn variance_rate(&self, sigma_block: &DMatrix<f64>) -> f64 {
        let fs = &self.f * sigma_block;
        let m = &fs + fs.transpose() + &self.l * self.l.transpose() * self.qc;
        (self.h.transpose() * m * &self.h)[(0, 0)]
    }
}

impl TemporalKernel {
    /// A temporal Matérn kernel; σ and ℓ must be finite and > 0.
    pub fn new(smoothness: Matern, sigma: f64, lengthscale: f64) -> Result<Self> {
        Ok(TemporalKernel {
            smoothness,
            sigma: positive("temporal_kernel.sigma", sigma)?,
            lengthscale: positive("temporal_kernel.lengthscale_s", lengthscale)?,
        })
    }

    pub fn smoothness(&self) -> Matern {
        self.smoothness
    }

    pub fn sigma(&self) -> f64 {
        self.sigma
    }

    /// σ², the variance of the field at any point.
    pub fn variance(&self) -> f64 {
        self.sigma * self.sigma
    }

    pub fn lengthscale(&self) -> f64 {
        self.lengthscale
    }

    /// λ = √(2ν)/ℓ.
    pub fn lambda(&self) -> f64 {
        (2.0 * self.smoothness.nu()).sqrt() / self.lengthscale
    }

    /// n_k, the dimension of the temporal state at each point.
    pub fn order(&self) -> usize {
        self.smoothness.order()
    }

    /// k_T(τ) = σ² · Matérn_ν(|τ|/ℓ).
    pub fn covariance(&self, tau: f64) -> f64 {
        self.variance() * self.smoothness.correlation(tau.abs() / self.lengthscale)
    }

    /// The state-space form of math.md §2.
    pub fn state_space(&self) -> StateSpace {
        let l = self.lambda();
        let s2 = self.variance();
        match self.smoothness {
            Matern::Half => StateSpace {
                f: DMatrix::from_element(1, 1, -l),
                l: DVector::from_element(1, 1.0),
                qc: 2.0 * l * s2,
                h: DVector::from_element(1, 1.0),
                p_inf: DMatrix::from_element(1, 1, s2),
            },
            Matern::ThreeHalves => StateSpace {
                f: DMatrix::from_row_slice(2, 2, &[0.0, 1.0, -l * l, -2.0 * l]),
                l: DVector::from_row_slice(&[0.0, 1.0]),
                qc: 4.0 * l.powi(3) * s2,
                h: DVector::from_row_slice(&[1.0, 0.0]),
                p_inf: DMatrix::from_row_slice(2, 2, &[s2, 0.0, 0.0, l * l * s2]),
            },
            Matern::FiveHalves => {
                let kappa = s2 * l * l / 3.0;
                StateSpace {
                    f: DMatrix::from_row_slice(
                        3,
                        3,
                        &[
                            0.0,
                            1.0,
                            0.0,
                            0.0,
                            0.0,
                            1.0,
                            -l.powi(3),
                            -3.0 * l * l,
                            -3.0 * l,
                        ],
                    ),
                    l: DVector::from_row_slice(&[0.0, 0.0, 1.0]),
                    qc: 16.0 / 3.0 * l.powi(5) * s2,
                    h: DVector::from_row_slice(&[1.0, 0.0, 0.0]),
                    p_inf: DMatrix::from_row_slice(
                        3,
                        3,
                        &[
                            s2,
                            0.0,
                            -kappa,
                            0.0,
                            kappa,
                            0.0,
                            -kappa,
                            0.0,
                            s2 * l.powi(4),
                        ],
                    ),
                }
            }
        }
    }
}

/// Shape of a spatial correlation function ρ(d).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpatialShape {
    Matern12,
    Matern32,
    Matern52,
    SquaredExponential,
}

impl SpatialShape {
    /// Whether ρ is smooth enough that its correlation matrix on a grid is numerically singular
    /// and needs jitter before a Cholesky factorisation (math.md §3).
    pub fn is_smooth(self) -> bool {
        !matches!(self, SpatialShape::Matern12)
    }
}

/// A stationary isotropic spatial correlation ρ(p, p') = ρ(‖p − p'‖), ρ(0) = 1, lengthscale in metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "SpatialKernelSpec", into = "SpatialKernelSpec")]
pub struct SpatialKernel {
    shape: SpatialShape,
    lengthscale: f64,
}

/// The wire form of [`SpatialKernel`], validated on the way in.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpatialKernelSpec {
    pub kind: SpatialShape,
    /// Spatial lengthscale ℓ_s in metres.
    pub lengthscale_m: f64,
}

impl TryFrom<SpatialKernelSpec> for SpatialKernel {
    type Error = crate::error::ModelError;
    fn try_from(s: SpatialKernelSpec) -> Result<Self> {
        SpatialKernel::new(s.kind, s.lengthscale_m)
    }
}

impl From<SpatialKernel> for SpatialKernelSpec {
    fn from(k: SpatialKernel) -> Self {
        SpatialKernelSpec {
            kind: k.shape,
            lengthscale_m: k.lengthscale,
        }
    }
}

impl SpatialKernel {
    /// A spatial correlation; ℓ must be finite and > 0.
    pub fn new(shape: SpatialShape, lengthscale: f64) -> Result<Self> {
        Ok(SpatialKernel {
            shape,
            lengthscale: positive("spatial_kernel.lengthscale_m", lengthscale)?,
        })
    }

    pub fn shape(&self) -> SpatialShape {
        self.shape
    }

    pub fn lengthscale(&self) -> f64 {
        self.lengthscale
    }

    /// ρ at distance d ≥ 0.
    pub fn correlation_at(&self, d: f64) -> f64 {
        self.correlation_and_derivative_at(d).0
    }

    /// dρ/dd at distance d ≥ 0 (the one-sided derivative at 0 for Matérn-1/2).
    pub fn correlation_derivative_at(&self, d: f64) -> f64 {
        self.correlation_and_derivative_at(d).1
    }

    /// (ρ, dρ/dd) at distance d ≥ 0, sharing one exponential.
    pub fn correlation_and_derivative_at(&self, d: f64) -> (f64, f64) {
        let z = d / self.lengthscale;
        let (c, dz) = match self.shape {
            SpatialShape::Matern12 => Matern::Half.correlation_and_derivative(z),
            SpatialShape::Matern32 => Matern::ThreeHalves.correlation_and_derivative(z),
            SpatialShape::Matern52 => Matern::FiveHalves.correlation_and_derivative(z),
            SpatialShape::SquaredExponential => {
                let e = (-0.5 * z * z).exp();
                (e, -z * e)
            }
        };
        (c, dz / self.lengthscale)
    }

    /// ρ(p, q) for two points in metres.
    pub fn correlation(&self, p: [f64; 2], q: [f64; 2]) -> f64 {
        self.correlation_at(distance(p, q))
    }

    /// ∇_p ρ(p, q); zero at p = q, where the gradient of a Matérn-1/2 correlation does not exist and
    /// that of the smooth shapes vanishes.
    pub fn correlation_gradient(&self, p: [f64; 2], q: [f64; 2]) -> [f64; 2] {
        let d = distance(p, q);
        if d == 0.0 {
            return [0.0, 0.0];
        }
        let g = self.correlation_derivative_at(d) / d;
        [g * (p[0] - q[0]), g * (p[1] - q[1])]
    }
}

/// Euclidean distance. Not `hypot`: coordinates are metres on a mission domain, far from overflow,
/// and libm's `hypot` was a quarter of a headless run's time.
pub(crate) fn distance(p: [f64; 2], q: [f64; 2]) -> f64 {
    let (dx, dy) = (p[0] - q[0], p[1] - q[1]);
    (dx * dx + dy * dy).sqrt()
}
