//! `GET /api/v1/events`: the service's [`crate::service::Event`]s as a server-sent-events
//! stream, for the dashboard and for any script that wants to watch the lab.
//!
//! Each message is `event: <type>` with the event's JSON (tagged by `type`) as `data:`; the
//! types are documented in the OpenAPI document ([`EventBody`]). The stream reads the service's
//! broadcast bus, so a slow client never blocks a publisher: the bus keeps the last
//! [`crate::service::events::CAPACITY`] events per subscriber, and a client that falls further
//! behind receives one `lagged` message (with how many events it missed) and then continues
//! from the newest — it should re-read the state it shows. A comment line is sent every
//! [`KEEP_ALIVE`] so proxies keep an idle stream open and a dead client is noticed.

use super::AppState;
use crate::service::Event;
use axum::body::Body;
use axum::extract::{Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::sse::{self, KeepAlive, Sse};
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use std::convert::Infallible;
use std::time::Duration;
use tokio_stream::wrappers::BroadcastStream;
use tokio_stream::wrappers::errors::BroadcastStreamRecvError;
use tokio_stream::{Stream, StreamExt};
use utoipa::ToSchema;

/// Interval of the keep-alive comment on an idle stream.
pub const KEEP_ALIVE: Duration = Duration::from_secs(15);

/// One message of the stream (documentation of the `data:` JSON; the SSE `event:` field
/// carries the same `type`). Times are Unix milliseconds.
#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
#[serde(untagged)]
pub enum EventBody {
    /// `job_state`: a job changed state (`from` null when created).
    JobState(JobStateEvent),
    /// `job_progress`: a running job reported progress.
    JobProgress(JobProgressEvent),
    /// `sweep_state`: a sweep changed state; `error` is the reason of a pause (an operator
    /// prompt such as "turn the sample to azimuth 90° and resume") or of a failure.
    SweepState(SweepStateEvent),
    /// `sweep_point`: a sweep stored a measured point.
    SweepPoint(SweepPointEvent),
    /// `prediction_state`: a prediction changed state.
    PredictionState(PredictionStateEvent),
    /// `instrument`: the stage ended a home, move or stop.
    Instrument(InstrumentEvent),
    /// `lagged`: this client fell behind and missed `missed` events; re-read the state.
    Lagged(LaggedEvent),
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct JobStateEvent {
    /// "job_state"
    #[serde(rename = "type")]
    tag: String,
    job_id: i64,
    /// sweep, home, move or predict
    kind: String,
    from: Option<super::jobs::JobStateBody>,
    to: super::jobs::JobStateBody,
    message: String,
    at_ms: i64,
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct JobProgressEvent {
    /// "job_progress"
    #[serde(rename = "type")]
    tag: String,
    job_id: i64,
    progress: super::jobs::ProgressBody,
    at_ms: i64,
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct SweepStateEvent {
    /// "sweep_state"
    #[serde(rename = "type")]
    tag: String,
    sweep_id: i64,
    job_id: i64,
    from: Option<super::sweeps::SweepStateBody>,
    to: super::sweeps::SweepStateBody,
    error: Option<String>,
    at_ms: i64,
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct SweepPointEvent {
    /// "sweep_point"
    #[serde(rename = "type")]
    tag: String,
    sweep_id: i64,
    step_index: i64,
    /// Source angle θl, degrees.
    theta_l_deg: f64,
    /// Stage position read back, degrees.
    position_deg: f64,
    /// Φ, camera counts per second in the ROI.
    flux: f64,
    sigma: f64,
    at_ms: i64,
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct PredictionStateEvent {
    /// "prediction_state"
    #[serde(rename = "type")]
    tag: String,
    prediction_id: i64,
    job_id: i64,
    /// queued, running, done, failed, cancelled
    from: Option<String>,
    to: String,
    at_ms: i64,
}

#[allow(dead_code)]
#[derive(Serialize, ToSchema)]
pub struct InstrumentEvent {
    /// "instrument"
    #[serde(rename = "type")]
    tag: String,
    /// home, move or stop
    action: String,
    /// Stage angle, degrees (null: unreadable).
    position_deg: Option<f64>,
    homed: bool,
    error: Option<String>,
    at_ms: i64,
}

#[derive(Serialize, ToSchema)]
pub struct LaggedEvent {
    /// "lagged"
    #[serde(rename = "type")]
    tag: &'static str,
    /// How many events this client missed.
    missed: u64,
}

fn event_name(e: &Event) -> &'static str {
    match e {
        Event::JobState { .. } => "job_state",
        Event::JobProgress { .. } => "job_progress",
        Event::SweepState { .. } => "sweep_state",
        Event::SweepPoint { .. } => "sweep_point",
        Event::PredictionState { .. } => "prediction_state",
        Event::Instrument { .. } => "instrument",
    }
}

/// The SSE messages of a subscription: each event, or one `lagged` message when some were
/// dropped for this client.
pub fn messages(
    rx: tokio::sync::broadcast::Receiver<Event>,
) -> impl Stream<Item = Result<sse::Event, Infallible>> {
    BroadcastStream::new(rx).map(|item| {
        let msg = match item {
            Ok(e) => sse::Event::default()
                .event(event_name(&e))
                .json_data(&e)
                .unwrap_or_else(|_| sse::Event::default().comment("unserialisable event")),
            Err(BroadcastStreamRecvError::Lagged(missed)) => sse::Event::default()
                .event("lagged")
                .json_data(LaggedEvent {
                    tag: "lagged",
                    missed,
                })
                .unwrap_or_else(|_| sse::Event::default().comment("lagged")),
        };
        Ok(msg)
    })
}

#[utoipa::path(get, path = "/api/v1/events", operation_id = "events_stream", tag = "operations",
    responses((status = 200, description = "server-sent events (`text/event-stream`): `event: <type>` and the JSON of the event as `data:`; a comment line every 15 s keeps an idle stream open. A client that falls more than 1024 events behind gets one `lagged` message and continues from the newest.",
                  content((EventBody = "text/event-stream"))),
              (status = 401, description = "no or wrong API key (when reads are not open)", body = super::ErrorBody)))]
pub async fn events_stream(
    State(s): State<AppState>,
) -> Sse<impl Stream<Item = Result<sse::Event, Infallible>>> {
    Sse::new(messages(s.service.events().subscribe()))
        .keep_alive(KeepAlive::new().interval(KEEP_ALIVE))
}

/// Largest response body the ETag layer buffers; a larger one is answered without a tag.
const MAX_TAGGED_BODY: usize = 64 * 1024 * 1024;

/// FNV-1a, 64 bit: a stable content hash (the same body gives the same tag in every process).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325_u64, |h, b| {
        (h ^ u64::from(*b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

/// Whether `If-None-Match` names `tag` (weak comparison, as RFC 9110 §13.1.2 asks; `*`
/// matches any current representation).
pub fn none_match_hits(headers: &HeaderMap, tag: &str) -> bool {
    let bare = |t: &str| t.trim().trim_start_matches("W/").to_string();
    headers
        .get_all(header::IF_NONE_MATCH)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .flat_map(|v| v.split(','))
        .any(|t| t.trim() == "*" || bare(t) == bare(tag))
}

/// Conditional GET for polling clients: a successful GET gets a weak `ETag` of its body and
/// `Cache-Control: no-cache` (always revalidate); a request whose `If-None-Match` names the
/// current tag gets `304 Not Modified` with no body. A page that polls an unchanged queue
/// thus costs a hash and a few header bytes.
pub async fn conditional_get(req: Request, next: Next) -> Response {
    if req.method() != Method::GET {
        return next.run(req).await;
    }
    let asked = req.headers().clone();
    let res = next.run(req).await;
    if res.status() != StatusCode::OK || res.headers().contains_key(header::ETAG) {
        return res;
    }
    let (mut parts, body) = res.into_parts();
    let bytes = match axum::body::to_bytes(body, MAX_TAGGED_BODY).await {
        Ok(b) => b,
        Err(e) => {
            return super::ApiError::Internal(format!("response body: {e}")).into_response();
        }
    };
    let tag = format!("W/\"{:016x}\"", fnv1a(&bytes));
    let value = HeaderValue::from_str(&tag).expect("hex tag is a valid header value");
    parts.headers.insert(header::ETAG, value.clone());
    parts
        .headers
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    if none_match_hits(&asked, &tag) {
        let mut not_modified = StatusCode::NOT_MODIFIED.into_response();
        not_modified.headers_mut().insert(header::ETAG, value);
        return not_modified;
    }
    Response::from_parts(parts, Body::from(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::Events;

    fn point(i: i64) -> Event {
        Event::SweepPoint {
            sweep_id: 1,
            step_index: i,
            theta_l_deg: i as f64,
            position_deg: i as f64,
            flux: 1.0,
            sigma: 0.1,
            at_ms: 0,
        }
    }

    #[tokio::test]
    async fn a_slow_subscriber_is_told_it_lagged_and_skips_to_the_newest() {
        let bus = Events::new();
        let rx = bus.subscribe();
        let total = crate::service::events::CAPACITY as i64 + 10;
        // Published without anyone reading: the publisher never waits.
        for i in 0..total {
            bus.publish(point(i));
        }
        let mut s = Box::pin(messages(rx));
        let first = format!("{:?}", s.next().await.unwrap().unwrap());
        assert!(first.contains("lagged"), "{first}");
        assert!(first.contains("\\\"missed\\\":10"), "{first}");
        let next = format!("{:?}", s.next().await.unwrap().unwrap());
        assert!(next.contains("sweep_point"), "{next}");
        assert!(next.contains("\\\"step_index\\\":10,"), "{next}");
    }
}
