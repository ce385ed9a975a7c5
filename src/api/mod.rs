//! HTTP API (axum): the only module that knows HTTP and JSON request and response shapes. A
//! handler extracts a request, calls one `service` method and maps the result; workflows live
//! in [`crate::service`].
//!
//! Core types: [`AppState`] (the service, API keys, metrics), [`ApiError`] (one error type, one
//! JSON shape [`ErrorBody`] for every rejection, including malformed JSON, paths, queries,
//! unknown routes and methods), the extractors of [`extract`], [`router`] (every route,
//! separate from binding a socket so tests call it directly) and [`openapi::document`] (the
//! OpenAPI document: every operation with every status it can return, its response schema,
//! its security requirement, the limits the handlers enforce and the links between
//! operations, served at `/api/openapi.json` with Swagger UI at `/api/docs`).
//! Handlers are `<resource>_<verb>` in one file per resource; request and response types live
//! beside them and convert from the domain types. [`server`] serves the running service.
//!
//! Routes under `/api/v1`: samples, AFM uploads, sweeps, predictions, calibrations, jobs,
//! workers, instrument, and the server-sent-events stream `/events` ([`events`]). Every GET
//! under it carries an `ETag` and answers a matching `If-None-Match` with 304. Outside it: the
//! dashboard at `/` ([`crate::dashboard`]), `/healthz`, `/metrics` (Prometheus text), `/api/docs`. Lists are
//! paginated (`limit`, `before`; the response carries `next_before`); creations answer 201
//! (202 when queued) with a `Location` header.

pub mod afm;
pub mod auth;
pub mod brdf;
pub mod error;
pub mod events;
pub mod extract;
pub mod instrument;
pub mod jobs;
pub mod metrics;
pub mod openapi;
pub mod predictions;
pub mod samples;
pub mod server;
pub mod sweeps;

pub use error::{ApiError, ApiResult, ErrorBody};

use crate::service::Service;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderValue, Method, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{MethodRouter, get, post};
use serde::Serialize;
use std::sync::Arc;
use tower_http::cors::{AllowOrigin, CorsLayer};
use utoipa::OpenApi;
use utoipa_swagger_ui::SwaggerUi;

/// Largest JSON request body, bytes (the upload route has its own limit).
pub const MAX_JSON_BODY: usize = 1024 * 1024;

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    pub service: Service,
    /// Accepted API keys (configured, or the generated one) and the failed-attempt limiter.
    pub keys: Arc<auth::Keys>,
    pub metrics: Arc<metrics::Metrics>,
}

/// 201 Created with a `Location` header and a JSON body.
pub(crate) fn created<T: Serialize>(location: String, body: T) -> Response {
    (
        StatusCode::CREATED,
        [(header::LOCATION, location)],
        extract::Json(body),
    )
        .into_response()
}

#[derive(OpenApi)]
#[openapi(
    info(title = "gonio", description = "Reflectance lab service: AFM uploads, goniometric sweeps, predictions, calibration. Every error is `{\"error\": {\"code\", \"message\", \"details\"?}}`; lists are paginated newest first with `limit` and `before`."),
    paths(
        samples::samples_create, samples::samples_list, samples::sample_get, samples::sample_update, samples::sample_delete,
        afm::afm_upload, afm::afm_list, afm::afm_get,
        sweeps::sweeps_create, sweeps::sweeps_list, sweeps::sweep_get, sweeps::sweep_points,
        sweeps::sweep_point_map,
        sweeps::sweep_pause, sweeps::sweep_resume, sweeps::sweep_cancel, sweeps::sweep_abort,
        predictions::predictions_create, predictions::predictions_list, predictions::prediction_get,
        predictions::prediction_compare, predictions::prediction_plot,
        predictions::calibrations_create, predictions::calibrations_list, predictions::calibration_get,
        jobs::jobs_list, jobs::job_get, jobs::job_cancel, jobs::job_reorder, jobs::workers_list,
        instrument::instrument_status, instrument::instrument_home, instrument::instrument_move, instrument::instrument_stop,
        instrument::instrument_ports, instrument::instrument_sim_fault,
        events::events_stream,
        metrics::healthz, metrics::metrics,
    ),
    modifiers(&SecurityAddon),
    tags((name = "samples"), (name = "afm"), (name = "sweeps"), (name = "predictions"), (name = "calibrations"),
         (name = "jobs"), (name = "instrument"), (name = "operations"))
)]
pub struct ApiDoc;

struct SecurityAddon;
impl utoipa::Modify for SecurityAddon {
    fn modify(&self, api: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{
            ApiKey, ApiKeyValue, HttpAuthScheme, HttpBuilder, SecurityScheme,
        };
        let c = api.components.get_or_insert_with(Default::default);
        c.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
        c.add_security_scheme(
            "api_key",
            SecurityScheme::ApiKey(ApiKey::Header(ApiKeyValue::new("X-Api-Key"))),
        );
    }
}

fn cors(origins: &[String]) -> Option<CorsLayer> {
    if origins.is_empty() {
        return None;
    }
    let allow = if origins.iter().any(|o| o == "*") {
        AllowOrigin::any()
    } else {
        AllowOrigin::list(origins.iter().filter_map(|o| HeaderValue::from_str(o).ok()))
    };
    Some(
        CorsLayer::new()
            .allow_origin(allow)
            .allow_methods([Method::GET, Method::POST, Method::PATCH, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                header::HeaderName::from_static("x-api-key"),
            ]),
    )
}

async fn not_found() -> ApiError {
    ApiError::NotFound("no such route; the API is described at /api/openapi.json".into())
}

async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

/// Every route with its middleware; binding a socket is the caller's business.
#[allow(deprecated)] // the deprecated `abort` route is still served
pub fn router(state: AppState) -> Router {
    // The key check wraps each method's handler, not the route: a method the path does not
    // take is a 405 (with Allow) for everyone, not a 401.
    let guard = |m: MethodRouter<AppState>| {
        m.route_layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_key,
        ))
    };
    let cfg = state.service.config();
    let upload_limit = (cfg.api.max_upload_mib as usize).saturating_mul(1024 * 1024);
    let v1 = Router::new()
        .route(
            "/samples",
            guard(get(samples::samples_list).post(samples::samples_create)),
        )
        .route(
            "/samples/{id}",
            guard(
                get(samples::sample_get)
                    .patch(samples::sample_update)
                    .delete(samples::sample_delete),
            ),
        )
        .route(
            "/samples/{id}/afm",
            guard(
                get(afm::afm_list)
                    .post(afm::afm_upload)
                    .layer(DefaultBodyLimit::max(upload_limit)),
            ),
        )
        .route("/afm/{id}", guard(get(afm::afm_get)))
        .route(
            "/sweeps",
            guard(get(sweeps::sweeps_list).post(sweeps::sweeps_create)),
        )
        .route("/sweeps/{id}", guard(get(sweeps::sweep_get)))
        .route("/sweeps/{id}/points", guard(get(sweeps::sweep_points)))
        .route(
            "/sweeps/{id}/points/{step}/map",
            guard(get(sweeps::sweep_point_map)),
        )
        .route("/sweeps/{id}/pause", guard(post(sweeps::sweep_pause)))
        .route("/sweeps/{id}/resume", guard(post(sweeps::sweep_resume)))
        .route("/sweeps/{id}/cancel", guard(post(sweeps::sweep_cancel)))
        .route("/sweeps/{id}/abort", guard(post(sweeps::sweep_abort)))
        .route(
            "/predictions",
            guard(get(predictions::predictions_list).post(predictions::predictions_create)),
        )
        .route("/predictions/{id}", guard(get(predictions::prediction_get)))
        .route(
            "/predictions/{id}/compare",
            guard(get(predictions::prediction_compare)),
        )
        .route(
            "/predictions/{id}/plot",
            guard(get(predictions::prediction_plot)),
        )
        .route(
            "/calibrations",
            guard(get(predictions::calibrations_list).post(predictions::calibrations_create)),
        )
        .route(
            "/calibrations/{id}",
            guard(get(predictions::calibration_get)),
        )
        .route("/jobs", guard(get(jobs::jobs_list)))
        .route("/jobs/{id}", guard(get(jobs::job_get)))
        .route("/jobs/{id}/cancel", guard(post(jobs::job_cancel)))
        .route("/jobs/{id}/reorder", guard(post(jobs::job_reorder)))
        .route("/workers", guard(get(jobs::workers_list)))
        .route("/instrument", guard(get(instrument::instrument_status)))
        .route("/instrument/home", guard(post(instrument::instrument_home)))
        .route("/instrument/move", guard(post(instrument::instrument_move)))
        .route("/instrument/stop", guard(post(instrument::instrument_stop)))
        .route(
            "/instrument/ports",
            guard(get(instrument::instrument_ports)),
        )
        .route(
            "/instrument/sim/faults",
            guard(post(instrument::instrument_sim_fault)),
        )
        // Polling fallback of the event stream: every read above answers with an ETag and
        // 304 to a matching If-None-Match (the stream itself is not buffered).
        .layer(axum::middleware::from_fn(events::conditional_get))
        .route("/events", guard(get(events::events_stream)))
        .method_not_allowed_fallback(method_not_allowed);
    let ops = Router::new()
        .route("/metrics", guard(get(metrics::metrics)))
        .method_not_allowed_fallback(method_not_allowed)
        .route("/healthz", get(metrics::healthz))
        .method_not_allowed_fallback(method_not_allowed);
    let mut app = Router::new()
        .nest("/api/v1", v1)
        .merge(ops)
        .merge(crate::dashboard::routes().layer(axum::middleware::from_fn(events::conditional_get)))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(MAX_JSON_BODY))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            metrics::count_requests,
        ))
        .with_state(state.clone())
        .merge(
            SwaggerUi::new("/api/docs")
                .external_url_unchecked("/api/openapi.json", openapi::document(cfg)),
        );
    if let Some(c) = cors(&state.service.config().api.cors_origins) {
        app = app.layer(c);
    }
    app.layer(tower_http::trace::TraceLayer::new_for_http())
}
