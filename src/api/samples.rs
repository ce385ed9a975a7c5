//! `/api/v1/samples`: create, list, get, update, delete.

use super::{ApiError, ApiResult, AppState};
use crate::store::samples::{NewSample, Sample, SampleUpdate};
use axum::Json;
use axum::extract::{Path, State};
use axum::http::StatusCode;
use serde::Deserialize;
use utoipa::ToSchema;

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SampleCreate {
    /// Unique, e.g. "Al-polished-3".
    pub name: String,
    /// Material name known to the optics table (Al, Ag, Au) or free text.
    pub material: String,
    #[serde(default)]
    pub notes: String,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SamplePatch {
    pub name: Option<String>,
    pub material: Option<String>,
    pub notes: Option<String>,
}

fn check_name(name: &str) -> ApiResult<()> {
    if name.trim().is_empty() || name.len() > 200 {
        return Err(ApiError::bad("sample name must be 1 to 200 characters"));
    }
    Ok(())
}

#[utoipa::path(post, path = "/api/v1/samples", request_body = SampleCreate, tag = "samples",
    responses((status = 201, description = "created"), (status = 409, description = "name taken")))]
pub async fn samples_create(
    State(s): State<AppState>,
    Json(b): Json<SampleCreate>,
) -> ApiResult<(StatusCode, Json<Sample>)> {
    check_name(&b.name)?;
    if b.material.trim().is_empty() {
        return Err(ApiError::bad("material must not be empty (e.g. \"Al\")"));
    }
    let sample = s
        .store
        .sample_create(NewSample {
            name: b.name.trim().to_string(),
            material: b.material.trim().to_string(),
            notes: b.notes,
        })
        .await?;
    Ok((StatusCode::CREATED, Json(sample)))
}

#[utoipa::path(get, path = "/api/v1/samples", tag = "samples", responses((status = 200, description = "all samples")))]
pub async fn samples_list(State(s): State<AppState>) -> ApiResult<Json<Vec<Sample>>> {
    Ok(Json(s.store.sample_list().await?))
}

#[utoipa::path(get, path = "/api/v1/samples/{id}", tag = "samples", params(("id" = i64, Path)),
    responses((status = 200, description = "the sample"), (status = 404, description = "no such sample")))]
pub async fn sample_get(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<Sample>> {
    Ok(Json(s.store.sample_get(id).await?))
}

#[utoipa::path(patch, path = "/api/v1/samples/{id}", tag = "samples", params(("id" = i64, Path)), request_body = SamplePatch,
    responses((status = 200, description = "updated")))]
pub async fn sample_update(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Json(b): Json<SamplePatch>,
) -> ApiResult<Json<Sample>> {
    if let Some(n) = &b.name {
        check_name(n)?;
    }
    let u = SampleUpdate {
        name: b.name,
        material: b.material,
        notes: b.notes,
    };
    Ok(Json(s.store.sample_update(id, u).await?))
}

#[utoipa::path(delete, path = "/api/v1/samples/{id}", tag = "samples", params(("id" = i64, Path)),
    responses((status = 204, description = "deleted"), (status = 409, description = "the sample has sweeps")))]
pub async fn sample_delete(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<StatusCode> {
    s.store.sample_delete(id).await?;
    Ok(StatusCode::NO_CONTENT)
}
