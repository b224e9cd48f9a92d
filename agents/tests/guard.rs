//! The safe command (coverage::guard): the closed-form QP against clarabel, soundness of every
//! step it commands (the whole segment keeps the margin), sliding along walls and zones, and the
//! controllers that use it (one-sided direct deficit next to a wall, lawnmower loops around zones).

mod common;
use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT, SecondOrderConeT,
    SolverStatus, SupportedConeT,
};
use clarity_agents::coverage::baselines::{LawnmowerConfig, LawnmowerController};
use clarity_agents::coverage::direct::{Deficit, DirectConfig, DirectController};
use clarity_agents::coverage::guard::{Halfplane, closest_command};
use clarity_agents::coverage::{
    ClarityView, CoverageController, CoverageMaps, FleetContext, SafeCommand,
};
use clarity_agents::safe_set::{
    Boundary, CircularZone, Geofence, PolygonZone, SafeRegion, SafeSet, ZoneGeometry,
};
use clarity_server::thesis::{self, HEIGHT_M, WIDTH_M};
use common::thesis_sensing;
use nalgebra::Vector2;
use proptest::prelude::*;

fn v(x: f64, y: f64) -> Vector2<f64> {
    Vector2::new(x, y)
}

/// min ‖u − u_des‖² s.t. aᵢ·u ≤ bᵢ, ‖u‖ ≤ u_max by clarabel, or `None` if it finds it infeasible.
fn clarabel_command(u_des: Vector2<f64>, u_max: f64, cons: &[Halfplane]) -> Option<Vector2<f64>> {
    let p = CscMatrix::new_from_triplets(2, 2, vec![0, 1], vec![0, 1], vec![2.0, 2.0]);
    let q = vec![-2.0 * u_des.x, -2.0 * u_des.y];
    let (mut rows, mut cols, mut vals, mut b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (i, c) in cons.iter().enumerate() {
        rows.extend([i, i]);
        cols.extend([0, 1]);
        vals.extend([c.normal.x, c.normal.y]);
        b.push(c.offset);
    }
    let m = cons.len();
    // (u_max, u) ∈ SOC(3): s = b − A u with rows [0 0], [−1 0], [0 −1].
    rows.extend([m + 1, m + 2]);
    cols.extend([0, 1]);
    vals.extend([-1.0, -1.0]);
    b.extend([u_max, 0.0, 0.0]);
    let a = CscMatrix::new_from_triplets(m + 3, 2, rows, cols, vals);
    let cones: Vec<SupportedConeT<f64>> = vec![NonnegativeConeT(m), SecondOrderConeT(3)];
    let settings = DefaultSettingsBuilder::default()
        .verbose(false)
        .tol_gap_abs(1e-12)
        .tol_gap_rel(1e-12)
        .tol_feas(1e-12)
        .build()
        .unwrap();
    let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings).unwrap();
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => {
            Some(v(solver.solution.x[0], solver.solution.x[1]))
        }
        _ => None,
    }
}

fn halfplane(angle: f64, offset: f64) -> Halfplane {
    Halfplane {
        normal: v(angle.cos(), angle.sin()),
        offset,
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 300, ..ProptestConfig::default() })]

    /// The closed form is the QP's solution: it agrees with an interior-point solver wherever the
    /// problem is feasible, and is feasible itself.
    #[test]
    fn closed_form_command_equals_clarabel(
        ux in -30.0f64..30.0, uy in -30.0f64..30.0,
        u_max in 1.0f64..20.0,
        planes in proptest::collection::vec((0.0f64..std::f64::consts::TAU, -0.3f64..1.5), 0..6),
    ) {
        let u_des = v(ux, uy);
        let cons: Vec<Halfplane> = planes.iter().map(|&(a, b)| halfplane(a, b * u_max)).collect();
        let ours = closest_command(u_des, u_max, &cons);
        prop_assert!(ours.norm() <= u_max * (1.0 + 1e-12));
        if let Some(reference) = clarabel_command(u_des, u_max, &cons) {
            // Feasible, no worse than the interior-point optimum, and the same point to clarabel's
            // accuracy on the cone (~1e-4 relative).
            for c in &cons {
                prop_assert!(c.normal.dot(&ours) <= c.offset + 1e-9 * u_max);
            }
            let cost = |u: Vector2<f64>| (u - u_des).norm_squared();
            prop_assert!(cost(ours) <= cost(reference) + 1e-9 * u_max * u_max, "{} vs clarabel {}", ours, reference);
            prop_assert!((ours - reference).norm() <= 1e-3 * u_max, "{} vs clarabel {}", ours, reference);
        }
    }

    /// From any point with clearance ≥ m, the step the safe command gives keeps clearance ≥ m at
    /// every point of its segment, for walls, circles and (non-convex) polygons, whatever was asked.
    #[test]
    fn every_safe_step_keeps_the_margin(
        px in 0.0f64..2_000.0, py in 0.0f64..1_000.0,
        ux in -40.0f64..40.0, uy in -40.0f64..40.0,
        margin in 0.0f64..20.0,
        tau in 0.5f64..10.0,
        cx in 200.0f64..1_800.0, cy in 200.0f64..800.0, r in 10.0f64..150.0,
        ox in 300.0f64..1_700.0, oy in 300.0f64..700.0,
    ) {
        let u_max = 15.0;
        let fence = Geofence::new(v(0.0, 0.0), v(2_000.0, 1_000.0)).unwrap();
        // A non-convex "L" polygon.
        let l_shape = PolygonZone::new(vec![
            v(ox, oy), v(ox + 120.0, oy), v(ox + 120.0, oy + 30.0),
            v(ox + 30.0, oy + 30.0), v(ox + 30.0, oy + 150.0), v(ox, oy + 150.0),
        ]).unwrap();
        let region = SafeRegion::new(Boundary::Rectangle(fence))
            .with_zone(ZoneGeometry::Circle(CircularZone::new(v(cx, cy), r).unwrap()))
            .with_zone(ZoneGeometry::Polygon(l_shape));
        let p = v(px, py);
        prop_assume!(region.clearance(0.0, &p) >= margin);
        let mut guard = SafeCommand::new(region.clone(), margin, tau).unwrap();
        let u = guard.apply(0.0, p, v(ux, uy), u_max);
        prop_assert!(u.norm() <= u_max * (1.0 + 1e-12));
        for k in 0..=64 {
            let x = p + u * (tau * k as f64 / 64.0);
            let c = region.clearance_over(0.0, tau, &x);
            prop_assert!(c >= margin - 1e-6, "clearance {} < {} at {} on the step {} + {} τ", c, margin, x, p, u);
        }
    }
}

#[test]
fn a_command_into_a_wall_slides_along_it() {
    let fence = Geofence::new(v(0.0, 0.0), v(WIDTH_M, HEIGHT_M)).unwrap();
    let mut guard =
        SafeCommand::new(SafeRegion::new(Boundary::Rectangle(fence)), 5.0, 5.0).unwrap();
    // 10 m from the west wall, asked to fly north-west: x may shrink by 5 m in the step (1 m/s),
    // the rest of the command is kept.
    let u = guard.apply(0.0, v(10.0, 3_000.0), v(-10.0, 10.0), 15.0);
    assert!((u - v(-1.0, 10.0)).norm() < 1e-9, "{u}");
    // Straight into the wall: nothing but the allowed 1 m/s towards it is left.
    let u = guard.apply(0.0, v(10.0, 3_000.0), v(-15.0, 0.0), 15.0);
    assert!((u - v(-1.0, 0.0)).norm() < 1e-9, "{u}");
    // Already inside the margin: the command moves back out, along the wall as asked.
    let u = guard.apply(0.0, v(2.0, 3_000.0), v(0.0, 15.0), 15.0);
    assert!(u.x >= 0.6 - 1e-9 && u.y > 14.0, "{u}");
}

#[test]
fn a_command_into_a_zone_slides_round_it_and_timed_zones_bind_only_when_active() {
    let fence = Geofence::new(v(0.0, 0.0), v(WIDTH_M, HEIGHT_M)).unwrap();
    let zone = ZoneGeometry::Circle(CircularZone::new(v(6_000.0, 3_000.0), 500.0).unwrap());
    let window = clarity_agents::safe_set::TimeWindow::new(100.0, 200.0).unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(fence)).with_timed_zone(zone, window);
    let mut guard = SafeCommand::new(region, 5.0, 5.0).unwrap();
    // 10 m outside the zone's edge, west of it, asked to fly east-north-east into it.
    let p = v(5_490.0, 3_000.0);
    let u = guard.apply(150.0, p, v(12.0, 9.0), 15.0);
    // Radially (east) at most (10 − 5)/5 = 1 m/s; the tangential part is kept.
    assert!(u.x <= 1.0 + 1e-9 && (u.y - 9.0).abs() < 1e-9, "{u}");
    // Before the zone opens and after it closes the command is free.
    assert_eq!(guard.apply(10.0, p, v(12.0, 9.0), 15.0), v(12.0, 9.0));
    assert_eq!(guard.apply(300.0, p, v(12.0, 9.0), 15.0), v(12.0, 9.0));
}

/// A drone next to the west wall whose surroundings are above target, with the deficit far to the
/// east: the one-sided direct command does not point out of the domain and heads for the deficit.
#[test]
fn next_to_a_wall_over_covered_surroundings_do_not_push_the_drone_out() {
    let grid = thesis::grid();
    let target = vec![0.7; grid.len()];
    let deficit_spot = v(9_000.0, 3_000.0);
    let q: Vec<f64> = grid
        .points()
        .iter()
        .map(|p| {
            let d = (v(p[0], p[1]) - deficit_spot).norm();
            if d < 1_500.0 {
                0.1
            } else if p[0] < 2_000.0 {
                // Over-covered near the wall, more so right at it.
                0.95 - 0.1 * p[0] / 2_000.0
            } else {
                0.7
            }
        })
        .collect();
    let maps = CoverageMaps::new(
        ClarityView::new("clarity", &grid, &q).unwrap(),
        ClarityView::new("target clarity", &grid, &target).unwrap(),
    )
    .unwrap();
    let p = v(200.0, 3_100.0);
    let config = DirectConfig {
        u_max: 15.0,
        modes: 20,
        sobolev_length: None,
        boundary_time: 5.0,
        deficit: Deficit::OneSided,
    };
    let mut one_sided = DirectController::new(thesis_sensing(), &grid, config).unwrap();
    let u = one_sided.command(0.0, p, &maps, &FleetContext::single());
    let towards = (deficit_spot - p).normalize();
    assert!(u.x > 0.0, "outward command {u}");
    assert!(
        u.normalize().dot(&towards) > 0.7,
        "{u} is not towards the deficit"
    );
    // The literal signed form: the over-covered cells around the drone push it towards the wall.
    let mut signed = DirectController::new(
        thesis_sensing(),
        &grid,
        DirectConfig {
            deficit: Deficit::Signed,
            ..config
        },
    )
    .unwrap();
    let l = signed.lead(p, &maps);
    assert!(l.x < 0.0, "the signed lead {l} does not point at the wall");
}

/// The lawnmower's loop, given the region's zones, keeps its reach (margin + one step) from every
/// zone, and the commands it gives keep the margin.
#[test]
fn lawnmower_loops_route_around_zones() {
    let domain = thesis::domain();
    let fence = Geofence::new(v(0.0, 0.0), v(WIDTH_M, HEIGHT_M)).unwrap();
    let circle = CircularZone::new(v(6_000.0, 3_000.0), 500.0).unwrap();
    let square = PolygonZone::new(vec![
        v(2_000.0, 2_500.0),
        v(2_600.0, 2_500.0),
        v(2_600.0, 3_100.0),
        v(2_000.0, 3_100.0),
    ])
    .unwrap();
    let region = SafeRegion::new(Boundary::Rectangle(fence))
        .with_zone(ZoneGeometry::Circle(circle))
        .with_zone(ZoneGeometry::Polygon(square.clone()));
    let (margin, tau, u_max) = (4.0, 5.0, 15.0);
    let config = LawnmowerConfig {
        u_max,
        lane_spacing: 600.0,
        lookahead: 2.0 * u_max * tau,
        boundary_time: tau,
    };
    for agent in 0..3 {
        let plain = LawnmowerController::new(&domain, agent, 3, config).unwrap();
        let routed = plain
            .clone()
            .with_safe_command(SafeCommand::new(region.clone(), margin, tau).unwrap());
        let pts = routed.waypoints();
        let reach = margin + u_max * tau;
        for (i, a) in pts.iter().enumerate() {
            let b = pts[(i + 1) % pts.len()];
            for k in 0..=20 {
                let x = a + (b - a) * (k as f64 / 20.0);
                let c = region
                    .zones()
                    .iter()
                    .map(|z| z.clearance(0.0, &x))
                    .fold(f64::INFINITY, f64::min);
                assert!(
                    c >= reach - 1e-6,
                    "agent {agent}: loop point {x} is {c} m from a zone"
                );
            }
        }
        // Agent 1's strip crosses both zones: the routed loop is longer than the plain one.
        if agent == 1 {
            assert!(pts.len() > plain.waypoints().len());
        }
    }
}
