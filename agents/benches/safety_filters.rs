//! gatekeeper vs the clarabel MPC safety filter on the same scenario: the benchmarks of
//! agents/docs/gatekeeper.md.
//!
//! Scenario: a convex hexagonal corridor about 20 m × 8 m (the polytopic safe set both filters accept),
//! dt = 0.05 s, T_H = 2 s, T_B = 2 s, N = 10 candidates, R = 0.1 m, r = 0.1 m (the thesis' quadrotor
//! figures). Two nominal plans: `open` (a goal in the corridor, safe: the first candidate is valid)
//! and `wall` (full acceleration at a wall 2.5 m away at 1.5 m/s: most candidates are rejected).
//! `wall+9` adds nine neighbours' committed trajectories (a 10-agent fleet).
//! The MPC filter solves the thesis' QP over the same T_H (40 steps, 240 variables) and, for
//! reference, over T_H + T_B (80 steps), the whole window gatekeeper certifies.
//!
//! After criterion, a plain timing loop measures medians in the same run and prints the ratios.

use clarity_agents::backup::{HoverSingle, StopDouble};
use clarity_agents::gatekeeper::{Gatekeeper, GatekeeperConfig, RobustMargins};
use clarity_agents::model::{DoubleIntegrator, NoDrift, SingleIntegrator, di};
use clarity_agents::mpc_filter::{MpcConfig, MpcSafetyFilter};
use clarity_agents::safe_set::ConvexRegion;
use clarity_agents::trajectory::{Disc, PositionTrack};
use clarity_server::mission::plan::Plan;
use criterion::{Criterion, criterion_group};
use nalgebra::{Vector2, Vector4};
use std::hint::black_box;
use std::time::{Duration, Instant};

const DT: f64 = 0.05;

fn region() -> ConvexRegion {
    let v = |x, y| Vector2::new(x, y);
    ConvexRegion::new(vec![
        v(0.0, 0.0),
        v(18.0, 0.0),
        v(20.0, 4.0),
        v(18.0, 8.0),
        v(0.0, 8.0),
        v(-2.0, 4.0),
    ])
    .expect("hexagon is convex")
}

fn margins() -> RobustMargins {
    RobustMargins::new(0.1, 0.1).expect("valid margins")
}

fn gk_config() -> GatekeeperConfig {
    GatekeeperConfig {
        horizon: 2.0,
        backup_horizon: 2.0,
        dt: DT,
        candidates: 10,
        margins: margins(),
        separation: 0.5,
    }
}

fn neighbours(n: usize) -> Vec<Plan> {
    (0..n)
        .map(|j| {
            // Spread along the corridor, drifting +x at 0.5 m/s; the last ones are near the wall agent.
            let start = Vector2::new(2.0 + 1.8 * j as f64, 1.0 + 0.6 * j as f64);
            let positions: Vec<_> = (0..81)
                .map(|k| start + Vector2::new(0.025 * k as f64, 0.0))
                .collect();
            let last = positions[80];
            Plan {
                track: PositionTrack::new(0.0, DT, positions, Disc::point(last)).expect("valid"),
                tube_radius: 0.1,
            }
        })
        .collect()
}

struct Scenario {
    x0: Vector4<f64>,
    policy: fn(f64, &Vector4<f64>) -> Vector2<f64>,
}

fn open() -> Scenario {
    Scenario {
        x0: di::state(Vector2::new(5.0, 4.0), Vector2::new(1.0, 0.0)),
        policy: |_, x| (Vector2::new(9.0, 4.5) - di::position(x)) * 0.5 - di::velocity(x),
    }
}

fn wall() -> Scenario {
    Scenario {
        x0: di::state(Vector2::new(17.5, 4.0), Vector2::new(1.5, 0.0)),
        policy: |_, _| Vector2::new(2.0, 0.0),
    }
}

fn di_model() -> DoubleIntegrator<NoDrift> {
    DoubleIntegrator::new(2.0, 3.0).expect("valid")
}

fn di_gatekeeper() -> Gatekeeper<DoubleIntegrator<NoDrift>, StopDouble> {
    let m = di_model();
    let b = StopDouble::new(&m, StopDouble::DEFAULT_TOLERANCE).expect("no drift");
    Gatekeeper::new(m, b, gk_config()).expect("valid config")
}

fn si_gatekeeper() -> Gatekeeper<SingleIntegrator<NoDrift>, HoverSingle> {
    let m = SingleIntegrator::new(3.0).expect("valid");
    let b = HoverSingle::new(&m).expect("no drift");
    Gatekeeper::new(m, b, gk_config()).expect("valid config")
}

fn mpc(steps: usize) -> MpcSafetyFilter {
    let cfg = MpcConfig {
        steps,
        dt: DT,
        position_weight: 1.0,
        velocity_weight: 0.1,
        input_weight: 0.1,
        margins: margins(),
    };
    MpcSafetyFilter::new(di_model(), &region(), cfg).expect("valid MPC")
}

/// The per-iteration closures, each doing exactly one filter iteration.
type Runner = Box<dyn FnMut()>;

fn runners() -> Vec<(&'static str, Runner)> {
    let mut out: Vec<(&'static str, Runner)> = Vec::new();
    let reg = region();
    for (name, sc) in [("open", open()), ("wall", wall())] {
        let (reg1, reg2) = (reg.clone(), reg.clone());
        let mut gk = di_gatekeeper();
        let x0 = sc.x0;
        let mut pol = sc.policy;
        out.push((
            if name == "open" {
                "gatekeeper_di/open"
            } else {
                "gatekeeper_di/wall"
            },
            Box::new(move || {
                black_box(gk.step(0.0, black_box(x0), &mut pol, &reg1, &[]).decision);
            }),
        ));
        let mut gk = si_gatekeeper();
        let p0 = di::position(&sc.x0);
        let v0 = di::velocity(&sc.x0);
        let mut si_pol = move |_: f64, p: &Vector2<f64>| {
            if name == "open" {
                (Vector2::new(9.0, 4.5) - p) * 0.5
            } else {
                v0 * 2.0
            }
        };
        out.push((
            if name == "open" {
                "gatekeeper_si/open"
            } else {
                "gatekeeper_si/wall"
            },
            Box::new(move || {
                black_box(
                    gk.step(0.0, black_box(p0), &mut si_pol, &reg2, &[])
                        .decision,
                );
            }),
        ));
        for (steps, label) in [(40, "T_H"), (80, "T_H+T_B")] {
            let mut f = mpc(steps);
            let mut pol = sc.policy;
            let name: &'static str = match (name, label) {
                ("open", "T_H") => "mpc_di/open/T_H",
                ("open", _) => "mpc_di/open/T_H+T_B",
                (_, "T_H") => "mpc_di/wall/T_H",
                _ => "mpc_di/wall/T_H+T_B",
            };
            out.push((
                name,
                Box::new(move || {
                    black_box(f.filter(0.0, black_box(x0), &mut pol).status);
                }),
            ));
        }
    }
    let nbs = neighbours(9);
    let mut gk = di_gatekeeper();
    let sc = wall();
    let mut pol = sc.policy;
    let reg3 = reg.clone();
    out.push((
        "gatekeeper_di/wall+9",
        Box::new(move || {
            black_box(
                gk.step(0.0, black_box(sc.x0), &mut pol, &reg3, &nbs)
                    .decision,
            );
        }),
    ));
    out
}

fn bench(c: &mut Criterion) {
    for (name, mut run) in runners() {
        c.bench_function(name, |b| b.iter(&mut run));
    }
}

fn median_time(run: &mut Runner, iters: usize) -> Duration {
    for _ in 0..iters / 10 {
        run();
    }
    let mut samples: Vec<Duration> = (0..iters)
        .map(|_| {
            let s = Instant::now();
            run();
            s.elapsed()
        })
        .collect();
    samples.sort();
    samples[iters / 2]
}

fn ratios() {
    // Sanity: the scenarios do what their names say.
    let mut gk = di_gatekeeper();
    let sc = wall();
    let mut pol = sc.policy;
    let r = gk.step(0.0, sc.x0, &mut pol, &region(), &[]);
    println!(
        "wall scenario: {:?}, {} candidates tried",
        r.decision,
        r.candidates.len()
    );
    let mut f = mpc(40);
    println!(
        "MPC wall status: {:?}",
        f.filter(0.0, sc.x0, &mut pol).status
    );

    let mut medians = Vec::new();
    for (name, mut run) in runners() {
        let iters = if name.starts_with("mpc") { 300 } else { 5000 };
        let m = median_time(&mut run, iters);
        println!("median {name}: {:.2} µs", m.as_secs_f64() * 1e6);
        medians.push((name, m));
    }
    let get = |n: &str| {
        medians
            .iter()
            .find(|(k, _)| *k == n)
            .map(|(_, d)| d.as_secs_f64())
            .unwrap_or(f64::NAN)
    };
    for sc in ["open", "wall"] {
        for h in ["T_H", "T_H+T_B"] {
            let m = get(&format!("mpc_di/{sc}/{h}"));
            println!(
                "ratio MPC({h})/gatekeeper, double integrator, {sc}: {:.0}x",
                m / get(&format!("gatekeeper_di/{sc}"))
            );
        }
    }
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    targets = bench
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    ratios();
}
