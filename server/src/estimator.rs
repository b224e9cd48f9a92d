//! The spatiotemporal GP run as a Kalman filter in the field basis (MATH §3; thesis 5.2.3).
//!
//! State g ∈ R^{N n_k}: the n_k-dimensional temporal state at each of the N grid points, stacked.
//! The prior is g ~ N(0, R ⊗ P∞) and stays the stationary covariance under prediction, so the filter
//! keeps only what the data explained, E = R ⊗ P∞ − P, in the form
//!
//! ```text
//!     E = (I ⊗ A) Ẽ (I ⊗ A)ᵀ,
//! ```
//!
//! with A the accumulated transition Φ(t − t_fold). Prediction then costs nothing but A ← Φ A
//! (MATH §3 "predict for free", generalised from the scalar φ² of ν = 1/2 to any ν), an update adds
//! a symmetric rank-m term to Ẽ, and A is folded back into Ẽ whenever it grows ill-conditioned.
//! All field components (wind u, v) share the one covariance; only their means differ.

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::clarity::{SensingModel, clarity};
use crate::error::{ModelError, Result, finite, positive};
use crate::grid::Grid;
use crate::kernel::{SpatialKernel, StateSpace, TemporalKernel};

/// The field model of a mission: kernels, measurement noise and the number of field components.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FieldModel {
    pub temporal: TemporalKernel,
    pub spatial: SpatialKernel,
    /// Measurement noise σ_m, in field units, > 0.
    pub noise_std: f64,
    /// Number of field components measured together (wind: 2).
    pub components: usize,
}

impl FieldModel {
    pub fn new(
        temporal: TemporalKernel,
        spatial: SpatialKernel,
        noise_std: f64,
        components: usize,
    ) -> Result<Self> {
        positive("noise_std", noise_std)?;
        if components == 0 {
            return Err(ModelError::Empty {
                what: "field components",
            });
        }
        Ok(FieldModel {
            temporal,
            spatial,
            noise_std,
            components,
        })
    }

    /// Validates a model that was built field by field (e.g. deserialised).
    pub fn validate(&self) -> Result<()> {
        FieldModel::new(self.temporal, self.spatial, self.noise_std, self.components).map(|_| ())
    }

    /// The point clarity model that the controllers plan with, for robots sampling every ΔT.
    pub fn sensing(&self, sample_period: f64) -> Result<SensingModel> {
        SensingModel::new(self.temporal, self.spatial, self.noise_std, sample_period)
    }
}

/// How a measurement off the grid is written in terms of the grid values (MATH §3): y = w_rᵀ f_G + e + ε.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Kriging {
    /// w_r = R⁻¹ ρ(G, r) over the whole grid. Needs the Cholesky factor of R (N² doubles).
    Exact,
    /// Kriging from the `neighbours` nearest grid points only: W is sparse, the update reads only
    /// those columns, and the residual variance is a little larger (more cautious).
    Local { neighbours: usize },
}

/// Everything besides the field model that decides how the filter runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorConfig {
    pub kriging: Kriging,
    /// Largest number of bytes the filter's dense matrices may take.
    pub memory_budget: u64,
    /// Parallelism of the dense O(N²) work.
    pub parallelism: Par,
}

/// 2 GiB: the default memory budget of one mission's filter.
pub const DEFAULT_MEMORY_BUDGET: u64 = 2 << 30;

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            kriging: Kriging::Local { neighbours: 16 },
            memory_budget: DEFAULT_MEMORY_BUDGET,
            parallelism: Par::Seq,
        }
    }
}

/// One measurement of every field component at a position, in field units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Measurement {
    pub position: [f64; 2],
    pub values: Vec<f64>,
}

/// The filter's estimate of the field at one point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PointEstimate {
    /// Posterior mean of each component.
    pub mean: Vec<f64>,
    /// Posterior variance, shared by all components.
    pub variance: f64,
    /// 1/(1 + variance).
    pub clarity: f64,
}

/// A kriging weight row w_r, sparse: (grid index, weight).
#[derive(Debug, Clone, Default)]
struct Weights {
    entries: Vec<(usize, f64)>,
}

/// Fold A into Ẽ when κ(A) = ‖A‖‖A⁻¹‖ or ‖A⁻¹‖ (Frobenius) exceeds this, so that Ẽ holds E to a
/// factor of at most about 10³ and an update loses at most three digits to the scaling.
const FOLD_CONDITION: f64 = 1e3;

/// Jitter added to the diagonal of R, times N, for smooth spatial kernels (MATH §3).
const JITTER_PER_POINT: f64 = 1e-10;

/// Columns of pending rank-m updates collected before they are added to Ẽ in one pass.
const PENDING_RANK: usize = 40;

/// Sparse kriging rows with at most this many entries use column gathers instead of a dense product.
const SPARSE_ROW_LIMIT: usize = 256;

/// The Kalman filter of one mission.
pub struct Estimator {
    grid: Grid,
    model: FieldModel,
    config: EstimatorConfig,
    ss: StateSpace,
    nk: usize,
    time: f64,
    /// Ẽ, n × n with n = N n_k, kept fully symmetric so any column is contiguous.
    e_tilde: Mat<f64>,
    /// Rank-m updates not yet added to Ẽ: the true Ẽ is `e_tilde + Q Qᵀ` with Q = `pending`
    /// (n × pending_cols, column-major). Adding them in one pass every few steps reads and writes the
    /// N² matrix once per PENDING_RANK columns instead of once per step; the update is memory-bound,
    /// so this divides its main cost by about PENDING_RANK / m.
    pending: Vec<f64>,
    pending_cols: usize,
    /// A and A⁻¹ (n_k × n_k).
    a: DMatrix<f64>,
    /// √diag(P∞): the natural scale of each temporal state component.
    state_scale: Vec<f64>,
    a_inv: DMatrix<f64>,
    /// Posterior mean of the state, n × components.
    mean: Mat<f64>,
    /// Cholesky factor of R, for exact kriging.
    chol_r: Option<faer::linalg::solvers::Llt<f64>>,
    /// R between grid points.
    grid_corr: GridCorrelation,
    scratch: Scratch,
}

/// Buffers reused across updates so that a step allocates (almost) nothing.
#[derive(Default)]
struct Scratch {
    weights: Vec<Weights>,
    neighbours: Vec<usize>,
    /// n × m: first Ẽ Z, then U = P Hᵀ, then G.
    u: Vec<f64>,
    /// n × m: Z for the dense path, or (I⊗A⁻¹)U.
    z: Vec<f64>,
    /// N × m: ρ(G, r_j), for exact kriging.
    rho: Vec<f64>,
    /// N: one column of R Wᵀ.
    rho_col: Vec<f64>,
}

impl Estimator {
    /// A filter at time `t0` in its prior state.
    pub fn new(grid: Grid, model: FieldModel, config: EstimatorConfig, t0: f64) -> Result<Self> {
        model.validate()?;
        finite("t0", t0)?;
        if let Kriging::Local { neighbours } = config.kriging
            && neighbours == 0
        {
            return Err(ModelError::NotPositive {
                field: "kriging.neighbours",
                value: 0.0,
            });
        }
        let big_n = grid.len();
        let nk = model.temporal.order();
        let n = big_n as u128 * nk as u128;
        let mut bytes = n * n * 8;
        if config.kriging == Kriging::Exact {
            bytes += big_n as u128 * big_n as u128 * 8;
        }
        if bytes > config.memory_budget as u128 {
            return Err(ModelError::OverMemoryBudget {
                points: big_n as u128,
                states: nk,
                bytes_needed: bytes,
                budget: config.memory_budget,
            });
        }
        let n = n as usize;
        let chol_r = match config.kriging {
            Kriging::Exact => Some(correlation_cholesky(&grid, &model.spatial)?),
            Kriging::Local { .. } => None,
        };
        let ss = model.temporal.state_space();
        Ok(Estimator {
            state_scale: (0..nk).map(|c| ss.p_inf[(c, c)].sqrt()).collect(),
            ss,
            nk,
            time: t0,
            e_tilde: Mat::zeros(n, n),
            pending: Vec::with_capacity(n * PENDING_RANK),
            pending_cols: 0,
            a: DMatrix::identity(nk, nk),
            a_inv: DMatrix::identity(nk, nk),
            mean: Mat::zeros(n, model.components),
            chol_r,
            grid_corr: GridCorrelation::new(&grid, &model.spatial),
            scratch: Scratch::default(),
            grid,
            model,
            config,
        })
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    pub fn model(&self) -> &FieldModel {
        &self.model
    }

    pub fn config(&self) -> &EstimatorConfig {
        &self.config
    }

    /// The filter time, in seconds.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// Bytes held by the filter's dense matrices.
    pub fn dense_bytes(&self) -> usize {
        let n = self.e_tilde.nrows();
        let r = self.chol_r.as_ref().map_or(0, |c| c.L().nrows().pow(2));
        (n * n + r + self.pending.capacity()) * 8
    }

    /// Advances the filter to time `t` ≥ its time (MATH §3 predict, in O(N n_k) for the mean and
    /// O(1) for the covariance).
    pub fn predict_to(&mut self, t: f64) -> Result<()> {
        finite("time", t)?;
        if t < self.time {
            return Err(ModelError::InThePast {
                time: t,
                filter_time: self.time,
            });
        }
        let dt = t - self.time;
        if dt == 0.0 {
            return Ok(());
        }
        let phi = self.ss.transition(dt);
        let phi_inv = self.ss.transition(-dt);
        self.a = &phi * &self.a;
        self.a_inv = &self.a_inv * &phi_inv;
        apply_blockwise(&phi, self.mean.as_mut(), self.nk);
        self.time = t;
        // Fold when A is ill-conditioned (ν > 1/2) or has shrunk so far that Ẽ = E/A² grows large,
        // measured with the state in units of its stationary deviation: the raw components of a
        // ν ≥ 3/2 state (f, f', …) differ in scale by powers of λ.
        let scaled = |m: &DMatrix<f64>| {
            let k = m.nrows();
            DMatrix::from_fn(k, k, |r, c| {
                m[(r, c)] * self.state_scale[c] / self.state_scale[r]
            })
            .norm()
        };
        let (norm, inv) = (scaled(&self.a), scaled(&self.a_inv));
        if norm * inv > FOLD_CONDITION || inv > FOLD_CONDITION {
            self.fold();
        }
        Ok(())
    }

    /// Ẽ ← (I⊗A) Ẽ (I⊗A)ᵀ, A ← I, in place: each n_k × n_k block B_IJ becomes A B_IJ Aᵀ.
    fn fold(&mut self) {
        self.flush();
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        if nk == 1 {
            let s = self.a[(0, 0)] * self.a[(0, 0)];
            for j in 0..n {
                for v in self.e_tilde.col_as_slice_mut(j) {
                    *v *= s;
                }
            }
        } else {
            let a = &self.a;
            let mut b = [[0.0; 3]; 3];
            let mut ab = [[0.0; 3]; 3];
            for bj in 0..n / nk {
                for bi in bj..n / nk {
                    for (r, row) in b.iter_mut().enumerate().take(nk) {
                        for (c, v) in row.iter_mut().enumerate().take(nk) {
                            *v = self.e_tilde[(bi * nk + r, bj * nk + c)];
                        }
                    }
                    for (r, row) in ab.iter_mut().enumerate().take(nk) {
                        for (c, v) in row.iter_mut().enumerate().take(nk) {
                            *v = (0..nk).map(|k| a[(r, k)] * b[k][c]).sum();
                        }
                    }
                    for (r, ab_r) in ab.iter().enumerate().take(nk) {
                        for c in 0..nk {
                            let v: f64 = (0..nk).map(|k| ab_r[k] * a[(c, k)]).sum();
                            // Write the mirrored block too, so Ẽ stays exactly symmetric.
                            self.e_tilde[(bi * nk + r, bj * nk + c)] = v;
                            self.e_tilde[(bj * nk + c, bi * nk + r)] = v;
                        }
                    }
                }
            }
        }
        self.a = DMatrix::identity(nk, nk);
        self.a_inv = DMatrix::identity(nk, nk);
    }

    /// Assimilates m simultaneous measurements taken at time `t` in one update (MATH §3). The
    /// filter is first predicted to `t`; measurements older than the filter time are refused. A
    /// refused batch changes nothing.
    pub fn assimilate(&mut self, t: f64, batch: &[Measurement]) -> Result<()> {
        finite("time", t)?;
        if t < self.time {
            return Err(ModelError::InThePast {
                time: t,
                filter_time: self.time,
            });
        }
        for m in batch {
            self.grid
                .domain()
                .check("measurement.position", m.position)?;
            if m.values.len() != self.model.components {
                return Err(ModelError::WrongLength {
                    field: "measurement.values",
                    expected: self.model.components,
                    got: m.values.len(),
                });
            }
            for v in &m.values {
                finite("measurement.values", *v)?;
            }
        }
        self.predict_to(t)?;
        if batch.is_empty() {
            return Ok(());
        }
        self.update(batch)
    }

    fn update(&mut self, batch: &[Measurement]) -> Result<()> {
        let m = batch.len();
        let nk = self.nk;
        let big_n = self.grid.len();
        let n = big_n * nk;
        let s2 = self.model.temporal.variance();
        let par = self.config.parallelism;

        let mut scratch = std::mem::take(&mut self.scratch);
        scratch.weights.resize_with(m, Weights::default);
        self.kriging_weights(
            batch.iter().map(|b| b.position),
            &mut scratch.weights[..m],
            &mut scratch.neighbours,
        );
        let weights = &scratch.weights[..m];
        let pts = self.grid.points();
        scratch.rho.clear();
        if self.chol_r.is_some() {
            for meas in batch {
                let r = meas.position;
                scratch
                    .rho
                    .extend(pts.iter().map(|p| self.model.spatial.correlation(*p, r)));
            }
        }
        let rho_gr = (!scratch.rho.is_empty()).then_some(&scratch.rho[..]);

        // h̃ = H A: the field read-out of the accumulated transform (H = e₀ᵀ for every Matérn).
        let h_tilde: Vec<f64> = (0..nk).map(|c| self.a[(0, c)]).collect();

        // M = Ẽ Z with Z = W ⊗ h̃ᵀ (n × m), into scratch.u.
        scratch.u.clear();
        scratch.u.resize(n * m, 0.0);
        let sparse = weights.iter().all(|w| w.entries.len() <= SPARSE_ROW_LIMIT);
        if sparse {
            for (j, w) in weights.iter().enumerate() {
                let out = &mut scratch.u[j * n..(j + 1) * n];
                for &(i, wi) in &w.entries {
                    for (c, hc) in h_tilde.iter().enumerate() {
                        let coef = wi * hc;
                        let col = self.e_tilde.col_as_slice(i * nk + c);
                        for (o, e) in out.iter_mut().zip(col) {
                            *o += coef * e;
                        }
                    }
                }
            }
        } else {
            scratch.z.clear();
            scratch.z.resize(n * m, 0.0);
            for (j, w) in weights.iter().enumerate() {
                for &(i, wi) in &w.entries {
                    for (c, hc) in h_tilde.iter().enumerate() {
                        scratch.z[j * n + i * nk + c] = wi * hc;
                    }
                }
            }
            let z = MatRef::from_column_major_slice(&scratch.z, n, m);
            let out = MatMut::from_column_major_slice_mut(&mut scratch.u, n, m);
            matmul(out, Accum::Replace, self.e_tilde.as_ref(), z, 1.0, par);
        }
        // The pending part: M += Q (Qᵀ Z).
        if self.pending_cols > 0 {
            let r = self.pending_cols;
            let q = MatRef::from_column_major_slice(&self.pending, n, r);
            let qtz = Mat::<f64>::from_fn(r, m, |c, j| {
                let col = q.col(c);
                weights[j]
                    .entries
                    .iter()
                    .map(|&(i, wi)| {
                        wi * h_tilde
                            .iter()
                            .enumerate()
                            .map(|(d, hd)| hd * col[i * nk + d])
                            .sum::<f64>()
                    })
                    .sum()
            });
            let out = MatMut::from_column_major_slice_mut(&mut scratch.u, n, m);
            matmul(out, Accum::Add, q, qtz.as_ref(), 1.0, par);
        }

        // U = P Hᵀ = (R Wᵀ) ⊗ (P∞ Hᵀ) − (I⊗A) M. Exact kriging has R w_r = ρ(G, r); local
        // weights need the product with R itself, which on a regular grid is a table look-up.
        {
            let mut u = MatMut::from_column_major_slice_mut(&mut scratch.u, n, m);
            apply_blockwise(&self.a, u.rb_mut(), nk);
            let p_inf_h: Vec<f64> = (0..nk).map(|c| self.ss.p_inf[(c, 0)]).collect();
            for j in 0..m {
                let col = u
                    .rb_mut()
                    .col_mut(j)
                    .try_as_col_major_mut()
                    .expect("contiguous");
                let col = col.as_slice_mut();
                let w = &weights[j];
                let prior = &mut scratch.rho_col;
                prior.resize(big_n, 0.0);
                match rho_gr {
                    Some(rho_gr) if self.is_exact(w) => {
                        prior.copy_from_slice(&rho_gr[j * big_n..(j + 1) * big_n])
                    }
                    _ => self.grid_corr.times_weights(pts, w, prior),
                }
                for (i, rho) in prior.iter().enumerate() {
                    for c in 0..nk {
                        col[i * nk + c] = rho * p_inf_h[c] - col[i * nk + c];
                    }
                }
            }
        }

        // S = H_y U + V (m × m), with V = σ_m² I + σ² Cov(residuals) (MATH §3, thesis 5.37c).
        let u = MatRef::from_column_major_slice(&scratch.u, n, m);
        let mut s = DMatrix::<f64>::zeros(m, m);
        for k in 0..m {
            for j in 0..m {
                let hu: f64 = weights[k]
                    .entries
                    .iter()
                    .map(|&(i, w)| w * u[(i * nk, j)])
                    .sum();
                s[(k, j)] = hu;
            }
        }
        let noise = self.model.noise_std * self.model.noise_std;
        for k in 0..m {
            for j in 0..=k {
                let mut v = s2
                    * self.residual_correlation(
                        (batch[k].position, &weights[k]),
                        (batch[j].position, &weights[j]),
                        rho_gr.map(|r| {
                            (
                                &r[k * big_n..(k + 1) * big_n],
                                &r[j * big_n..(j + 1) * big_n],
                            )
                        }),
                    );
                if k == j {
                    // A residual variance is ≥ 0; rounding must not make it negative.
                    v = v.max(0.0);
                }
                let sym = 0.5 * (s[(k, j)] + s[(j, k)]) + v + if k == j { noise } else { 0.0 };
                s[(k, j)] = sym;
                s[(j, k)] = sym;
            }
        }
        let chol = s.cholesky().ok_or(ModelError::NotPositiveDefinite {
            what: "innovation covariance",
        })?;

        // Mean: μ += U S⁻¹ (y − H_y μ).
        let nc = self.model.components;
        let mut innov = DMatrix::<f64>::zeros(m, nc);
        for (k, meas) in batch.iter().enumerate() {
            for c in 0..nc {
                let pred: f64 = weights[k]
                    .entries
                    .iter()
                    .map(|&(i, w)| w * self.mean[(i * nk, c)])
                    .sum();
                innov[(k, c)] = meas.values[c] - pred;
            }
        }
        let x = chol.solve(&innov);
        let x = MatRef::from_column_major_slice(x.as_slice(), m, nc);
        matmul(self.mean.as_mut(), Accum::Add, u, x, 1.0, par);

        // Ẽ += G Gᵀ with G = (I⊗A⁻¹) U L⁻ᵀ, S = L Lᵀ: a symmetric rank-m update.
        scratch.z.clear();
        scratch.z.extend_from_slice(&scratch.u);
        let mut g = MatMut::from_column_major_slice_mut(&mut scratch.z, n, m);
        apply_blockwise(&self.a_inv, g.rb_mut(), nk);
        let l = chol.l();
        // Right-multiply by L⁻ᵀ: solve G Lᵀ = Ũ column by column (forward substitution over j).
        for j in 0..m {
            for k in 0..j {
                let f = l[(j, k)];
                let (head, mut tail) = g.rb_mut().split_at_col_mut(j);
                let src = head.rb().col(k);
                let mut dst = tail.rb_mut().col_mut(0);
                dst += faer::Scale(-f) * src;
            }
            let d = 1.0 / l[(j, j)];
            let mut col = g.rb_mut().col_mut(j);
            col *= faer::Scale(d);
        }
        self.pending.extend_from_slice(&scratch.z);
        self.pending_cols += m;
        if self.pending_cols >= PENDING_RANK {
            self.flush();
        }

        self.scratch = scratch;
        Ok(())
    }

    /// Ẽ += Q Qᵀ for the pending updates: one pass over the N² matrix.
    fn flush(&mut self) {
        if self.pending_cols == 0 {
            return;
        }
        let n = self.e_tilde.nrows();
        let q = MatRef::from_column_major_slice(&self.pending, n, self.pending_cols);
        matmul(
            self.e_tilde.as_mut(),
            Accum::Add,
            q,
            q.transpose(),
            1.0,
            self.config.parallelism,
        );
        self.pending.clear();
        self.pending_cols = 0;
    }

    /// Σ_q (zᵀ Q_q)² for a sparse z given as (state index, coefficient): the pending updates' share
    /// of zᵀ Ẽ z.
    fn pending_quadratic(&self, z: impl Iterator<Item = (usize, f64)> + Clone) -> f64 {
        let n = self.e_tilde.nrows();
        self.pending
            .chunks_exact(n)
            .map(|col| {
                let d: f64 = z.clone().map(|(k, v)| v * col[k]).sum();
                d * d
            })
            .sum()
    }

    /// Kriging weights of each position (MATH §3): exactly e_i on a grid point, else per the config.
    /// Exact weights of all off-grid positions come from one multi-right-hand-side solve, which
    /// reads the N × N factor once instead of once per measurement.
    fn kriging_weights(
        &self,
        positions: impl ExactSizeIterator<Item = [f64; 2]> + Clone,
        out: &mut [Weights],
        neighbours: &mut Vec<usize>,
    ) {
        let spatial = &self.model.spatial;
        let pts = self.grid.points();
        let mut off_grid = Vec::new();
        for ((j, r), w) in positions.clone().enumerate().zip(out.iter_mut()) {
            w.entries.clear();
            match self.grid.index_of(r) {
                Some(i) => w.entries.push((i, 1.0)),
                None => off_grid.push((j, r)),
            }
        }
        if off_grid.is_empty() {
            return;
        }
        if let Some(chol) = &self.chol_r {
            let mut rhs = Mat::<f64>::from_fn(pts.len(), off_grid.len(), |i, k| {
                spatial.correlation(pts[i], off_grid[k].1)
            });
            chol.solve_in_place(rhs.as_mut());
            for (k, &(j, _)) in off_grid.iter().enumerate() {
                out[j]
                    .entries
                    .extend((0..pts.len()).map(|i| (i, rhs[(i, k)])));
            }
            return;
        }
        let k = match self.config.kriging {
            Kriging::Local { neighbours } => neighbours,
            Kriging::Exact => pts.len(),
        };
        for &(j, r) in &off_grid {
            self.grid.nearest(r, k, neighbours);
            let kk = neighbours.len();
            let jitter = if spatial.shape().is_smooth() {
                JITTER_PER_POINT * kk as f64
            } else {
                0.0
            };
            let rl = DMatrix::from_fn(kk, kk, |a, b| {
                self.grid_corr.get(pts, neighbours[a], neighbours[b])
                    + if a == b { jitter } else { 0.0 }
            });
            let rho = DVector::from_fn(kk, |a, _| spatial.correlation(pts[neighbours[a]], r));
            let w = match rl.cholesky() {
                Some(c) => c.solve(&rho),
                // A local system singular even with jitter: fall back to the nearest point.
                None => DVector::from_fn(kk, |a, _| if a == 0 { rho[0] } else { 0.0 }),
            };
            out[j]
                .entries
                .extend(neighbours.iter().zip(w.iter()).map(|(&i, &wi)| (i, wi)));
        }
    }

    /// Prior correlation of the kriging residuals e_k = f(r_k) − w_kᵀ f_G and e_j, over σ²:
    /// ρ(r_k, r_j) − w_kᵀ ρ(G, r_j) − w_jᵀ ρ(G, r_k) + w_kᵀ R w_j (MATH §3).
    /// `rho` holds the columns ρ(G, r_k), ρ(G, r_j) when they are at hand.
    fn residual_correlation(
        &self,
        (rk, wk): ([f64; 2], &Weights),
        (rj, wj): ([f64; 2], &Weights),
        rho: Option<(&[f64], &[f64])>,
    ) -> f64 {
        let sp = &self.model.spatial;
        let pts = self.grid.points();
        let cross = |w: &Weights, r: [f64; 2], col: Option<&[f64]>| -> f64 {
            match col {
                Some(col) => w.entries.iter().map(|&(i, wi)| wi * col[i]).sum(),
                None => w
                    .entries
                    .iter()
                    .map(|&(i, wi)| wi * sp.correlation(pts[i], r))
                    .sum(),
            }
        };
        let a = cross(wk, rj, rho.map(|r| r.1));
        let b = cross(wj, rk, rho.map(|r| r.0));
        let quad = if self.is_exact(wj) {
            // Exact kriging: R w_j = ρ(G, r_j), so w_kᵀ R w_j = w_kᵀ ρ(G, r_j).
            a
        } else if self.is_exact(wk) {
            b
        } else {
            wk.entries
                .iter()
                .map(|&(i, wi)| {
                    wj.entries
                        .iter()
                        .map(|&(l, wl)| wl * self.grid_corr.get(pts, i, l))
                        .sum::<f64>()
                        * wi
                })
                .sum()
        };
        sp.correlation(rk, rj) - a - b + quad
    }

    /// Whether `w` came from the exact kriging system R w = ρ(G, r) (rather than being e_i on a grid
    /// point or local weights).
    fn is_exact(&self, w: &Weights) -> bool {
        self.chol_r.is_some() && w.entries.len() > 1
    }

    /// Field variance at grid point i: σ² − h̃ Ẽ_ii h̃ᵀ.
    fn grid_variance(&self, i: usize) -> f64 {
        let nk = self.nk;
        let s2 = self.model.temporal.variance();
        let mut explained = 0.0;
        for c in 0..nk {
            for d in 0..nk {
                explained +=
                    self.a[(0, c)] * self.e_tilde[(i * nk + c, i * nk + d)] * self.a[(0, d)];
            }
        }
        explained += self.pending_quadratic((0..nk).map(|c| (i * nk + c, self.a[(0, c)])));
        (s2 - explained).max(0.0)
    }

    /// Posterior field variance at every grid point, into `out` (length N).
    pub fn variance_map_into(&self, out: &mut [f64]) -> Result<()> {
        self.check_len(out.len())?;
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.grid_variance(i);
        }
        Ok(())
    }

    /// Clarity 1/(1 + variance) at every grid point, into `out` (length N).
    pub fn clarity_map_into(&self, out: &mut [f64]) -> Result<()> {
        self.check_len(out.len())?;
        for (i, o) in out.iter_mut().enumerate() {
            *o = clarity(self.grid_variance(i));
        }
        Ok(())
    }

    /// Posterior mean of `component` at every grid point, into `out` (length N).
    pub fn mean_map_into(&self, component: usize, out: &mut [f64]) -> Result<()> {
        self.check_len(out.len())?;
        self.check_component(component)?;
        for (i, o) in out.iter_mut().enumerate() {
            *o = self.mean[(i * self.nk, component)];
        }
        Ok(())
    }

    pub fn clarity_map(&self) -> Vec<f64> {
        let mut v = vec![0.0; self.grid.len()];
        self.clarity_map_into(&mut v)
            .expect("length matches the grid");
        v
    }

    pub fn variance_map(&self) -> Vec<f64> {
        let mut v = vec![0.0; self.grid.len()];
        self.variance_map_into(&mut v)
            .expect("length matches the grid");
        v
    }

    pub fn mean_map(&self, component: usize) -> Result<Vec<f64>> {
        let mut v = vec![0.0; self.grid.len()];
        self.mean_map_into(component, &mut v)?;
        Ok(v)
    }

    /// Mean, variance and clarity at any point of the domain, through the same kriging weights the
    /// measurements use: Var f(r) = σ² − (w ⊗ h̃)ᵀ Ẽ (w ⊗ h̃) (MATH §3, simplified with R w = ρ(G, r)).
    pub fn estimate_at(&self, r: [f64; 2]) -> Result<PointEstimate> {
        self.grid.domain().check("position", r)?;
        let mut w = [Weights::default()];
        self.kriging_weights(std::iter::once(r), &mut w, &mut Vec::new());
        let [w] = w;
        let nk = self.nk;
        let mean = (0..self.model.components)
            .map(|c| {
                w.entries
                    .iter()
                    .map(|&(i, wi)| wi * self.mean[(i * nk, c)])
                    .sum()
            })
            .collect();
        let mut explained = 0.0;
        for &(i, wi) in &w.entries {
            for c in 0..nk {
                let col = self.e_tilde.col_as_slice(i * nk + c);
                let zc = wi * self.a[(0, c)];
                for &(l, wl) in &w.entries {
                    for d in 0..nk {
                        explained += zc * col[l * nk + d] * wl * self.a[(0, d)];
                    }
                }
            }
        }
        explained += self.pending_quadratic(
            w.entries
                .iter()
                .flat_map(|&(i, wi)| (0..nk).map(move |c| (i * nk + c, wi * self.a[(0, c)]))),
        );
        let variance = (self.model.temporal.variance() - explained).max(0.0);
        Ok(PointEstimate {
            mean,
            variance,
            clarity: clarity(variance),
        })
    }

    /// The full state covariance P = R ⊗ P∞ − (I⊗A) Ẽ (I⊗A)ᵀ (n × n). For tests and diagnostics:
    /// it allocates a second matrix of the filter's size. Each block is computed once and mirrored,
    /// so the result is exactly symmetric, as the representation is.
    pub fn covariance(&self) -> Mat<f64> {
        let nk = self.nk;
        let pts = self.grid.points();
        let mut e = self.e_tilde.clone();
        if self.pending_cols > 0 {
            let q = MatRef::from_column_major_slice(&self.pending, e.nrows(), self.pending_cols);
            matmul(e.as_mut(), Accum::Add, q, q.transpose(), 1.0, Par::Seq);
        }
        let n = e.nrows();
        let mut p = Mat::zeros(n, n);
        let a = &self.a;
        for bj in 0..n / nk {
            for bi in bj..n / nk {
                let rho = self.model.spatial.correlation(pts[bi], pts[bj]);
                for r in 0..nk {
                    for c in 0..nk {
                        // (A E_IJ Aᵀ)_rc = Σ_kl A_rk E_IJ,kl A_cl
                        let mut explained = 0.0;
                        for k in 0..nk {
                            for l in 0..nk {
                                explained += a[(r, k)] * e[(bi * nk + k, bj * nk + l)] * a[(c, l)];
                            }
                        }
                        let v = rho * self.ss.p_inf[(r, c)] - explained;
                        p[(bi * nk + r, bj * nk + c)] = v;
                        p[(bj * nk + c, bi * nk + r)] = v;
                    }
                }
            }
        }
        p
    }

    /// max |Ẽ_ij − Ẽ_ji| / max |Ẽ_ij|: the update reads whole columns of Ẽ, so it must stay
    /// symmetric. A diagnostic for tests (O(n²)).
    pub fn stored_asymmetry(&self) -> f64 {
        let e = &self.e_tilde;
        let n = e.nrows();
        let (mut worst, mut scale) = (0.0f64, 0.0f64);
        for j in 0..n {
            for i in j..n {
                worst = worst.max((e[(i, j)] - e[(j, i)]).abs());
                scale = scale.max(e[(i, j)].abs());
            }
        }
        if scale > 0.0 { worst / scale } else { 0.0 }
    }

    /// The posterior covariance of the field values at the grid, N × N.
    pub fn field_covariance(&self) -> Mat<f64> {
        let p = self.covariance();
        let nk = self.nk;
        let big_n = self.grid.len();
        Mat::from_fn(big_n, big_n, |i, j| p[(i * nk, j * nk)])
    }

    fn check_len(&self, len: usize) -> Result<()> {
        if len == self.grid.len() {
            Ok(())
        } else {
            Err(ModelError::WrongLength {
                field: "output map",
                expected: self.grid.len(),
                got: len,
            })
        }
    }

    fn check_component(&self, c: usize) -> Result<()> {
        if c < self.model.components {
            Ok(())
        } else {
            Err(ModelError::OutOfRange {
                field: "component",
                value: c as f64,
                range: "[0, components)",
            })
        }
    }
}

/// The correlation ρ(p_i, p_a) between grid points. A stationary kernel on a regular grid depends
/// only on the index offset, so it is one table of nx·ny values instead of N² exponentials.
struct GridCorrelation {
    regular: Option<RegularTable>,
    spatial: SpatialKernel,
}

struct RegularTable {
    nx: usize,
    ny: usize,
    /// ρ at offset (di, dj): table[dj nx + di].
    table: Vec<f64>,
    /// (ix, iy) of each grid index, to avoid divisions in the hot loops.
    coords: Vec<(usize, usize)>,
}

impl GridCorrelation {
    fn new(grid: &Grid, spatial: &SpatialKernel) -> Self {
        let regular = grid.regular_shape().map(|g| RegularTable {
            nx: g.nx,
            ny: g.ny,
            table: (0..g.ny)
                .flat_map(|dj| {
                    (0..g.nx).map(move |di| {
                        spatial.correlation_at((di as f64 * g.dx).hypot(dj as f64 * g.dy))
                    })
                })
                .collect(),
            coords: (0..g.ny)
                .flat_map(|j| (0..g.nx).map(move |i| (i, j)))
                .collect(),
        });
        GridCorrelation {
            regular,
            spatial: *spatial,
        }
    }

    #[inline]
    fn get(&self, pts: &[[f64; 2]], i: usize, a: usize) -> f64 {
        match &self.regular {
            Some(t) => {
                let (ix, iy) = t.coords[i];
                let (ax, ay) = t.coords[a];
                t.table[iy.abs_diff(ay) * t.nx + ix.abs_diff(ax)]
            }
            None => self.spatial.correlation(pts[i], pts[a]),
        }
    }

    /// out = R w for a sparse weight row w (length N).
    fn times_weights(&self, pts: &[[f64; 2]], w: &Weights, out: &mut [f64]) {
        out.fill(0.0);
        match &self.regular {
            Some(t) => {
                for &(a, wa) in &w.entries {
                    let (ax, ay) = t.coords[a];
                    for iy in 0..t.ny {
                        let row = &t.table[iy.abs_diff(ay) * t.nx..][..t.nx];
                        let dst = &mut out[iy * t.nx..][..t.nx];
                        for (ix, d) in dst.iter_mut().enumerate() {
                            *d += wa * row[ix.abs_diff(ax)];
                        }
                    }
                }
            }
            None => {
                for (i, o) in out.iter_mut().enumerate() {
                    *o = w
                        .entries
                        .iter()
                        .map(|&(a, wa)| wa * self.get(pts, i, a))
                        .sum();
                }
            }
        }
    }
}

/// M ← (I ⊗ B) M for a matrix M with rows in blocks of nk.
fn apply_blockwise(b: &DMatrix<f64>, mut m: MatMut<'_, f64>, nk: usize) {
    if nk == 1 {
        let s = b[(0, 0)];
        if s != 1.0 {
            m *= faer::Scale(s);
        }
        return;
    }
    let mut tmp = [0.0; 3];
    for j in 0..m.ncols() {
        for blk in 0..m.nrows() / nk {
            for (r, t) in tmp.iter_mut().enumerate().take(nk) {
                *t = (0..nk).map(|c| b[(r, c)] * m[(blk * nk + c, j)]).sum();
            }
            for (r, t) in tmp.iter().enumerate().take(nk) {
                m[(blk * nk + r, j)] = *t;
            }
        }
    }
}

/// Cholesky factor of the grid's correlation matrix R (with jitter for smooth kernels).
fn correlation_cholesky(
    grid: &Grid,
    spatial: &SpatialKernel,
) -> Result<faer::linalg::solvers::Llt<f64>> {
    let pts = grid.points();
    let n = pts.len();
    let jitter = if spatial.shape().is_smooth() {
        JITTER_PER_POINT * n as f64
    } else {
        0.0
    };
    let r = Mat::from_fn(n, n, |i, j| {
        spatial.correlation(pts[i], pts[j]) + if i == j { jitter } else { 0.0 }
    });
    r.llt(Side::Lower)
        .map_err(|_| ModelError::NotPositiveDefinite {
            what: "spatial correlation matrix",
        })
}
