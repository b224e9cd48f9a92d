//! gatekeeper (thesis Ch. 3.2, Algorithm 3.1 with robust validity Def. 3.13; math.md §7).
//!
//! At iteration k, from the state estimate x̂(t_k):
//! 1. the *nominal* trajectory is the rollout of a [`NominalPolicy`] on the planning model over T_H;
//! 2. candidate T_S (Def. 3.10) follows the nominal on [t_k, t_k + T_S) and then the backup controller
//!    for T_B. Because the candidate's tracking controller follows a nominal that is itself a rollout of
//!    the same model from the same state, it reproduces the nominal exactly, so a candidate is the
//!    nominal prefix followed by a backup rollout from the nominal state at T_S;
//! 3. T_S = (1 − i/N) T_H, i = 0..N−1, largest first; the first robustly valid candidate is committed
//!    (3.54); if none is, the previous committed trajectory stays (3.55).
//!
//! Robust validity (Def. 3.13), as checked here on the piecewise-linear reference (see `trajectory`):
//! - (3.59) the candidate starts at x̂(t_k) (by construction);
//! - (3.60) for each sample interval [t_j, t_{j+1}], the tube of radius R around the reference segment
//!   [p_j, p_{j+1}] is in S(t) on that interval iff every point of the segment has clearance ≥ R over
//!   the interval, which is checked as `segment_clearance_over(t_j, t_{j+1}, p_j, p_{j+1}) ≥ R`:
//!   the exact segment-to-set clearance for the shapes of `safe_set` (for a polygonal zone, whenever
//!   the segment misses it), sound for any `SafeSet`, with no sampling gap. It replaces the disc
//!   test `clearance_over(m) ≥ R + h` (the disc of half length h about the midpoint m), which is
//!   sound but rejects a 75 m step along a wall unless its midpoint is 40.8 m away at R = 3.3 m;
//! - (3.61)/(3.62) the final state is settled in the backup set and its rest region is R + r inside
//!   S(t) for all t ≥ t_{k,B} (`BackupController::in_backup_set`);
//! - inter-agent separation: against every neighbour's committed trajectory, the distance between the
//!   discs containing the two references over each interval is ≥ d_sep + R + R_j, and after t_{k,B}
//!   the rest region keeps that distance from the neighbour's remaining segments and its rest region.
//!   Because an agent commits only against the neighbours' *current* commitments, and commitments are
//!   made one at a time (the fleet must serialise them, e.g. through the server), every pair of current
//!   commitments was checked by whichever of the two came later: two agents that each stay within their
//!   tube never come closer than d_sep. The separation geometry is `clarity_server::mission::plan`'s
//!   ([`segment_gap`](crate::trajectory::PositionTrack::segment_gap) and
//!   [`rest_gap`](crate::trajectory::PositionTrack::rest_gap)), so the server's arbiter
//!   (`Plan::separation_from`) accepts whatever gatekeeper accepted against the same neighbours; when
//!   the arbiter refuses a commitment anyway (a neighbour committed in between), [`Gatekeeper::revert`]
//!   restores the previous committed trajectory, which is what (3.55) would have kept.
//!
//! The hot path allocates nothing after the first two commits: nominal, candidate, committed and
//! previous committed trajectories live in buffers owned by the [`Gatekeeper`].

use crate::backup::BackupController;
use crate::model::RobotModel;
use crate::safe_set::SafeSet;
use crate::trajectory::{Disc, Trajectory};
use clarity_server::mission::plan::{Conflict, Plan};
use nalgebra::Vector2;
use std::time::{Duration, Instant};
use thiserror::Error;

/// A gatekeeper configuration is invalid; names the field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum GatekeeperError {
    /// The named parameter is out of range.
    #[error("{field}: {reason} (got {value})")]
    Parameter {
        /// Parameter name.
        field: &'static str,
        /// What is required.
        reason: &'static str,
        /// Offending value.
        value: f64,
    },
}

/// `value < needed`, with NaN counting as short: a check that cannot be evaluated fails.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn short_of(value: f64, needed: f64) -> bool {
    !(value >= needed)
}

fn param(field: &'static str, reason: &'static str, value: f64) -> GatekeeperError {
    GatekeeperError::Parameter {
        field,
        reason,
        value,
    }
}

/// The robust margins of Def. 3.13: the tube radius R = β(r, 0) + γ(w̄) and the estimation-error
/// bound r. The backup set must be R + r inside the safe set (3.62).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobustMargins {
    tube: f64,
    estimation: f64,
}

impl RobustMargins {
    /// Declares R (m) and r (m) directly. Requires 0 ≤ r ≤ R: at t_k the error is ≤ r and the ISS bound
    /// gives ‖x − p‖ ≤ β(r, 0) + γ(w̄) with β(r, 0) ≥ r, so R < r would be no bound at all.
    pub fn new(tube: f64, estimation: f64) -> Result<Self, GatekeeperError> {
        if !(estimation.is_finite() && estimation >= 0.0) {
            return Err(param("estimation", "must be finite and >= 0", estimation));
        }
        if !(tube.is_finite() && tube >= estimation) {
            return Err(param("tube", "must be finite and >= estimation", tube));
        }
        Ok(Self { tube, estimation })
    }

    /// From a linear ISS tracking bound ‖x(t) − p(t)‖ ≤ c_β e^{−λ(t−t_k)} ‖x(t_k) − p(t_k)‖ + c_γ w̄
    /// (Def. 3.8): R = c_β r + c_γ w̄ with w̄ = max(d̄, v̄) the declared disturbance bound.
    pub fn from_iss(
        estimation: f64,
        beta_gain: f64,
        disturbance: f64,
        gamma_gain: f64,
    ) -> Result<Self, GatekeeperError> {
        if !(beta_gain.is_finite() && beta_gain >= 1.0) {
            return Err(param("beta_gain", "must be finite and >= 1", beta_gain));
        }
        if !(disturbance.is_finite() && disturbance >= 0.0) {
            return Err(param("disturbance", "must be finite and >= 0", disturbance));
        }
        if !(gamma_gain.is_finite() && gamma_gain >= 0.0) {
            return Err(param("gamma_gain", "must be finite and >= 0", gamma_gain));
        }
        Self::new(
            beta_gain * estimation + gamma_gain * disturbance,
            estimation,
        )
    }

    /// R (m).
    pub fn tube(&self) -> f64 {
        self.tube
    }
    /// r (m).
    pub fn estimation(&self) -> f64 {
        self.estimation
    }
    /// R + r (m), the backup-set margin.
    pub fn backup(&self) -> f64 {
        self.tube + self.estimation
    }
}

/// gatekeeper parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GatekeeperConfig {
    /// Nominal horizon T_H (s); a whole number of steps.
    pub horizon: f64,
    /// Backup horizon T_B (s), > 0; a whole number of steps.
    pub backup_horizon: f64,
    /// Integration and sample step (s).
    pub dt: f64,
    /// Number of candidates N ≥ 1.
    pub candidates: usize,
    /// Robust margins R, r.
    pub margins: RobustMargins,
    /// Minimum inter-agent distance d_sep (m), ≥ 0.
    pub separation: f64,
}

fn whole_steps(field: &'static str, span: f64, dt: f64) -> Result<usize, GatekeeperError> {
    let n = span / dt;
    let r = n.round();
    if !(span.is_finite() && span > 0.0) || (n - r).abs() > 1e-9 * n.max(1.0) || r < 1.0 {
        return Err(param(
            field,
            "must be a positive whole number of steps dt",
            span,
        ));
    }
    Ok(r as usize)
}

/// The nominal planner whose rollout is the nominal trajectory (the coverage controllers implement it).
/// Called once per step of length dt with the planning state; the input is held over that step.
pub trait NominalPolicy<M: RobotModel> {
    /// Input at (t, x).
    fn input(&mut self, t: f64, x: &M::State) -> M::Input;
}

impl<M: RobotModel, F: FnMut(f64, &M::State) -> M::Input> NominalPolicy<M> for F {
    fn input(&mut self, t: f64, x: &M::State) -> M::Input {
        self(t, x)
    }
}

/// A committed trajectory p_k^com.
#[derive(Debug, Clone, PartialEq)]
pub struct Committed<S> {
    trajectory: Trajectory<S>,
    switch_time: f64,
    tube_radius: f64,
}

impl<S: Copy> Committed<S> {
    /// The trajectory (nominal prefix, then backup), starting at the time it was committed.
    pub fn trajectory(&self) -> &Trajectory<S> {
        &self.trajectory
    }
    /// The switch duration T_S (s) after its start at which it hands over to the backup controller.
    pub fn switch_time(&self) -> f64 {
        self.switch_time
    }
    /// Time at which the backup controller takes over (s).
    pub fn switch_at(&self) -> f64 {
        self.trajectory.t0() + self.switch_time
    }
    /// What the fleet needs to keep clear of this agent.
    pub fn neighbour_plan(&self) -> Plan {
        Plan {
            track: self.trajectory.track().clone(),
            tube_radius: self.tube_radius,
        }
    }
}

/// Why a candidate was not robustly valid.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rejection {
    /// (3.60) the tube leaves the safe set on the interval starting at `time`; `clearance` is the
    /// segment's clearance over the interval (< R).
    LeavesSafeSet {
        /// Start of the offending interval (s).
        time: f64,
        /// Clearance available to the tube (m).
        clearance: f64,
    },
    /// (3.61) the backup controller had not settled at the end of T_B (e.g. still moving).
    BackupNotSettled {
        /// End time t_{k,B} (s).
        time: f64,
    },
    /// (3.62) the rest region is not R + r inside the safe set for all later time.
    BackupSetTooClose {
        /// Clearance of the rest region (m).
        clearance: f64,
        /// R + r (m).
        required: f64,
    },
    /// The references come within d_sep + R + R_j of a neighbour's.
    TooCloseToNeighbour {
        /// Index of the neighbour in the slice passed to `step`.
        neighbour: usize,
        /// Start of the offending interval (s); t_{k,B} for the rest phase.
        time: f64,
        /// Lower bound on the reference distance (m).
        distance: f64,
        /// d_sep + R + R_j (m).
        required: f64,
    },
    /// A neighbour's committed trajectory starts after `time`, so nothing is known about it then.
    NeighbourUnknown {
        /// Index of the neighbour.
        neighbour: usize,
        /// Time (s).
        time: f64,
    },
    /// The rollout produced a non-finite state at `time` (or the estimate itself was not finite).
    NonFinite {
        /// Time (s).
        time: f64,
    },
}

/// The result for one candidate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CandidateOutcome {
    /// Its switch duration T_S (s).
    pub switch_time: f64,
    /// `None` if robustly valid.
    pub rejection: Option<Rejection>,
}

/// What gatekeeper did in one iteration.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decision {
    /// A candidate was committed with this T_S (s).
    Committed {
        /// T_S (s).
        switch_time: f64,
    },
    /// No candidate was valid; the previous committed trajectory stays (3.55).
    Held,
    /// No candidate was valid and nothing had been committed before: the agent must not move.
    NoneValid,
}

/// Per-iteration report.
#[derive(Debug, Clone, PartialEq)]
pub struct GatekeeperReport {
    /// t_k (s).
    pub time: f64,
    /// The decision.
    pub decision: Decision,
    /// Candidates in the order tried (largest T_S first), up to and including the committed one.
    pub candidates: Vec<CandidateOutcome>,
    /// Wall-clock time of the iteration.
    pub compute_time: Duration,
}

/// gatekeeper for model `M` with backup controller `B`.
#[derive(Debug)]
pub struct Gatekeeper<M: RobotModel, B> {
    model: M,
    backup: B,
    config: GatekeeperConfig,
    n_h: usize,
    n_b: usize,
    nominal: Vec<M::State>,
    nominal_pos: Vec<Vector2<f64>>,
    tail: Vec<M::State>,
    tail_pos: Vec<Vector2<f64>>,
    committed: Option<Committed<M::State>>,
    /// The committed trajectory before the last commit (and, once two commits were made, the buffer
    /// the next commit is written into: the two are swapped on commit).
    previous: Option<Committed<M::State>>,
    /// Whether the last commit was made by `step` and not yet reverted.
    revertible: bool,
    report: GatekeeperReport,
    /// Per neighbour, a disc containing its whole reference from t_k on (a cheap far-away test).
    neighbour_bounds: Vec<Option<Disc>>,
}

impl<M: RobotModel, B: BackupController<M>> Gatekeeper<M, B> {
    /// Validates the configuration and allocates every buffer.
    pub fn new(model: M, backup: B, config: GatekeeperConfig) -> Result<Self, GatekeeperError> {
        if !(config.dt.is_finite() && config.dt > 0.0) {
            return Err(param("dt", "must be finite and > 0", config.dt));
        }
        let n_h = whole_steps("horizon", config.horizon, config.dt)?;
        let n_b = whole_steps("backup_horizon", config.backup_horizon, config.dt)?;
        if config.candidates == 0 || config.candidates > n_h {
            return Err(param(
                "candidates",
                "must be between 1 and the number of nominal steps",
                config.candidates as f64,
            ));
        }
        if !(config.separation.is_finite() && config.separation >= 0.0) {
            return Err(param(
                "separation",
                "must be finite and >= 0",
                config.separation,
            ));
        }
        Ok(Self {
            model,
            backup,
            n_h,
            n_b,
            nominal: Vec::with_capacity(n_h + 1),
            nominal_pos: Vec::with_capacity(n_h + 1),
            tail: Vec::with_capacity(n_b + 1),
            tail_pos: Vec::with_capacity(n_b + 1),
            committed: None,
            previous: None,
            revertible: false,
            neighbour_bounds: Vec::new(),
            report: GatekeeperReport {
                time: f64::NAN,
                decision: Decision::NoneValid,
                candidates: Vec::with_capacity(config.candidates),
                compute_time: Duration::ZERO,
            },
            config,
        })
    }

    /// The planning model.
    pub fn model(&self) -> &M {
        &self.model
    }
    /// Plans the candidates of later iterations with `model` and `backup` (a lower speed bound in
    /// strong wind, say). The committed trajectory stays: it was robustly valid for all future time
    /// when it was committed, whichever model planned it, so Thm 3.8 still holds.
    pub fn set_planning_model(&mut self, model: M, backup: B) {
        self.model = model;
        self.backup = backup;
    }
    /// The backup controller.
    pub fn backup(&self) -> &B {
        &self.backup
    }
    /// The configuration.
    pub fn config(&self) -> &GatekeeperConfig {
        &self.config
    }
    /// The current committed trajectory, if any.
    pub fn committed(&self) -> Option<&Committed<M::State>> {
        self.committed.as_ref()
    }
    /// The last iteration's report.
    pub fn report(&self) -> &GatekeeperReport {
        &self.report
    }
    /// The positions of the last nominal rollout (from the step's estimate, every dt), whether or not
    /// a candidate built on it was committed: what the agent wanted to do.
    pub fn nominal_positions(&self) -> &[Vector2<f64>] {
        &self.nominal_pos
    }
    /// The switch durations searched, largest first: T_S = (1 − i/N) T_H on the step grid.
    pub fn switch_steps(&self) -> impl Iterator<Item = usize> + '_ {
        let n = self.config.candidates;
        (0..n).map(move |i| (n - i) * self.n_h / n)
    }

    /// Base case of Thm 3.8: commits the pure backup trajectory from x0 (T_S = 0) if it is robustly
    /// valid, so that the agent has a committed trajectory before its first `step`. On failure
    /// nothing changes and the reason is returned.
    pub fn initialize<S: SafeSet + ?Sized>(
        &mut self,
        t0: f64,
        x0: M::State,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<(), Rejection> {
        if !(t0.is_finite() && self.model.is_finite(&x0)) {
            return Err(Rejection::NonFinite { time: t0 });
        }
        self.nominal.clear();
        self.nominal.push(x0);
        self.nominal_pos.clear();
        self.nominal_pos.push(self.model.position(&x0));
        self.bound_neighbours(t0, neighbours);
        self.check_tail(t0, 0, safe, neighbours)?;
        self.commit(t0, 0)?;
        self.revertible = false;
        Ok(())
    }

    /// One iteration of Algorithm 3.1 at time `t_k` from the estimate `x_hat`.
    pub fn step<P, S>(
        &mut self,
        t_k: f64,
        x_hat: M::State,
        policy: &mut P,
        safe: &S,
        neighbours: &[Plan],
    ) -> &GatekeeperReport
    where
        P: NominalPolicy<M> + ?Sized,
        S: SafeSet + ?Sized,
    {
        let start = Instant::now();
        self.report.time = t_k;
        self.report.candidates.clear();
        self.revertible = false;
        let decision = self.search(t_k, x_hat, policy, safe, neighbours);
        self.report.decision = decision;
        self.report.compute_time = start.elapsed();
        &self.report
    }

    /// Undoes the last commit made by [`Gatekeeper::step`] (the server's arbiter refused it): the
    /// previous committed trajectory is restored exactly and the report's decision becomes
    /// [`Decision::Held`] ([`Decision::NoneValid`] if that step had made the first commit ever).
    /// Returns `false`, changing nothing, if there is nothing to undo: no commit by `step` since the
    /// last revert or `initialize`, or the last step held.
    ///
    /// Thm 3.8 still holds: the previous committed trajectory was robustly valid for all future time
    /// when it was committed, so holding it is what (3.55) does when no candidate is valid. Allocates
    /// nothing (the two trajectories are swapped).
    pub fn revert(&mut self) -> bool {
        if !self.revertible {
            return false;
        }
        std::mem::swap(&mut self.committed, &mut self.previous);
        self.revertible = false;
        self.report.decision = if self.committed.is_some() {
            Decision::Held
        } else {
            Decision::NoneValid
        };
        true
    }

    fn search<P, S>(
        &mut self,
        t_k: f64,
        x_hat: M::State,
        policy: &mut P,
        safe: &S,
        neighbours: &[Plan],
    ) -> Decision
    where
        P: NominalPolicy<M> + ?Sized,
        S: SafeSet + ?Sized,
    {
        let dt = self.config.dt;
        let not_valid = if self.committed.is_some() {
            Decision::Held
        } else {
            Decision::NoneValid
        };
        if !(t_k.is_finite() && self.model.is_finite(&x_hat)) {
            self.report.candidates.push(CandidateOutcome {
                switch_time: self.config.horizon,
                rejection: Some(Rejection::NonFinite { time: t_k }),
            });
            return not_valid;
        }

        self.bound_neighbours(t_k, neighbours);
        // Nominal rollout from the estimate (3.59), and the first nominal interval that fails the
        // tube or separation check: a prefix of n_S intervals is valid iff n_S ≤ that index, so the
        // prefix is checked once for all N candidates.
        self.nominal.clear();
        self.nominal_pos.clear();
        self.nominal.push(x_hat);
        self.nominal_pos.push(self.model.position(&x_hat));
        let mut prefix_failure: Option<(usize, Rejection)> = None;
        let mut x = x_hat;
        for j in 0..self.n_h {
            let t = t_k + j as f64 * dt;
            let u = policy.input(t, &x);
            let next = self.model.step(t, &x, u, dt);
            if !self.model.is_finite(&next) {
                prefix_failure = Some((j, Rejection::NonFinite { time: t + dt }));
                break;
            }
            let (a, b) = (self.nominal_pos[j], self.model.position(&next));
            self.nominal.push(next);
            self.nominal_pos.push(b);
            if let Err(r) = self.check_segment(t, a, b, safe, neighbours) {
                prefix_failure = Some((j, r));
                break;
            }
            x = next;
        }

        let n = self.config.candidates;
        for i in 0..n {
            let n_s = (n - i) * self.n_h / n;
            let switch_time = n_s as f64 * dt;
            let rejection = match prefix_failure {
                Some((j, r)) if n_s > j => Some(r),
                _ => self.check_tail(t_k, n_s, safe, neighbours).err(),
            };
            let rejection = rejection.or_else(|| self.commit(t_k, n_s).err());
            self.report.candidates.push(CandidateOutcome {
                switch_time,
                rejection,
            });
            if rejection.is_none() {
                self.revertible = true;
                return Decision::Committed { switch_time };
            }
        }
        not_valid
    }

    fn bound_neighbours(&mut self, t_k: f64, neighbours: &[Plan]) {
        self.neighbour_bounds.clear();
        self.neighbour_bounds.extend(
            neighbours
                .iter()
                .map(|nb| nb.track.envelope(t_k, f64::INFINITY)),
        );
    }

    /// (3.60) and separation on one sample interval [t, t + dt] whose reference runs from a to b.
    fn check_segment<S: SafeSet + ?Sized>(
        &self,
        t: f64,
        a: Vector2<f64>,
        b: Vector2<f64>,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<(), Rejection> {
        let dt = self.config.dt;
        let tube = self.config.margins.tube();
        let clearance = safe.segment_clearance_over(t, t + dt, &a, &b);
        if short_of(clearance, tube) {
            return Err(Rejection::LeavesSafeSet { time: t, clearance });
        }
        // The separation geometry is the server arbiter's: the same segment on the same interval.
        for (idx, nb) in neighbours.iter().enumerate() {
            let required = self.config.separation + tube + nb.tube_radius;
            // The bound on everything the neighbour does from t_k on skips the finer test when far.
            let bound = self.neighbour_bounds.get(idx).and_then(Option::as_ref);
            nb.track
                .segment_gap((a, b), t, t + dt, bound, required)
                .map_err(|c| neighbour_rejection(idx, c))?;
        }
        Ok(())
    }

    /// Rolls the backup controller out from nominal sample `n_s` over T_B into the tail buffer and
    /// checks the tail's intervals, the backup set (3.61-3.62) and the rest-phase separation.
    fn check_tail<S: SafeSet + ?Sized>(
        &mut self,
        t_k: f64,
        n_s: usize,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<(), Rejection> {
        let dt = self.config.dt;
        let x_s = self.nominal[n_s];
        self.tail.clear();
        self.tail_pos.clear();
        self.tail.push(x_s);
        self.tail_pos.push(self.nominal_pos[n_s]);
        let mut x = x_s;
        for j in 0..self.n_b {
            // Sample times on the committed trajectory's own grid t_k + i dt, as the arbiter steps it.
            let t = t_k + (n_s + j) as f64 * dt;
            let u = self.backup.input(&self.model, t, &x, dt);
            let next = self.model.step(t, &x, u, dt);
            if !self.model.is_finite(&next) {
                return Err(Rejection::NonFinite { time: t + dt });
            }
            let (a, b) = (self.tail_pos[j], self.model.position(&next));
            self.tail.push(next);
            self.tail_pos.push(b);
            self.check_segment(t, a, b, safe, neighbours)?;
            x = next;
        }
        let t_b = t_k + (n_s + self.n_b) as f64 * dt;
        if !self.backup.is_settled(&self.model, &x) {
            return Err(Rejection::BackupNotSettled { time: t_b });
        }
        let required = self.config.margins.backup();
        let clearance = self.backup.backup_set_clearance(&self.model, t_b, &x, safe);
        if short_of(clearance, required) {
            return Err(Rejection::BackupSetTooClose {
                clearance,
                required,
            });
        }
        let rest = self.rest_of(&x);
        let tube = self.config.margins.tube();
        for (idx, nb) in neighbours.iter().enumerate() {
            let required = self.config.separation + tube + nb.tube_radius;
            nb.track
                .rest_gap(rest, t_b, required)
                .map_err(|c| neighbour_rejection(idx, c))?;
        }
        Ok(())
    }

    /// The rest region, enlarged to contain the final sample so the track's invariant holds.
    fn rest_of(&self, x: &M::State) -> Disc {
        let rest = self.backup.rest_region(&self.model, x);
        let d = (self.model.position(x) - rest.center).norm();
        Disc {
            center: rest.center,
            radius: rest.radius.max(d),
        }
    }

    /// Commits nominal[0..=n_s] followed by the tail (3.54). The new trajectory is written into the
    /// spare buffer (the one before the previous commit), which is then swapped in, so the previous
    /// committed trajectory stays intact for [`Gatekeeper::revert`]. On error the committed trajectory
    /// is unchanged.
    fn commit(&mut self, t_k: f64, n_s: usize) -> Result<(), Rejection> {
        let dt = self.config.dt;
        let x_end = self.tail[self.tail.len() - 1];
        let rest = self.rest_of(&x_end);
        let tube_radius = self.config.margins.tube();
        let switch_time = n_s as f64 * dt;
        // Every sample was checked finite by the rollouts above, so writing cannot fail; if it somehow
        // did, the candidate is rejected rather than committed unchecked.
        let invalid = |_| Rejection::NonFinite { time: t_k };
        match &mut self.previous {
            Some(c) => {
                c.trajectory
                    .assign(
                        t_k,
                        dt,
                        &self.nominal[..=n_s],
                        &self.nominal_pos[..=n_s],
                        rest,
                    )
                    .map_err(invalid)?;
                c.trajectory
                    .extend(&self.tail[1..], &self.tail_pos[1..])
                    .map_err(invalid)?;
                c.switch_time = switch_time;
                c.tube_radius = tube_radius;
            }
            None => {
                let mut states = Vec::with_capacity(self.n_h + self.n_b + 1);
                states.extend_from_slice(&self.nominal[..=n_s]);
                states.extend_from_slice(&self.tail[1..]);
                let mut positions = Vec::with_capacity(self.n_h + self.n_b + 1);
                positions.extend_from_slice(&self.nominal_pos[..=n_s]);
                positions.extend_from_slice(&self.tail_pos[1..]);
                let trajectory =
                    Trajectory::new(t_k, dt, states, positions, rest).map_err(invalid)?;
                self.previous = Some(Committed {
                    trajectory,
                    switch_time,
                    tube_radius,
                });
            }
        }
        std::mem::swap(&mut self.committed, &mut self.previous);
        Ok(())
    }
}

/// A separation conflict with neighbour `idx` as a candidate rejection.
fn neighbour_rejection(idx: usize, conflict: Conflict) -> Rejection {
    match conflict {
        Conflict::TooClose {
            time,
            distance,
            required,
        } => Rejection::TooCloseToNeighbour {
            neighbour: idx,
            time,
            distance,
            required,
        },
        Conflict::Unknown { time } => Rejection::NeighbourUnknown {
            neighbour: idx,
            time,
        },
    }
}
