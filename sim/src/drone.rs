//! Simulated drones: the [`Vehicle`] the agents fly when there is no hardware.
//!
//! A [`SimDrone`] is a multirotor seen through the single-integrator planning model (state = planar
//! position, the thesis demo's 15 m/s drones). Every physics step h it
//!
//! 1. reads its reference p(t) from the committed trajectory (the piecewise-linear interpolation of
//!    the samples, `trajectory::PositionTrack::position`) and the reference velocity over the step,
//!    v_ref = (p(t + h) − p(t)) / h;
//! 2. wants the ground velocity u = v_ref + k (p(t) − x̂), with x̂ = x + η its position estimate (η
//!    uniform in the disc of radius r, redrawn every step);
//! 3. flies the air velocity a = u − (1 − e) w(t, x), saturated to ‖a‖ ≤ `max_airspeed`: its
//!    autopilot knows all but the fraction e (`wind_exposure`) of the true wind w and leans into it;
//! 4. moves over the ground at ẋ = a + w, integrated by explicit Euler: unsaturated, ẋ = u + d with
//!    d = e·w the wind it does not reject.
//!
//! **The tube radius.** With e_n = x_n − p(t_n), one Euler step is exactly
//! e_{n+1} = (1 − k h) e_n − k h η_n + h d_n, so with k h ≤ 1, ‖η‖ ≤ r and ‖d‖ ≤ d̄ = e·w̄,
//! ‖e_{n+1}‖ ≤ (1 − k h) ‖e_n‖ + k h (r + d̄/k): the disc of radius R = r + d̄/k is invariant. A new
//! commitment starts at x̂ (Def. 3.13, (3.59)), i.e. ‖e‖ = ‖η‖ ≤ r ≤ R, so the true position stays
//! within R of every committed reference at every step: the R the gatekeeper must be given,
//! `RobustMargins::new(drone.tube_radius(), drone.estimation_error())` (math.md §7). Two things
//! would break it: a wind above the declared `wind_bound` (an error from [`SimDrone::advance_to`]),
//! and a saturated command. ‖a‖ ≤ ‖v_ref‖ + k (R + r) + (1 − e)‖w‖, since ‖p − x̂‖ ≤ ‖e‖ + ‖η‖ ≤
//! R + r, so a reference no faster than [`DroneConfig::planning_speed_in`] of a bound W on the wind
//! never saturates while the wind stays below W. The constructor requires that hovering holds in
//! the declared wind, `max_airspeed > (1 − e) w̄ + k (R + r)`, so the backup every committed
//! trajectory ends in stays flyable for all future time; the agents plan each step with the speed
//! the estimated wind leaves ([`clarity_agents::wind`]).
//!
//! **Sensor.** At every t0 + j ΔT (counted in whole physics steps, never from float time) it measures
//! both wind components at its *true* position with independent N(0, σ_m²) noise and keeps the newest
//! reading until [`Vehicle::read_sensor`] takes it. The reading is tagged with the position the drone
//! believes it is at (x̂), as a real one would be.
//!
//! **Battery.** Electrical power P = P_hover + c ‖a‖² ([`PowerModel`]) at the airspeed flown, so a
//! drone holding against the wind pays for it, drawn for each step. An empty
//! battery is reported ([`SimDrone::is_depleted`], [`SimDrone::depleted_at`]), but the drone keeps
//! following: a real drone would land, and whether that ends its mission is the runner's decision.
//!
//! **Determinism.** Two independent streams (estimate noise, sensor noise) are derived from the seed,
//! so the same seed and the same calls give bit-identical results (for the pinned `rand` version), and
//! changing the sensor period does not change the estimate noise.

use clarity_agents::agent::{SensorReading, Vehicle};
use clarity_agents::gatekeeper::Committed;
use clarity_agents::model::clamp_norm;
use nalgebra::Vector2;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::Serialize;
use std::f64::consts::TAU;
use thiserror::Error;

use crate::wind::WindField;

/// A drone could not be built or advanced; names the field or says what the world did wrong.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum DroneError {
    /// The named parameter must be finite and strictly positive.
    #[error("{field} must be finite and > 0, got {value}")]
    NotPositive {
        /// Parameter name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The named parameter must be finite and non-negative.
    #[error("{field} must be finite and >= 0, got {value}")]
    Negative {
        /// Parameter name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The named parameter is outside its admissible range.
    #[error("{field}: {reason} (got {value})")]
    OutOfRange {
        /// Parameter name.
        field: &'static str,
        /// What is required.
        reason: &'static str,
        /// Offending value.
        value: f64,
    },
    /// The committed trajectory starts after the drone's clock: there is no reference yet.
    #[error("the committed trajectory starts at t = {start} s, after the drone's time {time} s")]
    ReferenceNotStarted {
        /// Drone time (s).
        time: f64,
        /// Trajectory start (s).
        start: f64,
    },
    /// The wind exceeds the declared `wind_bound`, so the tube radius would not hold.
    #[error(
        "wind of {speed} m/s at t = {time} s, {position:?} exceeds the declared wind_bound {bound} m/s"
    )]
    WindAboveBound {
        /// Time (s).
        time: f64,
        /// True position (m).
        position: [f64; 2],
        /// Wind speed found (m/s).
        speed: f64,
        /// Declared bound (m/s).
        bound: f64,
    },
    /// The wind field returned a non-finite value.
    #[error("the wind field is not finite at t = {time} s, {position:?}")]
    NonFiniteWind {
        /// Time (s).
        time: f64,
        /// True position (m).
        position: [f64; 2],
    },
}

impl DroneError {
    /// The offending parameter's name, for the variants that have one.
    pub fn field(&self) -> Option<&'static str> {
        match self {
            Self::NotPositive { field, .. }
            | Self::Negative { field, .. }
            | Self::OutOfRange { field, .. } => Some(field),
            Self::ReferenceNotStarted { .. }
            | Self::WindAboveBound { .. }
            | Self::NonFiniteWind { .. } => None,
        }
    }
}

/// [`clarity_server::error::positive`], its refusal (not finite or not > 0) as
/// [`DroneError::NotPositive`].
fn positive(field: &'static str, value: f64) -> Result<f64, DroneError> {
    clarity_server::error::positive(field, value)
        .map_err(|_| DroneError::NotPositive { field, value })
}

fn non_negative(field: &'static str, value: f64) -> Result<f64, DroneError> {
    if value.is_finite() && value >= 0.0 {
        Ok(value)
    } else {
        Err(DroneError::Negative { field, value })
    }
}

/// `span / step` as a whole number, or `None` if it is not one (to 1e-9 relative).
fn whole_steps(span: f64, step: f64) -> Option<u64> {
    let n = span / step;
    let r = n.round();
    let whole = n.is_finite() && r >= 0.0 && (n - r).abs() <= 1e-9 * r.max(1.0);
    // r < 2^53 keeps the integer count exact.
    (whole && r < 9.0e15).then_some(r as u64)
}

/// Electrical power drawn by the airframe: P = `hover` + `speed_coefficient` · ‖a‖² (W), a the
/// air velocity flown. The constant is the induced power of hovering (plus avionics and the
/// sensor); the quadratic term a simple, conservative fit of the growth with airspeed (measured
/// multirotor power first dips slightly and then rises steeply above ~10 m/s; the dip is ignored).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PowerModel {
    /// Power at hover (W), > 0.
    pub hover: f64,
    /// Growth with airspeed (W per (m/s)²), ≥ 0.
    pub speed_coefficient: f64,
}

impl Default for PowerModel {
    /// A small (≈ 1.5 kg) survey quadrotor: 150 W to hover (≈ 100 W/kg), 0.5 W/(m/s)², so 262.5 W
    /// at the demo's 15 m/s.
    fn default() -> Self {
        Self {
            hover: 150.0,
            speed_coefficient: 0.5,
        }
    }
}

impl PowerModel {
    /// P (W) at airspeed `speed` (m/s).
    pub fn power(&self, speed: f64) -> f64 {
        self.hover + self.speed_coefficient * speed * speed
    }
}

/// Parameters of a [`SimDrone`]; plain data, checked by [`DroneConfig::validate`] (and so by
/// [`SimDrone::new`]). `Default` is the thesis demo drone (see each field). Serialisable so that a
/// run's report can record the drones it flew.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DroneConfig {
    /// Bound on the air velocity ‖a‖ (m/s). Default 35: hovering in the declared 32 m/s wind takes
    /// (1 − e) w̄ = 31.36 m/s of it and tracking k (R + r) = 0.5 · (3.28 + 2) = 2.64 m/s more, which
    /// the constructor requires; in calm air 15 + 2.64 of it fly the planning speed.
    pub max_airspeed: f64,
    /// Bound on the reference's ground speed in calm air (m/s): the planning model's u_max
    /// (`SingleIntegrator::u_max` with zero drift) when the wind leaves the airspeed for it
    /// ([`DroneConfig::planning_speed_in`]). Default 15, the thesis demo (math.md §9).
    pub planning_speed: f64,
    /// Tracking gain k (1/s). Default 0.5: a 2 s time constant, gentle next to the 1 s planning step.
    pub tracking_gain: f64,
    /// Physics step h (s); k h ≤ 1 is required (the Euler tube bound). Default 0.1 s: the 10 Hz of a
    /// GNSS receiver, the rate at which a new position estimate arrives.
    pub physics_step: f64,
    /// Bound r on the position-estimate error (m); x̂ = x + η, η uniform in the disc of radius r.
    /// Default 2 m: a consumer GNSS/INS position.
    pub estimation_error: f64,
    /// Fraction e ∈ [0, 1] of the true wind that moves the drone over the ground: 0 is perfect wind
    /// compensation, which the planning model (zero drift) assumes; the residual e·w is the
    /// disturbance d. Default 0.02: a position controller with wind feed-forward and integral action
    /// rejects steady wind and leaves the gusts above its bandwidth, a few per cent; 2 % of the
    /// 32 m/s design wind is d̄ = 0.64 m/s, about the 0.5 m/s gust the agents' own loop test assumes.
    pub wind_exposure: f64,
    /// Declared bound w̄ on the true wind speed (m/s); d̄ = e·w̄. Default 32: the Blizzard 1996 dataset
    /// peaks at 30.41 m/s (`sim/data/README.md`) and trilinear interpolation never exceeds its
    /// largest grid speed. A stronger wind is an error, not a silent violation of the tube.
    pub wind_bound: f64,
    /// Sensor period ΔT (s), a whole number of physics steps. Default 5 s (math.md §9).
    pub sensor_period: f64,
    /// Sensor noise σ_m (m/s) on each wind component, ≥ 0. Default 0.5 m/s (math.md §9).
    pub sensor_noise: f64,
    /// Usable battery energy (Wh). Default 600 Wh: the thesis's 2 h mission at the 15 m/s cruise
    /// draws 262.5 W × 2 h = 525 Wh, so it ends with about 12 % in reserve. (A real small quadrotor
    /// carries about 100 Wh, some 25 min here; set that to study battery-limited missions.)
    pub battery_capacity: f64,
    /// The power model. Default 150 W + 0.5 W/(m/s)².
    pub power: PowerModel,
    /// Seed of the estimate and sensor noise.
    pub seed: u64,
}

impl Default for DroneConfig {
    fn default() -> Self {
        Self {
            max_airspeed: 35.0,
            planning_speed: 15.0,
            tracking_gain: 0.5,
            physics_step: 0.1,
            estimation_error: 2.0,
            wind_exposure: 0.02,
            wind_bound: 32.0,
            sensor_period: 5.0,
            sensor_noise: 0.5,
            battery_capacity: 600.0,
            power: PowerModel::default(),
            seed: 0,
        }
    }
}

impl DroneConfig {
    /// The disturbance bound d̄ = e·w̄ (m/s).
    pub fn disturbance_bound(&self) -> f64 {
        self.wind_exposure * self.wind_bound
    }

    /// The tube radius R = r + d̄/k (m) (module note).
    pub fn tube_radius(&self) -> f64 {
        self.estimation_error + self.disturbance_bound() / self.tracking_gain
    }

    /// The largest reference ground speed (m/s) that never saturates while the wind speed stays
    /// at most `wind` (module note): min(planning_speed, a_max − k (R + r) − (1 − e) min(W, w̄)).
    /// Positive for every W once the configuration is valid; NaN counts as the declared bound.
    pub fn planning_speed_in(&self, wind: f64) -> f64 {
        let w = if wind.is_nan() {
            self.wind_bound
        } else {
            wind.clamp(0.0, self.wind_bound)
        };
        let left = self.max_airspeed
            - self.tracking_gain * (self.tube_radius() + self.estimation_error)
            - (1.0 - self.wind_exposure) * w;
        self.planning_speed.min(left)
    }

    /// Checks every field; returns the number of physics steps per sensor period.
    pub fn validate(&self) -> Result<u64, DroneError> {
        let max_airspeed = positive("max_airspeed", self.max_airspeed)?;
        let planning_speed = positive("planning_speed", self.planning_speed)?;
        let k = positive("tracking_gain", self.tracking_gain)?;
        let h = positive("physics_step", self.physics_step)?;
        if k * h > 1.0 {
            return Err(DroneError::OutOfRange {
                field: "physics_step",
                reason: "tracking_gain · physics_step must be <= 1 (explicit-Euler tube bound)",
                value: h,
            });
        }
        let r = non_negative("estimation_error", self.estimation_error)?;
        let e = non_negative("wind_exposure", self.wind_exposure)?;
        if e > 1.0 {
            return Err(DroneError::OutOfRange {
                field: "wind_exposure",
                reason: "must lie in [0, 1]",
                value: e,
            });
        }
        non_negative("wind_bound", self.wind_bound)?;
        let period = positive("sensor_period", self.sensor_period)?;
        let every = match whole_steps(period, h) {
            Some(n) if n >= 1 => n,
            _ => {
                return Err(DroneError::OutOfRange {
                    field: "sensor_period",
                    reason: "must be a whole number of physics steps",
                    value: period,
                });
            }
        };
        non_negative("sensor_noise", self.sensor_noise)?;
        positive("battery_capacity", self.battery_capacity)?;
        positive("power.hover", self.power.hover)?;
        non_negative("power.speed_coefficient", self.power.speed_coefficient)?;
        let tracking = k * (self.tube_radius() + r);
        if max_airspeed < planning_speed + tracking {
            return Err(DroneError::OutOfRange {
                field: "max_airspeed",
                reason: "must be >= planning_speed + tracking_gain · (tube radius + estimation_error), \
                         or tracking saturates in calm air and the tube bound fails",
                value: max_airspeed,
            });
        }
        if max_airspeed <= (1.0 - e) * self.wind_bound + tracking {
            return Err(DroneError::OutOfRange {
                field: "max_airspeed",
                reason: "must be > (1 − wind_exposure) · wind_bound + tracking_gain · (tube radius + \
                         estimation_error), or the drone cannot hover in the declared wind",
                value: max_airspeed,
            });
        }
        Ok(every)
    }
}

/// A point uniform in the disc of radius `r`.
fn in_disc(rng: &mut StdRng, r: f64) -> Vector2<f64> {
    let a = rng.random_range(0.0..TAU);
    Vector2::new(a.cos(), a.sin()) * (r * rng.random::<f64>().sqrt())
}

/// Tolerance when the committed trajectory's start and the drone's clock are the same instant
/// computed two ways (s, relative to max(1, |t|)).
const TIME_TOLERANCE: f64 = 1e-9;

/// A simulated multirotor tracking its committed trajectory through a wind field (module note).
#[derive(Debug, Clone)]
pub struct SimDrone {
    config: DroneConfig,
    steps_per_reading: u64,
    t0: f64,
    /// Physics steps taken since t0; the clock is t0 + step · h.
    step: u64,
    x: Vector2<f64>,
    eta: Vector2<f64>,
    /// The reference before the first commitment: hold the start position.
    hold: Vector2<f64>,
    reference: Option<Committed<Vector2<f64>>>,
    air_velocity: Vector2<f64>,
    ground_velocity: Vector2<f64>,
    heading: f64,
    distance: f64,
    power: f64,
    energy_used: f64,
    depleted_at: Option<f64>,
    tracking_error: f64,
    max_tracking_error: f64,
    saturated_steps: u64,
    last_sensed: Option<u64>,
    reading: Option<SensorReading>,
    readings_overwritten: u64,
    estimate_rng: StdRng,
    sensor_rng: StdRng,
}

impl SimDrone {
    /// A drone at rest at `start` (m) at mission time `t0` (s), holding that position until it is
    /// given a committed trajectory.
    pub fn new(config: DroneConfig, start: Vector2<f64>, t0: f64) -> Result<Self, DroneError> {
        let steps_per_reading = config.validate()?;
        if !t0.is_finite() {
            return Err(DroneError::OutOfRange {
                field: "t0",
                reason: "must be finite",
                value: t0,
            });
        }
        if let Some(&c) = start.iter().find(|c| !c.is_finite()) {
            return Err(DroneError::OutOfRange {
                field: "start",
                reason: "must be finite",
                value: c,
            });
        }
        let mut master = StdRng::seed_from_u64(config.seed);
        let mut estimate_rng = StdRng::from_rng(&mut master);
        let sensor_rng = StdRng::from_rng(&mut master);
        let eta = in_disc(&mut estimate_rng, config.estimation_error);
        Ok(Self {
            config,
            steps_per_reading,
            t0,
            step: 0,
            x: start,
            eta,
            hold: start,
            reference: None,
            air_velocity: Vector2::zeros(),
            ground_velocity: Vector2::zeros(),
            heading: 0.0,
            distance: 0.0,
            power: config.power.hover,
            energy_used: 0.0,
            depleted_at: None,
            tracking_error: 0.0,
            max_tracking_error: 0.0,
            saturated_steps: 0,
            last_sensed: None,
            reading: None,
            readings_overwritten: 0,
            estimate_rng,
            sensor_rng,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &DroneConfig {
        &self.config
    }
    /// Mission time (s): t0 + (steps taken) · h.
    pub fn time(&self) -> f64 {
        self.t0 + self.step as f64 * self.config.physics_step
    }
    /// Physics steps taken since t0.
    pub fn steps(&self) -> u64 {
        self.step
    }
    /// True position x (m).
    pub fn position(&self) -> Vector2<f64> {
        self.x
    }
    /// Position estimate x̂ = x + η (m), what [`Vehicle::state`] returns.
    pub fn estimate(&self) -> Vector2<f64> {
        self.x + self.eta
    }
    /// Ground velocity over the last step (m/s); zero before the first.
    pub fn ground_velocity(&self) -> Vector2<f64> {
        self.ground_velocity
    }
    /// Ground speed over the last step (m/s).
    pub fn ground_speed(&self) -> f64 {
        self.ground_velocity.norm()
    }
    /// Air velocity a flown over the last step (m/s), after saturation.
    pub fn air_velocity(&self) -> Vector2<f64> {
        self.air_velocity
    }
    /// Direction of travel over the ground (rad, counter-clockwise from +x/east, in (−π, π]); kept
    /// from the last step that moved when the drone is (numerically) still.
    pub fn heading(&self) -> f64 {
        self.heading
    }
    /// Ground distance flown since t0 (m).
    pub fn distance_flown(&self) -> f64 {
        self.distance
    }
    /// Electrical power drawn in the last step (W); hover power before the first.
    pub fn power(&self) -> f64 {
        self.power
    }
    /// Energy drawn since t0 (Wh); after depletion it goes on counting what the flight demanded.
    pub fn energy_used(&self) -> f64 {
        self.energy_used / 3600.0
    }
    /// State of charge in [0, 1].
    pub fn battery(&self) -> f64 {
        (1.0 - self.energy_used / (self.config.battery_capacity * 3600.0)).clamp(0.0, 1.0)
    }
    /// True once the battery is empty (the drone keeps flying; the runner decides what that means).
    pub fn is_depleted(&self) -> bool {
        self.depleted_at.is_some()
    }
    /// When the battery ran empty (s), to within the step (power is constant over a step).
    pub fn depleted_at(&self) -> Option<f64> {
        self.depleted_at
    }
    /// ‖x − p_ref‖ now (m).
    pub fn tracking_error(&self) -> f64 {
        self.tracking_error
    }
    /// The largest ‖x − p_ref‖ seen at any step (m); never above [`SimDrone::tube_radius`].
    pub fn max_tracking_error(&self) -> f64 {
        self.max_tracking_error
    }
    /// Steps whose air velocity was saturated to `max_airspeed`: zero while the wind stays below the
    /// bound the plan was made for ([`DroneConfig::planning_speed_in`]).
    pub fn saturated_steps(&self) -> u64 {
        self.saturated_steps
    }
    /// Readings replaced by a newer one before `read_sensor` took them.
    pub fn readings_overwritten(&self) -> u64 {
        self.readings_overwritten
    }
    /// The committed trajectory being followed, if any.
    pub fn committed(&self) -> Option<&Committed<Vector2<f64>>> {
        self.reference.as_ref()
    }
    /// The disturbance bound d̄ = e·w̄ (m/s).
    pub fn disturbance_bound(&self) -> f64 {
        self.config.disturbance_bound()
    }
    /// The estimation-error bound r (m), the gatekeeper's `estimation` margin.
    pub fn estimation_error(&self) -> f64 {
        self.config.estimation_error
    }
    /// The tube radius R = r + d̄/k (m), the gatekeeper's `tube` margin.
    pub fn tube_radius(&self) -> f64 {
        self.config.tube_radius()
    }

    /// Steps the physics to `t_end` (s), which must be the drone's time plus a whole number of
    /// physics steps (counted from t0). Takes the sensor readings that fall due, including one at
    /// the current time if it is due and not yet taken. On an error the drone stops at the step it
    /// had reached, in a consistent state.
    pub fn advance_to<W: WindField + ?Sized>(
        &mut self,
        t_end: f64,
        wind: &W,
    ) -> Result<(), DroneError> {
        let target = match whole_steps(t_end - self.t0, self.config.physics_step) {
            Some(n) if n >= self.step => n,
            _ => {
                return Err(DroneError::OutOfRange {
                    field: "t_end",
                    reason: "must be the drone's time plus a whole number of physics steps",
                    value: t_end,
                });
            }
        };
        self.sense_if_due(wind)?;
        while self.step < target {
            self.physics_step(wind)?;
            self.sense_if_due(wind)?;
        }
        Ok(())
    }

    /// The reference position at t, with t snapped onto the trajectory's start when they are the
    /// same instant up to rounding.
    fn reference_at(&self, t: f64) -> Result<Vector2<f64>, DroneError> {
        let Some(c) = &self.reference else {
            return Ok(self.hold);
        };
        let tr = c.trajectory();
        let start = tr.t0();
        let t = if t < start && start - t <= TIME_TOLERANCE * t.abs().max(1.0) {
            start
        } else {
            t
        };
        tr.position(t)
            .ok_or(DroneError::ReferenceNotStarted { time: t, start })
    }

    fn checked_wind<W: WindField + ?Sized>(
        &self,
        wind: &W,
        t: f64,
    ) -> Result<Vector2<f64>, DroneError> {
        let position = [self.x.x, self.x.y];
        let [wx, wy] = wind.wind(t, position);
        let w = Vector2::new(wx, wy);
        if !(wx.is_finite() && wy.is_finite()) {
            return Err(DroneError::NonFiniteWind { time: t, position });
        }
        let bound = self.config.wind_bound;
        // A relative slack of 1e-12 absorbs the rounding of fields built to be exactly at the bound.
        let speed = w.norm();
        if speed > bound * (1.0 + 1e-12) + 1e-12 {
            return Err(DroneError::WindAboveBound {
                time: t,
                position,
                speed,
                bound,
            });
        }
        Ok(w)
    }

    /// One explicit-Euler step of length h (module note). Everything that can fail is evaluated
    /// before the state changes.
    fn physics_step<W: WindField + ?Sized>(&mut self, wind: &W) -> Result<(), DroneError> {
        let cfg = self.config;
        let h = cfg.physics_step;
        let t = self.time();
        let t_next = self.t0 + (self.step + 1) as f64 * h;
        let p = self.reference_at(t)?;
        let p_next = self.reference_at(t_next)?;
        let w = self.checked_wind(wind, t)?;

        let v_ref = (p_next - p) / h;
        let wanted = v_ref + (p - self.estimate()) * cfg.tracking_gain;
        let lean = wanted - w * (1.0 - cfg.wind_exposure);
        let a = clamp_norm(lean, cfg.max_airspeed);
        if lean.norm() > cfg.max_airspeed {
            self.saturated_steps += 1;
        }
        let v = a + w;
        self.x += v * h;
        self.step += 1;
        self.eta = in_disc(&mut self.estimate_rng, cfg.estimation_error);

        self.air_velocity = a;
        self.ground_velocity = v;
        let speed = v.norm();
        if speed > 1e-9 {
            self.heading = v.y.atan2(v.x);
        }
        self.distance += speed * h;

        // Power is constant over the step, so the crossing time is exact within it.
        self.power = cfg.power.power(a.norm());
        let capacity = cfg.battery_capacity * 3600.0;
        let before = self.energy_used;
        self.energy_used += self.power * h;
        if self.depleted_at.is_none() && self.energy_used >= capacity {
            self.depleted_at = Some(t + (capacity - before) / self.power);
        }

        self.tracking_error = (self.x - p_next).norm();
        self.max_tracking_error = self.max_tracking_error.max(self.tracking_error);
        Ok(())
    }

    /// Takes a reading if the current step is a multiple of the sensor period and none was taken yet.
    fn sense_if_due<W: WindField + ?Sized>(&mut self, wind: &W) -> Result<(), DroneError> {
        if !self.step.is_multiple_of(self.steps_per_reading) || self.last_sensed == Some(self.step)
        {
            return Ok(());
        }
        let t = self.time();
        let [wx, wy] = wind.wind(t, [self.x.x, self.x.y]);
        if !(wx.is_finite() && wy.is_finite()) {
            return Err(DroneError::NonFiniteWind {
                time: t,
                position: [self.x.x, self.x.y],
            });
        }
        let sigma = self.config.sensor_noise;
        let nx: f64 = self.sensor_rng.sample(StandardNormal);
        let ny: f64 = self.sensor_rng.sample(StandardNormal);
        if self.reading.is_some() {
            self.readings_overwritten += 1;
        }
        self.reading = Some(SensorReading {
            time: t,
            position: self.estimate(),
            value: Vector2::new(wx + sigma * nx, wy + sigma * ny),
        });
        self.last_sensed = Some(self.step);
        Ok(())
    }
}

impl Vehicle<Vector2<f64>> for SimDrone {
    fn state(&self) -> Vector2<f64> {
        self.estimate()
    }

    /// Follows `committed` from now on. Its error at the start is ‖x − x̂‖ ≤ r when it was planned
    /// from [`Vehicle::state`] at the drone's current time.
    fn follow(&mut self, committed: &Committed<Vector2<f64>>) {
        self.reference = Some(committed.clone());
        if let Ok(p) = self.reference_at(self.time()) {
            self.tracking_error = (self.x - p).norm();
            self.max_tracking_error = self.max_tracking_error.max(self.tracking_error);
        }
    }

    fn read_sensor(&mut self) -> Option<SensorReading> {
        self.reading.take()
    }
}
