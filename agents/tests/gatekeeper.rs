//! gatekeeper as a specification: robust validity of every commitment (Def. 3.13), safety and
//! separation of the closed loop under bounded disturbance and estimation error (Thm 3.8), exact
//! following of a safe nominal, and holding when no candidate is valid (3.55).

mod common;

use clarity_agents::backup::{HoverSingle, StopDouble};
use clarity_agents::gatekeeper::{
    Decision, Gatekeeper, GatekeeperConfig, Rejection, RobustMargins,
};
use clarity_agents::model::{DoubleIntegrator, SingleIntegrator, Unicycle, di, rollout};
use clarity_agents::safe_set::{Boundary, Geofence, SafeRegion};
use clarity_server::mission::plan::Plan;
use clarity_server::thesis::{HEIGHT_M, WIDTH_M};
use common::*;
use nalgebra::{Vector2, Vector4};
use proptest::prelude::*;

fn open_field() -> SafeRegion {
    SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::new(0.0, 0.0), Vector2::new(100.0, 100.0)).unwrap(),
    ))
}

#[test]
fn gatekeeper_follows_the_nominal_exactly_when_it_is_safe() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    // Single integrator.
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(
        m.clone(),
        HoverSingle::new(&m).unwrap(),
        config(2.0, 1.0, margins),
    )
    .unwrap();
    let policy = |t: f64, _: &Vector2<f64>| Vector2::new(0.8, 0.3 * t.sin());
    let x0 = Vector2::new(50.0, 50.0);
    let report = gk.step(3.0, x0, &mut { policy }, &open_field(), &[]);
    assert_eq!(report.decision, Decision::Committed { switch_time: 2.0 });
    assert_eq!(
        report.candidates.len(),
        1,
        "the first (T_S = T_H) candidate is taken"
    );
    let mut expected = [Vector2::zeros(); 21];
    rollout(&m, policy, 3.0, x0, 0.1, &mut expected);
    let c = gk.committed().unwrap();
    assert_eq!(
        &c.trajectory().states()[..21],
        &expected[..],
        "bit-for-bit the nominal"
    );
    assert_eq!(c.switch_at(), 5.0);

    // Double integrator.
    let m = DoubleIntegrator::new(1.5, 2.0).unwrap();
    let b = StopDouble::new(&m, StopDouble::DEFAULT_TOLERANCE).unwrap();
    let mut gk = Gatekeeper::new(m.clone(), b, config(2.0, 2.0, margins)).unwrap();
    let policy = |_: f64, x: &Vector4<f64>| Vector2::new(0.5, -0.2) - di::velocity(x);
    let x0 = di::state(Vector2::new(50.0, 50.0), Vector2::new(1.0, 0.0));
    let report = gk.step(0.0, x0, &mut { policy }, &open_field(), &[]);
    assert_eq!(report.decision, Decision::Committed { switch_time: 2.0 });
    let mut expected = [Vector4::zeros(); 21];
    rollout(&m, policy, 0.0, x0, 0.1, &mut expected);
    let c = gk.committed().unwrap();
    assert_eq!(&c.trajectory().states()[..21], &expected[..]);
    // The backup tail ends at rest (exact dead-beat braking).
    assert!(di::velocity(&c.trajectory().final_state()).norm() < 1e-12);
}

#[test]
fn gatekeeper_holds_the_last_committed_trajectory_when_no_candidate_is_valid() {
    // A wall at x = 0, R = 0.2, r = 0.1: the backup set must be 0.3 from it.
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(
        m.clone(),
        HoverSingle::new(&m).unwrap(),
        config(2.0, 1.0, margins),
    )
    .unwrap();
    let region = open_field();
    // Nothing committed yet and every candidate invalid: NoneValid, nothing stored.
    let mut into_wall = |_: f64, _: &Vector2<f64>| Vector2::new(-1.0, 0.0);
    let r = gk.step(0.0, Vector2::new(0.25, 50.0), &mut into_wall, &region, &[]);
    assert_eq!(r.decision, Decision::NoneValid);
    assert!(gk.committed().is_none());

    // Commit a hover 0.35 from the wall (valid: 0.35 ≥ R + r).
    gk.initialize(0.0, Vector2::new(0.35, 50.0), &region, &[])
        .unwrap();
    let before = gk.committed().cloned().unwrap();
    // The estimate jumps by r towards the wall (the true state is still within r of it). Every
    // candidate now starts 0.25 from the wall and heads into it: none is valid, so the last committed
    // trajectory must stay — it is still the safe one (the true state tracks it).
    let report = gk
        .step(0.5, Vector2::new(0.25, 50.0), &mut into_wall, &region, &[])
        .clone();
    assert_eq!(report.decision, Decision::Held);
    assert_eq!(report.candidates.len(), 10);
    assert!(
        report
            .candidates
            .iter()
            .all(|c| matches!(c.rejection, Some(Rejection::LeavesSafeSet { .. }))),
        "{:?}",
        report.candidates
    );
    assert_eq!(gk.committed(), Some(&before));
    // The switch times searched are (1 − i/N) T_H, largest first.
    let ts: Vec<f64> = report.candidates.iter().map(|c| c.switch_time).collect();
    let expected: Vec<f64> = (0..10).map(|i| (10 - i) as f64 * 0.2).collect();
    for (a, b) in ts.iter().zip(&expected) {
        assert!((a - b).abs() < 1e-12, "{ts:?}");
    }
}

#[test]
fn gatekeeper_cuts_the_nominal_before_a_wall_and_stops_in_time() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = DoubleIntegrator::new(1.0, 2.0).unwrap();
    let b = StopDouble::new(&m, StopDouble::DEFAULT_TOLERANCE).unwrap();
    let mut gk = Gatekeeper::new(m, b, config(2.0, 2.0, margins)).unwrap();
    let region = open_field();
    // 1 m/s towards a wall 1.5 m away, accelerating: braking from 1 m/s takes 0.5 m.
    let x0 = di::state(Vector2::new(1.5, 50.0), Vector2::new(-1.0, 0.0));
    let mut push = |_: f64, _: &Vector4<f64>| Vector2::new(-1.0, 0.0);
    let report = gk.step(0.0, x0, &mut push, &region, &[]).clone();
    let Decision::Committed { switch_time } = report.decision else {
        panic!("{report:?}");
    };
    assert!(switch_time < 2.0 && switch_time > 0.0, "{switch_time}");
    assert!(
        report.candidates[..report.candidates.len() - 1]
            .iter()
            .all(|c| c.rejection.is_some())
    );
    let c = gk.committed().unwrap();
    let v = oracle_violation(c, &region, &[], margins, 0.5);
    assert!(v.is_none(), "{v:?}");
}

/// The thesis drone (15 m/s single integrator, ΔT = 5 s, R = 3.3 m) flying
/// along a wall 10 m away. Each 75 m step's tube stays 10 − R = 6.7 m clear of the wall, so the whole
/// nominal is committed; the disc test (midpoint clearance − 37.5 m ≥ R) rejected every step and the
/// drone never moved.
#[test]
fn a_drone_flying_along_a_wall_at_15_m_s_commits_its_whole_nominal() {
    let margins = RobustMargins::new(3.3, 1.0).unwrap();
    let m = SingleIntegrator::new(15.0).unwrap();
    let cfg = GatekeeperConfig {
        horizon: 20.0,
        backup_horizon: 5.0,
        dt: 5.0,
        candidates: 4,
        margins,
        separation: 0.0,
    };
    let mut gk = Gatekeeper::new(m.clone(), HoverSingle::new(&m).unwrap(), cfg).unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::new(0.0, 0.0), Vector2::new(WIDTH_M, HEIGHT_M)).unwrap(),
    ));
    let mut along = |_: f64, _: &Vector2<f64>| Vector2::new(15.0, 0.0);
    let x0 = Vector2::new(5_000.0, 10.0);
    gk.initialize(0.0, x0, &region, &[]).unwrap();
    let report = gk.step(0.0, x0, &mut along, &region, &[]).clone();
    assert_eq!(
        report.decision,
        Decision::Committed { switch_time: 20.0 },
        "{:?}",
        report.candidates
    );
    let c = gk.committed().unwrap();
    let end = c.trajectory().track().position(20.0).unwrap();
    assert!((end - Vector2::new(5_300.0, 10.0)).norm() < 1e-9, "{end:?}");
    let v = oracle_violation(c, &region, &[], margins, 0.0);
    assert!(v.is_none(), "{v:?}");
    // 2 m from the wall the tube (R = 3.3 m) does not fit: the rejection reports the segment's
    // clearance, 2 m (the disc test reported −35.5 m).
    let mut gk = Gatekeeper::new(m.clone(), HoverSingle::new(&m).unwrap(), cfg).unwrap();
    let report = gk.step(0.0, Vector2::new(5_000.0, 2.0), &mut along, &region, &[]);
    assert_eq!(report.decision, Decision::NoneValid);
    let Some(Rejection::LeavesSafeSet { time, clearance }) = report.candidates[0].rejection else {
        panic!("{:?}", report.candidates);
    };
    assert_eq!((time, clearance), (0.0, 2.0));
    // Along the opposite wall too, heading −x.
    let x1 = Vector2::new(8_000.0, 6_290.0);
    let mut back = |_: f64, _: &Vector2<f64>| Vector2::new(-15.0, 0.0);
    gk.initialize(5.0, x1, &region, &[]).unwrap();
    let report = gk.step(5.0, x1, &mut back, &region, &[]);
    assert_eq!(report.decision, Decision::Committed { switch_time: 20.0 });
}

#[test]
fn a_neighbour_in_the_way_cuts_the_plan_and_is_reported() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(
        m.clone(),
        HoverSingle::new(&m).unwrap(),
        config(2.0, 1.0, margins),
    )
    .unwrap();
    // A neighbour hovering 1.5 m ahead: going straight at it must stop short.
    let nb = Plan {
        track: clarity_agents::trajectory::PositionTrack::new(
            0.0,
            0.1,
            vec![Vector2::new(51.5, 50.0)],
            clarity_agents::trajectory::Disc::point(Vector2::new(51.5, 50.0)),
        )
        .unwrap(),
        tube_radius: 0.2,
    };
    let mut ahead = |_: f64, _: &Vector2<f64>| Vector2::new(1.0, 0.0);
    let report = gk.step(
        0.0,
        Vector2::new(50.0, 50.0),
        &mut ahead,
        &open_field(),
        std::slice::from_ref(&nb),
    );
    assert!(matches!(report.decision, Decision::Committed { switch_time } if switch_time < 1.0));
    assert!(matches!(
        report.candidates[0].rejection,
        Some(Rejection::TooCloseToNeighbour { neighbour: 0, .. })
    ));
    let v = oracle_violation(gk.committed().unwrap(), &open_field(), &[nb], margins, 0.5);
    assert!(v.is_none(), "{v:?}");
}

#[test]
fn bad_configurations_are_rejected_by_field() {
    let m = SingleIntegrator::new(1.0).unwrap();
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let bad = |f: fn(&mut GatekeeperConfig)| {
        let mut c = config(2.0, 1.0, margins);
        f(&mut c);
        Gatekeeper::new(m.clone(), HoverSingle, c).unwrap_err()
    };
    let field = |e: clarity_agents::gatekeeper::GatekeeperError| match e {
        clarity_agents::gatekeeper::GatekeeperError::Parameter { field, .. } => field,
    };
    assert_eq!(field(bad(|c| c.horizon = 2.05)), "horizon");
    assert_eq!(field(bad(|c| c.backup_horizon = 0.0)), "backup_horizon");
    assert_eq!(field(bad(|c| c.candidates = 0)), "candidates");
    assert_eq!(field(bad(|c| c.dt = f64::NAN)), "dt");
    assert_eq!(field(bad(|c| c.separation = -1.0)), "separation");
    assert!(RobustMargins::new(0.05, 0.1).is_err(), "R < r is no bound");
    let iss = RobustMargins::from_iss(0.1, 1.0, 0.2, 0.5).unwrap();
    assert!((iss.tube() - 0.2).abs() < 1e-15 && (iss.backup() - 0.3).abs() < 1e-15);
}

#[test]
fn non_finite_estimates_and_policies_never_commit_nan() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(m.clone(), HoverSingle, config(2.0, 1.0, margins)).unwrap();
    let mut nan = |_: f64, _: &Vector2<f64>| Vector2::new(f64::NAN, 1.0);
    let r = gk.step(
        0.0,
        Vector2::new(f64::NAN, 1.0),
        &mut nan,
        &open_field(),
        &[],
    );
    assert_eq!(r.decision, Decision::NoneValid);
    // A NaN input is saturated to a finite one, so the commitment is finite.
    gk.step(0.0, Vector2::new(50.0, 50.0), &mut nan, &open_field(), &[]);
    let c = gk.committed().unwrap();
    assert!(
        c.trajectory()
            .states()
            .iter()
            .all(|x| x.iter().all(|v| v.is_finite()))
    );
}

/// Non-vacuity of the random cases: they must produce full commits, cuts, holds and refusals.
#[test]
fn random_validity_cases_exercise_every_decision() {
    let mut tally = Tally::default();
    for seed in 0..300 {
        validity_case::<SingleIntegrator>(seed, &mut tally).unwrap();
        validity_case::<DoubleIntegrator>(seed, &mut tally).unwrap();
    }
    eprintln!("{tally:?}");
    assert!(
        tally.full > 100 && tally.cut > 100 && tally.held > 20 && tally.none_valid > 20,
        "{tally:?}"
    );
}

/// A property's failure, with the case's message.
fn fail(e: impl std::fmt::Display) -> TestCaseError {
    TestCaseError::fail(e.to_string())
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 600, ..ProptestConfig::default() })]

    #[test]
    fn committed_trajectory_is_always_robustly_valid_single_integrator(seed in any::<u64>()) {
        let mut t = Tally::default();
        validity_case::<SingleIntegrator>(seed, &mut t).map_err(fail)?;
    }

    #[test]
    fn committed_trajectory_is_always_robustly_valid_double_integrator(seed in any::<u64>()) {
        let mut t = Tally::default();
        validity_case::<DoubleIntegrator>(seed, &mut t).map_err(fail)?;
    }

    #[test]
    fn committed_trajectory_is_always_robustly_valid_unicycle(seed in any::<u64>()) {
        let mut t = Tally::default();
        validity_case::<Unicycle>(seed, &mut t).map_err(fail)?;
    }
}

#[test]
#[ignore = "stress: 100,000 random cases per model; run with --ignored --release"]
fn committed_trajectory_is_always_robustly_valid_stress() {
    let mut tally = Tally::default();
    for seed in 0..100_000u64 {
        let s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
        validity_case::<SingleIntegrator>(s, &mut tally).unwrap();
        validity_case::<DoubleIntegrator>(s, &mut tally).unwrap();
        validity_case::<Unicycle>(s, &mut tally).unwrap();
    }
    eprintln!("{tally:?}");
}

/// Every number of a committed trajectory, as bits.
fn committed_bits(c: &clarity_agents::gatekeeper::Committed<Vector2<f64>>) -> Vec<u64> {
    let tr = c.trajectory();
    let rest = tr.track().rest();
    let mut b = vec![
        tr.t0().to_bits(),
        tr.dt().to_bits(),
        c.switch_time().to_bits(),
        rest.center.x.to_bits(),
        rest.center.y.to_bits(),
        rest.radius.to_bits(),
    ];
    for (x, p) in tr.states().iter().zip(tr.track().positions()) {
        b.extend([x.x, x.y, p.x, p.y].map(f64::to_bits));
    }
    b
}

#[test]
fn revert_restores_the_previous_commitment_bit_for_bit() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(
        m.clone(),
        HoverSingle::new(&m).unwrap(),
        config(2.0, 1.0, margins),
    )
    .unwrap();
    let region = open_field();
    let mut east = |_: f64, _: &Vector2<f64>| Vector2::new(1.0, 0.2);
    // Nothing to undo before anything was committed, nor after initialize.
    assert!(!gk.revert());
    gk.initialize(0.0, Vector2::new(50.0, 50.0), &region, &[])
        .unwrap();
    assert!(!gk.revert());
    let initial = committed_bits(gk.committed().unwrap());

    // Commit, revert: back to the initial commitment exactly, reported as held.
    let d = gk
        .step(0.0, Vector2::new(50.1, 50.0), &mut east, &region, &[])
        .decision;
    assert!(matches!(d, Decision::Committed { .. }));
    assert_ne!(committed_bits(gk.committed().unwrap()), initial);
    assert!(gk.revert());
    assert_eq!(committed_bits(gk.committed().unwrap()), initial);
    assert_eq!(gk.report().decision, Decision::Held);
    assert!(!gk.revert(), "revert twice");
    assert_eq!(committed_bits(gk.committed().unwrap()), initial);

    // The two buffers keep their roles over commit/commit/revert/commit/revert cycles.
    let mut x = 50.0;
    let mut step = |gk: &mut Gatekeeper<SingleIntegrator, HoverSingle>, t: f64| {
        x += 0.3;
        let d = gk
            .step(t, Vector2::new(x, 50.0), &mut east, &region, &[])
            .decision;
        assert!(matches!(d, Decision::Committed { .. }));
        committed_bits(gk.committed().unwrap())
    };
    let _c1 = step(&mut gk, 1.0);
    let c2 = step(&mut gk, 2.0);
    let _c3 = step(&mut gk, 3.0);
    assert!(gk.revert());
    assert_eq!(committed_bits(gk.committed().unwrap()), c2);
    let _c4 = step(&mut gk, 4.0);
    assert!(gk.revert());
    assert_eq!(committed_bits(gk.committed().unwrap()), c2);
    let c5 = step(&mut gk, 5.0);
    let c6 = step(&mut gk, 6.0);
    assert_ne!(c5, c6);
    assert!(gk.revert());
    assert_eq!(committed_bits(gk.committed().unwrap()), c5);

    // Nothing to undo after a step that held.
    let mut west = |_: f64, _: &Vector2<f64>| Vector2::new(-1.0, 0.0);
    let held = gk
        .step(7.0, Vector2::new(0.1, 50.0), &mut west, &region, &[])
        .decision;
    assert_eq!(held, Decision::Held);
    assert!(!gk.revert());
    assert_eq!(committed_bits(gk.committed().unwrap()), c5);
}

#[test]
fn reverting_the_first_commitment_ever_leaves_nothing_committed() {
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let m = SingleIntegrator::new(1.0).unwrap();
    let mut gk = Gatekeeper::new(m.clone(), HoverSingle, config(2.0, 1.0, margins)).unwrap();
    let mut east = |_: f64, _: &Vector2<f64>| Vector2::new(1.0, 0.0);
    let d = gk
        .step(0.0, Vector2::new(50.0, 50.0), &mut east, &open_field(), &[])
        .decision;
    assert!(matches!(d, Decision::Committed { .. }));
    assert!(gk.revert());
    assert!(gk.committed().is_none());
    assert_eq!(gk.report().decision, Decision::NoneValid);
}

/// Up to three neighbours within a few metres of `p`, slow, on their own grids, started at or before
/// `t_now`: commitments among them are cut short by separation, close to the arbiter's boundary.
fn crowd(rng: &mut rand::rngs::StdRng, p: Vector2<f64>, t_now: f64) -> Vec<Plan> {
    use rand::Rng;
    (0..rng.random_range(1..4))
        .map(|_| {
            let dt = [0.1, 0.05, 0.13, 0.2][rng.random_range(0..4)];
            let n = rng.random_range(1..40);
            let p0 = p + in_ball(rng, 4.0);
            let v = unit(rng) * rng.random_range(0.0..1.0);
            let positions: Vec<_> = (0..n).map(|k| p0 + v * (k as f64 * dt)).collect();
            let last = positions[n - 1];
            let rest = clarity_agents::trajectory::Disc {
                center: last,
                radius: rng.random_range(0.0..0.5),
            };
            Plan {
                track: clarity_agents::trajectory::PositionTrack::new(
                    t_now - rng.random_range(0.0..1.0),
                    dt,
                    positions,
                    rest,
                )
                .unwrap(),
                tube_radius: rng.random_range(0.0..0.3),
            }
        })
        .collect()
}

/// What the arbiter cases checked.
#[derive(Debug, Clone, Copy, Default)]
struct ArbiterChecks {
    /// Commitments checked against at least one neighbour.
    checked: usize,
    /// Those of them that had a longer candidate refused for coming too close to a neighbour (so
    /// the commitment is near the boundary).
    cut: usize,
}

/// The server's arbiter refused a commitment gatekeeper had accepted.
#[derive(Debug, thiserror::Error)]
#[error("seed {seed}: arbiter refused against {neighbour}: {conflict}")]
struct ArbiterRefused {
    seed: u64,
    neighbour: usize,
    conflict: clarity_server::mission::plan::Conflict,
}

/// One random case for the arbiter: gatekeeper iterations among random neighbours; every commitment
/// must pass the server's arbiter against every neighbour it was checked against.
fn arbiter_case<M: ScenarioModel>(seed: u64) -> Result<ArbiterChecks, ArbiterRefused> {
    use rand::Rng;
    let mut rng = rng(seed);
    let (model, backup) = M::build();
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let cfg = config(2.0, 2.0, margins);
    let region = random_region(&mut rng);
    let (lo, hi) = bbox(&region);
    let p0 = point_in(&mut rng, lo, hi);
    let neighbours = if rng.random_bool(0.5) {
        crowd(&mut rng, p0, 0.0)
    } else {
        random_neighbours(&mut rng, &region, 0.0)
    };
    let policy = M::policy(&mut rng, lo, hi, &model);
    let mut gk = Gatekeeper::new(model.clone(), backup, cfg).unwrap();
    let x0 = M::start(&mut rng, p0, &model);
    let (mut x_hat, mut t) = (x0, 0.0);
    let mut checks = ArbiterChecks::default();
    for _ in 0..5 {
        let mut pol = |tt: f64, x: &M::State| policy(tt, x);
        let report = gk.step(t, x_hat, &mut pol, &region, &neighbours);
        let decision = report.decision;
        let near = report
            .candidates
            .iter()
            .any(|c| matches!(c.rejection, Some(Rejection::TooCloseToNeighbour { .. })));
        if let (Decision::Committed { .. }, Some(c)) = (decision, gk.committed()) {
            let proposal = c.neighbour_plan();
            for (j, nb) in neighbours.iter().enumerate() {
                proposal
                    .separation_from(nb, t, cfg.separation)
                    .map_err(|conflict| ArbiterRefused {
                        seed,
                        neighbour: j,
                        conflict,
                    })?;
            }
            checks.checked += usize::from(!neighbours.is_empty());
            checks.cut += usize::from(near);
        }
        t += 0.5;
        x_hat = match gk.committed() {
            Some(c) => {
                let x = c.trajectory().state_at_or_before(t + 1e-9).unwrap();
                M::estimate(&mut rng, &x, margins.estimation(), &model)
            }
            None => x0,
        };
    }
    Ok(checks)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    #[test]
    fn a_commitment_gatekeeper_accepts_is_accepted_by_the_arbiter(seed in any::<u64>()) {
        arbiter_case::<SingleIntegrator>(seed).map_err(fail)?;
        arbiter_case::<DoubleIntegrator>(seed).map_err(fail)?;
        arbiter_case::<Unicycle>(seed).map_err(fail)?;
    }
}

/// Non-vacuity: the arbiter cases do check commitments against neighbours.
#[test]
fn arbiter_cases_check_commitments_against_neighbours() {
    let (mut checked, mut cut) = (0, 0);
    for seed in 0..200 {
        for c in [
            arbiter_case::<SingleIntegrator>(seed).unwrap(),
            arbiter_case::<Unicycle>(seed).unwrap(),
        ] {
            checked += c.checked;
            cut += c.cut;
        }
    }
    eprintln!("{checked} commitments checked against neighbours, {cut} cut short by one");
    assert!(checked > 300 && cut > 50, "{checked} checked, {cut} cut");
}
