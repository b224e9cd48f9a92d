//! The spatiotemporal GP run as a Kalman filter in the field basis (math.md §3; thesis 5.2.3).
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
//! (math.md §3 "predict for free", generalised from the scalar φ² of ν = 1/2 to any ν), an update
//! adds a symmetric rank-m term to Ẽ, and A is folded back into Ẽ whenever it grows
//! ill-conditioned. All field components (wind u, v) share the one covariance; only their means
//! differ.

use std::sync::{Arc, Mutex};

use faer::linalg::matmul::matmul;
use faer::linalg::solvers::Solve;
use faer::reborrow::{Reborrow, ReborrowMut};
use faer::{Accum, Mat, MatMut, MatRef, Par, Side};
use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite, positive};
use crate::model::clarity::{SensingModel, clarity};
use crate::model::grid::{Domain, Grid};
use crate::model::kernel::{SpatialKernel, StateSpace, TemporalKernel};
use crate::model::revisits::{self, Revisits, coefficient_reach};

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

/// How a measurement off the grid is written in terms of the grid values (math.md §3): y = w_rᵀ f_G + e + ε.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Kriging {
    /// w_r = R⁻¹ ρ(G, r) over the whole grid. Needs the Cholesky factor of R (N² doubles).
    Exact,
    /// Kriging from the `neighbours` nearest grid points only: W is sparse, the update reads only
    /// those columns, and the residual variance is a little larger (more cautious).
    Local { neighbours: usize },
}

/// How readings off the grid are assimilated (server/docs/estimator.md, "Honest clarity"). The
/// kriging residual of an off-grid reading is correlated in time with the residuals of every
/// reading near it, so the choice decides whether the reported variance can be trusted.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Assimilation {
    /// Every measured position joins the state, so the filter equals the exact batch GP. Memory
    /// and step cost grow with the number of distinct positions measured: for bounded missions.
    Exact,
    /// Reported variance is never below the exact posterior's, at any grid point or point query.
    #[default]
    Conservative,
    /// Kriging residuals treated as white in time: over-confident off the grid (the reported
    /// variance is below the exact one wherever readings were off the grid). Kept for comparison.
    White,
}

impl Assimilation {
    pub const ALL: [Assimilation; 3] = [
        Assimilation::Exact,
        Assimilation::Conservative,
        Assimilation::White,
    ];

    /// The wire name: `exact`, `conservative` or `white`.
    pub fn name(self) -> &'static str {
        match self {
            Assimilation::Exact => "exact",
            Assimilation::Conservative => "conservative",
            Assimilation::White => "white",
        }
    }
}

/// A name that is none of [`Assimilation::ALL`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown assimilation '{name}' (exact, conservative or white)")]
pub struct UnknownAssimilation {
    pub name: String,
}

impl std::str::FromStr for Assimilation {
    type Err = UnknownAssimilation;
    fn from_str(s: &str) -> std::result::Result<Self, UnknownAssimilation> {
        Assimilation::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| UnknownAssimilation { name: s.into() })
    }
}

impl Kriging {
    /// The kriging to use with a spatial kernel: local with 16 neighbours for Matérn-1/2, whose
    /// correlations are screened by the nearest grid points so that the local residual is
    /// uncorrelated with the far grid to about 1e-5, and exact for the smooth kernels, whose
    /// local residual leaks enough correlation to the far grid to make the filter over-confident
    /// by up to 0.1 % (server/docs/estimator.md).
    pub fn for_spatial(spatial: &SpatialKernel) -> Kriging {
        if spatial.shape().is_smooth() {
            Kriging::Exact
        } else {
            Kriging::Local { neighbours: 16 }
        }
    }
}

/// Everything besides the field model that decides how the filter runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EstimatorConfig {
    pub assimilation: Assimilation,
    pub kriging: Kriging,
    /// Largest number of bytes the filter's dense matrices may take.
    pub memory_budget: u64,
    /// Parallelism of the dense O(N²) work.
    pub parallelism: Par,
}

impl EstimatorConfig {
    /// The default configuration for a field model and an assimilation, with the kriging its
    /// spatial kernel needs ([`Kriging::for_spatial`]).
    pub fn for_model(model: &FieldModel, assimilation: Assimilation) -> Self {
        EstimatorConfig {
            assimilation,
            kriging: Kriging::for_spatial(&model.spatial),
            ..EstimatorConfig::default()
        }
    }
}

/// 2 GiB: the default memory budget of one mission's filter.
pub const DEFAULT_MEMORY_BUDGET: u64 = 2 << 30;

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            assimilation: Assimilation::default(),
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

/// The bytes a filter holds that grow with its grid, before any reading: what each copy of it
/// holds on its own, and what the filter and all its copies share. The memory budgets are checked
/// against [`FilterBytes::total`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct FilterBytes {
    /// Each copy's own: Ẽ, (N n_k)²; the pending low-rank columns, N n_k × [`PENDING_RANK`]; with
    /// conservative assimilation the clones' covariance with the state, N n_k × `MAX_CLONES`, and
    /// their own, `MAX_CLONES`² (with exact kriging also their correlations with the grid,
    /// N × `MAX_CLONES`); with exact assimilation the factor of its node set, N² to start with.
    /// (Left out: the revisits' memory of dropped readings, which grows with the readings, and
    /// what does not grow with N beyond a few kB.)
    pub per_copy: u128,
    /// Shared by the filter and its copies: exact kriging's Cholesky factor of R, N².
    pub shared: u128,
}

impl FilterBytes {
    /// One filter over `points` grid points.
    pub fn of(points: usize, model: &FieldModel, config: &EstimatorConfig) -> Self {
        let n = points as u128;
        Self::over(n * n, n, 1, model, config)
    }

    /// `filters` filters over node sets (tiles) together, given Σ N² and Σ N over the sets:
    /// every term is a multiple of N², of N or of one, so the sums are all it needs.
    pub fn over(
        squares: u128,
        points: u128,
        filters: u128,
        model: &FieldModel,
        config: &EstimatorConfig,
    ) -> Self {
        let nk = model.temporal.order() as u128;
        let clones = MAX_CLONES as u128;
        let mut per_copy = 8 * (nk * nk * squares + nk * PENDING_RANK as u128 * points);
        match config.assimilation {
            Assimilation::Exact => per_copy += 8 * squares,
            Assimilation::Conservative => {
                per_copy += 8 * (nk * clones * points + clones * clones * filters);
                if config.kriging == Kriging::Exact {
                    per_copy += 8 * clones * points;
                }
            }
            Assimilation::White => {}
        }
        let shared = if config.kriging == Kriging::Exact {
            8 * squares
        } else {
            0
        };
        Self { per_copy, shared }
    }

    /// The filter held in `copies` copies (the live one among them).
    pub fn total(self, copies: u64) -> u128 {
        u128::from(copies) * self.per_copy + self.shared
    }
}

/// Filters over separate node sets (tiles) together.
impl std::iter::Sum for FilterBytes {
    fn sum<I: Iterator<Item = Self>>(iter: I) -> Self {
        iter.fold(Self::default(), |a, b| Self {
            per_copy: a.per_copy + b.per_copy,
            shared: a.shared + b.shared,
        })
    }
}

/// A filter at `filter_time` can step to `t`: finite and not before it.
pub(crate) fn check_time(t: f64, filter_time: f64) -> Result<()> {
    finite("time", t)?;
    if t < filter_time {
        return Err(ModelError::InThePast {
            time: t,
            filter_time,
        });
    }
    Ok(())
}

/// Every measurement of a batch lies in `domain` and has `components` finite values.
pub(crate) fn check_batch(domain: &Domain, components: usize, batch: &[Measurement]) -> Result<()> {
    for m in batch {
        domain.check("measurement.position", m.position)?;
        if m.values.len() != components {
            return Err(ModelError::WrongLength {
                field: "measurement.values",
                expected: components,
                got: m.values.len(),
            });
        }
        for v in &m.values {
            finite("measurement.values", *v)?;
        }
    }
    Ok(())
}

/// A kriging weight row w_r, sparse: (grid index, weight).
#[derive(Debug, Clone, Default)]
struct Weights {
    entries: Vec<(usize, f64)>,
}

/// A pool of unused Ẽ buffers ([`Estimator`]'s `spare`), at most [`SPARE_BUFFERS`].
#[derive(Clone, Default)]
pub(crate) struct SpareBuffers(Arc<Mutex<Vec<Mat<f64>>>>);

/// Spare buffers a pool keeps: the dense filter's fixed-lag buffer frees one version of Ẽ every
/// few steps and needs one; more would hold memory the sharing saved.
const SPARE_BUFFERS: usize = 2;

impl SpareBuffers {
    /// A buffer of n × n, if the pool has one.
    fn take(&self, n: usize) -> Option<Mat<f64>> {
        let mut pool = self.0.lock().ok()?;
        let i = pool.iter().position(|m| m.nrows() == n && m.ncols() == n)?;
        Some(pool.swap_remove(i))
    }

    /// Keeps `m` if the pool has room.
    fn give(&self, m: Mat<f64>) {
        if let Ok(mut pool) = self.0.lock()
            && pool.len() < SPARE_BUFFERS
        {
            pool.push(m);
        }
    }
}

/// Fold A into Ẽ when κ(A) = ‖A‖‖A⁻¹‖ or ‖A⁻¹‖ (Frobenius) exceeds this, so that Ẽ holds E to a
/// factor of at most about 10³ and an update loses at most three digits to the scaling.
const FOLD_CONDITION: f64 = 1e3;

/// Jitter added to the diagonal of R, times N, for smooth spatial kernels (math.md §3).
const JITTER_PER_POINT: f64 = 1e-10;

/// Columns of pending rank-m updates collected before they are added to Ẽ in one pass.
pub const PENDING_RANK: usize = 80;

/// Conservative assimilation: the variance of each reading's innovation η (its kriging residual
/// less what the residuals of the nearest earlier readings predict) is multiplied by this, to
/// cover the correlations in time that the clones do not capture (server/docs/estimator.md). A
/// smooth spatial kernel leaves more of them (a residual along a path is predictable from farther
/// back), so it gets the larger factor: with 2 the property test found a squared-exponential case
/// 0.24 % over-confident.
pub fn innovation_inflation(spatial: &SpatialKernel) -> f64 {
    if spatial.shape().is_smooth() {
        3.0
    } else {
        2.0
    }
}

/// A step whose posterior variance would fall below −this·σ² anywhere is refused: rounding in a
/// positive semi-definite update stays many orders of magnitude below it.
const NEGATIVE_VARIANCE_TOLERANCE: f64 = 1e-9;

/// A clone whose residual correlation is below this (a reading on or next to a grid point)
/// carries nothing to condition on.
const CLONE_MIN_CORRELATION: f64 = 1e-12;

/// Revisits: a conditioning clone whose regression coefficient is below this is left out of a
/// reading's innovation correlation with a remembered reading.
const NEGLIGIBLE_REGRESSION: f64 = 0.05;

/// Conservative assimilation: how many of the nearest clones a reading's residual is conditioned on.
const CONDITIONING_SET: usize = 4;

/// Conservative assimilation: most residual clones kept (the readings of the latest batches).
pub const MAX_CLONES: usize = 32;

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
    /// Ẽ, n × n with n = N n_k, kept fully symmetric so any column is contiguous. Shared with the
    /// copies taken since it last changed and copied on write (`e_tilde_mut`): the prediction and
    /// an update that only adds pending columns leave it alone, so a kept copy of a filter (or of a
    /// tile) that has not flushed since costs none of its N² memory.
    e_tilde: Arc<Mat<f64>>,
    /// Versions of Ẽ the copies no longer hold, shared by a filter, its copies (and a tiled
    /// filter's tiles), for the next copy on write to reuse: copying into a buffer already
    /// touched costs a memcpy, a fresh one also its page faults (about as much again).
    spare: SpareBuffers,
    /// Rank-m updates not yet added to Ẽ: the true Ẽ is `e_tilde + Q Qᵀ` with Q = `pending`
    /// (n × pending_cols, column-major). Adding them in one pass every few steps reads and writes the
    /// N² matrix once per PENDING_RANK columns instead of once per step; the update is memory-bound,
    /// so this divides its main cost by about PENDING_RANK / m.
    pending: Vec<f64>,
    pending_cols: usize,
    /// The n_k × n_k diagonal blocks of Ẽ + Q Qᵀ, node by node (column-major within a block):
    /// kept up to date so that the clarity map and the positivity check read N blocks instead of
    /// the pending columns.
    diagonal: Vec<f64>,
    /// A and A⁻¹ (n_k × n_k).
    a: DMatrix<f64>,
    /// √diag(P∞): the natural scale of each temporal state component.
    state_scale: Vec<f64>,
    a_inv: DMatrix<f64>,
    /// Posterior mean of the state, n × components.
    mean: Mat<f64>,
    /// Cholesky factor of R, for exact kriging (fixed per mission: shared by copies).
    chol_r: Option<Arc<faer::linalg::solvers::Llt<f64>>>,
    /// R between grid points (fixed per mission: shared by copies).
    grid_corr: Arc<GridCorrelation>,
    /// Kriging residuals of recent readings, kept as state (conservative assimilation only).
    clones: ClonePool,
    /// Exact assimilation only: every node of the state (the grid points, then each measured
    /// position), the lower Cholesky factor of their correlation matrix R_X, and where each
    /// measured position sits.
    exact: Option<ExactNodes>,
    /// The conditioning of every reading, when asked for ([`Estimator::record_conditioning`]).
    log: Option<ConditioningLog>,
    scratch: Scratch,
}

/// The kriging residual z = f(t_j, r_j) − w_jᵀ f_G(t_j) of an earlier reading, a fixed random
/// variable kept in the state so that a later reading near it can be conditioned on it.
#[derive(Debug, Clone)]
struct ResidualClone {
    position: [f64; 2],
    /// Shared with the revisits once the clone is dropped.
    weights: Arc<Weights>,
    time: f64,
    /// The clones its residual was regressed on, η_j = z_j − Σ a_ji z_i: kept so that a later
    /// reading's correlation with its innovation can be computed once both clones are gone.
    regressors: Arc<[Regressor]>,
    /// Prior residual correlation c(r_j, r_j) (the residual variance over σ²).
    self_corr: f64,
    /// Var η_j/σ²: the prior variance of its innovation, before inflation.
    innovation: f64,
    /// ρ(G, r_j) with exact kriging (empty otherwise): the clone's correlations with every node,
    /// kept so that a residual correlation with it costs a dot product instead of N kernel calls.
    rho: Vec<f64>,
    /// Its reading's index in the conditioning log, when one is kept.
    logged: Option<usize>,
}

/// One term a_ji z_i of a reading's regression on the clones (a clone's position, time and kriging
/// weights are all its residual's prior correlations need).
#[derive(Debug, Clone)]
struct Regressor {
    position: [f64; 2],
    time: f64,
    weights: Arc<Weights>,
    coefficient: f64,
}

/// One term α e(t, r) of an innovation written out over residuals: the reading itself (α = 1) or
/// one of the clones it was regressed on (α = −a).
struct InnovationTerm<'a> {
    coefficient: f64,
    position: [f64; 2],
    time: f64,
    weights: &'a Weights,
    /// ρ(G, r) with exact kriging, when at hand (empty otherwise).
    rho: &'a [f64],
}

/// What the revisits keep of a reading whose clone is dropped, besides its place and time: enough
/// to compute a later reading's correlation with its innovation.
#[derive(Debug, Clone)]
struct DroppedReading {
    weights: Arc<Weights>,
    regressors: Arc<[Regressor]>,
}

/// Every reading a conservative filter assimilated since [`Estimator::record_conditioning`], with
/// the clones (earlier readings) its residual was regressed on: the Vecchia structure that
/// [`Estimator::conditioning_certificate`] checks.
#[derive(Debug, Clone, Default)]
struct ConditioningLog {
    readings: Vec<LoggedReading>,
    batches: usize,
}

#[derive(Debug, Clone)]
struct LoggedReading {
    batch: usize,
    time: f64,
    position: [f64; 2],
    weights: Weights,
    rho: Vec<f64>,
    /// (index in the log, regression coefficient a_bj).
    parents: Vec<(usize, f64)>,
    /// The inflation κ_b of its innovation variance.
    kappa: f64,
}

/// What [`Estimator::conditioning_certificate`] found (server/docs/estimator.md, "When the
/// default is provably conservative").
#[derive(Debug, Clone, PartialEq)]
pub struct ConditioningCertificate {
    /// Readings checked.
    pub readings: usize,
    /// The base inflation κ of the innovation variances ([`innovation_inflation`]); a reading that
    /// repeats dropped ones had a larger κ_b, which the certificate uses.
    pub kappa: f64,
    /// ν: the largest eigenvalue of D^{-1/2} S_× D^{-1/2} (power iteration: a lower estimate).
    pub nu: f64,
    /// The Gershgorin bound on ν: the largest absolute row sum.
    pub row_sum: f64,
    /// Whether diag(κ_b − 1) − D^{-1/2} S_× D^{-1/2} has a Cholesky factor (so the filter's
    /// reported covariance dominates the exact posterior's on these readings).
    pub certified: bool,
}

/// The node set X = G ∪ {measured positions} of the exact assimilation.
#[derive(Clone)]
struct ExactNodes {
    positions: Vec<[f64; 2]>,
    chol: DMatrix<f64>,
    index: std::collections::HashMap<[u64; 2], usize>,
    jitter: f64,
    /// Rows and columns Ẽ has room for.
    capacity: usize,
}

impl ExactNodes {
    fn key(r: [f64; 2]) -> [u64; 2] {
        [r[0].to_bits(), r[1].to_bits()]
    }

    /// w = R_X⁻¹ ρ(X, r) and l = L⁻¹ ρ(X, r).
    fn weights(&self, spatial: &SpatialKernel, r: [f64; 2]) -> (DVector<f64>, DVector<f64>) {
        let rho = DVector::from_iterator(
            self.positions.len(),
            self.positions.iter().map(|p| spatial.correlation(*p, r)),
        );
        let l = self
            .chol
            .solve_lower_triangular(&rho)
            .expect("the factor's diagonal is positive");
        let w = self
            .chol
            .tr_solve_lower_triangular(&l)
            .expect("the factor's diagonal is positive");
        (w, l)
    }
}

/// What a conservative update computed about its batch's residuals, for rolling the clones.
struct BatchCorrelations<'a> {
    /// The readings' columns ρ(G, r_b), one after another, with exact kriging.
    rho: Option<&'a [f64]>,
    /// Each reading's clones and regression coefficients.
    cond: &'a [Vec<(usize, f64)>],
    /// Each reading's time-weighted residual correlation with every clone.
    rc: &'a [Vec<f64>],
    /// The readings' residual correlations with each other.
    cbb: &'a DMatrix<f64>,
    /// Each reading's Var η_b/σ², before inflation.
    innovation: &'a [f64],
}

/// One batch's readings as an update sees them.
#[derive(Clone, Copy)]
struct Readings<'a> {
    batch: &'a [Measurement],
    /// Each reading's kriging weights.
    weights: &'a [Weights],
    /// The readings' columns ρ(G, r_b), one after another, with exact kriging off the nodes.
    rho: Option<&'a [f64]>,
    /// Exact assimilation: every reading is on a node.
    on_nodes: bool,
    /// h̃ = H A, the field read-out of the accumulated transform.
    h_tilde: &'a [f64],
}

/// How a batch's residuals are conditioned on the clones (conservative assimilation; empty
/// otherwise).
struct BatchConditioning {
    /// Each reading's time-weighted residual correlation with every clone.
    rc: Vec<Vec<f64>>,
    /// Each reading's clones and regression coefficients.
    cond: Vec<Vec<(usize, f64)>>,
    /// The innovations' covariance V_η and the readings' residual correlations with each other.
    innovations: Option<(DMatrix<f64>, DMatrix<f64>)>,
    /// Each reading's inflation κ_b of its innovation variance.
    kappas: Vec<f64>,
    /// Each reading's Var η_b/σ², before inflation.
    innovation: Vec<f64>,
}

/// A new clone as a column of L_new over [z; η] (sparse: (row, coefficient)), with the clone.
type CloneColumn = (Vec<(usize, f64)>, ResidualClone);

/// The clones and their joint posterior with the grid state.
#[derive(Default, Clone)]
struct ClonePool {
    members: Vec<ResidualClone>,
    /// P̃_gz, n × K column-major: Cov(g, z) = (I⊗A) P̃_gz, so prediction leaves it alone.
    cross: Vec<f64>,
    /// Cov(z), K × K.
    cov: DMatrix<f64>,
    /// The clones' prior correlations k_T(t_j − t_j')/σ² · c(r_j, r_j'), K × K (fixed once a
    /// clone exists, so computed once).
    corr: DMatrix<f64>,
    /// Posterior mean of each clone, K × components.
    mean: DMatrix<f64>,
    /// The readings whose clones were dropped (conservative assimilation only).
    revisits: Option<Revisits<DroppedReading>>,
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

/// A copy of the filter, as the server's fixed-lag buffer keeps them (server/docs/estimator.md,
/// "Late readings"): the mission's fixed matrices (R's factor, the correlation table) are shared,
/// the scratch buffers start empty, and `clone_from` reuses the target's buffers, so refreshing a
/// kept copy allocates nothing.
impl Clone for Estimator {
    fn clone(&self) -> Self {
        let mut copy = Estimator {
            grid: self.grid.clone(),
            model: self.model,
            config: self.config,
            ss: self.ss.clone(),
            nk: self.nk,
            time: self.time,
            e_tilde: Arc::new(Mat::zeros(0, 0)),
            spare: self.spare.clone(),
            pending: Vec::new(),
            pending_cols: 0,
            diagonal: Vec::new(),
            a: DMatrix::zeros(0, 0),
            state_scale: Vec::new(),
            a_inv: DMatrix::zeros(0, 0),
            mean: Mat::zeros(0, 0),
            chol_r: self.chol_r.clone(),
            grid_corr: self.grid_corr.clone(),
            clones: ClonePool::default(),
            exact: None,
            log: None,
            scratch: Scratch::default(),
        };
        copy.clone_from(self);
        copy
    }

    fn clone_from(&mut self, source: &Self) {
        // Every field named, so that a new one cannot be forgotten here.
        let Estimator {
            grid,
            model,
            config,
            ss,
            nk,
            time,
            e_tilde,
            spare,
            pending,
            pending_cols,
            diagonal,
            a,
            state_scale,
            a_inv,
            mean,
            chol_r,
            grid_corr,
            clones,
            exact,
            log,
            scratch: _,
        } = source;
        self.grid.clone_from(grid);
        self.model = *model;
        self.config = *config;
        self.ss.clone_from(ss);
        self.nk = *nk;
        self.time = *time;
        self.spare.clone_from(spare);
        let old = std::mem::replace(&mut self.e_tilde, e_tilde.clone());
        if let Ok(m) = Arc::try_unwrap(old) {
            self.spare.give(m);
        }
        self.pending.clone_from(pending);
        self.pending_cols = *pending_cols;
        self.diagonal.clone_from(diagonal);
        self.a.clone_from(a);
        self.state_scale.clone_from(state_scale);
        self.a_inv.clone_from(a_inv);
        copy_mat(&mut self.mean, mean);
        self.chol_r.clone_from(chol_r);
        self.grid_corr.clone_from(grid_corr);
        self.clones.clone_from(clones);
        self.exact.clone_from(exact);
        self.log.clone_from(log);
    }
}

/// `to` becomes a copy of `from`, in place when the shapes agree.
fn copy_mat(to: &mut Mat<f64>, from: &Mat<f64>) {
    if to.nrows() == from.nrows() && to.ncols() == from.ncols() {
        to.copy_from(from);
    } else {
        *to = from.clone();
    }
}

impl Estimator {
    /// A filter at time `t0` in its prior state.
    pub fn new(grid: Grid, model: FieldModel, config: EstimatorConfig, t0: f64) -> Result<Self> {
        Self::with_reach(grid, model, config, t0, None)
    }

    /// [`Estimator::new`], with the revisits' reach (`Estimator::coefficient_reach`) given when it
    /// is known from another filter on a grid of the same spacing, as the tiles' are.
    pub(crate) fn with_reach(
        grid: Grid,
        model: FieldModel,
        config: EstimatorConfig,
        t0: f64,
        reach: Option<f64>,
    ) -> Result<Self> {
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
        let bytes = FilterBytes::of(big_n, &model, &config).total(1);
        if bytes > config.memory_budget as u128 {
            return Err(ModelError::OverMemoryBudget {
                points: big_n as u128,
                states: nk,
                bytes_needed: bytes,
                budget: config.memory_budget,
            });
        }
        let n = big_n * nk;
        let chol_r = match config.kriging {
            Kriging::Exact => Some(Arc::new(correlation_cholesky(&grid, &model.spatial)?)),
            Kriging::Local { .. } => None,
        };
        let ss = model.temporal.state_space();
        let exact = match config.assimilation {
            Assimilation::Exact => {
                let jitter = if model.spatial.shape().is_smooth() {
                    JITTER_PER_POINT * big_n as f64
                } else {
                    0.0
                };
                let pts = grid.points();
                let r = DMatrix::from_fn(big_n, big_n, |i, j| {
                    model.spatial.correlation(pts[i], pts[j]) + if i == j { jitter } else { 0.0 }
                });
                let chol = r.cholesky().ok_or(ModelError::NotPositiveDefinite {
                    what: "spatial correlation matrix",
                })?;
                Some(ExactNodes {
                    positions: pts.to_vec(),
                    chol: chol.unpack(),
                    index: std::collections::HashMap::new(),
                    jitter,
                    capacity: 0,
                })
            }
            _ => None,
        };
        let mut estimator = Estimator {
            state_scale: (0..nk).map(|c| ss.p_inf[(c, c)].sqrt()).collect(),
            ss,
            nk,
            time: t0,
            e_tilde: Arc::new(Mat::zeros(n, n)),
            spare: SpareBuffers::default(),
            pending: Vec::with_capacity(n * PENDING_RANK),
            pending_cols: 0,
            diagonal: vec![0.0; n * nk],
            a: DMatrix::identity(nk, nk),
            a_inv: DMatrix::identity(nk, nk),
            mean: Mat::zeros(n, model.components),
            chol_r,
            grid_corr: Arc::new(GridCorrelation::new(&grid, &model.spatial)),
            clones: ClonePool::default(),
            exact,
            log: None,
            scratch: Scratch::default(),
            grid,
            model,
            config,
        };
        if config.assimilation == Assimilation::Conservative {
            let reach = reach.unwrap_or_else(|| estimator.coefficient_reach());
            estimator.clones.revisits = Some(Revisits::new(reach));
        }
        Ok(estimator)
    }

    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// The revisits' reach (conservative assimilation only).
    pub(crate) fn revisit_reach(&self) -> Option<f64> {
        self.clones.revisits.as_ref().map(Revisits::reach)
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
        let x = self.exact.as_ref().map_or(0, |e| e.chol.len());
        let k = self.clones.cross.len() + self.clones.cov.len();
        (n * n + r + x + k + self.pending.capacity()) * 8
    }

    /// Ẽ to write: copied first if a kept copy shares it, into a spare buffer when there is one.
    fn e_tilde_mut(&mut self) -> &mut Mat<f64> {
        if Arc::get_mut(&mut self.e_tilde).is_none() {
            let n = self.e_tilde.nrows();
            let copy = match self.spare.take(n) {
                Some(mut m) => {
                    m.copy_from(&*self.e_tilde);
                    m
                }
                None => Mat::clone(&self.e_tilde),
            };
            self.e_tilde = Arc::new(copy);
        }
        Arc::make_mut(&mut self.e_tilde)
    }

    /// Gives this filter the spare buffers of `other`: the tiles of one filter share one pool.
    pub(crate) fn share_spare_buffers(&mut self, other: &Estimator) {
        self.spare = other.spare.clone();
    }

    /// Advances the filter to time `t` ≥ its time (math.md §3 predict, in O(N n_k) for the mean and
    /// O(1) for the covariance).
    pub fn predict_to(&mut self, t: f64) -> Result<()> {
        check_time(t, self.time)?;
        self.advance(t);
        self.fold_if_ill_conditioned();
        Ok(())
    }

    /// The prediction itself: A ← Φ A and the mean, to a time `t` ≥ the filter time.
    fn advance(&mut self, t: f64) {
        let dt = t - self.time;
        if dt == 0.0 {
            return;
        }
        let phi = self.ss.transition(dt);
        let phi_inv = self.ss.transition(-dt);
        self.a = &phi * &self.a;
        self.a_inv = &self.a_inv * &phi_inv;
        apply_blockwise(&phi, self.mean.as_mut(), self.nk);
        self.time = t;
    }

    fn fold_if_ill_conditioned(&mut self) {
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
    }

    /// Ẽ ← (I⊗A) Ẽ (I⊗A)ᵀ, A ← I, in place: each n_k × n_k block B_IJ becomes A B_IJ Aᵀ.
    fn fold(&mut self) {
        self.flush();
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        // Unshared first, so that make_mut below borrows only the field (A is read beside it).
        self.e_tilde_mut();
        let e_tilde = Arc::make_mut(&mut self.e_tilde);
        if nk == 1 {
            let s = self.a[(0, 0)] * self.a[(0, 0)];
            for j in 0..n {
                for v in e_tilde.col_as_slice_mut(j) {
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
                            *v = e_tilde[(bi * nk + r, bj * nk + c)];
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
                            e_tilde[(bi * nk + r, bj * nk + c)] = v;
                            e_tilde[(bj * nk + c, bi * nk + r)] = v;
                        }
                    }
                }
            }
        }
        let k = self.clones.members.len();
        if k > 0 {
            let cross = MatMut::from_column_major_slice_mut(&mut self.clones.cross, n, k);
            apply_blockwise(&self.a, cross, nk);
        }
        let a = &self.a;
        for block in self.diagonal.chunks_exact_mut(nk * nk) {
            let b = DMatrix::from_column_slice(nk, nk, block);
            let t = a * b * a.transpose();
            block.copy_from_slice(t.as_slice());
        }
        self.a = DMatrix::identity(nk, nk);
        self.a_inv = DMatrix::identity(nk, nk);
    }

    /// Assimilates m simultaneous measurements taken at time `t` in one update (math.md §3). The
    /// filter is first predicted to `t`; measurements older than the filter time are refused. A
    /// refused batch changes nothing.
    pub fn assimilate(&mut self, t: f64, batch: &[Measurement]) -> Result<()> {
        check_time(t, self.time)?;
        check_batch(self.grid.domain(), self.model.components, batch)?;
        if batch.is_empty() {
            return self.predict_to(t);
        }
        // Exact: new positions join the state before the prediction (adding a node commutes with
        // it); a batch the budget cannot hold is refused here.
        let node_of = match self.exact {
            Some(_) => Some(self.add_nodes(batch)?),
            None => None,
        };
        let (time, a, a_inv, mean) = (
            self.time,
            self.a.clone(),
            self.a_inv.clone(),
            self.mean.clone(),
        );
        self.advance(t);
        if let Err(e) = self.update(batch, node_of.as_deref()) {
            // Undo the prediction too: a refused batch leaves the filter as it was.
            (self.time, self.a, self.a_inv, self.mean) = (time, a, a_inv, mean);
            return Err(e);
        }
        self.fold_if_ill_conditioned();
        Ok(())
    }

    /// One batch update at the filter time. `node_of`: exact assimilation, every reading on the
    /// node of that index. On error nothing of the covariance, mean or clones has changed.
    fn update(&mut self, batch: &[Measurement], node_of: Option<&[usize]>) -> Result<()> {
        let m = batch.len();
        let n = self.e_tilde.nrows();
        let par = self.config.parallelism;

        let mut scratch = std::mem::take(&mut self.scratch);
        self.reading_weights(batch, node_of, &mut scratch);
        // h̃ = H A: the field read-out of the accumulated transform (H = e₀ᵀ for every Matérn).
        let h_tilde: Vec<f64> = (0..self.nk).map(|c| self.a[(0, c)]).collect();
        let readings = Readings {
            batch,
            weights: &scratch.weights[..m],
            rho: (!scratch.rho.is_empty()).then_some(&scratch.rho[..]),
            on_nodes: node_of.is_some(),
            h_tilde: &h_tilde,
        };

        let BatchConditioning {
            rc,
            cond,
            innovations,
            kappas,
            innovation,
        } = self.condition_batch(&readings);
        let v_eta = innovations.as_ref().map(|(v, _)| v);
        let uz = self.clone_reading_covariance(&readings, &cond);

        self.explained_times_readout(&readings, &mut scratch.u, &mut scratch.z);
        self.subtract_clone_share(&cond, &mut scratch.u);
        self.prior_minus_explained(&readings, &mut scratch.u, &mut scratch.rho_col);

        let chol = self.innovation_factor(&readings, &cond, &uz, v_eta, &scratch.u)?;
        let innov = self.innovation(&readings, &cond);
        let x = chol.solve(&innov);

        self.update_factor(&chol, &scratch.u, &mut scratch.z);
        if let Err(e) = self.check_posterior_variance(&h_tilde, &scratch.z) {
            self.scratch = scratch;
            return Err(e);
        }
        self.add_to_diagonal(&scratch.z);

        // Mean: μ += U S⁻¹ (y − H_y μ).
        let nc = self.model.components;
        let xm = MatRef::from_column_major_slice(x.as_slice(), m, nc);
        let u = MatRef::from_column_major_slice(&scratch.u, n, m);
        matmul(self.mean.as_mut(), Accum::Add, u, xm, 1.0, par);
        self.log_readings(&readings, &cond, &kappas);
        if let Some((v_eta, cbb)) = &innovations {
            let context = BatchCorrelations {
                cond: &cond,
                rc: &rc,
                cbb,
                rho: readings.rho,
                innovation: &innovation,
            };
            self.roll_clones(
                batch,
                readings.weights,
                &context,
                &uz,
                v_eta,
                &chol,
                &x,
                &scratch.z,
            );
        }
        // The pending block never outgrows the PENDING_RANK columns reserved for it (what the
        // memory budget counts, FilterBytes) unless one batch alone has more: flush before it would.
        if self.pending_cols > 0 && self.pending_cols + m > PENDING_RANK {
            self.flush();
        }
        self.pending.extend_from_slice(&scratch.z);
        self.pending_cols += m;
        if self.pending_cols >= PENDING_RANK {
            self.flush();
        }

        self.scratch = scratch;
        Ok(())
    }

    /// The kriging weights of each reading into `scratch.weights` (e_i for a reading on node i of
    /// the exact assimilation, else per the config, math.md §3), and with exact kriging off the
    /// nodes each reading's column ρ(G, r_b) into `scratch.rho` (left empty otherwise).
    fn reading_weights(
        &self,
        batch: &[Measurement],
        node_of: Option<&[usize]>,
        scratch: &mut Scratch,
    ) {
        let m = batch.len();
        scratch.weights.resize_with(m, Weights::default);
        match node_of {
            Some(index) => {
                for (w, &i) in scratch.weights[..m].iter_mut().zip(index) {
                    w.entries.clear();
                    w.entries.push((i, 1.0));
                }
            }
            None => self.kriging_weights(
                batch.iter().map(|b| b.position),
                &mut scratch.weights[..m],
                &mut scratch.neighbours,
            ),
        }
        let pts = self.grid.points();
        scratch.rho.clear();
        if self.chol_r.is_some() && node_of.is_none() {
            for meas in batch {
                let r = meas.position;
                scratch
                    .rho
                    .extend(pts.iter().map(|p| self.model.spatial.correlation(*p, r)));
            }
        }
    }

    /// Conservative: each reading's residual is written e_b = a_b z_j + η_b, with z_j the
    /// residual of the nearest earlier reading kept as state (server/docs/estimator.md). Computes
    /// each reading's residual correlations with the clones, the clones it is regressed on and
    /// the innovations' covariance; the other assimilations condition on nothing.
    fn condition_batch(&self, readings: &Readings<'_>) -> BatchConditioning {
        let Readings {
            batch,
            weights,
            rho: rho_gr,
            ..
        } = *readings;
        let m = batch.len();
        let big_n = self.grid.len();
        let conservative = self.config.assimilation == Assimilation::Conservative;
        let rc: Vec<Vec<f64>> = if conservative {
            batch
                .iter()
                .zip(weights)
                .enumerate()
                .map(|(b, (meas, w))| {
                    self.clone_correlations(meas.position, w, column(rho_gr, b, big_n))
                })
                .collect()
        } else {
            Vec::new()
        };
        let cond: Vec<Vec<(usize, f64)>> = if conservative {
            batch
                .iter()
                .zip(&rc)
                .map(|(meas, c)| self.condition_on_clones(meas.position, c))
                .collect()
        } else {
            vec![Vec::new(); m]
        };
        let (mut kappas, mut innovation) = (Vec::new(), Vec::new());
        let innovations = conservative.then(|| {
            let (mut v, cbb) = self.innovation_covariance(batch, weights, &cond, &rc, rho_gr);
            let s2 = self.model.temporal.variance();
            innovation = (0..m).map(|b| v[(b, b)] / s2).collect();
            kappas = self.inflations(readings, &cond, &innovation);
            for (b, kappa) in kappas.iter().enumerate() {
                v[(b, b)] *= kappa;
            }
            (v, cbb)
        });
        BatchConditioning {
            rc,
            cond,
            innovations,
            kappas,
            innovation,
        }
    }

    /// U_z = Cov(z, y), K × m: the clones' covariance with each reading, through the grid
    /// (P̃_gz read out by w_b ⊗ h̃) and through the clones the reading is regressed on.
    fn clone_reading_covariance(
        &self,
        readings: &Readings<'_>,
        cond: &[Vec<(usize, f64)>],
    ) -> DMatrix<f64> {
        let (nk, n) = (self.nk, self.e_tilde.nrows());
        let weights = readings.weights;
        let kc = self.clones.members.len();
        DMatrix::<f64>::from_fn(kc, weights.len(), |k, b| {
            let col = &self.clones.cross[k * n..(k + 1) * n];
            let mut v = field_at(&weights[b], readings.h_tilde, col, nk);
            for &(j, a) in &cond[b] {
                v += a * self.clones.cov[(k, j)];
            }
            v
        })
    }

    /// M = (Ẽ + Q Qᵀ) Z with Z = W ⊗ h̃ᵀ (n × m), into `u`: the explained covariance of the
    /// state with each reading before the transform by A. Sparse kriging rows gather columns of
    /// Ẽ; dense ones take one product through `z`.
    fn explained_times_readout(&self, readings: &Readings<'_>, u: &mut Vec<f64>, z: &mut Vec<f64>) {
        let (weights, h_tilde) = (readings.weights, readings.h_tilde);
        let m = weights.len();
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        let par = self.config.parallelism;
        // M = Ẽ Z with Z = W ⊗ h̃ᵀ (n × m).
        u.clear();
        u.resize(n * m, 0.0);
        let sparse = weights.iter().all(|w| w.entries.len() <= SPARSE_ROW_LIMIT);
        if sparse {
            for (j, w) in weights.iter().enumerate() {
                let out = &mut u[j * n..(j + 1) * n];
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
            z.clear();
            z.resize(n * m, 0.0);
            for (j, w) in weights.iter().enumerate() {
                for &(i, wi) in &w.entries {
                    for (c, hc) in h_tilde.iter().enumerate() {
                        z[j * n + i * nk + c] = wi * hc;
                    }
                }
            }
            let z = MatRef::from_column_major_slice(z, n, m);
            let out = MatMut::from_column_major_slice_mut(u, n, m);
            matmul(out, Accum::Replace, self.e_tilde.as_ref(), z, 1.0, par);
        }
        // The pending part: M += Q (Qᵀ Z).
        if self.pending_cols > 0 {
            let r = self.pending_cols;
            let q = MatRef::from_column_major_slice(&self.pending, n, r);
            let qtz = Mat::<f64>::from_fn(r, m, |c, j| {
                let col = q.col(c).try_as_col_major().expect("contiguous");
                field_at(&weights[j], h_tilde, col.as_slice(), nk)
            });
            let out = MatMut::from_column_major_slice_mut(u, n, m);
            matmul(out, Accum::Add, q, qtz.as_ref(), 1.0, par);
        }
    }

    /// The clones' share of U: P_gz a_b = (I⊗A) P̃_gz a_b, subtracted from M before the transform.
    fn subtract_clone_share(&self, cond: &[Vec<(usize, f64)>], u: &mut [f64]) {
        let n = self.e_tilde.nrows();
        for (b, c) in cond.iter().enumerate() {
            for &(j, a) in c {
                let src = &self.clones.cross[j * n..(j + 1) * n];
                for (o, x) in u[b * n..(b + 1) * n].iter_mut().zip(src) {
                    *o -= a * x;
                }
            }
        }
    }

    /// U = P Hᵀ = (R Wᵀ) ⊗ (P∞ Hᵀ) − (I⊗A) M, in place of M in `u` (server/docs/estimator.md,
    /// "How a step is computed"). Exact kriging has R w_r = ρ(G, r); local weights need the
    /// product with R itself, which on a regular grid is a table look-up. `prior` is the buffer
    /// for one column of R Wᵀ.
    fn prior_minus_explained(&self, readings: &Readings<'_>, u: &mut [f64], prior: &mut Vec<f64>) {
        let (weights, rho_gr) = (readings.weights, readings.rho);
        let m = weights.len();
        let nk = self.nk;
        let big_n = self.grid.len();
        let n = self.e_tilde.nrows();
        let nodes = n / nk;
        let pts = self.grid.points();
        let mut u = MatMut::from_column_major_slice_mut(u, n, m);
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
            prior.resize(nodes, 0.0);
            match (&self.exact, rho_gr) {
                (Some(ex), _) => {
                    let r = ex.positions[w.entries[0].0];
                    for (p, x) in prior.iter_mut().zip(&ex.positions) {
                        *p = self.model.spatial.correlation(*x, r);
                    }
                }
                (None, Some(rho_gr)) if self.is_exact(w) => {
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

    /// The Cholesky factor L of the innovation covariance S = H_y U + V (m × m), with
    /// V = σ_m² I + σ² Cov(residuals) (math.md §3, thesis 5.37c): the innovations' covariance
    /// `v_eta` when conservative, none on the nodes of the exact assimilation, else the full
    /// covariance of the kriging residuals. S is symmetrised; one not positive definite refuses
    /// the step.
    fn innovation_factor(
        &self,
        readings: &Readings<'_>,
        cond: &[Vec<(usize, f64)>],
        uz: &DMatrix<f64>,
        v_eta: Option<&DMatrix<f64>>,
        u: &[f64],
    ) -> Result<nalgebra::Cholesky<f64, nalgebra::Dyn>> {
        let Readings {
            batch,
            weights,
            rho: rho_gr,
            on_nodes,
            ..
        } = *readings;
        let m = batch.len();
        let (nk, n, big_n) = (self.nk, self.e_tilde.nrows(), self.grid.len());
        let s2 = self.model.temporal.variance();
        // S = H_y U + V (m × m), with V = σ_m² I + σ² Cov(residuals) (math.md §3, thesis 5.37c).
        let u = MatRef::from_column_major_slice(u, n, m);
        let mut s = DMatrix::<f64>::zeros(m, m);
        for k in 0..m {
            for j in 0..m {
                let mut hu: f64 = weights[k]
                    .entries
                    .iter()
                    .map(|&(i, w)| w * u[(i * nk, j)])
                    .sum();
                for &(jc, a) in &cond[k] {
                    hu += a * uz[(jc, j)];
                }
                s[(k, j)] = hu;
            }
        }
        let noise = self.model.noise_std * self.model.noise_std;
        for k in 0..m {
            for j in 0..=k {
                let mut v = match v_eta {
                    // Exact: every reading is on a node, so nothing is left to a residual.
                    _ if on_nodes => 0.0,
                    Some(v_eta) => v_eta[(k, j)],
                    None => {
                        s2 * self.residual_correlation(
                            (batch[k].position, &weights[k]),
                            (batch[j].position, &weights[j]),
                            (column(rho_gr, k, big_n), column(rho_gr, j, big_n)),
                        )
                    }
                };
                if k == j {
                    // A residual variance is ≥ 0; rounding must not make it negative.
                    v = v.max(0.0);
                }
                let sym = 0.5 * (s[(k, j)] + s[(j, k)]) + v + if k == j { noise } else { 0.0 };
                s[(k, j)] = sym;
                s[(j, k)] = sym;
            }
        }
        s.cholesky().ok_or(ModelError::NotPositiveDefinite {
            what: "innovation covariance",
        })
    }

    /// The innovation y − H_y μ (m × components): each reading less its prediction from the
    /// grid mean and the means of the clones it is regressed on (math.md §3).
    fn innovation(&self, readings: &Readings<'_>, cond: &[Vec<(usize, f64)>]) -> DMatrix<f64> {
        let (batch, weights) = (readings.batch, readings.weights);
        let (nk, nc) = (self.nk, self.model.components);
        let mut innov = DMatrix::<f64>::zeros(batch.len(), nc);
        for (k, meas) in batch.iter().enumerate() {
            for c in 0..nc {
                let mut pred: f64 = weights[k]
                    .entries
                    .iter()
                    .map(|&(i, w)| w * self.mean[(i * nk, c)])
                    .sum();
                for &(jc, a) in &cond[k] {
                    pred += a * self.clones.mean[(jc, c)];
                }
                innov[(k, c)] = meas.values[c] - pred;
            }
        }
        innov
    }

    /// G = (I⊗A⁻¹) U L⁻ᵀ, S = L Lᵀ, into `g`: the update is Ẽ += G Gᵀ, a symmetric rank-m term
    /// (server/docs/estimator.md, "How a step is computed").
    fn update_factor(
        &self,
        chol: &nalgebra::Cholesky<f64, nalgebra::Dyn>,
        u: &[f64],
        g: &mut Vec<f64>,
    ) {
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        let l = chol.l();
        let m = l.nrows();
        g.clear();
        g.extend_from_slice(u);
        let mut g = MatMut::from_column_major_slice_mut(g, n, m);
        apply_blockwise(&self.a_inv, g.rb_mut(), nk);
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
    }

    /// A covariance that would stop being positive semi-definite is refused before anything
    /// changes: the filter keeps its last good state and never reports a variance below zero
    /// (server/docs/estimator.md, "A failed covariance is an error"). Checks every grid point's
    /// variance after the update Ẽ += G Gᵀ against [`NEGATIVE_VARIANCE_TOLERANCE`].
    fn check_posterior_variance(&self, h_tilde: &[f64], g: &[f64]) -> Result<()> {
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        let s2 = self.model.temporal.variance();
        let tolerance = NEGATIVE_VARIANCE_TOLERANCE * s2;
        for i in 0..self.grid.len() {
            let added: f64 = g
                .chunks_exact(n)
                .map(|col| {
                    let d: f64 = (0..nk).map(|c| h_tilde[c] * col[i * nk + c]).sum();
                    d * d
                })
                .sum();
            let variance = s2 - self.grid_explained(i) - added;
            if variance.is_nan() || variance < -tolerance {
                return Err(ModelError::NotPositiveDefinite {
                    what: "posterior covariance",
                });
            }
        }
        Ok(())
    }

    /// Adds G Gᵀ's n_k × n_k diagonal blocks to the kept blocks of Ẽ + Q Qᵀ, node by node.
    fn add_to_diagonal(&mut self, g: &[f64]) {
        let nk = self.nk;
        let n = self.e_tilde.nrows();
        for (i, block) in self.diagonal.chunks_exact_mut(nk * nk).enumerate() {
            for col in g.chunks_exact(n) {
                let g = &col[i * nk..(i + 1) * nk];
                for d in 0..nk {
                    for c in 0..nk {
                        block[d * nk + c] += g[c] * g[d];
                    }
                }
            }
        }
    }

    /// Appends the batch's readings, with the logged clones each was regressed on, to the
    /// conditioning log when one is kept ([`Estimator::record_conditioning`]).
    fn log_readings(
        &mut self,
        readings: &Readings<'_>,
        cond: &[Vec<(usize, f64)>],
        kappas: &[f64],
    ) {
        let big_n = self.grid.len();
        if let Some(log) = &mut self.log {
            let batch_index = log.batches;
            log.batches += 1;
            for (b, meas) in readings.batch.iter().enumerate() {
                let parents = cond[b]
                    .iter()
                    .filter_map(|&(j, a)| Some((self.clones.members[j].logged?, a)))
                    .collect();
                log.readings.push(LoggedReading {
                    batch: batch_index,
                    time: self.time,
                    position: meas.position,
                    weights: readings.weights[b].clone(),
                    rho: column(readings.rho, b, big_n).to_vec(),
                    parents,
                    kappa: kappas[b],
                });
            }
        }
    }

    /// Exact assimilation: the node index of each reading's position, adding the positions not
    /// yet in the state (one node per distinct position). Refused, changing nothing, when the
    /// state would outgrow the memory budget.
    fn add_nodes(&mut self, batch: &[Measurement]) -> Result<Vec<usize>> {
        let ex = self.exact.as_ref().expect("exact assimilation");
        let mut fresh: Vec<[f64; 2]> = Vec::new();
        for meas in batch {
            let r = meas.position;
            let known = self.grid.index_of(r).is_some()
                || ex.index.contains_key(&ExactNodes::key(r))
                || fresh.contains(&r);
            if !known {
                fresh.push(r);
            }
        }
        if !fresh.is_empty() {
            let big_n = self.grid.len();
            let needed = ex.positions.len() + fresh.len() - big_n;
            let capacity = exact_capacity(big_n, self.nk, self.config.memory_budget);
            if needed > capacity {
                return Err(ModelError::ExactStateFull {
                    capacity,
                    needed,
                    budget: self.config.memory_budget,
                });
            }
            self.flush();
            for r in fresh {
                self.add_node(r);
            }
        }
        let ex = self.exact.as_ref().expect("exact assimilation");
        Ok(batch
            .iter()
            .map(|meas| {
                self.grid
                    .index_of(meas.position)
                    .or_else(|| ex.index.get(&ExactNodes::key(meas.position)).copied())
                    .expect("every position is a node now")
            })
            .collect())
    }

    /// Adds the field at `r` to the state (math.md §3, exact): f(r) = wᵀ f_X + e_X(r) with
    /// w = R_X⁻¹ ρ(X, r) and e_X(r) independent of the state and of every reading so far, so the
    /// explained covariance of the new node is (wᵀ ⊗ I) Ẽ and its mean (wᵀ ⊗ I) μ. No pending
    /// columns may be outstanding.
    fn add_node(&mut self, r: [f64; 2]) {
        let nk = self.nk;
        let spatial = self.model.spatial;
        let ex = self.exact.as_mut().expect("exact assimilation");
        let (w, l) = ex.weights(&spatial, r);
        let k = ex.positions.len();
        // The new row of the factor: [lᵀ, d], d² = 1 + jitter − ‖l‖² (the residual correlation).
        let d = (1.0 + ex.jitter - l.norm_squared())
            .max(f64::EPSILON)
            .sqrt();
        let mut chol =
            std::mem::replace(&mut ex.chol, DMatrix::zeros(0, 0)).resize(k + 1, k + 1, 0.0);
        for (c, v) in l.iter().enumerate() {
            chol[(k, c)] = *v;
        }
        chol[(k, k)] = d;
        ex.chol = chol;
        ex.positions.push(r);
        ex.index.insert(ExactNodes::key(r), k);

        let n = self.e_tilde.nrows();
        let nn = n + nk;
        // The new columns (w ⊗ I)ᵀ-weighted sums of old columns; Ẽ is symmetric, so these are
        // also the new rows.
        let mut cols = vec![0.0; nk * n];
        for (rr, out) in cols.chunks_exact_mut(n).enumerate() {
            for (i, &wi) in w.iter().enumerate() {
                if wi != 0.0 {
                    for (o, e) in out.iter_mut().zip(self.e_tilde.col_as_slice(i * nk + rr)) {
                        *o += wi * e;
                    }
                }
            }
        }
        let corner: Vec<f64> = (0..nk * nk)
            .map(|rc| {
                let (rr, cc) = (rc % nk, rc / nk);
                w.iter()
                    .enumerate()
                    .map(|(i, wi)| wi * cols[cc * n + i * nk + rr])
                    .sum()
            })
            .collect();
        // Grow in steps of 64 nodes, so adding a node rarely moves the matrix.
        let ex = self.exact.as_mut().expect("exact assimilation");
        if ex.capacity < nn {
            ex.capacity = nn + 64 * nk;
            let capacity = ex.capacity;
            self.e_tilde_mut().reserve(capacity, capacity);
        }
        self.e_tilde_mut()
            .resize_with(nn, nn, |i, j| match (i < n, j < n) {
                (false, true) => cols[(i - n) * n + j],
                (true, false) => cols[(j - n) * n + i],
                (false, false) => corner[(j - n) * nk + (i - n)],
                (true, true) => unreachable!("old entries are kept"),
            });
        // corner is column-major (index (cc) * nk + rr), the layout of the diagonal blocks.
        self.diagonal.extend_from_slice(&corner);
        let nc = self.model.components;
        let mean: Vec<f64> = (0..nc * nk)
            .map(|x| {
                let (rr, c) = (x % nk, x / nk);
                w.iter()
                    .enumerate()
                    .map(|(i, wi)| wi * self.mean[(i * nk + rr, c)])
                    .sum()
            })
            .collect();
        self.mean.resize_with(nn, nc, |i, c| mean[c * nk + (i - n)]);
    }

    /// The clones a reading at `r` is conditioned on, with the regression coefficients
    /// a = C_JJ⁻¹ c_J (C_JJ the clones' prior residual correlations, c_J theirs with e_r): the
    /// [`CONDITIONING_SET`] nearest clones whose residual is not zero (a Vecchia approximation of
    /// the residual process, server/docs/estimator.md).
    fn condition_on_clones(&self, r: [f64; 2], c_r: &[f64]) -> Vec<(usize, f64)> {
        let mut near: Vec<(f64, usize)> = self
            .clones
            .members
            .iter()
            .enumerate()
            .filter(|(_, c)| c.self_corr > CLONE_MIN_CORRELATION)
            .map(|(j, c)| (crate::model::kernel::distance(c.position, r), j))
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        near.truncate(CONDITIONING_SET);
        if near.is_empty() {
            return Vec::new();
        }
        let k = near.len();
        let corr = &self.clones.corr;
        let c_jj = DMatrix::from_fn(k, k, |i, j| {
            let c = corr[(near[i].1, near[j].1)];
            if i == j { c * (1.0 + 1e-12) } else { c }
        });
        let c_j = DVector::from_fn(k, |i, _| c_r[near[i].1]);
        let Some(chol) = c_jj.cholesky() else {
            return Vec::new();
        };
        let a = chol.solve(&c_j);
        near.iter()
            .zip(a.iter())
            .filter(|(_, a)| a.is_finite() && **a != 0.0)
            .map(|(&(_, j), &a)| (j, a))
            .collect()
    }

    /// k_T(t − t_j)/σ² · c(r, r_j) for every clone j: the prior correlation of the residual at
    /// `r` now with each clone.
    /// `rho` is ρ(G, r) with exact kriging when at hand (else empty).
    fn clone_correlations(&self, r: [f64; 2], w: &Weights, rho: &[f64]) -> Vec<f64> {
        self.clones
            .members
            .iter()
            .map(|c| {
                self.time_correlation(self.time - c.time)
                    * self.residual_correlation((r, w), (c.position, &c.weights), (rho, &c.rho))
            })
            .collect()
    }

    /// The regression terms of a reading conditioned on `cond` (clone index, a_bj), for keeping.
    fn regressors(&self, cond: &[(usize, f64)]) -> Arc<[Regressor]> {
        cond.iter()
            .map(|&(j, a)| {
                let c = &self.clones.members[j];
                Regressor {
                    position: c.position,
                    time: c.time,
                    weights: c.weights.clone(),
                    coefficient: a,
                }
            })
            .collect()
    }

    /// κ_b for each reading of a batch: [`innovation_inflation`], raised by [`revisits::inflation`]
    /// for the readings whose clones are gone that it repeats (server/docs/estimator.md, "Places
    /// read again after their clones are gone"). `innovation`: each reading's Var η_b/σ² before
    /// inflation.
    ///
    /// A remembered reading p counts by ρ², ρ = Cov(η_b, η_p)/√(Var η_b · Var η_p): the
    /// correlation of the two innovations, each its residual less its regression on its clones,
    /// which is what the filter took as independent. Readings farther than b's nearest
    /// conditioning clone are screened by it (for ν = 1/2 the residual at a place is Markov in
    /// time).
    fn inflations(
        &self,
        readings: &Readings<'_>,
        cond: &[Vec<(usize, f64)>],
        innovation: &[f64],
    ) -> Vec<f64> {
        let kappa = innovation_inflation(&self.model.spatial);
        let (batch, weights) = (readings.batch, readings.weights);
        let Some(revisits) = &self.clones.revisits else {
            return vec![kappa; batch.len()];
        };
        let big_n = self.grid.len();
        let reach = revisits.reach();
        (0..batch.len())
            .map(|b| {
                let r = batch[b].position;
                let var_b = innovation[b];
                if var_b <= CLONE_MIN_CORRELATION {
                    return kappa;
                }
                let screened = cond[b]
                    .iter()
                    .map(|&(j, _)| {
                        crate::model::kernel::distance(self.clones.members[j].position, r)
                    })
                    .fold(f64::INFINITY, f64::min);
                let own: Vec<InnovationTerm<'_>> = std::iter::once(InnovationTerm {
                    coefficient: 1.0,
                    position: r,
                    time: self.time,
                    weights: &weights[b],
                    rho: column(readings.rho, b, big_n),
                })
                .chain(cond[b].iter().map(|&(j, a)| {
                    let c = &self.clones.members[j];
                    InnovationTerm {
                        coefficient: -a,
                        position: c.position,
                        time: c.time,
                        weights: &c.weights,
                        rho: &c.rho,
                    }
                }))
                .collect();
                let n =
                    revisits.repetitions(r, screened, |p| {
                        let theirs = std::iter::once(InnovationTerm {
                            coefficient: 1.0,
                            position: p.position,
                            time: p.time,
                            weights: &p.weights.weights,
                            rho: &[],
                        })
                        .chain(p.weights.regressors.iter().map(|g| InnovationTerm {
                            coefficient: -g.coefficient,
                            position: g.position,
                            time: g.time,
                            weights: &g.weights,
                            rho: &[],
                        }));
                        let cov = self.innovation_cross_correlation(&own, theirs, reach);
                        (cov / (var_b * p.innovation).sqrt()).clamp(-1.0, 1.0)
                    });
                revisits::inflation(kappa, n)
            })
            .collect()
    }

    /// Cov(η, η')/σ² for two innovations written out over residuals, Σ_x Σ_y α_x β_y c(x, y), with
    /// c the time-weighted prior residual correlation. Terms with a coefficient below
    /// [`NEGLIGIBLE_REGRESSION`] (a clone that explains little of its reading) or farther apart
    /// than `reach` (residuals uncorrelated to within the reach's threshold) are left out: a few
    /// percent at most.
    fn innovation_cross_correlation<'a>(
        &self,
        own: &[InnovationTerm<'_>],
        theirs: impl Iterator<Item = InnovationTerm<'a>>,
        reach: f64,
    ) -> f64 {
        let mut cov = 0.0;
        for y in theirs {
            for x in own {
                let negligible = x.coefficient.abs() < NEGLIGIBLE_REGRESSION
                    || y.coefficient.abs() < NEGLIGIBLE_REGRESSION
                    || crate::model::kernel::distance(x.position, y.position) >= reach;
                if !negligible {
                    cov += x.coefficient
                        * y.coefficient
                        * self.time_correlation(x.time - y.time)
                        * self.residual_correlation(
                            (x.position, x.weights),
                            (y.position, y.weights),
                            (x.rho, y.rho),
                        );
                }
            }
        }
        cov
    }

    /// How far apart two readings' residuals can still be correlated ([`coefficient_reach`]),
    /// sampled over a few places and directions around the grid point nearest the domain's
    /// centre, out to two grid spacings.
    fn coefficient_reach(&self) -> f64 {
        let pts = self.grid.points();
        let domain = self.grid.domain();
        let ([x0, y0], [w, h]) = (domain.origin(), domain.size());
        let mut near = Vec::new();
        self.grid
            .nearest([x0 + 0.5 * w, y0 + 0.5 * h], 1, &mut near);
        let Some(&centre) = near.first() else {
            return coefficient_reach(Vec::new());
        };
        let p0 = pts[centre];
        self.grid.nearest(p0, 2, &mut near);
        let Some(&next) = near.get(1) else {
            return coefficient_reach(Vec::new());
        };
        let spacing = crate::model::kernel::distance(p0, pts[next]);
        let bases = [[0.5, 0.5], [0.2, 0.35], [0.05, 0.1]]
            .map(|[fx, fy]| [p0[0] + fx * spacing, p0[1] + fy * spacing]);
        let steps = [
            1.0 / 32.0,
            1.0 / 16.0,
            1.0 / 8.0,
            0.25,
            0.375,
            0.5,
            0.75,
            1.0,
            1.5,
            2.0,
        ];
        let mut pairs: Vec<([f64; 2], [f64; 2], f64)> = Vec::new();
        for base in bases {
            for k in 0..8 {
                let angle = std::f64::consts::PI * k as f64 / 8.0;
                for step in steps {
                    let d = step * spacing;
                    let q = [base[0] + d * angle.cos(), base[1] + d * angle.sin()];
                    if domain.contains(base) && domain.contains(q) {
                        pairs.push((base, q, d));
                    }
                }
            }
        }
        let positions: Vec<[f64; 2]> = pairs.iter().flat_map(|&(b, q, _)| [b, q]).collect();
        let mut weights = vec![Weights::default(); positions.len()];
        self.kriging_weights(positions.iter().copied(), &mut weights, &mut near);
        let samples = pairs
            .iter()
            .zip(weights.chunks_exact(2))
            .filter_map(|(&(b, q, d), w)| {
                let c = |x: ([f64; 2], &Weights), y: ([f64; 2], &Weights)| {
                    self.residual_correlation(x, y, (&[], &[]))
                };
                let (cb, cq) = (c((b, &w[0]), (b, &w[0])), c((q, &w[1]), (q, &w[1])));
                (cb > CLONE_MIN_CORRELATION && cq > CLONE_MIN_CORRELATION)
                    .then(|| (d, c((b, &w[0]), (q, &w[1])) / (cb * cq).sqrt()))
            })
            .collect();
        coefficient_reach(samples)
    }

    /// k_T(τ)/σ²: the temporal correlation.
    fn time_correlation(&self, tau: f64) -> f64 {
        let t = &self.model.temporal;
        t.covariance(tau) / t.variance()
    }

    /// Prior covariance of the innovations η_b = e_b − Σ_j a_bj z_j of one batch (m × m), before
    /// each variance is multiplied by its κ_b ([`Estimator::inflations`]), and the readings' residual
    /// correlations c(r_b, r_b') (m × m) that it starts from.
    fn innovation_covariance(
        &self,
        batch: &[Measurement],
        weights: &[Weights],
        cond: &[Vec<(usize, f64)>],
        rc: &[Vec<f64>],
        rho: Option<&[f64]>,
    ) -> (DMatrix<f64>, DMatrix<f64>) {
        let m = batch.len();
        let big_n = self.grid.len();
        let s2 = self.model.temporal.variance();
        let corr = &self.clones.corr;
        let mut cbb = DMatrix::zeros(m, m);
        for b in 0..m {
            for bp in 0..=b {
                let c = self.residual_correlation(
                    (batch[b].position, &weights[b]),
                    (batch[bp].position, &weights[bp]),
                    (column(rho, b, big_n), column(rho, bp, big_n)),
                );
                cbb[(b, bp)] = c;
                cbb[(bp, b)] = c;
            }
        }
        let mut v = DMatrix::from_fn(m, m, |b, bp| {
            let mut v = cbb[(b, bp)];
            for &(j, a) in &cond[bp] {
                v -= a * rc[b][j];
            }
            for &(j, a) in &cond[b] {
                v -= a * rc[bp][j];
            }
            for &(j, a) in &cond[b] {
                for &(jp, ap) in &cond[bp] {
                    v += a * ap * corr[(j, jp)];
                }
            }
            s2 * v
        });
        for b in 0..m {
            v[(b, b)] = v[(b, b)].max(0.0);
        }
        (v, cbb)
    }

    /// After a conservative update: the posterior of the new clone set, the batch's readings
    /// z'_b = Σ_j a_bj z_j + η_b followed by the older clones, newest first, at most
    /// [`MAX_CLONES`]. With Q = Cov([z; η], y) and the new clones L_newᵀ [z; η]:
    /// P̃_g,new = P̃_gz L_z − G Y and Cov(z_new) = L_newᵀ blockdiag(P_zz, V_η) L_new − Yᵀ Y, where
    /// Y = L⁻¹ Qᵀ L_new and G = (I⊗A⁻¹) U L⁻ᵀ is the update's factor.
    #[allow(clippy::too_many_arguments)]
    fn roll_clones(
        &mut self,
        batch: &[Measurement],
        weights: &[Weights],
        context: &BatchCorrelations<'_>,
        uz: &DMatrix<f64>,
        v_eta: &DMatrix<f64>,
        chol: &nalgebra::Cholesky<f64, nalgebra::Dyn>,
        x: &DMatrix<f64>,
        g: &[f64],
    ) {
        let m = batch.len();
        let k = self.clones.members.len();
        let (columns, origin) = self.new_clone_columns(batch, weights, context);
        // The new clones' prior correlations: readings with readings (same time), readings with
        // old clones (computed this step), old with old (kept).
        let kn = columns.len();
        let corr = DMatrix::from_fn(kn, kn, |c, cp| match (origin[c], origin[cp]) {
            (Ok(b), Ok(bp)) => context.cbb[(b, bp)],
            (Ok(b), Err(j)) | (Err(j), Ok(b)) => context.rc[b][j],
            (Err(j), Err(jp)) => self.clones.corr[(j, jp)],
        });
        // Qᵀ L_new (m × kn), with Q = [U_z; V_η].
        let ql = DMatrix::from_fn(m, kn, |b, c| {
            columns[c]
                .0
                .iter()
                .map(|&(r, coef)| coef * if r < k { uz[(r, b)] } else { v_eta[(r - k, b)] })
                .sum()
        });
        let mut y = ql.clone();
        chol.l().solve_lower_triangular_mut(&mut y);
        let cov = self.rolled_clone_covariance(&columns, v_eta, &y);
        let mean = self.rolled_clone_mean(&columns, &ql, x);
        let cross = self.rolled_clone_cross(&columns, &y, g);
        let mut revisits = self.clones.revisits.take();
        if let Some(revisits) = &mut revisits {
            // The readings and older clones that did not make the new set.
            let mut kept = vec![false; k + m];
            for o in &origin {
                kept[match *o {
                    Ok(b) => k + b,
                    Err(j) => j,
                }] = true;
            }
            for (j, c) in self.clones.members.iter().enumerate() {
                if !kept[j] {
                    let dropped = DroppedReading {
                        weights: c.weights.clone(),
                        regressors: c.regressors.clone(),
                    };
                    revisits.record(c.position, c.time, c.innovation, dropped);
                }
            }
            for (b, meas) in batch.iter().enumerate() {
                if !kept[k + b] && context.cbb[(b, b)] > CLONE_MIN_CORRELATION {
                    let dropped = DroppedReading {
                        weights: Arc::new(weights[b].clone()),
                        regressors: self.regressors(&context.cond[b]),
                    };
                    revisits.record(meas.position, self.time, context.innovation[b], dropped);
                }
            }
        }
        self.clones = ClonePool {
            members: columns.into_iter().map(|(_, c)| c).collect(),
            cross,
            cov,
            corr,
            mean,
            revisits,
        };
    }

    /// The columns of L_new over [z (k); η (m)] for the new clone set, with where each new clone
    /// comes from: the reading b (`Ok(b)`), or the old clone j (`Err(j)`). The batch's readings
    /// whose residual is not zero come first, then the older clones, newest first, at most
    /// [`MAX_CLONES`] in all.
    fn new_clone_columns(
        &self,
        batch: &[Measurement],
        weights: &[Weights],
        context: &BatchCorrelations<'_>,
    ) -> (Vec<CloneColumn>, Vec<std::result::Result<usize, usize>>) {
        let m = batch.len();
        let k = self.clones.members.len();
        let cond = context.cond;
        // Columns of L_new over [z (k); η (m)], with where each new clone comes from: the
        // reading b, or the old clone j.
        let mut columns: Vec<CloneColumn> = Vec::new();
        let mut origin: Vec<std::result::Result<usize, usize>> = Vec::new();
        for b in 0..m {
            let self_corr = context.cbb[(b, b)];
            if self_corr <= CLONE_MIN_CORRELATION || columns.len() == MAX_CLONES {
                continue;
            }
            let mut col = vec![(k + b, 1.0)];
            col.extend_from_slice(&cond[b]);
            columns.push((
                col,
                ResidualClone {
                    position: batch[b].position,
                    weights: Arc::new(weights[b].clone()),
                    time: self.time,
                    regressors: self.regressors(&cond[b]),
                    self_corr,
                    innovation: context.innovation[b],
                    rho: column(context.rho, b, self.grid.len()).to_vec(),
                    logged: self.log.as_ref().map(|l| l.readings.len() - m + b),
                },
            ));
            origin.push(Ok(b));
        }
        // The older clones, newest first: the members are kept in that order.
        for j in 0..k {
            if columns.len() == MAX_CLONES {
                break;
            }
            columns.push((vec![(j, 1.0)], self.clones.members[j].clone()));
            origin.push(Err(j));
        }
        (columns, origin)
    }

    /// Cov(z_new) = L_newᵀ blockdiag(P_zz, V_η) L_new − Yᵀ Y (kn × kn), symmetrised: the new
    /// clones' posterior covariance (`y` is Y = L⁻¹ Qᵀ L_new).
    fn rolled_clone_covariance(
        &self,
        columns: &[CloneColumn],
        v_eta: &DMatrix<f64>,
        y: &DMatrix<f64>,
    ) -> DMatrix<f64> {
        let k = self.clones.members.len();
        let kn = columns.len();
        // Prior part L_newᵀ blockdiag(P_zz, V_η) L_new.
        let prior = |r: usize, rp: usize| -> f64 {
            match (r < k, rp < k) {
                (true, true) => self.clones.cov[(r, rp)],
                (false, false) => v_eta[(r - k, rp - k)],
                _ => 0.0,
            }
        };
        let cov = DMatrix::from_fn(kn, kn, |c, cp| {
            let p: f64 = columns[c]
                .0
                .iter()
                .flat_map(|&(r, a)| columns[cp].0.iter().map(move |&(rp, ap)| (r, a, rp, ap)))
                .map(|(r, a, rp, ap)| a * ap * prior(r, rp))
                .sum();
            p - y.column(c).dot(&y.column(cp))
        });
        (&cov + cov.transpose()) * 0.5
    }

    /// The new clones' posterior mean (kn × components): the prior L_newᵀ [μ_z; 0] plus the
    /// gain (Qᵀ L_new)ᵀ S⁻¹ (y − ŷ), with `ql` = Qᵀ L_new and `x` = S⁻¹ (y − ŷ).
    fn rolled_clone_mean(
        &self,
        columns: &[CloneColumn],
        ql: &DMatrix<f64>,
        x: &DMatrix<f64>,
    ) -> DMatrix<f64> {
        let k = self.clones.members.len();
        let kn = columns.len();
        let nc = self.model.components;
        // S⁻¹ (y − ŷ) is `x`; the mean gains (Qᵀ L_new)ᵀ x.
        let gain = ql.transpose() * x;
        DMatrix::from_fn(kn, nc, |c, comp| {
            let prior: f64 = columns[c]
                .0
                .iter()
                .filter(|(r, _)| *r < k)
                .map(|&(r, a)| a * self.clones.mean[(r, comp)])
                .sum();
            prior + gain[(c, comp)]
        })
    }

    /// P̃_g,new = P̃_gz L_z − G Y (n × kn, column-major): the new clones' cross-covariance with
    /// the grid state, in the transformed basis so that prediction leaves it alone.
    fn rolled_clone_cross(&self, columns: &[CloneColumn], y: &DMatrix<f64>, g: &[f64]) -> Vec<f64> {
        let k = self.clones.members.len();
        let n = self.e_tilde.nrows();
        let (m, kn) = (y.nrows(), columns.len());
        let mut cross = vec![0.0; n * kn];
        for (c, (col, _)) in columns.iter().enumerate() {
            let out = &mut cross[c * n..(c + 1) * n];
            for &(r, a) in col {
                if r < k {
                    for (o, v) in out.iter_mut().zip(&self.clones.cross[r * n..(r + 1) * n]) {
                        *o += a * v;
                    }
                }
            }
        }
        // − G Y, one product.
        let y_faer = Mat::<f64>::from_fn(m, kn, |b, c| y[(b, c)]);
        matmul(
            MatMut::from_column_major_slice_mut(&mut cross, n, kn),
            Accum::Add,
            MatRef::from_column_major_slice(g, n, m),
            y_faer.as_ref(),
            -1.0,
            self.config.parallelism,
        );
        cross
    }

    /// Ẽ += Q Qᵀ for the pending updates: one pass over the N² matrix.
    fn flush(&mut self) {
        if self.pending_cols == 0 {
            return;
        }
        let n = self.e_tilde.nrows();
        self.e_tilde_mut();
        let q = MatRef::from_column_major_slice(&self.pending, n, self.pending_cols);
        matmul(
            Arc::make_mut(&mut self.e_tilde).as_mut(),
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

    /// Kriging weights of each position (math.md §3): exactly e_i on a grid point, else per the config.
    /// Exact weights of all off-grid positions come from one multi-right-hand-side solve, which
    /// reads the N × N factor once instead of once per measurement.
    fn kriging_weights(
        &self,
        positions: impl ExactSizeIterator<Item = [f64; 2]> + Clone,
        out: &mut [Weights],
        neighbours: &mut Vec<usize>,
    ) {
        let spatial = &self.model.spatial;
        if let Some(ex) = &self.exact {
            // Exact: kriging from every node of the state.
            for (r, w) in positions.zip(out.iter_mut()) {
                w.entries.clear();
                match self
                    .grid
                    .index_of(r)
                    .or_else(|| ex.index.get(&ExactNodes::key(r)).copied())
                {
                    Some(i) => w.entries.push((i, 1.0)),
                    None => {
                        let (wv, _) = ex.weights(spatial, r);
                        w.entries.extend(wv.iter().copied().enumerate());
                    }
                }
            }
            return;
        }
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
            // By grid index, so that two rows on the same neighbours compare equal.
            out[j].entries.sort_unstable_by_key(|&(i, _)| i);
        }
    }

    /// Prior correlation of the kriging residuals e_k = f(r_k) − w_kᵀ f_G and e_j, over σ²:
    /// ρ(r_k, r_j) − w_kᵀ ρ(G, r_j) − w_jᵀ ρ(G, r_k) + w_kᵀ R w_j (math.md §3).
    /// `rho` holds the columns ρ(G, r_k), ρ(G, r_j) when they are at hand (empty when not).
    fn residual_correlation(
        &self,
        (rk, wk): ([f64; 2], &Weights),
        (rj, wj): ([f64; 2], &Weights),
        rho: (&[f64], &[f64]),
    ) -> f64 {
        let sp = &self.model.spatial;
        let pts = self.grid.points();
        let cross = |w: &Weights, r: [f64; 2], col: &[f64]| -> f64 {
            if col.is_empty() {
                w.entries
                    .iter()
                    .map(|&(i, wi)| wi * sp.correlation(pts[i], r))
                    .sum()
            } else {
                w.entries.iter().map(|&(i, wi)| wi * col[i]).sum()
            }
        };
        if self.is_exact(wk) && self.is_exact(wj) {
            // Exact kriging on both: R w = ρ(G, r), so the residual correlation is
            // ρ(r_k, r_j) − ρ(G, r_k)ᵀ R⁻¹ ρ(G, r_j), one cross term from whichever column is at hand.
            let v = if rho.1.is_empty() && !rho.0.is_empty() {
                cross(wj, rk, rho.0)
            } else {
                cross(wk, rj, rho.1)
            };
            return sp.correlation(rk, rj) - v;
        }
        let a = cross(wk, rj, rho.1);
        let b = cross(wj, rk, rho.0);
        let quad = if self.is_exact(wj) {
            // Exact kriging: R w_j = ρ(G, r_j), so w_kᵀ R w_j = w_kᵀ ρ(G, r_j).
            a
        } else if self.is_exact(wk) {
            b
        } else if same_support(wk, wj) {
            // Local kriging on the same neighbours L: R_L w_j = ρ(L, r_j), so w_kᵀ R w_j = a.
            a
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

    /// Field variance at grid point i: σ² − h̃ Ẽ_ii h̃ᵀ. Updates that would make it negative
    /// are refused, so the clamp only removes rounding below zero.
    fn grid_variance(&self, i: usize) -> f64 {
        (self.model.temporal.variance() - self.grid_explained(i)).max(0.0)
    }

    /// h̃ Ẽ_ii h̃ᵀ with the pending columns: the variance the data explain at grid point i.
    fn grid_explained(&self, i: usize) -> f64 {
        let nk = self.nk;
        let block = &self.diagonal[i * nk * nk..(i + 1) * nk * nk];
        let mut explained = 0.0;
        for c in 0..nk {
            for d in 0..nk {
                explained += self.a[(0, c)] * block[d * nk + c] * self.a[(0, d)];
            }
        }
        explained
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
    /// measurements use: Var f(r) = σ² − (w ⊗ h̃)ᵀ Ẽ (w ⊗ h̃) (math.md §3, simplified with R w = ρ(G, r)).
    pub fn estimate_at(&self, r: [f64; 2]) -> Result<PointEstimate> {
        self.grid.domain().check("position", r)?;
        let mut w = [Weights::default()];
        self.kriging_weights(std::iter::once(r), &mut w, &mut Vec::new());
        let [w] = w;
        let nk = self.nk;
        let mean: Vec<f64> = (0..self.model.components)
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
        let mut variance = self.model.temporal.variance() - explained;
        let mut mean: Vec<f64> = mean;
        let c_r = if self.config.assimilation == Assimilation::Conservative {
            self.clone_correlations(r, &w, &[])
        } else {
            Vec::new()
        };
        let cond = if c_r.is_empty() {
            Vec::new()
        } else {
            self.condition_on_clones(r, &c_r)
        };
        if !cond.is_empty() {
            // Conservative: the point's residual is conditioned on the clones as a reading's is,
            // e(r) = aᵀz + η_r, so Var f(r) = Var(wᵀ f_G + aᵀ z) + κ Var η_r under the same model.
            let s2 = self.model.temporal.variance();
            let n = self.e_tilde.nrows();
            let c_rr = self.residual_correlation((r, &w), (r, &w), (&[], &[]));
            let mut eta = c_rr;
            let unconditioned = variance;
            let (mut cross, mut clone_part) = (0.0, 0.0);
            let h_tilde: Vec<f64> = (0..nk).map(|c| self.a[(0, c)]).collect();
            for &(j, a) in &cond {
                eta -= a * c_r[j];
                let col = &self.clones.cross[j * n..(j + 1) * n];
                let grid_z = field_at(&w, &h_tilde, col, nk);
                cross += a * grid_z;
                for &(jp, ap) in &cond {
                    clone_part += a * ap * self.clones.cov[(j, jp)];
                }
                for (comp, m) in mean.iter_mut().enumerate() {
                    *m += a * self.clones.mean[(j, comp)];
                }
            }
            // Reported: the larger of this and the unconditioned wᵀP_Gw + σ²c(r). Each alone
            // fell below the exact GP at a few off-grid points (server/docs/estimator.md).
            let conditioned = unconditioned
                + 2.0 * cross
                + clone_part
                + s2 * (innovation_inflation(&self.model.spatial) * eta.max(0.0) - c_rr);
            variance = unconditioned.max(conditioned);
        }
        let variance = variance.max(0.0);
        Ok(PointEstimate {
            mean,
            variance,
            clarity: clarity(variance),
        })
    }

    /// Starts logging, for every reading the conservative assimilation takes from now on, which
    /// earlier readings its residual is regressed on, for [`Estimator::conditioning_certificate`].
    /// A diagnostic of bounded missions: the log grows by a reading's kriging weights per reading.
    /// Refused once readings are held as clones (their conditioning was not logged).
    pub fn record_conditioning(&mut self) -> Result<()> {
        if self.config.assimilation != Assimilation::Conservative {
            return Err(ModelError::NotApplicable {
                field: "assimilation",
                reason: "only the conservative assimilation regresses residuals on earlier readings",
            });
        }
        if !self.clones.members.is_empty() {
            return Err(ModelError::NotApplicable {
                field: "assimilation",
                reason: "the conditioning log must start before the first reading",
            });
        }
        self.log.get_or_insert_with(ConditioningLog::default);
        Ok(())
    }

    /// The check of server/docs/estimator.md ("When the default is provably conservative") over
    /// the readings logged since [`Estimator::record_conditioning`] (None without a log). With
    /// the residuals e of those readings, their regressions on earlier readings η = (I − A) e,
    /// S = Cov(η) under the prior, D = diag(S) and S_× = S without its within-batch blocks: the
    /// filter's model of the residuals dominates the truth iff (κ − 1) D ⪰ S_×. Memory and time
    /// O(M²) and O(M³) in the M readings: for the pessimism table's missions, not the server.
    pub fn conditioning_certificate(&self) -> Option<ConditioningCertificate> {
        use rayon::prelude::*;
        let log = self.log.as_ref()?;
        let readings = &log.readings;
        let m = readings.len();
        let kappa = innovation_inflation(&self.model.spatial);
        // C: the prior residual correlations k_T(Δt)/σ² · c(r, r'), row by row.
        let mut s = Mat::<f64>::zeros(m, m);
        let rows: Vec<Vec<f64>> = (0..m)
            .into_par_iter()
            .map(|b| {
                let rb = &readings[b];
                (0..m)
                    .map(|c| {
                        let rc = &readings[c];
                        self.time_correlation(rb.time - rc.time)
                            * self.residual_correlation(
                                (rb.position, &rb.weights),
                                (rc.position, &rc.weights),
                                (&rb.rho, &rc.rho),
                            )
                    })
                    .collect()
            })
            .collect();
        for (b, row) in rows.into_iter().enumerate() {
            for (c, v) in row.into_iter().enumerate() {
                s[(b, c)] = v;
            }
        }
        // T = (I − A) C in place, newest row first (a row's parents are older rows, still C).
        let mut row = vec![0.0; m];
        for b in (0..m).rev() {
            for (c, r) in row.iter_mut().enumerate() {
                *r = s[(b, c)];
            }
            for &(j, a) in &readings[b].parents {
                for (c, r) in row.iter_mut().enumerate() {
                    *r -= a * s[(j, c)];
                }
            }
            for (c, r) in row.iter().enumerate() {
                s[(b, c)] = *r;
            }
        }
        // S = T (I − A)ᵀ in place, row by row (a row of S needs only the same row of T).
        for b in 0..m {
            for (c, r) in row.iter_mut().enumerate() {
                *r = s[(b, c)];
                for &(j, a) in &readings[c].parents {
                    *r -= a * s[(b, j)];
                }
            }
            for (c, r) in row.iter().enumerate() {
                s[(b, c)] = *r;
            }
        }
        // Symmetrise (rounding), normalise, and drop the within-batch blocks (modelled exactly).
        let d: Vec<f64> = (0..m).map(|b| s[(b, b)]).collect();
        let scale = d.iter().copied().fold(0.0, f64::max);
        let inv: Vec<f64> = d
            .iter()
            .map(|&v| {
                if v > 1e-12 * scale {
                    1.0 / v.sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        for b in 0..m {
            for c in 0..=b {
                let v = if readings[b].batch == readings[c].batch {
                    0.0
                } else {
                    0.5 * (s[(b, c)] + s[(c, b)]) * inv[b] * inv[c]
                };
                s[(b, c)] = v;
                s[(c, b)] = v;
            }
        }
        let row_sum = (0..m)
            .map(|b| s.col(b).iter().map(|v| v.abs()).sum::<f64>())
            .fold(0.0, f64::max);
        // ν by power iteration on S̃ + row_sum I (positive semi-definite, so its largest
        // eigenvalue is S̃'s largest plus the shift).
        let mut x = vec![1.0 / (m.max(1) as f64).sqrt(); m];
        let mut nu = 0.0;
        for _ in 0..200 {
            // S̃ is symmetric: row b is column b, which is contiguous.
            let y: Vec<f64> = (0..m)
                .into_par_iter()
                .map(|b| {
                    let col = s.col(b);
                    (0..m).map(|c| col[c] * x[c]).sum::<f64>() + row_sum * x[b]
                })
                .collect();
            let rq: f64 = y.iter().zip(&x).map(|(a, b)| a * b).sum();
            nu = rq - row_sum;
            let norm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm == 0.0 {
                break;
            }
            x = y.into_iter().map(|v| v / norm).collect();
        }
        // The certificate: diag(κ_b − 1) − S̃ ≻ 0, by a Cholesky factorisation.
        for b in 0..m {
            for c in 0..m {
                s[(b, c)] = if b == c { readings[b].kappa - 1.0 } else { 0.0 } - s[(b, c)];
            }
        }
        let certified = m == 0 || s.llt(Side::Lower).is_ok();
        Some(ConditioningCertificate {
            readings: m,
            kappa,
            nu,
            row_sum,
            certified,
        })
    }

    /// The full state covariance P = R ⊗ P∞ − (I⊗A) Ẽ (I⊗A)ᵀ (n × n). For tests and diagnostics:
    /// it allocates a second matrix of the filter's size. Each block is computed once and mirrored,
    /// so the result is exactly symmetric, as the representation is.
    pub fn covariance(&self) -> Mat<f64> {
        let nk = self.nk;
        let pts = match &self.exact {
            Some(ex) => &ex.positions[..],
            None => self.grid.points(),
        };
        let mut e = Mat::clone(&self.e_tilde);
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
    /// ρ at offset (di, dj): table[dj nx + di].
    table: Vec<f64>,
    /// The table's rows mirrored about di = 0: ρ at offset (k − (nx − 1), dj) at
    /// mirrored[dj (2nx − 1) + k], so that the correlations of one grid row with a point are one
    /// contiguous slice (a vectorised loop in [`GridCorrelation::times_weights`]).
    mirrored: Vec<f64>,
    /// (ix, iy) of each grid index, to avoid divisions in the hot loops.
    coords: Vec<(usize, usize)>,
}

impl GridCorrelation {
    fn new(grid: &Grid, spatial: &SpatialKernel) -> Self {
        let regular = grid.regular_shape().map(|g| {
            let table: Vec<f64> = (0..g.ny)
                .flat_map(|dj| {
                    (0..g.nx).map(move |di| {
                        spatial.correlation_at((di as f64 * g.dx).hypot(dj as f64 * g.dy))
                    })
                })
                .collect();
            let mirrored = table
                .chunks_exact(g.nx)
                .flat_map(|row| (0..2 * g.nx - 1).map(|k| row[k.abs_diff(g.nx - 1)]))
                .collect();
            RegularTable {
                nx: g.nx,
                table,
                mirrored,
                coords: (0..g.ny)
                    .flat_map(|j| (0..g.nx).map(move |i| (i, j)))
                    .collect(),
            }
        });
        GridCorrelation {
            regular,
            spatial: *spatial,
        }
    }

    // Always: one table read in the innermost loop of the residual correlations, which rustc
    // stopped inlining when the runner around it changed (2 % of a mission's CPU).
    #[inline(always)]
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
                let width = 2 * t.nx - 1;
                for &(a, wa) in &w.entries {
                    let (ax, ay) = t.coords[a];
                    for (iy, dst) in out.chunks_exact_mut(t.nx).enumerate() {
                        // ρ(i, a) for the row's i = (ix, iy): offset ix − ax, at k = ix − ax + nx − 1.
                        let row = &t.mirrored[iy.abs_diff(ay) * width + (t.nx - 1 - ax)..][..t.nx];
                        for (d, r) in dst.iter_mut().zip(row) {
                            *d += wa * r;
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

/// Whether two kriging rows use the same grid points (entries sorted by index).
fn same_support(a: &Weights, b: &Weights) -> bool {
    a.entries.len() == b.entries.len() && a.entries.iter().zip(&b.entries).all(|(x, y)| x.0 == y.0)
}

/// Σ_i w_i h̃ · col[i-th block]: the field part of a state-sized column read at kriging weights.
fn field_at(w: &Weights, h_tilde: &[f64], col: &[f64], nk: usize) -> f64 {
    w.entries
        .iter()
        .map(|&(i, wi)| {
            wi * h_tilde
                .iter()
                .zip(&col[i * nk..(i + 1) * nk])
                .map(|(h, c)| h * c)
                .sum::<f64>()
        })
        .sum()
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

/// Column `k` (of length `n`) of a block of columns, or empty when there is no block.
fn column(block: Option<&[f64]>, k: usize, n: usize) -> &[f64] {
    block.map_or(&[], |b| &b[k * n..(k + 1) * n])
}

/// How many measured positions the exact assimilation holds besides the N grid points within
/// `budget` bytes: the state covariance ((N + K) n_k)² and the factor of R_X, (N + K)², in f64.
fn exact_capacity(big_n: usize, nk: usize, budget: u64) -> usize {
    let per = 8.0 * (nk * nk + 1) as f64;
    let total = ((budget as f64 / per).sqrt().floor() as usize).saturating_sub(1);
    total.saturating_sub(big_n)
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
