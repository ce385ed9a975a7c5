//! `/api/v1/instrument`: status, and home / move (queued on the instrument lane, so they never
//! interleave with a sweep) / stop (immediate).

use super::{ApiError, ApiResult, AppState};
use crate::queue::{Job, JobSpec, JobState, Lane};
use crate::sweep::InstrumentStatus;
use axum::Json;
use axum::extract::State;
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

/// Home and move jump the queue: an operator at the bench should not wait behind sweeps.
const OPERATOR_PRIORITY: i64 = 100;

#[utoipa::path(get, path = "/api/v1/instrument", tag = "instrument",
    responses((status = 200, description = "stage position, homed, camera, last error")))]
pub async fn instrument_status(State(s): State<AppState>) -> Json<InstrumentStatus> {
    Json(s.instruments.status().await)
}

#[utoipa::path(post, path = "/api/v1/instrument/home", tag = "instrument",
    responses((status = 202, description = "homing queued on the instrument lane")))]
pub async fn instrument_home(State(s): State<AppState>) -> ApiResult<(StatusCode, Json<Job>)> {
    Ok((
        StatusCode::ACCEPTED,
        Json(s.queue.enqueue(JobSpec::Home, OPERATOR_PRIORITY).await?),
    ))
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct MoveRequest {
    /// Stage angle (= θl), degrees.
    pub position_deg: f64,
}

#[utoipa::path(post, path = "/api/v1/instrument/move", tag = "instrument", request_body = MoveRequest,
    responses((status = 202, description = "move queued"), (status = 400, description = "outside the soft limits")))]
pub async fn instrument_move(
    State(s): State<AppState>,
    Json(b): Json<MoveRequest>,
) -> ApiResult<(StatusCode, Json<Job>)> {
    let limits = crate::sweep::plan::Limits::from_motor_table(&s.config.motor.driver)?;
    let p = b.position_deg;
    if !p.is_finite() || p < limits.soft_min_deg || p > limits.soft_max_deg {
        return Err(ApiError::bad(format!(
            "position_deg {p} is outside the soft limits [{}, {}]",
            limits.soft_min_deg, limits.soft_max_deg
        )));
    }
    if let Some((lo, hi)) = limits
        .forbidden_deg
        .iter()
        .find(|(lo, hi)| p >= *lo && p <= *hi)
    {
        return Err(ApiError::bad(format!(
            "position_deg {p} is inside the forbidden range [{lo}, {hi}]"
        )));
    }
    Ok((
        StatusCode::ACCEPTED,
        Json(
            s.queue
                .enqueue(JobSpec::Move { position_deg: p }, OPERATOR_PRIORITY)
                .await?,
        ),
    ))
}

#[derive(Serialize)]
pub struct Stopped {
    pub status: InstrumentStatus,
    /// The instrument job that was running and is now being cancelled, if any.
    pub cancelled_job: Option<i64>,
}

#[utoipa::path(post, path = "/api/v1/instrument/stop", tag = "instrument",
    responses((status = 200, description = "stage stopped; a running sweep or move is cancelled")))]
pub async fn instrument_stop(State(s): State<AppState>) -> ApiResult<Json<Stopped>> {
    let running = s.queue.list(Some(JobState::Running)).await?;
    let job = running.into_iter().find(|j| j.lane == Lane::Instrument);
    if let Some(j) = &job {
        s.queue.cancel(j.id).await?;
    }
    s.instruments.stop_motor().await;
    Ok(Json(Stopped {
        status: s.instruments.status().await,
        cancelled_job: job.map(|j| j.id),
    }))
}
