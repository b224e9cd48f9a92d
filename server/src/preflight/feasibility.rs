//! The feasibility report of a mission (math.md §4): before launch, what its targets ask
//! against what its drones can hold. `POST /api/missions` and `GET /api/missions/{id}` carry it
//! in the mission's view; `clarity-sim feasibility` prints it for a spec file.
//!
//! For every target (the default and each region of the target map):
//! - the highest clarity one drone dwelling at a point can hold, q∞ ([`crate::preflight::dwell::hold_limit`]), and
//!   the dwell time from the prior to the target; a target at or above q∞ is a **warning**;
//! - the fleet: for N = 1..=10 (and the least N that could hold the mean target), the upper bound
//!   q_ss(NΓ/M) on the mean clarity over the grid ([`crate::preflight::dwell::fleet_bound`]) and what it allows of
//!   the fraction of cells at their target.
//!
//! Targets beyond reach are warned about, not refused: a mission with an ambitious target still
//! gathers information (the controllers steer by the shortfall, which stays positive), a user may
//! want exactly that, and stored missions created before the check must still restore. The
//! warning says what cannot happen and what it would take.
//!
//! The bounds are the point model's (math.md §4), for a Matérn-1/2 temporal kernel (the closed
//! form). For smoother kernels the report holds a warning naming `model.temporal.kind` instead.

use crate::api::{
    FeasibilityReport, FeasibilityWarning, FieldError, FleetRow, MissionSpec, TargetCheck,
};
use crate::mission::step::MAX_AGENTS;
use crate::model::clarity::SensingModel;
use crate::model::grid::Grid;
use crate::preflight::dwell::{
    fleet_bound_of_rate, held_clarity, sensing_to_hold, total_sensing_rate,
};

/// Fleet sizes every report gives the bound for (the thesis flies 3 and 10).
pub const FLEET_SIZES: std::ops::RangeInclusive<u64> = 1..=10;

/// The region whose target a cell centre takes: the last one containing it (the rule of
/// [`MissionSpec::target_map`]).
fn region_of(spec: &MissionSpec, p: [f64; 2]) -> Option<usize> {
    spec.target.regions.iter().rposition(|r| {
        p[0] >= r.x0_m
            && p[0] <= r.x0_m + r.width_m
            && p[1] >= r.y0_m
            && p[1] <= r.y0_m + r.height_m
    })
}

/// The target of a cell in `region` (`None`: the default).
fn target_of(spec: &MissionSpec, region: Option<usize>) -> f64 {
    region.map_or(spec.target.default, |i| spec.target.regions[i].target)
}

/// A count from a non-negative real, `None` if it does not fit.
fn count(x: f64) -> Option<u64> {
    (x.is_finite() && x < 1e15).then(|| x.max(0.0) as u64)
}

/// The least k ≥ 0 with `holds(k)`, for a `holds` monotone in k, from an estimate `k0` that is
/// exact up to rounding: the closed form decides the boundary, not the division. A few steps
/// settle it; the cap only guards against a `holds` that rounding makes flat.
fn least(k0: u64, holds: impl Fn(u64) -> bool) -> u64 {
    let mut k = k0;
    for _ in 0..64 {
        if holds(k) {
            break;
        }
        k += 1;
    }
    for _ in 0..64 {
        if k == 0 || !holds(k - 1) {
            break;
        }
        k -= 1;
    }
    k
}

/// Where the targets fall on the grid: each cell centre's region (`None`: the default target),
/// the mean target, and Γ, one drone's sensing summed over the grid.
struct GridTargets {
    regions: Vec<Option<usize>>,
    mean_target: f64,
    gamma: f64,
}

/// The error of a target the sensing model cannot check.
fn invalid(e: crate::error::ModelError) -> FieldError {
    FieldError::model("target", &e)
}

/// One check per target, default first: its cells, its dwell time from the prior, the drones
/// sensing a point at once that hold it, and a warning for a target no drone alone reaches (or a
/// region with no cell).
fn check_targets(
    spec: &MissionSpec,
    model: &SensingModel,
    grid: &GridTargets,
    limit: f64,
    out: &mut FeasibilityReport,
) -> Result<(), FieldError> {
    let (regions, prior, s0) = (&grid.regions, out.prior_clarity, out.dwell_sensing_per_s);
    let named = std::iter::once(("target.default".to_string(), spec.target.default, None)).chain(
        spec.target
            .regions
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("target.regions[{i}].target"), r.target, Some(i))),
    );
    for (field, target, region) in named {
        let cells = regions.iter().filter(|r| **r == region).count();
        let dwell_time = model.time_to_target(prior, target).map_err(invalid)?;
        let need = sensing_to_hold(model, target).map_err(invalid)?;
        // Reaching q̄ in finite time needs a held clarity above it: k S₀ > S(q̄).
        let drones = if target <= prior {
            Some(0)
        } else {
            count((need / s0).floor() + 1.0).map(|k0| {
                least(k0, |k| {
                    k > 0 && held_clarity(model, k as f64 * s0).is_ok_and(|q| q > target)
                })
            })
        };
        let unreachable = target >= limit;
        if let Some(i) = region.filter(|_| cells == 0) {
            out.warnings.push(FeasibilityWarning {
                field: format!("target.regions[{i}]"),
                message: "covers no grid cell centre (or later regions override all of its \
                          cells): it sets no target"
                    .into(),
            });
        } else if unreachable && cells > 0 {
            let more = match drones {
                Some(k) => format!("; it takes at least {k} drones sensing the point at once"),
                None => "; clarity 1 is never reached".into(),
            };
            out.warnings.push(FeasibilityWarning {
                field: field.clone(),
                message: format!(
                    "target {target:.3} is at or above {limit:.3}, the highest clarity one drone \
                     dwelling at a point can hold against the decay (q∞, server/docs/math.md §4): no single \
                     drone ever reaches it{more}"
                ),
            });
        }
        out.targets.push(TargetCheck {
            field,
            target,
            cells,
            dwell_time_from_prior_s: if unreachable { None } else { dwell_time },
            unreachable_by_one_drone: unreachable,
            drones_at_point_needed: drones,
        });
    }

    Ok(())
}

/// The fleet rows (N = 1..=10 and the least N that holds the mean target, if more), the least N,
/// and a warning when no fleet of up to [`MAX_AGENTS`] holds the mean target.
fn fleet_rows(
    spec: &MissionSpec,
    model: &SensingModel,
    grid: &GridTargets,
    out: &mut FeasibilityReport,
) -> Result<(), FieldError> {
    let (prior, gamma, mean_target) = (out.prior_clarity, grid.gamma, grid.mean_target);
    let m = grid.regions.len();
    // Mean clarity ≤ B and every cell ≥ the prior: the cells at target A satisfy
    // Σ_A max(q̄_i − prior, 0) ≤ M (B − prior); the cheapest cells first give the largest A.
    let mut excess: Vec<f64> = grid
        .regions
        .iter()
        .map(|r| (target_of(spec, *r) - prior).max(0.0))
        .collect();
    excess.sort_by(f64::total_cmp);
    let prefix: Vec<f64> = excess
        .iter()
        .scan(0.0, |acc, e| {
            *acc += e;
            Some(*acc)
        })
        .collect();
    let bound =
        |n: u64| fleet_bound_of_rate(model, gamma, m, n as usize).map(|b| b.mean_clarity_bound);
    let holds = |n: u64| n > 0 && bound(n).is_ok_and(|b| b >= mean_target);
    out.min_agents = if mean_target <= prior {
        Some(0)
    } else {
        let need = sensing_to_hold(model, mean_target).map_err(invalid)?;
        count((need * m as f64 / gamma).ceil()).map(|n0| least(n0, holds))
    };
    let extra = out
        .min_agents
        .filter(|n| *n > *FLEET_SIZES.end() && *n <= MAX_AGENTS as u64);
    for n in FLEET_SIZES.chain(extra) {
        let b = bound(n).map_err(invalid)?;
        let budget = m as f64 * (b - prior);
        let at_target = prefix.partition_point(|s| *s <= budget);
        out.fleet.push(FleetRow {
            agents: n,
            mean_sensing_per_s: n as f64 * gamma / m as f64,
            mean_clarity_bound: b,
            fraction_at_target_bound: at_target as f64 / m as f64,
            mean_target_holdable: b >= mean_target,
        });
    }
    if out.min_agents.is_none_or(|n| n > MAX_AGENTS as u64) {
        let most = bound(MAX_AGENTS as u64).map_err(invalid)?;
        out.warnings.push(FeasibilityWarning {
            field: "target".into(),
            message: format!(
                "the mean target {mean_target:.3} is above what any fleet of up to {MAX_AGENTS} \
                 drones can hold on average over the grid (at most {most:.3} with {MAX_AGENTS}; \
                 the fleet bound of server/docs/math.md §4)"
            ),
        });
    }
    Ok(())
}

/// The report for a validated `spec` on its grid (`spec.grid(..)`). O(M²) in the M grid points
/// (Γ), over rayon.
pub fn report(spec: &MissionSpec, grid: &Grid) -> Result<FeasibilityReport, FieldError> {
    let model = spec
        .model
        .sensing(spec.sample_period_s)
        .map_err(|e| FieldError::model("model", &e))?;
    let points = grid.points();
    let m = points.len();
    if m == 0 {
        return Err(FieldError::new("grid", "has no points"));
    }
    let regions: Vec<Option<usize>> = points.iter().map(|p| region_of(spec, *p)).collect();
    let mean_target = regions.iter().map(|r| target_of(spec, *r)).sum::<f64>() / m as f64;
    let prior = model.prior_clarity();
    let s0 = model.dwell_sensing();
    let gamma = total_sensing_rate(&model, grid);
    let mut out = FeasibilityReport {
        prior_clarity: prior,
        dwell_sensing_per_s: s0,
        hold_limit: None,
        grid_points: m,
        mean_target,
        per_agent_sensing_per_s: gamma,
        targets: Vec::new(),
        fleet: Vec::new(),
        min_agents: None,
        warnings: Vec::new(),
    };
    let Some(limit) = model.dwell_limit() else {
        out.warnings.push(FeasibilityWarning {
            field: "model.temporal.kind".into(),
            message: "targets not checked: the hold limit q∞ and the fleet bound have a closed \
                      form for a Matérn-1/2 temporal kernel only (server/docs/math.md §4)"
                .into(),
        });
        return Ok(out);
    };
    out.hold_limit = Some(limit);
    let grid = GridTargets {
        regions,
        mean_target,
        gamma,
    };
    check_targets(spec, &model, &grid, limit, &mut out)?;
    fleet_rows(spec, &model, &grid, &mut out)?;
    Ok(out)
}
