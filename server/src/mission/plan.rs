//! Committed plans as the fleet shares them, and the server's separation arbiter (math.md §7).
//!
//! A [`PositionTrack`] is the position part of a uniformly time-sampled trajectory: the samples
//! p_k = p(t0 + k dt), k = 0..n. Its *reference position* p(t) is the piecewise-linear interpolation of
//! the samples on [t0, t_end]; that is the signal a tracking controller follows and the one a declared
//! tracking-error bound R refers to. After t_end the agent sits in its backup set (thesis Remark 3.8:
//! the backup controller keeps running); the track records where it can then be as a [`Disc`]
//! (`rest`): a point for hovering, the loiter circle for a fixed-wing. `position(t)` for t > t_end
//! returns the final sample.
//!
//! A [`Plan`] is a track with its tube radius R: the agent's true position stays within R of the
//! reference. It is what an agent publishes when it commits a trajectory, and what the server keeps
//! per agent.
//!
//! # Arbitration
//!
//! Agents commit one at a time through the server: an agent proposes its newly committed plan, and
//! the server accepts it only if [`Plan::separation_from`] passes against every other agent's current
//! plan; a refused agent keeps its previous plan (which was accepted, so it is still separated from
//! everyone). Every pair of current plans was then checked by whichever of the two came later, so no
//! two agents that stay in their tubes come closer than the separation.
//!
//! The check is gatekeeper's own (`clarity_agents::gatekeeper`), built from the same two functions,
//! [`PositionTrack::segment_gap`] and [`PositionTrack::rest_gap`], evaluated on the same intervals
//! with the same arithmetic: whatever a gatekeeper accepted against a neighbour's plan, the arbiter
//! accepts against that plan.
//!
//! Between samples the check is exact: both references are linear in time on each piece of the
//! common time line, so the smallest distance of two references over an interval is the distance of
//! a segment from the origin ([`PositionTrack::segment_gap`]). The server checks only the proposer's
//! direction, which is sound alone (a pass proves the bound for all later time). The two directions
//! can still differ where a plan is in its rest phase, which is bounded by discs
//! ([`PositionTrack::rest_gap`]); `server/tests/plan.rs` measures both.
//!
//! # Wire form
//!
//! A plan serialises as
//! `{"track": {"t0", "dt", "positions": [[x, y], ...], "rest": {"center": [x, y], "radius"}}, "tube_radius"}`
//! and is validated on the way in; errors name the field (`track.dt`, `tube_radius`, ...).

use nalgebra::Vector2;
use serde::{Deserialize, Serialize};

use crate::error::{ModelError, Result, finite, in_range, positive};

/// Where on the segment [a, b] the point nearest `p` lies, as s ∈ [0, 1] with the point
/// a + s (b − a) (0 when the segment is a point). The one point-to-segment projection of the
/// workspace: the arbiter's gaps, the agents' safe sets and paths and the lockstep's zone check
/// use it.
pub fn segment_parameter(p: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    let ab = b - a;
    let l2 = ab.norm_squared();
    if l2 > 0.0 {
        ((p - a).dot(&ab) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// The point of the segment [a, b] nearest `p` ([`segment_parameter`]).
pub fn nearest_on_segment(p: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> Vector2<f64> {
    a + (b - a) * segment_parameter(p, a, b)
}

/// Distance from `p` to the segment [a, b].
pub fn segment_distance(p: &Vector2<f64>, a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    (p - nearest_on_segment(p, a, b)).norm()
}

/// `value < needed`, with NaN counting as short: a check that cannot be evaluated fails.
#[allow(clippy::neg_cmp_op_on_partial_ord)]
fn short_of(value: f64, needed: f64) -> bool {
    !(value >= needed)
}

/// A closed disc {q : ‖q − center‖ ≤ radius} (m).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "DiscSpec", into = "DiscSpec")]
pub struct Disc {
    /// Centre (m).
    pub center: Vector2<f64>,
    /// Radius (m), ≥ 0.
    pub radius: f64,
}

/// The wire form of [`Disc`] (validated as part of a [`PositionTrack`]).
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DiscSpec {
    /// Centre (m).
    pub center: [f64; 2],
    /// Radius (m).
    pub radius: f64,
}

impl From<DiscSpec> for Disc {
    fn from(s: DiscSpec) -> Self {
        Disc {
            center: Vector2::from(s.center),
            radius: s.radius,
        }
    }
}

impl From<Disc> for DiscSpec {
    fn from(d: Disc) -> Self {
        DiscSpec {
            center: d.center.into(),
            radius: d.radius,
        }
    }
}

impl Disc {
    /// A single point.
    pub fn point(center: Vector2<f64>) -> Self {
        Self {
            center,
            radius: 0.0,
        }
    }
}

/// The position part of a trajectory, state-agnostic so that agents with different models can check
/// separation against one another.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PositionTrackSpec", into = "PositionTrackSpec")]
pub struct PositionTrack {
    t0: f64,
    dt: f64,
    positions: Vec<Vector2<f64>>,
    rest: Disc,
}

/// The wire form of [`PositionTrack`], validated on the way in.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionTrackSpec {
    /// Time of the first sample (s).
    pub t0: f64,
    /// Sample step (s), > 0.
    pub dt: f64,
    /// Sampled reference positions (m), at least one.
    pub positions: Vec<[f64; 2]>,
    /// Where the agent stays after the last sample.
    pub rest: Disc,
}

impl TryFrom<PositionTrackSpec> for PositionTrack {
    type Error = ModelError;
    fn try_from(s: PositionTrackSpec) -> Result<Self> {
        let positions = s.positions.into_iter().map(Vector2::from).collect();
        PositionTrack::new(s.t0, s.dt, positions, s.rest)
    }
}

impl From<PositionTrack> for PositionTrackSpec {
    fn from(t: PositionTrack) -> Self {
        PositionTrackSpec {
            t0: t.t0,
            dt: t.dt,
            positions: t.positions.iter().map(|&p| p.into()).collect(),
            rest: t.rest,
        }
    }
}

fn finite_positions(positions: &[Vector2<f64>]) -> Result<()> {
    for p in positions {
        finite("track.positions", p.x)?;
        finite("track.positions", p.y)?;
    }
    Ok(())
}

/// Everything [`PositionTrack::new`] requires, checked before anything is written.
fn validate(t0: f64, dt: f64, positions: &[Vector2<f64>], rest: &Disc) -> Result<()> {
    finite("track.t0", t0)?;
    positive("track.dt", dt)?;
    if positions.is_empty() {
        return Err(ModelError::Empty {
            what: "track.positions",
        });
    }
    finite_positions(positions)?;
    finite("track.rest.center", rest.center.x)?;
    finite("track.rest.center", rest.center.y)?;
    in_range(
        "track.rest.radius",
        rest.radius,
        0.0,
        f64::INFINITY,
        "[0, inf)",
    )?;
    finite("track.t_end", t0 + (positions.len() - 1) as f64 * dt)?;
    Ok(())
}

impl PositionTrack {
    /// Validating constructor: t0 finite, dt finite and > 0, at least one position, every position
    /// and the rest disc finite with radius ≥ 0, and a finite end time.
    pub fn new(t0: f64, dt: f64, positions: Vec<Vector2<f64>>, rest: Disc) -> Result<Self> {
        validate(t0, dt, &positions, &rest)?;
        Ok(Self {
            t0,
            dt,
            positions,
            rest,
        })
    }

    /// Overwrites this track in place, reusing its buffer (so a committer allocates nothing once
    /// capacity is reached). Validated as [`PositionTrack::new`]; on error nothing changes.
    pub fn assign(
        &mut self,
        t0: f64,
        dt: f64,
        positions: &[Vector2<f64>],
        rest: Disc,
    ) -> Result<()> {
        validate(t0, dt, positions, &rest)?;
        self.positions.clear();
        self.positions.extend_from_slice(positions);
        self.t0 = t0;
        self.dt = dt;
        self.rest = rest;
        Ok(())
    }

    /// Appends samples (same step, same rest disc). Validated; on error nothing changes.
    pub fn extend(&mut self, positions: &[Vector2<f64>]) -> Result<()> {
        finite_positions(positions)?;
        let n = self.positions.len() + positions.len() - 1;
        finite("track.t_end", self.t0 + n as f64 * self.dt)?;
        self.positions.extend_from_slice(positions);
        Ok(())
    }

    /// Start time (s).
    pub fn t0(&self) -> f64 {
        self.t0
    }
    /// Sample step (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }
    /// Time of the last sample (s).
    pub fn t_end(&self) -> f64 {
        self.t0 + (self.positions.len() - 1) as f64 * self.dt
    }
    /// Sampled positions.
    pub fn positions(&self) -> &[Vector2<f64>] {
        &self.positions
    }
    /// Where the agent stays for t ≥ t_end.
    pub fn rest(&self) -> Disc {
        self.rest
    }

    /// Reference position at time t: linear interpolation on [t0, t_end], the final sample after t_end
    /// (see the module note for what that means), `None` before t0 or for non-finite t.
    pub fn position(&self, t: f64) -> Option<Vector2<f64>> {
        if !t.is_finite() || t < self.t0 {
            return None;
        }
        let n = self.positions.len() - 1;
        let s = (t - self.t0) / self.dt;
        if s >= n as f64 {
            return Some(self.positions[n]);
        }
        let k = (s.floor() as usize).min(n.saturating_sub(1));
        let a = s - k as f64;
        Some(self.positions[k] * (1.0 - a) + self.positions[(k + 1).min(n)] * a)
    }

    /// A disc that contains the reference position for every t in [t_lo, t_hi] (t_lo ≤ t_hi), or
    /// `None` if t_lo precedes t0 (the trajectory says nothing then). t_hi may be +∞.
    ///
    /// Why it is sound: on [t_lo, t_hi] ∩ [t0, t_end] the reference is piecewise linear, so it lies in
    /// the convex hull of p(t_lo), p(min(t_hi, t_end)) and the samples in between; any disc containing
    /// those points contains the hull. After t_end the agent is in `rest`, which is added by radius.
    pub fn envelope(&self, t_lo: f64, t_hi: f64) -> Option<Disc> {
        let p_lo = self.position(t_lo)?;
        let t_end = self.t_end();
        if t_lo >= t_end {
            // Entirely in the rest phase: the final sample belongs to the rest disc by construction of
            // backup sets (it is the hover point or on the loiter circle).
            return Some(self.rest_covering(p_lo));
        }
        let hi = t_hi.min(t_end);
        let p_hi = self.position(hi)?;
        let center = (p_lo + p_hi) * 0.5;
        let mut r2: f64 = (p_lo - center)
            .norm_squared()
            .max((p_hi - center).norm_squared());
        let k_lo = ((t_lo - self.t0) / self.dt).floor() as usize + 1;
        let k_hi = (((hi - self.t0) / self.dt).ceil() as usize).min(self.positions.len() - 1);
        // Samples strictly inside the window (a few extra at the edges only enlarge the disc).
        for k in k_lo..=k_hi {
            r2 = r2.max((self.positions[k] - center).norm_squared());
        }
        let mut disc = Disc {
            center,
            radius: r2.sqrt(),
        };
        if t_hi > t_end {
            let reach = (self.rest.center - center).norm() + self.rest.radius;
            disc.radius = disc.radius.max(reach);
        }
        Some(disc)
    }

    /// Calls `f` with discs that together contain the reference position for every t ≥ `t`: one per
    /// remaining segment (midpoint, half length), then the rest disc. Returns `false` (calling nothing)
    /// if t precedes t0. Stops early when `f` returns `false`.
    pub fn cover_from(&self, t: f64, mut f: impl FnMut(Disc) -> bool) -> bool {
        let Some(p) = self.position(t) else {
            return false;
        };
        let n = self.positions.len() - 1;
        if t < self.t_end() {
            let k = (((t - self.t0) / self.dt).floor() as usize).min(n - 1);
            let mut a = p;
            for b in &self.positions[k + 1..] {
                let disc = Disc {
                    center: (a + b) * 0.5,
                    radius: 0.5 * (b - a).norm(),
                };
                if !f(disc) {
                    return true;
                }
                a = *b;
            }
        }
        f(self.rest_covering(self.positions[n]));
        true
    }

    /// The rest disc, enlarged if needed to also contain `p` (the final sample).
    fn rest_covering(&self, p: Vector2<f64>) -> Disc {
        let d = (p - self.rest.center).norm();
        Disc {
            center: self.rest.center,
            radius: self.rest.radius.max(d),
        }
    }

    /// The separation test on one interval [t_lo, t_hi] (math.md §7): another reference runs
    /// linearly from `a` at t_lo to `b` at t_hi; returns a lower bound on its distance from this
    /// reference over the same interval, or the conflict if that bound is short of `required` (NaN
    /// is short).
    ///
    /// `bound`, if given, must contain this reference for every t ≥ t_lo (e.g. `envelope(t_k, ∞)`,
    /// computed once for many intervals): a segment whose disc clears it by `required` needs no finer
    /// test, and that clearance is the bound returned. Otherwise the distance is exact: both
    /// references are linear in time between this track's samples, so on each piece their difference
    /// is a segment and its smallest norm is that segment's distance from the origin; in the rest
    /// phase this reference is somewhere in the rest disc, whose distance from the other's segment
    /// is the point-to-segment distance less its radius. (A disc about each reference, the test
    /// before, needed two drones passing 120 m apart at 15 m/s to be 75 m further apart.)
    pub fn segment_gap(
        &self,
        (a, b): (Vector2<f64>, Vector2<f64>),
        t_lo: f64,
        t_hi: f64,
        bound: Option<&Disc>,
        required: f64,
    ) -> Result<f64, Conflict> {
        if let Some(all) = bound {
            let far = ((a + b) * 0.5 - all.center).norm() - 0.5 * (b - a).norm() - all.radius;
            if far >= required {
                return Ok(far);
            }
        }
        let Some(distance) = self.linear_gap(a, b, t_lo, t_hi) else {
            return Err(Conflict::Unknown { time: t_lo });
        };
        if short_of(distance, required) {
            return Err(Conflict::TooClose {
                time: t_lo,
                distance,
                required,
            });
        }
        Ok(distance)
    }

    /// min over t in [t_lo, t_hi] of ‖o(t) − p(t)‖, o running linearly from `a` to `b` and p this
    /// reference (its rest disc after t_end); `None` if t_lo precedes t0 or is not finite.
    fn linear_gap(&self, a: Vector2<f64>, b: Vector2<f64>, t_lo: f64, t_hi: f64) -> Option<f64> {
        self.position(t_lo)?;
        let span = t_hi - t_lo;
        let other = |t: f64| {
            if span > 0.0 {
                a + (b - a) * ((t - t_lo) / span).clamp(0.0, 1.0)
            } else {
                a
            }
        };
        let t_end = self.t_end();
        let mut worst = f64::INFINITY;
        let mut t = t_lo;
        // One piece per interval of this track's grid that the window meets (one when the grids
        // agree), then the rest phase.
        while t < t_hi.min(t_end) {
            let k = ((t - self.t0) / self.dt).floor();
            let mut next = (self.t0 + (k + 1.0) * self.dt).min(t_hi).min(t_end);
            if next <= t {
                // Rounding left t on a grid point: step to the following one.
                next = (self.t0 + (k + 2.0) * self.dt).min(t_hi).min(t_end);
            }
            if next <= t {
                // No progress (a step below rounding): the disc bound of the whole window is sound.
                let env = self.envelope(t_lo, t_hi)?;
                return Some(
                    ((a + b) * 0.5 - env.center).norm() - 0.5 * (b - a).norm() - env.radius,
                );
            }
            let (p0, p1) = (self.position(t)?, self.position(next)?);
            let (d0, d1) = (other(t) - p0, other(next) - p1);
            worst = worst.min(segment_distance(&Vector2::zeros(), &d0, &d1));
            t = next;
        }
        if t_hi >= t_end {
            let rest = self.rest_covering(self.positions[self.positions.len() - 1]);
            let from = t_lo.max(t_end);
            let d = segment_distance(&rest.center, &other(from), &other(t_hi)) - rest.radius;
            worst = worst.min(d);
        }
        Some(worst)
    }

    /// The separation test of a rest phase: `rest` contains another reference for every t ≥ `from`;
    /// returns a lower bound on its distance from this reference over [from, ∞) (against the discs of
    /// [`PositionTrack::cover_from`]), or the conflict if that bound is short of `required`.
    pub fn rest_gap(&self, rest: Disc, from: f64, required: f64) -> Result<f64, Conflict> {
        let mut worst = f64::INFINITY;
        let known = self.cover_from(from, |d: Disc| {
            worst = worst.min((rest.center - d.center).norm() - rest.radius - d.radius);
            worst >= required
        });
        if !known {
            return Err(Conflict::Unknown { time: from });
        }
        if short_of(worst, required) {
            return Err(Conflict::TooClose {
                time: from,
                distance: worst,
                required,
            });
        }
        Ok(worst)
    }
}

/// Why [`Plan::separation_from`] refused.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, thiserror::Error)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Conflict {
    /// On the interval starting at `time` (the start of the rest phase for the rest phase), the
    /// lower bound on the distance between the references is short of d_sep + R + R_j.
    #[error(
        "references within {distance} m of each other from t = {time} s; {required} m required"
    )]
    TooClose {
        /// Start of the offending interval (s).
        time: f64,
        /// Lower bound on the reference distance (m).
        distance: f64,
        /// d_sep + R + R_j (m).
        required: f64,
    },
    /// One of the plans starts after `time`, so nothing is known about it then.
    #[error("a plan says nothing about t = {time} s")]
    Unknown {
        /// Time (s).
        time: f64,
    },
}

/// An agent's committed trajectory as shared by the fleet: its reference positions and its tube
/// radius R (its true position stays within R of the reference).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "PlanSpec", into = "PlanSpec")]
pub struct Plan {
    /// Reference positions, with the rest region after the end.
    pub track: PositionTrack,
    /// The tube radius R (m), ≥ 0.
    pub tube_radius: f64,
}

/// The wire form of [`Plan`], validated on the way in.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanSpec {
    /// Reference positions (validated as a [`PositionTrack`]).
    pub track: PositionTrack,
    /// The tube radius R (m), ≥ 0.
    pub tube_radius: f64,
}

impl TryFrom<PlanSpec> for Plan {
    type Error = ModelError;
    fn try_from(s: PlanSpec) -> Result<Self> {
        Plan::new(s.track, s.tube_radius)
    }
}

impl From<Plan> for PlanSpec {
    fn from(p: Plan) -> Self {
        PlanSpec {
            track: p.track,
            tube_radius: p.tube_radius,
        }
    }
}

impl Plan {
    /// Validating constructor: the tube radius must be finite and ≥ 0.
    pub fn new(track: PositionTrack, tube_radius: f64) -> Result<Self> {
        in_range("tube_radius", tube_radius, 0.0, f64::INFINITY, "[0, inf)")?;
        Ok(Self { track, tube_radius })
    }

    /// The arbiter: whether this plan keeps `separation` (d_sep, m) from `other` for all time ≥ `t`.
    /// Returns a conservative lower bound on the distance between the two references over [t, ∞)
    /// minus both tube radii (so a lower bound on the distance between the agents), or why not.
    ///
    /// The geometry is gatekeeper's (math.md §7): this plan's segments are stepped from t on its own
    /// grid t0 + k dt, each one's disc (midpoint, half length) against `other`'s envelope over the
    /// same interval ([`PositionTrack::segment_gap`], with `other.envelope(t, ∞)` as the coarse
    /// bound); after this plan ends its rest disc is held against `other`'s remaining cover
    /// ([`PositionTrack::rest_gap`]). The decision compares the reference distance with
    /// d_sep + R + R_j computed in that order, as gatekeeper does, so for a plan proposed at its own
    /// t0 the decision is gatekeeper's, bit for bit. [`Conflict::Unknown`] if either plan starts
    /// after t (or t is not finite).
    pub fn separation_from(&self, other: &Plan, t: f64, separation: f64) -> Result<f64, Conflict> {
        let required = separation + self.tube_radius + other.tube_radius;
        let track = &self.track;
        let (Some(p_t), Some(bound)) = (track.position(t), other.track.envelope(t, f64::INFINITY))
        else {
            return Err(Conflict::Unknown { time: t });
        };
        let n = track.positions.len() - 1;
        let t_end = track.t_end();
        let mut worst = f64::INFINITY;
        if t < t_end {
            // t < t_end implies n ≥ 1.
            let k0 = (((t - track.t0) / track.dt).floor() as usize).min(n - 1);
            for k in k0..n {
                let grid = track.t0 + k as f64 * track.dt;
                // The first interval starts at t itself unless t is on the grid.
                let (t_lo, a) = if k == k0 && t != grid {
                    (t, p_t)
                } else {
                    (grid, track.positions[k])
                };
                let b = track.positions[k + 1];
                let t_hi = (grid + track.dt).max(t_lo);
                // The decision is gatekeeper's (coarse bound first); the bound reported is the
                // better of the coarse and the fine one, both being sound.
                let gap = other
                    .track
                    .segment_gap((a, b), t_lo, t_hi, Some(&bound), required)?;
                let fine = other
                    .track
                    .segment_gap((a, b), t_lo, t_hi, None, f64::NEG_INFINITY)
                    .unwrap_or(gap);
                worst = worst.min(gap.max(fine));
            }
        }
        let rest = track.rest_covering(track.positions[n]);
        worst = worst.min(other.track.rest_gap(rest, t_end.max(t), required)?);
        Ok(worst - self.tube_radius - other.tube_radius)
    }
}
