//! Tiles with halos (server/docs/estimator.md, "Large domains"): one tile is the dense filter; with
//! the exact assimilation every tile is the batch GP over a subset of the readings, so never below
//! the dense filter's variance; the conservative default stays above the exact GP and close to
//! the dense filter; and with a halo of two length scales the map and the point queries show no
//! seam at a tile border.

mod common;

use clarity_server::ModelError;
use clarity_server::model::estimator::{
    Assimilation, Estimator, EstimatorConfig, FieldModel, Measurement,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_server::model::tiles::{TileLayout, TiledEstimator};
use common::batch_gp::{self, Kernel, Space, Time};

const W: f64 = 4000.0;
const H: f64 = 2400.0;
const ELL_S: f64 = 500.0;
const SIGMA: f64 = 2.0;

fn grid() -> Grid {
    Grid::regular(Domain::from_size(W, H).unwrap(), 200.0, 200.0).unwrap() // 20 × 12
}

fn model() -> FieldModel {
    FieldModel::new(
        TemporalKernel::new(Matern::Half, SIGMA, 3.0 * 3600.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, ELL_S).unwrap(),
        0.5,
        2,
    )
    .unwrap()
}

/// `drones` readings every 5 s for `steps` steps, on straight lines reflected at the edges, off
/// the grid; values from a smooth made-up field (the variance does not depend on them).
fn flight(drones: usize, steps: usize) -> Vec<(f64, Vec<Measurement>)> {
    let fold = |x: f64, len: f64| {
        let m = x.rem_euclid(2.0 * len);
        if m > len { 2.0 * len - m } else { m }
    };
    (1..=steps)
        .map(|s| {
            let t = 5.0 * s as f64;
            let batch = (0..drones)
                .map(|k| {
                    let heading = 0.4 + 2.3 * k as f64 / drones as f64;
                    let x = fold(
                        W * (k as f64 + 0.5) / drones as f64 + 15.0 * t * heading.cos(),
                        W,
                    );
                    let y = fold(H * 0.37 + 15.0 * t * heading.sin(), H);
                    Measurement {
                        position: [x, y],
                        values: vec![(x / 900.0).sin() + 0.1 * t / 60.0, (y / 700.0).cos()],
                    }
                })
                .collect();
            (t, batch)
        })
        .collect()
}

fn config(assimilation: Assimilation) -> EstimatorConfig {
    EstimatorConfig::for_model(&model(), assimilation)
}

fn fly_dense(assimilation: Assimilation, obs: &[(f64, Vec<Measurement>)]) -> Estimator {
    let mut est = Estimator::new(grid(), model(), config(assimilation), 0.0).unwrap();
    for (t, batch) in obs {
        est.assimilate(*t, batch).unwrap();
    }
    est
}

fn fly_tiled(
    assimilation: Assimilation,
    layout: TileLayout,
    obs: &[(f64, Vec<Measurement>)],
) -> TiledEstimator {
    let mut est = TiledEstimator::new(grid(), model(), config(assimilation), 0.0, layout).unwrap();
    for (t, batch) in obs {
        est.assimilate(*t, batch).unwrap();
    }
    est
}

#[test]
fn one_tile_is_the_dense_filter() {
    let obs = flight(3, 40);
    let dense = fly_dense(Assimilation::Conservative, &obs);
    let tiled = fly_tiled(
        Assimilation::Conservative,
        TileLayout::new([20, 12], 0.0).unwrap(),
        &obs,
    );
    assert_eq!(tiled.tile_count(), 1);
    assert_eq!(tiled.variance_map().unwrap(), dense.variance_map());
    let mut mean = vec![0.0; grid().len()];
    tiled.mean_map_into(1, &mut mean).unwrap();
    assert_eq!(mean, dense.mean_map(1).unwrap());
    for r in [[0.0, 0.0], [1234.5, 987.6], [W, H]] {
        assert_eq!(tiled.estimate_at(r).unwrap(), dense.estimate_at(r).unwrap());
    }
}

/// Least and mean of tiled / dense − 1 over the grid.
fn excess(tiled: &TiledEstimator, dense: &Estimator) -> (f64, f64) {
    let (vt, vd) = (tiled.variance_map().unwrap(), dense.variance_map());
    let ratios: Vec<f64> = vt.iter().zip(&vd).map(|(t, d)| t / d - 1.0).collect();
    let least = ratios.iter().copied().fold(f64::INFINITY, f64::min);
    (least, ratios.iter().sum::<f64>() / ratios.len() as f64)
}

#[test]
fn exact_tiles_are_the_batch_gp_on_fewer_readings_so_never_below_the_dense_filter() {
    let obs = flight(3, 30);
    let dense = fly_dense(Assimilation::Exact, &obs);
    let mut means = Vec::new();
    for halo in [0.0, ELL_S, 2.0 * ELL_S] {
        let tiled = fly_tiled(
            Assimilation::Exact,
            TileLayout::new([7, 5], halo).unwrap(),
            &obs,
        );
        assert_eq!(tiled.tile_count(), 9);
        let (least, mean) = excess(&tiled, &dense);
        assert!(
            least >= -1e-9,
            "halo {halo} m: a node {least:e} below the dense filter"
        );
        means.push(mean);
    }
    // A wider halo sees more of the readings: the excess falls.
    assert!(
        means[0] > means[1] && means[1] > means[2],
        "mean excess by halo: {means:?}"
    );
    assert!(means[2] < 0.02, "mean excess with a 2ℓ halo: {}", means[2]);
}

/// The exact GP's variance at the grid after all of `obs`.
fn exact_variance(obs: &[(f64, Vec<Measurement>)]) -> Vec<f64> {
    let kernel = Kernel {
        time: Time::M12,
        space: Space::M12,
        sigma: SIGMA,
        ell_t: 3.0 * 3600.0,
        ell_s: ELL_S,
    };
    let all: Vec<batch_gp::Obs> = obs
        .iter()
        .flat_map(|(t, b)| {
            b.iter().map(|m| batch_gp::Obs {
                t: *t,
                p: m.position,
                y: m.values.clone(),
            })
        })
        .collect();
    let t = obs.last().map_or(0.0, |(t, _)| *t);
    batch_gp::posterior(&kernel, 0.5, &all, t, grid().points()).variance
}

#[test]
fn conservative_tiles_stay_above_the_exact_gp_and_close_to_the_dense_filter() {
    let obs = flight(4, 60);
    let dense = fly_dense(Assimilation::Conservative, &obs);
    let exact = exact_variance(&obs);
    for halo in [0.0, ELL_S, 2.0 * ELL_S] {
        let tiled = fly_tiled(
            Assimilation::Conservative,
            TileLayout::new([7, 5], halo).unwrap(),
            &obs,
        );
        for (i, (v, e)) in tiled.variance_map().unwrap().iter().zip(&exact).enumerate() {
            assert!(
                *v >= e * (1.0 - 1e-9),
                "halo {halo} m, node {i}: {v} below the exact {e}"
            );
        }
    }
    let tiled = fly_tiled(
        Assimilation::Conservative,
        TileLayout::new([7, 5], 2.0 * ELL_S).unwrap(),
        &obs,
    );
    let (least, mean) = excess(&tiled, &dense);
    assert!(
        least > -0.02 && mean.abs() < 0.02,
        "against the dense filter: least {least}, mean {mean}"
    );
    let mut m_tiled = vec![0.0; grid().len()];
    tiled.mean_map_into(0, &mut m_tiled).unwrap();
    let m_dense = dense.mean_map(0).unwrap();
    let gap = m_tiled
        .iter()
        .zip(&m_dense)
        .map(|(a, b)| (a - b).abs())
        .sum::<f64>()
        / m_dense.len() as f64;
    assert!(gap < 0.05 * SIGMA, "mean difference {gap}");
}

#[test]
fn no_seam_at_a_tile_border() {
    // The border between the first two tile columns lies at x = 7 cells = 1400 m.
    let obs = flight(4, 60);
    let dense = fly_dense(Assimilation::Conservative, &obs);
    let tiled = fly_tiled(
        Assimilation::Conservative,
        TileLayout::new([7, 5], 2.0 * ELL_S).unwrap(),
        &obs,
    );
    for y in [310.0, 1111.0, 2000.0] {
        for dx in [-60.0, -1e-6, 0.0, 1e-6, 60.0] {
            let r = [1400.0 + dx, y];
            let (t, d) = (tiled.estimate_at(r).unwrap(), dense.estimate_at(r).unwrap());
            assert!(
                t.variance >= d.variance * (1.0 - 1e-9) && t.variance <= d.variance * 1.02,
                "at {r:?}: tiled {} dense {}",
                t.variance,
                d.variance
            );
            assert!((t.mean[0] - d.mean[0]).abs() < 0.05 * SIGMA, "at {r:?}");
        }
    }
}

#[test]
fn readings_on_the_domain_edge_reach_their_tile() {
    let layout = TileLayout::new([7, 5], 0.0).unwrap();
    let mut tiled = TiledEstimator::new(
        grid(),
        model(),
        config(Assimilation::Conservative),
        0.0,
        layout,
    )
    .unwrap();
    let prior = tiled.variance_map().unwrap();
    let corner = Measurement {
        position: [W, H],
        values: vec![1.0, 1.0],
    };
    tiled.assimilate(5.0, &[corner]).unwrap();
    let after = tiled.variance_map().unwrap();
    let last = grid().len() - 1;
    assert!(
        after[last] < 0.9 * prior[last],
        "{} vs {}",
        after[last],
        prior[last]
    );
    assert!(tiled.estimate_at([W, H]).unwrap().variance < 0.9 * SIGMA * SIGMA);
}

#[test]
fn the_memory_budget_counts_every_tile_and_bad_input_changes_nothing() {
    let dense_bytes = (grid().len() as u64).pow(2) * 8;
    let config = EstimatorConfig {
        memory_budget: dense_bytes,
        ..config(Assimilation::Conservative)
    };
    // Halos make the windows overlap: more points in all than the grid has.
    let refused = TiledEstimator::new(
        grid(),
        model(),
        config,
        0.0,
        TileLayout::new([7, 5], 2.0 * ELL_S).unwrap(),
    );
    match refused {
        Err(ModelError::OverMemoryBudget { points, .. }) => assert!(points > grid().len() as u128),
        Err(e) => panic!("wrong error {e}"),
        Ok(_) => panic!("a budget of the dense grid cannot hold overlapping tiles"),
    }
    let mut tiled = TiledEstimator::new(
        grid(),
        model(),
        config,
        0.0,
        TileLayout::new([7, 5], 0.0).unwrap(),
    )
    .unwrap();
    let prior = tiled.variance_map().unwrap();
    let good = Measurement {
        position: [500.0, 500.0],
        values: vec![1.0, 1.0],
    };
    for bad in [
        Measurement {
            position: [W + 1.0, 5.0],
            values: vec![1.0, 1.0],
        },
        Measurement {
            position: [5.0, 5.0],
            values: vec![f64::NAN, 1.0],
        },
        Measurement {
            position: [5.0, 5.0],
            values: vec![1.0],
        },
    ] {
        assert!(tiled.assimilate(5.0, &[good.clone(), bad]).is_err());
        assert_eq!(tiled.variance_map().unwrap(), prior);
        assert_eq!(tiled.time(), 0.0);
    }
    assert!(matches!(
        TileLayout::new([0, 5], 0.0),
        Err(ModelError::NotPositive { .. })
    ));
    assert!(TileLayout::new([7, 5], -1.0).is_err());
    let points = Grid::from_points(Domain::from_size(W, H).unwrap(), vec![[1.0, 1.0]]).unwrap();
    assert!(matches!(
        TiledEstimator::new(
            points,
            model(),
            config,
            0.0,
            TileLayout::new([7, 5], 0.0).unwrap()
        ),
        Err(ModelError::NotApplicable { .. })
    ));
}

#[test]
fn a_copy_steps_like_the_original() {
    // The server's fixed-lag buffer keeps copies of a filter and replays readings into them.
    let obs = flight(3, 20);
    let layout = TileLayout::new([7, 5], ELL_S).unwrap();
    let mut original = fly_tiled(Assimilation::Conservative, layout, &obs[..10]);
    let mut copy = original.clone();
    for (t, batch) in &obs[10..] {
        original.assimilate(*t, batch).unwrap();
        copy.assimilate(*t, batch).unwrap();
    }
    assert_eq!(
        copy.variance_map().unwrap(),
        original.variance_map().unwrap()
    );
    assert_eq!(copy.time(), original.time());
    assert_ne!(
        copy.variance_map().unwrap(),
        fly_tiled(Assimilation::Conservative, layout, &obs[..10])
            .variance_map()
            .unwrap(),
        "the readings after the copy changed the map"
    );
}
