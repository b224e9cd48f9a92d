//! Missions: create, list, read, delete, pause, resume; and fleet launch.

use std::sync::Arc;

use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;

use crate::api::{ErrorBody, FleetRequest, FleetStart, FleetView, MissionSpec, MissionView};

use super::auth::{Admin, hash_token, new_token};
use super::error::{ApiError, ApiResult, Body, PathParams};
use super::fleet::{Launch, is_executable};
use super::runtime::App;
use crate::mission::lockstep::{Change, Effect};
use crate::mission::refusal::Refusal;

/// Creates a mission; step 0 is ready at once.
#[utoipa::path(post, path = "/api/missions", tag = "missions",
    request_body = MissionSpec,
    responses(
        (status = 201, description = "created", body = MissionView),
        (status = 400, description = "not JSON", body = ErrorBody),
        (status = 401, description = "no token", body = ErrorBody),
        (status = 403, description = "not the admin token", body = ErrorBody),
        (status = 422, description = "invalid; `field` names the JSON path", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn create_mission(
    State(app): State<Arc<App>>,
    _admin: Admin,
    Body(spec): Body<MissionSpec>,
) -> ApiResult<(StatusCode, Json<MissionView>)> {
    let handle = app.create(spec).await?;
    let view = handle.core().view();
    Ok((StatusCode::CREATED, Json(view)))
}

/// Every mission.
#[utoipa::path(get, path = "/api/missions", tag = "missions",
    responses((status = 200, body = Vec<MissionView>)))]
pub async fn list_missions(State(app): State<Arc<App>>) -> Json<Vec<MissionView>> {
    Json(app.missions().iter().map(|m| m.core().view()).collect())
}

/// One mission.
#[utoipa::path(get, path = "/api/missions/{id}", tag = "missions",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = MissionView), (status = 404, body = ErrorBody)))]
pub async fn get_mission(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<MissionView>> {
    Ok(Json(app.mission(id)?.core().view()))
}

/// Deletes a mission and stops its fleet.
#[utoipa::path(delete, path = "/api/missions/{id}", tag = "missions",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 204, description = "deleted"), (status = 404, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn delete_mission(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
) -> ApiResult<StatusCode> {
    app.delete(id).await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Pauses the mission's clock (deadlines stop; proposals and readings are still taken).
#[utoipa::path(post, path = "/api/missions/{id}/pause", tag = "missions",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = MissionView), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn pause_mission(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<MissionView>> {
    let m = app.mission(id)?;
    m.check_and_change(|core| core.check_pause().map(|()| Change::Pause))
        .await?;
    Ok(Json(m.core().view()))
}

/// Resumes a paused mission; running deadlines start again in full.
#[utoipa::path(post, path = "/api/missions/{id}/resume", tag = "missions",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = MissionView), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn resume_mission(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<MissionView>> {
    let m = app.mission(id)?;
    m.check_and_change(|core| core.check_pause().map(|()| Change::Resume))
        .await?;
    Ok(Json(m.core().view()))
}

/// Registers `count` agents and starts one agent process for each:
/// `clarity-agent --server URL --mission ID --agent I --token TOKEN --controller C [--start X,Y]`.
#[utoipa::path(post, path = "/api/missions/{id}/fleet", tag = "fleet",
    params(("id" = u64, Path, description = "mission id")),
    request_body = FleetRequest,
    responses(
        (status = 201, body = FleetView),
        (status = 422, body = ErrorBody),
        (status = 503, description = "the agent binary is missing", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn launch_fleet(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
    Body(req): Body<FleetRequest>,
) -> ApiResult<(StatusCode, Json<FleetView>)> {
    let m = app.mission(id)?;
    {
        let core = m.core();
        req.validate(core.grid.domain())?;
        core.not_finished()?;
    }
    let bin = &app.config.agent_bin;
    if !is_executable(bin) {
        return Err(ApiError::unavailable(format!(
            "the agent binary {} does not exist or is not executable: build it with \
             `cargo build --release --bins` (clarity-agent next to clarity-server), \
             or start the server with --agent-bin PATH",
            bin.display()
        )));
    }
    // Every agent of the fleet is registered under one hold of the mission's lock, after the
    // agent limit was checked under it: concurrent launches cannot pass the limit together.
    let count = req.count as usize;
    let tokens: Vec<String> = (0..count).map(|_| new_token()).collect();
    let mut fleet_size = 0;
    let effects = m
        .check_and_change_all(|core| {
            core.not_finished()?;
            if core.agents.len() + count > crate::mission::lockstep::MAX_AGENTS {
                return Err(Refusal::invalid(
                    "count",
                    format!(
                        "mission {id} has {} agents; {count} more would pass the limit of {} agents per mission",
                        core.agents.len(),
                        crate::mission::lockstep::MAX_AGENTS
                    ),
                ));
            }
            core.check_register(None)?;
            fleet_size = core.agents.len() + count;
            Ok(tokens
                .iter()
                .enumerate()
                .map(|(i, token)| Change::RegisterAgent {
                    name: Some(format!("fleet-{i}")),
                    token_hash: hash_token(token),
                })
                .collect())
        })
        .await?;
    for (i, (effect, token)) in effects.into_iter().zip(tokens).enumerate() {
        let Effect::Registered { agent, .. } = effect else {
            return Err(ApiError::internal("registration produced no credentials"));
        };
        let launch = Launch {
            server: app.config.public_addr,
            mission: id,
            agent,
            token,
            controller: req.controller,
            fleet_size,
            start: match &req.start {
                FleetStart::FromBase => None,
                FleetStart::Positions(p) => Some(p[i]),
            },
        };
        m.fleet.spawn(bin, &launch).map_err(|e| {
            ApiError::internal(format!(
                "starting {} for agent {} failed: {e}",
                bin.display(),
                agent
            ))
        })?;
    }
    Ok((
        StatusCode::CREATED,
        Json(FleetView {
            processes: m.fleet.list(),
        }),
    ))
}

/// The launched processes.
#[utoipa::path(get, path = "/api/missions/{id}/fleet", tag = "fleet",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = FleetView)))]
pub async fn get_fleet(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<FleetView>> {
    Ok(Json(FleetView {
        processes: app.mission(id)?.fleet.list(),
    }))
}

/// Stops the launched processes (SIGTERM, SIGKILL after 5 s) and waits for them.
#[utoipa::path(delete, path = "/api/missions/{id}/fleet", tag = "fleet",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = FleetView)),
    security(("bearer" = [])))]
pub async fn stop_fleet(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<FleetView>> {
    let m = app.mission(id)?;
    m.fleet.stop_all().await;
    Ok(Json(FleetView {
        processes: m.fleet.list(),
    }))
}
