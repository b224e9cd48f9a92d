//! The simulated drone as a specification: it stays within its declared tube R = r + d̄/k of every
//! committed trajectory a real gatekeeper hands it, its sensor fires exactly every ΔT with the
//! declared noise, its battery drains at the modelled power, it is deterministic per seed, and it
//! refuses configurations under which its claims would not hold.
//!
//! Oracles are independent of the drone: the tube radius from the formula, the steady-state error
//! d/k of a first-order loop, E = P t for the battery, sample statistics for the noise.

use clarity_agents::agent::{SensorReading, Vehicle};
use clarity_agents::backup::HoverSingle;
use clarity_agents::gatekeeper::{Decision, Gatekeeper, GatekeeperConfig, RobustMargins};
use clarity_agents::model::SingleIntegrator;
use clarity_agents::safe_set::{Boundary, Geofence, SafeRegion, SafeSet};
use clarity_sim::drone::{DroneConfig, DroneError, PowerModel, SimDrone};
use clarity_sim::wind::WindField;
use nalgebra::Vector2;
use std::f64::consts::TAU;

/// The same wind everywhere, always.
struct Uniform([f64; 2]);

impl WindField for Uniform {
    fn wind(&self, _t: f64, _p: [f64; 2]) -> [f64; 2] {
        self.0
    }
}

/// A wind of constant speed whose direction turns in time and varies across space, so the
/// disturbance keeps changing direction relative to the drone's path.
struct Rotating {
    speed: f64,
    /// Turn rate (rad/s).
    omega: f64,
    /// Distance over which the direction turns once (m).
    wavelength: f64,
}

impl WindField for Rotating {
    fn wind(&self, t: f64, p: [f64; 2]) -> [f64; 2] {
        let a = self.omega * t + TAU * (p[0] + 0.5 * p[1]) / self.wavelength;
        [self.speed * a.cos(), self.speed * a.sin()]
    }
}

/// NaN somewhere: a broken dataset.
struct Broken;

impl WindField for Broken {
    fn wind(&self, _t: f64, _p: [f64; 2]) -> [f64; 2] {
        [f64::NAN, 0.0]
    }
}

const SIZE: f64 = 4_000.0;
const CENTRE: Vector2<f64> = Vector2::new(2_000.0, 2_000.0);
const REPLAN: f64 = 5.0;

fn region() -> SafeRegion {
    SafeRegion::new(Boundary::Rectangle(
        Geofence::new(Vector2::zeros(), Vector2::new(SIZE, SIZE)).unwrap(),
    ))
}

/// A gatekeeper on the demo's planning model (single integrator, zero drift) with the drone's own
/// margins, at the speed the drone can fly in its declared worst wind.
fn gatekeeper(drone: &SimDrone) -> Gatekeeper<SingleIntegrator, HoverSingle> {
    let cfg = drone.config();
    planned_at(drone, cfg.planning_speed_in(cfg.wind_bound))
}

/// The same gatekeeper planning at `speed` (m/s).
fn planned_at(drone: &SimDrone, speed: f64) -> Gatekeeper<SingleIntegrator, HoverSingle> {
    let model = SingleIntegrator::new(speed).unwrap();
    let cfg = GatekeeperConfig {
        horizon: 20.0,
        backup_horizon: 1.0,
        dt: 1.0,
        candidates: 10,
        margins: RobustMargins::new(drone.tube_radius(), drone.estimation_error()).unwrap(),
        separation: 0.0,
    };
    Gatekeeper::new(model.clone(), HoverSingle::new(&model).unwrap(), cfg).unwrap()
}

/// Circles of radius 150 m about the centre at full speed, reversing direction every 40 s (sharp
/// turns in the reference), pulled back onto the circle radially.
fn circles(t: f64, x: &Vector2<f64>) -> Vector2<f64> {
    let d = x - CENTRE;
    let rho = d.norm().max(1e-6);
    let radial = d / rho;
    let sense = if (t / 40.0).floor() as i64 % 2 == 0 {
        1.0
    } else {
        -1.0
    };
    let tangent = Vector2::new(-radial.y, radial.x) * sense;
    tangent * 15.0 + radial * (0.5 * (150.0 - rho))
}

/// What a flight produced, step by replanning step.
#[derive(Debug, Clone, PartialEq)]
struct Sample {
    time: f64,
    position: Vector2<f64>,
    estimate: Vector2<f64>,
    reading: Option<SensorReading>,
    battery: f64,
    max_error: f64,
}

/// Flies `drone` under `wind` for `duration` s the way an agent does: commit from the estimate
/// every 5 s with a real gatekeeper, follow, advance. Checks the safe set on the way.
fn fly<W: WindField + ?Sized, P: FnMut(f64, &Vector2<f64>) -> Vector2<f64>>(
    drone: &mut SimDrone,
    policy: &mut P,
    wind: &W,
    duration: f64,
) -> (usize, Vec<Sample>) {
    let gk = gatekeeper(drone);
    fly_with(drone, gk, policy, wind, duration)
}

/// [`fly`] with a given gatekeeper.
fn fly_with<W: WindField + ?Sized, P: FnMut(f64, &Vector2<f64>) -> Vector2<f64>>(
    drone: &mut SimDrone,
    mut gk: Gatekeeper<SingleIntegrator, HoverSingle>,
    policy: &mut P,
    wind: &W,
    duration: f64,
) -> (usize, Vec<Sample>) {
    let safe = region();
    gk.initialize(drone.time(), drone.state(), &safe, &[])
        .unwrap();
    drone.follow(gk.committed().unwrap());
    let (mut commits, mut samples) = (0, Vec::new());
    let end = drone.time() + duration;
    while drone.time() < end - 1e-9 {
        let t = drone.time();
        let decision = gk.step(t, drone.state(), policy, &safe, &[]).decision;
        if let Decision::Committed { .. } = decision {
            commits += 1;
            drone.follow(gk.committed().unwrap());
        }
        drone.advance_to(t + REPLAN, wind).unwrap();
        assert!(
            safe.clearance(drone.time(), &drone.position()) >= 0.0,
            "left the safe set at {}",
            drone.time()
        );
        samples.push(Sample {
            time: drone.time(),
            position: drone.position(),
            estimate: drone.state(),
            reading: drone.read_sensor(),
            battery: drone.battery(),
            max_error: drone.max_tracking_error(),
        });
    }
    (commits, samples)
}

fn windy_config(seed: u64) -> DroneConfig {
    DroneConfig {
        estimation_error: 1.0,
        wind_exposure: 0.05,
        wind_bound: 20.0,
        seed,
        ..DroneConfig::default()
    }
}

#[test]
fn tracking_error_stays_within_the_tube_along_committed_circles_in_strong_wind() {
    let uniform = Uniform([12.0, -16.0]); // 20 m/s
    let rotating = Rotating {
        speed: 20.0,
        omega: 0.07,
        wavelength: 700.0,
    };
    for seed in 0..3 {
        for (name, wind) in [
            ("uniform", &uniform as &dyn WindField),
            ("rotating", &rotating),
        ] {
            let cfg = windy_config(seed);
            // R from the formula, independent of the drone: r + e w̄ / k = 1 + 0.05 · 20 / 0.5.
            let tube = 1.0 + 0.05 * 20.0 / 0.5;
            let start = CENTRE + Vector2::new(150.0, 0.0);
            let mut drone = SimDrone::new(cfg, start, 0.0).unwrap();
            assert!((drone.tube_radius() - tube).abs() < 1e-12);
            let (commits, samples) = fly(&mut drone, &mut circles, wind, 600.0);
            let max = drone.max_tracking_error();
            eprintln!(
                "{name} seed {seed}: {commits} commits, {:.0} m flown, max error {max:.3} m of R = {tube}",
                drone.distance_flown()
            );
            assert!(max <= tube + 1e-9, "{name} seed {seed}: {max} > R = {tube}");
            assert_eq!(drone.saturated_steps(), 0);
            // Non-vacuous: it flew the circles (not hovered), and the wind pushed it well off the
            // reference (each recommit resets the error to ‖η‖ ≤ r, so it reaches about
            // r-ish + (1 − e^{−k·5 s}) d̄/k between commits).
            assert!(commits > 100, "{commits} commits");
            let speed = cfg.planning_speed_in(20.0);
            assert!(drone.distance_flown() > 0.9 * speed * 600.0);
            assert!(max > 0.5 * tube, "{name}: max error only {max}");
            // A reading every replanning step, since ΔT = 5 s.
            assert!(samples.iter().all(|s| s.reading.is_some()));
        }
    }
}

#[test]
fn hover_error_under_uniform_wind_converges_to_the_tube_radius() {
    // With r = 0 and a constant disturbance d, e_{n+1} = (1 − kh) e_n + h d converges to d/k = R:
    // the bound is attained in the limit, so it is the right bound, not merely a safe one.
    let cfg = DroneConfig {
        estimation_error: 0.0,
        wind_exposure: 0.05,
        wind_bound: 20.0,
        ..DroneConfig::default()
    };
    let start = Vector2::new(500.0, 500.0);
    let mut drone = SimDrone::new(cfg, start, 0.0).unwrap();
    drone.advance_to(60.0, &Uniform([0.0, 20.0])).unwrap();
    let r = drone.tube_radius();
    assert_eq!(r, 2.0);
    let e = drone.max_tracking_error();
    assert!(e <= r + 1e-12 && e > r * (1.0 - 1e-9), "{e} vs {r}");
    // Displaced downwind, by d/k.
    assert!((drone.position() - (start + Vector2::new(0.0, 2.0))).norm() < 1e-9);
    assert!(drone.ground_speed() < 1e-9);
}

#[test]
fn sensor_reads_exactly_every_period_with_the_declared_noise() {
    let wind = Uniform([3.0, -1.0]);
    let cfg = DroneConfig {
        physics_step: 0.1,
        sensor_period: 5.0,
        sensor_noise: 0.5,
        wind_exposure: 0.0,
        wind_bound: 5.0,
        seed: 7,
        ..DroneConfig::default()
    };
    let t0 = 12.3;
    let mut drone = SimDrone::new(cfg, Vector2::new(100.0, 100.0), t0).unwrap();
    // One physics step at a time: a reading exactly when the step count is a multiple of 50,
    // starting with t0 itself, stamped with the drone's time and tagged with its estimate.
    drone.advance_to(t0, &wind).unwrap();
    let mut values = Vec::new();
    for n in 0..=1_000u64 {
        assert_eq!(drone.steps(), n);
        let reading = drone.read_sensor();
        assert_eq!(reading.is_some(), n.is_multiple_of(50), "step {n}");
        if let Some(r) = reading {
            let j = (n / 50) as f64;
            assert_eq!(r.time, drone.time());
            assert!(
                (r.time - (t0 + j * 5.0)).abs() < 1e-9,
                "{} at step {n}",
                r.time
            );
            assert_eq!(r.position, drone.state());
            assert!((r.position - drone.position()).norm() <= cfg.estimation_error);
            values.push(r.value);
        }
        if n < 1_000 {
            drone.advance_to(drone.time() + 0.1, &wind).unwrap();
        }
    }
    assert_eq!(values.len(), 21);
    // Then a period at a time, to 2000 readings.
    while values.len() < 2_000 {
        drone.advance_to(drone.time() + 5.0, &wind).unwrap();
        let r = drone.read_sensor().expect("a reading every period");
        assert!((r.time - (t0 + values.len() as f64 * 5.0)).abs() < 1e-8);
        values.push(r.value);
    }
    assert_eq!(drone.readings_overwritten(), 0);
    let n = values.len() as f64;
    let sigma = cfg.sensor_noise;
    for (c, truth) in [(0, 3.0), (1, -1.0)] {
        let mean = values.iter().map(|v| v[c]).sum::<f64>() / n;
        let var = values.iter().map(|v| (v[c] - mean).powi(2)).sum::<f64>() / (n - 1.0);
        // Standard errors: σ/√n = 0.011 for the mean, σ/√(2n) = 1.6 % for the std.
        assert!((mean - truth).abs() < 4.0 * sigma / n.sqrt(), "mean {mean}");
        assert!(
            (var.sqrt() / sigma - 1.0).abs() < 0.05,
            "std {} vs {sigma}",
            var.sqrt()
        );
    }
    let cov = values
        .iter()
        .map(|v| (v.x - 3.0) * (v.y + 1.0))
        .sum::<f64>()
        / n;
    assert!(
        (cov / (sigma * sigma)).abs() < 0.1,
        "components correlated: {cov}"
    );

    // Skipping a read keeps only the newest and counts the one lost.
    drone.advance_to(drone.time() + 10.0, &wind).unwrap();
    assert_eq!(drone.readings_overwritten(), 1);
    assert!((drone.read_sensor().unwrap().time - drone.time()).abs() < 1e-9);
    assert_eq!(drone.read_sensor(), None);
}

fn trace(seed: u64) -> Vec<Sample> {
    let wind = Rotating {
        speed: 20.0,
        omega: 0.05,
        wavelength: 900.0,
    };
    let mut drone =
        SimDrone::new(windy_config(seed), CENTRE + Vector2::new(150.0, 0.0), 3.0).unwrap();
    fly(&mut drone, &mut circles, &wind, 200.0).1
}

#[test]
fn same_seed_gives_bit_identical_flights_and_other_seeds_differ() {
    let a = trace(42);
    let b = trace(42);
    assert_eq!(a.len(), 40);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.position.x.to_bits(), y.position.x.to_bits());
        assert_eq!(x.position.y.to_bits(), y.position.y.to_bits());
    }
    assert_eq!(a, b);
    let c = trace(43);
    assert!(a.iter().zip(&c).all(|(x, y)| x.time == y.time));
    assert!(
        a.iter()
            .zip(&c)
            .skip(1)
            .all(|(x, y)| x.position != y.position
                && x.estimate != y.estimate
                && x.reading.map(|r| r.value) != y.reading.map(|r| r.value))
    );
}

#[test]
fn battery_drains_at_the_modelled_power_and_runs_out_on_time() {
    let cfg = DroneConfig {
        estimation_error: 0.0,
        wind_exposure: 0.0,
        // Calm air, declared so: the gatekeeper plans at the full 15 m/s.
        wind_bound: 0.0,
        battery_capacity: 5.0, // Wh
        power: PowerModel {
            hover: 150.0,
            speed_coefficient: 0.5,
        },
        ..DroneConfig::default()
    };
    let calm = Uniform([0.0, 0.0]);

    // Hovering: 150 W, so 5 Wh = 18 kJ last 120 s.
    let t0 = 7.0;
    let mut hover = SimDrone::new(cfg, Vector2::new(300.0, 300.0), t0).unwrap();
    hover.advance_to(t0 + 60.0, &calm).unwrap();
    assert!((hover.power() - 150.0).abs() < 1e-12);
    assert!((hover.energy_used() - 2.5).abs() < 1e-9);
    assert!((hover.battery() - 0.5).abs() < 1e-9);
    assert!(!hover.is_depleted());
    hover.advance_to(t0 + 119.9, &calm).unwrap();
    assert!(!hover.is_depleted());
    hover.advance_to(t0 + 200.0, &calm).unwrap();
    assert!(hover.is_depleted());
    let at = hover.depleted_at().unwrap();
    assert!((at - (t0 + 120.0)).abs() < 1e-6, "depleted at {at}");
    assert_eq!(hover.battery(), 0.0);

    // Cruising straight at 10 m/s under committed trajectories: 150 + 0.5 · 10² = 200 W, 90 s.
    let start = Vector2::new(200.0, 1_000.0);
    let mut cruise = SimDrone::new(cfg, start, 0.0).unwrap();
    let mut straight = |_t: f64, _x: &Vector2<f64>| Vector2::new(10.0, 0.0);
    let (_, samples) = fly(&mut cruise, &mut straight, &calm, 150.0);
    for s in &samples {
        let expected = 1.0 - 200.0 * s.time.min(90.0) / (5.0 * 3600.0);
        assert!(
            (s.battery - expected).abs() < 1e-9,
            "{} at {}",
            s.battery,
            s.time
        );
        assert!((s.position - (start + Vector2::new(10.0 * s.time, 0.0))).norm() < 1e-6);
    }
    assert!((cruise.power() - 200.0).abs() < 1e-9);
    let at = cruise.depleted_at().unwrap();
    assert!((at - 90.0).abs() < 1e-6, "depleted at {at}");
    // It kept following after depletion (the runner decides whether to land it).
    assert!((cruise.distance_flown() - 1_500.0).abs() < 1e-6);
    assert!(cruise.ground_speed() > 9.99);
    assert!(cruise.heading().abs() < 1e-9);
}

/// The airframe flies the air velocity a = u − (1 − e) w: holding still against a 20 m/s wind takes
/// all 20 m/s of airspeed (the tracking loop makes up the fraction e the autopilot leaves) and the
/// power for it, not the hover power of calm air.
#[test]
fn holding_against_the_wind_flies_and_pays_for_the_airspeed() {
    let cfg = DroneConfig {
        estimation_error: 0.0,
        ..DroneConfig::default()
    };
    let mut drone = SimDrone::new(cfg, Vector2::new(500.0, 500.0), 0.0).unwrap();
    drone.advance_to(120.0, &Uniform([0.0, 20.0])).unwrap();
    let a = 20.0;
    assert!(
        (drone.air_velocity() - Vector2::new(0.0, -a)).norm() < 1e-6,
        "{}",
        drone.air_velocity()
    );
    assert!(
        (drone.power() - (150.0 + 0.5 * a * a)).abs() < 1e-4,
        "{}",
        drone.power()
    );
    assert!(drone.ground_speed() < 1e-6);
    assert_eq!(drone.saturated_steps(), 0);
}

/// Planning at the calm-air speed in a strong wind asks for more airspeed than the airframe has:
/// the command saturates and the drone leaves its tube. Planning at `planning_speed_in` of the
/// wind keeps every step unsaturated and the error within R, on the same circles in the same wind.
#[test]
fn plans_at_the_speed_the_wind_leaves_never_saturate_and_calm_air_plans_do() {
    let cfg = DroneConfig {
        max_airspeed: 25.0,
        wind_bound: 20.0,
        estimation_error: 1.0,
        ..DroneConfig::default()
    };
    // R = r + e w̄ / k = 1 + 0.02 · 20 / 0.5; tracking takes k (R + r) = 0.5 · 2.8.
    let tube = 1.8;
    let wind = Uniform([12.0, -16.0]);
    let speed = cfg.planning_speed_in(20.0);
    assert!((speed - (25.0 - 0.5 * (tube + 1.0) - 0.98 * 20.0)).abs() < 1e-12);
    let start = CENTRE + Vector2::new(150.0, 0.0);

    let mut calm_plan = SimDrone::new(cfg, start, 0.0).unwrap();
    let gk = planned_at(&calm_plan, cfg.planning_speed);
    fly_with(&mut calm_plan, gk, &mut circles, &wind, 300.0);
    assert!(calm_plan.saturated_steps() > 0);
    assert!(
        calm_plan.max_tracking_error() > tube,
        "{}",
        calm_plan.max_tracking_error()
    );

    let mut wind_plan = SimDrone::new(cfg, start, 0.0).unwrap();
    let gk = planned_at(&wind_plan, speed);
    let (commits, _) = fly_with(&mut wind_plan, gk, &mut circles, &wind, 300.0);
    assert_eq!(wind_plan.saturated_steps(), 0);
    assert!(wind_plan.max_tracking_error() <= tube + 1e-9);
    assert!(commits > 50 && wind_plan.distance_flown() > 0.9 * speed * 300.0);
}

/// The planning speed: the calm-air one while the wind leaves room for it, lower as the wind
/// grows, still positive at the declared bound (the constructor's hover condition), and the
/// declared bound for a NaN or larger estimate.
#[test]
fn the_planning_speed_falls_with_the_wind_and_stays_positive() {
    let cfg = DroneConfig::default();
    assert_eq!(cfg.planning_speed_in(0.0), 15.0);
    assert_eq!(cfg.planning_speed_in(5.0), 15.0);
    let at_bound = cfg.planning_speed_in(32.0);
    assert!(
        (at_bound - (35.0 - 2.64 - 0.98 * 32.0)).abs() < 1e-9,
        "{at_bound}"
    );
    assert!(at_bound > 0.0);
    assert_eq!(cfg.planning_speed_in(f64::NAN), at_bound);
    assert_eq!(cfg.planning_speed_in(1e9), at_bound);
    let mut last = f64::INFINITY;
    for w in 0..=32 {
        let s = cfg.planning_speed_in(f64::from(w));
        assert!(s <= last && s > 0.0);
        last = s;
    }
}

#[test]
fn the_default_is_the_demo_drone_and_its_margins_are_accepted() {
    let cfg = DroneConfig::default();
    assert_eq!(cfg.validate(), Ok(50));
    let drone = SimDrone::new(cfg, Vector2::new(10.0, 10.0), 0.0).unwrap();
    // r + e w̄ / k = 2 + 0.02 · 32 / 0.5.
    assert!((drone.tube_radius() - 3.28).abs() < 1e-12);
    assert!((drone.disturbance_bound() - 0.64).abs() < 1e-12);
    assert!(RobustMargins::new(drone.tube_radius(), drone.estimation_error()).is_ok());
    assert!(cfg.max_airspeed >= 15.0 + 0.5 * (3.28 + 2.0));
    assert!(cfg.max_airspeed > 0.98 * 32.0 + 0.5 * (3.28 + 2.0));
    assert_eq!(drone.battery(), 1.0);
    assert!(drone.committed().is_none());
}

#[test]
fn invalid_configurations_are_refused_naming_the_field() {
    let base = DroneConfig::default();
    let cases: Vec<(&str, DroneConfig)> = vec![
        (
            "max_airspeed",
            DroneConfig {
                max_airspeed: 0.0,
                ..base
            },
        ),
        // Above zero but too slow to track without saturating in calm air: with w̄ = 0, R = r = 2
        // and 15 + 0.5 · (2 + 2) = 17.
        (
            "max_airspeed",
            DroneConfig {
                max_airspeed: 16.5,
                wind_bound: 0.0,
                ..base
            },
        ),
        // Enough for calm air but not to hover in the declared wind: 0.98 · 32 + 2.64 = 34.
        (
            "max_airspeed",
            DroneConfig {
                max_airspeed: 30.0,
                ..base
            },
        ),
        (
            "planning_speed",
            DroneConfig {
                planning_speed: -15.0,
                ..base
            },
        ),
        (
            "tracking_gain",
            DroneConfig {
                tracking_gain: f64::NAN,
                ..base
            },
        ),
        (
            "physics_step",
            DroneConfig {
                physics_step: 0.0,
                ..base
            },
        ),
        // k h = 0.5 · 2.5 > 1.
        (
            "physics_step",
            DroneConfig {
                physics_step: 2.5,
                sensor_period: 5.0,
                ..base
            },
        ),
        (
            "estimation_error",
            DroneConfig {
                estimation_error: -1.0,
                ..base
            },
        ),
        (
            "wind_exposure",
            DroneConfig {
                wind_exposure: 1.5,
                ..base
            },
        ),
        (
            "wind_exposure",
            DroneConfig {
                wind_exposure: -0.1,
                ..base
            },
        ),
        (
            "wind_bound",
            DroneConfig {
                wind_bound: f64::INFINITY,
                ..base
            },
        ),
        (
            "sensor_period",
            DroneConfig {
                sensor_period: 5.05,
                ..base
            },
        ),
        (
            "sensor_period",
            DroneConfig {
                sensor_period: 0.05,
                ..base
            },
        ),
        (
            "sensor_noise",
            DroneConfig {
                sensor_noise: -0.5,
                ..base
            },
        ),
        (
            "battery_capacity",
            DroneConfig {
                battery_capacity: 0.0,
                ..base
            },
        ),
        (
            "power.hover",
            DroneConfig {
                power: PowerModel {
                    hover: 0.0,
                    speed_coefficient: 0.5,
                },
                ..base
            },
        ),
        (
            "power.speed_coefficient",
            DroneConfig {
                power: PowerModel {
                    hover: 150.0,
                    speed_coefficient: -1.0,
                },
                ..base
            },
        ),
    ];
    for (field, cfg) in cases {
        let err = SimDrone::new(cfg, Vector2::zeros(), 0.0).unwrap_err();
        assert_eq!(err.field(), Some(field), "{err}");
        assert!(err.to_string().contains(field), "{err}");
    }
    let p = Vector2::new(100.0, 100.0);
    let start = SimDrone::new(base, Vector2::new(f64::NAN, 0.0), 0.0).unwrap_err();
    assert_eq!(start.field(), Some("start"));
    let t0 = SimDrone::new(base, p, f64::INFINITY).unwrap_err();
    assert_eq!(t0.field(), Some("t0"));

    // Advancing: a whole number of steps forward only; the drone is unchanged after a refusal.
    let calm = Uniform([0.0, 0.0]);
    let mut d = SimDrone::new(base, p, 0.0).unwrap();
    d.advance_to(1.0, &calm).unwrap();
    for bad in [1.05, 0.5, f64::NAN] {
        assert_eq!(d.advance_to(bad, &calm).unwrap_err().field(), Some("t_end"));
        assert_eq!(d.steps(), 10);
    }
    // A wind above the declared bound, or a broken one, is an error, not a silent tube violation.
    let gale = Uniform([0.0, 40.0]);
    assert!(matches!(
        d.advance_to(2.0, &gale),
        Err(DroneError::WindAboveBound { bound: 32.0, .. })
    ));
    assert!(matches!(
        d.advance_to(2.0, &Broken),
        Err(DroneError::NonFiniteWind { .. })
    ));
    assert_eq!(d.steps(), 10);
    // A trajectory that starts in the future gives no reference now.
    let mut gk = gatekeeper(&d);
    gk.initialize(50.0, d.state(), &region(), &[]).unwrap();
    d.follow(gk.committed().unwrap());
    assert!(matches!(
        d.advance_to(2.0, &calm),
        Err(DroneError::ReferenceNotStarted { start: 50.0, .. })
    ));
    assert_eq!((d.steps(), d.time()), (10, 1.0));
}
