//! The indirect (ergodic) method (thesis 5.2.4.2, eqs. 5.49-5.50; math.md §6; Mathew & Mezić 2011).
//!
//! Target spatial distribution (5.49): TSD(p) = T(q(t, p), q̄(p)), the dwell time to raise clarity
//! from q to q̄ ([`SensingModel::time_to_target`]), where q < q̄, else 0. A target that dwelling cannot
//! reach (T = ∞), or a kernel without a closed form (ν > 1/2), gets the finite weight
//! `unreachable_factor` × (the largest finite T on the map), or 1 s if no cell has a finite T: such
//! cells are the neediest, but an infinity would swamp every other cell. The TSD is normalised to a
//! probability mass over the cells; when it is all zero (every target met) it falls back to uniform.
//!
//! On a grid finer than [`CELLS_PER_MODE`] × K cells along an axis (a large domain), the TSD is taken
//! on a coarsening of it instead ([`Blocks`]): each coarse cell has the mean clarity and target of the
//! cells whose centres it holds, and their number as its weight. K modes cannot resolve the finer
//! cells (a coarse cell's mean changes mode l's coefficient by sinc(π l / (2 · 8K)), under 0.7 %), and
//! the TSD's transcendental time per cell, which dominated the controller's step there, is paid once
//! per coarse cell.
//!
//! Spectral multiscale coverage: φ_l = ⟨TSD, b_l⟩, c_l the fleet's visit coefficients from the shared
//! [`VisitHistory`], B = Σ_l Λ_l (c_l − φ_l) ∇b_l(x) with ∇b_l carrying π l_i / L_i, and
//! u = −u_max B/‖B‖ through the safe command ([`super::SafeCommand`]). When ‖B‖ is negligible, or the
//! safe command keeps less than half of u, the safe command towards the largest deficit is taken if it
//! is stronger; with no deficit anywhere it holds.

use super::{
    CosineBasis, CoverageController, CoverageError, CoverageMaps, FleetContext, MapsChanged,
    PreparedMaps, SafeCommand, largest_deficit, point, positive,
};
use clarity_server::model::clarity::SensingModel;
use clarity_server::model::grid::Grid;
use nalgebra::Vector2;

/// Cells along each axis of the grid the TSD is taken on, per mode: finer grids are coarsened to
/// this ([`Blocks`]).
pub const CELLS_PER_MODE: usize = 8;

/// The grid the TSD is taken on: the maps' own, or a coarsening of a grid finer than
/// [`CELLS_PER_MODE`] × K cells along an axis, with which coarse cell holds each cell's centre.
#[derive(Debug, Clone)]
struct Blocks {
    /// The basis on the coarse grid (the same functions; only the quadrature differs).
    basis: CosineBasis,
    /// For each cell of the maps' grid, its coarse cell (none: the maps' grid itself).
    cell_of: Option<Vec<u32>>,
    /// How many cells of the maps' grid each coarse cell holds.
    counts: Vec<f64>,
    /// Each coarse cell's mean clarity and mean target.
    q: Vec<f64>,
    target: Vec<f64>,
}

impl Blocks {
    fn new(grid: &Grid, basis: &CosineBasis) -> Result<Self, CoverageError> {
        let shape = grid
            .regular_shape()
            .ok_or(CoverageError::NotRegular { field: "grid" })?;
        let most = CELLS_PER_MODE * basis.modes();
        if shape.nx <= most && shape.ny <= most {
            let n = grid.len();
            return Ok(Self {
                basis: basis.clone(),
                cell_of: None,
                counts: vec![1.0; n],
                q: Vec::new(),
                target: Vec::new(),
            });
        }
        let (cx, cy) = (shape.nx.min(most), shape.ny.min(most));
        let domain = *grid.domain();
        let [w, h] = domain.size();
        let coarse = Grid::regular(domain, w / cx as f64, h / cy as f64)
            .map_err(|_| super::param("grid", "cannot be coarsened", (cx * cy) as f64))?;
        let coarse_basis = CosineBasis::new(&coarse, basis.modes())?
            .with_sobolev_length(basis.sobolev_length())?;
        // Cell (i, j) of the maps' grid has its centre in coarse column ⌊(i + ½) cx / nx⌋.
        let axis = |n: usize, c: usize| -> Vec<u32> {
            (0..n)
                .map(|i| (((2 * i + 1) * c) / (2 * n)) as u32)
                .collect()
        };
        let (ix, iy) = (axis(shape.nx, cx), axis(shape.ny, cy));
        let cell_of: Vec<u32> = iy
            .iter()
            .flat_map(|&j| ix.iter().map(move |&i| j * cx as u32 + i))
            .collect();
        let mut counts = vec![0.0; cx * cy];
        for &c in &cell_of {
            counts[c as usize] += 1.0;
        }
        Ok(Self {
            basis: coarse_basis,
            cell_of: Some(cell_of),
            counts,
            q: vec![0.0; cx * cy],
            target: vec![0.0; cx * cy],
        })
    }

    /// Clarity, target and each cell's weight on the TSD's grid.
    fn maps<'m>(
        &'m mut self,
        q: &'m [f64],
        target: &'m [f64],
    ) -> (&'m [f64], &'m [f64], &'m [f64]) {
        let Some(cell_of) = &self.cell_of else {
            return (q, target, &self.counts);
        };
        self.q.fill(0.0);
        self.target.fill(0.0);
        for ((&c, a), b) in cell_of.iter().zip(q).zip(target) {
            self.q[c as usize] += a;
            self.target[c as usize] += b;
        }
        for ((a, b), n) in self.q.iter_mut().zip(&mut self.target).zip(&self.counts) {
            *a /= n;
            *b /= n;
        }
        (&self.q, &self.target, &self.counts)
    }
}

/// The fleet's shared visit history: c_l(t) = Σ_agents ∫ w(t, τ) b_l(x_i(τ)) dτ / Σ_agents ∫ w(t, τ) dτ,
/// a probability measure's coefficients, comparable to φ_l of the normalised TSD (math.md §6:
/// dividing by the agent count as well as by the time keeps c_0 = φ_0).
///
/// Weighting: w = 1 (uniform time average, Mathew & Mezić) when `forgetting` is `None`; otherwise
/// w(t, τ) = e^{−(t − τ)/τ_f}, so that visits long ago stop counting as the TSD moves with the
/// clarity map. Samples are recorded by the rectangle rule, one call per time step for the whole fleet.
#[derive(Debug, Clone, PartialEq)]
pub struct VisitHistory {
    basis: CosineBasis,
    forgetting: Option<f64>,
    sums: Vec<f64>,
    weight: f64,
    values: Vec<f64>,
    scratch: Vec<f64>,
}

impl VisitHistory {
    /// Empty history on `basis` (the ergodic controllers' basis); `forgetting` τ_f (s) > 0 if given.
    pub fn new(basis: &CosineBasis, forgetting: Option<f64>) -> Result<Self, CoverageError> {
        if let Some(f) = forgetting {
            positive("forgetting", f)?;
        }
        Ok(Self {
            basis: basis.clone(),
            forgetting,
            sums: vec![0.0; basis.len()],
            weight: 0.0,
            values: vec![0.0; basis.len()],
            scratch: Vec::new(),
        })
    }

    /// Adds one step of length `dt` > 0 at which the fleet was at `positions`. Non-finite positions
    /// and a non-positive or non-finite `dt` are ignored (they carry no usable visit).
    pub fn record(&mut self, positions: &[Vector2<f64>], dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        if let Some(tf) = self.forgetting {
            let a = (-dt / tf).exp();
            self.sums.iter_mut().for_each(|s| *s *= a);
            self.weight *= a;
        }
        for p in positions.iter().filter(|p| p.iter().all(|c| c.is_finite())) {
            self.basis.evaluate(*p, &mut self.values, &mut self.scratch);
            for (s, b) in self.sums.iter_mut().zip(&self.values) {
                *s += b * dt;
            }
            self.weight += dt;
        }
    }

    /// Total (weighted) agent-time recorded (s).
    pub fn weight(&self) -> f64 {
        self.weight
    }

    /// The basis.
    pub fn basis(&self) -> &CosineBasis {
        &self.basis
    }

    /// c_l into `out` (K²); false (and `out` untouched) while nothing has been recorded.
    pub fn coefficients(&self, out: &mut [f64]) -> bool {
        if self.weight <= 0.0 {
            return false;
        }
        for (o, s) in out.iter_mut().zip(&self.sums) {
            *o = s / self.weight;
        }
        true
    }

    /// The ergodic metric Σ_l Λ_l (c_l − φ_l)² against target coefficients φ (math.md §6); `None`
    /// while nothing has been recorded.
    pub fn ergodic_metric(&self, phi: &[f64]) -> Option<f64> {
        (self.weight > 0.0).then(|| {
            self.sums
                .iter()
                .zip(phi)
                .zip(self.basis.weights())
                .map(|((s, f), w)| w * (s / self.weight - f).powi(2))
                .sum()
        })
    }
}

/// Ergodic-controller parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ErgodicConfig {
    /// Speed bound u_max (m/s).
    pub u_max: f64,
    /// K: K × K cosine modes.
    pub modes: usize,
    /// Sobolev length unit ℓ (m); `None`: L/π, L the domain's longer side (see [`super::basis`]).
    pub sobolev_length: Option<f64>,
    /// Safe-command and arrival time constant τ (s).
    pub boundary_time: f64,
    /// Weight of an unreachable target, as a multiple (≥ 1) of the largest finite time to target.
    pub unreachable_factor: f64,
}

/// The ergodic coverage controller for one agent.
#[derive(Debug, Clone)]
pub struct ErgodicController {
    sensing: SensingModel,
    basis: CosineBasis,
    config: ErgodicConfig,
    guard: SafeCommand,
    /// The grid the TSD is taken on.
    blocks: Blocks,
    /// The maps it was prepared for; the fields below depend on them alone.
    prepared: PreparedMaps,
    tsd: Vec<f64>,
    phi: Vec<f64>,
    coef: Vec<f64>,
    scratch: Vec<f64>,
    greedy_goal: Option<Vector2<f64>>,
}

impl ErgodicController {
    /// Controller for maps on `grid` (regular), with TSD times from `sensing` (math.md §4).
    pub fn new(
        sensing: SensingModel,
        grid: &Grid,
        config: ErgodicConfig,
    ) -> Result<Self, CoverageError> {
        positive("u_max", config.u_max)?;
        if !(config.unreachable_factor.is_finite() && config.unreachable_factor >= 1.0) {
            return Err(super::param(
                "unreachable_factor",
                "must be finite and >= 1",
                config.unreachable_factor,
            ));
        }
        let mut basis = CosineBasis::new(grid, config.modes)?;
        if let Some(l) = config.sobolev_length {
            basis = basis.with_sobolev_length(l)?;
        }
        let guard = SafeCommand::domain(grid.domain(), config.boundary_time)?;
        let blocks = Blocks::new(grid, &basis)?;
        let (n, k2) = (blocks.counts.len(), basis.len());
        Ok(Self {
            sensing,
            guard,
            blocks,
            prepared: PreparedMaps::default(),
            tsd: vec![0.0; n],
            phi: vec![0.0; k2],
            coef: vec![0.0; k2],
            scratch: Vec::new(),
            greedy_goal: None,
            basis,
            config,
        })
    }

    /// The same controller keeping `guard`'s margin from its walls and zones (by default it keeps
    /// only the domain, with no margin). Its τ replaces `boundary_time`.
    pub fn with_safe_command(mut self, guard: SafeCommand) -> Self {
        self.config.boundary_time = guard.tau();
        self.guard = guard;
        self
    }

    /// The basis (build the fleet's [`VisitHistory`] on it).
    pub fn basis(&self) -> &CosineBasis {
        &self.basis
    }

    /// The configuration.
    pub fn config(&self) -> &ErgodicConfig {
        &self.config
    }

    fn prepare(&mut self, maps: &CoverageMaps<'_>) {
        if self.prepared.changed(maps) == MapsChanged::Neither {
            return;
        }
        let (q, qb, counts) = self
            .blocks
            .maps(maps.clarity().values(), maps.target().values());
        // (5.49), with unreachable cells marked NaN until the largest finite time is known; a
        // coarse cell weighs as many cells as it holds.
        let mut t_max: f64 = 0.0;
        for (((s, a), b), n) in self.tsd.iter_mut().zip(q).zip(qb).zip(counts) {
            *s = if a < b {
                match self.sensing.time_to_target(*a, *b) {
                    Ok(Some(t)) if t.is_finite() => t.max(0.0),
                    // Validated maps make Err impossible; treat it like an unreachable target.
                    _ => f64::NAN,
                }
            } else {
                0.0
            };
            if s.is_finite() {
                t_max = t_max.max(*s);
                *s *= n;
            }
        }
        let unreachable = if t_max > 0.0 {
            self.config.unreachable_factor * t_max
        } else {
            1.0
        };
        let mut total = 0.0;
        for (s, n) in self.tsd.iter_mut().zip(&self.blocks.counts) {
            if s.is_nan() {
                *s = unreachable * n;
            }
            total += *s;
        }
        if total > 0.0 && total.is_finite() {
            self.tsd.iter_mut().for_each(|s| *s /= total);
        } else {
            // Every target met: a uniform TSD keeps the fleet sweeping (math.md §6).
            let n: f64 = self.blocks.counts.iter().sum();
            for (s, c) in self.tsd.iter_mut().zip(&self.blocks.counts) {
                *s = c / n;
            }
        }
        // φ_l = Σ_c TSD_c b_l(p_c): `project` integrates a density, so divide the mass by ΔA.
        let basis = &self.blocks.basis;
        let da = basis.cell_area();
        self.scratch.clear();
        self.scratch.extend(self.tsd.iter().map(|s| s / da));
        let density = std::mem::take(&mut self.scratch);
        let mut scratch = Vec::new();
        basis.project(&density, &mut self.phi, &mut scratch);
        self.scratch = density;
        self.greedy_goal = largest_deficit(maps).map(|i| point(maps.grid().points()[i]));
        self.prepared.record(maps);
    }

    /// The normalised TSD of these maps (one mass per cell, summing to 1), on the grid it is taken on:
    /// the maps' own, or the coarsening of a large one (the module docs).
    pub fn tsd(&mut self, maps: &CoverageMaps<'_>) -> &[f64] {
        self.prepare(maps);
        &self.tsd
    }

    /// φ_l = ⟨TSD, b_l⟩ of these maps.
    pub fn target_coefficients(&mut self, maps: &CoverageMaps<'_>) -> &[f64] {
        self.prepare(maps);
        &self.phi
    }

    /// B = Σ_l Λ_l (c_l − φ_l) ∇b_l(x) with the fleet's history c (math.md §6). Without a history
    /// (or before anything is recorded) c_l = b_l(x): the fleet is taken to have just started at x.
    pub fn ergodic_direction(
        &mut self,
        p: Vector2<f64>,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        self.prepare(maps);
        let have = fleet
            .history()
            .filter(|h| h.basis().same_as(&self.basis))
            .is_some_and(|h| h.coefficients(&mut self.coef));
        if !have {
            self.basis.evaluate(p, &mut self.coef, &mut self.scratch);
        }
        for ((c, f), w) in self
            .coef
            .iter_mut()
            .zip(&self.phi)
            .zip(self.basis.weights())
        {
            *c = w * (*c - f);
        }
        self.basis.gradient_sum(&self.coef, p, &mut self.scratch)
    }
}

impl CoverageController for ErgodicController {
    fn u_max(&self) -> f64 {
        self.config.u_max
    }

    fn check(
        &self,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        if !self.basis.fits(maps.grid()) {
            return Err(CoverageError::Mismatch { field: "maps grid" });
        }
        if fleet
            .history()
            .is_some_and(|h| !h.basis().same_as(&self.basis))
        {
            return Err(CoverageError::Mismatch {
                field: "visit history basis",
            });
        }
        Ok(())
    }

    fn command(
        &mut self,
        t: f64,
        p: Vector2<f64>,
        maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        if !p.iter().all(|c| c.is_finite()) || self.check(maps, fleet).is_err() {
            return Vector2::zeros();
        }
        let b = self.ergodic_direction(p, maps, fleet);
        let u_max = self.config.u_max;
        // ‖B‖ against its bound Σ Λ |c − φ| ‖k_l‖ / h_l (`coef` now holds Λ (c − φ)).
        let bound = self.basis.gradient_bound(&self.coef);
        let desired =
            super::direction(b, super::direct::NEGLIGIBLE * bound).map(|dir| -dir * u_max);
        super::safe_or_greedy(&mut self.guard, t, p, desired, self.greedy_goal, u_max)
    }
}
