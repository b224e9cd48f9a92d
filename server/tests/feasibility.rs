//! The feasibility report of a mission (math.md §4): each target against one dwelling drone's hold
//! limit, the fleet's mean-clarity bound, and the warnings a user sees before launch. Oracles: the
//! stationary precision of the point model solved by hand, and the spec's own target map.

use clarity_server::api::{FeasibilityReport, MissionSpec};
use clarity_server::mission::step::MAX_AGENTS;
use clarity_server::model::estimator::DEFAULT_MEMORY_BUDGET;
use clarity_server::preflight::dwell::hold_limit;
use clarity_server::preflight::feasibility::{FLEET_SIZES, report};
use clarity_server::thesis::{
    self, NOISE_STD_M_S, SAMPLE_PERIOD_S, SIGMA_M_S, TARGET_CLARITY, TEMPORAL_LENGTHSCALE_S,
};
use serde_json::{Value, json};

/// The thesis wind mission (math.md §9, the preset `clarity_server::thesis`): 12.7 × 6.3 km,
/// 320 × 160 m cells (40 × 40), σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5 m/s,
/// ΔT = 5 s, target 0.7.
fn thesis() -> Value {
    json!({
        "name": "thesis",
        "domain": {
            "x0_m": 0.0, "y0_m": 0.0, "width_m": thesis::WIDTH_M, "height_m": thesis::HEIGHT_M
        },
        "grid": {"dx_m": thesis::CELL_M[0], "dy_m": thesis::CELL_M[1]},
        "model": {
            "temporal": {
                "kind": "matern12", "sigma": SIGMA_M_S, "lengthscale_s": TEMPORAL_LENGTHSCALE_S
            },
            "spatial": {"kind": "matern12", "lengthscale_m": thesis::SPATIAL_LENGTHSCALE_M},
            "noise_std": NOISE_STD_M_S,
            "components": thesis::COMPONENTS
        },
        "sample_period_s": SAMPLE_PERIOD_S,
        "target": {"default": TARGET_CLARITY, "regions": []},
        "safety": {"no_fly": [], "separation_m": 50.0, "base": [6350.0, 315.0]},
        "clock": {"mode": "lockstep", "deadline_s": 30.0}
    })
}

fn report_of(spec: &Value) -> (MissionSpec, FeasibilityReport) {
    let spec: MissionSpec = serde_json::from_value(spec.clone()).unwrap();
    spec.validate().unwrap();
    let grid = spec
        .grid(
            DEFAULT_MEMORY_BUDGET,
            clarity_server::mission::lag::FILTER_COPIES,
        )
        .unwrap();
    let r = report(&spec, &grid).unwrap();
    (spec, r)
}

/// q_ss(S) by hand: in precision I = q/(1 − q) the point model is İ = S − 2λσ²I² + 2λI
/// (math.md §4, ν = 1/2), whose positive root is I = (2λ + √(4λ² + 8λσ²S))/(4λσ²).
fn held(sigma: f64, lengthscale_s: f64, s: f64) -> f64 {
    let (l, s2) = (1.0 / lengthscale_s, sigma * sigma);
    let i = (2.0 * l + (4.0 * l * l + 8.0 * l * s2 * s).sqrt()) / (4.0 * l * s2);
    i / (1.0 + i)
}

#[test]
fn the_thesis_target_is_reachable_and_the_report_gives_the_thesis_bounds() {
    let (spec, r) = report_of(&thesis());
    let s0 = 1.0 / (SAMPLE_PERIOD_S * NOISE_STD_M_S * NOISE_STD_M_S);
    assert!((r.dwell_sensing_per_s - s0).abs() < 1e-12);
    let limit = r.hold_limit.unwrap();
    assert!(
        (limit - held(SIGMA_M_S, TEMPORAL_LENGTHSCALE_S, s0)).abs() < 1e-9,
        "{limit}"
    );
    let model = spec.model.sensing(SAMPLE_PERIOD_S).unwrap();
    assert_eq!(Some(limit), hold_limit(&model).ok());
    assert!((r.prior_clarity - 1.0 / (1.0 + SIGMA_M_S * SIGMA_M_S)).abs() < 1e-12);
    assert_eq!(r.grid_points, 1600);
    assert!((r.mean_target - TARGET_CLARITY).abs() < 1e-12);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);

    assert_eq!(r.targets.len(), 1);
    let t = &r.targets[0];
    assert_eq!((t.field.as_str(), t.cells), ("target.default", 1600));
    assert!(!t.unreachable_by_one_drone);
    assert_eq!(t.drones_at_point_needed, Some(1));
    let d = t.dwell_time_from_prior_s.unwrap();
    assert!((d - 2.6).abs() < 0.05, "{d}");

    // The documented numbers (server/docs/perceivability.md): Γ = 5.61 /s, 3 drones 0.788,
    // 10 drones 0.870.
    assert!((r.per_agent_sensing_per_s - 5.61).abs() < 0.005);
    let row = |n: u64| r.fleet.iter().find(|f| f.agents == n).unwrap();
    assert!((row(3).mean_clarity_bound - 0.788).abs() < 5e-4);
    assert!((row(10).mean_clarity_bound - 0.870).abs() < 5e-4);
    let agents: Vec<u64> = r.fleet.iter().map(|f| f.agents).collect();
    assert_eq!(agents, FLEET_SIZES.collect::<Vec<_>>());
    let n = r.min_agents.unwrap();
    assert_eq!(n, 2, "the thesis mission needs 2 drones for a mean of 0.7");
    eprintln!(
        "thesis mission: q∞ = {limit:.4}, {d:.2} s from the prior to 0.7, Γ = {:.3} /s, \
         3 drones ≤ {:.4}, 10 drones ≤ {:.4}, at least {n} drones for a mean of 0.7",
        r.per_agent_sensing_per_s,
        row(3).mean_clarity_bound,
        row(10).mean_clarity_bound
    );
}

#[test]
fn the_fleet_bound_grows_with_the_fleet_and_stays_below_what_dwelling_holds() {
    let (_, r) = report_of(&thesis());
    let limit = r.hold_limit.unwrap();
    let m = r.grid_points as f64;
    let mut last = r.prior_clarity;
    for f in &r.fleet {
        let n = f.agents as f64;
        assert!(f.mean_clarity_bound > last, "{f:?}");
        last = f.mean_clarity_bound;
        // Against the oracle, at the fleet's sensing spread evenly.
        let oracle = held(
            SIGMA_M_S,
            TEMPORAL_LENGTHSCALE_S,
            n * r.per_agent_sensing_per_s / m,
        );
        assert!(
            (f.mean_clarity_bound - oracle).abs() < 1e-9,
            "{f:?} vs {oracle}"
        );
        // Γ ≤ M S₀ (each S(r, p) ≤ S₀): never above N drones dwelling at one point, and below q∞
        // while the fleet cannot give every cell a dwelling drone's rate (NΓ ≤ M S₀).
        let dwelling = held(SIGMA_M_S, TEMPORAL_LENGTHSCALE_S, n * r.dwell_sensing_per_s);
        assert!(f.mean_clarity_bound <= dwelling + 1e-12);
        assert!(n * r.per_agent_sensing_per_s <= m * r.dwell_sensing_per_s);
        assert!(f.mean_clarity_bound < limit, "{f:?}");
        assert!((0.0..=1.0).contains(&f.fraction_at_target_bound));
        assert_eq!(
            f.mean_target_holdable,
            f.mean_clarity_bound >= r.mean_target
        );
        assert_eq!(f.mean_target_holdable, f.agents >= r.min_agents.unwrap());
    }
    // Uniform target: the cells at target A satisfy |A| (q̄ − prior) ≤ M (bound − prior).
    for f in &r.fleet {
        let most = (m * (f.mean_clarity_bound - r.prior_clarity)
            / (TARGET_CLARITY - r.prior_clarity))
            .floor();
        assert_eq!(f.fraction_at_target_bound, most.min(m) / m, "{f:?}");
    }
}

#[test]
fn a_target_above_the_hold_limit_is_warned_with_the_drones_it_would_take() {
    let mut spec = thesis();
    spec["target"]["regions"] = json!([
        {"x0_m": 0.0, "y0_m": 0.0, "width_m": 3000.0, "height_m": 2000.0, "target": 0.99},
        {"x0_m": 5000.0, "y0_m": 3000.0, "width_m": 100.0, "height_m": 50.0, "target": 0.5}
    ]);
    let (spec, r) = report_of(&spec);
    let limit = r.hold_limit.unwrap();
    assert!(0.99 > limit);
    let t = &r.targets[1];
    assert_eq!(t.field, "target.regions[0].target");
    assert!(t.unreachable_by_one_drone && t.dwell_time_from_prior_s.is_none());
    // k drones sensing the point at once hold q_ss(k S₀): the least k above 0.99.
    let k = t.drones_at_point_needed.unwrap();
    let s0 = r.dwell_sensing_per_s;
    let held_by = |k: u64| held(SIGMA_M_S, TEMPORAL_LENGTHSCALE_S, k as f64 * s0);
    assert!(held_by(k) > 0.99);
    assert!(held_by(k - 1) <= 0.99, "{k}");
    let w = r.warning("target.regions[0].target").unwrap();
    assert!(
        w.message.contains("0.990") && w.message.contains(&format!("{limit:.3}")),
        "{}",
        w.message
    );
    assert!(
        w.message.contains(&format!("at least {k} drones")),
        "{}",
        w.message
    );
    // The tiny region holds no cell centre (cells are 320 × 160 m): it sets nothing.
    assert_eq!(r.targets[2].cells, 0);
    assert!(r.warning("target.regions[1]").is_some(), "{:?}", r.warnings);
    assert!(r.warning("target.regions[1].target").is_none());

    // The cells of each target are those of the spec's target map.
    let grid = spec
        .grid(
            DEFAULT_MEMORY_BUDGET,
            clarity_server::mission::lag::FILTER_COPIES,
        )
        .unwrap();
    let map = spec.target_map(&grid);
    let cells = |q: f64| map.iter().filter(|t| **t == q).count();
    assert_eq!(r.targets[0].cells, cells(TARGET_CLARITY));
    assert_eq!(r.targets[1].cells, cells(0.99));
    assert_eq!(r.targets.iter().map(|t| t.cells).sum::<usize>(), map.len());
    let mean = map.iter().sum::<f64>() / map.len() as f64;
    assert!((r.mean_target - mean).abs() < 1e-12);
}

#[test]
fn a_mean_target_no_fleet_can_hold_is_warned_and_smoother_kernels_are_not_checked() {
    let mut spec = thesis();
    // Above q∞ = 0.969 everywhere: neither one drone at a point nor 256 on average hold it (256
    // drones spread Γ/M = 0.0035 /s each, 0.90 /s together, just above one drone's S₀ = 0.8 /s).
    spec["target"]["default"] = json!(0.98);
    let (_, r) = report_of(&spec);
    assert!(r.warning("target.default").is_some(), "{:?}", r.warnings);
    assert!(r.min_agents.unwrap() > MAX_AGENTS as u64);
    let w = r.warning("target").unwrap();
    assert!(w.message.contains("256"), "{}", w.message);
    assert_eq!(r.fleet.len(), 10);
    spec["target"]["default"] = json!(1.0);
    let (_, r) = report_of(&spec);
    assert_eq!(r.min_agents, None);
    assert_eq!(r.targets[0].drones_at_point_needed, None);
    assert!(r.warning("target").is_some());

    // More than 10 but within reach: the report adds that fleet size.
    spec["target"]["default"] = json!(0.9);
    let (_, r) = report_of(&spec);
    let n = r.min_agents.unwrap();
    assert!(n > 10 && n <= MAX_AGENTS as u64, "{n}");
    let last = r.fleet.last().unwrap();
    assert_eq!(last.agents, n);
    assert!(last.mean_target_holdable && !r.fleet[r.fleet.len() - 2].mean_target_holdable);
    assert!(r.warnings.is_empty(), "{:?}", r.warnings);

    // At or below the prior nothing is needed.
    spec["target"]["default"] = json!(0.1);
    let (_, r) = report_of(&spec);
    assert_eq!(r.min_agents, Some(0));
    assert_eq!(r.targets[0].dwell_time_from_prior_s, Some(0.0));
    assert_eq!(r.targets[0].drones_at_point_needed, Some(0));
    assert!(r.fleet.iter().all(|f| f.fraction_at_target_bound == 1.0));

    spec["model"]["temporal"]["kind"] = json!("matern32");
    let (_, r) = report_of(&spec);
    assert_eq!(r.hold_limit, None);
    assert!(r.targets.is_empty() && r.fleet.is_empty());
    assert!(r.warning("model.temporal.kind").is_some());
}
