//! `/api/v1/sweeps`: create (or dry-run), list, get, points, pause, resume, abort.

use super::{ApiError, ApiResult, AppState};
use crate::queue::{Control, Job, JobSpec, JobState};
use crate::store::sweeps::{Sweep, SweepPoint, SweepState};
use crate::sweep::plan::{self, Step, SweepPlan, Violation};
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepCreate {
    pub sample_id: i64,
    /// Plan fields overriding `[sweep]` defaults: theta_v_deg, theta_l_from_deg, theta_l_to_deg,
    /// fine_step_deg, coarse_step_deg, fine_half_width_deg, blocked_deg, azimuths_deg, repeats,
    /// settle_s, pause_between_azimuths, theta_l_deg (explicit list), bracket.
    #[serde(default)]
    #[schema(value_type = Object)]
    pub plan: serde_json::Value,
    #[serde(default)]
    pub priority: i64,
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct CreateQuery {
    /// Only expand and check the plan; store nothing.
    #[serde(default)]
    pub dry_run: bool,
}

#[derive(Serialize)]
pub struct DryRun {
    pub plan: SweepPlan,
    pub steps: Vec<Step>,
    pub violations: Vec<Violation>,
    pub estimated_duration_s: f64,
}

#[derive(Serialize)]
pub struct SweepCreated {
    pub sweep: Sweep,
    pub job: Job,
    pub estimated_duration_s: f64,
}

#[derive(Serialize)]
pub struct SweepDetail {
    #[serde(flatten)]
    pub sweep: Sweep,
    pub job: Option<Job>,
}

fn prepare(s: &AppState, overrides: &serde_json::Value) -> ApiResult<DryRun> {
    let overrides = if overrides.is_null() {
        serde_json::json!({})
    } else {
        overrides.clone()
    };
    let plan = SweepPlan::from_json(&s.config.sweep, &overrides)?;
    let limits = plan::Limits::from_motor_table(&s.config.motor.driver)?;
    let steps = plan.expand();
    // Sweeps start from home (0°) in the worst case; the executor re-checks from the real position.
    let violations = plan::check_limits(&steps, &limits, 0.0);
    let capture_s = s
        .instruments
        .detector
        .capture_time_s(plan.bracket.as_ref())
        .map_err(ApiError::bad)?;
    let estimated_duration_s =
        plan::estimate_duration(&steps, &limits, 0.0, plan.settle_s, capture_s);
    Ok(DryRun {
        plan,
        steps,
        violations,
        estimated_duration_s,
    })
}

#[utoipa::path(post, path = "/api/v1/sweeps", tag = "sweeps", request_body = SweepCreate, params(CreateQuery),
    responses((status = 200, description = "dry run: expanded steps, limit violations, estimated duration"),
              (status = 202, description = "queued"),
              (status = 422, description = "the plan violates stage limits (details list them)")))]
pub async fn sweeps_create(
    State(s): State<AppState>,
    Query(q): Query<CreateQuery>,
    Json(b): Json<SweepCreate>,
) -> ApiResult<Response> {
    let sample = s.store.sample_get(b.sample_id).await?;
    let dry = prepare(&s, &b.plan)?;
    if q.dry_run {
        return Ok(Json(dry).into_response());
    }
    if !dry.violations.is_empty() {
        return Err(ApiError::Unprocessable {
            message: format!(
                "the plan has {} limit violation(s); see details, or POST with ?dry_run=true",
                dry.violations.len()
            ),
            details: serde_json::to_value(&dry.violations).unwrap_or_default(),
        });
    }
    let plan_json =
        serde_json::to_value(&dry.plan).map_err(|e| ApiError::Internal(e.to_string()))?;
    let sweep = s
        .store
        .sweep_create(
            sample.id,
            &plan_json,
            dry.plan.theta_v_deg,
            &dry.plan.azimuths_deg,
            dry.steps.len(),
        )
        .await?;
    let job = s
        .queue
        .enqueue(JobSpec::Sweep { sweep_id: sweep.id }, b.priority)
        .await?;
    let created = SweepCreated {
        sweep,
        job,
        estimated_duration_s: dry.estimated_duration_s,
    };
    Ok((StatusCode::ACCEPTED, Json(created)).into_response())
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct ListFilter {
    pub sample_id: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/sweeps", tag = "sweeps", params(ListFilter), responses((status = 200, description = "sweeps, newest first")))]
pub async fn sweeps_list(
    State(s): State<AppState>,
    Query(f): Query<ListFilter>,
) -> ApiResult<Json<Vec<Sweep>>> {
    Ok(Json(s.store.sweep_list(f.sample_id).await?))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 200, description = "the sweep with its job (progress, ETA)")))]
pub async fn sweep_get(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<SweepDetail>> {
    let sweep = s.store.sweep_get(id).await?;
    let job = s.queue.job_for_sweep(id).await?;
    Ok(Json(SweepDetail { sweep, job }))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}/points", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 200, description = "stored points in step order")))]
pub async fn sweep_points(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<Vec<SweepPoint>>> {
    s.store.sweep_get(id).await?;
    Ok(Json(s.store.sweep_points(id).await?))
}

async fn sweep_job(s: &AppState, id: i64) -> ApiResult<(Sweep, Job)> {
    let sweep = s.store.sweep_get(id).await?;
    let job = s
        .queue
        .job_for_sweep(id)
        .await?
        .ok_or_else(|| ApiError::Internal(format!("sweep {id} has no job")))?;
    Ok((sweep, job))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/pause", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "the sweep pauses after the current point"), (status = 409, description = "not running")))]
pub async fn sweep_pause(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<(StatusCode, Json<Sweep>)> {
    let (sweep, job) = sweep_job(&s, id).await?;
    if job.state != JobState::Running || !s.queue.signal(job.id, Control::Pause) {
        return Err(ApiError::Conflict(format!(
            "sweep {id} is {}, not running",
            sweep.state.as_str()
        )));
    }
    Ok((StatusCode::ACCEPTED, Json(s.store.sweep_get(id).await?)))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/resume", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "a paused sweep continues; an interrupted one is queued and resumes after its last stored point"),
              (status = 409, description = "neither paused nor interrupted")))]
pub async fn sweep_resume(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<(StatusCode, Json<Sweep>)> {
    let (sweep, job) = sweep_job(&s, id).await?;
    match job.state {
        JobState::Running if s.queue.signal(job.id, Control::Run) => {}
        JobState::Interrupted => {
            s.queue.resume(job.id).await?;
            s.store
                .sweep_set_state(id, SweepState::Queued, None)
                .await?;
        }
        _ => {
            return Err(ApiError::Conflict(format!(
                "sweep {id} is {}; only paused or interrupted sweeps resume",
                sweep.state.as_str()
            )));
        }
    }
    Ok((StatusCode::ACCEPTED, Json(s.store.sweep_get(id).await?)))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/abort", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "aborted (queued) or stopping after the motor is stopped (running)"),
              (status = 409, description = "already finished")))]
pub async fn sweep_abort(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<(StatusCode, Json<Sweep>)> {
    let (_, job) = sweep_job(&s, id).await?;
    let job = s.queue.cancel(job.id).await?;
    if job.state == JobState::Cancelled {
        s.store
            .sweep_set_state(id, SweepState::Aborted, Some("aborted before it ran"))
            .await?;
    } else {
        // Running: stop the stage now rather than at the end of the current move.
        s.instruments.stop_motor().await;
    }
    Ok((StatusCode::ACCEPTED, Json(s.store.sweep_get(id).await?)))
}
