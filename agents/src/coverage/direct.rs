//! The direct method (thesis 5.2.4.1, eqs. 5.43-5.48; math.md §5).
//!
//! J = Σ_l Λ_l (q̄_l − q_l)² is the Sobolev distance between the target and the clarity map. Its
//! second derivative depends on the input only through L(t, x) ẋ with
//! L(t, x) = Σ_l Λ_l (q̄_l − q_l) B̂_l,  B̂_l = ⟨(1 − q)² ∂S/∂r(r, ·), b_l⟩   (5.47),
//! so the single-integrator minimiser over ‖u‖ ≤ u_max is u = u_max L/‖L‖ (5.48).
//!
//! Cost. Writing ⟨g, b_l⟩ = Σ_c g_c b_l(p_c) ΔA and swapping the finite sums,
//! L = Σ_c ΔA (1 − q_c)² W_c ∇_r S(r, p_c) with W = Σ_l Λ_l (q̄_l − q_l) b_l, the inverse DCT of the
//! weighted deficit coefficients. W depends on the maps only, so it is computed once per map (and
//! cached: gatekeeper's rollout calls the controller many times on the same map); each command is
//! then one pass of N sensing gradients — exactly the same L, not an approximation. On a grid larger
//! than [`GRADIENT_REACH`] around the robot (a large domain) the pass reads only the cells within
//! it: farther ones each add less than 1e-12 of the largest cell's term.
//!
//! The deficit. Thesis 5.46 weighs the signed deficit q̄ − q, so a cell above its target pushes the
//! robot away as hard as a cell below it pulls. Next to a wall the over-covered cells behind the robot
//! then outweigh the rest, the command points out of the domain, the robot holds, hovering raises q
//! there and the push grows: with a smooth field model on real wind the direct fleet held on 80-85 %
//! of its steps (sim/docs/runner.md, "Fleets that keep moving"). The default [`Deficit::OneSided`] weighs (q̄ − q)⁺, the part still to gather (J is then
//! the Sobolev norm of the remaining deficit), which removed those holds (12,237 → 5 there);
//! [`Deficit::Signed`] keeps the literal form.
//!
//! Defined behaviour: when ‖L‖ is negligible against the L1 bound Σ_c |ΔA (1 − q_c)² W_c| ‖∇S‖
//! (a stationary point of J's sensing term, or q = q̄), or when the safe command keeps less than half
//! of u (a wall or zone in the way), the controller tries the greedy direction (fly to the largest
//! deficit q̄ − q) and takes the stronger safe command; with no deficit anywhere it holds (u = 0).
//! Every command keeps gatekeeper's margin from walls and zones ([`super::SafeCommand`]).

use super::{
    CosineBasis, CoverageController, CoverageError, CoverageMaps, FleetContext, MapsChanged,
    PreparedMaps, SafeCommand, largest_deficit, point, positive, safe_or_greedy,
};
use clarity_server::model::clarity::SensingModel;
use clarity_server::model::grid::{Grid, RegularGrid};
use nalgebra::Vector2;

/// Which deficit the direct objective weighs (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Deficit {
    /// (q̄ − q)⁺: only what is still to gather pulls; over-covered cells do not push.
    #[default]
    OneSided,
    /// q̄ − q, thesis 5.46 literally.
    Signed,
}

/// Direct-controller parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirectConfig {
    /// Speed bound u_max (m/s).
    pub u_max: f64,
    /// K: K × K cosine modes.
    pub modes: usize,
    /// Sobolev length unit ℓ (m); `None`: 1 m, the literal form of math.md §5. Unlike the ergodic
    /// metric's L/π default ([`super::basis`]), a long ℓ spreads a single spot's deficit over the
    /// domain and blurs the pull towards it: on the thesis mission (10 drones, 2 h) ℓ = L/π gave a
    /// time-averaged RMSE of 1.068 m/s against 1.036 at 1 m.
    pub sobolev_length: Option<f64>,
    /// Safe-command and arrival time constant τ (s); at least the control step.
    pub boundary_time: f64,
    /// The deficit J weighs.
    pub deficit: Deficit,
}

/// The direct coverage controller for one agent.
#[derive(Debug, Clone)]
pub struct DirectController {
    sensing: SensingModel,
    basis: CosineBasis,
    config: DirectConfig,
    guard: SafeCommand,
    points: Vec<[f64; 2]>,
    /// The grid's shape, origin and the distance beyond which cells are left out of L.
    window: Option<(RegularGrid, [f64; 2], f64)>,
    /// The maps it was prepared for; the fields below depend on them alone.
    prepared: PreparedMaps,
    /// ΔA (1 − q_c)² W_c per cell.
    cell_weight: Vec<f64>,
    /// Λ_l (q̄_l − q_l).
    deficit: Vec<f64>,
    q_coef: Vec<f64>,
    target_coef: Vec<f64>,
    /// (q̄ − q)⁺ per cell (one-sided deficit).
    positive_part: Vec<f64>,
    w_field: Vec<f64>,
    scratch: Vec<f64>,
    greedy_goal: Option<Vector2<f64>>,
}

impl DirectController {
    /// Controller for maps on `grid` (regular), planning with `sensing` (math.md §4).
    pub fn new(
        sensing: SensingModel,
        grid: &Grid,
        config: DirectConfig,
    ) -> Result<Self, CoverageError> {
        positive("u_max", config.u_max)?;
        let basis = CosineBasis::new(grid, config.modes)?
            .with_sobolev_length(config.sobolev_length.unwrap_or(1.0))?;
        let guard = SafeCommand::domain(grid.domain(), config.boundary_time)?;
        let (n, k2) = (grid.len(), basis.len());
        Ok(Self {
            sensing,
            guard,
            points: grid.points().to_vec(),
            window: grid.regular_shape().map(|shape| {
                (
                    shape,
                    grid.domain().origin(),
                    sensing.gradient_reach(GRADIENT_REACH),
                )
            }),
            prepared: PreparedMaps::default(),
            cell_weight: vec![0.0; n],
            deficit: vec![0.0; k2],
            q_coef: vec![0.0; k2],
            target_coef: vec![0.0; k2],
            positive_part: vec![0.0; n],
            w_field: vec![0.0; n],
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

    /// The basis.
    pub fn basis(&self) -> &CosineBasis {
        &self.basis
    }

    /// The configuration.
    pub fn config(&self) -> &DirectConfig {
        &self.config
    }

    fn prepare(&mut self, maps: &CoverageMaps<'_>) {
        let q = maps.clarity().values();
        let qb = maps.target().values();
        let changed = self.prepared.changed(maps);
        if changed == MapsChanged::Neither {
            return;
        }
        let same_target = changed == MapsChanged::ClarityOnly;
        match self.config.deficit {
            Deficit::Signed => {
                self.basis.project(q, &mut self.q_coef, &mut self.scratch);
                // The target map rarely changes during a mission: project it only when it does.
                if !same_target {
                    self.basis
                        .project(qb, &mut self.target_coef, &mut self.scratch);
                }
            }
            Deficit::OneSided => {
                // target_coef − q_coef is then the projection of (q̄ − q)⁺: keep q_coef at 0.
                for ((d, a), b) in self.positive_part.iter_mut().zip(qb).zip(q) {
                    *d = (a - b).max(0.0);
                }
                self.basis.project(
                    &self.positive_part,
                    &mut self.target_coef,
                    &mut self.scratch,
                );
                self.q_coef.iter_mut().for_each(|c| *c = 0.0);
            }
        }
        for (l, d) in self.deficit.iter_mut().enumerate() {
            *d = self.basis.weights()[l] * (self.target_coef[l] - self.q_coef[l]);
        }
        self.basis
            .synthesize(&self.deficit, &mut self.w_field, &mut self.scratch);
        let da = self.basis.cell_area();
        for ((cw, w), qc) in self.cell_weight.iter_mut().zip(&self.w_field).zip(q) {
            *cw = da * (1.0 - qc) * (1.0 - qc) * w;
        }
        self.greedy_goal = largest_deficit(maps).map(|i| point(self.points[i]));
        self.prepared.record(maps);
    }

    /// The Sobolev cost J = Σ_l Λ_l d_l² of these maps (5.46), d the configured deficit.
    pub fn cost(&mut self, maps: &CoverageMaps<'_>) -> f64 {
        self.prepare(maps);
        self.deficit
            .iter()
            .zip(&self.target_coef)
            .zip(&self.q_coef)
            .map(|((d, a), b)| d * (a - b))
            .sum()
    }

    /// L(t, x) at robot position r (math.md §5), with the L1 bound used to call it negligible.
    pub fn lead_with_bound(
        &mut self,
        r: Vector2<f64>,
        maps: &CoverageMaps<'_>,
    ) -> (Vector2<f64>, f64) {
        self.prepare(maps);
        let r = [r.x, r.y];
        let (l, bound) = match self.cells_within_reach(r) {
            None => self
                .sensing
                .weighted_gradient_sum(r, &self.points, &self.cell_weight),
            Some((nx, [i0, i1], rows)) => rows.fold(([0.0, 0.0], 0.0), |(l, bound), j| {
                let row = j * nx + i0..j * nx + i1;
                let (g, b) = self.sensing.weighted_gradient_sum(
                    r,
                    &self.points[row.clone()],
                    &self.cell_weight[row],
                );
                ([l[0] + g[0], l[1] + g[1]], bound + b)
            }),
        };
        (Vector2::new(l[0], l[1]), bound)
    }

    /// On a regular grid that reaches farther than the gradient's reach from `r`: nx, the columns
    /// [i0, i1) and the rows of the cells within it (None: every cell counts).
    fn cells_within_reach(
        &self,
        r: [f64; 2],
    ) -> Option<(usize, [usize; 2], std::ops::Range<usize>)> {
        let (shape, [x0, y0], reach) = self.window?;
        // Cell centres at x0 + (i + ½) dx: those within the reach of r along one axis.
        let span = |c: f64, o: f64, d: f64, n: usize| {
            let lo = ((c - reach - o) / d - 0.5).floor().max(0.0) as usize;
            let hi = (((c + reach - o) / d + 0.5).ceil().max(0.0) as usize).min(n);
            [lo.min(hi), hi]
        };
        let [i0, i1] = span(r[0], x0, shape.dx, shape.nx);
        let [j0, j1] = span(r[1], y0, shape.dy, shape.ny);
        let whole = i0 == 0 && j0 == 0 && i1 == shape.nx && j1 == shape.ny;
        (!whole).then_some((shape.nx, [i0, i1], j0..j1))
    }

    /// L(t, x) at robot position r.
    pub fn lead(&mut self, r: Vector2<f64>, maps: &CoverageMaps<'_>) -> Vector2<f64> {
        self.lead_with_bound(r, maps).0
    }

    /// Σ_l Λ_l (q̄_l − q_l) ⟨(1 − q)² S(r, ·), b_l⟩: the sensing part of −J̇/2, whose gradient in r
    /// is L (an independent check of L by finite differences).
    pub fn sensing_gain(&mut self, r: Vector2<f64>, maps: &CoverageMaps<'_>) -> f64 {
        self.prepare(maps);
        let r = [r.x, r.y];
        self.points
            .iter()
            .zip(&self.cell_weight)
            .map(|(p, cw)| cw * self.sensing.sensing(r, *p))
            .sum()
    }

    /// The DCT terms B̂_l = ⟨(1 − q)² ∂S/∂r(r, ·), b_l⟩ of (5.47) for every l, computed directly by
    /// projecting each component (the slow way the controller avoids), into `out` (K²).
    pub fn dct_terms(&self, r: Vector2<f64>, maps: &CoverageMaps<'_>, out: &mut [[f64; 2]]) {
        let q = maps.clarity().values();
        let r = [r.x, r.y];
        let mut gx = vec![0.0; q.len()];
        let mut gy = vec![0.0; q.len()];
        for (c, p) in self.points.iter().enumerate() {
            let g = self.sensing.sensing_gradient(r, *p);
            let a = (1.0 - q[c]) * (1.0 - q[c]);
            gx[c] = a * g[0];
            gy[c] = a * g[1];
        }
        let (mut bx, mut by, mut s) = (vec![0.0; out.len()], vec![0.0; out.len()], Vec::new());
        self.basis.project(&gx, &mut bx, &mut s);
        self.basis.project(&gy, &mut by, &mut s);
        for (o, (x, y)) in out.iter_mut().zip(bx.iter().zip(&by)) {
            *o = [*x, *y];
        }
    }
}

/// Cells whose sensing gradient is below this fraction of the largest any cell has are left out
/// of L on large grids ([`SensingModel::gradient_reach`]).
pub const GRADIENT_REACH: f64 = 1e-12;

/// Relative size below which L (or B) is treated as zero.
pub(crate) const NEGLIGIBLE: f64 = 1e-9;

impl CoverageController for DirectController {
    fn u_max(&self) -> f64 {
        self.config.u_max
    }

    fn check(
        &self,
        maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        if self.basis.fits(maps.grid()) {
            Ok(())
        } else {
            Err(CoverageError::Mismatch { field: "maps grid" })
        }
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
        let (l, bound) = self.lead_with_bound(p, maps);
        let u_max = self.config.u_max;
        let desired = super::direction(l, NEGLIGIBLE * bound).map(|dir| dir * u_max);
        safe_or_greedy(&mut self.guard, t, p, desired, self.greedy_goal, u_max)
    }
}
