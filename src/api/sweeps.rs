//! `/api/v1/sweeps`: create (or dry-run), list, get, points, pause, resume, cancel (and the
//! deprecated `abort`, the same as cancel).

use super::extract::{Json, PageQuery, Path, Query};
use super::jobs::JobBody;
use super::{ApiError, ApiResult, AppState, ErrorBody};
use crate::instrument::camera::hdr::Roi;
use crate::service::sweeps::{DryRun, SweepCreated};
use crate::store::SweepState;
use crate::store::sweeps::{Sweep, SweepPoint};
use crate::sweep::plan::{BracketOverrides, PlanOverrides, Step, SweepPlan, Violation};
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

/// Changes to the camera's exposure bracket policy for one sweep.
#[derive(Debug, Default, Deserialize, Serialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct BracketBody {
    /// Exposures of the first angle, s.
    #[schema(min_items = 1, max_items = 20, inline)]
    pub initial: Option<Vec<f64>>,
    /// Shortest exposure, s (below the longest, the configured one if not given).
    #[schema(exclusive_minimum = 0.0, maximum = 3600.0)]
    pub shutter_min_s: Option<f64>,
    /// Longest exposure, s (at most an hour).
    #[schema(exclusive_minimum = 0.0, maximum = 3600.0)]
    pub shutter_max_s: Option<f64>,
    #[schema(exclusive_minimum = 0.0, maximum = 1.0)]
    pub target_peak_fraction: Option<f64>,
    #[schema(minimum = 1.0)]
    pub headroom: Option<f64>,
    #[schema(exclusive_minimum = 0.0)]
    pub noise_floor_dn: Option<f64>,
    #[schema(exclusive_minimum = 1.0)]
    pub step_ratio: Option<f64>,
    #[schema(minimum = 1, maximum = 1000)]
    pub max_frames: Option<usize>,
    pub snap_to_nikon: Option<bool>,
}

/// Most frames one bracket may take.
pub const MAX_BRACKET_FRAMES: usize = 1000;

impl BracketBody {
    /// Each field inside the range its schema states (422 naming it). Whether the fields fit
    /// together with the configured policy (shortest below longest exposure) is the plan's
    /// check (409).
    fn check(&self) -> Result<(), ApiError> {
        let bad = |f: &str, why: &str| Err(ApiError::invalid(format!("plan.bracket.{f}: {why}")));
        if let Some(v) = &self.initial
            && (v.is_empty() || v.len() > 20 || v.iter().any(|t| *t <= 0.0))
        {
            return bad("initial", "give 1 to 20 positive exposures (s)");
        }
        for (f, v) in [
            ("shutter_min_s", self.shutter_min_s),
            ("shutter_max_s", self.shutter_max_s),
            ("noise_floor_dn", self.noise_floor_dn),
        ] {
            if v.is_some_and(|v| v <= 0.0) {
                return bad(f, "must be positive");
            }
        }
        if self
            .target_peak_fraction
            .is_some_and(|v| !(v > 0.0 && v <= 1.0))
        {
            return bad("target_peak_fraction", "must be in (0, 1]");
        }
        if self.headroom.is_some_and(|v| v < 1.0) {
            return bad("headroom", "must be at least 1");
        }
        if self.step_ratio.is_some_and(|v| v <= 1.0) {
            return bad("step_ratio", "must be above 1");
        }
        if self
            .max_frames
            .is_some_and(|v| !(1..=MAX_BRACKET_FRAMES).contains(&v))
        {
            return bad("max_frames", "give 1 to 1000");
        }
        Ok(())
    }
}

impl From<BracketBody> for BracketOverrides {
    fn from(b: BracketBody) -> Self {
        BracketOverrides {
            initial: b.initial,
            shutter_min_s: b.shutter_min_s,
            shutter_max_s: b.shutter_max_s,
            target_peak_fraction: b.target_peak_fraction,
            headroom: b.headroom,
            noise_floor_dn: b.noise_floor_dn,
            step_ratio: b.step_ratio,
            max_frames: b.max_frames,
            snap_to_nikon: b.snap_to_nikon,
        }
    }
}

impl From<BracketOverrides> for BracketBody {
    fn from(b: BracketOverrides) -> Self {
        BracketBody {
            initial: b.initial,
            shutter_min_s: b.shutter_min_s,
            shutter_max_s: b.shutter_max_s,
            target_peak_fraction: b.target_peak_fraction,
            headroom: b.headroom,
            noise_floor_dn: b.noise_floor_dn,
            step_ratio: b.step_ratio,
            max_frames: b.max_frames,
            snap_to_nikon: b.snap_to_nikon,
        }
    }
}

/// Plan fields overriding the `[sweep]` defaults; angles in degrees, times in seconds.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PlanBody {
    /// Camera angle θv.
    #[schema(exclusive_minimum = -90.0, exclusive_maximum = 90.0)]
    pub theta_v_deg: Option<f64>,
    /// One end of the θl range (either way round).
    #[schema(minimum = -90.0, maximum = 90.0)]
    pub theta_l_from_deg: Option<f64>,
    #[schema(minimum = -90.0, maximum = 90.0)]
    pub theta_l_to_deg: Option<f64>,
    /// Step near specular.
    #[schema(exclusive_minimum = 0.0)]
    pub fine_step_deg: Option<f64>,
    /// Step elsewhere.
    #[schema(exclusive_minimum = 0.0)]
    pub coarse_step_deg: Option<f64>,
    /// Half width of the fine zone around specular (θl = −θv).
    #[schema(minimum = 0.0)]
    pub fine_half_width_deg: Option<f64>,
    /// θl ranges `[a, b]` left out (the source arm shadowing the camera).
    pub blocked_deg: Option<Vec<[f64; 2]>>,
    /// Sample azimuths, one pass each.
    #[schema(min_items = 1)]
    pub azimuths_deg: Option<Vec<f64>>,
    /// Passes per azimuth.
    #[schema(minimum = 1)]
    pub repeats: Option<u32>,
    /// Wait after each move, s.
    #[schema(minimum = 0.0, maximum = 600.0)]
    pub settle_s: Option<f64>,
    /// Pause for the operator to turn the sample between azimuths.
    pub pause_between_azimuths: Option<bool>,
    /// Explicit θl list instead of the fine/coarse grid (blocked ranges still apply); each
    /// in [-90, 90].
    pub theta_l_deg: Option<Vec<f64>>,
    pub bracket: Option<BracketBody>,
}

impl PlanBody {
    /// The per-field ranges the schema states that the plan's own validation does not check
    /// the same way (the bracket's); the plan checks the rest, naming the field.
    fn check(&self) -> Result<(), ApiError> {
        match &self.bracket {
            Some(b) => b.check(),
            None => Ok(()),
        }
    }
}

impl From<PlanBody> for PlanOverrides {
    fn from(p: PlanBody) -> Self {
        PlanOverrides {
            theta_v_deg: p.theta_v_deg,
            theta_l_from_deg: p.theta_l_from_deg,
            theta_l_to_deg: p.theta_l_to_deg,
            fine_step_deg: p.fine_step_deg,
            coarse_step_deg: p.coarse_step_deg,
            fine_half_width_deg: p.fine_half_width_deg,
            blocked_deg: p
                .blocked_deg
                .map(|v| v.into_iter().map(|[a, b]| (a, b)).collect()),
            azimuths_deg: p.azimuths_deg,
            repeats: p.repeats,
            settle_s: p.settle_s,
            pause_between_azimuths: p.pause_between_azimuths,
            theta_l_deg: p.theta_l_deg,
            bracket: p.bracket.map(Into::into),
        }
    }
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepCreate {
    pub sample_id: i64,
    #[serde(default)]
    pub plan: PlanBody,
    /// Higher runs first.
    #[serde(default)]
    pub priority: i64,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct CreateQuery {
    /// Only expand and check the plan; store nothing.
    #[serde(default)]
    pub dry_run: bool,
}

/// The full plan of a sweep (defaults merged with the request).
#[derive(Debug, Serialize, ToSchema)]
pub struct PlanView {
    pub theta_v_deg: f64,
    pub theta_l_from_deg: f64,
    pub theta_l_to_deg: f64,
    pub fine_step_deg: f64,
    pub coarse_step_deg: f64,
    pub fine_half_width_deg: f64,
    pub blocked_deg: Vec<[f64; 2]>,
    pub azimuths_deg: Vec<f64>,
    pub repeats: u32,
    pub settle_s: f64,
    pub pause_between_azimuths: bool,
    pub theta_l_deg: Option<Vec<f64>>,
    pub bracket: Option<BracketBody>,
}

impl From<SweepPlan> for PlanView {
    fn from(p: SweepPlan) -> Self {
        PlanView {
            theta_v_deg: p.theta_v_deg,
            theta_l_from_deg: p.theta_l_from_deg,
            theta_l_to_deg: p.theta_l_to_deg,
            fine_step_deg: p.fine_step_deg,
            coarse_step_deg: p.coarse_step_deg,
            fine_half_width_deg: p.fine_half_width_deg,
            blocked_deg: p.blocked_deg.into_iter().map(|(a, b)| [a, b]).collect(),
            azimuths_deg: p.azimuths_deg,
            repeats: p.repeats,
            settle_s: p.settle_s,
            pause_between_azimuths: p.pause_between_azimuths,
            theta_l_deg: p.theta_l_deg,
            bracket: p.bracket.map(Into::into),
        }
    }
}

/// One measurement of a plan.
#[derive(Debug, Serialize, ToSchema)]
pub struct StepBody {
    pub index: usize,
    pub azimuth_deg: f64,
    pub repeat: u32,
    pub theta_l_deg: f64,
}

impl From<Step> for StepBody {
    fn from(s: Step) -> Self {
        StepBody {
            index: s.index,
            azimuth_deg: s.azimuth_deg,
            repeat: s.repeat,
            theta_l_deg: s.theta_l_deg,
        }
    }
}

/// Something the plan asks for that the stage must not do.
#[derive(Debug, Serialize, ToSchema)]
pub struct ViolationBody {
    pub step_index: Option<usize>,
    pub theta_l_deg: f64,
    pub message: String,
}

impl From<Violation> for ViolationBody {
    fn from(v: Violation) -> Self {
        ViolationBody {
            step_index: v.step_index,
            theta_l_deg: v.theta_l_deg,
            message: v.message,
        }
    }
}

/// A dry run: the expanded steps, limit violations and the estimated duration.
#[derive(Debug, Serialize, ToSchema)]
pub struct DryRunBody {
    pub plan: PlanView,
    pub steps: Vec<StepBody>,
    pub violations: Vec<ViolationBody>,
    pub estimated_duration_s: f64,
}

impl From<DryRun> for DryRunBody {
    fn from(d: DryRun) -> Self {
        DryRunBody {
            plan: d.plan.into(),
            steps: d.steps.into_iter().map(Into::into).collect(),
            violations: d.violations.into_iter().map(Into::into).collect(),
            estimated_duration_s: d.estimated_duration_s,
        }
    }
}

/// State of a sweep as the operator sees it.
#[derive(Debug, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum SweepStateBody {
    Queued,
    Running,
    Paused,
    Completed,
    Aborted,
    Failed,
    Interrupted,
}

impl From<SweepState> for SweepStateBody {
    fn from(s: SweepState) -> Self {
        match s {
            SweepState::Queued => SweepStateBody::Queued,
            SweepState::Running => SweepStateBody::Running,
            SweepState::Paused => SweepStateBody::Paused,
            SweepState::Completed => SweepStateBody::Completed,
            SweepState::Aborted => SweepStateBody::Aborted,
            SweepState::Failed => SweepStateBody::Failed,
            SweepState::Interrupted => SweepStateBody::Interrupted,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SweepBody {
    pub id: i64,
    pub sample_id: i64,
    /// The full plan as stored.
    #[schema(value_type = Object)]
    pub plan: serde_json::Value,
    pub theta_v_deg: f64,
    pub azimuths_deg: Vec<f64>,
    pub total_steps: i64,
    pub points_stored: i64,
    pub state: SweepStateBody,
    pub last_error: Option<String>,
    pub created_at: i64,
    pub started_at: Option<i64>,
    pub finished_at: Option<i64>,
}

impl From<Sweep> for SweepBody {
    fn from(s: Sweep) -> Self {
        SweepBody {
            id: s.id,
            sample_id: s.sample_id,
            plan: s.plan,
            theta_v_deg: s.theta_v_deg,
            azimuths_deg: s.azimuths_deg,
            total_steps: s.total_steps,
            points_stored: s.points_stored,
            state: s.state.into(),
            last_error: s.last_error,
            created_at: s.created_at,
            started_at: s.started_at,
            finished_at: s.finished_at,
        }
    }
}

/// A sweep with the job that runs it (progress, ETA).
#[derive(Debug, Serialize, ToSchema)]
pub struct SweepDetail {
    #[serde(flatten)]
    pub sweep: SweepBody,
    pub job: Option<JobBody>,
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SweepCreatedBody {
    pub sweep: SweepBody,
    pub job: JobBody,
    pub estimated_duration_s: f64,
}

impl From<SweepCreated> for SweepCreatedBody {
    fn from(c: SweepCreated) -> Self {
        SweepCreatedBody {
            sweep: c.sweep.into(),
            job: c.job.into(),
            estimated_duration_s: c.estimated_duration_s,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SweepPage {
    pub items: Vec<SweepBody>,
    pub next_before: Option<i64>,
}

/// The fixed ROI of a sweep, pixels of the green mosaic.
#[derive(Debug, Serialize, ToSchema)]
pub struct RoiBody {
    pub x: usize,
    pub y: usize,
    pub w: usize,
    pub h: usize,
}

impl From<Roi> for RoiBody {
    fn from(r: Roi) -> Self {
        RoiBody {
            x: r.x,
            y: r.y,
            w: r.w,
            h: r.h,
        }
    }
}

/// One measured angle.
#[derive(Debug, Serialize, ToSchema)]
pub struct PointBody {
    pub step_index: i64,
    pub azimuth_deg: f64,
    pub repeat_index: i64,
    /// Commanded.
    pub theta_l_deg: f64,
    /// Reported by the stage after the move.
    pub position_deg: f64,
    pub exposures_s: Vec<f64>,
    /// Counts per second summed over the ROI.
    pub flux: f64,
    pub sigma: f64,
    pub valid_pixels: i64,
    pub roi: RoiBody,
    /// Raw frames, relative to the data directory.
    pub frame_paths: Vec<String>,
    pub map_path: Option<String>,
    pub moved_at: i64,
    pub captured_at: i64,
}

impl From<SweepPoint> for PointBody {
    fn from(p: SweepPoint) -> Self {
        PointBody {
            step_index: p.step_index,
            azimuth_deg: p.azimuth_deg,
            repeat_index: p.repeat_index,
            theta_l_deg: p.theta_l_deg,
            position_deg: p.position_deg,
            exposures_s: p.exposures_s,
            flux: p.flux,
            sigma: p.sigma,
            valid_pixels: p.valid_pixels,
            roi: p.roi.into(),
            frame_paths: p.frame_paths,
            map_path: p.map_path,
            moved_at: p.moved_at,
            captured_at: p.captured_at,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct PointPage {
    /// Points in step order.
    pub items: Vec<PointBody>,
    /// Cursor of the next page (`after`), null on the last.
    pub next_after: Option<i64>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PointQuery {
    /// Points per page (default 1000).
    #[param(minimum = 1, maximum = 5000)]
    #[serde(default, deserialize_with = "super::extract::query_int")]
    pub limit: Option<u32>,
    /// Only points with a step index above this (the `next_after` of the previous page).
    #[serde(default, deserialize_with = "super::extract::query_int")]
    pub after: Option<i64>,
}

#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct ListFilter {
    /// Only sweeps of this sample.
    #[serde(default, deserialize_with = "super::extract::query_int")]
    pub sample_id: Option<i64>,
}

#[utoipa::path(post, path = "/api/v1/sweeps", operation_id = "sweeps_create", tag = "sweeps", request_body = SweepCreate, params(CreateQuery),
    responses((status = 200, description = "dry run: expanded steps, limit violations, estimated duration", body = DryRunBody),
              (status = 202, description = "queued", body = SweepCreatedBody,
                  headers(("Location" = String, description = "URL of the new sweep"))),
              (status = 400, description = "unreadable body or query", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sample", body = ErrorBody),
              (status = 413, description = "body too large", body = ErrorBody),
              (status = 409, description = "the plan's fields are each valid but not usable together or on this stage: no steps, more than 20000, a move the stage limits forbid (details list the violations), an empty shutter range", body = ErrorBody),
              (status = 422, description = "a plan field outside the range its schema states (named)", body = ErrorBody)))]
pub async fn sweeps_create(
    State(s): State<AppState>,
    Query(q): Query<CreateQuery>,
    Json(b): Json<SweepCreate>,
) -> ApiResult<Response> {
    b.plan.check()?;
    let overrides: PlanOverrides = b.plan.into();
    if q.dry_run {
        let dry = s.service.sweep_dry_run(b.sample_id, &overrides).await?;
        return Ok(Json(DryRunBody::from(dry)).into_response());
    }
    let created = s
        .service
        .sweep_create(b.sample_id, &overrides, b.priority)
        .await?;
    let location = format!("/api/v1/sweeps/{}", created.sweep.id);
    Ok((
        StatusCode::ACCEPTED,
        [(header::LOCATION, location)],
        Json(SweepCreatedBody::from(created)),
    )
        .into_response())
}

#[utoipa::path(get, path = "/api/v1/sweeps", operation_id = "sweeps_list", tag = "sweeps", params(ListFilter, PageQuery),
    responses((status = 200, description = "sweeps, newest first", body = SweepPage),
              (status = 400, description = "unreadable query", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 422, description = "limit out of range", body = ErrorBody)))]
pub async fn sweeps_list(
    State(s): State<AppState>,
    Query(f): Query<ListFilter>,
    Query(q): Query<PageQuery>,
) -> ApiResult<Json<SweepPage>> {
    let p = s.service.sweep_list(f.sample_id, q.page()?).await?;
    Ok(Json(SweepPage {
        items: p.items.into_iter().map(Into::into).collect(),
        next_before: p.next_before,
    }))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}", operation_id = "sweep_get", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 200, description = "the sweep with its job (progress, ETA)", body = SweepDetail),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody)))]
pub async fn sweep_get(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<SweepDetail>> {
    let (sweep, job) = s.service.sweep_get(id).await?;
    Ok(Json(SweepDetail {
        sweep: sweep.into(),
        job: job.map(Into::into),
    }))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}/points", operation_id = "sweep_points", tag = "sweeps", params(("id" = i64, Path), PointQuery),
    responses((status = 200, description = "stored points in step order", body = PointPage),
              (status = 400, description = "unreadable id or query", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody),
              (status = 422, description = "limit out of range", body = ErrorBody)))]
pub async fn sweep_points(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<PointQuery>,
) -> ApiResult<Json<PointPage>> {
    let limit = q.limit.unwrap_or(1000);
    if !(1..=5000).contains(&limit) {
        return Err(super::ApiError::invalid(format!(
            "limit {limit}: give 1 to 5000"
        )));
    }
    let (points, next_after) = s.service.sweep_points(id, q.after, limit).await?;
    Ok(Json(PointPage {
        items: points.into_iter().map(Into::into).collect(),
        next_after,
    }))
}

#[utoipa::path(get, path = "/api/v1/sweeps/{id}/points/{step}/map", operation_id = "sweep_point_map", tag = "sweeps",
    params(("id" = i64, Path), ("step" = i64, Path, description = "the point's step_index")),
    responses((status = 200, description = "preview PNG of the point's intensity map (block means, square-root scaled, display only; saturated sites red, the ROI outlined in green); the exact map is the point's map_path (.npy)",
                  content((String = "image/png"))),
              (status = 400, description = "unreadable id or step", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep or point, or the point was stored without an intensity map", body = ErrorBody)))]
pub async fn sweep_point_map(
    State(s): State<AppState>,
    Path((id, step)): Path<(i64, i64)>,
) -> ApiResult<Response> {
    let png = s.service.sweep_point_map_png(id, step).await?;
    Ok(([(header::CONTENT_TYPE, "image/png")], png).into_response())
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/pause", operation_id = "sweep_pause", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "the sweep pauses after the current point", body = SweepBody,
                  headers(("Location" = String, description = "URL of the sweep"))),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody),
              (status = 409, description = "not running", body = ErrorBody)))]
pub async fn sweep_pause(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Response> {
    let body: SweepBody = s.service.sweep_pause(id).await?.into();
    Ok(sweep_accepted(id, body))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/resume", operation_id = "sweep_resume", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "a paused sweep continues (the reply waits up to 2 s for it to be running again); an interrupted one is queued and resumes after its last stored point", body = SweepBody,
                  headers(("Location" = String, description = "URL of the sweep"))),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody),
              (status = 409, description = "neither paused nor interrupted", body = ErrorBody)))]
pub async fn sweep_resume(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Response> {
    let body: SweepBody = s.service.sweep_resume(id).await?.into();
    Ok(sweep_accepted(id, body))
}

#[utoipa::path(post, path = "/api/v1/sweeps/{id}/cancel", operation_id = "sweep_cancel", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "aborted (queued or interrupted) or stopping after the motor is stopped (running)", body = SweepBody,
                  headers(("Location" = String, description = "URL of the sweep"))),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody),
              (status = 409, description = "already finished", body = ErrorBody)))]
pub async fn sweep_cancel(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Response> {
    let body: SweepBody = s.service.sweep_cancel(id).await?.into();
    Ok(sweep_accepted(id, body))
}

/// Deprecated: the old name of [`sweep_cancel`], kept for existing lab scripts.
#[utoipa::path(post, path = "/api/v1/sweeps/{id}/abort", operation_id = "sweep_abort", tag = "sweeps", params(("id" = i64, Path)),
    responses((status = 202, description = "as POST /api/v1/sweeps/{id}/cancel", body = SweepBody,
                  headers(("Location" = String, description = "URL of the sweep"))),
              (status = 400, description = "id is not an integer", body = ErrorBody),
              (status = 401, description = "no or wrong API key", body = ErrorBody),
              (status = 404, description = "no such sweep", body = ErrorBody),
              (status = 409, description = "already finished", body = ErrorBody)))]
#[deprecated = "use POST /api/v1/sweeps/{id}/cancel"]
pub async fn sweep_abort(state: State<AppState>, id: Path<i64>) -> ApiResult<Response> {
    sweep_cancel(state, id).await
}

/// 202 for a sweep action: the sweep as it is now, and where to follow it.
fn sweep_accepted(id: i64, body: SweepBody) -> Response {
    (
        StatusCode::ACCEPTED,
        [(header::LOCATION, format!("/api/v1/sweeps/{id}"))],
        Json(body),
    )
        .into_response()
}
