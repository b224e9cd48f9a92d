//! Safe sets S(t) ⊂ ℝ² (perceived safe set B_k of math.md §7): geofences, no-fly zones and time
//! windows.
//!
//! Every set answers one question, its *clearance*: a lower bound on how far a point is from the
//! unsafe region, valid over a whole time interval. "The disc of radius ρ around p lies in S(t) for all
//! t in [t_lo, t_hi]" is then `clearance_over(t_lo, t_hi, p) ≥ ρ`. Intersections of safe sets take the
//! minimum of clearances, which answers that question exactly: a disc lies in A ∩ B iff it lies in both.
//! The interval form is what lets gatekeeper check time-varying sets between samples soundly.
//!
//! The same question is asked of a whole segment: `segment_clearance_over(t_lo, t_hi, a, b) ≥ ρ` says
//! that the ρ-neighbourhood of [a, b] (a stadium, the tube around a piecewise-linear reference on one
//! sample interval) lies in S(t) for all t in [t_lo, t_hi]. Every set answers it at least as well as
//! the disc bound (the segment lies in the disc of its half length h about its midpoint m, so
//! `clearance_over(m) − h` is sound), and each shape here answers it exactly (a polygonal zone the
//! segment meets gets the disc bound, which is ≤ 0 then): a 75 m step along a wall 10 m away has
//! segment clearance 10 m, where the disc bound gives −27.5 m.

use clarity_server::mission::plan::segment_distance;
use nalgebra::Vector2;
use thiserror::Error;

/// A set that cannot be built; names the field.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SafeSetError {
    /// A coordinate or radius is not finite.
    #[error("{0} must be finite")]
    NonFinite(&'static str),
    /// A size must be strictly positive.
    #[error("{field} must be > 0, got {value}")]
    NotPositive {
        /// Field name.
        field: &'static str,
        /// Offending value.
        value: f64,
    },
    /// A polygon needs three or more vertices.
    #[error("polygon needs at least 3 vertices, got {0}")]
    TooFewVertices(usize),
    /// The polygon has (near) zero area.
    #[error("polygon is degenerate (zero area)")]
    Degenerate,
    /// Two non-adjacent edges of the polygon cross.
    #[error("polygon edges {0} and {1} intersect")]
    SelfIntersecting(usize, usize),
    /// A convex region's vertices are not in strictly convex counter-clockwise order.
    #[error("vertex {0} breaks strict convexity (vertices must be counter-clockwise)")]
    NotConvex(usize),
    /// A time window must have start ≤ end (either may be infinite).
    #[error("time window start {start} is after end {end}")]
    BadWindow {
        /// Window start (s).
        start: f64,
        /// Window end (s).
        end: f64,
    },
}

/// A time-varying safe set, queried through clearances.
pub trait SafeSet {
    /// A lower bound c on the distance from `p` to the complement of S(t), for every t in
    /// [t_lo, t_hi] (t_hi may be +∞): when c ≥ 0, the closed disc of radius c about `p` lies in every
    /// such S(t). Negative when `p` may be outside. Never NaN for finite input.
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64;

    /// Clearance at one instant.
    fn clearance(&self, t: f64, p: &Vector2<f64>) -> f64 {
        self.clearance_over(t, t, p)
    }

    /// Is the closed disc of radius `radius` about `p` inside S(t)?
    fn contains_disc(&self, t: f64, p: &Vector2<f64>, radius: f64) -> bool {
        self.clearance(t, p) >= radius
    }

    /// A lower bound c on the clearance of every point of the segment [a, b] for every t in
    /// [t_lo, t_hi]: when c ≥ 0, the set of points within c of the segment lies in every such S(t).
    /// Negative when the segment may leave the set. Never NaN for finite input.
    ///
    /// Every implementation returns at least [`disc_segment_clearance`], the default (sound for any
    /// set, loose for long segments). The shapes of this module override it with their exact segment
    /// clearance: the minimum of `clearance_over` over the points of [a, b].
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        disc_segment_clearance(self, t_lo, t_hi, a, b)
    }
}

/// The disc bound on a segment's clearance: `clearance_over(t_lo, t_hi, m) − h` for the midpoint m
/// and half length h of [a, b]. Sound for every [`SafeSet`] by the contract of `clearance_over`
/// alone: if it is ρ ≥ 0, the disc of radius h + ρ about m is safe, and it contains the disc of
/// radius ρ about every point of the segment. The floor every [`SafeSet::segment_clearance_over`]
/// must reach; for a 75 m step it is 37.5 m below the midpoint's clearance, whatever the shape.
pub fn disc_segment_clearance<S: SafeSet + ?Sized>(
    set: &S,
    t_lo: f64,
    t_hi: f64,
    a: &Vector2<f64>,
    b: &Vector2<f64>,
) -> f64 {
    let (mid, half) = midpoint_and_half(a, b);
    set.clearance_over(t_lo, t_hi, &mid) - half
}

/// Midpoint and half length of [a, b], computed one way everywhere so that the disc bounds of a set
/// and of its parts agree to the bit.
fn midpoint_and_half(a: &Vector2<f64>, b: &Vector2<f64>) -> (Vector2<f64>, f64) {
    ((a + b) * 0.5, 0.5 * (b - a).norm())
}

/// The segment clearance of a set whose clearance is concave in p (see [`Geofence`] and
/// [`ConvexRegion`]): the smaller endpoint clearance, floored at the disc bound (equal or smaller
/// in exact arithmetic; the max only absorbs rounding).
fn concave_segment_clearance<S: SafeSet + ?Sized>(
    set: &S,
    t_lo: f64,
    t_hi: f64,
    a: &Vector2<f64>,
    b: &Vector2<f64>,
) -> f64 {
    let ends = set
        .clearance_over(t_lo, t_hi, a)
        .min(set.clearance_over(t_lo, t_hi, b));
    ends.max(disc_segment_clearance(set, t_lo, t_hi, a, b))
}

impl<S: SafeSet + ?Sized> SafeSet for &S {
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64 {
        (**self).clearance_over(t_lo, t_hi, p)
    }
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        (**self).segment_clearance_over(t_lo, t_hi, a, b)
    }
}

fn finite2(p: &Vector2<f64>, field: &'static str) -> Result<(), SafeSetError> {
    if p.x.is_finite() && p.y.is_finite() {
        Ok(())
    } else {
        Err(SafeSetError::NonFinite(field))
    }
}

/// The count of a polygon's `vertices`, once there are at least 3 and each is finite (`what`
/// names them in the error).
fn polygon_vertices(vertices: &[Vector2<f64>], what: &'static str) -> Result<usize, SafeSetError> {
    if vertices.len() < 3 {
        return Err(SafeSetError::TooFewVertices(vertices.len()));
    }
    for v in vertices {
        finite2(v, what)?;
    }
    Ok(vertices.len())
}

/// Axis-aligned rectangle the agents must stay inside (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Geofence {
    min: Vector2<f64>,
    max: Vector2<f64>,
}

impl Geofence {
    /// `min` is the lower-left, `max` the upper-right corner; both sides must be > 0 long.
    pub fn new(min: Vector2<f64>, max: Vector2<f64>) -> Result<Self, SafeSetError> {
        finite2(&min, "geofence.min")?;
        finite2(&max, "geofence.max")?;
        for (field, value) in [
            ("geofence width", max.x - min.x),
            ("geofence height", max.y - min.y),
        ] {
            if value <= 0.0 {
                return Err(SafeSetError::NotPositive { field, value });
            }
        }
        Ok(Self { min, max })
    }
    /// The rectangle of a mission domain.
    pub fn of_domain(domain: &clarity_server::model::grid::Domain) -> Result<Self, SafeSetError> {
        let ([x0, y0], [w, h]) = (domain.origin(), domain.size());
        Self::new(Vector2::new(x0, y0), Vector2::new(x0 + w, y0 + h))
    }
    /// Lower-left corner.
    pub fn min(&self) -> Vector2<f64> {
        self.min
    }
    /// Upper-right corner.
    pub fn max(&self) -> Vector2<f64> {
        self.max
    }
}

impl SafeSet for Geofence {
    /// Exact signed distance to the rectangle's boundary (positive inside).
    fn clearance_over(&self, _t_lo: f64, _t_hi: f64, p: &Vector2<f64>) -> f64 {
        let inside = (p.x - self.min.x)
            .min(self.max.x - p.x)
            .min(p.y - self.min.y)
            .min(self.max.y - p.y);
        if inside >= 0.0 {
            inside
        } else {
            let dx = (self.min.x - p.x).max(p.x - self.max.x).max(0.0);
            let dy = (self.min.y - p.y).max(p.y - self.max.y).max(0.0);
            -(dx * dx + dy * dy).sqrt()
        }
    }

    /// Exact: the smaller clearance of the two endpoints. The signed distance to the boundary of a
    /// convex set K (positive inside) is concave: it is the infimum over unit directions n of the
    /// affine functions h_K(n) − n·p (h_K the support function; inside this is the distance to the
    /// nearest supporting line, outside minus the distance to K, by the separating-hyperplane
    /// theorem). A concave function on a segment is at least the smaller of its endpoint values
    /// (f(a + s(b − a)) ≥ (1 − s) f(a) + s f(b)), and it attains it, so the minimum of the clearance
    /// over [a, b] is at an endpoint.
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        concave_segment_clearance(self, t_lo, t_hi, a, b)
    }
}

/// A circular no-fly zone: the unsafe set is the closed disc of `radius` about `center`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircularZone {
    center: Vector2<f64>,
    radius: f64,
}

impl CircularZone {
    /// `radius` > 0 (m).
    pub fn new(center: Vector2<f64>, radius: f64) -> Result<Self, SafeSetError> {
        finite2(&center, "zone.center")?;
        if !radius.is_finite() {
            return Err(SafeSetError::NonFinite("zone.radius"));
        }
        if radius <= 0.0 {
            return Err(SafeSetError::NotPositive {
                field: "zone.radius",
                value: radius,
            });
        }
        Ok(Self { center, radius })
    }
    /// Centre (m).
    pub fn center(&self) -> Vector2<f64> {
        self.center
    }
    /// Radius (m).
    pub fn radius(&self) -> f64 {
        self.radius
    }
}

impl SafeSet for CircularZone {
    fn clearance_over(&self, _t_lo: f64, _t_hi: f64, p: &Vector2<f64>) -> f64 {
        (p - self.center).norm() - self.radius
    }

    /// Exact: the distance from the centre to the segment minus the radius (the point of [a, b]
    /// nearest the centre has the smallest clearance).
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        (segment_distance(&self.center, a, b) - self.radius)
            .max(disc_segment_clearance(self, t_lo, t_hi, a, b))
    }
}

/// Distance between two segments that do not meet: the smallest of the four endpoint-to-segment
/// distances (the nearest pair of points of two disjoint segments includes an endpoint of one).
fn disjoint_segments_distance(
    a: &Vector2<f64>,
    b: &Vector2<f64>,
    c: &Vector2<f64>,
    d: &Vector2<f64>,
) -> f64 {
    segment_distance(a, c, d)
        .min(segment_distance(b, c, d))
        .min(segment_distance(c, a, b))
        .min(segment_distance(d, a, b))
}

fn cross(a: &Vector2<f64>, b: &Vector2<f64>) -> f64 {
    a.x * b.y - a.y * b.x
}

fn segments_intersect(
    a: &Vector2<f64>,
    b: &Vector2<f64>,
    c: &Vector2<f64>,
    d: &Vector2<f64>,
) -> bool {
    let o1 = cross(&(b - a), &(c - a));
    let o2 = cross(&(b - a), &(d - a));
    let o3 = cross(&(d - c), &(a - c));
    let o4 = cross(&(d - c), &(b - c));
    if (o1 > 0.0) != (o2 > 0.0) && (o3 > 0.0) != (o4 > 0.0) && o1 != 0.0 && o2 != 0.0 {
        return true;
    }
    // Touching or collinear overlaps count as intersections for validation purposes.
    let on =
        |p: &Vector2<f64>, q: &Vector2<f64>, r: &Vector2<f64>| segment_distance(r, p, q) == 0.0;
    on(a, b, c) || on(a, b, d) || on(c, d, a) || on(c, d, b)
}

/// A polygonal no-fly zone: the closed region bounded by a simple polygon (any orientation).
#[derive(Debug, Clone, PartialEq)]
pub struct PolygonZone {
    vertices: Vec<Vector2<f64>>,
}

impl PolygonZone {
    /// Validates ≥ 3 finite vertices, non-zero area and no self-intersection (O(n²), at construction).
    pub fn new(vertices: Vec<Vector2<f64>>) -> Result<Self, SafeSetError> {
        let n = polygon_vertices(&vertices, "polygon vertex")?;
        let area2: f64 = (0..n)
            .map(|i| cross(&vertices[i], &vertices[(i + 1) % n]))
            .sum();
        if area2.abs() <= f64::EPSILON * vertices.iter().map(|v| v.norm_squared()).sum::<f64>() {
            return Err(SafeSetError::Degenerate);
        }
        for i in 0..n {
            for j in (i + 2)..n {
                if i == 0 && j == n - 1 {
                    continue; // adjacent through the closing edge
                }
                let (a, b) = (&vertices[i], &vertices[(i + 1) % n]);
                let (c, d) = (&vertices[j], &vertices[(j + 1) % n]);
                if segments_intersect(a, b, c, d) {
                    return Err(SafeSetError::SelfIntersecting(i, j));
                }
            }
        }
        Ok(Self { vertices })
    }
    /// Vertices.
    pub fn vertices(&self) -> &[Vector2<f64>] {
        &self.vertices
    }
    /// Is `p` inside the closed polygon? (crossing-number test)
    pub fn contains(&self, p: &Vector2<f64>) -> bool {
        let n = self.vertices.len();
        let mut inside = false;
        for i in 0..n {
            let a = &self.vertices[i];
            let b = &self.vertices[(i + 1) % n];
            if (a.y > p.y) != (b.y > p.y) {
                let x = a.x + (p.y - a.y) * (b.x - a.x) / (b.y - a.y);
                if p.x < x {
                    inside = !inside;
                }
            }
        }
        inside
    }
    /// Distance from `p` to the polygon's boundary.
    pub fn boundary_distance(&self, p: &Vector2<f64>) -> f64 {
        let n = self.vertices.len();
        (0..n)
            .map(|i| segment_distance(p, &self.vertices[i], &self.vertices[(i + 1) % n]))
            .fold(f64::INFINITY, f64::min)
    }
}

impl SafeSet for PolygonZone {
    /// Exact signed distance: + outside the zone, − inside (0 on the boundary, which is unsafe).
    fn clearance_over(&self, _t_lo: f64, _t_hi: f64, p: &Vector2<f64>) -> f64 {
        let d = self.boundary_distance(p);
        if self.contains(p) { -d } else { d }
    }

    /// When [a, b] does not meet the closed polygon (neither endpoint inside, no edge touched), every
    /// point of it is outside and its clearance is its distance to the boundary, so the segment's
    /// clearance is exactly the smallest segment-to-edge distance. Otherwise some point of the
    /// segment has clearance ≤ 0 and the disc bound, which is then ≤ 0 too, is returned.
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        let disc = disc_segment_clearance(self, t_lo, t_hi, a, b);
        if self.contains(a) || self.contains(b) {
            return disc;
        }
        let n = self.vertices.len();
        let mut nearest = f64::INFINITY;
        for i in 0..n {
            let (c, d) = (&self.vertices[i], &self.vertices[(i + 1) % n]);
            if segments_intersect(a, b, c, d) {
                return disc;
            }
            nearest = nearest.min(disjoint_segments_distance(a, b, c, d));
        }
        nearest.max(disc)
    }
}

/// A convex polygon the agents must stay inside, stored as unit half-planes nᵢ·p ≤ bᵢ.
/// This is the polytopic safe set of the MPC baseline (thesis 3.2.5.2's safe flight corridor).
#[derive(Debug, Clone, PartialEq)]
pub struct ConvexRegion {
    vertices: Vec<Vector2<f64>>,
    normals: Vec<Vector2<f64>>,
    offsets: Vec<f64>,
}

impl ConvexRegion {
    /// Strictly convex, counter-clockwise vertices.
    pub fn new(vertices: Vec<Vector2<f64>>) -> Result<Self, SafeSetError> {
        let n = polygon_vertices(&vertices, "region vertex")?;
        for i in 0..n {
            let e1 = vertices[(i + 1) % n] - vertices[i];
            let e2 = vertices[(i + 2) % n] - vertices[(i + 1) % n];
            if cross(&e1, &e2) <= 0.0 {
                return Err(SafeSetError::NotConvex((i + 1) % n));
            }
        }
        let mut normals = Vec::with_capacity(n);
        let mut offsets = Vec::with_capacity(n);
        for i in 0..n {
            let e = vertices[(i + 1) % n] - vertices[i];
            // Outward normal of a CCW edge is the edge rotated by −90°.
            let nrm = Vector2::new(e.y, -e.x) / e.norm();
            offsets.push(nrm.dot(&vertices[i]));
            normals.push(nrm);
        }
        // A closed polygon whose every turn is left can still wind twice (a pentagram); reject that.
        let area2: f64 = (0..n)
            .map(|i| cross(&vertices[i], &vertices[(i + 1) % n]))
            .sum();
        let turning: f64 = (0..n)
            .map(|i| {
                let e1 = vertices[(i + 1) % n] - vertices[i];
                let e2 = vertices[(i + 2) % n] - vertices[(i + 1) % n];
                cross(&e1, &e2).atan2(e1.dot(&e2))
            })
            .sum();
        if area2 <= 0.0 || (turning - std::f64::consts::TAU).abs() > 1e-6 {
            return Err(SafeSetError::NotConvex(0));
        }
        Ok(Self {
            vertices,
            normals,
            offsets,
        })
    }
    /// An axis-aligned box as a convex region.
    pub fn rectangle(min: Vector2<f64>, max: Vector2<f64>) -> Result<Self, SafeSetError> {
        let g = Geofence::new(min, max)?;
        Self::new(vec![
            g.min,
            Vector2::new(g.max.x, g.min.y),
            g.max,
            Vector2::new(g.min.x, g.max.y),
        ])
    }
    /// Vertices (CCW).
    pub fn vertices(&self) -> &[Vector2<f64>] {
        &self.vertices
    }
    /// Unit outward normals nᵢ and offsets bᵢ of the half-planes nᵢ·p ≤ bᵢ.
    pub fn halfplanes(&self) -> impl Iterator<Item = (Vector2<f64>, f64)> + '_ {
        self.normals
            .iter()
            .copied()
            .zip(self.offsets.iter().copied())
    }
}

impl SafeSet for ConvexRegion {
    /// min over edges of bᵢ − nᵢ·p: exact distance to the boundary inside a convex polygon,
    /// and ≤ 0 outside (a point outside violates some half-plane).
    fn clearance_over(&self, _t_lo: f64, _t_hi: f64, p: &Vector2<f64>) -> f64 {
        self.halfplanes()
            .map(|(n, b)| b - n.dot(p))
            .fold(f64::INFINITY, f64::min)
    }

    /// The smaller clearance of the two endpoints: min over edges of bᵢ − nᵢ·p is a minimum of
    /// affine functions, hence concave, so its minimum on [a, b] is at an endpoint (the argument of
    /// [`Geofence`]'s segment clearance). Exact inside the region, where the clearance is the
    /// distance to the boundary; ≤ 0 whenever an endpoint is outside. One pass over the edges for
    /// both endpoints and the midpoint (whose clearance is bit-for-bit `clearance_over`'s).
    fn segment_clearance_over(
        &self,
        _t_lo: f64,
        _t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        let (mid, half) = midpoint_and_half(a, b);
        let (mut at_a, mut at_b, mut at_mid) = (f64::INFINITY, f64::INFINITY, f64::INFINITY);
        for (n, o) in self.halfplanes() {
            at_a = at_a.min(o - n.dot(a));
            at_b = at_b.min(o - n.dot(b));
            at_mid = at_mid.min(o - n.dot(&mid));
        }
        at_a.min(at_b).max(at_mid - half)
    }
}

/// A closed time window [start, end] in seconds (either end may be infinite).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeWindow {
    start: f64,
    end: f64,
}

impl TimeWindow {
    /// All time.
    pub const ALWAYS: TimeWindow = TimeWindow {
        start: f64::NEG_INFINITY,
        end: f64::INFINITY,
    };
    /// Validates start ≤ end and no NaN.
    pub fn new(start: f64, end: f64) -> Result<Self, SafeSetError> {
        if start.is_nan() || end.is_nan() {
            return Err(SafeSetError::NonFinite("time window"));
        }
        if start > end {
            return Err(SafeSetError::BadWindow { start, end });
        }
        Ok(Self { start, end })
    }
    /// Does [t_lo, t_hi] meet the window?
    pub fn overlaps(&self, t_lo: f64, t_hi: f64) -> bool {
        t_lo <= self.end && t_hi >= self.start
    }
    /// Start (s).
    pub fn start(&self) -> f64 {
        self.start
    }
    /// End (s).
    pub fn end(&self) -> f64 {
        self.end
    }
}

/// A constraint that applies only during a time window (e.g. a no-fly zone active from 10 s to 60 s).
/// Outside the window it imposes nothing (clearance +∞).
#[derive(Debug, Clone, PartialEq)]
pub struct Timed<Z> {
    /// The constraint.
    pub zone: Z,
    /// When it applies.
    pub window: TimeWindow,
}

impl<Z: SafeSet> SafeSet for Timed<Z> {
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64 {
        if self.window.overlaps(t_lo, t_hi) {
            self.zone.clearance_over(t_lo, t_hi, p)
        } else {
            f64::INFINITY
        }
    }
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        if self.window.overlaps(t_lo, t_hi) {
            self.zone.segment_clearance_over(t_lo, t_hi, a, b)
        } else {
            f64::INFINITY
        }
    }
}

/// One no-fly zone of a [`SafeRegion`].
#[derive(Debug, Clone, PartialEq)]
pub enum ZoneGeometry {
    /// Circular zone.
    Circle(CircularZone),
    /// Polygonal zone.
    Polygon(PolygonZone),
}

impl SafeSet for ZoneGeometry {
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64 {
        match self {
            ZoneGeometry::Circle(z) => z.clearance_over(t_lo, t_hi, p),
            ZoneGeometry::Polygon(z) => z.clearance_over(t_lo, t_hi, p),
        }
    }
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        match self {
            ZoneGeometry::Circle(z) => z.segment_clearance_over(t_lo, t_hi, a, b),
            ZoneGeometry::Polygon(z) => z.segment_clearance_over(t_lo, t_hi, a, b),
        }
    }
}

/// The outer boundary of a [`SafeRegion`].
#[derive(Debug, Clone, PartialEq)]
pub enum Boundary {
    /// Axis-aligned geofence.
    Rectangle(Geofence),
    /// Convex polygon.
    Convex(ConvexRegion),
}

impl SafeSet for Boundary {
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64 {
        match self {
            Boundary::Rectangle(g) => g.clearance_over(t_lo, t_hi, p),
            Boundary::Convex(c) => c.clearance_over(t_lo, t_hi, p),
        }
    }
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        match self {
            Boundary::Rectangle(g) => g.segment_clearance_over(t_lo, t_hi, a, b),
            Boundary::Convex(c) => c.segment_clearance_over(t_lo, t_hi, a, b),
        }
    }
}

/// The mission's safe set: inside a boundary, outside every active no-fly zone.
#[derive(Debug, Clone, PartialEq)]
pub struct SafeRegion {
    boundary: Boundary,
    zones: Vec<Timed<ZoneGeometry>>,
}

impl SafeRegion {
    /// A region with no zones yet.
    pub fn new(boundary: Boundary) -> Self {
        Self {
            boundary,
            zones: Vec::new(),
        }
    }
    /// Adds a zone that is always active.
    pub fn with_zone(mut self, zone: ZoneGeometry) -> Self {
        self.zones.push(Timed {
            zone,
            window: TimeWindow::ALWAYS,
        });
        self
    }
    /// Adds a zone active during `window`.
    pub fn with_timed_zone(mut self, zone: ZoneGeometry, window: TimeWindow) -> Self {
        self.zones.push(Timed { zone, window });
        self
    }
    /// The boundary.
    pub fn boundary(&self) -> &Boundary {
        &self.boundary
    }
    /// The zones.
    pub fn zones(&self) -> &[Timed<ZoneGeometry>] {
        &self.zones
    }
}

impl SafeSet for SafeRegion {
    fn clearance_over(&self, t_lo: f64, t_hi: f64, p: &Vector2<f64>) -> f64 {
        self.zones
            .iter()
            .map(|z| z.clearance_over(t_lo, t_hi, p))
            .fold(self.boundary.clearance_over(t_lo, t_hi, p), f64::min)
    }

    /// The minimum of the parts' segment clearances. Exact when theirs are: the segment's minimum of
    /// a minimum of clearances is the minimum of the segments' minima. It is at least the region's
    /// disc bound, since each part's is at least its own and min over parts of (cᵢ(m) − h) is
    /// (min cᵢ(m)) − h, also in floating point (rounding is monotone).
    fn segment_clearance_over(
        &self,
        t_lo: f64,
        t_hi: f64,
        a: &Vector2<f64>,
        b: &Vector2<f64>,
    ) -> f64 {
        self.zones
            .iter()
            .map(|z| z.segment_clearance_over(t_lo, t_hi, a, b))
            .fold(
                self.boundary.segment_clearance_over(t_lo, t_hi, a, b),
                f64::min,
            )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn v(x: f64, y: f64) -> Vector2<f64> {
        Vector2::new(x, y)
    }

    /// Independent point membership, from first principles (no clearance arithmetic).
    fn point_is_safe(region: &SafeRegion, t: f64, q: &Vector2<f64>) -> bool {
        let in_boundary = match region.boundary() {
            Boundary::Rectangle(g) => {
                q.x >= g.min().x && q.x <= g.max().x && q.y >= g.min().y && q.y <= g.max().y
            }
            Boundary::Convex(c) => {
                let vs = c.vertices();
                (0..vs.len()).all(|i| cross(&(vs[(i + 1) % vs.len()] - vs[i]), &(q - vs[i])) >= 0.0)
            }
        };
        in_boundary
            && region.zones().iter().all(|z| {
                t < z.window.start()
                    || t > z.window.end()
                    || match &z.zone {
                        ZoneGeometry::Circle(c) => (q - c.center()).norm() > c.radius(),
                        ZoneGeometry::Polygon(p) => !p.contains(q),
                    }
            })
    }

    #[test]
    fn geofence_clearance_is_the_signed_distance() {
        let g = Geofence::new(v(0.0, 0.0), v(10.0, 4.0)).unwrap();
        assert_eq!(g.clearance(0.0, &v(5.0, 1.0)), 1.0);
        assert_eq!(g.clearance(0.0, &v(9.5, 2.0)), 0.5);
        assert!((g.clearance(0.0, &v(13.0, 8.0)) + 5.0).abs() < 1e-12);
        assert!(matches!(
            Geofence::new(v(0.0, 0.0), v(0.0, 1.0)),
            Err(SafeSetError::NotPositive {
                field: "geofence width",
                ..
            })
        ));
    }

    #[test]
    fn polygon_validation_rejects_bowties_and_degenerate_input() {
        let bowtie = vec![v(0.0, 0.0), v(2.0, 1.0), v(2.0, 0.0), v(0.0, 2.0)];
        assert!(matches!(
            PolygonZone::new(bowtie),
            Err(SafeSetError::SelfIntersecting(..))
        ));
        assert!(matches!(
            PolygonZone::new(vec![v(0.0, 0.0), v(1.0, 0.0)]),
            Err(SafeSetError::TooFewVertices(2))
        ));
        assert!(matches!(
            PolygonZone::new(vec![v(0.0, 0.0), v(1.0, 0.0), v(2.0, 0.0)]),
            Err(SafeSetError::Degenerate)
        ));
        let star: Vec<_> = (0..10)
            .map(|i| {
                let a = i as f64 * std::f64::consts::TAU / 10.0;
                let r = if i % 2 == 0 { 2.0 } else { 1.0 };
                v(r * a.cos(), r * a.sin())
            })
            .collect();
        assert!(PolygonZone::new(star.clone()).is_ok());
        assert!(matches!(
            ConvexRegion::new(star),
            Err(SafeSetError::NotConvex(_))
        ));
    }

    #[test]
    fn time_window_zone_only_constrains_inside_its_window() {
        let zone = ZoneGeometry::Circle(CircularZone::new(v(5.0, 5.0), 1.0).unwrap());
        let region = SafeRegion::new(Boundary::Rectangle(
            Geofence::new(v(0.0, 0.0), v(10.0, 10.0)).unwrap(),
        ))
        .with_timed_zone(zone, TimeWindow::new(10.0, 20.0).unwrap());
        let p = v(5.0, 5.5);
        assert_eq!(region.clearance(5.0, &p), 4.5);
        assert_eq!(region.clearance(15.0, &p), -0.5);
        assert_eq!(
            region.clearance_over(0.0, 10.0, &p),
            -0.5,
            "touching the window counts"
        );
        assert_eq!(region.clearance_over(20.5, f64::INFINITY, &p), 4.5);
        assert_eq!(region.clearance_over(0.0, f64::INFINITY, &p), -0.5);
        assert!(TimeWindow::new(2.0, 1.0).is_err());
    }

    fn star_polygon() -> impl Strategy<Value = Vec<Vector2<f64>>> {
        (3usize..9, -5.0..5.0f64, -5.0..5.0f64)
            .prop_flat_map(|(n, cx, cy)| {
                (Just((cx, cy)), proptest::collection::vec(0.5..3.0f64, n))
            })
            .prop_map(|((cx, cy), radii)| {
                let n = radii.len();
                radii
                    .iter()
                    .enumerate()
                    .map(|(i, r)| {
                        let a = i as f64 * std::f64::consts::TAU / n as f64;
                        v(cx + r * a.cos(), cy + r * a.sin())
                    })
                    .collect()
            })
    }

    /// Checks a segment clearance against its floor and its oracle: it is ≥ the disc bound, and ≤
    /// `clearance_over` (exact for these shapes) at 257 points of [a, b], both endpoints exactly.
    /// When `exact`, it is also within half a sample spacing of the sampled minimum (clearances are
    /// 1-Lipschitz, so the true minimum is no further below the sampled one).
    fn check_segment_clearance<S: SafeSet + ?Sized>(
        set: &S,
        (t_lo, t_hi): (f64, f64),
        a: Vector2<f64>,
        b: Vector2<f64>,
        exact: bool,
    ) -> Result<(), TestCaseError> {
        const K: usize = 256;
        let c = set.segment_clearance_over(t_lo, t_hi, &a, &b);
        prop_assert!(!c.is_nan());
        let disc = disc_segment_clearance(set, t_lo, t_hi, &a, &b);
        prop_assert!(
            c >= disc,
            "segment clearance {c} below the disc bound {disc}"
        );
        let mut lowest = f64::INFINITY;
        for k in 0..=K {
            let q = if k == K {
                b
            } else {
                a + (b - a) * (k as f64 / K as f64)
            };
            let cq = set.clearance_over(t_lo, t_hi, &q);
            prop_assert!(c <= cq + 1e-9, "segment clearance {c} above {cq} at {q:?}");
            lowest = lowest.min(cq);
        }
        if exact {
            let gap = 0.5 * (b - a).norm() / K as f64;
            prop_assert!(
                c >= lowest - gap - 1e-9,
                "segment clearance {c} not exact: sampled minimum {lowest}"
            );
        }
        Ok(())
    }

    /// A convex polygon: vertices at increasing angles on an ellipse.
    fn ellipse_polygon() -> impl Strategy<Value = ConvexRegion> {
        (
            3usize..9,
            (-3.0..3.0f64, -3.0..3.0f64),
            (2.0..12.0f64, 2.0..12.0f64),
            0.0..std::f64::consts::TAU,
        )
            .prop_map(|(n, (cx, cy), (rx, ry), phase)| {
                let verts = (0..n)
                    .map(|i| {
                        let a = phase + i as f64 * std::f64::consts::TAU / n as f64;
                        v(cx + rx * a.cos(), cy + ry * a.sin())
                    })
                    .collect();
                ConvexRegion::new(verts).unwrap()
            })
    }

    fn point() -> impl Strategy<Value = Vector2<f64>> {
        (-15.0..15.0f64, -15.0..15.0f64).prop_map(|(x, y)| v(x, y))
    }

    /// [t_lo, t_hi] with t_hi sometimes +∞ (the rest phase's interval).
    fn interval() -> impl Strategy<Value = (f64, f64)> {
        (0.0..30.0f64, 0.0..10.0f64, any::<bool>())
            .prop_map(|(t, dt, open)| (t, if open { f64::INFINITY } else { t + dt }))
    }

    /// A long step along a wall 10 m away (75 m, 15 m/s for 5 s): its tube clearance is 10 m, where
    /// the disc bound says −27.5 m.
    #[test]
    fn a_long_step_along_a_wall_keeps_its_distance_to_the_wall() {
        let (a, b) = (v(100.0, 10.0), v(175.0, 10.0));
        let g = Geofence::new(v(0.0, 0.0), v(1000.0, 1000.0)).unwrap();
        let c = ConvexRegion::rectangle(v(0.0, 0.0), v(1000.0, 1000.0)).unwrap();
        assert_eq!(g.segment_clearance_over(0.0, 5.0, &a, &b), 10.0);
        assert_eq!(disc_segment_clearance(&g, 0.0, 5.0, &a, &b), -27.5);
        assert_eq!(c.segment_clearance_over(0.0, 5.0, &a, &b), 10.0);
        // A square zone 4 m above the step and a circle 6 m below it, seen through a region.
        let square = vec![
            v(130.0, 14.0),
            v(140.0, 14.0),
            v(140.0, 24.0),
            v(130.0, 24.0),
        ];
        let region = SafeRegion::new(Boundary::Rectangle(
            Geofence::new(v(0.0, -100.0), v(1000.0, 1000.0)).unwrap(),
        ))
        .with_zone(ZoneGeometry::Polygon(PolygonZone::new(square).unwrap()))
        .with_timed_zone(
            ZoneGeometry::Circle(CircularZone::new(v(150.0, 2.0), 2.0).unwrap()),
            TimeWindow::new(3.0, 4.0).unwrap(),
        );
        assert!((region.segment_clearance_over(0.0, 5.0, &a, &b) - 4.0).abs() < 1e-12);
        assert!(region.segment_clearance_over(10.0, 15.0, &a, &b) == 4.0);
        let shifted = (a + v(0.0, -1.5), b + v(0.0, -1.5));
        let c = region.segment_clearance_over(0.0, 5.0, &shifted.0, &shifted.1);
        assert!((c - 4.5).abs() < 1e-12, "{c}");
        // Through the square: negative, never above the deepest point's clearance (−5 m).
        let across = (v(135.0, 0.0), v(135.0, 40.0));
        assert!(region.segment_clearance_over(0.0, 5.0, &across.0, &across.1) <= -5.0);
    }

    /// A set that only answers point queries gets the disc bound, which is sound for any set.
    #[test]
    fn sets_without_a_segment_clearance_get_the_disc_bound() {
        struct LowerHalfPlane;
        impl SafeSet for LowerHalfPlane {
            fn clearance_over(&self, _: f64, _: f64, p: &Vector2<f64>) -> f64 {
                -p.y
            }
        }
        let (a, b) = (v(0.0, -10.0), v(6.0, -2.0));
        assert_eq!(
            LowerHalfPlane.segment_clearance_over(0.0, 1.0, &a, &b),
            6.0 - 5.0
        );
        assert_eq!(
            <&LowerHalfPlane as SafeSet>::segment_clearance_over(
                &&LowerHalfPlane,
                0.0,
                1.0,
                &a,
                &b
            ),
            1.0
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

        #[test]
        fn geofence_and_convex_segment_clearances_are_exact(
            lo in point(), size in (1.0..20.0f64, 1.0..20.0f64), region in ellipse_polygon(),
            a in point(), b in point(), span in interval()
        ) {
            let g = Geofence::new(lo, lo + v(size.0, size.1)).unwrap();
            check_segment_clearance(&g, span, a, b, true)?;
            check_segment_clearance(&region, span, a, b, true)?;
            check_segment_clearance(&Boundary::Convex(region), span, a, b, true)?;
            check_segment_clearance(&Boundary::Rectangle(g), span, a, b, true)?;
        }

        #[test]
        fn circle_segment_clearance_is_exact(
            center in point(), radius in 0.3..6.0f64, a in point(), b in point(), span in interval()
        ) {
            let z = CircularZone::new(center, radius).unwrap();
            check_segment_clearance(&z, span, a, b, true)?;
            check_segment_clearance(&ZoneGeometry::Circle(z), span, a, b, true)?;
        }

        #[test]
        fn polygon_segment_clearance_is_sound_and_exact_when_disjoint(
            verts in star_polygon(), a in point(), b in point(), span in interval()
        ) {
            let z = PolygonZone::new(verts).unwrap();
            // Exact when every sample is further out than the sampling resolution, which by
            // 1-Lipschitz continuity means the segment misses the polygon.
            let gap = 0.5 * (b - a).norm() / 256.0;
            let lowest = (0..=256)
                .map(|k| z.clearance(0.0, &(a + (b - a) * (k as f64 / 256.0))))
                .fold(f64::INFINITY, f64::min);
            check_segment_clearance(&z, span, a, b, lowest > gap)?;
            check_segment_clearance(&ZoneGeometry::Polygon(z), span, a, b, lowest > gap)?;
        }

        #[test]
        fn timed_and_composite_segment_clearances_are_sound(
            verts in star_polygon(), boundary in ellipse_polygon(), rect in any::<bool>(),
            center in point(), radius in 0.3..4.0f64, start in 0.0..30.0f64, len in 0.0..10.0f64,
            a in point(), b in point(), span in interval()
        ) {
            let window = TimeWindow::new(start, start + len).unwrap();
            let circle = Timed {
                zone: ZoneGeometry::Circle(CircularZone::new(center, radius).unwrap()),
                window,
            };
            check_segment_clearance(&circle, span, a, b, true)?;
            let boundary = if rect {
                Boundary::Rectangle(Geofence::new(v(-12.0, -9.0), v(11.0, 13.0)).unwrap())
            } else {
                Boundary::Convex(boundary)
            };
            let region = SafeRegion::new(boundary)
                .with_zone(ZoneGeometry::Polygon(PolygonZone::new(verts.clone()).unwrap()))
                .with_timed_zone(circle.zone.clone(), window);
            let polygon = Timed {
                zone: ZoneGeometry::Polygon(PolygonZone::new(verts).unwrap()),
                window,
            };
            // Exact when the segment misses the polygon, the one part whose bound is not.
            let gap = 0.5 * (b - a).norm() / 256.0;
            let misses = (0..=256)
                .map(|k| polygon.zone.clearance(0.0, &(a + (b - a) * (k as f64 / 256.0))))
                .all(|c| c > gap);
            check_segment_clearance(&polygon, span, a, b, misses)?;
            check_segment_clearance(&region, span, a, b, misses)?;
            check_segment_clearance(&&region, span, a, b, misses)?;
        }
    }

    proptest! {
        #[test]
        fn polygon_clearance_matches_brute_force_boundary_distance(
            verts in star_polygon(), px in -10.0..10.0f64, py in -10.0..10.0f64
        ) {
            let poly = PolygonZone::new(verts.clone()).unwrap();
            let p = v(px, py);
            // Oracle: dense sampling of the boundary.
            let n = verts.len();
            let mut best = f64::INFINITY;
            for i in 0..n {
                let (a, b) = (verts[i], verts[(i + 1) % n]);
                for s in 0..=2000 {
                    let q = a + (b - a) * (s as f64 / 2000.0);
                    best = best.min((p - q).norm());
                }
            }
            let c = poly.clearance(0.0, &p);
            prop_assert!((c.abs() - best).abs() < 3e-3 * 1.0 + 1e-9, "{c} vs {best}");
            prop_assert_eq!(c < 0.0, poly.contains(&p));
        }

        #[test]
        fn a_disc_within_the_clearance_is_entirely_safe(
            verts in star_polygon(), cx in -8.0..8.0f64, cy in -8.0..8.0f64, cr in 0.3..2.0f64,
            px in -10.0..10.0f64, py in -10.0..10.0f64, t in 0.0..30.0f64,
            angles in proptest::collection::vec((0.0..std::f64::consts::TAU, 0.0..1.0f64), 32)
        ) {
            let region = SafeRegion::new(Boundary::Rectangle(
                Geofence::new(v(-10.0, -10.0), v(10.0, 10.0)).unwrap(),
            ))
            .with_zone(ZoneGeometry::Polygon(PolygonZone::new(verts).unwrap()))
            .with_timed_zone(
                ZoneGeometry::Circle(CircularZone::new(v(cx, cy), cr).unwrap()),
                TimeWindow::new(10.0, 20.0).unwrap(),
            );
            let p = v(px, py);
            let c = region.clearance(t, &p);
            if c > 0.0 {
                for (a, s) in &angles {
                    let q = p + v(a.cos(), a.sin()) * (c * s.sqrt() * 0.999_999);
                    prop_assert!(point_is_safe(&region, t, &q), "point {q:?} in disc {c} unsafe");
                }
            } else {
                // A non-positive clearance means p itself may be unsafe; it must not be safe with
                // room to spare (these sets' clearances are exact signed distances).
                prop_assert!(c > -1e-9 || !point_is_safe(&region, t, &p));
            }
        }

        #[test]
        fn convex_rectangle_and_geofence_agree_inside(
            px in 0.0..10.0f64, py in 0.0..4.0f64
        ) {
            let g = Geofence::new(v(0.0, 0.0), v(10.0, 4.0)).unwrap();
            let c = ConvexRegion::rectangle(v(0.0, 0.0), v(10.0, 4.0)).unwrap();
            let p = v(px, py);
            prop_assert!((g.clearance(0.0, &p) - c.clearance(0.0, &p)).abs() < 1e-12);
        }
    }
}
