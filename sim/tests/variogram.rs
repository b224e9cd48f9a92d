//! Variogram fitting recovers the hyperparameters of a field drawn from a known separable GP.

use clarity_server::model::estimator::FieldModel;
use clarity_server::model::grid::Domain;
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_sim::synthetic::sample_gp_wind;
use clarity_sim::variogram::{EmpiricalVariogram, fit_all, fit_pair};

#[test]
fn variogram_fit_recovers_known_hyperparameters_within_ten_percent() {
    let (sigma, ell_t, ell_s) = (2.0, 600.0, 1500.0);
    let model = FieldModel::new(
        TemporalKernel::new(Matern::Half, sigma, ell_t).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, ell_s).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    let domain = Domain::from_size(20_000.0, 20_000.0).unwrap();
    let data = sample_gp_wind(&model, domain, 500.0, 60.0, 12_000.0, 3).unwrap();
    let v =
        EmpiricalVariogram::from_dataset(&data, 3.0 * ell_t, 3.0 * ell_s, (12, 12), 2_000_000, 11);
    let fit = fit_pair(&v, Matern::Half, SpatialShape::Matern12).unwrap();
    let rel = |a: f64, b: f64| (a - b).abs() / b;
    assert!(
        rel(fit.temporal.sigma(), sigma) < 0.1,
        "σ {}",
        fit.temporal.sigma()
    );
    assert!(
        rel(fit.temporal.lengthscale(), ell_t) < 0.1,
        "ℓ_t {}",
        fit.temporal.lengthscale()
    );
    assert!(
        rel(fit.spatial.lengthscale(), ell_s) < 0.1,
        "ℓ_s {}",
        fit.spatial.lengthscale()
    );
    // Among every kernel pair, the true shape pair fits best or within a hair of it.
    let all = fit_all(&v);
    assert_eq!(all.len(), 12);
    let truth = all
        .iter()
        .find(|f| {
            f.temporal.smoothness() == Matern::Half && f.spatial.shape() == SpatialShape::Matern12
        })
        .unwrap();
    assert!(
        truth.residual <= all[0].residual * 1.05,
        "true pair {} vs best {:?}",
        truth.residual,
        all[0]
    );
}
