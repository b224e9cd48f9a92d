//! MPC safety-filter baseline (thesis 3.2.5.2, the benchmark gatekeeper is compared against).
//!
//! Solves, at every iteration, the convex program
//!
//!   min Σᵢ ‖xᵢ − x_nom,ᵢ‖²_Q + Σᵢ ‖uᵢ − u_nom,ᵢ‖²_R
//!   s.t. xᵢ₊₁ = A xᵢ + B uᵢ (exact zero-order-hold double integrator), x₀ = x̂(t_k),
//!        pᵢ ∈ B_k ⊖ 𝔹(R) for i = 1..N−1, p_N ∈ B_k ⊖ 𝔹(R + r), x_N = x_{N−1},
//!        ‖uᵢ‖ ≤ a_max, ‖vᵢ‖ ≤ v_max,
//!
//! where B_k is a convex polygon (the thesis' safe flight corridor), the nominal (x_nom, u_nom) is the
//! rollout of the same [`NominalPolicy`] gatekeeper uses, and x_N = x_{N−1} forces the plan to end at
//! rest, like gatekeeper's stop-and-hover backup. The thesis uses box input bounds and OSQP; the same
//! Euclidean bounds as the gatekeeper model are kept here as second-order cones, which clarabel handles
//! natively. Only the linear double integrator without drift fits a QP: that restriction is the point
//! of the comparison (gatekeeper validates any model by rollout).
//!
//! The problem structure is built once; each iteration only rewrites q (the reference) and b (x̂) and
//! re-solves (presolve off, so clarabel allows data updates).

use crate::gatekeeper::{NominalPolicy, RobustMargins};
use crate::model::{DoubleIntegrator, NoDrift, RobotModel, di};
use crate::safe_set::ConvexRegion;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SecondOrderConeT, SolverStatus, SupportedConeT, ZeroConeT,
};
use nalgebra::{Vector2, Vector4};
use std::time::{Duration, Instant};
use thiserror::Error;

/// The filter could not be built.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MpcError {
    /// A parameter is out of range.
    #[error("{field}: {reason} (got {value})")]
    Parameter {
        /// Parameter name.
        field: &'static str,
        /// Requirement.
        reason: &'static str,
        /// Value.
        value: f64,
    },
    /// clarabel refused the problem data.
    #[error("clarabel setup failed: {0}")]
    Solver(String),
}

/// MPC filter parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcConfig {
    /// Number of steps N ≥ 2.
    pub steps: usize,
    /// Step (s).
    pub dt: f64,
    /// Weight on position deviation from the nominal (1/m²).
    pub position_weight: f64,
    /// Weight on velocity deviation (s²/m²).
    pub velocity_weight: f64,
    /// Weight on input deviation (s⁴/m²).
    pub input_weight: f64,
    /// Robust margins (same meaning as gatekeeper's).
    pub margins: RobustMargins,
}

/// One iteration's result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcOutcome {
    /// clarabel's status.
    pub status: SolverStatus,
    /// The filtered first input, when solved.
    pub input: Option<Vector2<f64>>,
    /// Wall-clock time including the nominal rollout and data update.
    pub compute_time: Duration,
}

/// The clarabel-based MPC safety filter for the double integrator.
pub struct MpcSafetyFilter {
    model: DoubleIntegrator<NoDrift>,
    config: MpcConfig,
    solver: DefaultSolver<f64>,
    q: Vec<f64>,
    b: Vec<f64>,
    nominal: Vec<Vector4<f64>>,
    nominal_u: Vec<Vector2<f64>>,
}

impl std::fmt::Debug for MpcSafetyFilter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MpcSafetyFilter")
            .field("config", &self.config)
            .finish_non_exhaustive()
    }
}

fn param(field: &'static str, reason: &'static str, value: f64) -> MpcError {
    MpcError::Parameter {
        field,
        reason,
        value,
    }
}

impl MpcConfig {
    /// Every parameter in range, or the first one that is not.
    fn check(&self) -> Result<(), MpcError> {
        if self.steps < 2 {
            return Err(param("steps", "must be >= 2", self.steps as f64));
        }
        if !(self.dt.is_finite() && self.dt > 0.0) {
            return Err(param("dt", "must be finite and > 0", self.dt));
        }
        for (field, w) in [
            ("position_weight", self.position_weight),
            ("velocity_weight", self.velocity_weight),
            ("input_weight", self.input_weight),
        ] {
            if !(w.is_finite() && w > 0.0) {
                return Err(param(field, "must be finite and > 0", w));
            }
        }
        Ok(())
    }
}

/// Where the QP's variables sit in z = (x₀ … x_N, u₀ … u_{N−1}), x = (p, v) ∈ R⁴, u ∈ R².
#[derive(Debug, Clone, Copy)]
struct Layout {
    /// Steps N.
    n: usize,
}

impl Layout {
    fn nx(self) -> usize {
        4 * (self.n + 1)
    }
    fn nz(self) -> usize {
        self.nx() + 2 * self.n
    }
    /// Component c of state i.
    fn x(self, i: usize, c: usize) -> usize {
        4 * i + c
    }
    /// Component c of input i.
    fn u(self, i: usize, c: usize) -> usize {
        self.nx() + 2 * i + c
    }

    /// Cost ½ zᵀ P z + qᵀ z with P = 2W (upper triangle; diagonal here).
    fn cost(self, config: &MpcConfig) -> CscMatrix<f64> {
        let mut pi = Vec::new();
        let mut pv = Vec::new();
        for i in 0..=self.n {
            for c in 0..4 {
                pi.push(self.x(i, c));
                pv.push(
                    2.0 * if c < 2 {
                        config.position_weight
                    } else {
                        config.velocity_weight
                    },
                );
            }
        }
        for i in 0..self.n {
            for c in 0..2 {
                pi.push(self.u(i, c));
                pv.push(2.0 * config.input_weight);
            }
        }
        CscMatrix::new_from_triplets(self.nz(), self.nz(), pi.clone(), pi, pv)
    }
}

/// The constraints A z + s = b, s ∈ K, assembled row by row as triplets of A and entries of b.
#[derive(Default)]
struct Rows {
    ar: Vec<usize>,
    ac: Vec<usize>,
    av: Vec<f64>,
    b: Vec<f64>,
}

impl Rows {
    fn len(&self) -> usize {
        self.b.len()
    }

    /// An entry of A in the row being written.
    fn entry(&mut self, column: usize, value: f64) {
        self.ar.push(self.b.len());
        self.ac.push(column);
        self.av.push(value);
    }

    /// Ends the row being written with its b.
    fn end_row(&mut self, b: f64) {
        self.b.push(b);
    }

    /// Zero cone: x₀ = x̂ (rows 0..4, rewritten every iteration); the dynamics
    /// x_{i+1} − A xᵢ − B uᵢ = 0, exact ZOH for v̇ = a, ṗ = v; the terminal x_N = x_{N−1}.
    fn initial_and_dynamics(&mut self, l: Layout, dt: f64) {
        for c in 0..4 {
            self.entry(l.x(0, c), 1.0);
            self.end_row(0.0);
        }
        for i in 0..l.n {
            for c in 0..2 {
                // position: p⁺ − p − dt v − ½dt² a = 0
                self.entry(l.x(i + 1, c), 1.0);
                self.entry(l.x(i, c), -1.0);
                self.entry(l.x(i, c + 2), -dt);
                self.entry(l.u(i, c), -0.5 * dt * dt);
                self.end_row(0.0);
            }
            for c in 0..2 {
                // velocity: v⁺ − v − dt a = 0
                self.entry(l.x(i + 1, c + 2), 1.0);
                self.entry(l.x(i, c + 2), -1.0);
                self.entry(l.u(i, c), -dt);
                self.end_row(0.0);
            }
        }
        for c in 0..4 {
            self.entry(l.x(l.n, c), 1.0);
            self.entry(l.x(l.n - 1, c), -1.0);
            self.end_row(0.0);
        }
    }

    /// Nonnegative cone: nⱼ·pᵢ ≤ bⱼ − margin for every half-plane of the corridor, the tube
    /// margin for i < N and the backup margin at N.
    fn corridor(&mut self, l: Layout, region: &ConvexRegion, margins: RobustMargins) {
        let halfplanes: Vec<_> = region.halfplanes().collect();
        for i in 1..=l.n {
            let margin = if i == l.n {
                margins.backup()
            } else {
                margins.tube()
            };
            for (nrm, off) in &halfplanes {
                self.entry(l.x(i, 0), nrm.x);
                self.entry(l.x(i, 1), nrm.y);
                self.end_row(off - margin);
            }
        }
    }

    /// Second-order cones (a_max, uᵢ) and (v_max, vᵢ): s = (a_max, uᵢ) = b − A z; their cones.
    fn norm_bounds(
        &mut self,
        l: Layout,
        model: &DoubleIntegrator<NoDrift>,
    ) -> Vec<SupportedConeT<f64>> {
        let mut cones = Vec::new();
        for i in 0..l.n {
            self.end_row(model.a_max());
            for c in 0..2 {
                self.entry(l.u(i, c), -1.0);
                self.end_row(0.0);
            }
            cones.push(SecondOrderConeT(3));
        }
        for i in 1..=l.n {
            self.end_row(model.v_max());
            for c in 0..2 {
                self.entry(l.x(i, c + 2), -1.0);
                self.end_row(0.0);
            }
            cones.push(SecondOrderConeT(3));
        }
        cones
    }

    /// A (rows × `columns`) and b.
    fn finish(self, columns: usize) -> (CscMatrix<f64>, Vec<f64>) {
        let a = CscMatrix::new_from_triplets(self.b.len(), columns, self.ar, self.ac, self.av);
        (a, self.b)
    }
}

impl MpcSafetyFilter {
    /// Builds the QP structure for `region` (fixed for the filter's life).
    pub fn new(
        model: DoubleIntegrator<NoDrift>,
        region: &ConvexRegion,
        config: MpcConfig,
    ) -> Result<Self, MpcError> {
        config.check()?;
        let layout = Layout { n: config.steps };
        let mut rows = Rows::default();
        rows.initial_and_dynamics(layout, config.dt);
        let zero_rows = rows.len();
        rows.corridor(layout, region, config.margins);
        let nonneg_rows = rows.len() - zero_rows;
        let mut cones: Vec<SupportedConeT<f64>> =
            vec![ZeroConeT(zero_rows), NonnegativeConeT(nonneg_rows)];
        cones.extend(rows.norm_bounds(layout, &model));
        let (a_mat, b) = rows.finish(layout.nz());
        let settings: DefaultSettings<f64> = DefaultSettingsBuilder::default()
            .verbose(false)
            .presolve_enable(false)
            .build()
            .map_err(|e| MpcError::Solver(e.to_string()))?;
        let q = vec![0.0; layout.nz()];
        let solver = DefaultSolver::new(&layout.cost(&config), &q, &a_mat, &b, &cones, settings)
            .map_err(|e| MpcError::Solver(e.to_string()))?;
        Ok(Self {
            model,
            config,
            solver,
            q,
            b,
            nominal: Vec::with_capacity(config.steps + 1),
            nominal_u: Vec::with_capacity(config.steps),
        })
    }

    /// The configuration.
    pub fn config(&self) -> &MpcConfig {
        &self.config
    }

    /// One iteration: roll the nominal out from x̂, then solve for the closest safe plan.
    pub fn filter<P>(&mut self, t_k: f64, x_hat: Vector4<f64>, policy: &mut P) -> MpcOutcome
    where
        P: NominalPolicy<DoubleIntegrator<NoDrift>> + ?Sized,
    {
        let start = Instant::now();
        let n = self.config.steps;
        let dt = self.config.dt;
        if !x_hat.iter().all(|c| c.is_finite()) {
            return MpcOutcome {
                status: SolverStatus::Unsolved,
                input: None,
                compute_time: start.elapsed(),
            };
        }
        self.nominal.clear();
        self.nominal_u.clear();
        self.nominal.push(x_hat);
        let mut x = x_hat;
        for i in 0..n {
            let t = t_k + i as f64 * dt;
            let u = self.model.saturate(&x, policy.input(t, &x), dt);
            x = self.model.step(t, &x, u, dt);
            self.nominal.push(x);
            self.nominal_u.push(u);
        }
        // q = −2 W z_ref (so ½zᵀPz + qᵀz = ‖z − z_ref‖²_W + const).
        let w = [
            self.config.position_weight,
            self.config.position_weight,
            self.config.velocity_weight,
            self.config.velocity_weight,
        ];
        let layout = Layout { n };
        for (i, xr) in self.nominal.iter().enumerate() {
            for c in 0..4 {
                self.q[layout.x(i, c)] = -2.0 * w[c] * xr[c];
            }
        }
        for (i, ur) in self.nominal_u.iter().enumerate() {
            for c in 0..2 {
                self.q[layout.u(i, c)] = -2.0 * self.config.input_weight * ur[c];
            }
        }
        // Only the x₀ = x̂ rows of b change.
        self.b[..4].copy_from_slice(x_hat.as_slice());
        let rows = [0usize, 1, 2, 3];
        let updated = self
            .solver
            .update_q(&self.q)
            .and_then(|_| self.solver.update_b(&rows.iter().zip(self.b[..4].iter())));
        if updated.is_err() {
            return MpcOutcome {
                status: SolverStatus::Unsolved,
                input: None,
                compute_time: start.elapsed(),
            };
        }
        self.solver.solve();
        let status = self.solver.solution.status;
        let input =
            matches!(status, SolverStatus::Solved | SolverStatus::AlmostSolved).then(|| {
                let x = &self.solver.solution.x;
                Vector2::new(x[layout.u(0, 0)], x[layout.u(0, 1)])
            });
        MpcOutcome {
            status,
            input,
            compute_time: start.elapsed(),
        }
    }

    /// The planned states of the last solve (x₀..x_N).
    pub fn planned_states(&self) -> impl Iterator<Item = Vector4<f64>> + '_ {
        self.solver
            .solution
            .x
            .chunks_exact(4)
            .take(self.config.steps + 1)
            .map(|c| Vector4::new(c[0], c[1], c[2], c[3]))
    }

    /// The planned inputs of the last solve (u₀..u_{N−1}).
    pub fn planned_inputs(&self) -> impl Iterator<Item = Vector2<f64>> + '_ {
        let nx = Layout {
            n: self.config.steps,
        }
        .nx();
        self.solver.solution.x[nx..]
            .chunks_exact(2)
            .map(|c| Vector2::new(c[0], c[1]))
    }

    /// The nominal the last solve was asked to follow.
    pub fn nominal(&self) -> &[Vector4<f64>] {
        &self.nominal
    }

    /// Position of a planned state (helper for callers).
    pub fn position(x: &Vector4<f64>) -> Vector2<f64> {
        di::position(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::safe_set::SafeSet;

    fn filter(steps: usize) -> (MpcSafetyFilter, ConvexRegion) {
        let region =
            ConvexRegion::rectangle(Vector2::new(0.0, 0.0), Vector2::new(10.0, 10.0)).unwrap();
        let model = DoubleIntegrator::new(1.5, 2.0).unwrap();
        let cfg = MpcConfig {
            steps,
            dt: 0.1,
            position_weight: 1.0,
            velocity_weight: 0.1,
            input_weight: 0.1,
            margins: RobustMargins::new(0.2, 0.1).unwrap(),
        };
        (MpcSafetyFilter::new(model, &region, cfg).unwrap(), region)
    }

    #[test]
    fn mpc_filter_plan_is_feasible_safe_and_ends_at_rest() {
        let (mut f, region) = filter(20);
        let mut into_wall = |_: f64, _: &Vector4<f64>| Vector2::new(1.5, 0.0);
        let x0 = di::state(Vector2::new(8.0, 5.0), Vector2::new(1.0, 0.0));
        let out = f.filter(0.0, x0, &mut into_wall);
        assert_eq!(out.status, SolverStatus::Solved);
        let xs: Vec<_> = f.planned_states().collect();
        let us: Vec<_> = f.planned_inputs().collect();
        assert!((xs[0] - x0).norm() < 1e-6);
        for (i, u) in us.iter().enumerate() {
            assert!(u.norm() <= 1.5 + 1e-6, "input bound at {i}");
            let next = di::state(
                di::position(&xs[i]) + di::velocity(&xs[i]) * 0.1 + u * 0.005,
                di::velocity(&xs[i]) + u * 0.1,
            );
            assert!((next - xs[i + 1]).norm() < 1e-6, "dynamics at {i}");
        }
        for (i, x) in xs.iter().enumerate().skip(1) {
            let c = region.clearance(0.0, &di::position(x));
            assert!(c >= 0.2 - 1e-6, "tube margin at {i}: {c}");
            assert!(di::velocity(x).norm() <= 2.0 + 1e-6);
        }
        assert!(region.clearance(0.0, &di::position(&xs[20])) >= 0.3 - 1e-6);
        assert!(di::velocity(&xs[20]).norm() < 1e-6, "ends at rest");
    }

    #[test]
    fn mpc_filter_leaves_a_safe_feasible_nominal_essentially_unchanged() {
        let (mut f, _) = filter(20);
        // Nominal: brake from 0.5 m/s in the middle of the box; ends at rest, far from walls.
        let mut brake = |_: f64, x: &Vector4<f64>| -di::velocity(x) * 2.0;
        let x0 = di::state(Vector2::new(5.0, 5.0), Vector2::new(0.5, 0.0));
        let out = f.filter(0.0, x0, &mut brake);
        assert_eq!(out.status, SolverStatus::Solved);
        let nominal_u0 = -di::velocity(&x0) * 2.0;
        // The terminal stop constraint forces the exact rest the nominal only approaches, so the input
        // moves a little — but it stays close.
        assert!(
            (out.input.unwrap() - nominal_u0).norm() < 0.2,
            "{:?}",
            out.input
        );
    }
}
