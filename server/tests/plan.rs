//! Plans and the separation arbiter as a specification: the reference semantics of a position track,
//! soundness of the arbiter against dense sampling of both references (including their rest discs),
//! how far from symmetric it is, and exact, validated JSON round trips.

use clarity_server::ModelError;
use clarity_server::mission::plan::{
    Conflict, Disc, Plan, PlanSpec, PositionTrack, PositionTrackSpec,
};
use nalgebra::Vector2;
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

const TOL: f64 = 1e-9;

fn v(x: f64, y: f64) -> Vector2<f64> {
    Vector2::new(x, y)
}

fn track(t0: f64, dt: f64, pts: &[(f64, f64)], rest_r: f64) -> PositionTrack {
    let positions: Vec<_> = pts.iter().map(|&(x, y)| v(x, y)).collect();
    let last = positions[positions.len() - 1];
    PositionTrack::new(
        t0,
        dt,
        positions,
        Disc {
            center: last,
            radius: rest_r,
        },
    )
    .unwrap()
}

fn plan(t0: f64, dt: f64, pts: &[(f64, f64)], tube_radius: f64) -> Plan {
    Plan::new(track(t0, dt, pts, 0.0), tube_radius).unwrap()
}

/// The field a model error names.
fn field(e: &ModelError) -> &'static str {
    match *e {
        ModelError::NotFinite { field, .. }
        | ModelError::NotPositive { field, .. }
        | ModelError::OutOfRange { field, .. } => field,
        ModelError::Empty { what } => what,
        _ => panic!("unexpected error {e:?}"),
    }
}

#[test]
fn position_interpolates_linearly_and_holds_after_the_end() {
    let tr = track(1.0, 0.5, &[(0.0, 0.0), (1.0, 0.0), (1.0, 2.0)], 0.0);
    assert_eq!(tr.position(0.9), None);
    assert_eq!(tr.position(1.0), Some(v(0.0, 0.0)));
    assert_eq!(tr.position(1.25), Some(v(0.5, 0.0)));
    assert_eq!(tr.position(1.75), Some(v(1.0, 1.0)));
    assert_eq!(tr.position(2.0), Some(v(1.0, 2.0)));
    assert_eq!(tr.position(100.0), Some(v(1.0, 2.0)));
    assert_eq!(tr.t_end(), 2.0);
}

#[test]
fn constructors_reject_bad_input_naming_the_field() {
    let p = vec![Vector2::zeros()];
    let d = Disc::point(Vector2::zeros());
    let bad = |t0: f64, dt: f64, positions: Vec<Vector2<f64>>, rest: Disc| {
        field(&PositionTrack::new(t0, dt, positions, rest).unwrap_err())
    };
    assert_eq!(bad(f64::NAN, 1.0, p.clone(), d), "track.t0");
    assert_eq!(bad(0.0, 0.0, p.clone(), d), "track.dt");
    assert_eq!(bad(0.0, -1.0, p.clone(), d), "track.dt");
    assert_eq!(bad(0.0, f64::INFINITY, p.clone(), d), "track.dt");
    assert_eq!(bad(0.0, 1.0, vec![], d), "track.positions");
    assert_eq!(
        bad(0.0, 1.0, vec![v(0.0, 0.0), v(f64::NAN, 0.0)], d),
        "track.positions"
    );
    let rest = |center, radius| Disc { center, radius };
    assert_eq!(
        bad(0.0, 1.0, p.clone(), rest(v(f64::INFINITY, 0.0), 0.0)),
        "track.rest.center"
    );
    assert_eq!(
        bad(0.0, 1.0, p.clone(), rest(Vector2::zeros(), -0.1)),
        "track.rest.radius"
    );
    assert_eq!(
        bad(0.0, 1.0, p.clone(), rest(Vector2::zeros(), f64::NAN)),
        "track.rest.radius"
    );
    assert_eq!(
        bad(1e308, 1e308, vec![Vector2::zeros(); 3], d),
        "track.t_end"
    );
    let tr = PositionTrack::new(0.0, 1.0, p, d).unwrap();
    assert_eq!(
        field(&Plan::new(tr.clone(), -1.0).unwrap_err()),
        "tube_radius"
    );
    assert_eq!(field(&Plan::new(tr, f64::NAN).unwrap_err()), "tube_radius");
}

#[test]
fn assign_and_extend_validate_in_place() {
    let d = Disc::point(Vector2::zeros());
    let mut tr = PositionTrack::new(0.0, 1.0, vec![v(0.0, 0.0), v(1.0, 0.0)], d).unwrap();
    let before = tr.clone();
    assert!(tr.assign(0.0, 0.0, &[v(0.0, 0.0)], d).is_err());
    assert!(tr.extend(&[v(f64::NAN, 0.0)]).is_err());
    assert_eq!(tr, before);
    tr.assign(5.0, 0.5, &[v(2.0, 2.0)], d).unwrap();
    tr.extend(&[v(3.0, 2.0), v(3.0, 3.0)]).unwrap();
    assert_eq!(
        tr,
        PositionTrack::new(5.0, 0.5, vec![v(2.0, 2.0), v(3.0, 2.0), v(3.0, 3.0)], d).unwrap()
    );
}

proptest! {
    #[test]
    fn envelope_and_cover_contain_the_reference_at_every_time(
        pts in proptest::collection::vec((-10.0..10.0f64, -10.0..10.0f64), 1..12),
        t0 in -5.0..5.0f64, dt in 0.05..2.0f64, rest_r in 0.0..3.0f64,
        a in 0.0..1.0f64, span in 0.0..3.0f64, past in 0.0..10.0f64
    ) {
        let tr = track(t0, dt, &pts, rest_r);
        let lo = t0 + a * (tr.t_end() - t0 + 1.0);
        let hi = lo + span;
        let env = tr.envelope(lo, hi).unwrap();
        for s in 0..=200 {
            let t = lo + (hi - lo) * s as f64 / 200.0;
            let p = tr.position(t).unwrap();
            prop_assert!((p - env.center).norm() <= env.radius + TOL);
        }
        // Unbounded window reaches the whole rest disc.
        let env_inf = tr.envelope(lo, f64::INFINITY).unwrap();
        prop_assert!((tr.rest().center - env_inf.center).norm() + tr.rest().radius <= env_inf.radius + TOL);
        // cover_from: every later reference position is in some disc, and so is the rest disc.
        let mut discs = Vec::new();
        let known = tr.cover_from(lo, |d| {
            discs.push(d);
            true
        });
        prop_assert!(known);
        for s in 0..=200 {
            let t = lo + (tr.t_end() - lo).max(0.0) * s as f64 / 200.0 + past * (s == 200) as u8 as f64;
            let p = tr.position(t).unwrap();
            prop_assert!(discs.iter().any(|d| (p - d.center).norm() <= d.radius + TOL));
        }
        prop_assert!(tr.envelope(t0 - 0.1, t0).is_none());
    }
}

// ---------------------------------------------------------------------------------------------
// The arbiter.

#[test]
fn crossing_straight_tracks_are_refused_and_parallel_far_apart_ones_pass() {
    // a flies east along y = 0, b flies north along x = 5: both at (5, 0) at t = 5.
    let east: Vec<_> = (0..=10).map(|k| (k as f64, 0.0)).collect();
    let north: Vec<_> = (0..=10).map(|k| (5.0, k as f64 - 5.0)).collect();
    let a = plan(0.0, 1.0, &east, 0.5);
    let b = plan(0.0, 1.0, &north, 0.5);
    match a.separation_from(&b, 0.0, 2.0) {
        Err(Conflict::TooClose {
            time,
            distance,
            required,
        }) => {
            assert!(time <= 5.0 && distance < required, "{time} {distance}");
            assert_eq!(required, 3.0);
        }
        other => panic!("crossing tracks passed: {other:?}"),
    }
    assert!(b.separation_from(&a, 0.0, 2.0).is_err());

    // Parallel, 10 m apart, same speed: the check is exact between samples, so the bound is the
    // gap minus both tubes.
    let shifted: Vec<_> = east.iter().map(|&(x, y)| (x, y + 10.0)).collect();
    let c = plan(0.0, 1.0, &shifted, 0.5);
    let bound = a.separation_from(&c, 0.0, 2.0).unwrap();
    assert!((bound - 9.0).abs() < TOL, "{bound}");
    assert!((c.separation_from(&a, 0.0, 2.0).unwrap() - 9.0).abs() < TOL);
    // ... and refused once the separation asks for more than that.
    assert!(matches!(
        a.separation_from(&c, 0.0, 9.5),
        Err(Conflict::TooClose { .. })
    ));
}

#[test]
fn a_plan_that_starts_later_says_nothing_earlier() {
    let a = plan(0.0, 1.0, &[(0.0, 0.0), (1.0, 0.0)], 0.1);
    let b = plan(2.0, 1.0, &[(100.0, 0.0), (101.0, 0.0)], 0.1);
    assert_eq!(
        a.separation_from(&b, 1.0, 1.0),
        Err(Conflict::Unknown { time: 1.0 })
    );
    assert_eq!(
        b.separation_from(&a, 1.0, 1.0),
        Err(Conflict::Unknown { time: 1.0 })
    );
    assert!(b.separation_from(&a, 2.0, 1.0).is_ok());
    assert!(matches!(
        a.separation_from(&b, f64::NAN, 1.0),
        Err(Conflict::Unknown { .. })
    ));
}

/// A random plan: a walk of `n` samples from `p0` with steps up to `step`, on the grid (t0, dt),
/// with a rest disc near the final sample (containing it if `contains_final`).
fn random_plan(
    rng: &mut StdRng,
    t0: f64,
    dt: f64,
    p0: Vector2<f64>,
    step: f64,
    contains_final: bool,
) -> Plan {
    let n = rng.random_range(1..15);
    let mut p = p0;
    let mut positions = vec![p];
    for _ in 1..n {
        p += v(rng.random_range(-step..step), rng.random_range(-step..step));
        positions.push(p);
    }
    let offset = v(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    let radius: f64 = rng.random_range(0.0..1.5);
    let radius = if contains_final {
        radius.max(offset.norm())
    } else {
        radius
    };
    let rest = Disc {
        center: p + offset,
        radius,
    };
    Plan::new(
        PositionTrack::new(t0, dt, positions, rest).unwrap(),
        rng.random_range(0.0..1.0),
    )
    .unwrap()
}

/// A random pair of plans on their own grids and a check time at or after both starts (or, one time
/// in ten, before one of them).
fn random_case(seed: u64) -> (Plan, Plan, f64, f64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let one = |rng: &mut StdRng| {
        let t0 = rng.random_range(-3.0..3.0);
        let dt = rng.random_range(0.05..1.5);
        let p0 = v(rng.random_range(0.0..15.0), rng.random_range(0.0..15.0));
        let contains_final = rng.random_bool(0.5);
        random_plan(rng, t0, dt, p0, 3.0, contains_final)
    };
    let a = one(&mut rng);
    let b = one(&mut rng);
    let latest = a.track.t0().max(b.track.t0());
    let t = if rng.random_bool(0.1) {
        latest - rng.random_range(0.01..1.0)
    } else {
        latest + rng.random_range(0.0..8.0) * rng.random::<f64>()
    };
    (a, b, t, rng.random_range(0.0..4.0))
}

/// Where a plan's reference can be at time t (not before t0): a point while it moves, afterwards
/// the final sample or anywhere in the rest disc.
fn at(plan: &Plan, t: f64) -> Vec<Disc> {
    let tr = &plan.track;
    let p = Disc::point(tr.position(t).unwrap());
    if t <= tr.t_end() {
        vec![p]
    } else {
        vec![p, tr.rest()]
    }
}

/// Brute force: the smallest distance between the two references at dense instants from t until
/// both have long been at rest, including every sample time of either.
fn sampled_min_distance(a: &Plan, b: &Plan, t: f64) -> (f64, f64) {
    let last = a.track.t_end().max(b.track.t_end());
    let mut times: Vec<f64> = (0..=2000)
        .map(|s| t + (last - t).max(0.0) * s as f64 / 2000.0)
        .collect();
    for tr in [&a.track, &b.track] {
        times.extend(
            (0..tr.positions().len())
                .map(|k| tr.t0() + k as f64 * tr.dt())
                .filter(|&s| s >= t),
        );
    }
    times.extend([last + 1e-6, last + 1e3]);
    let mut worst = (f64::INFINITY, t);
    for &s in &times {
        for da in at(a, s) {
            for db in at(b, s) {
                let d = (da.center - db.center).norm() - da.radius - db.radius;
                if d < worst.0 {
                    worst = (d, s);
                }
            }
        }
    }
    worst
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// (a) Soundness: when the check passes, no instant shows the references closer than
    /// d_sep + R_a + R_b, and the returned bound is below every sampled distance minus both tubes.
    #[test]
    fn a_passed_check_is_never_contradicted_by_dense_sampling(seed in any::<u64>()) {
        let (a, b, t, sep) = random_case(seed);
        if let Ok(bound) = a.separation_from(&b, t, sep) {
            let required = sep + a.tube_radius + b.tube_radius;
            let (d, when) = sampled_min_distance(&a, &b, t);
            prop_assert!(d >= required - TOL, "references {d} m apart at t = {when}, {required} required");
            prop_assert!(bound >= sep - TOL, "bound {bound} below the separation {sep}");
            prop_assert!(d - a.tube_radius - b.tube_radius >= bound - TOL, "bound {bound} is not a lower bound ({d})");
        }
    }
}

/// Non-vacuity of the random cases: passes, refusals for distance and for missing knowledge.
#[test]
fn random_arbitration_cases_exercise_every_outcome() {
    let (mut pass, mut close, mut unknown) = (0, 0, 0);
    for seed in 0..2000 {
        let (a, b, t, sep) = random_case(seed);
        match a.separation_from(&b, t, sep) {
            Ok(_) => pass += 1,
            Err(Conflict::TooClose { .. }) => close += 1,
            Err(Conflict::Unknown { .. }) => unknown += 1,
        }
    }
    eprintln!("{pass} passed, {close} too close, {unknown} unknown");
    assert!(
        pass > 400 && close > 400 && unknown > 100,
        "{pass} passed, {close} too close, {unknown} unknown"
    );
}

/// The largest half segment length of a plan.
fn max_half_segment(p: &Plan) -> f64 {
    p.track
        .positions()
        .windows(2)
        .map(|w| 0.5 * (w[1] - w[0]).norm())
        .fold(0.0, f64::max)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 2000, ..ProptestConfig::default() })]

    /// (b) How symmetric: on a common time grid (b starts a whole number of steps before a, the
    /// grids are exact in binary) and with rest discs that contain the final sample (as gatekeeper's
    /// do), a check that passes one way passes the other way once the separation is reduced by the
    /// two longest half segments. Off a common grid there is no such bound (see the next test), which
    /// is why the server checks only the proposer's direction.
    #[test]
    fn on_a_common_grid_the_reverse_check_passes_within_the_segment_lengths(seed in any::<u64>()) {
        let mut rng = StdRng::seed_from_u64(seed);
        let dt = [0.25, 0.5, 1.0][rng.random_range(0..3)];
        let t = rng.random_range(0..10) as f64;
        let behind = rng.random_range(0..8) as f64 * dt;
        let pa = v(rng.random_range(0.0..20.0), rng.random_range(0.0..20.0));
        let pb = v(rng.random_range(0.0..20.0), rng.random_range(0.0..20.0));
        let a = random_plan(&mut rng, t, dt, pa, 2.0, true);
        let b = random_plan(&mut rng, t - behind, dt, pb, 2.0, true);
        let sep = rng.random_range(0.0..4.0);
        if a.separation_from(&b, t, sep).is_ok() {
            let slack = max_half_segment(&a) + max_half_segment(&b);
            let reverse = b.separation_from(&a, t, sep - slack - TOL);
            prop_assert!(reverse.is_ok(), "{reverse:?} with slack {slack}");
        }
    }
}

#[test]
fn the_check_is_exact_between_samples_on_any_grid() {
    // a dashes past the origin 5 m away, 8 m in 2 s on a fine grid; b hovers at the origin on a
    // coarse grid (one segment of 2 s). Both references are linear between samples, so on each piece
    // of the common time line their difference is a segment: both directions find the 5 m exactly,
    // where discs about the segments found 5 − 0.2 m one way and 1 m the other.
    let dash: Vec<_> = (0..=20).map(|k| (-4.0 + 0.4 * k as f64, 5.0)).collect();
    let a = plan(0.0, 0.1, &dash, 0.0);
    let b = plan(0.0, 2.0, &[(0.0, 0.0), (0.0, 0.0)], 0.0);
    let ab = a.separation_from(&b, 0.0, 3.0).unwrap();
    let ba = b.separation_from(&a, 0.0, 3.0).unwrap();
    assert!((ab - 5.0).abs() < TOL, "{ab}");
    assert!((ba - 5.0).abs() < TOL, "{ba}");
    // Two drones passing each other 120 m apart at 15 m/s on 5 s steps (75 m segments) keep a
    // 56.6 m requirement; the disc test saw 120 − 75 = 45 m and refused them.
    let west: Vec<_> = (0..=6).map(|k| (450.0 - 75.0 * k as f64, 120.0)).collect();
    let east: Vec<_> = (0..=6).map(|k| (75.0 * k as f64, 0.0)).collect();
    let (w, e) = (plan(0.0, 5.0, &west, 3.28), plan(0.0, 5.0, &east, 3.28));
    let gap = w.separation_from(&e, 0.0, 50.0).unwrap();
    assert!((gap - (120.0 - 2.0 * 3.28)).abs() < 1e-9, "{gap}");
}

// ---------------------------------------------------------------------------------------------
// The wire form.

/// Every number in a plan, as bits.
fn bits(p: &Plan) -> Vec<u64> {
    let tr = &p.track;
    let mut b = vec![
        tr.t0().to_bits(),
        tr.dt().to_bits(),
        tr.rest().center.x.to_bits(),
        tr.rest().center.y.to_bits(),
        tr.rest().radius.to_bits(),
        p.tube_radius.to_bits(),
    ];
    b.extend(
        tr.positions()
            .iter()
            .flat_map(|q| [q.x.to_bits(), q.y.to_bits()]),
    );
    b
}

/// Exact round trips need serde_json's `float_roundtrip` feature: without it, the parser rounds
/// twice and about one 17-digit decimal in ten comes back one ulp off.
#[test]
fn serde_json_parses_floats_exactly() {
    let x = 180.179_334_388_384_18_f64;
    let back: f64 = serde_json::from_str(&serde_json::to_string(&x).unwrap()).unwrap();
    assert_eq!(
        back.to_bits(),
        x.to_bits(),
        "serde_json is built without its `float_roundtrip` feature, so plans do not round-trip \
         exactly; enable it wherever plans are parsed"
    );
}

fn finite() -> impl Strategy<Value = f64> {
    use proptest::num::f64::{NEGATIVE, NORMAL, POSITIVE, SUBNORMAL, ZERO};
    POSITIVE | NEGATIVE | NORMAL | SUBNORMAL | ZERO
}

fn non_negative() -> impl Strategy<Value = f64> {
    use proptest::num::f64::{NORMAL, POSITIVE, SUBNORMAL, ZERO};
    POSITIVE | NORMAL | SUBNORMAL | ZERO
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]

    /// (c) Every valid plan comes back from JSON bit for bit.
    #[test]
    fn plans_round_trip_through_json_bit_for_bit(
        t0 in -1e6..1e6f64, dt in 1e-3..1e3f64,
        positions in proptest::collection::vec((finite(), finite()), 1..20),
        center in (finite(), finite()), radius in non_negative(), tube in non_negative(),
    ) {
        let positions = positions.into_iter().map(|(x, y)| v(x, y)).collect();
        let rest = Disc { center: v(center.0, center.1), radius };
        let p = Plan::new(PositionTrack::new(t0, dt, positions, rest).unwrap(), tube).unwrap();
        let json = serde_json::to_string(&p).unwrap();
        let back: Plan = serde_json::from_str(&json).unwrap();
        prop_assert_eq!(bits(&back), bits(&p), "{}", json);
    }
}

#[test]
fn the_wire_form_is_the_documented_one() {
    let json = r#"{"track": {"t0": 1.5, "dt": 0.25, "positions": [[0, 1], [2.5, -3]],
                   "rest": {"center": [2.5, -3], "radius": 0.5}}, "tube_radius": 0.75}"#;
    let p: Plan = serde_json::from_str(json).unwrap();
    let expected = Plan::new(
        PositionTrack::new(
            1.5,
            0.25,
            vec![v(0.0, 1.0), v(2.5, -3.0)],
            Disc {
                center: v(2.5, -3.0),
                radius: 0.5,
            },
        )
        .unwrap(),
        0.75,
    )
    .unwrap();
    assert_eq!(p, expected);
    let value: serde_json::Value = serde_json::to_value(&expected).unwrap();
    assert_eq!(value["track"]["positions"][1][0], 2.5);
    assert_eq!(value["track"]["rest"]["radius"], 0.5);
    assert_eq!(value["tube_radius"], 0.75);
}

/// (c) Invalid plans are refused on the way in, and the error names the field.
#[test]
fn invalid_plans_are_refused_naming_the_field() {
    let json = |t0: &str, dt: &str, positions: &str, radius: &str, tube: &str| {
        format!(
            r#"{{"track": {{"t0": {t0}, "dt": {dt}, "positions": {positions},
                 "rest": {{"center": [0, 0], "radius": {radius}}}}}, "tube_radius": {tube}}}"#
        )
    };
    let ok = json("0", "1", "[[0, 0]]", "0", "0");
    assert!(serde_json::from_str::<Plan>(&ok).is_ok());
    for (input, field) in [
        (json("0", "0", "[[0, 0]]", "0", "0"), "track.dt"),
        (json("0", "-1", "[[0, 0]]", "0", "0"), "track.dt"),
        (json("0", "1", "[]", "0", "0"), "track.positions"),
        (json("0", "1", "[[0, 0]]", "-0.5", "0"), "track.rest.radius"),
        (json("0", "1", "[[0, 0]]", "0", "-2"), "tube_radius"),
    ] {
        let err = serde_json::from_str::<Plan>(&input)
            .unwrap_err()
            .to_string();
        assert!(err.contains(field), "{input}: {err}");
    }
    // JSON has no non-finite numbers: an overflowing literal is refused by the parser itself, and
    // a missing number does not default to anything.
    assert!(serde_json::from_str::<Plan>(&json("1e999", "1", "[[0, 0]]", "0", "0")).is_err());
    assert!(serde_json::from_str::<Plan>(&json("null", "1", "[[0, 0]]", "0", "0")).is_err());
    assert!(serde_json::from_str::<Plan>(r#"{"track": {"t0": 0, "dt": 1}}"#).is_err());
    // Non-finite values from any other source are refused by the same validation.
    let spec = |t0: f64, position: [f64; 2]| PositionTrackSpec {
        t0,
        dt: 1.0,
        positions: vec![position],
        rest: Disc::point(Vector2::zeros()),
    };
    let err = PositionTrack::try_from(spec(f64::NAN, [0.0, 0.0])).unwrap_err();
    assert_eq!(field(&err), "track.t0");
    let err = PositionTrack::try_from(spec(0.0, [0.0, f64::INFINITY])).unwrap_err();
    assert_eq!(field(&err), "track.positions");
    let track = PositionTrack::try_from(spec(0.0, [0.0, 0.0])).unwrap();
    let err = Plan::try_from(PlanSpec {
        track,
        tube_radius: f64::INFINITY,
    })
    .unwrap_err();
    assert_eq!(field(&err), "tube_radius");
}
