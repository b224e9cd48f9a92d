//! The agent loop closed around toy vehicles: coverage controller → gatekeeper → commit → track.
//!
//! The toy vehicle is a single integrator with a gust d (‖d‖ ≤ d̄) and an estimation error η
//! (‖η‖ ≤ r), tracking the committed reference with u = ṗ_ref + k (p_ref − x̂). As in
//! `closed_loop.rs`, the error then stays within R = r + d̄/k under explicit Euler with k h ≤ 1, and the
//! test asserts that bound too. The clarity map evolves by math.md §4 (q̇ = S(1 − q)² − D(q),
//! composed from `SensingModel`), so the controllers keep moving the fleet around a no-fly zone.

use clarity_agents::agent::{Agent, AgentError, SensorReading, Vehicle};
use clarity_agents::backup::HoverSingle;
use clarity_agents::coverage::direct::{Deficit, DirectConfig, DirectController};
use clarity_agents::coverage::ergodic::{ErgodicConfig, ErgodicController, VisitHistory};
use clarity_agents::coverage::{ClarityView, CoverageController, CoverageMaps, FleetContext};
use clarity_agents::gatekeeper::{
    Committed, Decision, Gatekeeper, GatekeeperConfig, RobustMargins,
};
use clarity_agents::model::SingleIntegrator;
use clarity_agents::safe_set::{
    Boundary, CircularZone, Geofence, SafeRegion, SafeSet, ZoneGeometry,
};
use clarity_server::mission::plan::Plan;
use clarity_server::model::clarity::SensingModel;
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use nalgebra::Vector2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::TAU;

const K: f64 = 0.5; // tracking gain (1/s)
const D_BAR: f64 = 0.5; // gust bound (m/s)
const R_EST: f64 = 2.0; // estimation error bound (m)
const H: f64 = 0.25; // simulation step (s)
const D_SEP: f64 = 30.0;

fn in_ball(rng: &mut StdRng, r: f64) -> Vector2<f64> {
    let a = rng.random_range(0.0..TAU);
    Vector2::new(a.cos(), a.sin()) * (r * rng.random::<f64>().sqrt())
}

struct ToyVehicle {
    x: Vector2<f64>,
    eta: Vector2<f64>,
    t: f64,
    reference: Option<Committed<Vector2<f64>>>,
    rng: StdRng,
    last_reading: Option<SensorReading>,
    max_error: f64,
}

impl ToyVehicle {
    fn new(x: Vector2<f64>, seed: u64) -> Self {
        Self {
            x,
            eta: Vector2::zeros(),
            t: 0.0,
            reference: None,
            rng: StdRng::seed_from_u64(seed),
            last_reading: None,
            max_error: 0.0,
        }
    }

    /// One Euler step of the tracking loop under a random gust; measures every 5 s.
    fn advance(&mut self) {
        let Some(c) = &self.reference else {
            return;
        };
        let tr = c.trajectory();
        let t = self.t;
        let p_ref = tr.position(t).unwrap();
        let v_ref = (tr.position(t + H).unwrap() - p_ref) / H;
        let x_hat = self.x + self.eta;
        let u = v_ref + (p_ref - x_hat) * K;
        self.x += (u + in_ball(&mut self.rng, D_BAR)) * H;
        self.t += H;
        self.eta = in_ball(&mut self.rng, R_EST);
        self.max_error = self
            .max_error
            .max((self.x - tr.position(self.t).unwrap()).norm());
        if (self.t / 5.0).fract() < 1e-9 {
            self.last_reading = Some(SensorReading {
                time: self.t,
                position: self.x,
                value: Vector2::new(3.0, -1.0),
            });
        }
    }
}

impl Vehicle<Vector2<f64>> for ToyVehicle {
    fn state(&self) -> Vector2<f64> {
        self.x + self.eta
    }
    fn follow(&mut self, committed: &Committed<Vector2<f64>>) {
        self.reference = Some(committed.clone());
    }
    fn read_sensor(&mut self) -> Option<SensorReading> {
        self.last_reading.take()
    }
}

fn sensing() -> SensingModel {
    SensingModel::new(
        TemporalKernel::new(Matern::Half, 2.11, 183.0 * 60.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, 400.0).unwrap(),
        0.5,
        5.0,
    )
    .unwrap()
}

/// What a fleet run did.
#[derive(Debug, Clone, Copy)]
struct FleetRun {
    commits: usize,
    /// Distance flown by all agents (m).
    flown: f64,
    /// The smallest clearance from the safe set's boundary any agent reached (m).
    closest: f64,
}

/// The first violation a fleet run met.
#[derive(Debug, thiserror::Error)]
enum Violation {
    #[error(transparent)]
    Agent(#[from] AgentError),
    #[error("no plan")]
    NoPlan,
    #[error("an initialised agent lost its commitment")]
    LostCommitment,
    #[error("tracking error {0} exceeds R")]
    Tracking(f64),
    #[error("left the safe set at t = {t}: {x} ({clearance})")]
    LeftSafeSet {
        t: f64,
        x: Vector2<f64>,
        clearance: f64,
    },
    #[error("agents {i}, {j} {distance} m apart")]
    TooClose { i: usize, j: usize, distance: f64 },
}

/// Runs a fleet of `n` agents for `duration` s with the controllers `make` builds.
fn fleet_run<C: CoverageController>(
    n: usize,
    duration: f64,
    seed: u64,
    mut make: impl FnMut(&Grid) -> C,
    ergodic_history: bool,
) -> Result<FleetRun, Violation> {
    let domain = Domain::from_size(2_000.0, 1_500.0).unwrap();
    let grid = Grid::regular(domain, 100.0, 100.0).unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(2_000.0, 1_500.0)).unwrap(),
    ))
    .with_zone(ZoneGeometry::Circle(
        CircularZone::new(Vector2::new(1_000.0, 750.0), 250.0).unwrap(),
    ));
    let s = sensing();
    let model = SingleIntegrator::new(15.0).unwrap();
    let cfg = GatekeeperConfig {
        horizon: 20.0,
        backup_horizon: 1.0,
        dt: 1.0,
        candidates: 10,
        margins: RobustMargins::new(R_EST + D_BAR / K, R_EST).unwrap(),
        separation: D_SEP,
    };
    let starts = [
        Vector2::new(200.0, 200.0),
        Vector2::new(1_800.0, 1_300.0),
        Vector2::new(300.0, 1_300.0),
    ];
    let mut agents = Vec::new();
    let mut plans: Vec<Plan> = Vec::new();
    for (i, p) in starts.iter().take(n).enumerate() {
        let gk = Gatekeeper::new(model.clone(), HoverSingle::new(&model).unwrap(), cfg).unwrap();
        let mut a = Agent::new(gk, make(&grid), ToyVehicle::new(*p, seed + i as u64), 1.0)?;
        a.initialize(0.0, &region, &plans)?;
        plans.push(a.neighbour_plan().ok_or(Violation::NoPlan)?);
        agents.push(a);
    }
    let mut q = vec![s.prior_clarity(); grid.len()];
    let target = vec![0.8; grid.len()];
    let basis = clarity_agents::coverage::CosineBasis::new(&grid, 8).unwrap();
    let mut history = VisitHistory::new(&basis, Some(600.0)).unwrap();
    let (mut commits, mut flown, mut closest) = (0, 0.0, f64::INFINITY);
    let replan = 5.0;
    let mut t = 0.0;
    while t < duration {
        // Replan every 5 s, one agent at a time against the others' current commitments.
        for i in 0..agents.len() {
            let others: Vec<Plan> = (0..agents.len())
                .filter(|&j| j != i)
                .filter_map(|j| agents[j].neighbour_plan())
                .collect();
            let maps = CoverageMaps::new(
                ClarityView::new("clarity", &grid, &q).unwrap(),
                ClarityView::new("target clarity", &grid, &target).unwrap(),
            )
            .unwrap();
            let fleet =
                FleetContext::new(i, agents.len(), ergodic_history.then_some(&history)).unwrap();
            let step = agents[i].step(t, maps, fleet, &region, &others)?;
            match step.decision {
                Decision::Committed { .. } => commits += 1,
                Decision::Held => {}
                Decision::NoneValid => {
                    return Err(Violation::LostCommitment);
                }
            }
        }
        for _ in 0..(replan / H) as usize {
            let mut positions = Vec::new();
            for a in agents.iter_mut() {
                let before = a.vehicle().x;
                a.vehicle_mut().advance();
                let v = a.vehicle();
                flown += (v.x - before).norm();
                if v.max_error > R_EST + D_BAR / K + 1e-9 {
                    return Err(Violation::Tracking(v.max_error));
                }
                let c = region.clearance(v.t, &v.x);
                closest = f64::min(closest, c);
                if c < 0.0 {
                    return Err(Violation::LeftSafeSet {
                        t: v.t,
                        x: v.x,
                        clearance: c,
                    });
                }
                positions.push(v.x);
            }
            for i in 0..positions.len() {
                for j in 0..i {
                    let d = (positions[i] - positions[j]).norm();
                    if d < D_SEP {
                        return Err(Violation::TooClose { i, j, distance: d });
                    }
                }
            }
            history.record(&positions, H);
            // Clarity map: q̇ = Σ_agents S(r_i, p)(1 − q)² − D(q) (math.md §4), explicit Euler.
            for (c, p) in grid.points().iter().enumerate() {
                let sens: f64 = positions.iter().map(|r| s.sensing([r.x, r.y], *p)).sum();
                let rate = s.clarity_rate(sens, q[c]).unwrap();
                q[c] = (q[c] + H * rate).clamp(0.0, 1.0);
            }
        }
        t += replan;
    }
    Ok(FleetRun {
        commits,
        flown,
        closest,
    })
}

fn direct(grid: &Grid) -> DirectController {
    DirectController::new(
        sensing(),
        grid,
        DirectConfig {
            u_max: 15.0,
            modes: 8,
            sobolev_length: None,
            boundary_time: 5.0,
            deficit: Deficit::OneSided,
        },
    )
    .unwrap()
}

fn ergodic(grid: &Grid) -> ErgodicController {
    ErgodicController::new(
        sensing(),
        grid,
        ErgodicConfig {
            u_max: 15.0,
            modes: 8,
            sobolev_length: None,
            boundary_time: 5.0,
            unreachable_factor: 2.0,
        },
    )
    .unwrap()
}

#[test]
fn agent_closed_loop_with_direct_control_stays_in_the_safe_set_and_apart() {
    for seed in 0..3 {
        let FleetRun {
            commits,
            flown,
            closest,
        } = fleet_run(3, 900.0, seed, direct, false).unwrap();
        eprintln!(
            "direct seed {seed}: {commits} commits, {flown:.0} m flown, closest {closest:.1} m"
        );
        // Non-vacuous: the fleet moved (a hovering fleet is trivially safe) and plans were committed.
        assert!(
            commits > 100 && flown > 10_000.0,
            "{commits} commits, {flown} m"
        );
        // ... and pressed against the geofence or the zone, so gatekeeper had to act.
        assert!(closest < 20.0, "closest approach {closest} m");
    }
}

#[test]
fn agent_closed_loop_with_ergodic_control_stays_in_the_safe_set_and_apart() {
    for seed in 0..3 {
        let FleetRun {
            commits,
            flown,
            closest,
        } = fleet_run(3, 900.0, 10 + seed, ergodic, true).unwrap();
        eprintln!(
            "ergodic seed {seed}: {commits} commits, {flown:.0} m flown, closest {closest:.1} m"
        );
        assert!(
            commits > 100 && flown > 10_000.0,
            "{commits} commits, {flown} m"
        );
        // ... and pressed against the geofence or the zone, so gatekeeper had to act.
        assert!(closest < 20.0, "closest approach {closest} m");
    }
}

#[test]
fn agent_refuses_to_step_before_initialize_and_rejects_mismatched_maps() {
    let model = SingleIntegrator::new(15.0).unwrap();
    let cfg = GatekeeperConfig {
        horizon: 20.0,
        backup_horizon: 1.0,
        dt: 1.0,
        candidates: 10,
        margins: RobustMargins::new(1.0, 0.5).unwrap(),
        separation: 0.0,
    };
    let grid = Grid::regular(Domain::from_size(2_000.0, 1_500.0).unwrap(), 100.0, 100.0).unwrap();
    let other = Grid::regular(Domain::from_size(1_000.0, 1_000.0).unwrap(), 100.0, 100.0).unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(2_000.0, 1_500.0)).unwrap(),
    ));
    let gk = Gatekeeper::new(model.clone(), HoverSingle::new(&model).unwrap(), cfg).unwrap();
    let mut a = Agent::new(
        gk,
        direct(&grid),
        ToyVehicle::new(Vector2::new(500.0, 500.0), 1),
        1.0,
    )
    .unwrap();
    let q = vec![0.5; other.len()];
    let maps = CoverageMaps::new(
        ClarityView::new("clarity", &other, &q).unwrap(),
        ClarityView::new("target clarity", &other, &q).unwrap(),
    )
    .unwrap();
    assert_eq!(
        a.step(0.0, maps, FleetContext::single(), &region, &[]),
        Err(AgentError::NotInitialized)
    );
    a.initialize(0.0, &region, &[]).unwrap();
    assert!(matches!(
        a.step(0.0, maps, FleetContext::single(), &region, &[]),
        Err(AgentError::Coverage(_))
    ));
    // Outside the geofence there is no valid initial commitment.
    let gk = Gatekeeper::new(model.clone(), HoverSingle::new(&model).unwrap(), cfg).unwrap();
    let mut b = Agent::new(
        gk,
        direct(&grid),
        ToyVehicle::new(Vector2::new(-50.0, 500.0), 2),
        1.0,
    )
    .unwrap();
    assert!(matches!(
        b.initialize(0.0, &region, &[]),
        Err(AgentError::NoInitialCommitment(_))
    ));
}

#[test]
fn a_refused_proposal_leaves_the_vehicle_on_the_previous_trajectory() {
    let model = SingleIntegrator::new(15.0).unwrap();
    let cfg = GatekeeperConfig {
        horizon: 20.0,
        backup_horizon: 1.0,
        dt: 1.0,
        candidates: 10,
        margins: RobustMargins::new(R_EST + D_BAR / K, R_EST).unwrap(),
        separation: D_SEP,
    };
    let grid = Grid::regular(Domain::from_size(2_000.0, 1_500.0).unwrap(), 100.0, 100.0).unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(2_000.0, 1_500.0)).unwrap(),
    ));
    let gk = Gatekeeper::new(model.clone(), HoverSingle::new(&model).unwrap(), cfg).unwrap();
    let mut a = Agent::new(
        gk,
        direct(&grid),
        ToyVehicle::new(Vector2::new(500.0, 500.0), 3),
        1.0,
    )
    .unwrap();
    a.initialize(0.0, &region, &[]).unwrap();
    let initial = a.neighbour_plan().unwrap();
    let followed = |a: &Agent<_, _, _, ToyVehicle>| a.vehicle().reference.clone().unwrap();
    let first = followed(&a);
    assert_eq!(a.proposal(), None);

    // Low clarity everywhere: the controller moves, so gatekeeper commits something new.
    let q = vec![sensing().prior_clarity(); grid.len()];
    let target = vec![0.8; grid.len()];
    let maps = CoverageMaps::new(
        ClarityView::new("clarity", &grid, &q).unwrap(),
        ClarityView::new("target clarity", &grid, &target).unwrap(),
    )
    .unwrap();
    let step = a
        .propose(0.0, maps, FleetContext::single(), &region, &[])
        .unwrap();
    assert!(matches!(step.decision, Decision::Committed { .. }));
    let proposal = a.proposal().expect("a pending proposal");
    assert_ne!(proposal, initial);
    assert_eq!(a.neighbour_plan(), Some(proposal));
    assert_eq!(
        followed(&a),
        first,
        "the vehicle must not see an unsettled proposal"
    );
    assert_eq!(
        a.propose(0.0, maps, FleetContext::single(), &region, &[]),
        Err(AgentError::ProposalPending)
    );

    // Refused: gatekeeper reverts, the vehicle keeps following the previous commitment.
    assert_eq!(a.settle(false), Decision::Held);
    assert_eq!(followed(&a), first);
    assert_eq!(a.neighbour_plan(), Some(initial.clone()));
    assert_eq!(a.gatekeeper().committed(), Some(&first));
    assert_eq!(a.proposal(), None);
    assert_eq!(a.settle(true), Decision::Held, "nothing left to settle");
    assert_eq!(followed(&a), first);

    // Accepted: the vehicle follows the new commitment.
    let step = a
        .propose(5.0, maps, FleetContext::single(), &region, &[])
        .unwrap();
    assert!(matches!(step.decision, Decision::Committed { .. }));
    let accepted = a.proposal().unwrap();
    assert!(matches!(a.settle(true), Decision::Committed { .. }));
    assert_eq!(a.neighbour_plan(), Some(accepted));
    assert_eq!(Some(&followed(&a)), a.gatekeeper().committed());
    assert_ne!(followed(&a), first);
}
