//! Read-only queries: maps, the estimate at a point, statistics over a rectangle, the history of
//! a mission, and its event stream. Maps and statistics answer from the latest published step
//! snapshot and never wait for the filter.

use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::{HeaderMap, HeaderName, HeaderValue, header};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use futures_util::Stream;
use futures_util::StreamExt;
use serde::Deserialize;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use utoipa::IntoParams;

use crate::api::{
    AgentAt, AgentSeriesPoint, AgentStatus, ErrorBody, FleetAt, FleetSeriesStep, GridInfo,
    HistoryPoint, MapView, PointView, StatsView, StepEvent,
};
use crate::mission::step::ClarityStats;
use crate::recording::{
    DroneTrace, RecordError, RecordFrame, Recorder, RecorderOptions, SeriesPoint, min_separation,
    rmse_speed,
};

use super::error::{ApiError, ApiResult, PathParams, QueryParams};
use super::runtime::App;
use crate::mission::archive::{ArchivedAgent, ArchivedStep, widen};

/// `?format=` of a map.
#[derive(Debug, Clone, Copy, Default, Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MapFormat {
    /// `MapView` JSON with exact f64 values.
    #[default]
    Json,
    /// Little-endian f32 values, grid and step in `x-grid-*`, `x-step`, `x-time-s` headers.
    F32,
}

/// Query of a map.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MapQuery {
    /// `json` (default) or `f32`.
    #[serde(default)]
    pub format: MapFormat,
    /// Field component (mean, truth and error maps), default 0.
    #[serde(default)]
    pub component: usize,
    /// A past step (replay); default the latest.
    #[serde(default)]
    pub step: Option<u64>,
    /// First grid column of a window (default 0).
    #[serde(default)]
    pub i0: usize,
    /// First grid row of a window (default 0).
    #[serde(default)]
    pub j0: usize,
    /// Columns in the window (default: to the grid's edge).
    #[serde(default)]
    pub ni: Option<usize>,
    /// Rows in the window (default: to the grid's edge).
    #[serde(default)]
    pub nj: Option<usize>,
    /// Every `stride`-th column and row of the window, from its first (default 1): a decimated
    /// view of a large grid. The answer's grid describes the nodes returned.
    #[serde(default)]
    pub stride: Option<usize>,
}

/// One axis of a window: (first node, nodes returned), or the error naming the parameter.
fn window_axis(
    n: usize,
    first: (&'static str, usize),
    count: (&'static str, Option<usize>),
    stride: usize,
) -> ApiResult<(usize, usize)> {
    let (first_name, start) = first;
    if start >= n {
        return Err(ApiError::invalid(
            first_name,
            format!("the grid has {n} nodes along this axis (0..{n}), got {start}"),
        ));
    }
    let len = count.1.unwrap_or(n - start);
    // `len > n - start`, not `start + len > n`: a query's count can be as large as usize holds.
    if len == 0 || len > n - start {
        return Err(ApiError::invalid(
            count.0,
            format!(
                "a window from node {start} holds 1..={} nodes, got {len}",
                n - start
            ),
        ));
    }
    Ok((start, len.div_ceil(stride)))
}

/// The part of a map a query asks for: the window (`i0`, `j0`, `ni`, `nj`, in grid nodes) and every
/// `stride`-th node of it, with the regular grid whose cell centres are the nodes returned.
fn select_window<'a>(
    grid: GridInfo,
    values: &'a [f64],
    q: &MapQuery,
) -> ApiResult<(GridInfo, std::borrow::Cow<'a, [f64]>)> {
    let stride = q.stride.unwrap_or(1);
    if stride == 0 {
        return Err(ApiError::invalid("stride", "stride must be at least 1"));
    }
    let (i0, nx) = window_axis(grid.nx, ("i0", q.i0), ("ni", q.ni), stride)?;
    let (j0, ny) = window_axis(grid.ny, ("j0", q.j0), ("nj", q.nj), stride)?;
    if (i0, j0, nx, ny, stride) == (0, 0, grid.nx, grid.ny, 1) {
        return Ok((grid, values.into()));
    }
    let picked = (0..ny)
        .flat_map(|b| (0..nx).map(move |a| (j0 + b * stride) * grid.nx + i0 + a * stride))
        .map(|k| values[k])
        .collect();
    // Centres at x0 + (i0 + stride·a + 1/2) dx, written as x0' + (a + 1/2) dx' with dx' = stride·dx.
    let origin =
        |x0: f64, start: usize, d: f64| x0 + (start as f64 + 0.5) * d - 0.5 * stride as f64 * d;
    let sub = GridInfo {
        x0_m: origin(grid.x0_m, i0, grid.dx_m),
        y0_m: origin(grid.y0_m, j0, grid.dy_m),
        nx,
        ny,
        dx_m: stride as f64 * grid.dx_m,
        dy_m: stride as f64 * grid.dy_m,
    };
    Ok((sub, picked))
}

fn map_response(
    grid: GridInfo,
    step: u64,
    time_s: f64,
    values: &[f64],
    q: &MapQuery,
) -> ApiResult<Response> {
    let (grid, values) = select_window(grid, values, q)?;
    Ok(match q.format {
        MapFormat::Json => Json(MapView {
            grid,
            step,
            time_s,
            values: values.to_vec(),
        })
        .into_response(),
        MapFormat::F32 => {
            let mut bytes = Vec::with_capacity(values.len() * 4);
            for v in values.iter() {
                bytes.extend_from_slice(&(*v as f32).to_le_bytes());
            }
            let mut headers = HeaderMap::new();
            headers.insert(
                header::CONTENT_TYPE,
                HeaderValue::from_static("application/octet-stream"),
            );
            let mut put = |name: &'static str, v: String| {
                if let Ok(v) = HeaderValue::from_str(&v) {
                    headers.insert(HeaderName::from_static(name), v);
                }
            };
            put("x-grid-nx", grid.nx.to_string());
            put("x-grid-ny", grid.ny.to_string());
            put("x-grid-x0", grid.x0_m.to_string());
            put("x-grid-y0", grid.y0_m.to_string());
            put("x-grid-dx", grid.dx_m.to_string());
            put("x-grid-dy", grid.dy_m.to_string());
            put("x-step", step.to_string());
            put("x-time-s", time_s.to_string());
            (headers, bytes).into_response()
        }
    })
}

fn component(c: usize, n: usize) -> ApiResult<()> {
    if c < n {
        Ok(())
    } else {
        Err(ApiError::invalid(
            "component",
            format!("the field has {n} components (0..{n}), got {c}"),
        ))
    }
}

/// What a map route draws.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Layer {
    Clarity,
    Mean,
    Variance,
    Truth,
    Error,
}

/// A map of `layer`: at the latest step (the latest with a truth for truth and error), exact; or
/// with `?step=k` at step k — exact while the step is kept, else from the archive (f32; the nearest
/// earlier archived step if k was thinned away; the answer says which step it is).
fn layer_map(app: &App, id: u64, layer: Layer, q: &MapQuery) -> ApiResult<Response> {
    let m = app.mission(id)?;
    let core = m.core();
    let needs_truth = matches!(layer, Layer::Truth | Layer::Error);
    if matches!(layer, Layer::Mean | Layer::Truth | Layer::Error) {
        component(q.component, core.spec.model.components)?;
    }
    if needs_truth && !core.spec.is_simulated() {
        return Err(ApiError::not_found(format!(
            "mission {id} is not simulated: it has no truth"
        )));
    }
    let c = q.component;
    let exact = match q.step {
        None if needs_truth => Some(core.latest_with_truth().ok_or_else(|| {
            ApiError::not_found(format!(
                "no truth has been posted for the kept steps of mission {id} yet"
            ))
        })?),
        None => {
            let s = core
                .latest()
                .ok_or_else(|| ApiError::unavailable("the mission has no step yet"))?;
            Some((s, Arc::new(Vec::new())))
        }
        Some(k) if k > core.step => {
            return Err(ApiError::not_found(format!(
                "step {k} is not ready (the latest is {})",
                core.step
            ))
            .with_field("step"));
        }
        Some(k) => core.snapshot(k).ok().flatten().and_then(|s| {
            if needs_truth {
                core.truth(k).map(|t| (s, t))
            } else {
                Some((s, Arc::new(Vec::new())))
            }
        }),
    };
    if let Some((s, t)) = exact {
        let values: std::borrow::Cow<'_, [f64]> = match layer {
            Layer::Clarity => (&s.clarity[..]).into(),
            Layer::Mean => (&s.mean[c][..]).into(),
            Layer::Variance => (&s.variance[..]).into(),
            Layer::Truth => (&t[c][..]).into(),
            Layer::Error => s.mean[c].iter().zip(&t[c]).map(|(m, t)| m - t).collect(),
        };
        return map_response(core.grid_info, s.step, s.time_s, &values, q);
    }
    let k = q.step.unwrap_or(core.step);
    let a = core.archive.at(k).ok_or_else(|| {
        ApiError::not_found(format!("step {k} is not archived")).with_field("step")
    })?;
    let truth = || {
        a.truth.as_ref().map(|t| widen(&t[c])).ok_or_else(|| {
            ApiError::not_found(format!("no truth was posted for step {}", a.step))
                .with_field("step")
        })
    };
    let values = match layer {
        Layer::Clarity => widen(&a.clarity),
        Layer::Mean => widen(&a.mean[c]),
        Layer::Variance => a.variance(),
        Layer::Truth => truth()?,
        Layer::Error => {
            let t = truth()?;
            a.mean[c]
                .iter()
                .zip(&t)
                .map(|(m, t)| *m as f64 - t)
                .collect()
        }
    };
    map_response(core.grid_info, a.step, a.time_s, &values, q)
}

/// The clarity map at the latest step (or `?step=k`).
#[utoipa::path(get, path = "/api/missions/{id}/maps/clarity", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), MapQuery),
    responses(
        (status = 200, description = "JSON, or little-endian f32 with `?format=f32`", content(
            (MapView = "application/json"),
            (Vec<u8> = "application/octet-stream"),
        )),
        (status = 404, body = ErrorBody),
    ))]
pub async fn clarity_map(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<MapQuery>,
) -> ApiResult<Response> {
    layer_map(&app, id, Layer::Clarity, &q)
}

/// The posterior mean of a component at the latest step (or `?step=k`).
#[utoipa::path(get, path = "/api/missions/{id}/maps/mean", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), MapQuery),
    responses((status = 200, body = MapView), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn mean_map(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<MapQuery>,
) -> ApiResult<Response> {
    layer_map(&app, id, Layer::Mean, &q)
}

/// The posterior variance (shared by all components) at the latest step (or `?step=k`).
#[utoipa::path(get, path = "/api/missions/{id}/maps/variance", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), MapQuery),
    responses((status = 200, body = MapView), (status = 404, body = ErrorBody)))]
pub async fn variance_map(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<MapQuery>,
) -> ApiResult<Response> {
    layer_map(&app, id, Layer::Variance, &q)
}

/// The truth of a simulated mission at the latest step whose truth was posted (or `?step=k`).
#[utoipa::path(get, path = "/api/missions/{id}/maps/truth", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), MapQuery),
    responses((status = 200, body = MapView), (status = 404, description = "no truth", body = ErrorBody)))]
pub async fn truth_map(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<MapQuery>,
) -> ApiResult<Response> {
    layer_map(&app, id, Layer::Truth, &q)
}

/// Estimate − truth of a simulated mission at the latest step whose truth was posted (or
/// `?step=k`).
#[utoipa::path(get, path = "/api/missions/{id}/maps/error", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), MapQuery),
    responses((status = 200, body = MapView), (status = 404, description = "no truth", body = ErrorBody)))]
pub async fn error_map(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<MapQuery>,
) -> ApiResult<Response> {
    layer_map(&app, id, Layer::Error, &q)
}

/// Which coordinate of a refused point is wrong (`x` unless only `y` is): the domain's own check,
/// with `y` moved to a coordinate inside.
fn point_field(p: [f64; 2], grid: &crate::model::grid::Grid) -> &'static str {
    let domain = grid.domain();
    if domain.check("x", [p[0], domain.origin()[1]]).is_ok() {
        "y"
    } else {
        "x"
    }
}

/// A point of the domain, now or at a past step.
#[derive(Debug, Clone, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PointQuery {
    pub x: f64,
    pub y: f64,
    /// A past step (replay): the values at the grid node nearest the point, from that step's
    /// maps; default the latest, through the filter's kriging weights.
    #[serde(default)]
    pub step: Option<u64>,
}

/// The estimate anywhere in the domain: now off the grid too, through the filter's kriging weights;
/// at a past step (`?step=k`) at the nearest grid node.
#[utoipa::path(get, path = "/api/missions/{id}/point", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), PointQuery),
    responses((status = 200, body = PointView), (status = 404, body = ErrorBody), (status = 422, body = ErrorBody)))]
pub async fn point(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<PointQuery>,
) -> ApiResult<Json<PointView>> {
    let m = app.mission(id)?;
    let p = [q.x, q.y];
    let truth = {
        let core = m.core();
        core.grid
            .domain()
            .check("position", p)
            .map_err(|e| ApiError::invalid(point_field(p, &core.grid), e.to_string()))?;
        let mut nearest = Vec::with_capacity(1);
        core.grid.nearest(p, 1, &mut nearest);
        let i = nearest.first().copied().unwrap_or(0);
        match q.step {
            Some(k) if k > core.step => {
                return Err(ApiError::not_found(format!(
                    "step {k} is not ready (the latest is {})",
                    core.step
                ))
                .with_field("step"));
            }
            Some(k) if k < core.step => return past_point(&core, k, i).map(Json),
            _ => {}
        }
        core.latest_with_truth()
            .map(|(_, t)| t.iter().map(|c| c[i]).collect::<Vec<f64>>())
    };
    let est = m.estimator.clone();
    let dt = m.core().spec.sample_period_s;
    let estimate = tokio::task::spawn_blocking(move || {
        let est = est
            .lock()
            .map_err(|_| ApiError::internal("the estimator failed earlier"))?;
        let e = est
            .estimate_at(p)
            .map_err(|e| ApiError::invalid("x", e.to_string()))?;
        Ok::<_, ApiError>((e, est.time()))
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))??;
    let (e, time_s) = estimate;
    let std = e.variance.sqrt();
    Ok(Json(PointView {
        step: (time_s / dt).round() as u64,
        time_s,
        clarity: e.clarity,
        std: vec![std; e.mean.len()],
        mean: e.mean,
        truth,
    }))
}

/// Cell `i` at past step `k`: exact while the step is kept, else from the archive (f32, the nearest
/// earlier archived step).
fn past_point(
    core: &crate::mission::lockstep::MissionCore,
    k: u64,
    i: usize,
) -> ApiResult<PointView> {
    if let Some(s) = core.snapshot(k).ok().flatten() {
        let std = s.variance[i].max(0.0).sqrt();
        return Ok(PointView {
            step: s.step,
            time_s: s.time_s,
            clarity: s.clarity[i],
            std: vec![std; s.mean.len()],
            mean: s.mean.iter().map(|m| m[i]).collect(),
            truth: core.truth(k).map(|t| t.iter().map(|c| c[i]).collect()),
        });
    }
    let a = core.archive.at(k).ok_or_else(|| {
        ApiError::not_found(format!("step {k} is not archived")).with_field("step")
    })?;
    let clarity = a.clarity[i] as f64;
    let std = (1.0 / clarity - 1.0).max(0.0).sqrt();
    Ok(PointView {
        step: a.step,
        time_s: a.time_s,
        clarity,
        std: vec![std; a.mean.len()],
        mean: a.mean.iter().map(|m| m[i] as f64).collect(),
        truth: a
            .truth
            .as_ref()
            .map(|t| t.iter().map(|c| c[i] as f64).collect()),
    })
}

/// An optional rectangle [x0, x1] × [y0, y1] (m); missing sides extend to the domain's.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct RectQuery {
    pub x0: Option<f64>,
    pub y0: Option<f64>,
    pub x1: Option<f64>,
    pub y1: Option<f64>,
}

/// Clarity statistics over the grid cells whose centre lies in the rectangle.
#[utoipa::path(get, path = "/api/missions/{id}/stats", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), RectQuery),
    responses((status = 200, body = StatsView), (status = 422, body = ErrorBody)))]
pub async fn stats(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<RectQuery>,
) -> ApiResult<Json<StatsView>> {
    let m = app.mission(id)?;
    let core = m.core();
    let s = core
        .latest()
        .ok_or_else(|| ApiError::unavailable("the mission has no step yet"))?;
    let [dx0, dy0] = core.grid.domain().origin();
    let [w, h] = core.grid.domain().size();
    let side = |name: &str, v: Option<f64>, default: f64| -> ApiResult<f64> {
        match v {
            Some(v) if !v.is_finite() => Err(ApiError::invalid(name, "must be finite")),
            Some(v) => Ok(v),
            None => Ok(default),
        }
    };
    let (x0, y0) = (side("x0", q.x0, dx0)?, side("y0", q.y0, dy0)?);
    let (x1, y1) = (side("x1", q.x1, dx0 + w)?, side("y1", q.y1, dy0 + h)?);
    let (mut values, mut target) = (Vec::new(), Vec::new());
    for (i, p) in core.grid.points().iter().enumerate() {
        if p[0] >= x0 && p[0] <= x1 && p[1] >= y0 && p[1] <= y1 {
            values.push(s.clarity[i]);
            target.push(core.target[i]);
        }
    }
    let stats = ClarityStats::of(&values, &target)
        .ok_or_else(|| ApiError::invalid("x0", "the rectangle contains no grid cell centre"))?;
    Ok(Json(core.stats_view(&s, stats, values.len())))
}

/// Per-step series for charts: mean, 5th percentile and minimum clarity, fraction at target, and
/// the RMSE against the truth once it is known.
#[utoipa::path(get, path = "/api/missions/{id}/history", tag = "queries",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = Vec<HistoryPoint>)))]
pub async fn history(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<Vec<HistoryPoint>>> {
    Ok(Json(app.mission(id)?.core().history.clone()))
}

/// The same series as CSV (`step,time_s,mean_clarity,p5_clarity,min_clarity,fraction_at_target,rmse`;
/// the RMSE is empty until the step's truth is known; a value that is not finite is an empty cell,
/// as it is `null` in the JSON history), for download.
#[utoipa::path(get, path = "/api/missions/{id}/series.csv", tag = "queries",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, description = "CSV with a header row", content_type = "text/csv", body = String)))]
pub async fn series_csv(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Response> {
    use std::fmt::Write as _;
    let m = app.mission(id)?;
    let history = m.core().history.clone();
    let mut csv =
        String::from("step,time_s,mean_clarity,p5_clarity,min_clarity,fraction_at_target,rmse\n");
    // One rule with the JSON history: a number that is not finite (JSON `null`) is an empty cell.
    let cell = |v: Option<f64>| {
        v.filter(|x| x.is_finite())
            .map_or(String::new(), |x| x.to_string())
    };
    for h in &history {
        let _ = writeln!(
            csv,
            "{},{},{},{},{},{},{}",
            h.step,
            cell(Some(h.time_s)),
            cell(Some(h.mean)),
            cell(Some(h.p5)),
            cell(Some(h.min)),
            cell(Some(h.fraction_at_target)),
            cell(h.rmse)
        );
    }
    Ok(csv_attachment(&format!("mission-{id}-series.csv"), csv))
}

/// A step of the fleet's trajectories; default the latest.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StepQuery {
    #[serde(default)]
    pub step: Option<u64>,
}

/// Where every agent was at a step and the plans it held (the nearest earlier archived step if
/// that one was thinned away; the answer says which).
#[utoipa::path(get, path = "/api/missions/{id}/trajectories", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), StepQuery),
    responses((status = 200, body = FleetAt), (status = 404, body = ErrorBody)))]
pub async fn trajectories(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<StepQuery>,
) -> ApiResult<Json<FleetAt>> {
    let m = app.mission(id)?;
    let core = m.core();
    let k = q.step.unwrap_or(core.step);
    if k > core.step {
        return Err(ApiError::not_found(format!(
            "step {k} is not ready (the latest is {})",
            core.step
        ))
        .with_field("step"));
    }
    let a = core.archive.at(k).ok_or_else(|| {
        ApiError::not_found(format!("step {k} is not archived")).with_field("step")
    })?;
    Ok(Json(FleetAt {
        step: a.step,
        time_s: a.time_s,
        agents: a
            .agents
            .iter()
            .enumerate()
            .map(|(i, g)| {
                let t = g.trace();
                AgentAt {
                    agent: i as u32,
                    position: t.position,
                    committed: t.committed,
                    nominal: t.nominal,
                }
            })
            .collect(),
    }))
}

/// Bounds of the fleet's series: archived steps `from ≤ k ≤ to` (both optional).
#[derive(Debug, Clone, Copy, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct StepRange {
    /// The first step (default 0).
    #[serde(default)]
    pub from: Option<u64>,
    /// The last step (default the latest).
    #[serde(default)]
    pub to: Option<u64>,
}

impl StepRange {
    /// 400 naming `from` when the range is empty (`from > to`).
    fn check(self) -> ApiResult<Self> {
        match (self.from, self.to) {
            (Some(f), Some(t)) if f > t => Err(ApiError::bad_request(format!(
                "from ({f}) is after to ({t})"
            ))
            .with_field("from")),
            _ => Ok(self),
        }
    }

    fn holds(&self, k: u64) -> bool {
        self.from.is_none_or(|f| k >= f) && self.to.is_none_or(|t| k <= t)
    }
}

/// The archived steps of `range`, as the fleet's series (copied under the mission's lock).
fn fleet_series(app: &App, id: u64, range: StepRange) -> ApiResult<Vec<FleetSeriesStep>> {
    let range = range.check()?;
    let m = app.mission(id)?;
    let core = m.core();
    let widen2 = |p: [f32; 2]| [p[0] as f64, p[1] as f64];
    Ok(core
        .archive
        .steps()
        .iter()
        .filter(|s| range.holds(s.step))
        .map(|s| FleetSeriesStep {
            step: s.step,
            time_s: s.time_s,
            agents: s
                .agents
                .iter()
                .enumerate()
                .map(|(i, a)| AgentSeriesPoint {
                    agent: i as u32,
                    position: a.position.map(widen2),
                    battery: a.battery.map(f64::from),
                    status: a.status,
                    commits: a.counts.commits,
                    holds: a.counts.holds,
                    readings: a.counts.readings,
                    readings_refused: a.counts.readings_refused,
                    readings_late: a.counts.readings_late,
                })
                .collect(),
        })
        .collect())
}

/// Every agent at every archived step (`?from=&to=` bound the steps): position, battery, state
/// and counters, for charts and replay after a reload. A long mission's archive is evenly thinned
/// (see the map routes), and so is this series.
#[utoipa::path(get, path = "/api/missions/{id}/agents/series", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), StepRange),
    responses((status = 200, body = Vec<FleetSeriesStep>), (status = 400, body = ErrorBody), (status = 404, body = ErrorBody)))]
pub async fn agents_series(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<StepRange>,
) -> ApiResult<Json<Vec<FleetSeriesStep>>> {
    fleet_series(&app, id, q).map(Json)
}

/// The same series as CSV, one row per (step, agent), for download:
/// `step,time_s,agent,x_m,y_m,battery,state,commits,holds,readings,readings_refused,readings_late`
/// (an unknown position or battery is an empty cell).
#[utoipa::path(get, path = "/api/missions/{id}/agents/series.csv", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), StepRange),
    responses(
        (status = 200, description = "CSV with a header row", content_type = "text/csv", body = String),
        (status = 400, body = ErrorBody),
        (status = 404, body = ErrorBody),
    ))]
pub async fn agents_series_csv(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<StepRange>,
) -> ApiResult<Response> {
    use std::fmt::Write as _;
    let series = fleet_series(&app, id, q)?;
    let mut csv = String::from(
        "step,time_s,agent,x_m,y_m,battery,state,commits,holds,readings,readings_refused,readings_late\n",
    );
    let cell = |v: Option<f64>| {
        v.filter(|x| x.is_finite())
            .map_or(String::new(), |x| x.to_string())
    };
    for s in &series {
        for a in &s.agents {
            let state = match a.status {
                AgentStatus::Active => "active",
                AgentStatus::Lost => "lost",
                AgentStatus::Finished => "finished",
            };
            let _ = writeln!(
                csv,
                "{},{},{},{},{},{},{},{},{},{},{},{}",
                s.step,
                cell(Some(s.time_s)),
                a.agent,
                cell(a.position.map(|p| p[0])),
                cell(a.position.map(|p| p[1])),
                cell(a.battery),
                state,
                a.commits,
                a.holds,
                a.readings,
                a.readings_refused,
                a.readings_late
            );
        }
    }
    Ok(csv_attachment(&format!("mission-{id}-drones.csv"), csv))
}

/// A CSV body served as a download named `filename`.
fn csv_attachment(filename: &str, csv: String) -> Response {
    let disposition = format!("attachment; filename=\"{filename}\"");
    let mut headers = HeaderMap::new();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/csv; charset=utf-8"),
    );
    if let Ok(v) = HeaderValue::from_str(&disposition) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    (headers, csv).into_response()
}

/// Query of a recording.
#[derive(Debug, Clone, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct RecordingQuery {
    /// Log the map images every `every` steps (default 1: all); drones and series every step.
    #[serde(default)]
    pub every: Option<usize>,
}

/// The mission as a Rerun recording (`.rrd`; open with `rerun FILE.rrd`) of every archived step:
/// the clarity, speed, error and σ maps, the drones with their trails and plans, and the series, on
/// the `mission_time` timeline (the layout of clarity_server::recording, as `clarity-sim run
/// --record` writes it).
#[utoipa::path(get, path = "/api/missions/{id}/recording.rrd", tag = "queries",
    params(("id" = u64, Path, description = "mission id"), RecordingQuery),
    responses(
        (status = 200, description = "a Rerun recording", content_type = "application/octet-stream", body = Vec<u8>),
        (status = 404, body = ErrorBody),
        (status = 503, description = "the mission has no step yet", body = ErrorBody),
    ))]
pub async fn recording(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    QueryParams(q): QueryParams<RecordingQuery>,
) -> ApiResult<Response> {
    let every = match q.every {
        Some(0) => return Err(ApiError::invalid("every", "every must be at least 1")),
        e => e.unwrap_or(1),
    };
    let m = app.mission(id)?;
    // At most MAX_RECORDINGS recordings are built and sent at once: each takes a copy of the
    // archive and its encoding (105 MB for a 2 h demo mission); the place is held until the last
    // byte is sent (a client that stops reading is cut off by the write timeout).
    let permit = app.recordings.clone().try_acquire_owned().map_err(|_| {
        ApiError::new(
            axum::http::StatusCode::TOO_MANY_REQUESTS,
            format!(
                "the server already builds {} recordings at once; retry when one is done",
                super::runtime::MAX_RECORDINGS
            ),
        )
    })?;
    // A copy of the archive (f32 maps, 46 MB for a 2 h demo mission) so that the encoding runs
    // without the mission's lock.
    let (grid, zones, steps, history) = {
        let core = m.core();
        (
            core.grid.clone(),
            core.spec.safety.no_fly.clone(),
            core.archive.steps().to_vec(),
            core.history.clone(),
        )
    };
    if steps.is_empty() {
        return Err(ApiError::unavailable("the mission has no step yet"));
    }
    let bytes = tokio::task::spawn_blocking(move || {
        encode_recording(&grid, &zones, &steps, &history, every)
    })
    .await
    .map_err(|e| ApiError::internal(e.to_string()))?
    .map_err(|e| ApiError::internal(format!("recording mission {id}: {e}")))?;
    let mut headers = HeaderMap::new();
    headers.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/octet-stream"),
    );
    if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"mission-{id}.rrd\"")) {
        headers.insert(header::CONTENT_DISPOSITION, v);
    }
    if let Ok(v) = HeaderValue::from_str(&bytes.len().to_string()) {
        headers.insert(header::CONTENT_LENGTH, v);
    }
    let bytes = axum::body::Bytes::from(bytes);
    const CHUNK: usize = 1 << 20;
    let chunks: Vec<axum::body::Bytes> = (0..bytes.len().div_ceil(CHUNK))
        .map(|i| bytes.slice(i * CHUNK..((i + 1) * CHUNK).min(bytes.len())))
        .collect();
    let body = futures_util::stream::iter(chunks).map(move |c| {
        let _held = &permit;
        Ok::<_, Infallible>(c)
    });
    Ok((headers, axum::body::Body::from_stream(body)).into_response())
}

/// The `.rrd` bytes of archived steps.
fn encode_recording(
    grid: &crate::model::grid::Grid,
    zones: &[crate::api::NoFlyZone],
    steps: &[ArchivedStep],
    history: &[HistoryPoint],
    every: usize,
) -> Result<Vec<u8>, RecordError> {
    let options = RecorderOptions {
        every,
        ..RecorderOptions::default()
    };
    let (mut recorder, storage) = Recorder::in_memory("clarity-server", options)?;
    for s in steps {
        let clarity = widen(&s.clarity);
        let variance = s.variance();
        let mean: Vec<Vec<f64>> = s.mean.iter().map(|m| widen(m)).collect();
        let truth: Option<Vec<Vec<f64>>> = s
            .truth
            .as_ref()
            .map(|t| t.iter().map(|c| widen(c)).collect());
        let mean_refs: Vec<&[f64]> = mean.iter().map(Vec::as_slice).collect();
        let truth_refs: Option<Vec<&[f64]>> = truth
            .as_ref()
            .map(|t| t.iter().map(Vec::as_slice).collect());
        let drones: Vec<DroneTrace> = s.agents.iter().map(ArchivedAgent::trace).collect();
        let h = history
            .binary_search_by_key(&s.step, |h| h.step)
            .ok()
            .map(|i| &history[i]);
        let series = SeriesPoint {
            mean_clarity: h.map_or(f64::NAN, |h| h.mean),
            p5_clarity: h.map_or(f64::NAN, |h| h.p5),
            min_clarity: h.map_or(f64::NAN, |h| h.min),
            rmse: h.and_then(|h| h.rmse).unwrap_or(f64::NAN),
            rmse_speed: truth_refs
                .as_deref()
                .map_or(f64::NAN, |t| rmse_speed(&mean_refs, t)),
            min_separation: min_separation(&drones),
        };
        recorder.record(&RecordFrame {
            time_s: s.time_s,
            grid,
            clarity: &clarity,
            variance: &variance,
            mean: &mean_refs,
            truth: truth_refs.as_deref(),
            drones: &drones,
            zones,
            series,
        })?;
    }
    recorder.finish()?;
    storage
        .drain_as_bytes()
        .map_err(|e| RecordError::Encode(e.to_string()))
}

/// Server-sent events: `step` (a `StepEvent`) after every step; `lagged` (`{"missed": n}`) when
/// this client fell behind and events were dropped for it; the stream then goes on.
#[utoipa::path(get, path = "/api/missions/{id}/events", tag = "queries",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, description = "an SSE stream of `step` events", content_type = "text/event-stream", body = StepEvent)))]
pub async fn events(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
    poll: super::polls::PollPermit,
) -> ApiResult<Sse<impl Stream<Item = Result<Event, Infallible>>>> {
    let m = app.mission(id)?;
    let rx = m.events.subscribe();
    let mut shutdown = app.shutdown.subscribe();
    let mut deleted = m.deleted_watch();
    let ended = async move {
        tokio::select! {
            _ = shutdown.wait_for(|v| *v) => {},
            _ = deleted.wait_for(|v| *v) => {},
        }
    };
    let stream = BroadcastStream::new(rx)
        .map(move |item| {
            // The stream holds its place among the long-lived requests while it lasts.
            let _held = &poll;
            Ok(match item {
                Ok(ev) => Event::default()
                    .event("step")
                    .id(ev.step.to_string())
                    .json_data(&*ev)
                    .unwrap_or_else(|_| Event::default().event("error")),
                Err(BroadcastStreamRecvError::Lagged(n)) => Event::default()
                    .event("lagged")
                    .data(format!("{{\"missed\":{n}}}")),
            })
        })
        .take_until(ended);
    Ok(Sse::new(stream).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}
