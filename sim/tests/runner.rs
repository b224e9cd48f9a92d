//! The headless runner: deterministic for a seed, safe (geofence, no-fly zone, separation), and it
//! gathers information (clarity up, error down) on a small version of the thesis scenario.

use clarity_agents::safe_set::SafeSet;
use clarity_server::api::ClockSpec;
use clarity_server::api::ControllerKind;
use clarity_server::api::NoFlyZone;
use clarity_server::model::estimator::Assimilation;
use clarity_server::model::grid::Domain;
use clarity_server::thesis::SIGMA_M_S;
use clarity_sim::runner::{Frame, RunOptions, RunReport, run, safe_region};
use clarity_sim::scenario::Scenario;
use nalgebra::Vector2;
use std::convert::Infallible;

fn small() -> Scenario {
    let mut s = Scenario::thesis();
    s.domain = Domain::from_size(4_000.0, 3_000.0).unwrap();
    s.cell = [250.0, 250.0];
    s.zones = vec![NoFlyZone::Circle {
        center: [2_000.0, 1_600.0],
        radius_m: 400.0,
    }];
    s
}

fn options(controller: ControllerKind, agents: usize, seed: u64) -> RunOptions {
    RunOptions {
        agents,
        controller,
        duration: 600.0,
        seed,
        fleet: Default::default(),
    }
}

/// Runs and checks every frame: each drone inside the safe set, drones apart.
fn checked_run(s: &Scenario, o: &RunOptions) -> RunReport {
    let region = safe_region(s).unwrap();
    let sep = o.fleet.separation;
    let mut frames = 0;
    let mut check = |f: &Frame<'_>| -> anyhow::Result<()> {
        frames += 1;
        for (i, d) in f.drones.iter().enumerate() {
            let p = Vector2::new(d.position[0], d.position[1]);
            let c = region.clearance(f.record.t, &p);
            if c < 0.0 {
                anyhow::bail!("drone {i} outside the safe set at t = {}: {p}", f.record.t);
            }
            assert!((0.0..=1.0).contains(&d.battery));
        }
        if f.record.min_separation < sep {
            anyhow::bail!(
                "drones {} m apart at t = {}",
                f.record.min_separation,
                f.record.t
            );
        }
        assert!(f.clarity.iter().all(|q| (0.0..=1.0).contains(q)));
        Ok(())
    };
    let r = run(s, o, &mut check).unwrap();
    assert_eq!(frames, 121);
    r
}

#[test]
fn runs_are_deterministic_for_a_seed_and_differ_across_seeds() {
    let s = small();
    let a = checked_run(&s, &options(ControllerKind::Direct, 3, 7));
    let b = checked_run(&s, &options(ControllerKind::Direct, 3, 7));
    let strip = |r: &RunReport| -> Vec<[f64; 6]> {
        r.series
            .iter()
            .map(|x| {
                [
                    x.t,
                    x.mean_clarity,
                    x.min_clarity,
                    x.rmse,
                    x.min_separation,
                    x.commits as f64,
                ]
            })
            .collect()
    };
    assert_eq!(strip(&a), strip(&b));
    assert_eq!(a.maps.clarity, b.maps.clarity);
    assert_eq!(a.maps.mean_u, b.maps.mean_u);
    let c = checked_run(&s, &options(ControllerKind::Direct, 3, 8));
    assert_ne!(a.maps.mean_u, c.maps.mean_u);
}

#[test]
fn every_controller_flies_safely_and_gathers_information() {
    let s = small();
    for kind in ControllerKind::ALL {
        let r = checked_run(&s, &options(kind, 3, 1));
        let first = r.series[0];
        let last = *r.series.last().unwrap();
        eprintln!(
            "{}: clarity {:.3} -> {:.3}, rmse {:.3} -> {:.3}, {} commits, {} holds, {} refused, closest {:.0} m",
            kind.name(),
            first.mean_clarity,
            last.mean_clarity,
            first.rmse,
            last.rmse,
            r.summary.commits,
            r.summary.holds,
            r.summary.refused,
            r.summary.min_separation
        );
        // The prior clarity is 1/(1 + σ²) everywhere.
        assert!((first.mean_clarity - 1.0 / (1.0 + SIGMA_M_S.powi(2))).abs() < 1e-9);
        assert!(
            last.mean_clarity > first.mean_clarity + 0.1,
            "{}",
            kind.name()
        );
        assert!(last.rmse < first.rmse, "{}", kind.name());
        assert!(r.summary.commits > 0, "{}", kind.name());
    }
}

#[test]
fn a_run_writes_its_series_report_and_maps() {
    let s = small();
    let mut o = options(ControllerKind::Ergodic, 2, 3);
    o.duration = 100.0;
    let r = run(&s, &o, &mut |_: &Frame<'_>| Ok::<(), Infallible>(())).unwrap();
    let dir = std::env::temp_dir().join(format!("clarity-runner-test-{}", std::process::id()));
    r.write(&dir).unwrap();
    let csv = std::fs::read_to_string(dir.join("series.csv")).unwrap();
    let mut lines = csv.lines();
    assert!(
        lines
            .next()
            .unwrap()
            .starts_with("t_s,mean_clarity,p5_clarity,min_clarity")
    );
    assert_eq!(lines.count(), 21);
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["series"].as_array().unwrap().len(), 21);
    assert!(report["summary"]["time_avg_mean_clarity"].as_f64().unwrap() > 0.0);
    let maps: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("maps.json")).unwrap()).unwrap();
    assert_eq!(maps["clarity"].as_array().unwrap().len(), 16 * 12);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_options_are_refused() {
    let s = small();
    let mut o = options(ControllerKind::Direct, 0, 1);
    assert!(run(&s, &o, &mut |_: &Frame<'_>| Ok::<(), Infallible>(())).is_err());
    o.agents = 2;
    o.duration = 7.0; // not a whole number of 5 s steps
    assert!(run(&s, &o, &mut |_: &Frame<'_>| Ok::<(), Infallible>(())).is_err());
    assert!(Scenario::preset("nope").is_err());
    assert!("nope".parse::<ControllerKind>().is_err());
}

/// The scenario's assimilation goes into the mission spec and back, and the runner's filter uses
/// it: the white update, over-confident off the grid, reports more clarity than the conservative
/// one from the same readings (the drones measure off the grid).
#[test]
fn the_runner_assimilates_as_its_scenario_says() {
    for a in Assimilation::ALL {
        let mut s = Scenario::thesis();
        s.assimilation = a;
        let spec = s.mission_spec(3, 50.0, ClockSpec::Lockstep { deadline_s: 30.0 });
        assert_eq!(spec.assimilation, a);
        let (back, seed) = Scenario::from_mission_spec(&spec).unwrap();
        assert_eq!((back.assimilation, seed), (a, 3));
    }
    let short = RunOptions {
        duration: 60.0,
        ..options(ControllerKind::Direct, 2, 1)
    };
    let report = |a: Assimilation| {
        let mut s = small();
        s.assimilation = a;
        let r = run(&s, &short, &mut |_: &Frame<'_>| Ok::<(), Infallible>(())).unwrap();
        assert_eq!(r.scenario.assimilation, a);
        assert_eq!(r.summary.steps_refused, 0);
        r.summary.final_mean_clarity
    };
    let (white, conservative) = (
        report(Assimilation::White),
        report(Assimilation::Conservative),
    );
    assert!(
        white > conservative,
        "white {white} vs conservative {conservative}"
    );
}
