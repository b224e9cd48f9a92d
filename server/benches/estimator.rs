//! The estimator on the thesis mission grid (12.7 × 6.3 km at 320 × 160 m: 1600 points), two wind
//! components, ten drones measuring off the grid every 5 s: predict, assimilate, the clarity map and
//! one full step, for ν = 1/2 and 3/2, local and exact kriging, sequential and on two threads.

use std::hint::black_box;

use clarity_server::model::estimator::{
    Estimator, EstimatorConfig, FieldModel, Kriging, Measurement,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use criterion::{Criterion, criterion_group, criterion_main};
use faer::Par;

fn thesis(nu: Matern, kriging: Kriging, par: Par) -> Estimator {
    let grid = Grid::regular(Domain::from_size(12_700.0, 6_300.0).unwrap(), 320.0, 160.0).unwrap();
    let model = FieldModel::new(
        TemporalKernel::new(nu, 2.11, 183.0 * 60.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, 1610.0).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    Estimator::new(
        grid,
        model,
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
    (0..10)
        .map(|k| {
            let k = k as f64;
            let x = (500.0 + 1130.0 * k + 15.0 * t * (0.3 + 0.05 * k).cos()).rem_euclid(12_700.0);
            let y = (300.0 + 570.0 * k + 15.0 * t * (0.3 + 0.05 * k).sin()).rem_euclid(6_300.0);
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
        let mut est = thesis(nu, kriging, par);
        // Warm the filter up with 30 min of data, so it is not in its prior state.
        let mut t = 0.0;
        for _ in 0..360 {
            t += 5.0;
            est.assimilate(t, &batch(t)).unwrap();
        }
        g.bench_function("predict 5 s", |b| {
            b.iter(|| {
                t += 5.0;
                est.predict_to(t).unwrap();
            })
        });
        let mut clarity = vec![0.0; est.grid().len()];
        g.bench_function("clarity map", |b| {
            b.iter(|| est.clarity_map_into(black_box(&mut clarity)).unwrap())
        });
        g.bench_function("assimilate 10", |b| {
            let m = batch(t);
            b.iter(|| est.assimilate(t, black_box(&m)).unwrap())
        });
        g.bench_function("full step", |b| {
            b.iter(|| {
                t += 5.0;
                est.assimilate(t, &batch(t)).unwrap();
                est.clarity_map_into(&mut clarity).unwrap();
            })
        });
        // The server's fixed-lag buffer refreshes a kept copy every 4 steps (server/src/mission/lag.rs).
        let mut copy = est.clone();
        g.bench_function("refresh a kept copy", |b| {
            b.iter(|| copy.clone_from(black_box(&est)))
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
