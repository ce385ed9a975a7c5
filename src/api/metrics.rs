//! `/healthz` and `/metrics` (Prometheus text exposition format, version 0.0.4).

use super::{ApiError, ApiResult, AppState};
use crate::queue::JobState;
use axum::Json;
use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};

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

#[utoipa::path(get, path = "/healthz", tag = "operations",
    responses((status = 200, description = "database answers"), (status = 503, description = "database unavailable")))]
pub async fn healthz(State(s): State<AppState>) -> ApiResult<Json<serde_json::Value>> {
    s.store.ping().await.map_err(|e| {
        tracing::error!(error = %e, "health check failed");
        ApiError::Unavailable("database unavailable".into())
    })?;
    let status = s.instruments.status().await;
    Ok(Json(
        serde_json::json!({ "status": "ok", "instrument": status }),
    ))
}

#[utoipa::path(get, path = "/metrics", tag = "operations", responses((status = 200, description = "Prometheus text format")))]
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
    let jobs = s.queue.list(None).await?;
    let _ = writeln!(
        w,
        "# HELP gonio_jobs Jobs in the queue table by lane and state."
    );
    let _ = writeln!(w, "# TYPE gonio_jobs gauge");
    for lane in ["instrument", "compute"] {
        for st in JobState::ALL {
            let n = jobs
                .iter()
                .filter(|j| j.lane.as_str() == lane && j.state == st)
                .count();
            let _ = writeln!(w, "gonio_jobs{{lane=\"{lane}\",state=\"{st}\"}} {n}");
        }
    }
    let points: i64 = sqlx::query_scalar("SELECT count(*) FROM sweep_points")
        .fetch_one(s.store.pool())
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?;
    let _ = writeln!(w, "# HELP gonio_sweep_points Measured points stored.");
    let _ = writeln!(w, "# TYPE gonio_sweep_points gauge");
    let _ = writeln!(w, "gonio_sweep_points {points}");
    let st = s.instruments.status().await;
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
