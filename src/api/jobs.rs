//! `/api/v1/jobs`: list, get (with history), cancel, reorder.

use super::extract::{Json, PageQuery, Path, Query};
use super::{ApiError, ApiResult, AppState, ErrorBody};
use crate::queue::{ExitStatus, HistoryEntry, Job, JobSpec, JobState, Lane, Progress};
use axum::extract::State;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

/// Where a job is in its life.
#[derive(Clone, Copy, Debug, Deserialize, Serialize, ToSchema, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
pub enum JobStateBody {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
    Interrupted,
}

impl From<JobState> for JobStateBody {
    fn from(s: JobState) -> Self {
        match s {
            JobState::Queued => JobStateBody::Queued,
            JobState::Running => JobStateBody::Running,
            JobState::Succeeded => JobStateBody::Succeeded,
            JobState::Failed => JobStateBody::Failed,
            JobState::Cancelled => JobStateBody::Cancelled,
            JobState::Interrupted => JobStateBody::Interrupted,
        }
    }
}

impl From<JobStateBody> for JobState {
    fn from(s: JobStateBody) -> Self {
        match s {
            JobStateBody::Queued => JobState::Queued,
            JobStateBody::Running => JobState::Running,
            JobStateBody::Succeeded => JobState::Succeeded,
            JobStateBody::Failed => JobState::Failed,
            JobStateBody::Cancelled => JobState::Cancelled,
            JobStateBody::Interrupted => JobState::Interrupted,
        }
    }
}

/// What a job does.
#[derive(Debug, Serialize, ToSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum JobSpecBody {
    Sweep { sweep_id: i64 },
    Home,
    Move { position_deg: f64 },
    Predict { prediction_id: i64 },
}

impl From<JobSpec> for JobSpecBody {
    fn from(s: JobSpec) -> Self {
        match s {
            JobSpec::Sweep { sweep_id } => JobSpecBody::Sweep { sweep_id },
            JobSpec::Home => JobSpecBody::Home,
            JobSpec::Move { position_deg } => JobSpecBody::Move { position_deg },
            JobSpec::Predict { prediction_id } => JobSpecBody::Predict { prediction_id },
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum LaneBody {
    Instrument,
    Compute,
}

#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum ExitStatusBody {
    Success,
    Aborted,
    Failed,
}

/// Progress a running job reports.
#[derive(Debug, Serialize, ToSchema)]
pub struct ProgressBody {
    /// Done fraction in [0, 1].
    pub fraction: f64,
    pub step: u64,
    pub total_steps: u64,
    /// Estimated seconds to completion.
    pub eta_s: Option<f64>,
    pub message: String,
}

impl From<Progress> for ProgressBody {
    fn from(p: Progress) -> Self {
        ProgressBody {
            fraction: p.fraction,
            step: p.step,
            total_steps: p.total_steps,
            eta_s: p.eta_s.filter(|e| e.is_finite()),
            message: p.message,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct JobBody {
    pub id: i64,
    pub spec: JobSpecBody,
    pub lane: LaneBody,
    pub state: JobStateBody,
    /// Higher runs first.
    pub priority: i64,
    /// FIFO order within a priority.
    pub position: i64,
    pub attempts: i64,
    pub max_attempts: i64,
    /// Earliest next attempt (retry backoff), Unix ms.
    pub not_before: Option<i64>,
    pub cancel_requested: bool,
    pub progress: Option<ProgressBody>,
    pub exit_status: Option<ExitStatusBody>,
    pub error: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
    /// The process that claimed the job last (a `GET /api/v1/workers` id): while the job is
    /// running, the one that holds it; afterwards, the one that ran its last attempt.
    pub worker_id: Option<String>,
    /// While the job is running: when its worker's lease runs out unless renewed by a
    /// heartbeat (Unix ms); after that any serve or worker queues the job again. Absent when
    /// the job is not running.
    pub lease_expires_at: Option<i64>,
}

impl From<Job> for JobBody {
    fn from(j: Job) -> Self {
        JobBody {
            id: j.id,
            spec: j.spec.into(),
            lane: match j.lane {
                Lane::Instrument => LaneBody::Instrument,
                Lane::Compute => LaneBody::Compute,
            },
            state: j.state.into(),
            priority: j.priority,
            position: j.position,
            attempts: j.attempts,
            max_attempts: j.max_attempts,
            not_before: j.not_before,
            cancel_requested: j.cancel_requested,
            progress: j.progress.map(Into::into),
            exit_status: j.exit_status.map(|e| match e {
                ExitStatus::Success => ExitStatusBody::Success,
                ExitStatus::Aborted => ExitStatusBody::Aborted,
                ExitStatus::Failed => ExitStatusBody::Failed,
            }),
            error: j.error,
            created_at: j.created_at,
            started_at: j.started_at,
            finished_at: j.finished_at,
            worker_id: j.worker_id,
            lease_expires_at: j.leased_until.filter(|_| j.state == JobState::Running),
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct HistoryBody {
    pub from_state: Option<JobStateBody>,
    pub to_state: JobStateBody,
    pub at: i64,
    pub message: Option<String>,
}

impl From<HistoryEntry> for HistoryBody {
    fn from(h: HistoryEntry) -> Self {
        HistoryBody {
            from_state: h.from_state.map(Into::into),
            to_state: h.to_state.into(),
            at: h.at,
            message: h.message,
        }
    }
}

/// A job with its history of state changes.
#[derive(Debug, Serialize, ToSchema)]
pub struct JobDetail {
    #[serde(flatten)]
    pub job: JobBody,
    pub history: Vec<HistoryBody>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct JobPage {
    pub items: Vec<JobBody>,
    pub next_before: Option<i64>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct JobFilter {
    /// Only jobs in this state.
    #[param(inline)]
    pub state: Option<JobStateBody>,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct JobReorder {
    /// New priority (higher runs first).
    #[serde(default, deserialize_with = "super::extract::non_null")]
    #[schema(minimum = -1000000000, maximum = 1000000000)]
    pub priority: Option<i64>,
    /// Put the job just before this queued job (taking its priority).
    #[serde(default, deserialize_with = "super::extract::non_null")]
    pub before: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/jobs", operation_id = "jobs_list", tag = "jobs", params(JobFilter, PageQuery),
    responses((status = 200, description = "jobs, newest first, with progress", body = JobPage),
              (status = 400, description = "unreadable query (e.g. an unknown state)", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 422, description = "limit out of range", body = ErrorBody)))]
pub async fn jobs_list(
    State(s): State<AppState>,
    Query(f): Query<JobFilter>,
    Query(q): Query<PageQuery>,
) -> ApiResult<Json<JobPage>> {
    let p = s
        .service
        .job_list(f.state.map(Into::into), q.page()?)
        .await?;
    Ok(Json(JobPage {
        items: p.items.into_iter().map(Into::into).collect(),
        next_before: p.next_before,
    }))
}

#[utoipa::path(get, path = "/api/v1/jobs/{id}", operation_id = "job_get", tag = "jobs", params(("id" = i64, Path)),
    responses((status = 200, description = "the job, its progress and its history", body = JobDetail),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such job", body = ErrorBody)))]
pub async fn job_get(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<JobDetail>> {
    let (job, history) = s.service.job_get(id).await?;
    Ok(Json(JobDetail {
        job: job.into(),
        history: history.into_iter().map(Into::into).collect(),
    }))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/cancel", operation_id = "job_cancel", tag = "jobs", params(("id" = i64, Path)),
    responses((status = 200, description = "cancelled, or cancel requested for a running job", body = JobBody),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such job", body = ErrorBody),
              (status = 409, description = "the job already ended", body = ErrorBody)))]
pub async fn job_cancel(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<JobBody>> {
    let job = s.service.job_get(id).await?.0;
    let cancelled = s.service.job_cancel(id).await?;
    if matches!(
        job.spec,
        JobSpec::Sweep { .. } | JobSpec::Move { .. } | JobSpec::Home
    ) && cancelled.state == JobState::Running
    {
        // A running instrument job stops the stage now rather than at the end of its move.
        s.service.instruments().stop_motor().await;
    }
    Ok(Json(cancelled.into()))
}

#[utoipa::path(post, path = "/api/v1/jobs/{id}/reorder", operation_id = "job_reorder", tag = "jobs", params(("id" = i64, Path)), request_body = JobReorder,
    responses((status = 200, description = "reordered", body = JobBody),
              (status = 400, description = "unreadable body or id", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such job", body = ErrorBody),
              (status = 409, description = "the job (or the one to go before) is not queued", body = ErrorBody),
              (status = 413, description = "body too large", body = ErrorBody),
              (status = 422, description = "neither priority nor before given, or a priority outside its range", body = ErrorBody)))]
pub async fn job_reorder(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Json(b): Json<JobReorder>,
) -> ApiResult<Json<JobBody>> {
    // The schema's range, checked here too: a number past i64 reaches this point saturated.
    if let Some(p) = b
        .priority
        .filter(|p| !(-1_000_000_000..=1_000_000_000).contains(p))
    {
        return Err(ApiError::invalid(format!(
            "priority: {p} is outside [-1000000000, 1000000000]"
        )));
    }
    if b.priority.is_none() && b.before.is_none() {
        return Err(ApiError::invalid("give `priority`, `before` or both"));
    }
    Ok(Json(
        s.service
            .job_reorder(id, b.priority, b.before)
            .await?
            .into(),
    ))
}

/// A process that runs jobs: `gonio serve` (the instrument lane and its local compute slots)
/// or a `gonio worker` on any host.
#[derive(Debug, Serialize, ToSchema)]
pub struct WorkerBody {
    /// host:pid:start, as stamped on the jobs it claims.
    pub id: String,
    /// "serve" or "worker".
    pub role: String,
    pub host: String,
    pub pid: i64,
    /// gonio version it runs.
    pub version: String,
    /// Compute jobs it runs at once.
    pub slots: i64,
    /// The host's 1-minute load average at the last heartbeat.
    pub load1: Option<f64>,
    /// Unix ms.
    pub started_at: i64,
    /// Last heartbeat, Unix ms.
    pub heartbeat_at: i64,
    /// Set when it stopped cleanly, Unix ms.
    pub stopped_at: Option<i64>,
    /// Running jobs it holds under a live lease.
    pub current_jobs: Vec<i64>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct WorkerList {
    pub items: Vec<WorkerBody>,
    /// Give it as `after` for the next page; absent on the last page.
    pub next_after: Option<String>,
}

/// Pagination of the workers: in id order, `limit` of them after the id `after`.
#[derive(Debug, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct WorkerPageQuery {
    /// Workers per page (default 100).
    #[param(minimum = 1, maximum = 500)]
    #[serde(default, deserialize_with = "super::extract::query_int")]
    pub limit: Option<u32>,
    /// Only workers whose id sorts after this one (the `next_after` of the previous page).
    #[param(max_length = 300)]
    pub after: Option<String>,
}

#[utoipa::path(get, path = "/api/v1/workers", operation_id = "workers_list", tag = "jobs", params(WorkerPageQuery),
    responses((status = 200, description = "processes heard from within the last hour, in id order, with their current jobs", body = WorkerList),
              (status = 400, description = "unreadable query", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 422, description = "limit out of range, or an `after` longer than 300 characters", body = ErrorBody)))]
pub async fn workers_list(
    State(s): State<AppState>,
    Query(q): Query<WorkerPageQuery>,
) -> ApiResult<Json<WorkerList>> {
    let limit = super::extract::page_limit(q.limit)?;
    if q.after.as_ref().is_some_and(|a| a.chars().count() > 300) {
        return Err(ApiError::invalid("after: at most 300 characters"));
    }
    let (workers, next_after) = s
        .service
        .workers_list(limit as usize, q.after.as_deref())
        .await?;
    let items = workers
        .into_iter()
        .map(|w| WorkerBody {
            id: w.id,
            role: w.role,
            host: w.host,
            pid: w.pid,
            version: w.version,
            slots: w.slots,
            load1: w.load1,
            started_at: w.started_at,
            heartbeat_at: w.heartbeat_at,
            stopped_at: w.stopped_at,
            current_jobs: w.current_jobs,
        })
        .collect();
    Ok(Json(WorkerList { items, next_after }))
}
