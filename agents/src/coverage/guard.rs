//! The closest safe command: what a controller hands gatekeeper respects the geofence and the
//! no-fly zones with the margin gatekeeper checks, so a command next to a wall slides along it
//! instead of being refused and held.
//!
//! At position p and time t, every part of the [`SafeRegion`] active during the step [t, t + τ]
//! gives half-planes in which a whole zero-order-hold step p → p + uτ keeps clearance ≥ m from that
//! part; each is linear in u, aᵢ·u ≤ bᵢ with ‖aᵢ‖ = 1:
//! - a wall nᵢ·x ≤ cᵢ of the boundary (rectangle or convex polygon): nᵢ·u ≤ (cᵢ − m − nᵢ·p)/τ (exact);
//! - a circular zone (centre c, radius ρ), linearised at the point nearest p: with n = (p − c)/‖p − c‖,
//!   −n·u ≤ (‖p − c‖ − ρ − m)/τ. The distance to c is convex, so the tangent line under-estimates
//!   it: the half-plane holds no point of the inflated disc (sound);
//! - a polygonal zone, one half-plane per edge within reach, at the edge's point q nearest p:
//!   −n·u ≤ (‖p − q‖ − m)/τ with n = (p − q)/‖p − q‖. An edge is convex, so this half-plane keeps
//!   distance ≥ m from the whole edge; the intersection keeps m from every edge, and a step that
//!   starts outside the zone and crosses no edge stays outside (sound for any simple polygon).
//!
//! The half-planes are convex, so the whole segment of the step satisfies them when both ends do.
//! The command is the solution of the 2-D QP min ‖u − u_des‖² s.t. aᵢ·u ≤ bᵢ, ‖u‖ ≤ u_max, solved in
//! closed form: the optimum of a strictly convex problem is the feasible point of least cost among
//! the stationary points of every active set (none; the disc; one line; a line and the disc; two
//! lines), which are enumerated. A test compares it with clarabel. When the constraints admit no
//! command (the robot is already inside the margin of two opposite walls), every bᵢ is relaxed by
//! the least common slack that makes them feasible: the command violates the margin least.

use crate::model::clamp_norm;
use crate::safe_set::{Boundary, SafeRegion, ZoneGeometry};
use clarity_server::mission::plan::nearest_on_segment;
use nalgebra::Vector2;

use super::{CoverageError, positive};
use clarity_server::model::grid::Domain;

/// One half-plane a·u ≤ b on the command, ‖a‖ = 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Halfplane {
    /// Unit normal.
    pub normal: Vector2<f64>,
    /// Offset (m/s).
    pub offset: f64,
}

/// The safe-command filter of one robot: its safe region, the clearance margin m (m) its
/// gatekeeper needs, and the step τ (s) over which a command is held.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeCommand {
    region: SafeRegion,
    margin: f64,
    tau: f64,
    constraints: Vec<Halfplane>,
}

impl SafeCommand {
    /// A filter for `region` keeping clearance ≥ `margin` (m, ≥ 0) over steps of `tau` (s, > 0).
    pub fn new(region: SafeRegion, margin: f64, tau: f64) -> Result<Self, CoverageError> {
        if !(margin.is_finite() && margin >= 0.0) {
            return Err(super::param("margin", "must be finite and >= 0", margin));
        }
        Ok(Self {
            region,
            margin,
            tau: positive("boundary_time", tau)?,
            constraints: Vec::new(),
        })
    }

    /// The filter for the domain's rectangle alone, with no margin: commands never leave it.
    pub fn domain(domain: &Domain, tau: f64) -> Result<Self, CoverageError> {
        let fence = crate::safe_set::Geofence::of_domain(domain).map_err(|_| {
            let [w, h] = domain.size();
            super::param("domain", "must have a positive size", w.min(h))
        })?;
        Self::new(SafeRegion::new(Boundary::Rectangle(fence)), 0.0, tau)
    }

    /// τ (s).
    pub fn tau(&self) -> f64 {
        self.tau
    }

    /// m (m).
    pub fn margin(&self) -> f64 {
        self.margin
    }

    /// The region.
    pub fn region(&self) -> &SafeRegion {
        &self.region
    }

    /// The closest command to `u_des` whose step from `p` at time `t` keeps the margin, with
    /// ‖u‖ ≤ `u_max`. Zero for non-finite input.
    pub fn apply(
        &mut self,
        t: f64,
        p: Vector2<f64>,
        u_des: Vector2<f64>,
        u_max: f64,
    ) -> Vector2<f64> {
        let finite = t.is_finite() && p.iter().chain(u_des.iter()).all(|c| c.is_finite());
        if !(finite && u_max.is_finite() && u_max > 0.0) {
            return Vector2::zeros();
        }
        let mut constraints = std::mem::take(&mut self.constraints);
        self.halfplanes(t, p, u_max, &mut constraints);
        let u = closest_command(u_des, u_max, &constraints);
        self.constraints = constraints;
        u
    }

    /// The half-planes at (t, p) that can bind a command of norm ≤ u_max, into `out`.
    pub fn halfplanes(&self, t: f64, p: Vector2<f64>, u_max: f64, out: &mut Vec<Halfplane>) {
        out.clear();
        let (m, tau) = (self.margin, self.tau);
        let mut push = |normal: Vector2<f64>, room: f64| {
            let offset = (room - m) / tau;
            // ‖a‖ = 1: a half-plane with b ≥ u_max holds every admissible command.
            if offset < u_max {
                out.push(Halfplane { normal, offset });
            }
        };
        match self.region.boundary() {
            Boundary::Rectangle(g) => {
                let (lo, hi) = (g.min(), g.max());
                push(Vector2::new(-1.0, 0.0), p.x - lo.x);
                push(Vector2::new(1.0, 0.0), hi.x - p.x);
                push(Vector2::new(0.0, -1.0), p.y - lo.y);
                push(Vector2::new(0.0, 1.0), hi.y - p.y);
            }
            Boundary::Convex(c) => {
                for (n, b) in c.halfplanes() {
                    push(n, b - n.dot(&p));
                }
            }
        }
        let reach = m + u_max * tau;
        for zone in self.region.zones() {
            if !zone.window.overlaps(t, t + tau) {
                continue;
            }
            match &zone.zone {
                ZoneGeometry::Circle(c) => {
                    let d = p - c.center();
                    let dist = d.norm();
                    if dist > 0.0 && dist - c.radius() < reach {
                        push(-d / dist, dist - c.radius());
                    }
                }
                ZoneGeometry::Polygon(poly) => {
                    // Inside the zone no step is safe; gatekeeper refuses it, nothing to slide on.
                    if poly.contains(&p) {
                        continue;
                    }
                    let vs = poly.vertices();
                    for (i, a) in vs.iter().enumerate() {
                        let b = vs[(i + 1) % vs.len()];
                        let q = nearest_on_segment(&p, a, &b);
                        let d = p - q;
                        let dist = d.norm();
                        if dist > 0.0 && dist < reach {
                            push(-d / dist, dist);
                        }
                    }
                }
            }
        }
    }
}

/// The solution of min ‖u − u_des‖² s.t. aᵢ·u ≤ bᵢ, ‖u‖ ≤ u_max (see the module docs); when the
/// constraints are infeasible, of the same problem with every bᵢ raised by the least slack that
/// makes it feasible.
pub fn closest_command(u_des: Vector2<f64>, u_max: f64, constraints: &[Halfplane]) -> Vector2<f64> {
    // The candidates are feasible to within rounding; the final projection keeps ‖u‖ ≤ u_max exact.
    if let Some(u) = solve(u_des, u_max, constraints, 0.0) {
        return clamp_norm(u, u_max);
    }
    // u = 0 satisfies every relaxed half-plane once the slack reaches max(−bᵢ).
    let mut hi = constraints
        .iter()
        .map(|c| -c.offset)
        .fold(0.0_f64, f64::max);
    let mut lo = 0.0;
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if solve(u_des, u_max, constraints, mid).is_some() {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    solve(u_des, u_max, constraints, hi).map_or_else(Vector2::zeros, |u| clamp_norm(u, u_max))
}

fn solve(
    u_des: Vector2<f64>,
    u_max: f64,
    constraints: &[Halfplane],
    slack: f64,
) -> Option<Vector2<f64>> {
    let tol = 1e-9 * u_max;
    let feasible = |u: &Vector2<f64>| {
        u.norm() <= u_max + tol
            && constraints
                .iter()
                .all(|c| c.normal.dot(u) <= c.offset + slack + tol)
    };
    let mut best: Option<(f64, Vector2<f64>)> = None;
    let mut consider = |u: Vector2<f64>| {
        if u.iter().all(|c| c.is_finite()) && feasible(&u) {
            let cost = (u - u_des).norm_squared();
            if best.is_none_or(|(c, _)| cost < c) {
                best = Some((cost, u));
            }
        }
    };
    // No constraint active, or only the disc.
    consider(clamp_norm(u_des, u_max));
    for (i, ci) in constraints.iter().enumerate() {
        let (a, b) = (ci.normal, ci.offset + slack);
        // The line alone: the projection of u_des onto a·u = b.
        consider(u_des - a * (a.dot(&u_des) - b));
        // The line and the disc: where the line meets the circle.
        if b.abs() <= u_max {
            let foot = a * b;
            let along = Vector2::new(-a.y, a.x) * (u_max * u_max - b * b).max(0.0).sqrt();
            consider(foot + along);
            consider(foot - along);
        }
        // Two lines: their intersection.
        for cj in &constraints[i + 1..] {
            let (a2, b2) = (cj.normal, cj.offset + slack);
            let det = a.x * a2.y - a.y * a2.x;
            if det.abs() > 1e-12 {
                consider(Vector2::new(
                    (b * a2.y - a.y * b2) / det,
                    (a.x * b2 - b * a2.x) / det,
                ));
            }
        }
    }
    best.map(|(_, u)| u)
}
