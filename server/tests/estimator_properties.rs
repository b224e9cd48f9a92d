//! Invariants of the estimator over whole input spaces: the covariance stays symmetric positive
//! definite, clarity stays in [0, 1] and never falls through an update, bad inputs are errors, and the
//! point clarity model of math.md §4 is the filter's own clarity rate.

use clarity_server::ModelError;
use clarity_server::model::clarity::clarity;
use clarity_server::model::estimator::{
    Assimilation, Estimator, EstimatorConfig, FieldModel, FilterBytes, Kriging, Measurement,
};
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_server::thesis::{self, SIGMA_M_S};
use nalgebra::DMatrix;
use proptest::prelude::*;

fn nu_strategy() -> impl Strategy<Value = Matern> {
    prop_oneof![
        Just(Matern::Half),
        Just(Matern::ThreeHalves),
        Just(Matern::FiveHalves)
    ]
}

fn kriging_strategy() -> impl Strategy<Value = Kriging> {
    prop_oneof![
        Just(Kriging::Exact),
        (1usize..12).prop_map(|k| Kriging::Local { neighbours: k })
    ]
}

/// A measurement in unit-square coordinates with its value.
type UnitMeasurement = ([f64; 2], f64);

/// A sequence of batches: (time since the last batch, measurements).
fn batches() -> impl Strategy<Value = Vec<(f64, Vec<UnitMeasurement>)>> {
    prop::collection::vec(
        (
            0.0f64..50.0,
            prop::collection::vec(([0.0f64..=1.0, 0.0f64..=1.0], -5.0f64..5.0), 0..6),
        ),
        1..10,
    )
}

/// A small, fast field with the thesis's σ.
fn build(nu: Matern, shape: SpatialShape, ell_s: f64, kriging: Kriging) -> Estimator {
    let grid = Grid::regular(Domain::from_size(1000.0, 700.0).unwrap(), 250.0, 175.0).unwrap();
    let model = FieldModel::new(
        TemporalKernel::new(nu, SIGMA_M_S, 90.0).unwrap(),
        SpatialKernel::new(shape, ell_s).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    Estimator::new(
        grid,
        model,
        EstimatorConfig {
            kriging,
            ..Default::default()
        },
        0.0,
    )
    .unwrap()
}

fn to_measurements(b: &[UnitMeasurement]) -> Vec<Measurement> {
    b.iter()
        .map(|(p, v)| Measurement {
            position: [p[0] * 1000.0, p[1] * 700.0],
            values: vec![*v, -v],
        })
        .collect()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn covariance_stays_symmetric_positive_definite(
        nu in nu_strategy(),
        kriging in kriging_strategy(),
        ell_s in 150.0f64..800.0,
        seq in batches(),
    ) {
        let mut est = build(nu, SpatialShape::Matern12, ell_s, kriging);
        let mut t = 0.0;
        for (dt, b) in &seq {
            t += dt;
            est.assimilate(t, &to_measurements(b)).unwrap();
            let p = est.covariance();
            let n = p.nrows();
            let pm = DMatrix::from_fn(n, n, |i, j| p[(i, j)]);
            let asym = (&pm - pm.transpose()).amax();
            prop_assert!(asym <= 1e-12 * pm.amax(), "asymmetry {asym:e}");
            let stored = est.stored_asymmetry();
            prop_assert!(stored <= 1e-14, "stored Ẽ asymmetry {stored:e}");
            prop_assert!(pm.clone().cholesky().is_some(), "covariance not positive definite at t = {t}");
        }
    }

    #[test]
    fn smooth_spatial_kernels_stay_positive_semidefinite_to_rounding(
        shape in prop_oneof![Just(SpatialShape::Matern32), Just(SpatialShape::Matern52), Just(SpatialShape::SquaredExponential)],
        ell_s in 100.0f64..400.0,
        seq in batches(),
    ) {
        let mut est = build(Matern::Half, shape, ell_s, Kriging::Exact);
        let mut t = 0.0;
        for (dt, b) in &seq {
            t += dt;
            est.assimilate(t, &to_measurements(b)).unwrap();
        }
        let p = est.covariance();
        let n = p.nrows();
        let pm = DMatrix::from_fn(n, n, |i, j| 0.5 * (p[(i, j)] + p[(j, i)]));
        let eig = pm.symmetric_eigenvalues();
        let (lo, hi) = eig.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), &e| (lo.min(e), hi.max(e)));
        prop_assert!(lo >= -1e-10 * hi, "smallest eigenvalue {lo:e} of {hi:e}");
    }

    #[test]
    fn clarity_stays_in_unit_interval_and_updates_never_lower_it(
        nu in nu_strategy(),
        kriging in kriging_strategy(),
        seq in batches(),
    ) {
        let mut est = build(nu, SpatialShape::Matern12, 300.0, kriging);
        let prior = clarity(SIGMA_M_S * SIGMA_M_S);
        for q in est.clarity_map() {
            prop_assert!((q - prior).abs() < 1e-15);
        }
        let mut t = 0.0;
        for (dt, b) in &seq {
            t += dt;
            est.predict_to(t).unwrap();
            let before = est.clarity_map();
            est.assimilate(t, &to_measurements(b)).unwrap();
            let after = est.clarity_map();
            for (a, b) in after.iter().zip(&before) {
                prop_assert!((0.0..=1.0).contains(a));
                prop_assert!(*a >= b - 1e-12, "clarity fell through an update: {b} -> {a}");
            }
        }
    }
}

#[test]
fn prior_clarity_is_one_over_one_plus_sigma_squared() {
    let est = build(
        Matern::ThreeHalves,
        SpatialShape::Matern12,
        300.0,
        Kriging::Exact,
    );
    let q = 1.0 / (1.0 + SIGMA_M_S * SIGMA_M_S);
    assert!(est.clarity_map().iter().all(|c| (c - q).abs() < 1e-15));
    let e = est.estimate_at([10.0, 600.0]).unwrap();
    assert!((e.clarity - q).abs() < 1e-12, "{}", e.clarity);
    assert!(e.mean.iter().all(|m| *m == 0.0));
}

#[test]
fn point_clarity_rate_matches_the_filters_own_clarity_change() {
    // The check of math.md §4 against the filter, on the thesis kernel shape
    // (Matérn-1/2 × Matérn-1/2).
    let grid = Grid::regular(Domain::from_size(1000.0, 1000.0).unwrap(), 250.0, 250.0).unwrap();
    let (ip, ir) = (5, 6);
    let (p, r) = (grid.points()[ip], grid.points()[ir]);
    let model = |noise: f64| {
        FieldModel::new(
            TemporalKernel::new(Matern::Half, 1.3, 500.0).unwrap(),
            SpatialKernel::new(SpatialShape::Matern12, 600.0).unwrap(),
            noise,
            1,
        )
        .unwrap()
    };
    let filter = |noise: f64| {
        Estimator::new(grid.clone(), model(noise), EstimatorConfig::default(), 0.0).unwrap()
    };

    // Decay: from a state above the prior (one precise measurement at p), predict a small step.
    let mut est = filter(0.3);
    est.assimilate(
        0.0,
        &[Measurement {
            position: p,
            values: vec![0.0],
        }],
    )
    .unwrap();
    let q0 = est.clarity_map()[ip];
    let dt = 0.01;
    est.predict_to(dt).unwrap();
    let fd = (est.clarity_map()[ip] - q0) / dt;
    let decay = model(0.3).sensing(dt).unwrap().decay(q0).unwrap();
    assert!(
        (fd + decay).abs() < 1e-4 * decay,
        "decay: {fd} vs {}",
        -decay
    );

    // Gain: one measurement at r every ΔT is the rate S(r, p)(1 − q)² to first order in the
    // information per measurement, so the relative error falls like 1/σ_m².
    let big_dt = 5.0;
    let errs: Vec<f64> = [20.0, 40.0, 80.0]
        .iter()
        .map(|&noise| {
            let mut est = filter(noise);
            let q = est.clarity_map()[ip];
            est.assimilate(
                0.0,
                &[Measurement {
                    position: r,
                    values: vec![0.0],
                }],
            )
            .unwrap();
            let fd = (est.clarity_map()[ip] - q) / big_dt;
            let rate = model(noise).sensing(big_dt).unwrap().sensing(r, p) * (1.0 - q) * (1.0 - q);
            (fd - rate).abs() / rate
        })
        .collect();
    assert!(errs[2] < 2e-3, "{errs:?}");
    assert!(
        errs[0] > 3.0 * errs[1] && errs[1] > 3.0 * errs[2],
        "{errs:?}"
    );
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let domain = Domain::from_size(1000.0, 700.0).unwrap();
    assert!(matches!(
        Grid::from_points(domain, vec![]),
        Err(ModelError::Empty { .. })
    ));
    assert!(matches!(
        Grid::from_points(domain, vec![[2000.0, 0.0]]),
        Err(ModelError::OutsideDomain { .. })
    ));
    assert!(Grid::regular(domain, f64::NAN, 10.0).is_err());
    assert!(Grid::regular(domain, -5.0, 10.0).is_err());
    assert!(
        Grid::regular(domain, 1e-6, 1e-6).is_err(),
        "10^15 points is refused before allocating"
    );
    assert!(Domain::from_size(0.0, 5.0).is_err());
    assert!(Domain::new(f64::INFINITY, 0.0, 1.0, 1.0).is_err());
    let k = TemporalKernel::new(Matern::Half, 1.0, 10.0).unwrap();
    let s = SpatialKernel::new(SpatialShape::Matern12, 100.0).unwrap();
    assert!(FieldModel::new(k, s, 0.0, 2).is_err());
    assert!(FieldModel::new(k, s, f64::NAN, 2).is_err());
    assert!(FieldModel::new(k, s, 0.5, 0).is_err());

    let mut est = build(Matern::Half, SpatialShape::Matern12, 300.0, Kriging::Exact);
    let ok = |v: f64| Measurement {
        position: [100.0, 100.0],
        values: vec![v, v],
    };
    est.assimilate(10.0, &[ok(1.0)]).unwrap();
    let before = est.clarity_map();
    let errs = [
        est.assimilate(f64::NAN, &[ok(1.0)]).unwrap_err(),
        est.assimilate(5.0, &[ok(1.0)]).unwrap_err(),
        est.assimilate(20.0, &[ok(f64::NAN)]).unwrap_err(),
        est.assimilate(
            20.0,
            &[
                ok(1.0),
                Measurement {
                    position: [-1.0, 5.0],
                    values: vec![0.0, 0.0],
                },
            ],
        )
        .unwrap_err(),
        est.assimilate(
            20.0,
            &[Measurement {
                position: [f64::NAN, 5.0],
                values: vec![0.0, 0.0],
            }],
        )
        .unwrap_err(),
        est.assimilate(
            20.0,
            &[Measurement {
                position: [5.0, 5.0],
                values: vec![0.0],
            }],
        )
        .unwrap_err(),
        est.predict_to(1.0).unwrap_err(),
        est.estimate_at([5000.0, 0.0]).unwrap_err(),
        est.mean_map(2).unwrap_err(),
    ];
    assert!(matches!(errs[1], ModelError::InThePast { .. }));
    assert!(
        errs[3].to_string().contains("measurement.position"),
        "{}",
        errs[3]
    );
    assert!(
        errs[5].to_string().contains("measurement.values"),
        "{}",
        errs[5]
    );
    assert_eq!(est.time(), 10.0, "a refused batch changes nothing");
    assert_eq!(est.clarity_map(), before);
}

#[test]
fn memory_budget_refuses_large_grids_and_names_grid_and_bytes() {
    let grid = thesis::grid();
    assert_eq!(grid.len(), 1600);
    let model = thesis::field_model_with(Matern::ThreeHalves);
    let config = EstimatorConfig {
        memory_budget: 50 << 20,
        kriging: Kriging::Local { neighbours: 16 },
        ..Default::default()
    };
    let err = Estimator::new(grid.clone(), model, config, 0.0)
        .err()
        .expect("3200² doubles exceed 50 MiB");
    let msg = err.to_string();
    // Ẽ, 3200² doubles; the pending columns, 3200 × PENDING_RANK; the clones' covariance with the
    // state, 3200 × MAX_CLONES, and their own, MAX_CLONES².
    assert!(
        msg.contains("1600 points") && msg.contains("84795392 bytes"),
        "{msg}"
    );
    let config = EstimatorConfig {
        memory_budget: 100 << 20,
        ..config
    };
    assert!(Estimator::new(grid, model, config, 0.0).is_ok());
}

/// What the memory budgets count of a filter (FilterBytes) covers what it holds once its clone
/// pool and pending columns are full, for every assimilation, kriging and temporal order, and
/// stays close to it: batches of 7 readings, so that the pending block would overshoot its 80
/// columns if it were not flushed first.
#[test]
fn the_memory_budget_covers_what_a_filter_holds() {
    let grid = Grid::regular(Domain::from_size(1000.0, 700.0).unwrap(), 50.0, 50.0).unwrap();
    for (nu, shape, kriging) in [
        (
            Matern::Half,
            SpatialShape::Matern12,
            Kriging::Local { neighbours: 16 },
        ),
        (
            Matern::ThreeHalves,
            SpatialShape::SquaredExponential,
            Kriging::Exact,
        ),
    ] {
        let model = FieldModel::new(
            TemporalKernel::new(nu, SIGMA_M_S, 900.0).unwrap(),
            SpatialKernel::new(shape, 300.0).unwrap(),
            0.5,
            1,
        )
        .unwrap();
        for assimilation in [Assimilation::Conservative, Assimilation::White] {
            let config = EstimatorConfig {
                kriging,
                assimilation,
                ..Default::default()
            };
            let budget = FilterBytes::of(grid.len(), &model, &config).total(1);
            let mut est = Estimator::new(grid.clone(), model, config, 0.0).unwrap();
            let mut most = 0;
            for step in 1..=40 {
                let batch: Vec<Measurement> = (0..7)
                    .map(|k| {
                        let s = (step * 7 + k) as f64;
                        Measurement {
                            position: [
                                (37.0 * s + 13.0 * k as f64) % 1000.0,
                                (23.0 * s + 11.0) % 700.0,
                            ],
                            values: vec![0.1 * k as f64],
                        }
                    })
                    .collect();
                est.assimilate(5.0 * step as f64, &batch).unwrap();
                most = most.max(est.dense_bytes() as u128);
            }
            assert!(
                most <= budget && most * 100 >= 95 * budget,
                "{nu:?} {kriging:?} {assimilation:?}: holds {most} bytes, the budget counts {budget}"
            );
        }
    }
}

#[test]
fn general_decay_of_a_covariance_block_matches_the_filter_for_smoother_kernels() {
    // math.md §4 for ν = 3/2 and 5/2: D = q² H(FΣ + ΣFᵀ + L Qc Lᵀ)Hᵀ from the point's temporal
    // block Σ. (An earlier statement had a leading minus; this test pins the sign that makes
    // q̇ = −D under prediction.)
    let grid = Grid::regular(Domain::from_size(1000.0, 1000.0).unwrap(), 250.0, 250.0).unwrap();
    let ip = 5;
    for nu in [Matern::ThreeHalves, Matern::FiveHalves] {
        let model = FieldModel::new(
            TemporalKernel::new(nu, 1.3, 500.0).unwrap(),
            SpatialKernel::new(SpatialShape::Matern12, 600.0).unwrap(),
            0.3,
            1,
        )
        .unwrap();
        let mut est = Estimator::new(grid.clone(), model, EstimatorConfig::default(), 0.0).unwrap();
        let p = grid.points()[ip];
        est.assimilate(
            0.0,
            &[Measurement {
                position: p,
                values: vec![0.0],
            }],
        )
        .unwrap();
        est.assimilate(
            40.0,
            &[Measurement {
                position: p,
                values: vec![0.0],
            }],
        )
        .unwrap();
        let nk = nu.order();
        let cov = est.covariance();
        let block = DMatrix::from_fn(nk, nk, |a, b| cov[(ip * nk + a, ip * nk + b)]);
        let decay = model.sensing(5.0).unwrap().decay_of_block(&block).unwrap();
        let q0 = est.clarity_map()[ip];
        let dt = 1e-3;
        est.predict_to(40.0 + dt).unwrap();
        let fd = (est.clarity_map()[ip] - q0) / dt;
        assert!(
            decay > 1e-4,
            "{nu:?}: the case must decay measurably, D = {decay}"
        );
        assert!(
            (fd + decay).abs() < 1e-3 * decay.abs(),
            "{nu:?}: {fd} vs {}",
            -decay
        );
    }
}
