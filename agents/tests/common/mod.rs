//! Random scenarios and an independent validity oracle for the gatekeeper property tests.
//!
//! The oracle checks Def. 3.13 by brute force — dense sampling of the reference in time, point
//! clearances at exact instants, rest regions at every time a zone switches — rather than through the
//! interval/disc arithmetic gatekeeper uses, so the two can disagree if either is wrong.
#![allow(dead_code)]

use clarity_agents::backup::{BackupController, HoverSingle, LoiterCircle, StopDouble, Turn};
use clarity_agents::gatekeeper::{
    Committed, Decision, Gatekeeper, GatekeeperConfig, RobustMargins,
};
use clarity_agents::model::{
    DoubleIntegrator, RobotModel, SingleIntegrator, Unicycle, clamp_norm, di,
};
use clarity_agents::safe_set::{
    Boundary, CircularZone, ConvexRegion, Geofence, PolygonZone, SafeRegion, SafeSet, TimeWindow,
    ZoneGeometry,
};
use clarity_agents::trajectory::{Disc, PositionTrack};
use clarity_server::mission::plan::Plan;
use nalgebra::{Vector2, Vector3, Vector4};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::f64::consts::TAU;

/// The thesis wind model (Ch. 5.2.5): σ = 2.11 m/s, ℓ_t = 183 min, ℓ_s = 1.61 km, σ_m = 0.5, ΔT = 5 s
/// (the server's preset, `clarity_server::thesis`).
pub fn thesis_sensing() -> clarity_server::model::clarity::SensingModel {
    clarity_server::thesis::sensing_model()
}

pub type Policy<M> = Box<dyn Fn(f64, &<M as RobotModel>::State) -> <M as RobotModel>::Input>;

pub fn rng(seed: u64) -> StdRng {
    StdRng::seed_from_u64(seed)
}

pub fn unit(rng: &mut StdRng) -> Vector2<f64> {
    let a = rng.random_range(0.0..TAU);
    Vector2::new(a.cos(), a.sin())
}

/// A point uniformly in the disc of radius r.
pub fn in_ball(rng: &mut StdRng, r: f64) -> Vector2<f64> {
    unit(rng) * (r * rng.random::<f64>().sqrt())
}

/// Bounding box of a region, for sampling.
pub fn bbox(region: &SafeRegion) -> (Vector2<f64>, Vector2<f64>) {
    match region.boundary() {
        Boundary::Rectangle(g) => (g.min(), g.max()),
        Boundary::Convex(c) => {
            let mut lo = Vector2::repeat(f64::INFINITY);
            let mut hi = Vector2::repeat(f64::NEG_INFINITY);
            for v in c.vertices() {
                lo = lo.inf(v);
                hi = hi.sup(v);
            }
            (lo, hi)
        }
    }
}

pub fn point_in(rng: &mut StdRng, lo: Vector2<f64>, hi: Vector2<f64>) -> Vector2<f64> {
    Vector2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y))
}

/// Random geofence (rectangle or convex polygon) with circular and polygonal zones, some timed.
pub fn random_region(rng: &mut StdRng) -> SafeRegion {
    let w = rng.random_range(12.0..40.0);
    let h = rng.random_range(12.0..40.0);
    let o = Vector2::new(rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0));
    let boundary = if rng.random_bool(0.7) {
        Boundary::Rectangle(Geofence::new(o, o + Vector2::new(w, h)).unwrap())
    } else {
        let n = rng.random_range(5..9);
        let c = o + Vector2::new(w, h) * 0.5;
        let phase = rng.random_range(0.0..TAU);
        let verts = (0..n)
            .map(|i| {
                let a = phase + i as f64 * TAU / n as f64;
                c + Vector2::new(0.5 * w * a.cos(), 0.5 * h * a.sin())
            })
            .collect();
        Boundary::Convex(ConvexRegion::new(verts).unwrap())
    };
    let mut region = SafeRegion::new(boundary);
    let (lo, hi) = bbox(&region);
    for _ in 0..rng.random_range(0..6) {
        let c = point_in(rng, lo, hi);
        let zone = if rng.random_bool(0.5) {
            ZoneGeometry::Circle(CircularZone::new(c, rng.random_range(0.5..3.5)).unwrap())
        } else {
            let n = rng.random_range(3..8);
            let verts = (0..n)
                .map(|i| {
                    let a = i as f64 * TAU / n as f64;
                    c + Vector2::new(a.cos(), a.sin()) * rng.random_range(0.5..3.5)
                })
                .collect();
            ZoneGeometry::Polygon(PolygonZone::new(verts).unwrap())
        };
        region = if rng.random_bool(0.3) {
            let a = rng.random_range(0.0..10.0);
            let window = TimeWindow::new(a, a + rng.random_range(0.5..10.0)).unwrap();
            region.with_timed_zone(zone, window)
        } else {
            region.with_zone(zone)
        };
    }
    region
}

/// Random other agents' committed trajectories near the region: straight lines ending in a rest
/// disc, on their own time grids, all started at or before `t_now`.
pub fn random_neighbours(rng: &mut StdRng, region: &SafeRegion, t_now: f64) -> Vec<Plan> {
    let (lo, hi) = bbox(region);
    (0..rng.random_range(0..4))
        .map(|_| {
            let dt = [0.1, 0.05, 0.13, 0.2][rng.random_range(0..4)];
            let n = rng.random_range(1..40);
            let p0 = point_in(rng, lo, hi);
            let v = unit(rng) * rng.random_range(0.0..2.0);
            let positions: Vec<_> = (0..n).map(|k| p0 + v * (k as f64 * dt)).collect();
            let last = positions[n - 1];
            let rest = Disc {
                center: last + in_ball(rng, 0.3),
                radius: rng.random_range(0.0..1.0),
            };
            let rest = Disc {
                radius: rest.radius.max((rest.center - last).norm()),
                ..rest
            };
            Plan {
                track: PositionTrack::new(t_now - rng.random_range(0.0..1.0), dt, positions, rest)
                    .unwrap(),
                tube_radius: rng.random_range(0.0..0.3),
            }
        })
        .collect()
}

/// The region a reference occupies at time t: its position, or its rest disc after the end.
pub fn occupied(track: &PositionTrack, t: f64) -> Disc {
    if t <= track.t_end() {
        Disc::point(track.position(t).unwrap())
    } else {
        track.rest()
    }
}

pub const TOL: f64 = 1e-9;

/// Brute-force check of Def. 3.13 plus separation for one committed trajectory. Returns a
/// description of the first violation.
pub fn oracle_violation<S: Copy>(
    committed: &Committed<S>,
    region: &SafeRegion,
    neighbours: &[Plan],
    margins: RobustMargins,
    separation: f64,
) -> Option<String> {
    let tr = committed.trajectory().track();
    let (t0, t_end, dt) = (tr.t0(), tr.t_end(), tr.dt());
    let n = ((t_end - t0) / dt).round() as usize;
    let sub = 8;
    // (3.60): the tube of radius R about the reference, at dense instants.
    for s in 0..=(n * sub) {
        let t = t0 + s as f64 * dt / sub as f64;
        let p = tr.position(t).unwrap();
        let c = region.clearance(t, &p);
        if c < margins.tube() - TOL {
            return Some(format!(
                "tube leaves S at t={t}: clearance {c} < R={}",
                margins.tube()
            ));
        }
    }
    // (3.61-3.62): the rest region, R + r inside S at every later time (zones only switch at their
    // window ends, so those instants and one far future cover all t ≥ t_end).
    let rest = tr.rest();
    let mut times = vec![t_end, t_end + 1e4];
    for z in region.zones() {
        for t in [z.window.start(), z.window.end()] {
            if t.is_finite() && t >= t_end {
                times.push(t);
            }
        }
    }
    for &t in &times {
        for k in 0..=16 {
            let q = if k == 16 {
                rest.center
            } else {
                let a = k as f64 * TAU / 16.0;
                rest.center + Vector2::new(a.cos(), a.sin()) * rest.radius
            };
            let c = region.clearance(t, &q);
            if c < margins.backup() - TOL {
                return Some(format!(
                    "rest region within R+r of the unsafe set at t={t}: {c}"
                ));
            }
        }
    }
    // Separation against every neighbour, densely, until both are at rest.
    for (j, nb) in neighbours.iter().enumerate() {
        let required = separation + margins.tube() + nb.tube_radius;
        let t_last = t_end.max(nb.track.t_end()) + dt;
        let steps = (((t_last - t0) / dt) as usize + 1) * sub;
        for s in 0..=steps {
            let t = t0 + s as f64 * dt / sub as f64;
            let (a, b) = (occupied(tr, t), occupied(&nb.track, t));
            let d = (a.center - b.center).norm() - a.radius - b.radius;
            if d < required - TOL {
                return Some(format!("neighbour {j} at t={t}: distance {d} < {required}"));
            }
        }
    }
    None
}

/// A model with everything a randomized scenario needs.
pub trait ScenarioModel: RobotModel + Sized + Clone {
    type Backup: BackupController<Self> + Clone;
    fn build() -> (Self, Self::Backup);
    fn start(rng: &mut StdRng, p: Vector2<f64>, model: &Self) -> Self::State;
    /// An estimate within r of x in position (other components perturbed within the model's bounds).
    fn estimate(rng: &mut StdRng, x: &Self::State, r: f64, model: &Self) -> Self::State;
    fn policy(rng: &mut StdRng, lo: Vector2<f64>, hi: Vector2<f64>, model: &Self) -> Policy<Self>;
}

fn goal_direction(p: Vector2<f64>, g: Vector2<f64>) -> Vector2<f64> {
    let d = g - p;
    if d.norm() > 1e-9 {
        d / d.norm()
    } else {
        Vector2::zeros()
    }
}

impl ScenarioModel for SingleIntegrator {
    type Backup = HoverSingle;
    fn build() -> (Self, HoverSingle) {
        let m = SingleIntegrator::new(1.0).unwrap();
        let b = HoverSingle::new(&m).unwrap();
        (m, b)
    }
    fn start(_rng: &mut StdRng, p: Vector2<f64>, _m: &Self) -> Vector2<f64> {
        p
    }
    fn estimate(rng: &mut StdRng, x: &Vector2<f64>, r: f64, _m: &Self) -> Vector2<f64> {
        x + in_ball(rng, r)
    }
    fn policy(rng: &mut StdRng, lo: Vector2<f64>, hi: Vector2<f64>, _m: &Self) -> Policy<Self> {
        match rng.random_range(0..3) {
            0 => {
                let g = point_in(rng, lo, hi);
                Box::new(move |_, p: &Vector2<f64>| goal_direction(*p, g) * 1.0)
            }
            1 => {
                let u = unit(rng) * 5.0; // saturated by the model: adversarial straight dash
                Box::new(move |_, _: &Vector2<f64>| u)
            }
            _ => {
                let (a0, w) = (rng.random_range(0.0..TAU), rng.random_range(0.1..2.0));
                Box::new(move |t, _: &Vector2<f64>| {
                    let a = a0 + 3.0 * (w * t).sin();
                    Vector2::new(a.cos(), a.sin())
                })
            }
        }
    }
}

impl ScenarioModel for DoubleIntegrator {
    type Backup = StopDouble;
    fn build() -> (Self, StopDouble) {
        let m = DoubleIntegrator::new(1.5, 2.0).unwrap();
        let b = StopDouble::new(&m, StopDouble::DEFAULT_TOLERANCE).unwrap();
        (m, b)
    }
    fn start(rng: &mut StdRng, p: Vector2<f64>, _m: &Self) -> Vector4<f64> {
        di::state(p, in_ball(rng, 0.3))
    }
    fn estimate(rng: &mut StdRng, x: &Vector4<f64>, r: f64, m: &Self) -> Vector4<f64> {
        let p = m.position(x) + in_ball(rng, r);
        let v = clamp_norm(di::velocity(x) + in_ball(rng, 0.05), m.v_max());
        di::state(p, v)
    }
    fn policy(rng: &mut StdRng, lo: Vector2<f64>, hi: Vector2<f64>, _m: &Self) -> Policy<Self> {
        match rng.random_range(0..3) {
            0 => {
                let g = point_in(rng, lo, hi);
                Box::new(move |_, x: &Vector4<f64>| {
                    let p = Vector2::new(x[0], x[1]);
                    (g - p) * 0.8 - di::velocity(x) * 1.2
                })
            }
            1 => {
                let a = unit(rng) * 3.0;
                Box::new(move |_, _: &Vector4<f64>| a)
            }
            _ => {
                let (a0, w) = (rng.random_range(0.0..TAU), rng.random_range(0.1..2.0));
                Box::new(move |t, _: &Vector4<f64>| {
                    let a = a0 + 3.0 * (w * t).sin();
                    Vector2::new(a.cos(), a.sin()) * 1.5
                })
            }
        }
    }
}

impl ScenarioModel for Unicycle {
    type Backup = LoiterCircle;
    fn build() -> (Self, LoiterCircle) {
        let m = Unicycle::new(0.5, 1.5, 1.0).unwrap();
        let b = LoiterCircle::new(&m, Turn::Left).unwrap();
        (m, b)
    }
    fn start(rng: &mut StdRng, p: Vector2<f64>, _m: &Self) -> Vector3<f64> {
        Vector3::new(p.x, p.y, rng.random_range(-3.0..3.0))
    }
    fn estimate(rng: &mut StdRng, x: &Vector3<f64>, r: f64, _m: &Self) -> Vector3<f64> {
        let d = in_ball(rng, r);
        Vector3::new(x[0] + d.x, x[1] + d.y, x[2] + rng.random_range(-0.05..0.05))
    }
    fn policy(rng: &mut StdRng, lo: Vector2<f64>, hi: Vector2<f64>, _m: &Self) -> Policy<Self> {
        if rng.random_bool(0.5) {
            let g = point_in(rng, lo, hi);
            Box::new(move |_, x: &Vector3<f64>| {
                let want = (g.y - x[1]).atan2(g.x - x[0]);
                let err =
                    (want - x[2] + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI;
                Vector2::new(1.5, 2.0 * err)
            })
        } else {
            let (v, w) = (rng.random_range(0.5..1.5), rng.random_range(-1.0..1.0));
            Box::new(move |_, _: &Vector3<f64>| Vector2::new(v, w))
        }
    }
}

pub fn config(horizon: f64, backup_horizon: f64, margins: RobustMargins) -> GatekeeperConfig {
    GatekeeperConfig {
        horizon,
        backup_horizon,
        dt: 0.1,
        candidates: 10,
        margins,
        separation: 0.5,
    }
}

/// Tallies of what the random cases exercised, so that non-vacuity can be asserted.
#[derive(Debug, Default, Clone, Copy)]
pub struct Tally {
    pub full: usize,
    pub cut: usize,
    pub held: usize,
    pub none_valid: usize,
}

impl Tally {
    pub fn add(&mut self, d: &Decision, horizon: f64) {
        match d {
            Decision::Committed { switch_time } if (switch_time - horizon).abs() < 1e-12 => {
                self.full += 1
            }
            Decision::Committed { .. } => self.cut += 1,
            Decision::Held => self.held += 1,
            Decision::NoneValid => self.none_valid += 1,
        }
    }
}

/// What a [`validity_case`] found wrong with a decision.
#[derive(Debug, thiserror::Error)]
pub enum Invalid {
    #[error("committed but nothing stored")]
    NothingStored,
    #[error("(3.59) committed trajectory does not start at the estimate")]
    StartsElsewhere,
    #[error("length {got} != {expected}")]
    Length { got: usize, expected: usize },
    #[error("sample {0} is not the rollout")]
    NotTheRollout(usize),
    /// The oracle's finding ([`oracle_violation`]).
    #[error("seed {seed}: {violation}")]
    Oracle { seed: u64, violation: String },
    #[error("held but the committed trajectory changed")]
    HeldButChanged,
    #[error("NoneValid with a committed trajectory")]
    NoneValidButCommitted,
}

/// One random validity case: region, neighbours, start, policy; several gatekeeper iterations with the
/// estimate drawn within r of the committed reference. Every committed trajectory must pass the oracle
/// and be, sample for sample, the nominal rollout followed by the backup rollout (Def. 3.10).
pub fn validity_case<M: ScenarioModel>(seed: u64, tally: &mut Tally) -> Result<(), Invalid> {
    let mut rng = rng(seed);
    let (model, backup) = M::build();
    let margins = RobustMargins::new(0.2, 0.1).unwrap();
    let cfg = config(2.0, 2.0, margins);
    let region = random_region(&mut rng);
    let neighbours = random_neighbours(&mut rng, &region, 0.0);
    let (lo, hi) = bbox(&region);
    let policy = M::policy(&mut rng, lo, hi, &model);
    let mut gk = Gatekeeper::new(model.clone(), backup.clone(), cfg).unwrap();

    // Start: anywhere in the box, about half of them invalid (then the first step must not commit).
    let p0 = point_in(&mut rng, lo, hi);
    let x0 = M::start(&mut rng, p0, &model);
    let mut x_hat = x0;
    let mut t = 0.0;
    for _ in 0..5 {
        let mut pol = |tt: f64, x: &M::State| policy(tt, x);
        let before = gk.committed().cloned();
        let decision = gk.step(t, x_hat, &mut pol, &region, &neighbours).decision;
        tally.add(&decision, cfg.horizon);
        match decision {
            Decision::Committed { switch_time } => {
                let c = gk.committed().ok_or(Invalid::NothingStored)?;
                let tr = c.trajectory();
                if tr.states()[0] != x_hat || tr.t0() != t {
                    return Err(Invalid::StartsElsewhere);
                }
                // Def. 3.10 structure, recomputed independently.
                let n_s = (switch_time / cfg.dt).round() as usize;
                let n_b = (cfg.backup_horizon / cfg.dt).round() as usize;
                if tr.states().len() != n_s + n_b + 1 {
                    return Err(Invalid::Length {
                        got: tr.states().len(),
                        expected: n_s + n_b + 1,
                    });
                }
                let mut x = x_hat;
                for k in 0..(n_s + n_b) {
                    let tk = t + k as f64 * cfg.dt;
                    let u = if k < n_s {
                        policy(tk, &x)
                    } else {
                        backup.input(&model, tk, &x, cfg.dt)
                    };
                    x = model.step(tk, &x, u, cfg.dt);
                    if tr.states()[k + 1] != x {
                        return Err(Invalid::NotTheRollout(k + 1));
                    }
                }
                if let Some(v) = oracle_violation(c, &region, &neighbours, margins, cfg.separation)
                {
                    return Err(Invalid::Oracle { seed, violation: v });
                }
            }
            Decision::Held => {
                if gk.committed().cloned() != before {
                    return Err(Invalid::HeldButChanged);
                }
            }
            Decision::NoneValid => {
                if gk.committed().is_some() {
                    return Err(Invalid::NoneValidButCommitted);
                }
            }
        }
        // Next estimate: the committed reference a little later, perturbed within r (a robot that
        // tracks it); with nothing committed the robot has not moved.
        t += 0.5;
        x_hat = match gk.committed() {
            Some(c) => {
                let x = c.trajectory().state_at_or_before(t + 1e-9).unwrap();
                M::estimate(&mut rng, &x, margins.estimation(), &model)
            }
            None => x0,
        };
    }
    Ok(())
}
