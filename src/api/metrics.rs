//! `/healthz` and `/metrics` (Prometheus text exposition format, version 0.0.4).

use super::extract::Json;
use super::instrument::InstrumentStatusBody;
use super::{ApiError, ApiResult, AppState, ErrorBody};
use crate::queue::{JobState, Lane};
use axum::extract::{Request, State};
use axum::http::{HeaderValue, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::fmt::Write;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};
use utoipa::ToSchema;

/// Upper bounds, seconds, of the request-duration histogram's buckets (`+Inf` is implied):
/// fine below 5 ms, where the status endpoints' target lies (issue #15), coarse above.
pub const DURATION_BUCKETS_S: [f64; 11] = [
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.5, 1.0, 5.0,
];

/// Counters kept in memory (they restart at zero with the process, as Prometheus expects).
#[derive(Default)]
pub struct Metrics {
    /// Responses by class: 2xx, 3xx, 4xx, 5xx.
    responses: [AtomicU64; 4],
    /// Requests whose handling took at most `DURATION_BUCKETS_S[i]` (non-cumulative here; the
    /// exposition sums them), the last slot for the rest.
    duration_buckets: [AtomicU64; DURATION_BUCKETS_S.len() + 1],
    /// Sum of all handling times, ns.
    duration_sum_ns: AtomicU64,
    pub started_ms: AtomicU64,
}

impl Metrics {
    fn observe(&self, d: Duration) {
        let s = d.as_secs_f64();
        let i = DURATION_BUCKETS_S
            .iter()
            .position(|&b| s <= b)
            .unwrap_or(DURATION_BUCKETS_S.len());
        self.duration_buckets[i].fetch_add(1, Ordering::Relaxed);
        self.duration_sum_ns.fetch_add(
            u64::try_from(d.as_nanos()).unwrap_or(u64::MAX),
            Ordering::Relaxed,
        );
    }
}

/// Counts every response by status class and times its handling: from when the router got the
/// request to when the handler's response (its head; a streamed body goes on after) was ready.
/// The time goes into the `gonio_http_request_duration_seconds` histogram and, as
/// `Server-Timing: app;dur=<ms>` (W3C Server Timing), onto the response, so a client (or the
/// browser's network panel, or `gonio bench load`) can tell the server's share of a slow
/// request from the network's and its own wake-ups.
pub async fn count_requests(State(s): State<AppState>, req: Request, next: Next) -> Response {
    let t0 = Instant::now();
    let mut resp = next.run(req).await;
    let took = t0.elapsed();
    let class = (resp.status().as_u16() / 100).clamp(2, 5) as usize - 2;
    s.metrics.responses[class].fetch_add(1, Ordering::Relaxed);
    s.metrics.observe(took);
    if let Ok(v) = HeaderValue::from_str(&format!("app;dur={:.3}", took.as_secs_f64() * 1e3)) {
        resp.headers_mut().append(SERVER_TIMING, v);
    }
    resp
}

/// `Server-Timing` (not among `http`'s named headers).
pub const SERVER_TIMING: header::HeaderName = header::HeaderName::from_static("server-timing");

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
    let _ = writeln!(
        w,
        "# HELP gonio_http_request_duration_seconds Time from a request's arrival at the router to its response head."
    );
    let _ = writeln!(w, "# TYPE gonio_http_request_duration_seconds histogram");
    let mut cumulative = 0u64;
    for (i, le) in DURATION_BUCKETS_S.iter().enumerate() {
        cumulative += s.metrics.duration_buckets[i].load(Ordering::Relaxed);
        let _ = writeln!(
            w,
            "gonio_http_request_duration_seconds_bucket{{le=\"{le}\"}} {cumulative}"
        );
    }
    cumulative += s.metrics.duration_buckets[DURATION_BUCKETS_S.len()].load(Ordering::Relaxed);
    let _ = writeln!(
        w,
        "gonio_http_request_duration_seconds_bucket{{le=\"+Inf\"}} {cumulative}"
    );
    let _ = writeln!(
        w,
        "gonio_http_request_duration_seconds_sum {}",
        s.metrics.duration_sum_ns.load(Ordering::Relaxed) as f64 / 1e9
    );
    let _ = writeln!(w, "gonio_http_request_duration_seconds_count {cumulative}");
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Prometheus buckets are `le` (≤ their bound): a time on a bound belongs to it, a time
    /// just above it to the next, beyond the last to `+Inf`; the sum is the times' sum.
    #[test]
    fn a_duration_lands_in_the_first_bucket_whose_bound_it_does_not_exceed() {
        let m = Metrics::default();
        let times_us = [1_000, 1_001, 300, 4_999, 7_000_000, 5_000_000];
        for us in times_us {
            m.observe(Duration::from_micros(us));
        }
        let count = |le: f64| {
            let i = DURATION_BUCKETS_S.iter().position(|&b| b == le).unwrap();
            m.duration_buckets[i].load(Ordering::Relaxed)
        };
        assert_eq!(count(0.0005), 1, "300 us");
        assert_eq!(count(0.001), 1, "exactly 1 ms");
        assert_eq!(count(0.002), 1, "1.001 ms");
        assert_eq!(count(0.005), 1, "4.999 ms");
        assert_eq!(count(5.0), 1, "exactly 5 s");
        assert_eq!(
            m.duration_buckets[DURATION_BUCKETS_S.len()].load(Ordering::Relaxed),
            1
        );
        let total: u64 = m
            .duration_buckets
            .iter()
            .map(|b| b.load(Ordering::Relaxed))
            .sum();
        assert_eq!(total, times_us.len() as u64);
        let sum_us: u64 = times_us.iter().sum();
        assert_eq!(m.duration_sum_ns.load(Ordering::Relaxed), sum_us * 1000);
    }
}
