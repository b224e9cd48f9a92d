//! Missions: the spec a mission is created from (domain, grid, field model, targets, safety, clock,
//! source), its validation, and the mission's view and status.

use crate::error::ModelError;
use crate::model::estimator::FieldModel;
use crate::model::estimator::{Assimilation, EstimatorConfig, FilterBytes};
use crate::model::grid::DomainSpec;
use crate::model::grid::Grid;
use crate::model::grid::{Domain, RegularGrid, cell_count};
use crate::model::tiles::{TileLayout, tile_extent, tiled_filter_bytes};
use serde::Deserialize;
use serde::Serialize;
use utoipa::ToSchema;

use super::{
    AgentSummary, FieldError, MAX_COMPONENTS, MAX_DEADLINE_S, MAX_STEPS, finite, inside, positive,
    text, unit,
};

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

/// Most points of a tiled grid: [`Grid::regular`]'s.
const MAX_TILED_POINTS: f64 = 1e8;

/// Bytes of one map value at one grid point (a map of f64): the maps of a step are the clarity, the
/// variance and one mean per component.
const MAP_BYTES_PER_POINT: u128 = 8;

/// The grid cut into tiles with halos, each its own dense filter, for a domain too large for one
/// (server/docs/estimator.md, "Large domains"): memory grows with the area instead of its square,
/// and the map stays at least as uncertain as the dense filter's.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TilesSpec {
    /// Grid nodes of a tile's interior along x.
    pub nodes_x: usize,
    /// Grid nodes of a tile's interior along y.
    pub nodes_y: usize,
    /// How far around its interior a tile still takes readings (m). One spatial length scale
    /// keeps the map within 0.1 % of the dense filter on average; memory per area is least with
    /// interiors two halos wide.
    pub halo_m: f64,
}

impl TilesSpec {
    /// The estimator's layout of these tiles.
    pub fn layout(&self) -> Result<TileLayout, ModelError> {
        TileLayout::new([self.nodes_x, self.nodes_y], self.halo_m)
    }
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
    /// Cut the grid into tiles (large domains); none: one dense filter over the whole grid.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub tiles: Option<TilesSpec>,
}

impl MissionSpec {
    /// Checks every field but the memory budget (see [`MissionSpec::grid`]); returns the domain.
    pub fn validate(&self) -> Result<Domain, FieldError> {
        text("name", &self.name, 200, false)?;
        let domain = Domain::try_from(self.domain).map_err(|e| FieldError::model("domain", &e))?;
        self.check_geo()?;
        self.check_grid_and_model()?;
        self.check_targets(&domain)?;
        self.check_safety(&domain)?;
        self.check_source()?;
        self.check_clock()?;
        self.check_duration()?;
        self.check_tiles()?;
        Ok(domain)
    }

    /// `geo`: a latitude and longitude on the globe.
    fn check_geo(&self) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `grid`, `model` and `sample_period_s`: positive spacings, a valid field model of at most
    /// [`MAX_COMPONENTS`] components, a step of at most a day, and a sensing model they make.
    fn check_grid_and_model(&self) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `target`: clarities in [0, 1], at most 1000 regions, each overlapping the domain.
    fn check_targets(&self, domain: &Domain) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `safety`: at most 1000 no-fly zones inside the domain, a separation ≥ 0, a base in the
    /// domain and outside every zone.
    fn check_safety(&self, domain: &Domain) -> Result<(), FieldError> {
        let s = &self.safety;
        if s.no_fly.len() > 1000 {
            return Err(FieldError::new("safety.no_fly", "at most 1000 zones"));
        }
        for (i, z) in s.no_fly.iter().enumerate() {
            match z {
                NoFlyZone::Circle { center, radius_m } => {
                    inside(&format!("safety.no_fly[{i}].center"), domain, *center)?;
                    positive(&format!("safety.no_fly[{i}].radius_m"), *radius_m)?;
                }
                NoFlyZone::Polygon { vertices } => {
                    let field = format!("safety.no_fly[{i}].vertices");
                    if !(3..=10_000).contains(&vertices.len()) {
                        return Err(FieldError::new(field, "needs 3 to 10000 vertices"));
                    }
                    for (j, v) in vertices.iter().enumerate() {
                        inside(&format!("{field}[{j}]"), domain, *v)?;
                    }
                }
            }
        }
        finite("safety.separation_m", s.separation_m)?;
        if s.separation_m < 0.0 {
            return Err(FieldError::new("safety.separation_m", "must be >= 0"));
        }
        inside("safety.base", domain, s.base)?;
        if let Some(i) = s.no_fly.iter().position(|z| z.contains(s.base)) {
            return Err(FieldError::new(
                "safety.base",
                format!("lies in no-fly zone {i}"),
            ));
        }
        Ok(())
    }

    /// `source`: the scenario's name and its data placement.
    fn check_source(&self) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `clock`: a deadline of at most [`MAX_DEADLINE_S`], or a factor whose steps last ≥ 1 ms.
    fn check_clock(&self) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `duration_s`: a positive whole number of steps, at most [`MAX_STEPS`].
    fn check_duration(&self) -> Result<(), FieldError> {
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
        Ok(())
    }

    /// `tiles`: a valid layout, and an assimilation that can be tiled.
    fn check_tiles(&self) -> Result<(), FieldError> {
        if let Some(tiles) = &self.tiles {
            tiles.layout().map_err(|e| FieldError::model("tiles", &e))?;
            if self.assimilation == Assimilation::Exact {
                return Err(FieldError::new(
                    "tiles",
                    "the exact assimilation keeps every measured position in one filter: it \
                     cannot be tiled (use conservative or white)",
                ));
            }
        }
        Ok(())
    }

    /// The number of steps of the mission, if it has a duration (validated spec).
    pub fn steps(&self) -> Option<u64> {
        self.duration_s
            .map(|d| (d / self.sample_period_s).round() as u64)
    }

    /// The estimation grid, refusing (field `grid`, with the bytes needed) any grid whose filter
    /// would exceed `budget` bytes in `copies` copies, before the grid is allocated: a mission on
    /// the server holds [`crate::mission::lag::FILTER_COPIES`] (the live filter and the copies kept
    /// for late readings), an offline estimate one. Call after [`MissionSpec::validate`].
    pub fn grid(&self, budget: u64, copies: u64) -> Result<Grid, FieldError> {
        let domain = Domain::try_from(self.domain).map_err(|e| FieldError::model("domain", &e))?;
        let [w, h] = domain.size();
        let cells = [cell_count(w, self.grid.dx_m), cell_count(h, self.grid.dy_m)];
        match &self.tiles {
            None => self.check_dense_budget(cells, budget, copies)?,
            // Over Grid::regular's most points the grid is refused below, unallocated.
            Some(tiles) if cells[0] * cells[1] <= MAX_TILED_POINTS => {
                let shape = RegularGrid {
                    nx: cells[0] as usize,
                    ny: cells[1] as usize,
                    dx: w / cells[0],
                    dy: h / cells[1],
                };
                self.check_tiled_budget(shape, tiles, budget, copies)?
            }
            Some(_) => {}
        }
        Grid::regular(domain, self.grid.dx_m, self.grid.dy_m)
            .map_err(|e| FieldError::model("grid", &e))
    }

    /// One dense filter over `cells` (nx, ny) within `budget` in `copies` copies
    /// ([`MissionSpec::memory_bytes`]).
    fn check_dense_budget(
        &self,
        [nx, ny]: [f64; 2],
        budget: u64,
        copies: u64,
    ) -> Result<(), FieldError> {
        let points = nx * ny;
        let states = self.model.temporal.order();
        // Exact in u128 up to 10¹⁵ points (10³⁰ squared, times a few bytes); past that the
        // covariance alone, to three digits.
        let message = if points <= 1e15 {
            let bytes = self.bytes_of(self.filter_bytes_of(points as u128), points as u128, copies);
            if bytes <= u128::from(budget) {
                return Ok(());
            }
            let e = ModelError::OverMemoryBudget {
                points: points as u128,
                states,
                bytes_needed: bytes,
                budget,
            };
            format!("{e}{}", kept_copies(copies))
        } else {
            let n = points * states as f64;
            format!(
                "a grid of {points:.2e} points with {states} temporal states each needs \
                 {:.2e} bytes of covariance, over the memory budget of {budget} bytes",
                n * n * 8.0 * copies as f64
            )
        };
        Err(FieldError::new(
            "grid",
            format!(
                "{message}; {}, or cut the grid into tiles (`tiles`), whose memory grows with \
                 the area",
                self.what_fits(budget, copies, points, states)
            ),
        ))
    }

    /// Tiles over a regular grid of `shape` within `budget` ([`MissionSpec::memory_bytes`]).
    fn check_tiled_budget(
        &self,
        shape: RegularGrid,
        tiles: &TilesSpec,
        budget: u64,
        copies: u64,
    ) -> Result<(), FieldError> {
        let layout = tiles.layout().map_err(|e| FieldError::model("tiles", &e))?;
        let filter = tiled_filter_bytes(shape, layout, &self.model, &self.config());
        let bytes = self.bytes_of(filter, (shape.nx * shape.ny) as u128, copies);
        if bytes <= u128::from(budget) {
            return Ok(());
        }
        let (count, [wx, wy]) = tile_extent(shape, layout);
        // (t + 2h)⁴ / t² per area is least at t = 2h.
        let best = |d: f64| ((2.0 * tiles.halo_m / d).ceil() as usize).max(1);
        Err(FieldError::new(
            "grid",
            format!(
                "{count} tiles of up to {wx} × {wy} nodes (interior and halo) with {} temporal \
                 states need {bytes} bytes ({copies} of the filter and the maps), over the memory \
                 budget of {budget} bytes; interiors of {} × {} nodes need least for this halo, a \
                 narrower halo or a coarser grid less",
                self.model.temporal.order(),
                best(shape.dx),
                best(shape.dy),
            ),
        ))
    }

    /// The bytes the memory budgets count of a mission on `grid` (which passed
    /// [`MissionSpec::grid`]) whose filter is held in `copies` copies: the filter's
    /// ([`FilterBytes`]: each copy's covariance and pending columns, the kriging factor they
    /// share), dense or over its tile windows, and one set of maps.
    pub fn memory_bytes(&self, grid: &Grid, copies: u64) -> u128 {
        let layout = self.tiles.and_then(|t| t.layout().ok());
        let filter = match (grid.regular_shape(), layout) {
            (Some(shape), Some(layout)) => {
                tiled_filter_bytes(shape, layout, &self.model, &self.config())
            }
            _ => self.filter_bytes_of(grid.len() as u128),
        };
        self.bytes_of(filter, grid.len() as u128, copies)
    }

    /// The filter configuration a mission of this spec runs.
    fn config(&self) -> EstimatorConfig {
        EstimatorConfig::for_model(&self.model, self.assimilation)
    }

    /// One dense filter over `points` grid points.
    fn filter_bytes_of(&self, points: u128) -> FilterBytes {
        FilterBytes::over(points * points, points, 1, &self.model, &self.config())
    }

    /// `filter` in `copies` copies and one set of maps over `points` grid points
    /// ([`MAP_BYTES_PER_POINT`] a point and map).
    fn bytes_of(&self, filter: FilterBytes, points: u128, copies: u64) -> u128 {
        filter.total(copies) + points * MAP_BYTES_PER_POINT * (2 + self.model.components as u128)
    }

    /// What a refused grid's budget does hold: at most P points of `states` temporal states, and
    /// the spacing, coarser by one factor on both axes and rounded up to the metre, that brings
    /// this domain within it.
    fn what_fits(&self, budget: u64, copies: u64, points: f64, states: usize) -> String {
        // The bytes are a P² + b P + c in the points P (FilterBytes::over is linear in Σ N², Σ N
        // and the filters).
        let part = |sq, p, f, maps| {
            let filter = FilterBytes::over(sq, p, f, &self.model, &self.config());
            self.bytes_of(filter, maps, copies) as f64
        };
        let (a, b, c) = (part(1, 0, 0, 0), part(0, 1, 0, 1), part(0, 0, 1, 0));
        let room = budget as f64 - c;
        let mut most = ((-b + (b * b + 4.0 * a * room.max(0.0)).sqrt()) / (2.0 * a)).floor();
        // The f64 root can land one above what fits.
        while most >= 1.0
            && self.bytes_of(self.filter_bytes_of(most as u128), most as u128, copies)
                > u128::from(budget)
        {
            most -= 1.0;
        }
        if most < 1.0 {
            return format!("this budget holds no grid with {states} temporal states");
        }
        let scale = (points / most).sqrt();
        // The cell counts at the scaled spacing can each round up by one: grow the scale until
        // they fit.
        let [w, h] = [self.domain.width_m, self.domain.height_m];
        let mut spacing = [0.0; 2];
        for k in 0..64 {
            let s = scale * (1.0 + 0.01 * k as f64);
            spacing = [(self.grid.dx_m * s).ceil(), (self.grid.dy_m * s).ceil()];
            if cell_count(w, spacing[0]) * cell_count(h, spacing[1]) <= most {
                break;
            }
        }
        format!(
            "this budget holds at most {most:.0} points: a spacing of {} × {} m or coarser over this domain",
            spacing[0], spacing[1]
        )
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

/// What a budget error says of the copies it counted.
fn kept_copies(copies: u64) -> String {
    match copies {
        0 | 1 => String::new(),
        2 => " (the filter and the copy kept for late readings)".into(),
        c => format!(
            " (the filter and the {} copies kept for late readings)",
            c - 1
        ),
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
