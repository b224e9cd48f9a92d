//! How close tiles with halos come to the dense filter, and what they cost (server/docs/estimator.md,
//! "Large domains", the halo table): drones on straight lines at 15 m/s reflected at the edges,
//! readings every 5 s, the thesis kernel (ν = 1/2, ℓ = 1610 m) and the conservative default.
//!
//! `cargo run --release -p clarity-server --example tiles_accuracy`: the thesis grid (10 drones)
//! and 20 × 20 km at 250 m (6 400 points, 25 drones) for 20 minutes, dense against tiles of several
//! halo widths.
//! `... tiles_accuracy large [STEPS]`: 100 × 100 km at 250 m (160 000 points), 50 drones, a 1 ℓ
//! halo: the step time and resident memory over STEPS steps (default 120, 10 min).

#[path = "../tests/common/batch_gp.rs"]
mod batch_gp;

use std::time::Instant;

use batch_gp::{Kernel, Space, Time};

use clarity_server::model::estimator::{Assimilation, Estimator, EstimatorConfig, Measurement};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::tiles::{TileLayout, TiledEstimator};
use clarity_server::thesis::{self, SAMPLE_PERIOD_S, SPEED_M_S};

const ELL: f64 = thesis::SPATIAL_LENGTHSCALE_M;

/// One step's readings of `drones` drones over a `w` × `h` domain at time t: straight lines
/// reflected at the edges, reading a smooth made-up field (the variance does not depend on it).
fn readings(drones: usize, w: f64, h: f64, t: f64) -> Vec<Measurement> {
    let fold = |x: f64, len: f64| {
        let m = x.rem_euclid(2.0 * len);
        if m > len { 2.0 * len - m } else { m }
    };
    (0..drones)
        .map(|k| {
            let heading = 0.35 + 2.4 * k as f64 / drones as f64;
            let x = fold(
                w * (k as f64 + 0.5) / drones as f64 + SPEED_M_S * t * heading.cos(),
                w,
            );
            let y = fold(h * 0.5 + SPEED_M_S * t * heading.sin(), h);
            let u = 3.0 * (x / 4000.0).sin() * (y / 3000.0).cos() + t / 3600.0;
            Measurement {
                position: [x, y],
                values: vec![u, -0.5 * u],
            }
        })
        .collect()
}

fn config() -> EstimatorConfig {
    EstimatorConfig {
        memory_budget: 20 << 30,
        ..EstimatorConfig::for_model(&thesis::field_model(), Assimilation::Conservative)
    }
}

/// Resident memory at its peak so far, in MB (Linux).
fn peak_rss_mb() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

fn compare(name: &str, grid: Grid, drones: usize, steps: usize, tiles: [usize; 2]) {
    let [w, h] = grid.domain().size();
    let obs: Vec<(f64, Vec<Measurement>)> = (1..=steps)
        .map(|s| {
            let t = SAMPLE_PERIOD_S * s as f64;
            (t, readings(drones, w, h, t))
        })
        .collect();
    let model = thesis::field_model();
    let mut dense = Estimator::new(grid.clone(), model, config(), 0.0).unwrap();
    let started = Instant::now();
    for (t, b) in &obs {
        dense.assimilate(*t, b).unwrap();
    }
    let dense_ms = started.elapsed().as_secs_f64() * 1e3 / steps as f64;
    let vd = dense.variance_map();
    let md = dense.mean_map(0).unwrap();
    let sigma = model.temporal.variance().sqrt();
    let exact = exact_variance(&grid, &obs);
    let over = |v: &[f64]| -> (f64, f64) {
        let r: Vec<f64> = v.iter().zip(&exact).map(|(a, e)| a / e - 1.0).collect();
        (
            r.iter().copied().fold(f64::INFINITY, f64::min),
            r.iter().sum::<f64>() / r.len() as f64,
        )
    };
    let (least_exact, mean_exact) = over(&vd);
    println!(
        "| {name} ({} points, {drones} drones) | dense | 1 | {:.0} | {dense_ms:.1} | | | | | {:+.2} % | {:+.2} % |",
        grid.len(),
        dense.dense_bytes() as f64 / 1e6,
        100.0 * least_exact,
        100.0 * mean_exact
    );
    for halo in [0.0, 0.5 * ELL, ELL, 2.0 * ELL] {
        let layout = TileLayout::new(tiles, halo).unwrap();
        let mut tiled = TiledEstimator::new(grid.clone(), model, config(), 0.0, layout).unwrap();
        let started = Instant::now();
        for (t, b) in &obs {
            tiled.assimilate(*t, b).unwrap();
        }
        let ms = started.elapsed().as_secs_f64() * 1e3 / steps as f64;
        let vt = tiled.variance_map().unwrap();
        let mut mt = vec![0.0; grid.len()];
        tiled.mean_map_into(0, &mut mt).unwrap();
        let ratio: Vec<f64> = vt.iter().zip(&vd).map(|(t, d)| t / d - 1.0).collect();
        let least = ratio.iter().copied().fold(f64::INFINITY, f64::min);
        let most = ratio.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let mean = ratio.iter().sum::<f64>() / ratio.len() as f64;
        let gap = mt.iter().zip(&md).map(|(a, b)| (a - b).abs()).sum::<f64>() / md.len() as f64;
        let (least_exact, mean_exact) = over(&vt);
        println!(
            "| | {:.1} ℓ ({halo:.0} m), tiles of {} × {} | {} | {:.0} | {ms:.1} | {:+.2} % | {:+.2} % | {:+.2} % | {:.4} σ | {:+.2} % | {:+.2} % |",
            halo / ELL,
            tiles[0],
            tiles[1],
            tiled.tile_count(),
            tiled.dense_bytes() as f64 / 1e6,
            100.0 * least,
            100.0 * mean,
            100.0 * most,
            gap / sigma,
            100.0 * least_exact,
            100.0 * mean_exact
        );
    }
}

/// The exact GP's variance at the grid at the last reading's time, over all the readings.
fn exact_variance(grid: &Grid, obs: &[(f64, Vec<Measurement>)]) -> Vec<f64> {
    let kernel = Kernel {
        time: Time::M12,
        space: Space::M12,
        sigma: thesis::SIGMA_M_S,
        ell_t: thesis::TEMPORAL_LENGTHSCALE_S,
        ell_s: ELL,
    };
    let all: Vec<batch_gp::Obs> = obs
        .iter()
        .flat_map(|(t, b)| {
            b.iter().map(|m| batch_gp::Obs {
                t: *t,
                p: m.position,
                y: vec![m.values[0]],
            })
        })
        .collect();
    let t = obs.last().map_or(0.0, |(t, _)| *t);
    batch_gp::posterior(&kernel, thesis::NOISE_STD_M_S, &all, t, grid.points()).variance
}

fn large(steps: usize) {
    let (w, h, drones) = (100_000.0, 100_000.0, 50);
    let grid = Grid::regular(Domain::from_size(w, h).unwrap(), 250.0, 250.0).unwrap();
    let layout = TileLayout::new([14, 14], ELL).unwrap();
    let started = Instant::now();
    let mut tiled =
        TiledEstimator::new(grid.clone(), thesis::field_model(), config(), 0.0, layout).unwrap();
    let build_s = started.elapsed().as_secs_f64();
    let mut times = Vec::with_capacity(steps);
    for s in 1..=steps {
        let t = SAMPLE_PERIOD_S * s as f64;
        let batch = readings(drones, w, h, t);
        let started = Instant::now();
        tiled.assimilate(t, &batch).unwrap();
        times.push(started.elapsed().as_secs_f64());
    }
    let started = Instant::now();
    let mut map = vec![0.0; grid.len()];
    tiled.clarity_map_into(&mut map).unwrap();
    let map_s = started.elapsed().as_secs_f64();
    times.sort_by(f64::total_cmp);
    let mean = times.iter().sum::<f64>() / steps as f64;
    println!(
        "100 × 100 km at 250 m: {} points, {} tiles of 14 × 14 nodes with a 1 ℓ halo, {:.1} GB of covariance",
        grid.len(),
        tiled.tile_count(),
        tiled.dense_bytes() as f64 / 1e9
    );
    println!(
        "built in {build_s:.1} s; step over {steps} steps of {drones} readings: mean {:.0} ms, median {:.0} ms, max {:.0} ms; clarity map {:.0} ms; peak RSS {:.0} MB",
        mean * 1e3,
        times[steps / 2] * 1e3,
        times[steps - 1] * 1e3,
        map_s * 1e3,
        peak_rss_mb()
    );
}

fn main() {
    if std::env::args().nth(1).as_deref() == Some("large") {
        let steps = std::env::args()
            .nth(2)
            .map_or(120, |s| s.parse().expect("STEPS: a number of steps"));
        return large(steps);
    }
    println!(
        "| grid | halo | tiles | covariance (MB) | step (ms) | over dense: least | mean | most | mean |Δ mean| | over exact: least | mean |"
    );
    println!("|---|---|---|---|---|---|---|---|---|---|---|");
    compare("thesis 12.7 × 6.3 km", thesis::grid(), 10, 240, [20, 20]);
    let grid = Grid::regular(Domain::from_size(20_000.0, 20_000.0).unwrap(), 250.0, 250.0).unwrap();
    compare("20 × 20 km at 250 m", grid.clone(), 25, 240, [20, 20]);
    compare("20 × 20 km at 250 m", grid, 25, 240, [14, 14]);
}
