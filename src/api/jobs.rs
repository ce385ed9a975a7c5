//! `/api/v1/jobs`: list, get (with history), cancel, reorder.

use super::{ApiError, ApiResult, AppState};
use crate::queue::{HistoryEntry, Job, JobState};
use axum::Json;
use axum::extract::{Path, Query, State};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

#[derive(Debug, Deserialize, IntoParams)]
pub struct JobFilter {
    /// queued | running | succeeded | failed | cancelled | interrupted
    pub state: Option<String>,
}

#[derive(Serialize)]
pub struct JobDetail {
    #[serde(flatten)]
    pub job: Job,
    pub history: Vec<HistoryEntry>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobReorder {
    /// New priority (higher runs first).
    pub priority: Option<i64>,
    /// Put the job just before this queued job (taking its priority).
    pub before: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/jobs", tag = "jobs", params(JobFilter),
    responses((status = 200, description = "jobs in run order, with progress")))]
pub async fn jobs_list(
    State(s): State<AppState>,
    Query(f): Query<JobFilter>,
) -> ApiResult<Json<Vec<Job>>> {
    let state = match f.state.as_deref() {
        None => None,
        Some(t) => Some(JobState::parse(t).ok_or_else(|| {
            ApiError::bad(format!("unknown job state {t:?}; use queued, running, succeeded, failed, cancelled or interrupted"))
        })?),
    };
    Ok(Json(s.queue.list(state).await?))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", tag = "jobs", params(("id" = i64, Path)),
    responses((status = 200, description = "the job, its progress and its history")))]
pub async fn job_get(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<JobDetail>> {
    let job = s.queue.get(id).await?;
    let history = s.queue.history(id).await?;
    Ok(Json(JobDetail { job, history }))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", tag = "jobs", params(("id" = i64, Path)),
    responses((status = 200, description = "cancelled, or cancel requested for a running job"),
              (status = 409, description = "the job already ended")))]
pub async fn job_cancel(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<Job>> {
    Ok(Json(s.queue.cancel(id).await?))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/reorder", tag = "jobs", params(("id" = i64, Path)), request_body = JobReorder,
    responses((status = 200, description = "reordered"), (status = 409, description = "the job is not queued")))]
pub async fn job_reorder(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Json(b): Json<JobReorder>,
) -> ApiResult<Json<Job>> {
    if b.priority.is_none() && b.before.is_none() {
        return Err(ApiError::bad("give `priority`, `before` or both"));
    }
    Ok(Json(s.queue.reorder(id, b.priority, b.before).await?))
}
