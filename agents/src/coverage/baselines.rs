//! Baselines a user compares the clarity-based controllers against. Each is a function of its
//! arguments (see the [`super`] contract), so it can drive gatekeeper rollouts.
//!
//! - [`GreedyController`]: fly to the cell with the largest clarity deficit q̄ − q; hold when none.
//! - [`LawnmowerController`]: boustrophedon lanes; the domain is cut into `fleet_size` horizontal
//!   strips and agent i sweeps strip i, following a closed loop (lanes, then a return leg) by pure
//!   pursuit from the nearest point of the loop.
//! - [`RandomWaypoints`]: waypoint k is a seeded pseudo-random point of the domain, flown to during
//!   [k T, (k + 1) T); a hash of (seed, agent, k) rather than a random stream, so the waypoint at any
//!   time is known without replaying the stream.

use super::{
    CoverageController, CoverageError, CoverageMaps, FleetContext, SafeCommand, go_to, point,
    positive,
};
use crate::safe_set::{SafeRegion, SafeSet, ZoneGeometry};
use clarity_server::mission::plan::segment_parameter;
use clarity_server::model::grid::Domain;
use nalgebra::Vector2;

/// Greedy: largest deficit first.
#[derive(Debug, Clone)]
pub struct GreedyController {
    u_max: f64,
    guard: SafeCommand,
}

impl GreedyController {
    /// Speed `u_max` (m/s), arrival/boundary time constant `boundary_time` (s).
    pub fn new(domain: &Domain, u_max: f64, boundary_time: f64) -> Result<Self, CoverageError> {
        Ok(Self {
            u_max: positive("u_max", u_max)?,
            guard: SafeCommand::domain(domain, boundary_time)?,
        })
    }

    /// The same controller keeping `guard`'s margin from its walls and zones.
    pub fn with_safe_command(mut self, guard: SafeCommand) -> Self {
        self.guard = guard;
        self
    }
}

impl CoverageController for GreedyController {
    fn u_max(&self) -> f64 {
        self.u_max
    }
    fn check(
        &self,
        _maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        Ok(())
    }
    fn command(
        &mut self,
        t: f64,
        p: Vector2<f64>,
        maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        match super::largest_deficit(maps) {
            Some(i) => {
                let goal = point(maps.grid().points()[i]);
                let u = go_to(p, goal, self.u_max, self.guard.tau());
                self.guard.apply(t, p, u, self.u_max)
            }
            None => Vector2::zeros(),
        }
    }
}

/// Lawnmower parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LawnmowerConfig {
    /// Speed (m/s).
    pub u_max: f64,
    /// Largest distance between lanes (m).
    pub lane_spacing: f64,
    /// Pure-pursuit look-ahead along the loop (m).
    pub lookahead: f64,
    /// Boundary time constant (s).
    pub boundary_time: f64,
}

/// Boustrophedon lanes over this agent's strip.
#[derive(Debug, Clone)]
pub struct LawnmowerController {
    config: LawnmowerConfig,
    guard: SafeCommand,
    /// Closed loop: the last vertex connects back to the first.
    loop_points: Vec<Vector2<f64>>,
    /// Arc length at each vertex; `cumulative[n]` is the loop length.
    cumulative: Vec<f64>,
}

impl LawnmowerController {
    /// The loop of agent `agent_index` of `fleet_size` over `domain`.
    pub fn new(
        domain: &Domain,
        agent_index: usize,
        fleet_size: usize,
        config: LawnmowerConfig,
    ) -> Result<Self, CoverageError> {
        positive("u_max", config.u_max)?;
        positive("lane_spacing", config.lane_spacing)?;
        positive("lookahead", config.lookahead)?;
        FleetContext::new(agent_index, fleet_size, None)?;
        let guard = SafeCommand::domain(domain, config.boundary_time)?;
        let [x0, y0] = domain.origin();
        let [w, h] = domain.size();
        let strip = h / fleet_size as f64;
        let (lo, hi) = (
            y0 + agent_index as f64 * strip,
            y0 + (agent_index + 1) as f64 * strip,
        );
        // An even number of lanes ends the sweep on the side it started, so the return leg runs
        // along that side, between the turns and the wall, and never retraces a lane.
        let pairs = (strip / (2.0 * config.lane_spacing)).ceil().max(1.0);
        let lanes = (2.0 * pairs) as usize;
        let spacing = strip / lanes as f64;
        let margin = (0.5 * spacing).min(0.25 * w);
        let (xa, xb) = (x0 + margin, x0 + w - margin);
        let mut pts = Vec::with_capacity(2 * lanes + 2);
        for k in 0..lanes {
            let y = lo + (k as f64 + 0.5) * spacing;
            if k % 2 == 0 {
                pts.extend([Vector2::new(xa, y), Vector2::new(xb, y)]);
            } else {
                pts.extend([Vector2::new(xb, y), Vector2::new(xa, y)]);
            }
        }
        let x_ret = x0 + 0.5 * margin;
        pts.push(Vector2::new(x_ret, hi - 0.5 * spacing));
        pts.push(Vector2::new(x_ret, lo + 0.5 * spacing));
        let mut controller = Self {
            config,
            guard,
            loop_points: Vec::new(),
            cumulative: Vec::new(),
        };
        controller.set_loop(pts);
        Ok(controller)
    }

    /// The same controller keeping `guard`'s margin from its walls and zones, with its loop routed
    /// around every zone of the guard's region (active or not): where a leg passes within a zone's
    /// reach (its bounding circle, inflated by the margin and one step), the leg follows that
    /// circle's arc on the side that stays further inside the boundary.
    pub fn with_safe_command(mut self, guard: SafeCommand) -> Self {
        let inflate = guard.margin() + self.config.u_max * guard.tau();
        let circles: Vec<(Vector2<f64>, f64)> = guard
            .region()
            .zones()
            .iter()
            .map(|z| {
                let (c, r) = bounding_circle(&z.zone);
                (c, r + inflate)
            })
            .collect();
        let mut pts = self.loop_points.clone();
        for &(c, r) in &circles {
            pts = route_around(&pts, c, r, guard.region());
        }
        self.guard = guard;
        self.set_loop(pts);
        self
    }

    fn set_loop(&mut self, pts: Vec<Vector2<f64>>) {
        let mut cumulative = vec![0.0];
        for i in 0..pts.len() {
            let d = (pts[(i + 1) % pts.len()] - pts[i]).norm();
            cumulative.push(cumulative[i] + d);
        }
        self.loop_points = pts;
        self.cumulative = cumulative;
    }

    /// The loop's vertices (closed: the last connects to the first).
    pub fn waypoints(&self) -> &[Vector2<f64>] {
        &self.loop_points
    }

    fn point_at(&self, s: f64) -> Vector2<f64> {
        let total = self.cumulative[self.loop_points.len()];
        let s = s.rem_euclid(total);
        let n = self.loop_points.len();
        let i = self.cumulative[..n].partition_point(|c| *c <= s).max(1) - 1;
        let (a, b) = (self.loop_points[i], self.loop_points[(i + 1) % n]);
        let len = self.cumulative[i + 1] - self.cumulative[i];
        if len > 0.0 {
            a + (b - a) * ((s - self.cumulative[i]) / len)
        } else {
            a
        }
    }

    fn nearest_arc(&self, p: Vector2<f64>) -> f64 {
        let n = self.loop_points.len();
        let mut best = (f64::INFINITY, 0.0);
        for i in 0..n {
            let (a, b) = (self.loop_points[i], self.loop_points[(i + 1) % n]);
            let ab = b - a;
            let t = segment_parameter(&p, &a, &b);
            let d = (a + ab * t - p).norm_squared();
            if d < best.0 {
                best = (d, self.cumulative[i] + t * ab.norm_squared().sqrt());
            }
        }
        best.1
    }
}

impl CoverageController for LawnmowerController {
    fn u_max(&self) -> f64 {
        self.config.u_max
    }
    fn check(
        &self,
        _maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        Ok(())
    }
    fn command(
        &mut self,
        t: f64,
        p: Vector2<f64>,
        _maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        if !p.iter().all(|c| c.is_finite()) {
            return Vector2::zeros();
        }
        let goal = self.point_at(self.nearest_arc(p) + self.config.lookahead);
        let u = super::direction(goal - p, 0.0)
            .map(|d| d * self.config.u_max)
            .unwrap_or_else(Vector2::zeros);
        self.guard.apply(t, p, u, self.config.u_max)
    }
}

/// A circle that holds the zone: the zone's own, or the polygon's vertices about their mean.
fn bounding_circle(zone: &ZoneGeometry) -> (Vector2<f64>, f64) {
    match zone {
        ZoneGeometry::Circle(c) => (c.center(), c.radius()),
        ZoneGeometry::Polygon(p) => {
            let vs = p.vertices();
            let c = vs.iter().sum::<Vector2<f64>>() / vs.len() as f64;
            let r = vs.iter().map(|v| (v - c).norm()).fold(0.0, f64::max);
            (c, r)
        }
    }
}

/// The closed loop `pts` with every leg that enters the disc (c, r) replaced by an arc around it.
fn route_around(
    pts: &[Vector2<f64>],
    c: Vector2<f64>,
    r: f64,
    region: &SafeRegion,
) -> Vec<Vector2<f64>> {
    let n = pts.len();
    let mut out = Vec::with_capacity(n + 32);
    for i in 0..n {
        let (a, b) = (pts[i], pts[(i + 1) % n]);
        // A vertex inside the disc is replaced by the arc the legs through it get.
        if (a - c).norm() >= r {
            out.push(a);
        }
        let d = b - a;
        let len2 = d.norm_squared();
        if len2 == 0.0 {
            continue;
        }
        // |a + s d − c|² = r²: s² |d|² + 2 s d·(a − c) + |a − c|² − r² = 0.
        let f = a - c;
        let (half_b, cc) = (d.dot(&f) / len2, (f.norm_squared() - r * r) / len2);
        let disc = half_b * half_b - cc;
        if disc <= 0.0 {
            continue;
        }
        let (s1, s2) = (-half_b - disc.sqrt(), -half_b + disc.sqrt());
        if s2 <= 0.0 || s1 >= 1.0 {
            continue;
        }
        let angle = |p: Vector2<f64>| (p.y - c.y).atan2(p.x - c.x);
        let (t1, t2) = (angle(a + d * s1.max(0.0)), angle(a + d * s2.min(1.0)));
        let ccw = (t2 - t1).rem_euclid(std::f64::consts::TAU);
        // Both ways round; keep the one whose points stay further inside the boundary.
        let arc = |sweep: f64| -> Vec<Vector2<f64>> {
            let k = ((sweep.abs() / 0.3).ceil() as usize).max(1);
            // Chords of a polygon through points at r / cos(step/2) stay outside radius r.
            let rr = r / (0.5 * sweep.abs() / k as f64).cos();
            (0..=k)
                .map(|j| {
                    let th = t1 + sweep * j as f64 / k as f64;
                    c + Vector2::new(th.cos(), th.sin()) * rr
                })
                .collect()
        };
        let worst = |arc: &[Vector2<f64>]| {
            arc.iter()
                .map(|p| region.boundary().clearance(0.0, p))
                .fold(f64::INFINITY, f64::min)
        };
        let (left, right) = (arc(ccw), arc(ccw - std::f64::consts::TAU));
        let (wl, wr) = (worst(&left), worst(&right));
        let pick = if wl > wr || (wl == wr && ccw <= std::f64::consts::PI) {
            left
        } else {
            right
        };
        out.extend(pick);
    }
    out
}

/// Random waypoints, re-drawn every `period` seconds.
#[derive(Debug, Clone)]
pub struct RandomWaypoints {
    u_max: f64,
    period: f64,
    seed: u64,
    origin: Vector2<f64>,
    size: Vector2<f64>,
    guard: SafeCommand,
}

/// SplitMix64 finaliser: a bijective 64-bit mix, so distinct (seed, agent, k) give unrelated outputs.
fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn unit_interval(z: u64) -> f64 {
    (z >> 11) as f64 / (1u64 << 53) as f64
}

impl RandomWaypoints {
    /// Waypoints in `domain`, each held for `period` s (> 0), from `seed`.
    pub fn new(
        domain: &Domain,
        u_max: f64,
        period: f64,
        seed: u64,
        boundary_time: f64,
    ) -> Result<Self, CoverageError> {
        let [x0, y0] = domain.origin();
        let [w, h] = domain.size();
        Ok(Self {
            u_max: positive("u_max", u_max)?,
            period: positive("period", period)?,
            seed,
            origin: Vector2::new(x0, y0),
            size: Vector2::new(w, h),
            guard: SafeCommand::domain(domain, boundary_time)?,
        })
    }

    /// The same controller keeping `guard`'s margin from its walls and zones.
    pub fn with_safe_command(mut self, guard: SafeCommand) -> Self {
        self.guard = guard;
        self
    }

    /// Waypoint `k` of agent `agent`.
    pub fn waypoint(&self, agent: usize, k: u64) -> Vector2<f64> {
        let base = mix(mix(self.seed ^ mix(agent as u64)) ^ k);
        let (a, b) = (unit_interval(mix(base)), unit_interval(mix(base ^ 1)));
        self.origin + Vector2::new(a * self.size.x, b * self.size.y)
    }
}

impl CoverageController for RandomWaypoints {
    fn u_max(&self) -> f64 {
        self.u_max
    }
    fn check(
        &self,
        _maps: &CoverageMaps<'_>,
        _fleet: &FleetContext<'_>,
    ) -> Result<(), CoverageError> {
        Ok(())
    }
    fn command(
        &mut self,
        t: f64,
        p: Vector2<f64>,
        _maps: &CoverageMaps<'_>,
        fleet: &FleetContext<'_>,
    ) -> Vector2<f64> {
        if !(t.is_finite() && p.iter().all(|c| c.is_finite())) {
            return Vector2::zeros();
        }
        let k = (t / self.period).floor().max(0.0) as u64;
        let goal = self.waypoint(fleet.agent_index(), k);
        let u = go_to(p, goal, self.u_max, self.guard.tau());
        self.guard.apply(t, p, u, self.u_max)
    }
}
