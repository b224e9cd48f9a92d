//! The estimator on the thesis mission grid (12.7 × 6.3 km at 320 × 160 m: 1600 points), two wind
//! components, ten drones measuring off the grid every 5 s: predict, assimilate, the clarity map and
//! one full step, for ν = 1/2 and 3/2, local and exact kriging, sequential and on two threads.

use std::hint::black_box;

use clarity_server::model::estimator::{Estimator, EstimatorConfig, Kriging, Measurement};
use clarity_server::model::kernel::Matern;
use clarity_server::thesis::{self, AGENTS, HEIGHT_M, SAMPLE_PERIOD_S, SPEED_M_S, WIDTH_M};
use criterion::{Criterion, criterion_group, criterion_main};
use faer::Par;

/// The mission time the full step cycles over after the warm-up (s).
const CYCLE_S: f64 = 600.0;

fn thesis(nu: Matern, kriging: Kriging, par: Par) -> Estimator {
    Estimator::new(
        thesis::grid(),
        thesis::field_model_with(nu),
        EstimatorConfig {
            kriging,
            parallelism: par,
            ..Default::default()
        },
        0.0,
    )
    .unwrap()
}

/// Ten drones on fixed straight lines across the domain at 15 m/s, sampled at time t.
fn batch(t: f64) -> Vec<Measurement> {
    (0..AGENTS)
        .map(|k| {
            let k = k as f64;
            let x =
                (500.0 + 1130.0 * k + SPEED_M_S * t * (0.3 + 0.05 * k).cos()).rem_euclid(WIDTH_M);
            let y =
                (300.0 + 570.0 * k + SPEED_M_S * t * (0.3 + 0.05 * k).sin()).rem_euclid(HEIGHT_M);
            Measurement {
                position: [x, y],
                values: vec![(t / 600.0).sin() + 0.01 * k, 0.5],
            }
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let configs = [
        (
            "nu1/2 local seq",
            Matern::Half,
            Kriging::Local { neighbours: 16 },
            Par::Seq,
        ),
        (
            "nu1/2 local par2",
            Matern::Half,
            Kriging::Local { neighbours: 16 },
            Par::rayon(2),
        ),
        ("nu1/2 exact seq", Matern::Half, Kriging::Exact, Par::Seq),
        (
            "nu3/2 local seq",
            Matern::ThreeHalves,
            Kriging::Local { neighbours: 16 },
            Par::Seq,
        ),
        (
            "nu3/2 local par2",
            Matern::ThreeHalves,
            Kriging::Local { neighbours: 16 },
            Par::rayon(2),
        ),
    ];
    for (name, nu, kriging, par) in configs {
        let mut g = c.benchmark_group(name);
        g.sample_size(20);
        let mut warm = thesis(nu, kriging, par);
        // Warm the filter up with 30 min of data, so it is not in its prior state. Each function
        // starts from this state, so that none measures what an earlier one left behind (the
        // same batch assimilated thousands of times, or hours of prediction).
        let mut t_warm = 0.0;
        for _ in 0..360 {
            t_warm += SAMPLE_PERIOD_S;
            warm.assimilate(t_warm, &batch(t_warm)).unwrap();
        }
        let (mut est, mut t) = (warm.clone(), t_warm);
        g.bench_function("predict 5 s", |b| {
            b.iter(|| {
                t += SAMPLE_PERIOD_S;
                est.predict_to(t).unwrap();
            })
        });
        let mut clarity = vec![0.0; warm.grid().len()];
        g.bench_function("clarity map", |b| {
            b.iter(|| warm.clarity_map_into(black_box(&mut clarity)).unwrap())
        });
        // One batch at one time, assimilated again and again: restarted as often as the full step.
        let (mut est, t) = (warm.clone(), t_warm + SAMPLE_PERIOD_S);
        let mut repeats = 0.0;
        g.bench_function("assimilate 10", |b| {
            let m = batch(t);
            b.iter(|| {
                repeats += SAMPLE_PERIOD_S;
                if repeats > CYCLE_S {
                    est.clone_from(&warm);
                    repeats = 0.0;
                }
                est.assimilate(t, black_box(&m)).unwrap()
            })
        });
        // The steps of minutes 30-40, over and over: the filter's cost grows with the readings it
        // remembers (the revisits), so a bench that ran on for as long as criterion chose would
        // measure a later mission time on a faster machine. The restart copies into kept buffers
        // (0.7-1.1 ms once every 120 steps).
        let step = |est: &mut Estimator, t: &mut f64, clarity: &mut [f64]| {
            if *t >= t_warm + CYCLE_S {
                est.clone_from(&warm);
                *t = t_warm;
            }
            *t += SAMPLE_PERIOD_S;
            est.assimilate(*t, &batch(*t)).unwrap();
            est.clarity_map_into(clarity).unwrap();
        };
        let (mut est, mut t) = (warm.clone(), t_warm);
        g.bench_function("full step", |b| {
            b.iter(|| step(&mut est, &mut t, &mut clarity))
        });
        // The server's fixed-lag buffer refreshes a kept copy every 4 steps (server/src/mission/lag.rs).
        // The copy shares Ẽ, so the refresh alone is cheap and the live filter pays at its next
        // flush: the step below is the server's, copy included.
        let mut copy = warm.clone();
        g.bench_function("refresh a kept copy", |b| {
            b.iter(|| copy.clone_from(black_box(&est)))
        });
        let (mut est, mut t, mut steps) = (warm.clone(), t_warm, 0u64);
        g.bench_function("full step, a copy kept every 4", |b| {
            b.iter(|| {
                step(&mut est, &mut t, &mut clarity);
                steps += 1;
                if steps.is_multiple_of(4) {
                    copy.clone_from(&est);
                }
            })
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
