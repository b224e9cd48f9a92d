//! Pre-flight analysis (thesis 5.1): `POST /api/analysis/perceivability` solves the HJB of
//! thesis (5.20) for a robot, a drift field and a measurable region, and answers with the (q*, T)
//! perceivability domain and, from a start state, the optimal trajectory; `POST
//! /api/analysis/dwell` answers with the energy-aware dwell time and its Pareto front (thesis
//! 5.1.3.1). The requests, answers and computations are [`crate::preflight::requests`]'s (the CLI uses the
//! same); these handlers add the token, the solver slot and the blocking pool.
//!
//! Both need the admin token (they are mission planning). The HJB solve runs on the blocking pool,
//! one at a time (a second concurrent request is a 503), and grids above [`MAX_MEMORY_BYTES`] or
//! [`MAX_NODE_UPDATES`] are refused with a 422 naming `grid` before any work. The dwell answer is
//! closed-form arithmetic and is computed inline.

use axum::Json;
use tokio::sync::Semaphore;

use crate::api::ErrorBody;
use crate::error::ModelError;
use crate::preflight::perceivability::PerceivabilityError;
pub use crate::preflight::requests::{
    AxisWire, DriftWire, DwellRequest, DwellView, GridWire, MAX_MEMORY_BYTES, MAX_NODE_UPDATES,
    MAX_TRAJECTORY_POINTS, ParetoPointView, PerceivabilityRequest, PerceivabilityView, RegionWire,
    RobotWire, SchemeWire, StartView, StartWire, TrajectoryPointView,
};
use crate::preflight::requests::{model_field, solve_perceivability};

use super::auth::Admin;
use super::error::{ApiError, ApiResult, Body};

/// One HJB solve at a time: the solver already uses every core.
static SOLVER: Semaphore = Semaphore::const_new(1);

fn refused(e: PerceivabilityError) -> ApiError {
    ApiError::invalid(e.field(), e.to_string())
}

// ---------------------------------------------------------------------------------------------
// Handlers
// ---------------------------------------------------------------------------------------------

/// Solves the perceivability HJB (thesis 5.20) on the given grid: the (q*, T) domain (5.21) and,
/// from `start`, the optimal trajectory (5.22).
#[utoipa::path(post, path = "/api/analysis/perceivability", tag = "analysis",
    request_body = PerceivabilityRequest,
    responses(
        (status = 200, body = PerceivabilityView),
        (status = 400, description = "not JSON", body = ErrorBody),
        (status = 401, description = "no token", body = ErrorBody),
        (status = 403, description = "not the admin token", body = ErrorBody),
        (status = 422, description = "invalid, or a grid over the budget; `field` names it", body = ErrorBody),
        (status = 503, description = "another solve is running: retry", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn perceivability(
    _admin: Admin,
    Body(req): Body<PerceivabilityRequest>,
) -> ApiResult<Json<PerceivabilityView>> {
    // Validate (and check the budget) before taking the solver or a blocking thread.
    let problem = req.validate().map_err(refused)?;
    let permit = SOLVER.try_acquire().map_err(|_| {
        ApiError::unavailable("another perceivability solve is running: retry when it is done")
    })?;
    let start = req.start_state();
    let view = tokio::task::spawn_blocking(move || {
        // Held until the solve ends, even if the client has gone.
        let _permit = permit;
        solve_perceivability(&problem, start)
    })
    .await
    .map_err(|e| ApiError::internal(format!("the solver failed: {e}")))?
    .map_err(refused)?;
    Ok(Json(view))
}

/// The energy-aware dwell time (thesis 5.1.3.1): T* maximising clarity gained per energy, and the
/// clarity-energy Pareto front.
#[utoipa::path(post, path = "/api/analysis/dwell", tag = "analysis",
    request_body = DwellRequest,
    responses(
        (status = 200, body = DwellView),
        (status = 400, description = "not JSON", body = ErrorBody),
        (status = 401, description = "no token", body = ErrorBody),
        (status = 403, description = "not the admin token", body = ErrorBody),
        (status = 422, description = "invalid; `field` names it", body = ErrorBody),
    ),
    security(("bearer" = [])))]
pub async fn dwell(_admin: Admin, Body(req): Body<DwellRequest>) -> ApiResult<Json<DwellView>> {
    crate::preflight::requests::dwell(&req)
        .map(Json)
        .map_err(|e: ModelError| ApiError::invalid(model_field(&e), e.to_string()))
}
