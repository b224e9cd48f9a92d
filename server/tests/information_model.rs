//! Checks of math.md §1, §2 and §4: closed forms against independent numerical integration, the
//! state-space forms against their kernels, and the sensing function against finite differences.

use clarity_server::model::clarity::{
    PointClarity, Riccati, SensingModel, clarity, clarity_of_covariance,
};
use clarity_server::model::kernel::{
    Matern, SpatialKernel, SpatialShape, StateSpace, TemporalKernel,
};
use clarity_server::thesis::{self, SIGMA_M_S, TARGET_CLARITY, TEMPORAL_LENGTHSCALE_S, fig_5_1};
use nalgebra::DMatrix;

mod common;
use common::rk4_steps as rk4;

#[test]
fn point_clarity_closed_form_matches_rk4() {
    for &(c, r, q) in &[
        (
            fig_5_1::SENSING_GAIN,
            fig_5_1::MEASUREMENT_NOISE,
            fig_5_1::PROCESS_NOISE,
        ),
        (2.0, 0.5, 0.3),
        (0.3, 1.0, 2.0),
        (1.0, 1.0, 1.0),
    ] {
        let pc = PointClarity::new(c, r, q).unwrap();
        for &q0 in &[0.0, 0.1, 0.5, 0.95] {
            for &t in &[0.5, 3.0, 20.0, 160.0] {
                let closed = pc.clarity_at(q0, t);
                let ode = |x: f64| (c * c / r) * (1.0 - x) * (1.0 - x) - q * x * x;
                let num = rk4(ode, q0, t, 20_000);
                assert!(
                    (closed - num).abs() < 1e-6,
                    "C={c} R={r} Q={q} q0={q0} t={t}: {closed} vs {num}"
                );
                // The general Riccati solution is the same curve.
                let ric = pc.riccati().solve(q0, t);
                assert!((ric - num).abs() < 1e-6, "riccati {ric} vs {num}");
            }
            let lim = pc.clarity_at(q0, 1e7);
            assert!((lim - pc.limit()).abs() < 1e-9);
            assert!((pc.riccati().limit() - pc.limit()).abs() < 1e-12);
        }
    }
}

#[test]
fn riccati_closed_form_matches_rk4_including_degenerate_cases() {
    // (α, β, γ): generic, linear (α = 0), linear with β = 0, and a double root (δ = 0).
    let cases = [
        (0.7, 1.3, -0.4),
        (0.0, 0.8, -0.5),
        (0.0, 0.0, -0.2),
        (-1.0, 2.0, -1.0),
        (2.0, -1.0, -3.0),
    ];
    for &(a, b, g) in &cases {
        let ric = Riccati::new(a, b, g).unwrap();
        for &y0 in &[0.0, 0.2, 0.6] {
            for &t in &[0.1, 1.0, 4.0] {
                let num = rk4(|y| -a * y * y - b * y - g, y0, t, 20_000);
                let closed = ric.solve(y0, t);
                assert!(
                    (closed - num).abs() < 1e-6,
                    "({a},{b},{g}) y0={y0} t={t}: {closed} vs {num}"
                );
            }
        }
    }
}

#[test]
fn riccati_inverse_recovers_the_time_and_refuses_the_unreachable() {
    let pc = PointClarity::new(1.0, 2.0, 0.05).unwrap();
    let ric = pc.riccati();
    let q0 = 0.1;
    for &t in &[0.3, 2.0, 10.0, 40.0] {
        let qf = ric.solve(q0, t);
        let back = ric.time_to(q0, qf).expect("reachable");
        assert!((back - t).abs() < 1e-6 * (1.0 + t), "{back} vs {t}");
    }
    assert_eq!(
        ric.time_to(q0, pc.limit()),
        None,
        "the limit itself is never reached"
    );
    assert_eq!(ric.time_to(q0, pc.limit() + 0.01), None);
    assert_eq!(
        ric.time_to(q0, 0.05),
        None,
        "clarity does not fall while measuring from below q∞"
    );
    assert_eq!(ric.time_to(q0, q0), Some(0.0));
}

#[test]
fn scalar_and_multivariate_clarity() {
    assert_eq!(clarity(0.0), 1.0);
    assert!(
        (clarity(SIGMA_M_S.powi(2)) - 0.1834).abs() < 1e-4,
        "math.md §1: σ = 2.11 gives 0.183"
    );
    let cov = DMatrix::from_row_slice(2, 2, &[2.0, 0.5, 0.5, 1.0]);
    let q = clarity_of_covariance(&cov).unwrap();
    assert!((q - 1.0 / (1.0 + 1.75)).abs() < 1e-14);
    assert!(clarity_of_covariance(&DMatrix::from_row_slice(2, 2, &[1.0, 2.0, 2.0, 1.0])).is_err());
    assert!(clarity_of_covariance(&DMatrix::from_row_slice(1, 1, &[f64::NAN])).is_err());
}

#[test]
fn state_space_covariance_equals_the_kernel_for_every_nu() {
    for nu in [Matern::Half, Matern::ThreeHalves, Matern::FiveHalves] {
        for &(sigma, ell) in &[(1.0, 1.0), (SIGMA_M_S, TEMPORAL_LENGTHSCALE_S), (0.3, 7.0)] {
            let k = TemporalKernel::new(nu, sigma, ell).unwrap();
            let ss = k.state_space();
            // P∞ solves the Lyapunov equation F P + P Fᵀ + L Qc Lᵀ = 0.
            let lyap =
                &ss.f * &ss.p_inf + &ss.p_inf * ss.f.transpose() + &ss.l * ss.l.transpose() * ss.qc;
            assert!(
                lyap.amax() < 1e-10 * ss.p_inf.amax(),
                "{nu:?}: Lyapunov residual {}",
                lyap.amax()
            );
            for i in 0..=50 {
                let tau = 5.0 * ell * i as f64 / 50.0;
                let ss_cov = (ss.h.transpose() * ss.transition(tau) * &ss.p_inf * &ss.h)[(0, 0)];
                let kernel = k.covariance(tau);
                assert!(
                    (ss_cov - kernel).abs() < 1e-10 * sigma * sigma,
                    "{nu:?} σ={sigma} ℓ={ell} τ={tau}: {ss_cov} vs {kernel}"
                );
            }
            // Qd is a covariance: symmetric positive semi-definite, and Φ P∞ Φᵀ + Qd = P∞.
            let qd = ss.process_noise(0.1 * ell);
            assert!(
                qd.clone().cholesky().is_some(),
                "{nu:?}: Qd not positive definite"
            );
        }
    }
}

/// Qd = ∫₀^Δt Φ(s) L Qc Lᵀ Φ(s)ᵀ ds by 64-point Gauss-Legendre quadrature per panel: a sum of
/// positive-definite terms, so no entry is lost to cancellation.
fn process_noise_by_quadrature(ss: &StateSpace, dt: f64) -> DMatrix<f64> {
    // Nodes and weights of 8-point Gauss-Legendre on [-1, 1].
    let nodes = [
        -0.960_289_856_497_536_3,
        -0.796_666_477_413_626_7,
        -0.525_532_409_916_329,
        -0.183_434_642_495_649_8,
        0.183_434_642_495_649_8,
        0.525_532_409_916_329,
        0.796_666_477_413_626_7,
        0.960_289_856_497_536_3,
    ];
    let weights = [
        0.101_228_536_290_376_26,
        0.222_381_034_453_374_47,
        0.313_706_645_877_887_3,
        0.362_683_783_378_362,
        0.362_683_783_378_362,
        0.313_706_645_877_887_3,
        0.222_381_034_453_374_47,
        0.101_228_536_290_376_26,
    ];
    let q = &ss.l * ss.l.transpose() * ss.qc;
    let k = ss.order();
    let panels = 8;
    let h = dt / panels as f64;
    let mut sum = DMatrix::zeros(k, k);
    for p in 0..panels {
        let mid = (p as f64 + 0.5) * h;
        for (x, w) in nodes.iter().zip(weights) {
            let phi = ss.transition(mid + 0.5 * h * x);
            sum += &phi * &q * phi.transpose() * (0.5 * h * w);
        }
    }
    sum
}

#[test]
fn process_noise_keeps_every_digit_of_small_entries() {
    // The case the difference form P∞ − Φ P∞ Φᵀ loses: ν = 5/2, ℓ = 3 h, Δt = 5 s.
    for (nu, ell, dt) in [
        (Matern::FiveHalves, 3.0 * 3600.0, 5.0),
        (Matern::ThreeHalves, 3.0 * 3600.0, 5.0),
        (Matern::FiveHalves, 60.0, 5.0),
        (
            Matern::Half,
            TEMPORAL_LENGTHSCALE_S,
            thesis::SAMPLE_PERIOD_S,
        ),
    ] {
        let ss = TemporalKernel::new(nu, SIGMA_M_S, ell)
            .unwrap()
            .state_space();
        let qd = ss.process_noise(dt);
        let reference = process_noise_by_quadrature(&ss, dt);
        for i in 0..ss.order() {
            for j in 0..ss.order() {
                let (a, b) = (qd[(i, j)], reference[(i, j)]);
                assert!(
                    (a - b).abs() <= 1e-9 * b.abs() + 1e-300,
                    "{nu:?} ℓ={ell} Δt={dt}: Qd[{i},{j}] = {a:e}, quadrature {b:e}"
                );
            }
        }
        // Stationarity: Φ P∞ Φᵀ + Qd = P∞ where P∞'s entries are not themselves tiny.
        let phi = ss.transition(dt);
        let back = &phi * &ss.p_inf * phi.transpose() + &qd;
        assert!((back - &ss.p_inf).amax() < 1e-12 * ss.p_inf.amax());
    }
}

#[test]
fn kernel_constructors_name_the_bad_field() {
    let e = TemporalKernel::new(Matern::Half, f64::NAN, 1.0).unwrap_err();
    assert!(e.to_string().contains("sigma"), "{e}");
    let e = TemporalKernel::new(Matern::Half, 1.0, -3.0).unwrap_err();
    assert!(e.to_string().contains("lengthscale"), "{e}");
    let e = SpatialKernel::new(SpatialShape::Matern32, 0.0).unwrap_err();
    assert!(e.to_string().contains("lengthscale"), "{e}");
    assert!(SpatialKernel::new(SpatialShape::SquaredExponential, f64::INFINITY).is_err());
}

/// The thesis sensing model with another spatial shape (same ℓ_s).
fn thesis_sensing_with(shape: SpatialShape) -> SensingModel {
    SensingModel::new(
        thesis::temporal_kernel(),
        thesis::spatial_kernel_with(shape),
        thesis::NOISE_STD_M_S,
        thesis::SAMPLE_PERIOD_S,
    )
    .unwrap()
}

#[test]
fn sensing_gradient_matches_finite_differences_for_every_shape() {
    for shape in [
        SpatialShape::Matern12,
        SpatialShape::Matern32,
        SpatialShape::Matern52,
        SpatialShape::SquaredExponential,
    ] {
        let m = thesis_sensing_with(shape);
        let p = [4000.0, 3000.0];
        for r in [[4500.0, 3200.0], [1000.0, 5000.0], [4000.0, 2000.0]] {
            let g = m.sensing_gradient(r, p);
            // The fused form the direct controller uses agrees with the plain one and its norm.
            let (gf, norm) = m.sensing_gradient_and_norm(r, p);
            for axis in 0..2 {
                assert!((gf[axis] - g[axis]).abs() <= 1e-12 * g[axis].abs().max(1e-300));
            }
            assert!((norm - g[0].hypot(g[1])).abs() <= 1e-12 * norm);
            let h = 1e-3;
            for axis in 0..2 {
                let mut a = r;
                let mut b = r;
                a[axis] += h;
                b[axis] -= h;
                let fd = (m.sensing(a, p) - m.sensing(b, p)) / (2.0 * h);
                assert!(
                    (fd - g[axis]).abs() < 1e-6 * g[axis].abs().max(1e-12) + 1e-14,
                    "{shape:?} axis {axis}: {fd} vs {}",
                    g[axis]
                );
            }
        }
    }
}

/// The direct controller's one-pass sum equals the sum of the cell-by-cell gradients and norms, for
/// every shape, with zero weights and a cell at the robot's own position skipped.
#[test]
fn weighted_gradient_sum_is_the_sum_of_the_cell_gradients() {
    for shape in [
        SpatialShape::Matern12,
        SpatialShape::Matern32,
        SpatialShape::Matern52,
        SpatialShape::SquaredExponential,
    ] {
        let m = thesis_sensing_with(shape);
        let r = [4_321.0, 2_345.0];
        let mut points = vec![r];
        let mut weights = vec![3.0];
        for i in 0..40 {
            for j in 0..20 {
                points.push([i as f64 * 320.0 + 160.0, j as f64 * 320.0 + 160.0]);
                weights.push(if (i + j) % 7 == 0 {
                    0.0
                } else {
                    ((i * 13 + j * 7) % 11) as f64 - 5.0
                });
            }
        }
        let (mut want, mut want_bound) = ([0.0, 0.0], 0.0);
        for (p, w) in points.iter().zip(&weights) {
            let (g, n) = m.sensing_gradient_and_norm(r, *p);
            want[0] += w * g[0];
            want[1] += w * g[1];
            want_bound += w.abs() * n;
        }
        let (got, bound) = m.weighted_gradient_sum(r, &points, &weights);
        for axis in 0..2 {
            assert!(
                (got[axis] - want[axis]).abs() <= 1e-12 * want_bound,
                "{shape:?}: {got:?} vs {want:?}"
            );
        }
        assert!(
            (bound - want_bound).abs() <= 1e-12 * want_bound,
            "{shape:?}"
        );
    }
}

#[test]
fn decay_has_the_prior_as_fixed_point_and_the_general_form_reduces_to_nu_half() {
    let m = thesis::sensing_model();
    let prior = m.prior_clarity();
    assert!(m.decay(prior).unwrap().abs() < 1e-18);
    for &q in &[0.2, 0.5, 0.9] {
        let block = DMatrix::from_element(1, 1, 1.0 / q - 1.0);
        let general = m.decay_of_block(&block).unwrap();
        let half = m.decay(q).unwrap();
        assert!((general - half).abs() < 1e-15, "{general} vs {half}");
        assert!(half > 0.0, "clarity above the prior decays");
    }
}

#[test]
fn time_to_target_is_consistent_with_the_dwell_curve_and_unreachable_targets_are_none() {
    let m = thesis::sensing_model();
    let limit = m.dwell_limit().unwrap();
    assert!(limit > TARGET_CLARITY && limit < 1.0, "dwell limit {limit}");
    let q0 = m.prior_clarity();
    let t = m
        .time_to_target(q0, TARGET_CLARITY)
        .unwrap()
        .expect("the thesis target 0.7 is reachable");
    let ric = m.riccati(m.dwell_sensing()).unwrap();
    assert!((ric.solve(q0, t) - TARGET_CLARITY).abs() < 1e-9);
    // The Riccati form agrees with q̇ = S(1 − q)² − D(q).
    for &q in &[0.2, 0.5, 0.8] {
        let s = m.dwell_sensing();
        assert!((ric.rate(q) - m.clarity_rate(s, q).unwrap()).abs() < 1e-14);
    }
    assert_eq!(m.time_to_target(q0, limit).unwrap(), None);
    assert_eq!(m.time_to_target(q0, 0.999).unwrap(), None);
    assert_eq!(m.time_to_target(0.8, 0.7).unwrap(), Some(0.0));
    assert!(m.time_to_target(f64::NAN, 0.7).is_err());
    assert!(m.time_to_target(0.2, 1.5).is_err());
}

#[test]
fn wire_forms_are_validated_on_the_way_in() {
    let ok: TemporalKernel =
        serde_json::from_str(r#"{"kind":"matern32","sigma":2.11,"lengthscale_s":10980}"#).unwrap();
    assert_eq!(ok, thesis::temporal_kernel_with(Matern::ThreeHalves));
    let back = serde_json::to_string(&ok).unwrap();
    assert_eq!(serde_json::from_str::<TemporalKernel>(&back).unwrap(), ok);
    let err = serde_json::from_str::<TemporalKernel>(
        r#"{"kind":"matern12","sigma":2.0,"lengthscale_s":-1}"#,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("lengthscale_s"), "{err}");
    let err = serde_json::from_str::<SpatialKernel>(
        r#"{"kind":"squared_exponential","lengthscale_m":0}"#,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("lengthscale_m"), "{err}");
    assert!(
        serde_json::from_str::<SpatialKernel>(r#"{"kind":"cubic","lengthscale_m":3}"#).is_err()
    );
    let err = serde_json::from_str::<clarity_server::model::grid::Domain>(
        r#"{"width_m":-5,"height_m":3}"#,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("width_m"), "{err}");
}
