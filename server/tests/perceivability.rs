//! The perceivability solver (thesis 5.1.2, math.md §8) against independent oracles: the Riccati
//! solution of a robot that can dwell in the region, travel-then-dwell in still water, the thesis
//! case of Fig. 5.3 and its convergence under grid refinement, refusals of invalid problems, and
//! properties of the value function over random problems. Both schemes are checked.

use clarity_server::preflight::perceivability::{
    Axis, Control, Drift, GridSpec, PerceivabilityError, PerceivabilityProblem, ProblemSpec,
    Region, Robot, Scheme, Sensing, SolverOptions, Start, fig_5_3,
};
use proptest::prelude::*;

mod common;

/// q(t) of q̇ = C²(1 − q)²/R − Q q² by RK4 with a fine step: the oracle, independent of the solver
/// and of the closed forms in `clarity`.
fn clarity_ode(c: f64, r: f64, q_noise: f64, q0: f64, t: f64) -> f64 {
    common::rk4(
        |q| c * c * (1.0 - q) * (1.0 - q) / r - q_noise * q * q,
        q0,
        t,
        1e-3,
    )
}

fn options(scheme: Scheme) -> SolverOptions {
    SolverOptions {
        scheme,
        cfl: scheme.default_cfl(),
        ..SolverOptions::default()
    }
}

const SCHEMES: [Scheme; 2] = [Scheme::SemiLagrangian, Scheme::Upwind];

/// The square [−1, 1]² on an 8 × 8 m grid, R = 2, Q = 0.05, q* = 0.5.
fn square_problem(
    robot: Robot,
    drift: Drift,
    per_m: f64,
    horizon_s: f64,
    scheme: Scheme,
) -> ProblemSpec {
    let n = (8.0 * per_m) as usize + 1;
    ProblemSpec {
        robot,
        drift,
        sensing: Sensing {
            region: Region::Rectangle {
                min: [-1.0, -1.0],
                max: [1.0, 1.0],
            },
            measurement_noise: 2.0,
            process_noise: 0.05,
        },
        horizon_s,
        target_clarity: 0.5,
        grid: GridSpec {
            x: Axis::new(-4.0, 4.0, n),
            y: Axis::new(-4.0, 4.0, n),
            heading_n: matches!(robot, Robot::DubinsBoat { .. }).then_some(16),
            clarity_n: 11,
        },
        options: options(scheme),
    }
}

/// Largest |V(0, x, q) − q(T)| over the nodes whose cell lies in the square (C = 1 there).
fn dwell_error(spec: &ProblemSpec) -> f64 {
    let sol = PerceivabilityProblem::new(spec.clone())
        .unwrap()
        .solve(None)
        .unwrap();
    let (xs, ys, _, qs) = sol.axes();
    let [_, _, nh, _] = sol.shape();
    let half = (xs[1] - xs[0]) / 2.0;
    let mut worst: f64 = 0.0;
    for (ix, x) in xs.iter().enumerate() {
        for (iy, y) in ys.iter().enumerate() {
            if x.abs() + half > 1.0 || y.abs() + half > 1.0 {
                continue;
            }
            for ih in 0..nh {
                for (iq, q) in qs.iter().enumerate() {
                    let exact = clarity_ode(1.0, 2.0, 0.05, *q, spec.horizon_s);
                    worst = worst.max((sol.value_at_node(ix, iy, ih, iq) - exact).abs());
                }
            }
        }
    }
    worst
}

#[test]
fn a_robot_that_can_dwell_in_the_region_has_the_riccati_value() {
    // Inside the region a robot that can hold station keeps C = 1 the whole horizon, so
    // V(0, x, q) = q(T) of math.md §1 from q; the clarity step follows that flow exactly, so only
    // the interpolation between clarity nodes is left.
    let si = Robot::SingleIntegrator { u_max: 2.0 };
    for scheme in SCHEMES {
        let still = dwell_error(&square_problem(si, Drift::Still, 2.0, 5.0, scheme));
        assert!(still < 1e-3, "{scheme:?}: error {still}");
        // A drift the robot can stem changes nothing.
        let drift = Drift::Uniform { w: [1.0, -0.5] };
        let drifting = dwell_error(&square_problem(si, drift, 2.0, 5.0, scheme));
        assert!(drifting < 1e-3, "{scheme:?}: error {drifting}");
        // More clarity nodes, less interpolation error.
        let mut fine = square_problem(si, Drift::Still, 2.0, 5.0, scheme);
        fine.grid.clarity_n = 41;
        let fine = dwell_error(&fine);
        assert!(
            fine < 0.25 * still,
            "{scheme:?}: 11 nodes {still}, 41 nodes {fine}"
        );
    }
}

#[test]
fn travel_then_dwell_in_still_water_matches_the_closed_form_and_converges() {
    // Still water, start 2 m left of the square's edge on its axis: the best plan flies straight
    // in at 2 m/s (1 s of pure decay) and dwells for the rest, q(T) = dwell(T − 1) ∘ decay(1).
    let si = Robot::SingleIntegrator { u_max: 2.0 };
    let (t, q0) = (4.0, 0.2);
    let decayed = q0 / (1.0 + 0.05 * q0);
    let exact = clarity_ode(1.0, 2.0, 0.05, decayed, t - 1.0);
    for scheme in SCHEMES {
        let errors: Vec<f64> = [2.0, 4.0, 8.0]
            .iter()
            .map(|&per_m| {
                let spec = square_problem(si, Drift::Still, per_m, t, scheme);
                let sol = PerceivabilityProblem::new(spec)
                    .unwrap()
                    .solve(None)
                    .unwrap();
                (sol.value_at([-3.0, 0.0], None, q0) - exact).abs()
            })
            .collect();
        assert!(errors[2] < errors[0], "{scheme:?}: {errors:?}");
        assert!(errors[2] < 0.02, "{scheme:?}: {errors:?}");
    }
}

fn fig_solve(robot: Robot, per_m: f64, heading_n: usize, start: bool) -> (f64, Option<f64>) {
    let grid = fig_5_3::grid(robot, per_m, heading_n, 11);
    let spec = fig_5_3::spec(robot, grid, SolverOptions::default());
    let problem = PerceivabilityProblem::new(spec).unwrap();
    let s = fig_5_3::start(robot);
    let sol = problem.solve(start.then_some(&s)).unwrap();
    let v = sol.value_at(s.position, s.heading, s.clarity);
    (v, sol.trajectory().map(|t| t.final_clarity))
}

#[test]
fn fig_5_3_single_integrator_reaches_the_target_and_the_dubins_boat_does_not() {
    let (v_si, q_si) = fig_solve(fig_5_3::single_integrator(), 8.0, 0, true);
    let (v_db, q_db) = fig_solve(fig_5_3::dubins_boat(), 4.0, 24, true);
    let (q_si, q_db) = (q_si.unwrap(), q_db.unwrap());
    eprintln!("single integrator: V = {v_si:.4}, closed loop q(T) = {q_si:.4}");
    eprintln!("Dubins boat: V = {v_db:.4}, closed loop q(T) = {q_db:.4}");
    // The value function and the closed loop (under the true, discontinuous C) agree on both.
    assert!(
        v_si >= 0.7 && q_si >= 0.7,
        "single integrator V {v_si}, q(T) {q_si}"
    );
    assert!(v_db < 0.7 && q_db < 0.7, "Dubins V {v_db}, q(T) {q_db}");
    assert!((q_si - v_si).abs() < 0.05, "{q_si} vs {v_si}");
}

#[test]
fn fig_5_3_value_converges_under_refinement() {
    let si = fig_5_3::single_integrator();
    let v: Vec<f64> = [4.0, 8.0, 16.0]
        .iter()
        .map(|&per_m| fig_solve(si, per_m, 0, false).0)
        .collect();
    eprintln!("single integrator V at 4, 8, 16 nodes/m: {v:?}");
    let (d1, d2) = (v[1] - v[0], v[2] - v[1]);
    // From below (the decay boundary and the cell-mean sensing are conservative), each halving
    // of the spacing gaining about half as much as the one before: first order.
    assert!(
        d1 > 0.0 && d2 > 0.0 && d2 < 0.75 * d1,
        "differences {d1} then {d2}"
    );
}

fn spec_ok() -> ProblemSpec {
    square_problem(
        Robot::SingleIntegrator { u_max: 2.0 },
        Drift::Still,
        2.0,
        2.0,
        Scheme::SemiLagrangian,
    )
}

fn refused(spec: ProblemSpec) -> PerceivabilityError {
    PerceivabilityProblem::new(spec).expect_err("must be refused")
}

#[test]
fn invalid_problems_are_refused_naming_the_field() {
    let mut s = spec_ok();
    s.sensing.region = Region::Rectangle {
        min: [0.0, 0.0],
        max: [0.0, 1.0],
    };
    let e = refused(s);
    assert!(matches!(e, PerceivabilityError::EmptyRegion { .. }), "{e}");
    assert_eq!(e.field(), "region");

    let mut s = spec_ok();
    s.sensing.region = Region::Polygon {
        vertices: vec![[0.0, 0.0], [1.0, 1.0]],
    };
    assert_eq!(refused(s).field(), "region.vertices_m");
    let mut s = spec_ok();
    s.sensing.region = Region::Polygon {
        vertices: vec![[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]],
    };
    let e = refused(s);
    assert!(e.to_string().contains("zero area"), "{e}");

    let mut s = spec_ok();
    s.sensing.measurement_noise = 0.0;
    assert_eq!(refused(s).field(), "measurement_noise");
    let mut s = spec_ok();
    s.sensing.process_noise = -1.0;
    assert_eq!(refused(s).field(), "process_noise");
    let mut s = spec_ok();
    s.horizon_s = 0.0;
    let e = refused(s);
    assert_eq!(e.field(), "horizon_s");
    assert!(e.to_string().contains("must be > 0"), "{e}");
    let mut s = spec_ok();
    s.target_clarity = f64::NAN;
    assert_eq!(refused(s).field(), "target_clarity");
    let mut s = spec_ok();
    s.drift = Drift::Uniform {
        w: [f64::INFINITY, 0.0],
    };
    assert_eq!(refused(s).field(), "drift.w_m_s");
    let mut s = spec_ok();
    s.robot = Robot::SingleIntegrator { u_max: -2.0 };
    assert_eq!(refused(s).field(), "robot.u_max_m_s");
    let mut s = spec_ok();
    s.grid.heading_n = Some(16);
    assert_eq!(refused(s).field(), "grid.heading_n");
    let mut s = spec_ok();
    s.robot = Robot::DubinsBoat {
        speed: 2.0,
        omega_max: 1.0,
    };
    assert_eq!(refused(s).field(), "grid.heading_n");
    let mut s = spec_ok();
    s.grid.x.n = 2;
    assert_eq!(refused(s).field(), "grid.x.n");
    let mut s = spec_ok();
    s.options.scheme = Scheme::Upwind;
    s.options.cfl = 1.5;
    assert_eq!(refused(s).field(), "cfl");
    let mut s = spec_ok();
    s.sensing.region = Region::Rectangle {
        min: [10.0, 10.0],
        max: [11.0, 11.0],
    };
    let e = refused(s);
    assert_eq!(e, PerceivabilityError::RegionMissesGrid);
    assert_eq!(e.field(), "region");

    // Too large: 4000 × 4000 × 100 nodes is 1.6e9 nodes, 25.6 GB of f64 work arrays.
    let mut s = spec_ok();
    s.grid.x.n = 4000;
    s.grid.y.n = 4000;
    s.grid.clarity_n = 100;
    let e = refused(s);
    match &e {
        PerceivabilityError::OverMemoryBudget {
            bytes_needed,
            budget,
            ..
        } => assert!(bytes_needed > budget && *bytes_needed >= 25_600_000_000),
        other => panic!("{other}"),
    }
    assert_eq!(e.field(), "grid");
    assert!(e.to_string().contains("bytes"), "{e}");

    // A work budget refuses at solve time, before any work.
    let mut s = spec_ok();
    s.options.max_node_updates = Some(1000);
    let e = PerceivabilityProblem::new(s)
        .unwrap()
        .solve(None)
        .unwrap_err();
    assert!(
        matches!(e, PerceivabilityError::OverWorkBudget { .. }),
        "{e}"
    );
    assert_eq!(e.field(), "grid");

    // Start states.
    let p = PerceivabilityProblem::new(spec_ok()).unwrap();
    let start = |position, heading, clarity| Start {
        position,
        heading,
        clarity,
    };
    let e = p.solve(Some(&start([9.0, 0.0], None, 0.0))).unwrap_err();
    assert_eq!(e.field(), "start.position_m");
    let e = p
        .solve(Some(&start([0.0, 0.0], Some(1.0), 0.0)))
        .unwrap_err();
    assert_eq!(e.field(), "start.heading_rad");
    let e = p.solve(Some(&start([0.0, 0.0], None, 1.5))).unwrap_err();
    assert_eq!(e.field(), "start.clarity");
}

#[test]
fn a_polygon_region_equals_the_same_rectangle() {
    let rect = spec_ok();
    let mut poly = spec_ok();
    poly.sensing.region = Region::Polygon {
        vertices: vec![[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]],
    };
    let a = PerceivabilityProblem::new(rect)
        .unwrap()
        .solve(None)
        .unwrap();
    let b = PerceivabilityProblem::new(poly)
        .unwrap()
        .solve(None)
        .unwrap();
    // The sensing is the cell mean over sample points that never lie on the edges, so both
    // regions give the same C² at every node.
    assert_eq!(a.value(), b.value());
    let triangle = Region::Polygon {
        vertices: vec![[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]],
    };
    assert!(triangle.contains([0.5, 0.5]) && !triangle.contains([1.5, 1.5]));
}

#[test]
fn the_domain_surface_and_the_closed_loop_are_consistent() {
    let si = fig_5_3::single_integrator();
    let grid = fig_5_3::grid(si, 4.0, 0, 11);
    let problem =
        PerceivabilityProblem::new(fig_5_3::spec(si, grid, SolverOptions::default())).unwrap();
    let start = fig_5_3::start(si);
    let sol = problem.solve(Some(&start)).unwrap();
    let required = sol.required_clarity();
    let [nx, ny, nh, nq] = sol.shape();
    assert_eq!(required.len(), nx * ny * nh);
    // At a node, q ≥ required ⇔ V ≥ q* (5.21), checked at the clarity nodes.
    for (k, r) in required.iter().enumerate() {
        let (ix, iy) = (k / ny, k % ny);
        for iq in 0..nq {
            let q = iq as f64 / (nq - 1) as f64;
            let inside = sol.value_at_node(ix, iy, 0, iq) >= 0.7;
            match r {
                Some(r) if q >= r + 1e-9 => assert!(inside, "node {k} q {q} required {r}"),
                Some(r) if q < r - 1e-9 => assert!(!inside, "node {k} q {q} required {r}"),
                Some(_) => {}
                None => assert!(!inside),
            }
        }
    }
    let tr = sol.trajectory().unwrap();
    assert_eq!(tr.points.first().unwrap().position_m, start.position);
    assert!((tr.points.last().unwrap().t_s - 10.0).abs() < 1e-9);
    for p in &tr.points {
        assert!((0.0..=1.0).contains(&p.clarity));
        match p.control {
            Control::Velocity([a, b]) => assert!(a.abs() <= 2.0 && b.abs() <= 2.0),
            Control::TurnRate(_) => panic!("the single integrator has velocity controls"),
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    /// V(0, x, ·) is non-decreasing in q, V stays in [0, 1], and V ≥ q(T) of never measuring.
    #[test]
    fn value_is_monotone_in_clarity_and_stays_in_the_unit_interval(
        wx in -3.0..3.0f64, wy in -3.0..3.0f64,
        x0 in -3.0..0.5f64, y0 in -3.0..0.5f64, w in 0.6..2.5f64, h in 0.6..2.5f64,
        r in 0.1..10.0f64, q in 0.0001..0.05f64, t in 0.5..4.0f64,
        dubins in any::<bool>(), upwind in any::<bool>(),
    ) {
        let robot = if dubins {
            Robot::DubinsBoat { speed: 1.5, omega_max: 1.0 }
        } else {
            Robot::SingleIntegrator { u_max: 1.5 }
        };
        let scheme = if upwind { Scheme::Upwind } else { Scheme::SemiLagrangian };
        let spec = ProblemSpec {
            robot,
            drift: Drift::Uniform { w: [wx, wy] },
            sensing: Sensing {
                region: Region::Rectangle { min: [x0, y0], max: [x0 + w, y0 + h] },
                measurement_noise: r,
                process_noise: q,
            },
            horizon_s: t,
            target_clarity: 0.5,
            grid: GridSpec {
                x: Axis::new(-4.0, 4.0, 17),
                y: Axis::new(-4.0, 4.0, 17),
                heading_n: dubins.then_some(8),
                clarity_n: 11,
            },
            options: SolverOptions { parallel: false, ..options(scheme) },
        };
        let sol = PerceivabilityProblem::new(spec).unwrap().solve(None).unwrap();
        let [_, _, _, nq] = sol.shape();
        for line in sol.value().chunks(nq) {
            for (j, pair) in line.windows(2).enumerate() {
                prop_assert!(pair[1] >= pair[0] - 1e-12, "not monotone at {j}: {line:?}");
            }
            for (j, v) in line.iter().enumerate() {
                let qj = j as f64 / (nq - 1) as f64;
                prop_assert!((0.0..=1.0).contains(v), "{v}");
                // Never measuring gives q/(1 + Q q T); the optimum cannot be worse (to within
                // the interpolation between clarity nodes).
                prop_assert!(*v >= qj / (1.0 + q * qj * t) - 1e-4, "{v} below pure decay at q {qj}");
            }
        }
    }
}
