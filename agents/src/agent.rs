//! One robot's loop: coverage controller → gatekeeper → commit → track (thesis Alg. 3.1 around the
//! controllers of Ch. 5.2.4). The [`Agent`] does not know whether its [`Vehicle`] is simulated or
//! real: it reads the vehicle's state estimate, plans on the planning model, and hands the vehicle
//! only committed (robustly valid) trajectories to track. No network code: the fleet's shared data
//! (clarity map, visit history, neighbours' commitments) arrive as arguments.
//!
//! A step has two phases so that the server can arbitrate separation between them
//! (`clarity_server::mission::plan`): [`Agent::propose`] runs gatekeeper, and a new commitment is held back
//! from the vehicle until [`Agent::settle`] says whether the server accepted it; a refused one is
//! reverted and the vehicle keeps following the previous commitment. [`Agent::step`] is both phases
//! with acceptance, for a fleet that serialises its commitments some other way.

use crate::backup::BackupController;
use crate::coverage::policy::{CoveragePolicy, VelocityTracking};
use crate::coverage::{CoverageController, CoverageError, CoverageMaps, FleetContext};
use crate::gatekeeper::{Committed, Decision, Gatekeeper, GatekeeperReport, Rejection};
use crate::safe_set::SafeSet;
use clarity_server::mission::plan::Plan;
use nalgebra::Vector2;
use thiserror::Error;

/// One measurement of the field (the wind vector) taken by a vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SensorReading {
    /// Time (s).
    pub time: f64,
    /// Where it was taken (m).
    pub position: Vector2<f64>,
    /// The measured field value (m/s, both wind components).
    pub value: Vector2<f64>,
}

/// What an agent needs from a vehicle, simulated or real.
pub trait Vehicle<S> {
    /// The current state estimate x̂ (its error is within the gatekeeper's declared margin r).
    fn state(&self) -> S;
    /// Track this committed trajectory from now on (until the next one arrives).
    fn follow(&mut self, committed: &Committed<S>);
    /// The newest measurement, if one was taken since the last call.
    fn read_sensor(&mut self) -> Option<SensorReading>;
}

/// Why an agent step could not run.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AgentError {
    /// The controller refused the maps or fleet data.
    #[error(transparent)]
    Coverage(#[from] CoverageError),
    /// No valid initial commitment exists at the vehicle's state (Thm 3.8's base case fails).
    #[error("no robustly valid initial commitment: {0:?}")]
    NoInitialCommitment(Rejection),
    /// `step` was called before a successful `initialize`.
    #[error("the agent has no committed trajectory; call initialize first")]
    NotInitialized,
    /// `propose` was called while the previous proposal was neither accepted nor refused: either
    /// guess could leave the vehicle and the server's record of this agent disagreeing.
    #[error("the previous proposal is not settled; call settle first")]
    ProposalPending,
}

/// What one agent step did.
#[derive(Debug, Clone, PartialEq)]
pub struct AgentStep {
    /// gatekeeper's decision.
    pub decision: Decision,
    /// A measurement taken since the last step, if any.
    pub reading: Option<SensorReading>,
}

/// One robot: its planning model inside `gatekeeper`, its coverage controller and its vehicle.
#[derive(Debug)]
pub struct Agent<M: VelocityTracking, B, C, V> {
    /// A copy of gatekeeper's planning model for the nominal policy (gatekeeper is borrowed mutably
    /// while the policy runs).
    model: M,
    gatekeeper: Gatekeeper<M, B>,
    controller: C,
    vehicle: V,
    inner_gain: f64,
    /// `propose` committed and `settle` has not been called yet.
    pending: bool,
}

impl<M, B, C, V> Agent<M, B, C, V>
where
    M: VelocityTracking + Clone,
    B: BackupController<M>,
    C: CoverageController,
    V: Vehicle<M::State>,
{
    /// An agent; `inner_gain` (1/s, > 0) is the velocity inner loop of higher-order models.
    pub fn new(
        gatekeeper: Gatekeeper<M, B>,
        controller: C,
        vehicle: V,
        inner_gain: f64,
    ) -> Result<Self, AgentError> {
        Ok(Self {
            model: gatekeeper.model().clone(),
            gatekeeper,
            controller,
            vehicle,
            inner_gain: crate::coverage::positive("inner_loop_gain", inner_gain)?,
            pending: false,
        })
    }

    /// Commits the backup trajectory from the vehicle's state (Thm 3.8's p_0) and hands it over.
    pub fn initialize<S: SafeSet + ?Sized>(
        &mut self,
        t0: f64,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<(), AgentError> {
        let x0 = self.vehicle.state();
        self.gatekeeper
            .initialize(t0, x0, safe, neighbours)
            .map_err(AgentError::NoInitialCommitment)?;
        if let Some(c) = self.gatekeeper.committed() {
            self.vehicle.follow(c);
        }
        Ok(())
    }

    /// One iteration at `t`: the controller on the current maps proposes the nominal, gatekeeper
    /// commits a robustly valid candidate or holds, and the vehicle is given the (new or held)
    /// committed trajectory. Then the newest measurement is read. `propose` then `settle(true)`.
    pub fn step<S: SafeSet + ?Sized>(
        &mut self,
        t: f64,
        maps: CoverageMaps<'_>,
        fleet: FleetContext<'_>,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<AgentStep, AgentError> {
        let mut step = self.propose(t, maps, fleet, safe, neighbours)?;
        step.decision = self.settle(true);
        Ok(step)
    }

    /// First phase of an iteration at `t`: the controller on the current maps proposes the nominal
    /// and gatekeeper commits a robustly valid candidate or holds. A new commitment is *not* handed to
    /// the vehicle yet: it is the [`Agent::proposal`] for the server's arbiter, and [`Agent::settle`]
    /// must be called before the next `propose`. Then the newest measurement is read.
    pub fn propose<S: SafeSet + ?Sized>(
        &mut self,
        t: f64,
        maps: CoverageMaps<'_>,
        fleet: FleetContext<'_>,
        safe: &S,
        neighbours: &[Plan],
    ) -> Result<AgentStep, AgentError> {
        if self.gatekeeper.committed().is_none() {
            return Err(AgentError::NotInitialized);
        }
        if self.pending {
            return Err(AgentError::ProposalPending);
        }
        let x_hat = self.vehicle.state();
        let mut policy = CoveragePolicy::new(
            &self.model,
            &mut self.controller,
            maps,
            fleet,
            self.inner_gain,
        )?;
        let decision = self
            .gatekeeper
            .step(t, x_hat, &mut policy, safe, neighbours)
            .decision;
        self.pending = matches!(decision, Decision::Committed { .. });
        Ok(AgentStep {
            decision,
            reading: self.vehicle.read_sensor(),
        })
    }

    /// Second phase: whether the server accepted the proposal. Accepted, the vehicle follows the new
    /// commitment; refused, gatekeeper reverts to the previous one ([`Gatekeeper::revert`]), which
    /// the vehicle is still following. Returns the final decision ([`Decision::Held`] after a
    /// refusal). With no proposal pending (the step held) nothing changes.
    pub fn settle(&mut self, accepted: bool) -> Decision {
        if std::mem::take(&mut self.pending) {
            if accepted {
                if let Some(c) = self.gatekeeper.committed() {
                    self.vehicle.follow(c);
                }
            } else {
                self.gatekeeper.revert();
            }
        }
        self.gatekeeper.report().decision
    }

    /// The commitment awaiting the server's decision, if `propose` made one that is not settled.
    pub fn proposal(&self) -> Option<Plan> {
        if self.pending {
            self.neighbour_plan()
        } else {
            None
        }
    }

    /// What the fleet needs to keep clear of this agent: gatekeeper's committed plan (between
    /// `propose` and `settle`, the proposal).
    pub fn neighbour_plan(&self) -> Option<Plan> {
        self.gatekeeper.committed().map(|c| c.neighbour_plan())
    }
    /// Plans from the next iteration on with `model` and `backup`
    /// ([`Gatekeeper::set_planning_model`]); the nominal policy uses the same model.
    pub fn set_planning_model(&mut self, model: M, backup: B) {
        self.model = model.clone();
        self.gatekeeper.set_planning_model(model, backup);
    }
    /// The gatekeeper (its committed trajectory and last report).
    pub fn gatekeeper(&self) -> &Gatekeeper<M, B> {
        &self.gatekeeper
    }
    /// The last gatekeeper report.
    pub fn report(&self) -> &GatekeeperReport {
        self.gatekeeper.report()
    }
    /// The vehicle.
    pub fn vehicle(&self) -> &V {
        &self.vehicle
    }
    /// The vehicle, mutably (the simulator advances it between steps).
    pub fn vehicle_mut(&mut self) -> &mut V {
        &mut self.vehicle
    }
    /// The controller.
    pub fn controller(&self) -> &C {
        &self.controller
    }
}
