//! The energy-aware dwell time (thesis 5.1.3.1, Fig. 5.1) and the feasibility bounds (math.md §4)
//! against independent oracles: RK4 integration of the clarity ODEs, brute-force search over T,
//! the thesis's numbers (math.md §9), the explicit stationary variance, and simulated fleets.

use clarity_server::error::ModelError;
use clarity_server::model::clarity::SensingModel;
use clarity_server::model::grid::{Domain, Grid};
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_server::preflight::dwell::{
    Dwell, EnergyModel, check_target, fleet_bound, held_clarity, hold_limit, total_sensing_rate,
};
use clarity_server::thesis::{self, fig_5_1};
use proptest::prelude::*;

mod common;
use common::rk4;

fn thesis_ode(q: f64) -> f64 {
    // math.md §1 with C = 1, R = 20, Q = 0.001.
    let (c, r, q_noise) = (
        fig_5_1::SENSING_GAIN,
        fig_5_1::MEASUREMENT_NOISE,
        fig_5_1::PROCESS_NOISE,
    );
    c * c * (1.0 - q) * (1.0 - q) / r - q_noise * q * q
}

#[test]
fn thesis_dwell_curve_rises_49_7_percent_from_10_to_20_s_and_2_6_percent_from_160_to_320_s() {
    let d = Dwell::thesis();
    let rise = |a: f64, b: f64| (d.clarity_at(b) - d.clarity_at(a)) / d.clarity_at(a);
    assert!(
        (rise(10.0, 20.0) - 0.497).abs() < 5e-4,
        "{}",
        rise(10.0, 20.0)
    );
    assert!(
        (rise(160.0, 320.0) - 0.026).abs() < 5e-4,
        "{}",
        rise(160.0, 320.0)
    );
    // And the curve is the ODE's.
    for t in [1.0, 10.0, 57.4, 320.0] {
        let ode = rk4(thesis_ode, 0.0, t, 1e-2);
        assert!(
            (d.clarity_at(t) - ode).abs() < 1e-9,
            "t {t}: {} vs {ode}",
            d.clarity_at(t)
        );
    }
    // q∞ = k/(k + 1) with k = C/√(QR) (math.md §1).
    let k = fig_5_1::SENSING_GAIN / (fig_5_1::PROCESS_NOISE * fig_5_1::MEASUREMENT_NOISE).sqrt();
    assert!((d.hold_limit() - k / (k + 1.0)).abs() < 1e-12);
}

#[test]
fn thesis_optimal_dwell_is_57_s() {
    let opt = Dwell::thesis().optimum();
    // The thesis reads T* = 57.4 s off its figure; the exact optimum of q/E is 57.33 s.
    assert!((opt.dwell_s - 57.33).abs() < 0.01, "{opt:?}");
    let (p0, p1) = (fig_5_1::FIXED_ENERGY_J, fig_5_1::HOVER_POWER_W);
    assert!((opt.energy_j - (p0 + p1 * opt.dwell_s)).abs() < 1e-9);
    assert!((opt.gain_per_joule - opt.clarity / opt.energy_j).abs() < 1e-18);
}

/// Brute force: the best of (q(T) − q₀)/E(T) over T on a fine grid, with q(T) by RK4 from the ODE.
fn brute_force(c: f64, r: f64, q: f64, p0: f64, p1: f64, q0: f64, t_max: f64) -> (f64, f64) {
    let f = |x: f64| c * c * (1.0 - x) * (1.0 - x) / r - q * x * x;
    let n = 4000;
    let h = t_max / n as f64;
    let (mut best, mut at) = (f64::MIN, 0.0);
    let mut x = q0;
    for i in 1..=n {
        x = rk4(f, x, h, h / 20.0);
        let t = i as f64 * h;
        let ratio = (x - q0) / (p0 + p1 * t);
        if ratio > best {
            best = ratio;
            at = t;
        }
    }
    (at, best)
}

#[test]
fn thesis_dwell_optimum_matches_brute_force_search() {
    let opt = Dwell::thesis().optimum();
    let (t, best) = brute_force(
        fig_5_1::SENSING_GAIN,
        fig_5_1::MEASUREMENT_NOISE,
        fig_5_1::PROCESS_NOISE,
        fig_5_1::FIXED_ENERGY_J,
        fig_5_1::HOVER_POWER_W,
        fig_5_1::START_CLARITY,
        400.0,
    );
    assert!((opt.dwell_s - t).abs() <= 0.2, "{} vs {t}", opt.dwell_s);
    assert!(
        opt.gain_per_joule >= best - 1e-15,
        "{} < {best}",
        opt.gain_per_joule
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn dwell_optimum_beats_every_dwell_time_of_a_brute_force_search(
        c in 0.3..3.0f64, r in 0.5..50.0f64, q in 1e-4..0.05f64,
        p0 in 100.0..1e5f64, p1 in 1.0..1000.0f64, q0 in 0.0..0.5f64,
    ) {
        let d = Dwell::for_measurement(c, r, q, EnergyModel::new(p0, p1).unwrap(), q0);
        prop_assume!(d.is_ok());
        let d = d.unwrap();
        let opt = d.optimum();
        let t_max = 4.0 * opt.dwell_s.max(1e-3);
        let (t, best) = brute_force(c, r, q, p0, p1, q0, t_max);
        prop_assert!(opt.gain_per_joule >= best * (1.0 - 1e-9), "{opt:?} vs {best} at {t}");
        prop_assert!((opt.dwell_s - t).abs() <= 0.02 * t_max, "{} vs {t}", opt.dwell_s);
        // Clarity stays in [0, 1] along the front, which rises in both clarity and energy.
        let front = d.pareto_front(None, 64).unwrap();
        for w in front.windows(2) {
            prop_assert!(w[1].clarity >= w[0].clarity && w[1].energy_j > w[0].energy_j);
        }
        for p in &front {
            prop_assert!((0.0..=1.0).contains(&p.clarity));
        }
    }
}

#[test]
fn pareto_front_runs_from_the_start_to_saturation() {
    let d = Dwell::thesis();
    let front = d.pareto_front(None, 101).unwrap();
    assert_eq!(front.len(), 101);
    assert_eq!(front[0].dwell_s, 0.0);
    assert_eq!(front[0].energy_j, fig_5_1::FIXED_ENERGY_J);
    assert_eq!(front[0].clarity, 0.0);
    let last = front.last().unwrap();
    assert!(
        (last.clarity - 0.99 * d.hold_limit()).abs() < 1e-9,
        "{last:?}"
    );
    let front = d.pareto_front(Some(320.0), 33).unwrap();
    assert!((front[32].dwell_s - 320.0).abs() < 1e-12);
    assert_eq!(front[1].dwell_s, 10.0);
}

fn field_of(e: ModelError) -> &'static str {
    match e {
        ModelError::NotFinite { field, .. }
        | ModelError::NotPositive { field, .. }
        | ModelError::OutOfRange { field, .. } => field,
        other => panic!("unexpected {other}"),
    }
}

#[test]
fn invalid_dwell_inputs_are_refused_naming_the_field() {
    let e = EnergyModel::thesis();
    let refuse = |c, r, q, q0| field_of(Dwell::for_measurement(c, r, q, e, q0).unwrap_err());
    assert_eq!(refuse(1.0, 0.0, 0.001, 0.0), "measurement_noise");
    assert_eq!(refuse(1.0, -20.0, 0.001, 0.0), "measurement_noise");
    assert_eq!(refuse(1.0, 20.0, 0.0, 0.0), "process_noise");
    assert_eq!(refuse(1.0, 20.0, f64::NAN, 0.0), "process_noise");
    assert_eq!(refuse(0.0, 20.0, 0.001, 0.0), "sensing_gain");
    assert_eq!(refuse(1.0, 20.0, 0.001, 1.5), "start_clarity");
    // Dwelling cannot raise clarity above q∞ ≈ 0.876.
    assert_eq!(refuse(1.0, 20.0, 0.001, 0.9), "start_clarity");
    assert_eq!(
        field_of(EnergyModel::new(0.0, 200.0).unwrap_err()),
        "fixed_energy_j"
    );
    assert_eq!(
        field_of(EnergyModel::new(36e3, -1.0).unwrap_err()),
        "hover_power_w"
    );
    assert_eq!(
        field_of(EnergyModel::new(f64::INFINITY, 1.0).unwrap_err()),
        "fixed_energy_j"
    );
    let d = Dwell::thesis();
    assert_eq!(
        field_of(d.pareto_front(None, 1).unwrap_err()),
        "front_points"
    );
    assert_eq!(
        field_of(d.pareto_front(Some(0.0), 10).unwrap_err()),
        "front_max_dwell_s"
    );
}

#[test]
fn hold_limit_is_the_stationary_kalman_variance() {
    let m = thesis::sensing_model();
    // Independent: the stationary variance of ṗ = 2λ(σ² − P) − S₀P² is the positive root of
    // S₀P² + 2λP − 2λσ² = 0.
    let (lambda, s2, s0) = (
        1.0 / thesis::TEMPORAL_LENGTHSCALE_S,
        thesis::SIGMA_M_S * thesis::SIGMA_M_S,
        1.0 / (thesis::SAMPLE_PERIOD_S * thesis::NOISE_STD_M_S * thesis::NOISE_STD_M_S),
    );
    let p_inf = (-lambda + (lambda * lambda + 2.0 * lambda * s2 * s0).sqrt()) / s0;
    let q_inf = 1.0 / (1.0 + p_inf);
    assert!((hold_limit(&m).unwrap() - q_inf).abs() < 1e-12);
    // And the ODE of math.md §4 settles there from the prior.
    let d = |q: f64| s0 * (1.0 - q) * (1.0 - q) - 2.0 * lambda * ((1.0 + s2) * q * q - q);
    let long = rk4(d, 1.0 / (1.0 + s2), 2000.0, 1e-2);
    assert!((long - q_inf).abs() < 1e-9, "{long} vs {q_inf}");
    // Without sensing a point holds its prior.
    assert!((held_clarity(&m, 0.0).unwrap() - 1.0 / (1.0 + s2)).abs() < 1e-12);
}

#[test]
fn targets_at_or_above_the_hold_limit_are_unreachable() {
    let m = thesis::sensing_model();
    let grid = thesis::grid();
    let limit = hold_limit(&m).unwrap();
    let above = check_target(&m, &grid, 10, (limit + 1.0) / 2.0).unwrap();
    assert!(above.unreachable() && above.dwell_time_from_prior_s.is_none());
    let at = check_target(&m, &grid, 10, limit).unwrap();
    assert!(at.unreachable());
    let target = thesis::TARGET_CLARITY;
    let ok = check_target(&m, &grid, thesis::AGENTS, target).unwrap();
    assert!(!ok.unreachable());
    let t = ok.dwell_time_from_prior_s.unwrap();
    assert_eq!(
        Some(t),
        m.time_to_target(m.prior_clarity(), target).unwrap()
    );
    eprintln!(
        "thesis wind mission: q∞ = {limit:.4}, dwell to 0.7 from the prior {t:.2} s; fleet of 10: \
         Γ = {:.4} /s, mean sensing {:.5} /s, mean clarity ≤ {:.4} (target 0.7 above it: {})",
        ok.fleet.per_agent_sensing_per_s,
        ok.fleet.mean_sensing_per_s,
        ok.fleet.mean_clarity_bound,
        ok.above_fleet_bound
    );
    let three = check_target(&m, &grid, 3, target).unwrap();
    eprintln!(
        "fleet of 3: mean clarity ≤ {:.4} (target 0.7 above it: {})",
        three.fleet.mean_clarity_bound, three.above_fleet_bound
    );
    assert!(three.fleet.mean_clarity_bound < ok.fleet.mean_clarity_bound);
    assert!(field_of(check_target(&m, &grid, 10, 1.5).unwrap_err()) == "target_clarity");
    assert!(field_of(fleet_bound(&m, &grid, 0).unwrap_err()) == "agents");
    // The thesis model with a smoother, shorter temporal kernel.
    let smooth = SensingModel::new(
        TemporalKernel::new(Matern::ThreeHalves, thesis::SIGMA_M_S, 600.0).unwrap(),
        thesis::spatial_kernel(),
        thesis::NOISE_STD_M_S,
        thesis::SAMPLE_PERIOD_S,
    )
    .unwrap();
    assert_eq!(
        field_of(hold_limit(&smooth).unwrap_err()),
        "temporal_kernel.kind"
    );
}

/// A small field: 8 × 6 cells of 100 m, ℓ_s = 150 m, fast decay (ℓ_t = 60 s) so that the bound bites.
fn small() -> (SensingModel, Grid) {
    let m = SensingModel::new(
        TemporalKernel::new(Matern::Half, 1.0, 60.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern12, 150.0).unwrap(),
        0.5,
        5.0,
    )
    .unwrap();
    let grid = Grid::regular(Domain::from_size(800.0, 600.0).unwrap(), 100.0, 100.0).unwrap();
    (m, grid)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(32))]

    /// Fleets that fly any tour of the grid points (each drone hops to a new random point every
    /// `hop` seconds), simulated in the point model of math.md §4 from the prior, never hold a mean
    /// clarity above the bound.
    #[test]
    fn no_simulated_fleet_beats_the_fleet_bound(
        agents in 1usize..5, hop in 1u32..60, seed in any::<u64>(),
    ) {
        let (m, grid) = small();
        let bound = fleet_bound(&m, &grid, agents).unwrap();
        let pts = grid.points();
        let mut rng = seed | 1;
        let mut next = || {
            rng ^= rng << 13;
            rng ^= rng >> 7;
            rng ^= rng << 17;
            (rng % pts.len() as u64) as usize
        };
        let mut at: Vec<usize> = (0..agents).map(|_| next()).collect();
        let mut q: Vec<f64> = vec![m.prior_clarity(); pts.len()];
        let dt = 0.5;
        let mut worst: f64 = 0.0;
        for step in 0..1200u32 {
            if step % (2 * hop) == 0 {
                at = (0..agents).map(|_| next()).collect();
            }
            for (i, p) in pts.iter().enumerate() {
                let s: f64 = at.iter().map(|&a| m.sensing(pts[a], *p)).sum();
                q[i] = rk4(|x| m.clarity_rate(s, x).unwrap(), q[i], dt, dt);
            }
            worst = worst.max(q.iter().sum::<f64>() / q.len() as f64);
        }
        prop_assert!(worst <= bound.mean_clarity_bound + 1e-9, "{worst} > {bound:?}");
        prop_assert!(bound.mean_clarity_bound > bound.prior_clarity);
    }
}

#[test]
fn the_fleet_bound_grows_with_the_fleet_and_counts_each_drones_own_point() {
    let (m, grid) = small();
    let gamma = total_sensing_rate(&m, &grid);
    assert!(
        gamma > m.dwell_sensing(),
        "Γ {gamma} must exceed S₀ {}",
        m.dwell_sensing()
    );
    let bounds: Vec<f64> = (1..6)
        .map(|n| fleet_bound(&m, &grid, n).unwrap().mean_clarity_bound)
        .collect();
    for w in bounds.windows(2) {
        assert!(w[1] > w[0], "{bounds:?}");
    }
    assert!(bounds.iter().all(|b| *b < 1.0));
}

#[test]
fn on_a_regular_grid_the_total_rate_is_the_largest_sum_over_the_nodes() {
    for (shape, l, size) in [
        (SpatialShape::Matern12, 50.0, [3_200.0, 2_400.0]),
        (SpatialShape::SquaredExponential, 80.0, [3_200.0, 2_400.0]),
        // Narrower than S's reach: every node sees the whole grid, the edges cut each differently.
        (SpatialShape::Matern12, 400.0, [1_000.0, 600.0]),
        (SpatialShape::Matern32, 300.0, [520.0, 1_000.0]),
    ] {
        let m = SensingModel::new(
            TemporalKernel::new(Matern::Half, 1.0, 60.0).unwrap(),
            SpatialKernel::new(shape, l).unwrap(),
            0.5,
            5.0,
        )
        .unwrap();
        let grid = Grid::regular(Domain::from_size(size[0], size[1]).unwrap(), 40.0, 40.0).unwrap();
        let points = grid.points();
        let brute = points
            .iter()
            .map(|r| points.iter().map(|p| m.sensing(*r, *p)).sum::<f64>())
            .fold(0.0, f64::max);
        let gamma = total_sensing_rate(&m, &grid);
        assert!(
            (gamma - brute).abs() <= 1e-9 * brute,
            "{shape:?}, ℓ = {l} m: {gamma} against {brute}"
        );
    }
}
