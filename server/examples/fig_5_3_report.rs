//! The numbers of server/docs/perceivability.md (thesis Fig. 5.3): the perceivability solver on the
//! single integrator and the Dubins boat at three grid refinements each, for both schemes; one line
//! per solve with the nodes, steps, V(0, x₀, 0), the closed-loop clarity, the wall time and V by
//! start heading.
//!
//! `cargo run --release -p clarity-server --example fig_5_3_report`

use clarity_server::preflight::perceivability::{
    PerceivabilityProblem, Robot, Scheme, SolverOptions, fig_5_3,
};

fn options(scheme: Scheme) -> SolverOptions {
    SolverOptions {
        scheme,
        cfl: scheme.default_cfl(),
        ..SolverOptions::default()
    }
}

const SCHEMES: [Scheme; 2] = [Scheme::SemiLagrangian, Scheme::Upwind];

fn main() {
    let si = fig_5_3::single_integrator();
    let db = fig_5_3::dubins_boat();
    for scheme in SCHEMES {
        for per_m in [4.0, 8.0, 16.0] {
            report(si, per_m, 0, scheme);
        }
        for (per_m, nh) in [(3.0, 16), (4.0, 24), (6.0, 36)] {
            report(db, per_m, nh, scheme);
        }
    }
}

fn report(robot: Robot, per_m: f64, heading_n: usize, scheme: Scheme) {
    let grid = fig_5_3::grid(robot, per_m, heading_n, 11);
    let problem = PerceivabilityProblem::new(fig_5_3::spec(robot, grid, options(scheme))).unwrap();
    let start = fig_5_3::start(robot);
    let t = std::time::Instant::now();
    let sol = problem.solve(Some(&start)).unwrap();
    let elapsed = t.elapsed();
    let tr = sol.trajectory().unwrap();
    let by_heading: Vec<String> = (0..8)
        .map(|k| {
            let h = k as f64 * std::f64::consts::FRAC_PI_4;
            format!("{:.3}", sol.value_at(start.position, Some(h), 0.0))
        })
        .collect();
    eprintln!(
        "{scheme:?} {robot:?} {per_m}/m {heading_n} headings: {} nodes, {} steps, V {:.4}, \
         closed loop {:.4}, {elapsed:.2?}; V by start heading 0, π/4, ..: {by_heading:?}",
        problem.nodes(),
        sol.steps(),
        tr.value_at_start,
        tr.final_clarity,
    );
}
