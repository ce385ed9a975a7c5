//! `/api/v1/samples`: create, list, get, update, delete.

use super::extract::{Json, PageQuery, Path, Query};
use super::{ApiError, ApiResult, AppState, created};
use crate::service::samples::{MAX_MATERIAL_CHARS, MAX_NAME_CHARS, MAX_NOTES_CHARS};
use crate::store::samples::{Sample, SampleUpdate};
use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SampleCreate {
    /// Unique, e.g. "Al-polished-3".
    #[schema(min_length = 1, max_length = 200, pattern = "^[^\\u0000]*$")]
    pub name: String,
    /// Material name known to the optics table (Al, Ag, Au) or free text.
    #[schema(min_length = 1, max_length = 100, pattern = "^[^\\u0000]*$")]
    pub material: String,
    #[serde(default)]
    #[schema(max_length = 10000, pattern = "^[^\\u0000]*$")]
    pub notes: String,
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SamplePatch {
    #[schema(min_length = 1, max_length = 200, pattern = "^[^\\u0000]*$")]
    pub name: Option<String>,
    #[schema(min_length = 1, max_length = 100, pattern = "^[^\\u0000]*$")]
    pub material: Option<String>,
    #[schema(max_length = 10000, pattern = "^[^\\u0000]*$")]
    pub notes: Option<String>,
}

/// A physical specimen that AFM batches, sweeps and predictions hang off.
#[derive(Debug, Serialize, ToSchema)]
pub struct SampleBody {
    pub id: i64,
    pub name: String,
    pub material: String,
    pub notes: String,
    /// Unix milliseconds.
    pub created_at: i64,
    pub updated_at: i64,
}

impl From<Sample> for SampleBody {
    fn from(s: Sample) -> Self {
        SampleBody {
            id: s.id,
            name: s.name,
            material: s.material,
            notes: s.notes,
            created_at: s.created_at,
            updated_at: s.updated_at,
        }
    }
}

#[derive(Debug, Serialize, ToSchema)]
pub struct SamplePage {
    pub items: Vec<SampleBody>,
    /// Cursor of the next page (`before`), null on the last.
    pub next_before: Option<i64>,
}

const _: () =
    assert!(MAX_NAME_CHARS == 200 && MAX_MATERIAL_CHARS == 100 && MAX_NOTES_CHARS == 10_000);

#[utoipa::path(post, path = "/api/v1/samples", operation_id = "samples_create", tag = "samples", request_body = SampleCreate,
    responses(
        (status = 201, description = "created", body = SampleBody,
            headers(("Location" = String, description = "URL of the new sample"))),
        (status = 400, description = "unreadable body", body = super::ErrorBody),
        (status = 401, description = "no or wrong API key", body = super::ErrorBody),
        (status = 409, description = "name taken", body = super::ErrorBody),
        (status = 413, description = "body too large", body = super::ErrorBody),
        (status = 422, description = "a field is not usable", body = super::ErrorBody)))]
pub async fn samples_create(
    State(s): State<AppState>,
    Json(b): Json<SampleCreate>,
) -> ApiResult<Response> {
    let sample = s
        .service
        .sample_create(&b.name, &b.material, &b.notes)
        .await?;
    Ok(created(
        format!("/api/v1/samples/{}", sample.id),
        SampleBody::from(sample),
    ))
}

#[utoipa::path(get, path = "/api/v1/samples", operation_id = "samples_list", tag = "samples", params(PageQuery),
    responses((status = 200, description = "samples, newest first", body = SamplePage),
              (status = 400, description = "unreadable query", body = super::ErrorBody),
              (status = 401, description = "no or wrong API key", body = super::ErrorBody),
              (status = 422, description = "limit out of range", body = super::ErrorBody)))]
pub async fn samples_list(
    State(s): State<AppState>,
    Query(q): Query<PageQuery>,
) -> ApiResult<Json<SamplePage>> {
    let p = s.service.sample_list(q.page()?).await?;
    Ok(Json(SamplePage {
        items: p.items.into_iter().map(Into::into).collect(),
        next_before: p.next_before,
    }))
}

#[utoipa::path(get, path = "/api/v1/samples/{id}", operation_id = "sample_get", tag = "samples", params(("id" = i64, Path)),
    responses((status = 200, description = "the sample", body = SampleBody),
              (status = 400, description = "id is not an integer", body = super::ErrorBody),
              (status = 401, description = "no or wrong API key", body = super::ErrorBody),
              (status = 404, description = "no such sample", body = super::ErrorBody)))]
pub async fn sample_get(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<SampleBody>> {
    Ok(Json(s.service.sample_get(id).await?.into()))
}

#[utoipa::path(patch, path = "/api/v1/samples/{id}", operation_id = "sample_update", tag = "samples", params(("id" = i64, Path)), request_body = SamplePatch,
    responses((status = 200, description = "updated", body = SampleBody),
              (status = 400, description = "unreadable body or id", body = super::ErrorBody),
              (status = 401, description = "no or wrong API key", body = super::ErrorBody),
              (status = 404, description = "no such sample", body = super::ErrorBody),
              (status = 409, description = "name taken", body = super::ErrorBody),
              (status = 413, description = "body too large", body = super::ErrorBody),
              (status = 422, description = "a field is not usable", body = super::ErrorBody)))]
pub async fn sample_update(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Json(b): Json<SamplePatch>,
) -> ApiResult<Json<SampleBody>> {
    let u = SampleUpdate {
        name: b.name,
        material: b.material,
        notes: b.notes,
    };
    Ok(Json(s.service.sample_update(id, u).await?.into()))
}

#[utoipa::path(delete, path = "/api/v1/samples/{id}", operation_id = "sample_delete", tag = "samples", params(("id" = i64, Path)),
    responses((status = 204, description = "deleted with its AFM batches and predictions"),
              (status = 400, description = "id is not an integer", body = super::ErrorBody),
              (status = 401, description = "no or wrong API key", body = super::ErrorBody),
              (status = 404, description = "no such sample", body = super::ErrorBody),
              (status = 409, description = "the sample has sweeps or pending predictions", body = super::ErrorBody)))]
pub async fn sample_delete(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> Result<StatusCode, ApiError> {
    s.service.sample_delete(id).await?;
    Ok(StatusCode::NO_CONTENT)
}
