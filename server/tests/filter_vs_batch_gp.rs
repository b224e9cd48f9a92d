//! The filter equals the batch GP (math.md §3): for measurements at grid points the Kalman filter
//! in the field basis reproduces an independent dense GP posterior over all past measurements.
//! Off the grid the white-residual model is an approximation; its mean must stay within 3σ.

#![allow(clippy::needless_range_loop)] // parallel arrays indexed by grid point read clearest by index

mod common;

use clarity_server::model::estimator::{
    Estimator, EstimatorConfig, FieldModel, Kriging, Measurement,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use common::batch_gp::{self, Kernel, Obs, Space, Time};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

struct Case {
    nu: Matern,
    shape: SpatialShape,
}

fn oracle_kernel(c: &Case, sigma: f64, ell_t: f64, ell_s: f64) -> Kernel {
    Kernel {
        time: match c.nu {
            Matern::Half => Time::M12,
            Matern::ThreeHalves => Time::M32,
            Matern::FiveHalves => Time::M52,
        },
        space: match c.shape {
            SpatialShape::Matern12 => Space::M12,
            SpatialShape::Matern32 => Space::M32,
            SpatialShape::Matern52 => Space::M52,
            SpatialShape::SquaredExponential => Space::Se,
        },
        sigma,
        ell_t,
        ell_s,
    }
}

/// Runs a random mission of `steps` batches and compares the filter with the batch GP at every
/// grid point. Returns the largest relative differences of (mean, variance).
fn run(case: &Case, seed: u64, on_grid: bool, kriging: Kriging) -> (f64, f64, f64) {
    run_with(case, seed, on_grid, kriging, 60.0)
}

fn run_with(
    case: &Case,
    seed: u64,
    on_grid: bool,
    kriging: Kriging,
    ell_t: f64,
) -> (f64, f64, f64) {
    let domain = Domain::from_size(1200.0, 900.0).unwrap();
    let grid = Grid::regular(domain, 200.0, 180.0).unwrap(); // 6 × 5
    run_on(grid, case, seed, on_grid, kriging, ell_t)
}

fn run_on(
    grid: Grid,
    case: &Case,
    seed: u64,
    on_grid: bool,
    kriging: Kriging,
    ell_t: f64,
) -> (f64, f64, f64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let (sigma, ell_s, noise) = (1.7, 400.0, 0.4);
    let model = FieldModel::new(
        TemporalKernel::new(case.nu, sigma, ell_t).unwrap(),
        SpatialKernel::new(case.shape, ell_s).unwrap(),
        noise,
        2,
    )
    .unwrap();
    let config = EstimatorConfig {
        kriging,
        ..EstimatorConfig::default()
    };
    let mut est = Estimator::new(grid.clone(), model, config, 0.0).unwrap();
    let oracle = oracle_kernel(case, sigma, ell_t, ell_s);
    let mut obs = Vec::new();
    let mut t = 0.0;
    let mut worst_z: f64 = 0.0;
    for _ in 0..24 {
        t += rng.random_range(0.5..30.0);
        let m = rng.random_range(1..=6);
        let batch: Vec<Measurement> = (0..m)
            .map(|_| {
                let position = if on_grid {
                    grid.points()[rng.random_range(0..grid.len())]
                } else {
                    [rng.random_range(0.0..1200.0), rng.random_range(0.0..900.0)]
                };
                let values = vec![rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
                Measurement { position, values }
            })
            .collect();
        for b in &batch {
            obs.push(Obs {
                t,
                p: b.position,
                y: b.values.clone(),
            });
        }
        est.assimilate(t, &batch).unwrap();
    }
    t += 7.0;
    est.predict_to(t).unwrap();
    let post = batch_gp::posterior(&oracle, noise, &obs, t, grid.points());
    let var = est.variance_map();
    let scale = post.mean_scale();
    let (mut dm, mut dv) = (0.0f64, 0.0f64);
    for c in 0..2 {
        let mean = est.mean_map(c).unwrap();
        for i in 0..grid.len() {
            dm = dm.max((mean[i] - post.mean[i][c]).abs() / scale);
            worst_z = worst_z.max((mean[i] - post.mean[i][c]).abs() / post.variance[i].sqrt());
        }
    }
    for i in 0..grid.len() {
        dv = dv.max((var[i] - post.variance[i]).abs() / post.variance[i]);
    }
    (dm, dv, worst_z)
}

#[test]
fn filter_matches_batch_gp_at_grid_points() {
    let shapes = [
        SpatialShape::Matern12,
        SpatialShape::Matern32,
        SpatialShape::SquaredExponential,
    ];
    for nu in [Matern::Half, Matern::ThreeHalves] {
        for shape in shapes {
            for seed in 0..6 {
                for kriging in [Kriging::Exact, Kriging::Local { neighbours: 9 }] {
                    let (dm, dv, _) = run(&Case { nu, shape }, seed, true, kriging);
                    assert!(
                        dm < 1e-8 && dv < 1e-8,
                        "{nu:?} {shape:?} seed {seed}: mean {dm:e}, variance {dv:e}"
                    );
                }
            }
        }
    }
}

#[test]
fn filter_matches_batch_gp_for_nu_five_halves_too() {
    for seed in 0..4 {
        let (dm, dv, _) = run(
            &Case {
                nu: Matern::FiveHalves,
                shape: SpatialShape::Matern12,
            },
            seed,
            true,
            Kriging::Exact,
        );
        assert!(
            dm < 1e-8 && dv < 1e-8,
            "seed {seed}: mean {dm:e}, variance {dv:e}"
        );
    }
}

#[test]
fn off_grid_mean_stays_within_three_sigma_of_the_batch_gp() {
    for nu in [Matern::Half, Matern::ThreeHalves] {
        for seed in 0..10 {
            for kriging in [Kriging::Exact, Kriging::Local { neighbours: 16 }] {
                let (_, dv, z) = run(
                    &Case {
                        nu,
                        shape: SpatialShape::Matern12,
                    },
                    100 + seed,
                    false,
                    kriging,
                );
                assert!(
                    z < 3.0,
                    "{nu:?} seed {seed} {kriging:?}: mean {z:.2} σ from the batch GP"
                );
                assert!(
                    dv < 0.5,
                    "{nu:?} seed {seed} {kriging:?}: variance off by {dv:.3}"
                );
            }
        }
    }
}

#[test]
fn filter_matches_batch_gp_across_folds_of_the_accumulated_transition() {
    // ℓ_t = 12 s over a mission of several hundred seconds: A = Φ(t) shrinks past the fold
    // threshold many times, for every ν.
    for nu in [Matern::Half, Matern::ThreeHalves, Matern::FiveHalves] {
        for seed in 0..4 {
            let case = Case {
                nu,
                shape: SpatialShape::Matern12,
            };
            let (dm, dv, _) = run_with(&case, 40 + seed, true, Kriging::Exact, 12.0);
            assert!(
                dm < 1e-8 && dv < 1e-8,
                "{nu:?} seed {seed}: mean {dm:e}, variance {dv:e}"
            );
        }
    }
}

#[test]
fn filter_matches_batch_gp_on_an_arbitrary_point_set() {
    let domain = Domain::from_size(1200.0, 900.0).unwrap();
    for seed in 0..4 {
        let mut rng = StdRng::seed_from_u64(900 + seed);
        let points = (0..25)
            .map(|_| [rng.random_range(0.0..1200.0), rng.random_range(0.0..900.0)])
            .collect();
        let grid = Grid::from_points(domain, points).unwrap();
        for kriging in [Kriging::Exact, Kriging::Local { neighbours: 5 }] {
            let case = Case {
                nu: Matern::ThreeHalves,
                shape: SpatialShape::Matern32,
            };
            let (dm, dv, _) = run_on(grid.clone(), &case, seed, true, kriging, 60.0);
            assert!(
                dm < 1e-8 && dv < 1e-8,
                "seed {seed} {kriging:?}: mean {dm:e}, variance {dv:e}"
            );
        }
    }
}
