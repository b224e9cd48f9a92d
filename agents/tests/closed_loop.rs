//! Closed-loop safety (thesis Thm 3.8) for a fleet: each robot tracks its last committed trajectory
//! under a bounded disturbance and a bounded state-estimation error, gatekeeper re-plans periodically
//! against the others' current commitments, and no robot may ever leave the safe set or come closer
//! than d_sep to another.
//!
//! The true plant is a single integrator ẋ = u + w + d(t), ‖d‖ ≤ d̄, estimated as x̂ = x + η, ‖η‖ ≤ r,
//! tracking the reference p with u = (ṗ − w) + k (p − x̂). The error e = x − p obeys
//! ė = −k e + k η + d, so with e(t_k) = x − x̂(t_k) (‖·‖ ≤ r, (3.59)) it stays within
//! R = r + d̄/k (β(r, 0) = r, γ(w̄) = w̄/k with w̄ = k r + d̄ … written out: the sup of
//! e^{−kt} r + (1 − e^{−kt})(r + d̄/k)). The explicit-Euler simulation with kh ≤ 1 keeps the same bound
//! exactly, and the test asserts it as well, so a wrong R would be caught rather than assumed.
//! The double-integrator variant realises an arbitrary error inside the declared tube instead.

mod common;

use clarity_agents::backup::{HoverSingle, StopDouble};
use clarity_agents::gatekeeper::{Decision, Gatekeeper, RobustMargins};
use clarity_agents::model::{DoubleIntegrator, SingleIntegrator, UniformDrift, clamp_norm, di};
use clarity_agents::safe_set::{SafeRegion, SafeSet};
use clarity_server::mission::plan::Plan;
use common::*;
use nalgebra::Vector2;
use proptest::prelude::*;
use rand::Rng;
use rand::rngs::StdRng;

const DT: f64 = 0.1;
const SUB: usize = 4; // simulation steps per planning step
const REPLAN_EVERY: usize = 5; // planning steps between gatekeeper iterations (0.5 s)
const K: f64 = 2.0;
const D_BAR: f64 = 0.2;
const R_EST: f64 = 0.1;
const D_SEP: f64 = 0.5;

struct Outcome {
    tally: Tally,
}

fn place_agents<F>(
    rng: &mut StdRng,
    region: &SafeRegion,
    n: usize,
    mut try_init: F,
) -> Option<Vec<Vector2<f64>>>
where
    F: FnMut(usize, Vector2<f64>, &[Plan]) -> Option<Plan>,
{
    let (lo, hi) = bbox(region);
    let mut plans = Vec::new();
    let mut starts = Vec::new();
    for i in 0..n {
        let mut placed = false;
        for _ in 0..200 {
            let p = point_in(rng, lo, hi);
            if let Some(plan) = try_init(i, p, &plans) {
                plans.push(plan);
                starts.push(p);
                placed = true;
                break;
            }
        }
        if !placed {
            return None;
        }
    }
    Some(starts)
}

/// A fleet of single integrators under a uniform wind that the planner knows, a random gust d with
/// ‖d‖ ≤ d̄ and estimation noise ‖η‖ ≤ r. Returns Err on the first safety or separation violation.
fn single_integrator_fleet(seed: u64) -> Result<Option<Outcome>, String> {
    let mut rng = rng(seed);
    let region = random_region(&mut rng);
    let wind = in_ball(&mut rng, 0.3);
    let u_plan = 1.0;
    let model = SingleIntegrator::with_drift(u_plan, UniformDrift::new(wind).unwrap()).unwrap();
    let backup = HoverSingle::new(&model).unwrap();
    let tube = R_EST + D_BAR / K;
    let margins = RobustMargins::new(tube, R_EST).unwrap();
    let mut cfg = config(2.0, 0.5, margins);
    cfg.separation = D_SEP;
    let n_agents = rng.random_range(1..=4);
    let mut gks: Vec<_> = (0..n_agents)
        .map(|_| Gatekeeper::new(model.clone(), backup, cfg).unwrap())
        .collect();

    // Initial commitments (Thm 3.8's p_0), one agent at a time against those already placed.
    let starts = place_agents(&mut rng, &region, n_agents, |i, p, plans| {
        gks[i].initialize(0.0, p, &region, plans).ok()?;
        Some(gks[i].committed()?.neighbour_plan())
    });
    let Some(starts) = starts else {
        return Ok(None);
    };
    let (lo, hi) = bbox(&region);
    let policies: Vec<_> = (0..n_agents)
        .map(|_| SingleIntegrator::policy(&mut rng, lo, hi, &SingleIntegrator::new(1.0).unwrap()))
        .collect();
    let mut x: Vec<Vector2<f64>> = starts;
    let mut tally = Tally::default();
    let h = DT / SUB as f64;
    let u_true_max = u_plan + K * (tube + R_EST);
    let steps = 16 * REPLAN_EVERY; // 8 s
    for step in 0..steps {
        let t_plan = step as f64 * DT;
        if step > 0 && step % REPLAN_EVERY == 0 {
            for i in 0..n_agents {
                let others: Vec<Plan> = (0..n_agents)
                    .filter(|&j| j != i)
                    .filter_map(|j| gks[j].committed().map(|c| c.neighbour_plan()))
                    .collect();
                let x_hat = x[i] + in_ball(&mut rng, R_EST);
                let mut pol = |t: f64, p: &Vector2<f64>| policies[i](t, p);
                let d = gks[i]
                    .step(t_plan, x_hat, &mut pol, &region, &others)
                    .decision;
                tally.add(&d, cfg.horizon);
                if d == Decision::NoneValid {
                    return Err("an initialised agent lost its commitment".into());
                }
            }
        }
        for s in 0..SUB {
            let t = t_plan + s as f64 * h;
            for i in 0..n_agents {
                let c = gks[i].committed().ok_or("agent without commitment")?;
                let tr = c.trajectory();
                let p_ref = tr.position(t).ok_or("reference undefined")?;
                // Reference velocity on the current sample interval (0 after the end).
                let slope = if t < tr.t_end() - 1e-12 {
                    let k = ((t - tr.t0()) / tr.dt() + 1e-9).floor() as usize;
                    let pts = tr.track().positions();
                    (pts[k + 1] - pts[k]) / tr.dt()
                } else {
                    Vector2::zeros()
                };
                let x_hat = x[i] + in_ball(&mut rng, R_EST);
                let u = (slope - wind) + (p_ref - x_hat) * K;
                if u.norm() > u_true_max + 1e-9 {
                    return Err(format!("tracking input {} exceeds {u_true_max}", u.norm()));
                }
                let gust = in_ball(&mut rng, D_BAR);
                x[i] += (u + wind + gust) * h;
                let e = (x[i] - tr.position(t + h).ok_or("reference undefined")?).norm();
                if e > tube + 1e-9 {
                    return Err(format!(
                        "tracking error {e} exceeds the declared R = {tube}"
                    ));
                }
            }
            let t_next = t + h;
            for i in 0..n_agents {
                let c = region.clearance(t_next, &x[i]);
                if c < 0.0 {
                    return Err(format!("seed {seed}: agent {i} left S at t={t_next} ({c})"));
                }
                for j in 0..i {
                    let d = (x[i] - x[j]).norm();
                    if d < D_SEP {
                        return Err(format!(
                            "seed {seed}: agents {i},{j} at {d} < d_sep, t={t_next}"
                        ));
                    }
                }
            }
        }
    }
    Ok(Some(Outcome { tally }))
}

/// A fleet of double integrators whose true positions wander anywhere inside their declared tubes
/// (the tracking-error assumption, realised adversarially at random), with estimation error r.
fn double_integrator_fleet(seed: u64) -> Result<Option<Outcome>, String> {
    let mut rng = rng(seed);
    let region = random_region(&mut rng);
    let model = DoubleIntegrator::new(1.5, 2.0).unwrap();
    let backup = StopDouble::new(&model, StopDouble::DEFAULT_TOLERANCE).unwrap();
    let margins = RobustMargins::new(0.25, R_EST).unwrap();
    let mut cfg = config(2.0, 2.0, margins);
    cfg.separation = D_SEP;
    let n_agents = rng.random_range(1..=4);
    let mut gks: Vec<_> = (0..n_agents)
        .map(|_| Gatekeeper::new(model.clone(), backup, cfg).unwrap())
        .collect();
    let starts = place_agents(&mut rng, &region, n_agents, |i, p, plans| {
        gks[i]
            .initialize(0.0, di::state(p, Vector2::zeros()), &region, plans)
            .ok()?;
        Some(gks[i].committed()?.neighbour_plan())
    });
    let Some(starts) = starts else {
        return Ok(None);
    };
    let (lo, hi) = bbox(&region);
    let policies: Vec<_> = (0..n_agents)
        .map(|_| DoubleIntegrator::policy(&mut rng, lo, hi, &model))
        .collect();
    // True position = reference + e, ‖e‖ ≤ R; at a new commitment e restarts from x − x̂.
    let mut e: Vec<Vector2<f64>> = vec![Vector2::zeros(); n_agents];
    let mut truth: Vec<Vector2<f64>> = starts;
    let mut tally = Tally::default();
    let h = DT / SUB as f64;
    for step in 0..16 * REPLAN_EVERY {
        let t_plan = step as f64 * DT;
        if step > 0 && step % REPLAN_EVERY == 0 {
            for i in 0..n_agents {
                let others: Vec<Plan> = (0..n_agents)
                    .filter(|&j| j != i)
                    .filter_map(|j| gks[j].committed().map(|c| c.neighbour_plan()))
                    .collect();
                let c = gks[i].committed().ok_or("no commitment")?;
                let v_ref =
                    di::velocity(&c.trajectory().state_at_or_before(t_plan + 1e-9).unwrap());
                let eta = in_ball(&mut rng, R_EST);
                let p_hat = truth[i] + eta;
                let v_hat = clamp_norm(v_ref + in_ball(&mut rng, 0.05), model.v_max());
                let mut pol = |t: f64, x: &nalgebra::Vector4<f64>| policies[i](t, x);
                let d = gks[i]
                    .step(t_plan, di::state(p_hat, v_hat), &mut pol, &region, &others)
                    .decision;
                tally.add(&d, cfg.horizon);
                if let Decision::Committed { .. } = d {
                    e[i] = -eta;
                }
            }
        }
        for s in 1..=SUB {
            let t = t_plan + s as f64 * h;
            for i in 0..n_agents {
                let step = in_ball(&mut rng, 0.1);
                e[i] = clamp_norm(e[i] + step, margins.tube());
                let p_ref = gks[i]
                    .committed()
                    .unwrap()
                    .trajectory()
                    .position(t)
                    .unwrap();
                truth[i] = p_ref + e[i];
                let c = region.clearance(t, &truth[i]);
                if c < 0.0 {
                    return Err(format!("seed {seed}: agent {i} left S at t={t} ({c})"));
                }
            }
            for i in 0..n_agents {
                for j in 0..i {
                    let d = (truth[i] - truth[j]).norm();
                    if d < D_SEP {
                        return Err(format!("seed {seed}: agents {i},{j} at {d} < d_sep, t={t}"));
                    }
                }
            }
        }
    }
    Ok(Some(Outcome { tally }))
}

#[test]
fn random_fleets_exercise_commits_cuts_and_holds() {
    let mut total = Tally::default();
    let mut ran = 0;
    for seed in 0..100 {
        for out in [single_integrator_fleet(seed), double_integrator_fleet(seed)] {
            if let Some(o) = out.unwrap() {
                ran += 1;
                total.full += o.tally.full;
                total.cut += o.tally.cut;
                total.held += o.tally.held;
            }
        }
    }
    eprintln!("{ran} fleets, {total:?}");
    assert!(
        ran > 150 && total.full > 200 && total.cut > 50 && total.held > 20,
        "{total:?}"
    );
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 500, ..ProptestConfig::default() })]

    #[test]
    fn closed_loop_single_integrators_never_leave_the_safe_set_nor_break_separation(seed in any::<u64>()) {
        single_integrator_fleet(seed).map_err(TestCaseError::fail)?;
    }

    #[test]
    fn closed_loop_double_integrators_never_leave_the_safe_set_nor_break_separation(seed in any::<u64>()) {
        double_integrator_fleet(seed).map_err(TestCaseError::fail)?;
    }
}

#[test]
#[ignore = "stress: 100,000 closed-loop fleets; run with --ignored --release"]
fn closed_loop_never_leaves_the_safe_set_nor_breaks_separation_stress() {
    for seed in 0..50_000u64 {
        let s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xC0FFEE;
        single_integrator_fleet(s).unwrap();
        double_integrator_fleet(s).unwrap();
    }
}
