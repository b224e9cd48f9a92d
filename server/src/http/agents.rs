//! Agents and the lockstep protocol: registration, heartbeats, rejoining, measurements, step
//! states, proposals and the truth of simulated missions.

use std::sync::Arc;
use std::time::Duration;

use axum::Json;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::api::{
    AgentCredentials, AgentView, ClockSpec, ErrorBody, MeasurementAck, MeasurementBatch, Proposal,
    ProposalOutcome, RegisterAgent, Rejoined, StepFormat, StepQuery, StepState, Telemetry,
    TruthUpload,
};

use super::auth::{Admin, MissionCaller, hash_token, new_token};
use super::error::{ApiError, ApiResult, Body, PathParams, QueryParams};
use super::polls::PollPermit;
use super::runtime::App;
use crate::mission::lockstep::{Change, Effect, ProposalCheck};
use crate::mission::refusal::Refusal;

/// How long `GET .../steps/{k}` waits before answering 204 (the client asks again).
pub const STEP_POLL: Duration = Duration::from_secs(25);
/// How long a proposal waits for arbitration beyond the mission's deadline before 503.
pub const PROPOSAL_SLACK: Duration = Duration::from_secs(30);

/// Registers an agent; its index is its registration order. The token is shown only here.
#[utoipa::path(post, path = "/api/missions/{id}/agents", tag = "agents",
    params(("id" = u64, Path, description = "mission id")),
    request_body = RegisterAgent,
    responses((status = 201, body = AgentCredentials), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn register_agent(
    State(app): State<Arc<App>>,
    _admin: Admin,
    PathParams(id): PathParams<u64>,
    Body(req): Body<RegisterAgent>,
) -> ApiResult<(StatusCode, Json<AgentCredentials>)> {
    let m = app.mission(id)?;
    let token = new_token();
    let effect = m
        .check_and_change(|core| {
            core.check_register(req.name.as_deref())?;
            Ok(Change::RegisterAgent {
                name: req.name,
                token_hash: hash_token(&token),
            })
        })
        .await?;
    match effect {
        Effect::Registered { agent, first_step } => Ok((
            StatusCode::CREATED,
            Json(AgentCredentials {
                agent,
                token,
                first_step,
            }),
        )),
        _ => Err(ApiError::internal("registration produced no credentials")),
    }
}

/// Every agent: status, last telemetry, committed plan and trail.
#[utoipa::path(get, path = "/api/missions/{id}/agents", tag = "agents",
    params(("id" = u64, Path, description = "mission id")),
    responses((status = 200, body = Vec<AgentView>)))]
pub async fn list_agents(
    State(app): State<Arc<App>>,
    PathParams(id): PathParams<u64>,
) -> ApiResult<Json<Vec<AgentView>>> {
    Ok(Json(app.mission(id)?.core().agent_views()))
}

/// Marks a lost agent active again; it takes part from `first_step`.
#[utoipa::path(post, path = "/api/missions/{id}/agents/{agent}/rejoin", tag = "agents",
    params(("id" = u64, Path, description = "mission id"), ("agent" = u32, Path, description = "agent index")),
    responses((status = 200, body = Rejoined), (status = 409, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn rejoin(
    caller: MissionCaller,
    PathParams((_, agent)): PathParams<(u64, u32)>,
) -> ApiResult<Json<Rejoined>> {
    caller.agent(agent)?;
    let m = caller.mission;
    let effect = m
        .check_and_change(|core| {
            core.check_rejoin(agent)?;
            Ok(Change::Rejoin { agent })
        })
        .await?;
    match effect {
        Effect::Rejoined(first_step) => Ok(Json(Rejoined { agent, first_step })),
        _ => Err(ApiError::internal("rejoin produced no step")),
    }
}

/// The agent's telemetry.
#[utoipa::path(post, path = "/api/missions/{id}/agents/{agent}/heartbeat", tag = "agents",
    params(("id" = u64, Path, description = "mission id"), ("agent" = u32, Path, description = "agent index")),
    request_body = Telemetry,
    responses((status = 204, description = "recorded"), (status = 422, body = ErrorBody)),
    security(("bearer" = [])))]
pub async fn heartbeat(
    caller: MissionCaller,
    PathParams((_, agent)): PathParams<(u64, u32)>,
    Body(telemetry): Body<Telemetry>,
) -> ApiResult<StatusCode> {
    caller.agent(agent)?;
    let m = caller.mission;
    m.check_and_change(|core| {
        core.check_heartbeat(agent, &telemetry)?;
        Ok(Change::Heartbeat { agent, telemetry })
    })
    .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// A batch of the agent's readings. Idempotent on (agent, sequence): a reading already received
/// with the same content counts as a duplicate and changes nothing; with other content the whole
/// batch is refused (409). Any invalid reading refuses the whole batch. In lockstep, `step: k`
/// also reports step k to the barrier.
#[utoipa::path(post, path = "/api/missions/{id}/measurements", tag = "lockstep",
    params(("id" = u64, Path, description = "mission id")),
    request_body = MeasurementBatch,
    responses(
        (status = 200, body = MeasurementAck),
        (status = 403, description = "not this agent's token", body = ErrorBody),
        (status = 409, description = "a known reading with other content", body = ErrorBody),
        (status = 422, description = "an invalid reading, named by `field`", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn post_measurements(
    caller: MissionCaller,
    Body(batch): Body<MeasurementBatch>,
) -> ApiResult<Json<MeasurementAck>> {
    caller.agent(batch.agent)?;
    let m = caller.mission;
    let result = m
        .check_and_change(|core| {
            let (readings, duplicates) = core.check_readings(&batch)?;
            Ok(Change::Readings {
                agent: batch.agent,
                step: batch.step,
                readings,
                duplicates,
            })
        })
        .await;
    let effect = match result {
        Ok(e) => e,
        Err(e) => {
            // Every reading of a refused batch is refused: counted for the agent (the API and the
            // dashboard show it), never dropped in silence.
            let late = e.message.contains(crate::mission::lockstep::TOO_LATE);
            m.core()
                .count_refused(batch.agent, batch.readings.len() as u64, late);
            return Err(e);
        }
    };
    match effect {
        Effect::Ack(ack) => Ok(Json(ack)),
        _ => Err(ApiError::internal(
            "measurements produced no acknowledgement",
        )),
    }
}

/// The state of step k, once ready: clarity, plans, visits, statuses. Long-polls up to 25 s, then
/// answers 204 (ask again); 410 for a step no longer kept or one the mission will never reach.
/// `?format=f64` sends the maps as little-endian f64 after a JSON header
/// ([`StepState::to_f64_body`]).
#[utoipa::path(get, path = "/api/missions/{id}/steps/{k}", tag = "lockstep",
    params(("id" = u64, Path, description = "mission id"), ("k" = u64, Path, description = "step"),
        StepQuery),
    responses(
        (status = 200, description = "StepState JSON, or with `?format=f64` a little-endian u32 \
            length, that many bytes of StepState JSON with empty maps, then the clarity and each \
            mean component as little-endian f64", content(
            (StepState = "application/json"),
            (Vec<u8> = "application/octet-stream"))),
        (status = 204, description = "not ready yet: ask again"),
        (status = 410, body = ErrorBody),
    ))]
pub async fn get_step(
    State(app): State<Arc<App>>,
    PathParams((id, k)): PathParams<(u64, u64)>,
    QueryParams(q): QueryParams<StepQuery>,
    _poll: PollPermit,
) -> ApiResult<Response> {
    let m = app.mission(id)?;
    let found = m.wait_for(&app, STEP_POLL, |core| core.snapshot(k)).await?;
    Ok(match found {
        Some(s) => {
            let body = tokio::task::spawn_blocking(move || s.state_body(q.format))
                .await
                .map_err(|e| ApiError::internal(e.to_string()))?
                .map_err(|e| ApiError::internal(format!("step {k}: {e}")))?;
            let content_type = match q.format {
                StepFormat::Json => "application/json",
                StepFormat::F64 => "application/octet-stream",
            };
            (
                [(header::CONTENT_TYPE, content_type)],
                axum::body::Bytes::from_owner(body),
            )
                .into_response()
        }
        None => StatusCode::NO_CONTENT.into_response(),
    })
}

/// The agent's proposal for step k: the plan gatekeeper committed, or `null` if it held. Lockstep:
/// waits until every live agent has proposed for k or the deadline passed, then all proposals are
/// arbitrated in agent order. Idempotent per (agent, step).
#[utoipa::path(post, path = "/api/missions/{id}/agents/{agent}/proposals", tag = "lockstep",
    params(("id" = u64, Path, description = "mission id"), ("agent" = u32, Path, description = "agent index")),
    request_body = Proposal,
    responses(
        (status = 200, body = ProposalOutcome),
        (status = 409, description = "not the step being proposed, or the agent is lost", body = ErrorBody),
        (status = 503, description = "arbitration still pending: repeat the proposal", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn propose(
    State(app): State<Arc<App>>,
    caller: MissionCaller,
    PathParams((_, agent)): PathParams<(u64, u32)>,
    poll: PollPermit,
    Body(proposal): Body<Proposal>,
) -> ApiResult<Json<ProposalOutcome>> {
    caller.agent(agent)?;
    let m = caller.mission;
    let step = proposal.step;
    let deadline = match m.core().spec.clock {
        ClockSpec::Lockstep { deadline_s } => crate::mission::lockstep::seconds(deadline_s),
        _ => Duration::ZERO,
    };
    let mut decided = None;
    let effect = m
        .check_and_change(|core| {
            Ok(match core.check_propose(agent, step, &proposal.plan)? {
                ProposalCheck::Decided(o) => {
                    decided = Some(o);
                    Change::Touch { agent }
                }
                ProposalCheck::Waiting => Change::Touch { agent },
                ProposalCheck::New => Change::Propose {
                    agent,
                    step,
                    plan: proposal.plan,
                },
            })
        })
        .await?;
    if let Some(o) = decided {
        return Ok(Json(o));
    }
    if let Effect::Proposed(Some(o)) = effect {
        return Ok(Json(o));
    }
    // Waiting for the arbitration: a long poll like any other.
    let _poll = poll;
    let outcome = m
        .wait_for(&app, deadline + PROPOSAL_SLACK, |core| {
            if let Some(o) = core.outcome(agent, step) {
                return Ok(Some(o));
            }
            if core.proposal_dropped(agent, step) {
                return Err(Refusal::conflict(format!(
                    "step {step} moved on without deciding agent {agent}'s proposal"
                )));
            }
            Ok(None)
        })
        .await?;
    outcome.map(Json).ok_or_else(|| {
        ApiError::unavailable(format!(
            "the proposals of step {step} are not arbitrated yet (the mission may be paused); \
             repeat the same proposal"
        ))
    })
}

/// The true field of a simulated mission at a step, posted by one of its agents.
#[utoipa::path(put, path = "/api/missions/{id}/truth", tag = "lockstep",
    params(("id" = u64, Path, description = "mission id")),
    request_body = TruthUpload,
    responses(
        (status = 204, description = "kept"),
        (status = 409, description = "not a simulated mission, or the step is not ready", body = ErrorBody),
        (status = 422, body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn put_truth(
    caller: MissionCaller,
    Body(upload): Body<TruthUpload>,
) -> ApiResult<StatusCode> {
    // Any agent of the mission, or the admin (checked by the extractor before the body is read).
    let m = caller.mission;
    m.check_and_change(|core| {
        core.check_truth(&upload)?;
        Ok(Change::Truth {
            step: upload.step,
            components: upload.components,
        })
    })
    .await?;
    Ok(StatusCode::NO_CONTENT)
}
