//! `/healthz` and `/metrics` (Prometheus text exposition format, version 0.0.4).

use super::extract::Json;
use super::instrument::InstrumentStatusBody;
use super::{ApiError, ApiResult, AppState, ErrorBody};
use crate::queue::{JobState, Lane};
use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use utoipa::ToSchema;

/// Counters kept in memory (they restart at zero with the process, as Prometheus expects).
#[derive(Default)]
pub struct Metrics {
    /// Responses by class: 2xx, 3xx, 4xx, 5xx.
    responses: [AtomicU64; 4],
    pub started_ms: AtomicU64,
}

pub async fn count_requests(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let resp = next.run(req).await;
    let class = (resp.status().as_u16() / 100).clamp(2, 5) as usize - 2;
    s.metrics.responses[class].fetch_add(1, Ordering::Relaxed);
    resp
}

#[derive(Debug, Serialize, ToSchema)]
pub struct Health {
    /// Always "ok" (an unhealthy service answers 503 instead).
    #[schema(example = "ok")]
    pub status: String,
    pub instrument: InstrumentStatusBody,
}

#[utoipa::path(get, path = "/healthz", operation_id = "healthz", tag = "operations",
    responses((status = 200, description = "database answers", body = Health),
              (status = 503, description = "database unavailable", body = ErrorBody)))]
pub async fn healthz(State(s): State<AppState>) -> ApiResult<Json<Health>> {
    s.service.store().ping().await.map_err(|e| {
        tracing::error!(error = %e, "health check failed");
        ApiError::Unavailable("database unavailable".into())
    })?;
    let status = s.service.instrument_status().await;
    Ok(Json(Health {
        status: "ok".into(),
        instrument: status.into(),
    }))
}

#[utoipa::path(get, path = "/metrics", operation_id = "metrics", tag = "operations",
    responses((status = 200, description = "Prometheus text format", content_type = "text/plain; version=0.0.4", body = String),
              (status = 401, description = "no or wrong API key", body = ErrorBody)))]
pub async fn metrics(State(s): State<AppState>) -> ApiResult<Response> {
    let mut out = String::new();
    let w = &mut out;
    let _ = writeln!(
        w,
        "# HELP gonio_http_responses_total HTTP responses by status class."
    );
    let _ = writeln!(w, "# TYPE gonio_http_responses_total counter");
    for (i, class) in ["2xx", "3xx", "4xx", "5xx"].iter().enumerate() {
        let _ = writeln!(
            w,
            "gonio_http_responses_total{{class=\"{class}\"}} {}",
            s.metrics.responses[i].load(Ordering::Relaxed)
        );
    }
    let counts = s
        .service
        .queue()
        .counts()
        .await
        .map_err(crate::service::ServiceError::from)?;
    let _ = writeln!(
        w,
        "# HELP gonio_jobs Jobs in the queue table by lane and state."
    );
    let _ = writeln!(w, "# TYPE gonio_jobs gauge");
    for lane in [Lane::Instrument, Lane::Compute] {
        for st in JobState::ALL {
            let n: i64 = counts
                .iter()
                .filter(|(l, s, _)| *l == lane && *s == st)
                .map(|(_, _, n)| n)
                .sum();
            let lane = lane.as_str();
            let _ = writeln!(w, "gonio_jobs{{lane=\"{lane}\",state=\"{st}\"}} {n}");
        }
    }
    let points = s
        .service
        .store()
        .sweep_point_count()
        .await
        .map_err(crate::service::ServiceError::from)?;
    let _ = writeln!(w, "# HELP gonio_sweep_points Measured points stored.");
    let _ = writeln!(w, "# TYPE gonio_sweep_points gauge");
    let _ = writeln!(w, "gonio_sweep_points {points}");
    let st = s.service.instrument_status().await;
    let _ = writeln!(
        w,
        "# HELP gonio_stage_position_degrees Last known stage angle."
    );
    let _ = writeln!(w, "# TYPE gonio_stage_position_degrees gauge");
    if let Some(p) = st.position_deg {
        let _ = writeln!(w, "gonio_stage_position_degrees {p}");
    }
    let _ = writeln!(w, "# HELP gonio_stage_homed Whether the stage is homed.");
    let _ = writeln!(w, "# TYPE gonio_stage_homed gauge");
    let _ = writeln!(w, "gonio_stage_homed {}", u8::from(st.homed));
    Ok(([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], out).into_response())
}
