//! The perceivability HJB of thesis Fig. 5.3 (the thesis took 450 s on a laptop for it): V(0, ·) for
//! the single integrator (16 nodes/m) and the Dubins boat (6 nodes/m, 36 headings), 11 clarity
//! nodes, semi-Lagrangian, on every core (and the single integrator on one), and the Dubins solve
//! with the optimal trajectory (snapshots and closed loop). Figures in
//! server/docs/perceivability.md.

use std::hint::black_box;
use std::time::Duration;

use clarity_server::preflight::perceivability::{PerceivabilityProblem, SolverOptions, fig_5_3};
use criterion::{Criterion, criterion_group, criterion_main};

fn problem(dubins: bool, parallel: bool) -> PerceivabilityProblem {
    let (robot, grid) = if dubins {
        let r = fig_5_3::dubins_boat();
        (r, fig_5_3::grid(r, 6.0, 36, 11))
    } else {
        let r = fig_5_3::single_integrator();
        (r, fig_5_3::grid(r, 16.0, 0, 11))
    };
    let options = SolverOptions {
        parallel,
        ..SolverOptions::default()
    };
    PerceivabilityProblem::new(fig_5_3::spec(robot, grid, options))
        .expect("the Fig. 5.3 problem is valid")
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("fig_5_3");
    g.sample_size(10);
    g.measurement_time(Duration::from_secs(30));
    let si = problem(false, true);
    g.bench_function(format!("single integrator, {} nodes", si.nodes()), |b| {
        b.iter(|| black_box(si.solve(None).expect("solve")))
    });
    let si_seq = problem(false, false);
    g.bench_function(
        format!("single integrator, {} nodes, one thread", si_seq.nodes()),
        |b| b.iter(|| black_box(si_seq.solve(None).expect("solve"))),
    );
    let db = problem(true, true);
    g.bench_function(format!("Dubins boat, {} nodes", db.nodes()), |b| {
        b.iter(|| black_box(db.solve(None).expect("solve")))
    });
    let start = fig_5_3::start(fig_5_3::dubins_boat());
    g.bench_function(
        format!("Dubins boat with trajectory, {} nodes", db.nodes()),
        |b| b.iter(|| black_box(db.solve(Some(&start)).expect("solve"))),
    );
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
