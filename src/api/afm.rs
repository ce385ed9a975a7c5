//! `/api/v1/samples/{id}/afm`: upload one tilt batch of AFM files (multipart), list batches;
//! `/api/v1/afm/{id}`: one batch with its files and statistics.
//!
//! Every file is parsed and the whole batch prepared (channel choice, line screening, one tilt
//! per batch) before anything is stored; a bad file rejects the upload with a 400 naming it,
//! and nothing is written.

use super::{ApiError, ApiResult, AppState};
use crate::afm::{self, ChannelSelector, batch};
use crate::store::afm::{AfmBatch, NewAfmBatch, NewAfmFile};
use axum::Json;
use axum::extract::multipart::MultipartError;
use axum::extract::{Multipart, Path, State};
use axum::http::StatusCode;

/// One uploaded file.
struct Upload {
    name: String,
    bytes: Vec<u8>,
}

fn multipart_error(e: MultipartError) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        ApiError::TooLarge(format!(
            "upload too large: {}; the limit is api.max_upload_mib",
            e.body_text()
        ))
    } else {
        ApiError::bad(format!("malformed multipart body: {}", e.body_text()))
    }
}

fn parse_selector(text: &str) -> Option<ChannelSelector> {
    let t = text.trim();
    if t.is_empty() {
        return None;
    }
    Some(match t.parse::<usize>() {
        Ok(i) => ChannelSelector::Index(i),
        Err(_) => ChannelSelector::Name(t.to_string()),
    })
}

#[utoipa::path(post, path = "/api/v1/samples/{id}/afm", tag = "afm", params(("id" = i64, Path)),
    request_body(content_type = "multipart/form-data",
        description = "parts: one or more files (any field name with a filename); optional text fields \
                       `azimuth_deg` (direction of the scan lines, default 0), `batch` (name), \
                       `channel` (name or index; default the topography channel)"),
    responses((status = 201, description = "batch stored with its statistics"),
              (status = 400, description = "a file is not a readable AFM scan (named); nothing stored"),
              (status = 413, description = "upload larger than api.max_upload_mib")))]
pub async fn afm_upload(
    State(s): State<AppState>,
    Path(sample_id): Path<i64>,
    mut mp: Multipart,
) -> ApiResult<(StatusCode, Json<AfmBatch>)> {
    s.store.sample_get(sample_id).await?;
    let mut files = Vec::new();
    let (mut azimuth_deg, mut batch_name, mut channel) = (0.0f64, None::<String>, None::<String>);
    while let Some(field) = mp.next_field().await.map_err(multipart_error)? {
        let field_name = field.name().unwrap_or("").to_string();
        match field.file_name().map(str::to_string) {
            Some(name) => {
                let bytes = field.bytes().await.map_err(multipart_error)?;
                files.push(Upload {
                    name,
                    bytes: bytes.to_vec(),
                });
            }
            None => {
                let text = field.text().await.map_err(multipart_error)?;
                match field_name.as_str() {
                    "azimuth_deg" => {
                        azimuth_deg = text
                            .trim()
                            .parse::<f64>()
                            .ok()
                            .filter(|a| a.is_finite())
                            .ok_or_else(|| {
                                ApiError::bad(format!(
                                    "field azimuth_deg: {text:?} is not an angle in degrees"
                                ))
                            })?;
                    }
                    "batch" => batch_name = Some(text.trim().to_string()).filter(|t| !t.is_empty()),
                    "channel" => channel = Some(text),
                    other => {
                        return Err(ApiError::bad(format!(
                            "unknown field {other:?}; use file parts and azimuth_deg, batch, channel"
                        )));
                    }
                }
            }
        }
    }
    if files.is_empty() {
        return Err(ApiError::bad(
            "no files in the upload: send them as multipart file parts",
        ));
    }
    let name = batch_name.unwrap_or_else(|| format!("upload-{}", crate::store::now_ms()));
    let selector = channel.as_deref().and_then(parse_selector);
    let channel_label = selector.as_ref().map(|c| match c {
        ChannelSelector::Name(n) => n.clone(),
        ChannelSelector::Index(i) => i.to_string(),
    });
    let batch_for_parse = name.clone();
    // Parsing and tilt removal are CPU work on user data: a blocking thread.
    let parsed = tokio::task::spawn_blocking(
        move || -> Result<(Vec<NewAfmFile>, serde_json::Value), String> {
            let mut scans = Vec::with_capacity(files.len());
            for f in &files {
                let scan = afm::read_bytes(&f.name, &f.bytes).map_err(|e| e.to_string())?;
                scans.push(scan);
            }
            let mut chosen = Vec::with_capacity(scans.len());
            for (f, scan) in files.iter().zip(&scans) {
                let c = scan
                    .choose_height_channel(selector.as_ref())
                    .map_err(|e| format!("{}: {e}", f.name))?;
                chosen.push(c.channel);
            }
            let inputs: Vec<batch::BatchInput<'_>> = files
                .iter()
                .zip(&chosen)
                .map(|(f, ch)| batch::BatchInput {
                    label: f.name.clone(),
                    azimuth_rad: azimuth_deg.to_radians(),
                    channel: ch,
                })
                .collect();
            let prepared = batch::prepare(&batch_for_parse, &inputs).map_err(|e| e.to_string())?;
            let stats = serde_json::to_value(&prepared.stats).map_err(|e| e.to_string())?;
            let out = files
                .iter()
                .zip(&scans)
                .zip(&chosen)
                .zip(prepared.sets)
                .map(|(((f, scan), ch), set)| NewAfmFile {
                    file_name: f.name.clone(),
                    raw: f.bytes.clone(),
                    format: scan.format.to_string(),
                    channel: ch.name.clone(),
                    profiles: set,
                })
                .collect();
            Ok((out, stats))
        },
    )
    .await
    .map_err(|e| ApiError::Internal(format!("AFM parser panicked: {e}")))?
    .map_err(|e| ApiError::bad(format!("upload rejected, nothing stored: {e}")))?;
    let (files, stats) = parsed;
    let batch = s
        .store
        .afm_batch_insert(NewAfmBatch {
            sample_id,
            name,
            azimuth_deg,
            channel: channel_label,
            stats,
            files,
        })
        .await?;
    Ok((StatusCode::CREATED, Json(batch)))
}

#[utoipa::path(get, path = "/api/v1/samples/{id}/afm", tag = "afm", params(("id" = i64, Path)),
    responses((status = 200, description = "the sample's AFM batches")))]
pub async fn afm_list(
    State(s): State<AppState>,
    Path(sample_id): Path<i64>,
) -> ApiResult<Json<Vec<AfmBatch>>> {
    s.store.sample_get(sample_id).await?;
    Ok(Json(s.store.afm_batch_list(sample_id).await?))
}

#[utoipa::path(get, path = "/api/v1/afm/{id}", tag = "afm", params(("id" = i64, Path)),
    responses((status = 200, description = "one batch with files and statistics")))]
pub async fn afm_get(State(s): State<AppState>, Path(id): Path<i64>) -> ApiResult<Json<AfmBatch>> {
    Ok(Json(s.store.afm_batch_get(id).await?))
}
