//! The HTTP face of the server (feature `http`): the mission API of server/docs/api.md, the
//! dashboard's static files, `/healthz`, `/metrics` and `/api/openapi.json`.
//!
//! - [`runtime`]: the registry of missions and each mission's driver (clock, filter steps) around
//!   the mission layer's lockstep state machine (`mission::lockstep`).
//! - [`missions`], [`agents`], [`queries`]: the handlers; [`auth`]: tokens; [`error`]: the one
//!   error type and the extractors that validate requests; [`fleet`]: launched agent processes.
//! - [`store`]: the SQLite journal every mission is written to and restored from.
//! - [`limit`]: the per-agent rate limit; [`strict`]: request bodies read as their schemas say.
//! - [`polls`]: the bound on long polls and event streams per client and in total.
//! - [`serve`]: the accept loop: header, idle, body and write timeouts, the connection limit.
//!
//! Invariants: handlers never block a worker on the filter (it runs on the blocking pool); a
//! refused request changes nothing; every route is declared once, with its OpenAPI description,
//! through `utoipa_axum::routes!`.

pub mod agents;
pub mod analysis;
pub mod auth;
pub mod error;
pub mod fleet;
pub mod limit;
pub mod missions;
pub mod polls;
pub mod queries;
pub mod runtime;
pub mod serve;
pub mod store;
pub mod strict;

use std::fmt::Write as _;
use std::sync::Arc;

use axum::Json;
use axum::Router;
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{Method, StatusCode, header};
use axum::response::IntoResponse;
use axum::routing::get;
use serde::Serialize;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
use utoipa::{Modify, OpenApi};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

pub use runtime::{App, ServerConfig};

use error::ApiError;

/// Largest request body (bytes): a truth upload of a large grid fits.
pub const BODY_LIMIT: usize = 16 << 20;

#[derive(OpenApi)]
#[openapi(
    info(
        title = "Clarity",
        description = "Multi-robot information-gathering missions: the mission server's API (server/docs/api.md)."
    ),
    modifiers(&BearerAuth),
    // Used by query parameters only, which utoipa does not collect schemas from.
    components(schemas(queries::MapFormat, crate::api::StepFormat)),
    tags(
        (name = "missions", description = "Mission setup (admin token)"),
        (name = "agents", description = "Agent registration and status"),
        (name = "lockstep", description = "Measurements, steps, proposals, truth (agent tokens)"),
        (name = "queries", description = "Maps, points, statistics, history, events"),
        (name = "fleet", description = "Agent processes launched by the server"),
        (name = "ops", description = "Health and metrics"),
    )
)]
struct ApiDoc;

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

#[derive(Serialize, utoipa::ToSchema)]
struct Health {
    status: &'static str,
    version: &'static str,
}

/// Liveness.
#[utoipa::path(get, path = "/healthz", tag = "ops", responses((status = 200, body = Health)))]
async fn healthz() -> impl IntoResponse {
    (
        [(header::CACHE_CONTROL, "no-store")],
        Json(Health {
            status: "ok",
            version: env!("CARGO_PKG_VERSION"),
        }),
    )
}

/// Prometheus text: steps, measurements, assimilation time and agents by state, per mission.
#[utoipa::path(get, path = "/metrics", tag = "ops",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain", body = String)))]
async fn metrics(State(app): State<Arc<App>>) -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        metrics_text(&app),
    )
}

/// One mission's share of `/metrics`, read under its lock once.
struct MissionSample {
    id: u64,
    metrics: crate::mission::lockstep::MissionMetrics,
    /// Agents active, lost, finished.
    agents: [usize; 3],
    pending: usize,
    refused: Vec<AgentRefusals>,
}

/// One agent's readings refused over the mission, and of them those that came late.
struct AgentRefusals {
    refused: u64,
    late: u64,
}

/// The per-mission counters and gauges of `/metrics`: name, type, help, value.
type MissionFamily = (
    &'static str,
    &'static str,
    &'static str,
    fn(&MissionSample) -> u64,
);

const MISSION_FAMILIES: [MissionFamily; 5] = [
    (
        "clarity_steps_total",
        "counter",
        "Steps closed (refused ones included).",
        |m| m.metrics.steps,
    ),
    (
        "clarity_steps_refused_total",
        "counter",
        "Steps whose update the filter refused (closed on the last good state).",
        |m| m.metrics.steps_refused,
    ),
    (
        "clarity_measurements_total",
        "counter",
        "Readings accepted (duplicates not counted).",
        |m| m.metrics.measurements,
    ),
    (
        "clarity_duplicate_measurements_total",
        "counter",
        "Readings received again with the same content (ignored).",
        |m| m.metrics.duplicates,
    ),
    (
        "clarity_pending_measurements",
        "gauge",
        "Readings accepted and not yet assimilated.",
        |m| m.pending as u64,
    ),
];

/// The per-agent counters of `/metrics`: name, help, value.
type AgentFamily = (&'static str, &'static str, fn(&AgentRefusals) -> u64);

const AGENT_FAMILIES: [AgentFamily; 2] = [
    (
        "clarity_readings_refused_total",
        "Readings refused, per agent (over the mission).",
        |r| r.refused,
    ),
    (
        "clarity_readings_late_total",
        "Readings refused because their step had closed, per agent (over the mission).",
        |r| r.late,
    ),
];

fn metrics_text(app: &App) -> String {
    let missions: Vec<MissionSample> = app
        .missions()
        .iter()
        .map(|m| {
            let c = m.core();
            MissionSample {
                id: m.id,
                metrics: c.metrics.clone(),
                agents: c.agent_counts(),
                pending: c.pending(),
                refused: c
                    .agents
                    .iter()
                    .map(|a| AgentRefusals {
                        refused: a.readings_refused,
                        late: a.readings_late,
                    })
                    .collect(),
            }
        })
        .collect();
    let mut out = String::new();
    let family = |out: &mut String, name: &str, kind: &str, help: &str| {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} {kind}");
    };
    for (name, kind, help, value) in MISSION_FAMILIES {
        family(&mut out, name, kind, help);
        for m in &missions {
            let _ = writeln!(out, "{name}{{mission=\"{}\"}} {}", m.id, value(m));
        }
    }
    family(
        &mut out,
        "clarity_assimilation_seconds",
        "histogram",
        "Wall time of one step of the filter (assimilation, prediction, maps).",
    );
    for MissionSample { id, metrics: m, .. } in &missions {
        for (le, count) in crate::mission::lockstep::BUCKETS.iter().zip(m.buckets) {
            let _ = writeln!(
                out,
                "clarity_assimilation_seconds_bucket{{mission=\"{id}\",le=\"{le}\"}} {count}"
            );
        }
        let _ = writeln!(
            out,
            "clarity_assimilation_seconds_bucket{{mission=\"{id}\",le=\"+Inf\"}} {}\n\
             clarity_assimilation_seconds_sum{{mission=\"{id}\"}} {}\n\
             clarity_assimilation_seconds_count{{mission=\"{id}\"}} {}",
            m.seconds_count, m.seconds_sum, m.seconds_count
        );
    }
    for (name, help, value) in AGENT_FAMILIES {
        family(&mut out, name, "counter", help);
        for m in &missions {
            for (agent, r) in m.refused.iter().enumerate() {
                let _ = writeln!(
                    out,
                    "{name}{{mission=\"{}\",agent=\"{agent}\"}} {}",
                    m.id,
                    value(r)
                );
            }
        }
    }
    family(&mut out, "clarity_agents", "gauge", "Agents by state.");
    for m in &missions {
        for (state, n) in ["active", "lost", "finished"].iter().zip(m.agents) {
            let _ = writeln!(
                out,
                "clarity_agents{{mission=\"{}\",state=\"{state}\"}} {n}",
                m.id
            );
        }
    }
    out
}

/// The dashboard's files: only regular files inside `--web` are served. A path with a segment
/// that starts with a dot (`.git`, `.env`, `%2e%2e`), or that goes through a symbolic link, is 404.
async fn static_guard(
    State(dir): State<Arc<std::path::PathBuf>>,
    req: axum::extract::Request,
    next: axum::middleware::Next,
) -> axum::response::Response {
    let hidden = || ApiError::not_found("no such file").into_response();
    let mut path = (*dir).clone();
    let mut segments = Vec::new();
    for raw in req.uri().path().split('/').filter(|s| !s.is_empty()) {
        let Some(segment) = percent_decoded(raw) else {
            return hidden();
        };
        if segment.starts_with('.') || segment.contains(['/', '\\', '\0']) {
            return hidden();
        }
        segments.push(segment);
    }
    for segment in &segments {
        path.push(segment);
        match std::fs::symlink_metadata(&path) {
            Ok(m) if m.file_type().is_symlink() => return hidden(),
            Ok(_) => {}
            // Absent: the file service answers 404.
            Err(_) => return next.run(req).await,
        }
    }
    // A folder is served as its index.html: that must be a regular file too.
    if std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir()) {
        let index = path.join("index.html");
        if std::fs::symlink_metadata(&index).is_ok_and(|m| !m.is_file()) {
            return hidden();
        }
    }
    next.run(req).await
}

/// A path segment with its %XX escapes decoded, if it is valid UTF-8.
fn percent_decoded(segment: &str) -> Option<String> {
    let bytes = segment.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'%' {
            let hex = segment.get(i + 1..i + 3)?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(bytes[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

async fn api_not_found() -> ApiError {
    ApiError::not_found("no such API route")
}

/// A route that exists, asked with another method (axum adds the `Allow` header).
async fn method_not_allowed(method: Method) -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        format!("{method} is not a method of this route (see the Allow header)"),
    )
}

/// The routes and their OpenAPI document (the source of truth for the wire types).
pub fn routes() -> (Router<Arc<App>>, utoipa::openapi::OpenApi) {
    OpenApiRouter::with_openapi(ApiDoc::openapi())
        .routes(routes!(healthz))
        .routes(routes!(metrics))
        .routes(routes!(missions::create_mission, missions::list_missions))
        .routes(routes!(missions::get_mission, missions::delete_mission))
        .routes(routes!(missions::pause_mission))
        .routes(routes!(missions::resume_mission))
        .routes(routes!(
            missions::launch_fleet,
            missions::get_fleet,
            missions::stop_fleet
        ))
        .routes(routes!(agents::register_agent, agents::list_agents))
        .routes(routes!(agents::rejoin))
        .routes(routes!(agents::heartbeat))
        .routes(routes!(agents::propose))
        .routes(routes!(agents::post_measurements))
        .routes(routes!(agents::get_step))
        .routes(routes!(agents::put_truth))
        .routes(routes!(queries::clarity_map))
        .routes(routes!(queries::mean_map))
        .routes(routes!(queries::variance_map))
        .routes(routes!(queries::truth_map))
        .routes(routes!(queries::error_map))
        .routes(routes!(queries::point))
        .routes(routes!(queries::stats))
        .routes(routes!(queries::history))
        .routes(routes!(queries::series_csv))
        .routes(routes!(queries::recording))
        .routes(routes!(queries::trajectories))
        .routes(routes!(queries::agents_series))
        .routes(routes!(queries::agents_series_csv))
        .routes(routes!(queries::events))
        .routes(routes!(analysis::perceivability))
        .routes(routes!(analysis::dwell))
        .split_for_parts()
}

/// The OpenAPI document.
pub fn openapi() -> utoipa::openapi::OpenApi {
    routes().1
}

/// The whole service: API, OpenAPI document, dashboard files, read access control.
pub fn router(app: Arc<App>) -> Router {
    let (api, doc) = routes();
    let doc = Arc::new(doc);
    let limit = Arc::new(limit::RateLimit::new(
        app.config.agent_rate,
        app.config.agent_burst,
    ));
    let web = axum::routing::get_service(tower_http::services::ServeDir::new(&app.config.web_dir))
        .layer(axum::middleware::from_fn_with_state(
            Arc::new(app.config.web_dir.clone()),
            static_guard,
        ));
    api.route(
        "/api/openapi.json",
        get(move || {
            let doc = doc.clone();
            async move { Json((*doc).clone()) }
        }),
    )
    .route("/api", axum::routing::any(api_not_found))
    .route("/api/{*rest}", axum::routing::any(api_not_found))
    // After every route: it applies to the routes already added.
    .method_not_allowed_fallback(method_not_allowed)
    .fallback_service(web)
    .layer(DefaultBodyLimit::max(BODY_LIMIT))
    .layer(axum::middleware::from_fn_with_state(
        (app.clone(), limit),
        limit::agent_rate,
    ))
    .layer(axum::middleware::from_fn_with_state(
        app.clone(),
        auth::read_guard,
    ))
    .with_state(app)
}

#[cfg(test)]
mod tests {
    use serde_json::Value;

    /// Every `$ref` of `v`.
    fn refs<'a>(v: &'a Value, out: &mut Vec<&'a str>) {
        match v {
            Value::Object(m) => {
                for (k, x) in m {
                    match (k.as_str(), x) {
                        ("$ref", Value::String(r)) => out.push(r),
                        _ => refs(x, out),
                    }
                }
            }
            Value::Array(a) => a.iter().for_each(|x| refs(x, out)),
            _ => {}
        }
    }

    #[test]
    fn every_schema_reference_of_the_openapi_document_resolves() {
        let doc = serde_json::to_value(super::openapi()).unwrap();
        let mut found = Vec::new();
        refs(&doc, &mut found);
        assert!(found.len() > 50, "only {} references", found.len());
        let dangling: Vec<_> = found
            .into_iter()
            .filter(|r| {
                let path = r.strip_prefix("#/").unwrap_or(r);
                path.split('/')
                    .try_fold(&doc, |v, key| v.get(key))
                    .is_none()
            })
            .collect();
        assert!(dangling.is_empty(), "dangling references: {dangling:?}");
    }
}
