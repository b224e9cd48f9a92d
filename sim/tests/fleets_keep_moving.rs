//! Fleets that keep moving: on the thesis and demo scenarios and on the blizzard file with a smooth
//! field model (the setting where the direct fleet used to hold on 80 % of its steps), with 3 and 10
//! drones and every controller, drones hold on at most 5 % of their steps and never more than 60
//! steps in a row, and none of them asks its airframe for more airspeed than it has (the plan
//! knows the wind: no saturated step, every drone within its tube). A short run of each; the 2 h
//! figures are in sim/docs/runner.md.

use clarity_server::api::ControllerKind;
use clarity_server::model::estimator::FieldModel;
use clarity_server::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
use clarity_sim::runner::{Frame, RunOptions, run};
use clarity_sim::scenario::{DEMO_PLACEMENT, Scenario};
use clarity_sim::wind::blizzard_1996_path;
use std::convert::Infallible;

/// A smooth model of the blizzard file, on which fleets used to hold: temporal Matérn-1/2,
/// σ = 3.85 m/s, ℓ_t = 340 min; spatial Matérn-3/2, ℓ_s = 4.77 km.
fn smooth_blizzard() -> Scenario {
    let model = FieldModel::new(
        TemporalKernel::new(Matern::Half, 3.85, 340.0 * 60.0).unwrap(),
        SpatialKernel::new(SpatialShape::Matern32, 4_770.0).unwrap(),
        0.5,
        2,
    )
    .unwrap();
    Scenario::from_dataset(
        &blizzard_1996_path(),
        DEMO_PLACEMENT,
        Some(model),
        "blizzard-smooth",
    )
    .unwrap()
}

/// What a short run showed.
struct Moving {
    holds: u64,
    drone_steps: u64,
    /// Longest run of consecutive holds of one drone.
    longest: u64,
    saturated: u64,
    max_tracking_error: f64,
}

fn holds(scenario: &Scenario, controller: ControllerKind, agents: usize, duration: f64) -> Moving {
    let options = RunOptions {
        agents,
        controller,
        duration,
        seed: 1,
        fleet: Default::default(),
    };
    let mut last = vec![0u64; agents];
    let mut streak = vec![0u64; agents];
    let mut longest = 0;
    let mut steps = 0;
    let mut observe = |f: &Frame<'_>| -> Result<(), Infallible> {
        if f.step > 0 {
            steps += agents as u64;
        }
        for (i, d) in f.drones.iter().enumerate() {
            if d.holds > last[i] {
                streak[i] += 1;
                longest = longest.max(streak[i]);
            } else {
                streak[i] = 0;
            }
            last[i] = d.holds;
        }
        Ok(())
    };
    let report = run(scenario, &options, &mut observe).unwrap();
    Moving {
        holds: report.summary.holds,
        drone_steps: steps,
        longest,
        saturated: report.summary.saturated_steps,
        max_tracking_error: report.summary.max_tracking_error,
    }
}

#[test]
fn no_controller_holds_more_than_five_percent_of_its_steps() {
    let scenarios = [
        Scenario::thesis(),
        Scenario::preset("demo").unwrap(),
        smooth_blizzard(),
    ];
    let mut failures = Vec::new();
    for s in &scenarios {
        for agents in [3, 10] {
            for kind in ControllerKind::ALL {
                // 15 min: 180 steps per drone, long enough for a stuck drone to show a streak of 60.
                let m = holds(s, kind, agents, 900.0);
                let (h, steps, longest) = (m.holds, m.drone_steps, m.longest);
                let line = format!(
                    "{} {} x{agents}: {h} holds of {steps} drone-steps, longest streak {longest}, \
                     {} saturated physics steps, tracking error up to {:.2} m",
                    s.name,
                    kind.name(),
                    m.saturated,
                    m.max_tracking_error
                );
                eprintln!("{line}");
                // R = 3.28 m, the demo drone's tube (sim/tests/drone.rs pins it).
                if h * 20 > steps || longest > 60 || m.saturated > 0 || m.max_tracking_error > 3.28
                {
                    failures.push(line);
                }
            }
        }
    }
    assert!(failures.is_empty(), "{failures:#?}");
}
