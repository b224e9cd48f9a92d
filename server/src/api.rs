//! The wire types of the HTTP API (server/docs/api.md), built without the HTTP stack so that an agent
//! process links exactly the shapes the server speaks (`default-features = false`).
//!
//! Invariants:
//! - plain data with serde and `utoipa::ToSchema` only: no I/O, no locks, no clocks;
//! - validated model types are reused, not copied: a mission's domain is a [`DomainSpec`], its field
//!   model a [`FieldModel`], a committed trajectory a [`Plan`] (validated when it is deserialised);
//! - every refusal names the JSON path of the offending field ([`FieldError`]).
//!
//! The schemas of the model types that live in other modules are given here, by the `*Wire` mirror
//! types at the end, and a test checks that each mirror lists exactly the keys the type serialises.

use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use crate::error::ModelError;
use crate::mission::plan::Plan;
use crate::model::estimator::{Assimilation, FieldModel};
use crate::model::grid::{Domain, DomainSpec, Grid};

/// The largest number of field components a mission may have.
pub const MAX_COMPONENTS: usize = 16;
/// The longest lockstep deadline (s).
pub const MAX_DEADLINE_S: f64 = 3600.0;
/// The most steps a mission may last.
pub const MAX_STEPS: f64 = 1e8;

/// The body of every error response: what was wrong and, for a refused input, the JSON path of the
/// field (`model.temporal.lengthscale_s`, `readings[3].time`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct ErrorBody {
    pub error: String,
    pub field: Option<String>,
}

/// A refused input: the JSON path of the field and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {message}")]
pub struct FieldError {
    pub field: String,
    pub message: String,
}

impl FieldError {
    pub fn new(field: impl Into<String>, message: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            message: message.into(),
        }
    }

    /// A model error found while checking the part of a request at `path`: the model names its own
    /// field (`temporal_kernel.lengthscale_s`); its last segment is appended to `path` unless `path`
    /// already ends with it.
    pub fn model(path: &str, e: &ModelError) -> Self {
        let field = e.field();
        let leaf = field.rsplit('.').next().unwrap_or(field);
        let full = if path.is_empty() {
            leaf.to_string()
        } else if path.rsplit('.').next() == Some(leaf) || leaf.contains(' ') || leaf.is_empty() {
            path.to_string()
        } else {
            format!("{path}.{leaf}")
        };
        Self::new(full, e.to_string())
    }
}

type Check = Result<(), FieldError>;

fn finite(field: &str, v: f64) -> Check {
    if v.is_finite() {
        Ok(())
    } else {
        Err(FieldError::new(field, format!("must be finite, got {v}")))
    }
}

/// [`crate::error::positive`] for a field named by its JSON path (not a `&'static str`): a value
/// that is not finite is refused by [`finite`] first, with its message.
fn positive(field: &str, v: f64) -> Check {
    finite(field, v)?;
    crate::error::positive("", v)
        .map(drop)
        .map_err(|_| FieldError::new(field, format!("must be > 0, got {v}")))
}

fn unit(field: &str, v: f64) -> Check {
    finite(field, v)?;
    if (0.0..=1.0).contains(&v) {
        Ok(())
    } else {
        Err(FieldError::new(
            field,
            format!("must be in [0, 1], got {v}"),
        ))
    }
}

fn text(field: &str, s: &str, max: usize, allow_empty: bool) -> Check {
    if !allow_empty && s.trim().is_empty() {
        return Err(FieldError::new(field, "must not be empty"));
    }
    if s.chars().count() > max {
        return Err(FieldError::new(
            field,
            format!("longer than {max} characters"),
        ));
    }
    if s.chars().any(char::is_control) {
        return Err(FieldError::new(field, "contains control characters"));
    }
    Ok(())
}

fn inside(field: &str, domain: &Domain, p: [f64; 2]) -> Check {
    domain
        .check("position", p)
        .map(|_| ())
        .map_err(|e| FieldError::new(field, e.to_string()))
}

// ---------------------------------------------------------------------------------------------
// Missions
// ---------------------------------------------------------------------------------------------

/// Where the mission's local frame sits on Earth (its origin (x0, y0)).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GeoReference {
    pub lat_deg: f64,
    pub lon_deg: f64,
}

/// The estimation grid's spacing (m): the coarsest regular grid with at most this spacing.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct GridSpacing {
    pub dx_m: f64,
    pub dy_m: f64,
}

/// A rectangle of the domain with its own target clarity.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetRegion {
    pub x0_m: f64,
    pub y0_m: f64,
    pub width_m: f64,
    pub height_m: f64,
    /// Target clarity in [0, 1].
    pub target: f64,
}

impl TargetRegion {
    fn contains(&self, p: [f64; 2]) -> bool {
        p[0] >= self.x0_m
            && p[0] <= self.x0_m + self.width_m
            && p[1] >= self.y0_m
            && p[1] <= self.y0_m + self.height_m
    }
}

/// The target clarity map: `default` everywhere, overridden by each region in turn (later ones
/// win) at the grid cells whose centre lies in it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TargetSpec {
    pub default: f64,
    #[serde(default)]
    pub regions: Vec<TargetRegion>,
}

/// A no-fly zone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case", try_from = "NoFlyZoneFields")]
pub enum NoFlyZone {
    Circle { center: [f64; 2], radius_m: f64 },
    Polygon { vertices: Vec<[f64; 2]> },
}

// An internally tagged enum is read by buffering its content, which loses the JSON path of an
// error inside it; the tagged enums of a request are read as one flat struct of every variant's
// fields instead (errors at their paths), then checked against the variant their tag names.

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum NoFlyKind {
    Circle,
    Polygon,
}

/// How a [`NoFlyZone`] is read.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct NoFlyZoneFields {
    kind: NoFlyKind,
    #[serde(default)]
    center: Option<[f64; 2]>,
    #[serde(default)]
    radius_m: Option<f64>,
    #[serde(default)]
    vertices: Option<Vec<[f64; 2]>>,
}

/// A variant's field (messages as serde's, so the error names the field's path).
fn required<T>(name: &str, v: Option<T>) -> Result<T, String> {
    v.ok_or_else(|| format!("missing field `{name}`"))
}

/// Refuses the first field of another variant that is present.
fn foreign(kind: &str, present: &[(&str, bool)]) -> Result<(), String> {
    match present.iter().find(|(_, p)| *p) {
        Some((name, _)) => Err(format!("unknown field `{name}` for kind `{kind}`")),
        None => Ok(()),
    }
}

impl TryFrom<NoFlyZoneFields> for NoFlyZone {
    type Error = String;
    fn try_from(f: NoFlyZoneFields) -> Result<Self, String> {
        match f.kind {
            NoFlyKind::Circle => {
                foreign("circle", &[("vertices", f.vertices.is_some())])?;
                Ok(NoFlyZone::Circle {
                    center: required("center", f.center)?,
                    radius_m: required("radius_m", f.radius_m)?,
                })
            }
            NoFlyKind::Polygon => {
                foreign(
                    "polygon",
                    &[
                        ("center", f.center.is_some()),
                        ("radius_m", f.radius_m.is_some()),
                    ],
                )?;
                Ok(NoFlyZone::Polygon {
                    vertices: required("vertices", f.vertices)?,
                })
            }
        }
    }
}

impl NoFlyZone {
    /// Whether `p` is inside the zone (closed for circles; even-odd rule for polygons).
    pub fn contains(&self, p: [f64; 2]) -> bool {
        match self {
            NoFlyZone::Circle { center, radius_m } => {
                (p[0] - center[0]).hypot(p[1] - center[1]) <= *radius_m
            }
            NoFlyZone::Polygon { vertices } => {
                let mut inside = false;
                let n = vertices.len();
                for i in 0..n {
                    let (a, b) = (vertices[i], vertices[(i + n - 1) % n]);
                    if (a[1] > p[1]) != (b[1] > p[1])
                        && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0]
                    {
                        inside = !inside;
                    }
                }
                inside
            }
        }
    }
}

/// The fleet's safety constraints: the domain is the geofence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SafetySpec {
    #[serde(default)]
    pub no_fly: Vec<NoFlyZone>,
    /// Minimum distance between agents (m), ≥ 0.
    pub separation_m: f64,
    /// Where agents start "from base" and return to (m).
    pub base: [f64; 2],
}

/// How a dataset is laid onto the mission (see `clarity_sim::scenario::DataPlacement`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Placement {
    pub spatial_scale: f64,
    pub time_scale: f64,
    pub start_s: f64,
    pub centre_fraction: [f64; 2],
}

/// The world of a simulated mission. Opaque to the server, which only keeps it: agents read it back
/// to build the same world. Its presence makes the mission "simulated" (agents post the truth).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SimulationSource {
    /// `demo`, `thesis` or a dataset path.
    pub scenario: String,
    pub seed: u64,
    #[serde(default)]
    pub placement: Option<Placement>,
}

/// How the mission's clock advances.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(tag = "mode", rename_all = "snake_case", try_from = "ClockFields")]
pub enum ClockSpec {
    /// Step k+1 is computed when every live agent has reported it, or `deadline_s` (wall time)
    /// after the phase began, when the silent agents are marked lost.
    Lockstep { deadline_s: f64 },
    /// Step k at wall time t_k after the start.
    Realtime,
    /// Step k at wall time t_k / factor after the start.
    Accelerated { factor: f64 },
}

#[derive(Deserialize)]
#[serde(rename_all = "snake_case")]
enum ClockMode {
    Lockstep,
    Realtime,
    Accelerated,
}

/// How a [`ClockSpec`] is read (see [`NoFlyZoneFields`]).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ClockFields {
    mode: ClockMode,
    #[serde(default)]
    deadline_s: Option<f64>,
    #[serde(default)]
    factor: Option<f64>,
}

impl TryFrom<ClockFields> for ClockSpec {
    type Error = String;
    fn try_from(f: ClockFields) -> Result<Self, String> {
        let (deadline, factor) = (f.deadline_s.is_some(), f.factor.is_some());
        match f.mode {
            ClockMode::Lockstep => {
                foreign("lockstep", &[("factor", factor)])?;
                Ok(ClockSpec::Lockstep {
                    deadline_s: required("deadline_s", f.deadline_s)?,
                })
            }
            ClockMode::Realtime => {
                foreign("realtime", &[("deadline_s", deadline), ("factor", factor)])?;
                Ok(ClockSpec::Realtime)
            }
            ClockMode::Accelerated => {
                foreign("accelerated", &[("deadline_s", deadline)])?;
                Ok(ClockSpec::Accelerated {
                    factor: required("factor", f.factor)?,
                })
            }
        }
    }
}

impl ClockSpec {
    /// Mission seconds per wall second, for the timed clocks.
    pub fn factor(&self) -> Option<f64> {
        match self {
            ClockSpec::Lockstep { .. } => None,
            ClockSpec::Realtime => Some(1.0),
            ClockSpec::Accelerated { factor } => Some(*factor),
        }
    }
}

/// Everything a mission is made of (`POST /api/missions`).
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MissionSpec {
    pub name: String,
    pub domain: DomainSpec,
    #[serde(default)]
    pub geo: Option<GeoReference>,
    pub grid: GridSpacing,
    pub model: FieldModel,
    /// ΔT (s): the step, and the agents' sampling period.
    pub sample_period_s: f64,
    pub target: TargetSpec,
    pub safety: SafetySpec,
    #[serde(default)]
    pub source: Option<SimulationSource>,
    pub clock: ClockSpec,
    /// Mission length (s), a whole number of steps; none: until deleted.
    #[serde(default)]
    pub duration_s: Option<f64>,
    /// How readings off the grid are assimilated (default `conservative`): `exact` (every measured
    /// position joins the filter, the exact batch GP; its memory grows with the positions measured,
    /// so the mission's memory budget may refuse steps later in the mission), `conservative` (never
    /// less variance than the exact posterior) or `white` (kriging residuals taken as white in time:
    /// over-confident off the grid, kept for comparison).
    #[serde(default)]
    #[schema(default = "conservative")]
    pub assimilation: Assimilation,
}

impl MissionSpec {
    /// Checks every field but the memory budget (see [`MissionSpec::grid`]); returns the domain.
    pub fn validate(&self) -> Result<Domain, FieldError> {
        text("name", &self.name, 200, false)?;
        let domain = Domain::try_from(self.domain).map_err(|e| FieldError::model("domain", &e))?;
        if let Some(g) = &self.geo {
            finite("geo.lat_deg", g.lat_deg)?;
            finite("geo.lon_deg", g.lon_deg)?;
            if !(-90.0..=90.0).contains(&g.lat_deg) {
                return Err(FieldError::new("geo.lat_deg", "must be in [-90, 90]"));
            }
            if !(-180.0..=180.0).contains(&g.lon_deg) {
                return Err(FieldError::new("geo.lon_deg", "must be in [-180, 180]"));
            }
        }
        positive("grid.dx_m", self.grid.dx_m)?;
        positive("grid.dy_m", self.grid.dy_m)?;
        if self.model.components == 0 {
            return Err(FieldError::new("model.components", "must be >= 1"));
        }
        self.model
            .validate()
            .map_err(|e| FieldError::model("model", &e))?;
        if self.model.components > MAX_COMPONENTS {
            return Err(FieldError::new(
                "model.components",
                format!("at most {MAX_COMPONENTS}, got {}", self.model.components),
            ));
        }
        positive("sample_period_s", self.sample_period_s)?;
        if self.sample_period_s > 86_400.0 {
            return Err(FieldError::new(
                "sample_period_s",
                "at most one day (86400 s)",
            ));
        }
        self.model
            .sensing(self.sample_period_s)
            .map_err(|e| FieldError::model("model", &e))?;
        unit("target.default", self.target.default)?;
        if self.target.regions.len() > 1000 {
            return Err(FieldError::new("target.regions", "at most 1000 regions"));
        }
        let [dx0, dy0] = domain.origin();
        let [dw, dh] = domain.size();
        for (i, r) in self.target.regions.iter().enumerate() {
            let f = |name: &str| format!("target.regions[{i}].{name}");
            finite(&f("x0_m"), r.x0_m)?;
            finite(&f("y0_m"), r.y0_m)?;
            positive(&f("width_m"), r.width_m)?;
            positive(&f("height_m"), r.height_m)?;
            unit(&f("target"), r.target)?;
            let overlaps = r.x0_m < dx0 + dw
                && r.x0_m + r.width_m > dx0
                && r.y0_m < dy0 + dh
                && r.y0_m + r.height_m > dy0;
            if !overlaps {
                return Err(FieldError::new(
                    format!("target.regions[{i}]"),
                    "does not overlap the domain",
                ));
            }
        }
        let s = &self.safety;
        if s.no_fly.len() > 1000 {
            return Err(FieldError::new("safety.no_fly", "at most 1000 zones"));
        }
        for (i, z) in s.no_fly.iter().enumerate() {
            match z {
                NoFlyZone::Circle { center, radius_m } => {
                    inside(&format!("safety.no_fly[{i}].center"), &domain, *center)?;
                    positive(&format!("safety.no_fly[{i}].radius_m"), *radius_m)?;
                }
                NoFlyZone::Polygon { vertices } => {
                    let field = format!("safety.no_fly[{i}].vertices");
                    if !(3..=10_000).contains(&vertices.len()) {
                        return Err(FieldError::new(field, "needs 3 to 10000 vertices"));
                    }
                    for (j, v) in vertices.iter().enumerate() {
                        inside(&format!("{field}[{j}]"), &domain, *v)?;
                    }
                }
            }
        }
        finite("safety.separation_m", s.separation_m)?;
        if s.separation_m < 0.0 {
            return Err(FieldError::new("safety.separation_m", "must be >= 0"));
        }
        inside("safety.base", &domain, s.base)?;
        if let Some(i) = s.no_fly.iter().position(|z| z.contains(s.base)) {
            return Err(FieldError::new(
                "safety.base",
                format!("lies in no-fly zone {i}"),
            ));
        }
        if let Some(src) = &self.source {
            text("source.scenario", &src.scenario, 4096, false)?;
            if let Some(p) = &src.placement {
                positive("source.placement.spatial_scale", p.spatial_scale)?;
                positive("source.placement.time_scale", p.time_scale)?;
                finite("source.placement.start_s", p.start_s)?;
                unit("source.placement.centre_fraction[0]", p.centre_fraction[0])?;
                unit("source.placement.centre_fraction[1]", p.centre_fraction[1])?;
            }
        }
        match self.clock {
            ClockSpec::Lockstep { deadline_s } => {
                positive("clock.deadline_s", deadline_s)?;
                if deadline_s > MAX_DEADLINE_S {
                    return Err(FieldError::new(
                        "clock.deadline_s",
                        format!("at most {MAX_DEADLINE_S} s"),
                    ));
                }
            }
            ClockSpec::Realtime => {}
            ClockSpec::Accelerated { factor } => {
                positive("clock.factor", factor)?;
                if self.sample_period_s / factor < 1e-3 {
                    return Err(FieldError::new(
                        "clock.factor",
                        "a step would last under 1 ms of wall time",
                    ));
                }
            }
        }
        if let Some(d) = self.duration_s {
            positive("duration_s", d)?;
            let steps = d / self.sample_period_s;
            if (steps - steps.round()).abs() > 1e-9 * steps.max(1.0) || steps.round() < 1.0 {
                return Err(FieldError::new(
                    "duration_s",
                    format!(
                        "must be a positive whole number of steps of {} s, got {d}",
                        self.sample_period_s
                    ),
                ));
            }
            if steps > MAX_STEPS {
                return Err(FieldError::new("duration_s", "more than 1e8 steps"));
            }
        }
        Ok(domain)
    }

    /// The number of steps of the mission, if it has a duration (validated spec).
    pub fn steps(&self) -> Option<u64> {
        self.duration_s
            .map(|d| (d / self.sample_period_s).round() as u64)
    }

    /// The estimation grid, refusing (field `grid`, with the bytes needed) any grid whose filter
    /// (with its kept copies, [`crate::mission::lag::filter_bytes`]) would exceed `budget` bytes, before the
    /// grid is allocated. Call after [`MissionSpec::validate`].
    pub fn grid(&self, budget: u64) -> Result<Grid, FieldError> {
        let domain = Domain::try_from(self.domain).map_err(|e| FieldError::model("domain", &e))?;
        let [w, h] = domain.size();
        // The cell counts of `Grid::regular`.
        let cells = |len: f64, step: f64| ((len / step) * (1.0 - 1e-12)).ceil().max(1.0);
        let points = cells(w, self.grid.dx_m) * cells(h, self.grid.dy_m);
        let states = self.model.temporal.order();
        let n = points * states as f64;
        let copies = crate::mission::lag::FILTER_COPIES;
        let bytes = n * n * 8.0 * copies as f64;
        if bytes > budget as f64 {
            // Exact in u128 while 8 c n² fits it; past that (n ≥ 2^61) to three digits.
            let message = if n < 2f64.powi(61) {
                let n = n as u128;
                let e = ModelError::OverMemoryBudget {
                    points: points as u128,
                    states,
                    bytes_needed: crate::mission::lag::filter_bytes(n),
                    budget,
                };
                format!(
                    "{e} (the filter and the {} copies kept for late readings)",
                    copies - 1
                )
            } else {
                format!(
                    "a grid of {points:.2e} points with {states} temporal states each needs \
                     {bytes:.2e} bytes of covariance, over the memory budget of {budget} bytes"
                )
            };
            return Err(FieldError::new("grid", message));
        }
        Grid::regular(domain, self.grid.dx_m, self.grid.dy_m)
            .map_err(|e| FieldError::model("grid", &e))
    }

    /// The target clarity of every cell of `grid`.
    pub fn target_map(&self, grid: &Grid) -> Vec<f64> {
        grid.points()
            .iter()
            .map(|p| {
                self.target
                    .regions
                    .iter()
                    .rev()
                    .find(|r| r.contains(*p))
                    .map_or(self.target.default, |r| r.target)
            })
            .collect()
    }

    /// Whether agents simulate the world (and post the truth).
    pub fn is_simulated(&self) -> bool {
        self.source.is_some()
    }
}

/// A mission's life.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MissionStatus {
    Running,
    Paused,
    Finished,
}

/// What a lockstep mission waits for now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Step `step` is ready; proposals for it are collected.
    Proposing,
    /// Step `step`'s proposals were arbitrated; readings of (t_step, t_step+1] are collected.
    Measuring,
    /// The readings of step `step` + 1 are being assimilated.
    Assimilating,
}

/// A mission as the API shows it.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct MissionView {
    pub id: u64,
    pub spec: MissionSpec,
    pub status: MissionStatus,
    /// The latest ready step and its time t_step = step · ΔT.
    pub step: u64,
    pub time_s: f64,
    pub phase: Phase,
    pub agents: Vec<AgentSummary>,
    /// Why the mission stopped, if it stopped on an error.
    pub error: Option<String>,
    /// Its targets against what its drones can hold, with warnings (math.md §4).
    pub feasibility: FeasibilityReport,
    /// Steps whose update the filter refused (covariance no longer positive definite, `exact` over
    /// the memory budget): each closed on the last good state and the mission went on.
    pub steps_refused: u64,
    /// The latest such refusal.
    pub last_refusal: Option<StepRefusal>,
    /// Readings remembered whole for idempotency (the pending ones and those of the last 16
    /// closed steps; server/docs/api.md "Measurements").
    #[serde(default)]
    pub remembered_readings: u64,
    /// Intervals of sequences remembered for the older readings (one per agent that numbers its
    /// readings contiguously; at most 64 per agent).
    #[serde(default)]
    pub remembered_intervals: u64,
}

/// A step whose update the filter refused: its readings from the refused time on were not
/// assimilated, and the filter kept its last good state (predicted to the step time when it could).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepRefusal {
    pub step: u64,
    /// The filter's error.
    pub message: String,
}

/// One target of the mission against what a dwelling drone can hold.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct TargetCheck {
    /// The spec's JSON path of the target: `target.default` or `target.regions[i].target`.
    pub field: String,
    pub target: f64,
    /// Grid cells whose target it is (later regions override earlier ones; a region may have none).
    pub cells: usize,
    /// Seconds one drone dwelling at a point takes from the prior to the target (0 at or below
    /// the prior); null when the target is at or above the hold limit.
    pub dwell_time_from_prior_s: Option<f64>,
    /// The target is at or above q∞: no single drone reaches it, however long it stays.
    pub unreachable_by_one_drone: bool,
    /// The fewest drones that reach it sensing the point all at once (ρ = 1 for each: a lower
    /// bound, the separation keeps them apart); 0 at or below the prior, null at clarity 1.
    pub drones_at_point_needed: Option<u64>,
}

/// The fleet bound for one fleet size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetRow {
    pub agents: u64,
    /// NΓ/M (1/s): the fleet's sensing spread evenly over the grid.
    pub mean_sensing_per_s: f64,
    /// q_ss(NΓ/M): no fleet of this size holds a higher mean clarity over the grid.
    pub mean_clarity_bound: f64,
    /// The largest fraction of cells that can be at or above their target at once under that
    /// mean (every cell stays at or above the prior).
    pub fraction_at_target_bound: f64,
    /// The bound is at or above the mean target.
    pub mean_target_holdable: bool,
}

/// Something about the targets a user should know before launch.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FeasibilityWarning {
    /// The spec's JSON path it is about (`target.regions[0].target`, `target`,
    /// `model.temporal.kind`).
    pub field: String,
    pub message: String,
}

/// What the mission's targets ask against what its drones can hold (math.md §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FeasibilityReport {
    /// 1/(1 + σ²): every point starts here and decays back to it.
    pub prior_clarity: f64,
    /// S₀ = 1/(ΔT σ_m²) (1/s): the sensing rate of a drone dwelling at a point.
    pub dwell_sensing_per_s: f64,
    /// q∞(S₀): the highest clarity one dwelling drone can hold; null without the closed form
    /// (a temporal kernel smoother than Matérn-1/2), when nothing below is checked.
    pub hold_limit: Option<f64>,
    /// M: grid cells.
    pub grid_points: usize,
    /// The target map's mean over the grid.
    pub mean_target: f64,
    /// Γ (1/s): the largest total sensing rate one drone spreads over the grid.
    pub per_agent_sensing_per_s: f64,
    /// `target.default` first, then each region in order.
    pub targets: Vec<TargetCheck>,
    /// N = 1..=10, and the least N that could hold the mean target if that is more (up to the
    /// 256 agents a mission takes).
    pub fleet: Vec<FleetRow>,
    /// The fewest drones whose bound reaches the mean target: fewer can never hold it (a
    /// necessary count, not a sufficient one); 0 if the prior already does, null if no number
    /// can (a mean target of 1).
    pub min_agents: Option<u64>,
    /// Targets beyond reach and anything else to fix; empty when every check passes.
    pub warnings: Vec<FeasibilityWarning>,
}

impl FeasibilityReport {
    /// The warning about `field`, if any.
    pub fn warning(&self, field: &str) -> Option<&FeasibilityWarning> {
        self.warnings.iter().find(|w| w.field == field)
    }
}

// ---------------------------------------------------------------------------------------------
// Agents
// ---------------------------------------------------------------------------------------------

/// An agent's state in its mission.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum AgentStatus {
    Active,
    /// Missed a lockstep deadline (or went silent): no longer waited for; its plan stays reserved.
    Lost,
    Finished,
}

/// `POST /api/missions/{id}/agents`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct RegisterAgent {
    #[serde(default)]
    pub name: Option<String>,
}

/// A registered agent's identity: its index (registration order) and its token, scoped to this
/// mission and this agent. The token is shown only here.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentCredentials {
    pub agent: u32,
    pub token: String,
    /// The first step the agent takes part in (it proposes for it).
    pub first_step: u64,
}

/// `POST .../agents/{agent}/rejoin`: the step from which the agent is waited for again.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct Rejoined {
    pub agent: u32,
    pub first_step: u64,
}

/// What an agent reports about itself (`POST .../heartbeat`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Telemetry {
    pub time_s: f64,
    pub position: [f64; 2],
    pub velocity: [f64; 2],
    /// State of charge in [0, 1].
    pub battery: f64,
    /// The last nominal plan's positions.
    #[serde(default)]
    pub nominal: Vec<[f64; 2]>,
    pub controller: String,
    pub commits: u64,
    pub holds: u64,
    /// Mission time T_S at which the committed trajectory switches from the nominal to the backup.
    #[serde(default)]
    pub switch_time_s: Option<f64>,
}

/// The most nominal positions a heartbeat may carry.
pub const MAX_NOMINAL: usize = 10_000;

impl Telemetry {
    pub fn validate(&self) -> Check {
        finite("time_s", self.time_s)?;
        finite("position[0]", self.position[0])?;
        finite("position[1]", self.position[1])?;
        finite("velocity[0]", self.velocity[0])?;
        finite("velocity[1]", self.velocity[1])?;
        unit("battery", self.battery)?;
        if self.nominal.len() > MAX_NOMINAL {
            return Err(FieldError::new(
                "nominal",
                format!("at most {MAX_NOMINAL} positions"),
            ));
        }
        for (i, p) in self.nominal.iter().enumerate() {
            finite(&format!("nominal[{i}][0]"), p[0])?;
            finite(&format!("nominal[{i}][1]"), p[1])?;
        }
        if let Some(t) = self.switch_time_s {
            finite("switch_time_s", t)?;
        }
        text("controller", &self.controller, 64, true)
    }
}

/// One agent in a [`MissionView`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentSummary {
    pub agent: u32,
    pub name: Option<String>,
    pub status: AgentStatus,
    /// The first step the agent takes part in (after registering or rejoining).
    pub first_step: u64,
}

/// One agent in `GET .../agents`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentView {
    pub agent: u32,
    pub name: Option<String>,
    pub status: AgentStatus,
    pub first_step: u64,
    pub telemetry: Option<Telemetry>,
    /// The agent's committed plan as the arbiter holds it.
    pub plan: Option<Plan>,
    /// The positions of its last (at most 200) accepted readings, oldest first.
    pub trail: Vec<[f64; 2]>,
    pub readings: u64,
    pub commits: u64,
    pub refusals: u64,
    pub holds: u64,
    /// Readings of this agent the server refused (every reading of a refused batch: invalid, too
    /// late, past a limit), over the mission (journaled with the next step close, so a restart
    /// keeps them).
    #[serde(default)]
    pub readings_refused: u64,
    /// Of those, the ones that arrived after their step had closed (too late).
    #[serde(default)]
    pub readings_late: u64,
}

// ---------------------------------------------------------------------------------------------
// Measurements, steps, proposals, truth
// ---------------------------------------------------------------------------------------------

/// One reading in a [`MeasurementBatch`]: the batch names the agent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct ReadingIn {
    /// If present, must be the batch's agent (so a `mission::Reading` can be sent as it is).
    #[serde(default)]
    pub agent: Option<u32>,
    /// Per-agent sequence number: (agent, sequence) identifies the reading.
    pub sequence: u64,
    /// Mission time (s).
    pub time: f64,
    pub position: [f64; 2],
    /// One value per field component.
    pub values: Vec<f64>,
}

/// `POST /api/missions/{id}/measurements`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MeasurementBatch {
    pub agent: u32,
    /// Lockstep: "these are my readings of step `step`" (the barrier counts the agent as reported).
    #[serde(default)]
    pub step: Option<u64>,
    pub readings: Vec<ReadingIn>,
}

/// The most readings a batch may carry.
pub const MAX_BATCH: usize = 10_000;

/// The answer to a measurement batch: new readings kept, and readings already known (same
/// (agent, sequence), same content) that were ignored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct MeasurementAck {
    pub accepted: u32,
    pub duplicates: u32,
}

/// `GET /api/missions/{id}/steps/{k}`: everything an agent needs to plan step k.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepState {
    pub step: u64,
    pub time_s: f64,
    /// q(t_k) on the grid (grid order), exact.
    pub clarity: Vec<f64>,
    /// The filter's mean at t_k, one map per component (grid order), exact: with the clarity, what
    /// an agent bounds the wind it plans for with.
    pub mean: Vec<Vec<f64>>,
    /// Every agent's committed plan after the arbitration of step k − 1, by agent index.
    pub plans: Vec<Option<Plan>>,
    /// Positions of the readings assimilated at step k, in canonical (time, agent, sequence) order.
    pub visits: Vec<[f64; 2]>,
    /// Every agent's status when step k became ready.
    pub statuses: Vec<AgentStatus>,
    /// Simulated missions: the agent that posts the truth map of this step (the lowest live index).
    pub truth_wanted: Option<u32>,
}

/// `POST .../agents/{agent}/proposals`: the plan gatekeeper committed at step k, or `None` if it
/// held the previous one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct Proposal {
    pub step: u64,
    pub plan: Option<Plan>,
}

/// The arbiter's decision on a proposal.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct ProposalOutcome {
    pub accepted: bool,
    pub reason: Option<String>,
}

/// `PUT /api/missions/{id}/truth`: the true field at step `step`, one map per component (grid
/// order).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TruthUpload {
    pub step: u64,
    pub components: Vec<Vec<f64>>,
}

// ---------------------------------------------------------------------------------------------
// Queries and events
// ---------------------------------------------------------------------------------------------

/// A regular grid: `nx` × `ny` cells of `dx_m` × `dy_m` from the corner (x0_m, y0_m); values are
/// row-major with x fastest, cell centres at (x0 + (i + ½) dx, y0 + (j + ½) dy).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct GridInfo {
    pub x0_m: f64,
    pub y0_m: f64,
    pub nx: usize,
    pub ny: usize,
    pub dx_m: f64,
    pub dy_m: f64,
}

impl GridInfo {
    /// The shape of a regular grid; `None` for a point set.
    pub fn of(grid: &crate::model::grid::Grid) -> Option<Self> {
        let shape = grid.regular_shape()?;
        let [x0_m, y0_m] = grid.domain().origin();
        Some(GridInfo {
            x0_m,
            y0_m,
            nx: shape.nx,
            ny: shape.ny,
            dx_m: shape.dx,
            dy_m: shape.dy,
        })
    }

    /// The number of nodes, nx·ny.
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The index of node (i, j): j·nx + i.
    pub fn index(&self, i: usize, j: usize) -> usize {
        j * self.nx + i
    }

    /// The position of node k, the centre of its cell.
    pub fn node(&self, k: usize) -> [f64; 2] {
        let (i, j) = (k % self.nx, k / self.nx);
        [
            self.x0_m + (i as f64 + 0.5) * self.dx_m,
            self.y0_m + (j as f64 + 0.5) * self.dy_m,
        ]
    }
}

/// A map on the grid at a step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct MapView {
    pub grid: GridInfo,
    pub step: u64,
    pub time_s: f64,
    pub values: Vec<f64>,
}

/// The estimate at a point (`GET .../point?x=&y=`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct PointView {
    pub step: u64,
    pub time_s: f64,
    pub clarity: f64,
    /// Posterior mean of each component.
    pub mean: Vec<f64>,
    /// Posterior standard deviation of each component (shared by all components).
    pub std: Vec<f64>,
    /// The truth at the nearest grid point, for a simulated mission whose truth is known.
    pub truth: Option<Vec<f64>>,
}

/// Clarity statistics over the cells of a rectangle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StatsView {
    pub step: u64,
    pub time_s: f64,
    pub mean: f64,
    /// 5th percentile (nearest rank).
    pub p5: f64,
    pub min: f64,
    /// Fraction of cells at or above their target.
    pub fraction_at_target: f64,
    pub cells: usize,
}

/// One step of `GET .../history`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct HistoryPoint {
    pub step: u64,
    pub time_s: f64,
    pub mean: f64,
    pub p5: f64,
    pub min: f64,
    pub fraction_at_target: f64,
    /// √(Σ_c mean over cells of (estimate_c − truth_c)²), once the truth of the step is known.
    pub rmse: Option<f64>,
}

/// The fleet at a step (`GET .../trajectories`, for replay): where each agent was and the plans it
/// held, from the mission's archive (f32 positions; plans thinned to every second point).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetAt {
    pub step: u64,
    pub time_s: f64,
    /// By agent id.
    pub agents: Vec<AgentAt>,
}

/// One agent in a [`FleetAt`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentAt {
    pub agent: u32,
    /// Its reading position at the step (m); `None` before its first reading.
    pub position: Option<[f64; 2]>,
    /// The committed plan's reference positions.
    pub committed: Vec<[f64; 2]>,
    /// The nominal plan of its last heartbeat.
    pub nominal: Vec<[f64; 2]>,
}

/// One archived step of the fleet's series (`GET .../agents/series`): what each agent was and had
/// done at the step, from the mission's archive.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetSeriesStep {
    pub step: u64,
    pub time_s: f64,
    /// By agent id: the agents registered by then.
    pub agents: Vec<AgentSeriesPoint>,
}

/// One agent in a [`FleetSeriesStep`] (f32 position and battery, as archived).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentSeriesPoint {
    pub agent: u32,
    /// Its reading position at the step (m); `None` before its first reading.
    pub position: Option<[f64; 2]>,
    /// State of charge in [0, 1] of its latest telemetry at the step; `None` before its first.
    pub battery: Option<f64>,
    pub status: AgentStatus,
    /// Its proposals accepted so far, and the steps it proposed no new plan.
    pub commits: u64,
    pub holds: u64,
    /// Readings accepted so far.
    pub readings: u64,
    /// Readings refused so far, and of those the late ones.
    pub readings_refused: u64,
    pub readings_late: u64,
}

/// An agent in a [`StepEvent`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct AgentBrief {
    pub agent: u32,
    pub status: AgentStatus,
    pub position: Option<[f64; 2]>,
    pub battery: Option<f64>,
    pub commits: u64,
    pub holds: u64,
}

/// The arbiter's decision on one agent's proposal.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct CommitBrief {
    pub agent: u32,
    pub accepted: bool,
}

/// The event sent on `GET .../events` after every step.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct StepEvent {
    pub step: u64,
    pub time_s: f64,
    pub stats: StatsView,
    pub agents: Vec<AgentBrief>,
    /// The decisions on the proposals that led to this step.
    pub commits: Vec<CommitBrief>,
}

// ---------------------------------------------------------------------------------------------
// Fleet
// ---------------------------------------------------------------------------------------------

/// The robot model of a launched agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum RobotKind {
    SingleIntegrator,
}

/// The coverage controller of a launched agent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ControllerName {
    Direct,
    Ergodic,
    Lawnmower,
    Greedy,
    Random,
}

impl ControllerName {
    pub fn as_str(self) -> &'static str {
        match self {
            ControllerName::Direct => "direct",
            ControllerName::Ergodic => "ergodic",
            ControllerName::Lawnmower => "lawnmower",
            ControllerName::Greedy => "greedy",
            ControllerName::Random => "random",
        }
    }
}

/// Where launched agents start: `"from_base"` or `{"positions": [[x, y], ...]}` (one per agent).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum FleetStart {
    FromBase,
    Positions(Vec<[f64; 2]>),
}

/// `POST /api/missions/{id}/fleet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct FleetRequest {
    pub count: u32,
    pub robot: RobotKind,
    pub controller: ControllerName,
    pub start: FleetStart,
}

/// The most agents one fleet request launches.
pub const MAX_FLEET: u32 = 64;

impl FleetRequest {
    pub fn validate(&self, domain: &Domain) -> Check {
        if !(1..=MAX_FLEET).contains(&self.count) {
            return Err(FieldError::new(
                "count",
                format!("must be in [1, {MAX_FLEET}], got {}", self.count),
            ));
        }
        if let FleetStart::Positions(ps) = &self.start {
            if ps.len() != self.count as usize {
                return Err(FieldError::new(
                    "start.positions",
                    format!("expected {} positions, got {}", self.count, ps.len()),
                ));
            }
            for (i, p) in ps.iter().enumerate() {
                inside(&format!("start.positions[{i}]"), domain, *p)?;
            }
        }
        Ok(())
    }
}

/// A launched agent process.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetProcess {
    pub agent: u32,
    pub pid: Option<u32>,
    pub state: ProcessState,
    /// Exit code, once exited (none when killed by a signal).
    pub code: Option<i32>,
}

/// A launched process's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum ProcessState {
    Running,
    Exited,
}

/// `GET /api/missions/{id}/fleet`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct FleetView {
    pub processes: Vec<FleetProcess>,
}

// ---------------------------------------------------------------------------------------------
// Schemas of the model types defined in other modules.
// ---------------------------------------------------------------------------------------------

/// Implements `ToSchema` for a model type by its wire mirror.
macro_rules! schema_by_mirror {
    ($ty:ty, $name:literal, $mirror:ty) => {
        impl utoipa::PartialSchema for $ty {
            fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
                <$mirror as utoipa::PartialSchema>::schema()
            }
        }
        impl utoipa::ToSchema for $ty {
            fn name() -> std::borrow::Cow<'static, str> {
                std::borrow::Cow::Borrowed($name)
            }
            fn schemas(
                schemas: &mut Vec<(
                    String,
                    utoipa::openapi::RefOr<utoipa::openapi::schema::Schema>,
                )>,
            ) {
                <$mirror as utoipa::ToSchema>::schemas(schemas)
            }
        }
    };
}

pub mod wire {
    //! Mirrors of the wire forms of model types from other modules, for their OpenAPI schemas only.
    #![allow(dead_code)]

    use crate::mission::plan::{Disc, PositionTrack};
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
    use utoipa::ToSchema;

    /// The domain rectangle [x0, x0 + width] × [y0, y0 + height] (m).
    #[derive(ToSchema)]
    pub struct DomainWire {
        #[schema(default = 0.0)]
        pub x0_m: Option<f64>,
        #[schema(default = 0.0)]
        pub y0_m: Option<f64>,
        pub width_m: f64,
        pub height_m: f64,
    }

    /// The field model: separable kernel k_T(t − t') ρ(p, p'), measurement noise σ_m and the number
    /// of components measured together.
    #[derive(ToSchema)]
    pub struct FieldModelWire {
        pub temporal: TemporalKernel,
        pub spatial: SpatialKernel,
        /// σ_m, > 0.
        pub noise_std: f64,
        /// ≥ 1 (wind: 2).
        pub components: usize,
    }

    /// A temporal Matérn kernel.
    #[derive(ToSchema)]
    pub struct TemporalKernelWire {
        pub kind: Matern,
        /// σ of the field (> 0).
        pub sigma: f64,
        /// ℓ_t (s, > 0).
        pub lengthscale_s: f64,
    }

    /// Smoothness of a temporal Matérn kernel.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum MaternWire {
        matern12,
        matern32,
        matern52,
    }

    /// A spatial correlation.
    #[derive(ToSchema)]
    pub struct SpatialKernelWire {
        pub kind: SpatialShape,
        /// ℓ_s (m, > 0).
        pub lengthscale_m: f64,
    }

    /// Shape of a spatial correlation.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum SpatialShapeWire {
        matern12,
        matern32,
        matern52,
        squared_exponential,
    }

    /// How readings off the grid are assimilated. `exact`: every measured position joins the
    /// filter state, so it equals the exact batch GP; its memory grows with the positions measured
    /// and the mission's memory budget may refuse later steps. `conservative` (the default): the
    /// reported variance is never below the exact posterior's. `white`: kriging residuals treated
    /// as white in time, which is over-confident off the grid (reported variance below the exact
    /// one wherever readings were off the grid); kept for comparison.
    #[derive(ToSchema)]
    #[allow(non_camel_case_types)]
    pub enum AssimilationWire {
        exact,
        conservative,
        white,
    }

    /// A committed plan: reference positions and the tube radius R around them.
    #[derive(ToSchema)]
    pub struct PlanWire {
        pub track: PositionTrack,
        /// R (m, ≥ 0).
        pub tube_radius: f64,
    }

    /// Reference positions p(t0 + k dt), then the rest disc.
    #[derive(ToSchema)]
    pub struct PositionTrackWire {
        pub t0: f64,
        /// > 0.
        pub dt: f64,
        /// At least one.
        pub positions: Vec<[f64; 2]>,
        pub rest: Disc,
    }

    /// A closed disc (m).
    #[derive(ToSchema)]
    pub struct DiscWire {
        pub center: [f64; 2],
        /// ≥ 0.
        pub radius: f64,
    }
}

schema_by_mirror!(DomainSpec, "DomainSpec", wire::DomainWire);
schema_by_mirror!(FieldModel, "FieldModel", wire::FieldModelWire);
schema_by_mirror!(
    crate::model::kernel::TemporalKernel,
    "TemporalKernel",
    wire::TemporalKernelWire
);
schema_by_mirror!(crate::model::kernel::Matern, "Matern", wire::MaternWire);
schema_by_mirror!(
    crate::model::kernel::SpatialKernel,
    "SpatialKernel",
    wire::SpatialKernelWire
);
schema_by_mirror!(
    crate::model::kernel::SpatialShape,
    "SpatialShape",
    wire::SpatialShapeWire
);
schema_by_mirror!(
    crate::model::estimator::Assimilation,
    "Assimilation",
    wire::AssimilationWire
);
schema_by_mirror!(Plan, "Plan", wire::PlanWire);
schema_by_mirror!(
    crate::mission::plan::PositionTrack,
    "PositionTrack",
    wire::PositionTrackWire
);
schema_by_mirror!(crate::mission::plan::Disc, "Disc", wire::DiscWire);

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};

    /// A small valid lockstep mission.
    pub(crate) fn example_spec() -> MissionSpec {
        MissionSpec {
            name: "test".into(),
            domain: DomainSpec {
                x0_m: 0.0,
                y0_m: 0.0,
                width_m: 1000.0,
                height_m: 800.0,
            },
            geo: None,
            grid: GridSpacing {
                dx_m: 100.0,
                dy_m: 100.0,
            },
            model: FieldModel::new(
                TemporalKernel::new(Matern::Half, 2.0, 600.0).unwrap(),
                SpatialKernel::new(SpatialShape::Matern12, 300.0).unwrap(),
                0.5,
                2,
            )
            .unwrap(),
            sample_period_s: 5.0,
            target: TargetSpec {
                default: 0.7,
                regions: vec![TargetRegion {
                    x0_m: 0.0,
                    y0_m: 0.0,
                    width_m: 200.0,
                    height_m: 200.0,
                    target: 0.9,
                }],
            },
            safety: SafetySpec {
                no_fly: vec![NoFlyZone::Circle {
                    center: [500.0, 400.0],
                    radius_m: 50.0,
                }],
                separation_m: 20.0,
                base: [50.0, 50.0],
            },
            source: None,
            clock: ClockSpec::Lockstep { deadline_s: 5.0 },
            duration_s: Some(100.0),
            assimilation: Assimilation::default(),
        }
    }

    /// [`example_spec`] as compact JSON.
    pub(crate) fn example_json() -> String {
        serde_json::to_string(&example_spec()).unwrap()
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::example_spec;
    use super::*;
    use crate::mission::plan::{Disc, PositionTrack};
    use crate::model::kernel::{Matern, SpatialKernel, SpatialShape, TemporalKernel};
    use std::collections::BTreeSet;
    use utoipa::PartialSchema;
    use utoipa::openapi::RefOr;
    use utoipa::openapi::schema::Schema;

    fn keys_of_schema(s: RefOr<Schema>) -> BTreeSet<String> {
        match s {
            RefOr::T(Schema::Object(o)) => o.properties.keys().cloned().collect(),
            other => panic!(
                "not an object schema: {}",
                serde_json::to_string(&other).unwrap_or_default()
            ),
        }
    }

    fn keys_of_json<T: Serialize>(v: &T) -> BTreeSet<String> {
        match serde_json::to_value(v).unwrap() {
            serde_json::Value::Object(m) => m.keys().cloned().collect(),
            other => panic!("not an object: {other}"),
        }
    }

    #[test]
    fn schema_mirrors_list_exactly_the_serialised_keys() {
        let spec = example_spec();
        assert_eq!(
            keys_of_schema(DomainSpec::schema()),
            keys_of_json(&spec.domain)
        );
        assert_eq!(
            keys_of_schema(FieldModel::schema()),
            keys_of_json(&spec.model)
        );
        assert_eq!(
            keys_of_schema(TemporalKernel::schema()),
            keys_of_json(&spec.model.temporal)
        );
        assert_eq!(
            keys_of_schema(SpatialKernel::schema()),
            keys_of_json(&spec.model.spatial)
        );
        let track = PositionTrack::new(
            0.0,
            1.0,
            vec![nalgebra::Vector2::new(1.0, 2.0)],
            Disc::point(nalgebra::Vector2::new(1.0, 2.0)),
        )
        .unwrap();
        let plan = Plan::new(track.clone(), 1.0).unwrap();
        assert_eq!(keys_of_schema(Plan::schema()), keys_of_json(&plan));
        assert_eq!(
            keys_of_schema(PositionTrack::schema()),
            keys_of_json(&track)
        );
        assert_eq!(keys_of_schema(Disc::schema()), keys_of_json(&track.rest()));
        for (m, name) in [
            (Matern::Half, "matern12"),
            (Matern::ThreeHalves, "matern32"),
            (Matern::FiveHalves, "matern52"),
        ] {
            assert_eq!(serde_json::to_value(m).unwrap(), name);
        }
        let shapes = serde_json::to_string(&[
            SpatialShape::Matern12,
            SpatialShape::Matern32,
            SpatialShape::Matern52,
            SpatialShape::SquaredExponential,
        ])
        .unwrap();
        assert_eq!(
            shapes,
            r#"["matern12","matern32","matern52","squared_exponential"]"#
        );
    }

    #[test]
    fn a_valid_spec_passes_and_round_trips() {
        let spec = example_spec();
        spec.validate().unwrap();
        let grid = spec.grid(1 << 30).unwrap();
        assert_eq!(grid.len(), 80);
        let target = spec.target_map(&grid);
        assert_eq!(target[0], 0.9);
        assert_eq!(target[79], 0.7);
        let json = serde_json::to_value(&spec).unwrap();
        let back: MissionSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(serde_json::to_value(&back).unwrap(), json);
        assert_eq!(spec.steps(), Some(20));
    }

    #[test]
    fn the_assimilation_defaults_to_conservative_and_its_schema_lists_the_three_names() {
        let mut json = serde_json::to_value(example_spec()).unwrap();
        json.as_object_mut().unwrap().remove("assimilation");
        let spec: MissionSpec = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(spec.assimilation, Assimilation::Conservative);
        for a in Assimilation::ALL {
            json["assimilation"] = a.name().into();
            let spec: MissionSpec = serde_json::from_value(json.clone()).unwrap();
            assert_eq!(spec.assimilation, a);
            assert_eq!(serde_json::to_value(a).unwrap(), a.name());
        }
        json["assimilation"] = "bogus".into();
        let e = serde_json::from_value::<MissionSpec>(json).unwrap_err();
        assert!(e.to_string().contains("unknown variant"), "{e}");
        let schema = serde_json::to_value(Assimilation::schema()).unwrap();
        let names: Vec<&str> = Assimilation::ALL.iter().map(|a| a.name()).collect();
        assert_eq!(schema["enum"], serde_json::json!(names), "{schema}");
        let text = schema["description"].as_str().unwrap_or_default();
        assert!(text.contains("over-confident off the grid"), "{schema}");
    }

    #[test]
    fn each_invalid_field_is_named() {
        type Case = (fn(&mut MissionSpec), &'static str);
        let cases: Vec<Case> = vec![
            (|s| s.name = String::new(), "name"),
            (|s| s.domain.width_m = -1.0, "domain.width_m"),
            (|s| s.grid.dx_m = f64::NAN, "grid.dx_m"),
            (|s| s.model.noise_std = -1.0, "model.noise_std"),
            (|s| s.model.components = 0, "model.components"),
            (|s| s.model.components = 100, "model.components"),
            (|s| s.sample_period_s = 0.0, "sample_period_s"),
            (|s| s.target.default = 1.5, "target.default"),
            (
                |s| s.target.regions[0].target = 2.0,
                "target.regions[0].target",
            ),
            (|s| s.target.regions[0].x0_m = 5000.0, "target.regions[0]"),
            (
                |s| {
                    s.safety.no_fly[0] = NoFlyZone::Circle {
                        center: [5000.0, 0.0],
                        radius_m: 1.0,
                    }
                },
                "safety.no_fly[0].center",
            ),
            (
                |s| {
                    s.safety.no_fly[0] = NoFlyZone::Polygon {
                        vertices: vec![[0.0, 0.0], [1.0, 1.0]],
                    }
                },
                "safety.no_fly[0].vertices",
            ),
            (|s| s.safety.separation_m = -1.0, "safety.separation_m"),
            (|s| s.safety.base = [500.0, 400.0], "safety.base"),
            (|s| s.safety.base = [-1.0, 0.0], "safety.base"),
            (
                |s| s.clock = ClockSpec::Lockstep { deadline_s: 0.0 },
                "clock.deadline_s",
            ),
            (
                |s| s.clock = ClockSpec::Accelerated { factor: 1e9 },
                "clock.factor",
            ),
            (|s| s.duration_s = Some(7.0), "duration_s"),
            (
                |s| {
                    s.geo = Some(GeoReference {
                        lat_deg: 91.0,
                        lon_deg: 0.0,
                    })
                },
                "geo.lat_deg",
            ),
        ];
        for (mutate, field) in cases {
            let mut spec = example_spec();
            mutate(&mut spec);
            let e = spec.validate().expect_err(field);
            assert_eq!(e.field, field, "{e}");
        }
    }

    #[test]
    fn a_grid_over_budget_is_refused_with_the_bytes_needed_before_allocation() {
        let mut spec = example_spec();
        spec.domain.width_m = 1e7;
        spec.domain.height_m = 1e7;
        spec.grid.dx_m = 1.0;
        spec.grid.dy_m = 1.0;
        spec.safety.no_fly.clear();
        spec.validate().unwrap();
        let e = spec.grid(1 << 30).unwrap_err();
        assert_eq!(e.field, "grid");
        assert!(e.message.contains("bytes"), "{}", e.message);
    }

    #[test]
    fn model_errors_extend_the_path_with_their_leaf() {
        let e = TemporalKernel::new(Matern::Half, 1.0, -1.0).unwrap_err();
        assert_eq!(
            FieldError::model("model.temporal", &e).field,
            "model.temporal.lengthscale_s"
        );
        let e = Domain::new(0.0, 0.0, -1.0, 1.0).unwrap_err();
        assert_eq!(FieldError::model("domain", &e).field, "domain.width_m");
    }

    #[test]
    fn polygon_contains_by_even_odd() {
        let z = NoFlyZone::Polygon {
            vertices: vec![[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]],
        };
        assert!(z.contains([5.0, 5.0]));
        assert!(!z.contains([15.0, 5.0]));
    }
}
