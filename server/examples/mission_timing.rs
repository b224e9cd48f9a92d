//! Wall time and peak memory of assimilating a whole thesis mission: 2 h, 10 drones measuring two
//! wind components off the grid every 5 s (1440 steps), on the 1600-point thesis grid.
//!
//! `cargo run --release -p clarity-server --example mission_timing [-- exact|local16|local4] [nu12|nu32] [conservative|white]`

use std::time::Instant;

use clarity_server::model::estimator::{
    Assimilation, Estimator, EstimatorConfig, Kriging, Measurement,
};
use clarity_server::model::kernel::Matern;
use clarity_server::thesis::{
    self, AGENTS, DURATION_S, HEIGHT_M, SAMPLE_PERIOD_S, SPEED_M_S, WIDTH_M,
};

/// Peak resident memory of this process in bytes (Linux), from /proc/self/status.
fn peak_rss() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let kriging = match args.first().map(String::as_str) {
        Some("exact") => Kriging::Exact,
        Some("local4") => Kriging::Local { neighbours: 4 },
        _ => Kriging::Local { neighbours: 16 },
    };
    let nu = match args.get(1).map(String::as_str) {
        Some("nu32") => Matern::ThreeHalves,
        _ => Matern::Half,
    };
    let assimilation: Assimilation = args
        .get(2)
        .map_or(Ok(Assimilation::Conservative), |a| a.parse())
        .expect("conservative or white");
    let grid = thesis::grid();
    let model = thesis::field_model_with(nu);
    let before = peak_rss().unwrap_or(0);
    let mut est = Estimator::new(
        grid,
        model,
        EstimatorConfig {
            kriging,
            assimilation,
            ..Default::default()
        },
        0.0,
    )
    .unwrap();
    let mut clarity = vec![0.0; est.grid().len()];
    let started = Instant::now();
    let mut batch: Vec<Measurement> = (0..AGENTS)
        .map(|_| Measurement {
            position: [0.0, 0.0],
            values: vec![0.0, 0.0],
        })
        .collect();
    let steps = (DURATION_S / SAMPLE_PERIOD_S) as usize;
    for step in 1..=steps {
        let t = SAMPLE_PERIOD_S * step as f64;
        for (k, m) in batch.iter_mut().enumerate() {
            let k = k as f64;
            let x =
                (500.0 + 1130.0 * k + SPEED_M_S * t * (0.3 + 0.5 * k).cos()).rem_euclid(WIDTH_M);
            let y =
                (300.0 + 570.0 * k + SPEED_M_S * t * (0.3 + 0.5 * k).sin()).rem_euclid(HEIGHT_M);
            m.position = [x, y];
            m.values = vec![(t / 600.0).sin() + 0.01 * k, 0.5];
        }
        est.assimilate(t, &batch).unwrap();
        est.clarity_map_into(&mut clarity).unwrap();
    }
    let wall = started.elapsed().as_secs_f64();
    let mean_clarity = clarity.iter().sum::<f64>() / clarity.len() as f64;
    let peak = peak_rss().unwrap_or(0);
    println!(
        "{nu:?} {kriging:?} {}: {steps} steps in {wall:.2} s ({:.2} ms/step); final mean clarity {mean_clarity:.3}; \
         filter matrices {:.1} MB; peak RSS {:.1} MB (before the filter: {:.1} MB)",
        assimilation.name(),
        1e3 * wall / steps as f64,
        est.dense_bytes() as f64 / 1e6,
        peak as f64 / 1e6,
        before as f64 / 1e6,
    );
}
