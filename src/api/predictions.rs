//! `/api/v1/predictions`: create (a compute job), list, get as JSON or CSV, compare with a
//! sweep in measured units, plot. And `/api/v1/calibrations`: fix G from a reference sample.

use super::plot::{PlotFormat, PlotSpec, Series, render};
use super::{ApiError, ApiResult, AppState};
use crate::physics::material;
use crate::physics::{Interpolation, Method};
use crate::queue::compute::PredictionParams;
use crate::queue::{Job, JobSpec};
use crate::store::calibrations::{Calibration, NewCalibration};
use crate::store::predictions::{CsvKind, PredictionRow, PredictionState};
use crate::store::samples::Sample;
use crate::sweep::compare::{self, Agreement};
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

/// A θl range, degrees, both ends included.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct AngleRange {
    pub from: f64,
    pub to: f64,
    pub step: f64,
}

/// How anisotropic surfaces are handled (`gonio predict --interpolation`), in one object so the
/// request shape can move as a whole: `"surface": {"interpolation": "elliptic"}`.
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SurfaceOptions {
    /// "auto" (default), "elliptic" or "linear": the MACF interpolation between profile
    /// directions; the prediction's report says which ran and why.
    #[serde(default)]
    #[schema(value_type = String)]
    pub interpolation: Interpolation,
}

/// The parameters of `gonio predict`, in degrees and um.
#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct PredictionCreate {
    pub sample_id: i64,
    /// "macf" (default).
    #[serde(default)]
    #[schema(value_type = String)]
    pub method: Method,
    /// Camera angle; default from `[sweep] theta_v_deg`.
    pub theta_v_deg: Option<f64>,
    /// Explicit θl list …
    pub theta_l_deg: Option<Vec<f64>>,
    /// … or a range (default −89..89 step 1).
    pub theta_l: Option<AngleRange>,
    /// Default from `[optics] wavelength_um`.
    pub wavelength_um: Option<f64>,
    /// Complex index like "0.8126+6.0481i" …
    pub index: Option<String>,
    /// … or a material name (default: the sample's material).
    pub material: Option<String>,
    /// Sample azimuths of the plane of incidence (default [0]).
    pub azimuths_deg: Option<Vec<f64>>,
    /// AFM batches to use (default: all of the sample's).
    pub batch_ids: Option<Vec<i64>>,
    /// Anisotropy handling (default: automatic interpolation).
    #[serde(default)]
    pub surface: SurfaceOptions,
    #[serde(default)]
    pub priority: i64,
}

#[derive(Serialize)]
pub struct Created {
    pub prediction: PredictionRow,
    pub job: Job,
}

fn expand_range(r: &AngleRange) -> ApiResult<Vec<f64>> {
    if !(r.from.is_finite()
        && r.to.is_finite()
        && r.step.is_finite()
        && r.step > 0.0
        && r.from <= r.to)
    {
        return Err(ApiError::bad(
            "theta_l needs finite from <= to and a positive step",
        ));
    }
    let n = ((r.to - r.from) / r.step + 1e-9).floor() as usize + 1;
    if n > 10_000 {
        return Err(ApiError::bad(format!(
            "theta_l gives {n} angles; at most 10000"
        )));
    }
    Ok((0..n)
        .map(|k| ((r.from + k as f64 * r.step) * 1e9).round() / 1e9)
        .collect())
}

#[utoipa::path(post, path = "/api/v1/predictions", tag = "predictions", request_body = PredictionCreate,
    responses((status = 202, description = "queued as a compute job"), (status = 400, description = "bad parameters")))]
pub async fn predictions_create(
    State(s): State<AppState>,
    Json(b): Json<PredictionCreate>,
) -> ApiResult<(StatusCode, Json<Created>)> {
    let sample = s.store.sample_get(b.sample_id).await?;
    let theta_v_deg = b.theta_v_deg.unwrap_or(s.config.sweep.theta_v_deg);
    if !(theta_v_deg.is_finite() && theta_v_deg.abs() < 90.0) {
        return Err(ApiError::bad(format!(
            "theta_v_deg {theta_v_deg} must be in (-90, 90)"
        )));
    }
    let theta_l_deg = match (&b.theta_l_deg, &b.theta_l) {
        (Some(_), Some(_)) => return Err(ApiError::bad("give theta_l_deg or theta_l, not both")),
        (Some(list), None) => list.clone(),
        (None, Some(r)) => expand_range(r)?,
        (None, None) => expand_range(&AngleRange {
            from: -89.0,
            to: 89.0,
            step: 1.0,
        })?,
    };
    if theta_l_deg.is_empty()
        || theta_l_deg
            .iter()
            .any(|t| !(t.is_finite() && t.abs() < 90.0))
    {
        return Err(ApiError::bad(
            "theta_l angles must be finite and inside (-90, 90)",
        ));
    }
    let wavelength_um = b.wavelength_um.unwrap_or(s.config.optics.wavelength_um);
    if !(wavelength_um.is_finite() && wavelength_um > 0.0) {
        return Err(ApiError::bad(format!(
            "wavelength_um {wavelength_um} must be positive"
        )));
    }
    let (index, material_name) = match (&b.index, &b.material) {
        (Some(_), Some(_)) => return Err(ApiError::bad("give index or material, not both")),
        (Some(text), None) => (
            material::parse_index(text).map_err(|e| ApiError::bad(e.to_string()))?,
            None,
        ),
        (None, m) => {
            let name = m.clone().unwrap_or_else(|| sample.material.clone());
            let mat = material::lookup(&name).ok_or_else(|| {
                let known: Vec<&str> = material::all().iter().map(|m| m.name).collect();
                ApiError::bad(format!(
                    "unknown material {name:?}; known: {}; or give `index` as n+κi",
                    known.join(", ")
                ))
            })?;
            (
                mat.index_at(wavelength_um)
                    .map_err(|e| ApiError::bad(e.to_string()))?,
                Some(mat.name.to_string()),
            )
        }
    };
    let azimuths_deg = b.azimuths_deg.unwrap_or_else(|| vec![0.0]);
    if azimuths_deg.is_empty() || azimuths_deg.iter().any(|a| !a.is_finite()) {
        return Err(ApiError::bad(
            "azimuths_deg must be a non-empty list of finite angles",
        ));
    }
    let all = s.store.afm_batch_ids(sample.id).await?;
    let batch_ids = match b.batch_ids {
        Some(ids) => {
            if let Some(bad) = ids.iter().find(|id| !all.contains(id)) {
                return Err(ApiError::bad(format!(
                    "AFM batch {bad} does not belong to sample {}",
                    sample.id
                )));
            }
            ids
        }
        None => all,
    };
    if batch_ids.is_empty() {
        return Err(ApiError::bad(format!(
            "sample {} has no AFM batches; upload profiles to /api/v1/samples/{}/afm first",
            sample.id, sample.id
        )));
    }
    let params = PredictionParams {
        method: b.method,
        theta_v_deg,
        theta_l_deg,
        wavelength_um,
        index: [index.re, index.im],
        material: material_name,
        azimuths_deg,
        interpolation: b.surface.interpolation,
    };
    let method = serde_json::to_value(params.method)
        .ok()
        .and_then(|v| v.as_str().map(str::to_string))
        .unwrap_or_default();
    let params_json =
        serde_json::to_value(&params).map_err(|e| ApiError::Internal(e.to_string()))?;
    let prediction = s
        .store
        .prediction_create(sample.id, &method, &params_json, &batch_ids)
        .await?;
    let job = s
        .queue
        .enqueue(
            JobSpec::Predict {
                prediction_id: prediction.id,
            },
            b.priority,
        )
        .await?;
    Ok((StatusCode::ACCEPTED, Json(Created { prediction, job })))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct ListFilter {
    pub sample_id: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/predictions", tag = "predictions", params(ListFilter),
    responses((status = 200, description = "predictions, newest first")))]
pub async fn predictions_list(
    State(s): State<AppState>,
    Query(f): Query<ListFilter>,
) -> ApiResult<Json<Vec<PredictionRow>>> {
    Ok(Json(s.store.prediction_list(f.sample_id).await?))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct GetFormat {
    /// json (default) or csv; `Accept: text/csv` also selects CSV.
    pub format: Option<String>,
    /// CSV with diffuse and coherent columns.
    #[serde(default)]
    pub components: bool,
}

#[utoipa::path(get, path = "/api/v1/predictions/{id}", tag = "predictions", params(("id" = i64, Path), GetFormat),
    responses((status = 200, description = "the prediction (JSON) or its curves (CSV)"),
              (status = 409, description = "CSV asked for before the prediction is done")))]
pub async fn prediction_get(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Query(f): Query<GetFormat>,
    headers: HeaderMap,
) -> ApiResult<Response> {
    let wants_csv = match f.format.as_deref() {
        Some("csv") => true,
        Some("json") | None => {
            f.format.is_none()
                && headers
                    .get(header::ACCEPT)
                    .and_then(|v| v.to_str().ok())
                    .is_some_and(|a| a.contains("text/csv"))
        }
        Some(other) => return Err(ApiError::bad(format!("format {other:?}: use json or csv"))),
    };
    if !wants_csv {
        return Ok(Json(s.store.prediction_get(id).await?).into_response());
    }
    let kind = if f.components {
        CsvKind::Components
    } else {
        CsvKind::Intensity
    };
    match s.store.prediction_csv(id, kind).await? {
        Some(csv) => Ok(([(header::CONTENT_TYPE, "text/csv; charset=utf-8")], csv).into_response()),
        None => Err(ApiError::Conflict(format!(
            "prediction {id} is not done yet; poll its job"
        ))),
    }
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct CompareQuery {
    /// The sweep to compare with (default: the sample's newest sweep with points).
    pub sweep_id: Option<i64>,
    /// The calibration giving G (default: newest for the sample's material and this setup).
    pub calibration_id: Option<i64>,
}

#[derive(Serialize)]
pub struct Comparison {
    pub prediction_id: i64,
    pub sweep_id: i64,
    pub calibration_id: i64,
    /// Counts/s per um² of predicted flux.
    pub g: f64,
    pub theta_l_deg: Vec<f64>,
    /// Counts/s over the ROI.
    pub measured: Vec<f64>,
    pub measured_sigma: Vec<f64>,
    /// G·Φ, counts/s.
    pub predicted: Vec<f64>,
    #[serde(flatten)]
    pub agreement: Agreement,
}

async fn done_prediction(s: &AppState, id: i64) -> ApiResult<(PredictionRow, Sample)> {
    let p = s.store.prediction_get(id).await?;
    if p.state != PredictionState::Done {
        return Err(ApiError::Conflict(
            format!("prediction {id} is {:?}, not done", p.state).to_lowercase(),
        ));
    }
    let sample = s.store.sample_get(p.sample_id).await?;
    Ok((p, sample))
}

async fn sweep_for(s: &AppState, sample: &Sample, sweep_id: Option<i64>) -> ApiResult<Option<i64>> {
    if let Some(id) = sweep_id {
        let sw = s.store.sweep_get(id).await?;
        if sw.sample_id != sample.id {
            return Err(ApiError::bad(format!(
                "sweep {id} measured sample {}, not sample {}",
                sw.sample_id, sample.id
            )));
        }
        return Ok(Some(id));
    }
    Ok(s.store
        .sweep_list(Some(sample.id))
        .await?
        .into_iter()
        .find(|sw| sw.points_stored >= 2)
        .map(|sw| sw.id))
}

fn paired(p: &PredictionRow, points: &[crate::store::sweeps::SweepPoint]) -> compare::Paired {
    let curves = p.result.as_ref().expect("done predictions have results");
    compare::pair(
        &compare::measured_curve(points),
        &curves.theta_l_deg,
        &curves.mean_intensity(),
    )
}

#[utoipa::path(get, path = "/api/v1/predictions/{id}/compare", tag = "predictions", params(("id" = i64, Path), CompareQuery),
    responses((status = 200, description = "prediction in measured units with NRMSE and peak-ratio error"),
              (status = 409, description = "no calibration or no sweep yet")))]
pub async fn prediction_compare(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<CompareQuery>,
) -> ApiResult<Json<Comparison>> {
    let (p, sample) = done_prediction(&s, id).await?;
    let cal = match q.calibration_id {
        Some(cid) => s.store.calibration_get(cid).await?,
        None => s.store.calibration_latest(&sample.material, &s.config.optics.setup).await?.ok_or_else(|| {
            ApiError::Conflict(format!(
                "no calibration for material {:?} and setup {:?}; POST /api/v1/calibrations with a reference sweep first",
                sample.material, s.config.optics.setup
            ))
        })?,
    };
    let sweep_id = sweep_for(&s, &sample, q.sweep_id).await?.ok_or_else(|| {
        ApiError::Conflict(format!(
            "sample {} has no sweep with points to compare with",
            sample.id
        ))
    })?;
    let points = s.store.sweep_points(sweep_id).await?;
    let pr = paired(&p, &points);
    let agreement =
        compare::agreement(&pr, cal.g).map_err(|e| ApiError::Conflict(e.to_string()))?;
    Ok(Json(Comparison {
        prediction_id: id,
        sweep_id,
        calibration_id: cal.id,
        g: cal.g,
        predicted: pr.predicted.iter().map(|v| v * cal.g).collect(),
        theta_l_deg: pr.theta_l_deg,
        measured: pr.measured,
        measured_sigma: pr.sigma,
        agreement,
    }))
}

#[derive(Debug, Deserialize, IntoParams)]
pub struct PlotQuery {
    /// svg (default) or png.
    pub format: Option<String>,
    pub sweep_id: Option<i64>,
    pub calibration_id: Option<i64>,
}

#[utoipa::path(get, path = "/api/v1/predictions/{id}/plot", tag = "predictions", params(("id" = i64, Path), PlotQuery),
    responses((status = 200, description = "SVG or PNG: predicted curves, and the measured sweep when one exists")))]
pub async fn prediction_plot(
    State(s): State<AppState>,
    Path(id): Path<i64>,
    Query(q): Query<PlotQuery>,
) -> ApiResult<Response> {
    let format = match q.format.as_deref() {
        None | Some("svg") => PlotFormat::Svg,
        Some("png") => PlotFormat::Png,
        Some(other) => return Err(ApiError::bad(format!("format {other:?}: use svg or png"))),
    };
    let (p, sample) = done_prediction(&s, id).await?;
    let curves = p.result.clone().expect("done predictions have results");
    let cal = match q.calibration_id {
        Some(cid) => Some(s.store.calibration_get(cid).await?),
        None => {
            s.store
                .calibration_latest(&sample.material, &s.config.optics.setup)
                .await?
        }
    };
    let sweep = sweep_for(&s, &sample, q.sweep_id).await?;
    // Measured points are drawn only when the prediction is in counts/s too: with a
    // calibration, or (uncalibrated) scaled to the sweep by least squares.
    let (scale, in_counts, note) = match (&cal, sweep) {
        (Some(c), _) => (c.g, true, format!("G from calibration {}", c.id)),
        (None, Some(sw)) => {
            let pr = paired(&p, &s.store.sweep_points(sw).await?);
            match compare::fit_scale(&pr) {
                Ok(g) => (g, true, "scaled to fit, uncalibrated".to_string()),
                Err(_) => (1.0, false, String::new()),
            }
        }
        (None, None) => (1.0, false, String::new()),
    };
    let mut series = Vec::new();
    for c in &curves.curves {
        series.push(Series {
            label: format!("predicted, φ = {}°", c.azimuth_deg),
            theta_l_deg: curves.theta_l_deg.clone(),
            values: c.intensity.iter().map(|v| v * scale).collect(),
            points: false,
        });
    }
    if let (Some(sw), true) = (sweep, in_counts) {
        let m = compare::measured_curve(&s.store.sweep_points(sw).await?);
        series.push(Series {
            label: format!("measured, sweep {sw}"),
            theta_l_deg: m.iter().map(|p| p.theta_l_deg).collect(),
            values: m.iter().map(|p| p.flux).collect(),
            points: true,
        });
    }
    let y_label = if in_counts {
        "counts/s".to_string()
    } else {
        "flux Φ (um², G = 1)".to_string()
    };
    let spec = PlotSpec {
        title: format!(
            "{} — prediction {id}{}",
            sample.name,
            if note.is_empty() {
                String::new()
            } else {
                format!(" ({note})")
            }
        ),
        y_label,
        series,
    };
    let bytes = tokio::task::spawn_blocking(move || render(&spec, format))
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let ct = match format {
        PlotFormat::Svg => "image/svg+xml",
        PlotFormat::Png => "image/png",
    };
    Ok(([(header::CONTENT_TYPE, ct)], bytes).into_response())
}

#[derive(Debug, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct CalibrationCreate {
    /// A sweep of the reference sample.
    pub sweep_id: i64,
    /// A finished prediction of the same sample.
    pub prediction_id: i64,
    /// Optical setup name (default from `[optics] setup`).
    pub setup: Option<String>,
}

#[utoipa::path(post, path = "/api/v1/calibrations", tag = "calibrations", request_body = CalibrationCreate,
    responses((status = 201, description = "G fixed for the sample's material and the setup"),
              (status = 409, description = "prediction not done or too few overlapping points")))]
pub async fn calibrations_create(
    State(s): State<AppState>,
    Json(b): Json<CalibrationCreate>,
) -> ApiResult<(StatusCode, Json<Calibration>)> {
    let (p, sample) = done_prediction(&s, b.prediction_id).await?;
    let sweep = s.store.sweep_get(b.sweep_id).await?;
    if sweep.sample_id != sample.id {
        return Err(ApiError::bad(format!(
            "sweep {} measured sample {}, but prediction {} is of sample {}",
            sweep.id, sweep.sample_id, p.id, sample.id
        )));
    }
    let pr = paired(&p, &s.store.sweep_points(sweep.id).await?);
    let g = compare::fit_scale(&pr).map_err(|e| ApiError::Conflict(e.to_string()))?;
    let a = compare::agreement(&pr, g).map_err(|e| ApiError::Conflict(e.to_string()))?;
    let c = s
        .store
        .calibration_create(NewCalibration {
            material: sample.material.clone(),
            setup: b.setup.unwrap_or_else(|| s.config.optics.setup.clone()),
            g,
            reference_sweep: sweep.id,
            reference_prediction: p.id,
            nrmse: a.nrmse,
            peak_ratio_error: a.peak_ratio_error,
            points: a.points as i64,
        })
        .await?;
    Ok((StatusCode::CREATED, Json(c)))
}

#[utoipa::path(get, path = "/api/v1/calibrations", tag = "calibrations", responses((status = 200, description = "all calibrations, newest first")))]
pub async fn calibrations_list(State(s): State<AppState>) -> ApiResult<Json<Vec<Calibration>>> {
    Ok(Json(s.store.calibration_list().await?))
}

#[utoipa::path(get, path = "/api/v1/calibrations/{id}", tag = "calibrations", params(("id" = i64, Path)),
    responses((status = 200, description = "the calibration")))]
pub async fn calibration_get(
    State(s): State<AppState>,
    Path(id): Path<i64>,
) -> ApiResult<Json<Calibration>> {
    Ok(Json(s.store.calibration_get(id).await?))
}
