//! HTTP API (axum): the only module that knows HTTP and JSON request shapes.
//!
//! Core types: [`AppState`] (config, store, queue, instruments), [`ApiError`] (one error type,
//! structured JSON), [`router`] (every route, separate from binding a socket so tests call it
//! directly) and [`ApiDoc`] (OpenAPI, served with Swagger UI at `/api/docs`). Handlers are
//! `<resource>_<verb>` in one file per resource; request types live beside them, domain types
//! in their own modules. [`server`] wires store, queue, workers and instruments into a
//! running service.
//!
//! Routes under `/api/v1`: samples, AFM uploads, sweeps, predictions, calibrations, jobs,
//! instrument. Outside it: `/healthz`, `/metrics` (Prometheus text), `/api/docs`.

pub mod afm;
pub mod auth;
pub mod error;
pub mod instrument;
pub mod jobs;
pub mod metrics;
pub mod plot;
pub mod predictions;
pub mod samples;
pub mod server;
pub mod sweeps;

pub use error::{ApiError, ApiResult};

use crate::config::Config;
use crate::queue::Queue;
use crate::store::Store;
use crate::sweep::Instruments;
use axum::Router;
use axum::extract::DefaultBodyLimit;
use axum::http::{HeaderValue, Method, header};
use axum::routing::{get, post};
use std::sync::Arc;
use tower_http::cors::{AllowOrigin, CorsLayer};
use utoipa::OpenApi;
use utoipa_swagger_ui::SwaggerUi;

/// What every handler can reach.
#[derive(Clone)]
pub struct AppState {
    pub config: Arc<Config>,
    pub store: Store,
    pub queue: Queue,
    pub instruments: Instruments,
    /// Accepted API keys (configured, or the generated one).
    pub keys: Arc<Vec<String>>,
    pub metrics: Arc<metrics::Metrics>,
}

#[derive(OpenApi)]
#[openapi(
    info(title = "gonio", description = "Reflectance lab service: AFM uploads, goniometric sweeps, predictions, calibration."),
    paths(
        samples::samples_create, samples::samples_list, samples::sample_get, samples::sample_update, samples::sample_delete,
        afm::afm_upload, afm::afm_list, afm::afm_get,
        sweeps::sweeps_create, sweeps::sweeps_list, sweeps::sweep_get, sweeps::sweep_points,
        sweeps::sweep_pause, sweeps::sweep_resume, sweeps::sweep_abort,
        predictions::predictions_create, predictions::predictions_list, predictions::prediction_get,
        predictions::prediction_compare, predictions::prediction_plot,
        predictions::calibrations_create, predictions::calibrations_list, predictions::calibration_get,
        jobs::jobs_list, jobs::job_get, jobs::job_cancel, jobs::job_reorder,
        instrument::instrument_status, instrument::instrument_home, instrument::instrument_move, instrument::instrument_stop,
        instrument::instrument_ports,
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

/// Every route with its middleware; binding a socket is the caller's business.
pub fn router(state: AppState) -> Router {
    let upload_limit = (state.config.api.max_upload_mib as usize).saturating_mul(1024 * 1024);
    let v1 = Router::new()
        .route(
            "/samples",
            get(samples::samples_list).post(samples::samples_create),
        )
        .route(
            "/samples/{id}",
            get(samples::sample_get)
                .patch(samples::sample_update)
                .delete(samples::sample_delete),
        )
        .route(
            "/samples/{id}/afm",
            get(afm::afm_list)
                .post(afm::afm_upload)
                .layer(DefaultBodyLimit::max(upload_limit)),
        )
        .route("/afm/{id}", get(afm::afm_get))
        .route(
            "/sweeps",
            get(sweeps::sweeps_list).post(sweeps::sweeps_create),
        )
        .route("/sweeps/{id}", get(sweeps::sweep_get))
        .route("/sweeps/{id}/points", get(sweeps::sweep_points))
        .route("/sweeps/{id}/pause", post(sweeps::sweep_pause))
        .route("/sweeps/{id}/resume", post(sweeps::sweep_resume))
        .route("/sweeps/{id}/abort", post(sweeps::sweep_abort))
        .route(
            "/predictions",
            get(predictions::predictions_list).post(predictions::predictions_create),
        )
        .route("/predictions/{id}", get(predictions::prediction_get))
        .route(
            "/predictions/{id}/compare",
            get(predictions::prediction_compare),
        )
        .route("/predictions/{id}/plot", get(predictions::prediction_plot))
        .route(
            "/calibrations",
            get(predictions::calibrations_list).post(predictions::calibrations_create),
        )
        .route("/calibrations/{id}", get(predictions::calibration_get))
        .route("/jobs", get(jobs::jobs_list))
        .route("/jobs/{id}", get(jobs::job_get))
        .route("/jobs/{id}/cancel", post(jobs::job_cancel))
        .route("/jobs/{id}/reorder", post(jobs::job_reorder))
        .route("/instrument", get(instrument::instrument_status))
        .route("/instrument/home", post(instrument::instrument_home))
        .route("/instrument/move", post(instrument::instrument_move))
        .route("/instrument/stop", post(instrument::instrument_stop))
        .route("/instrument/ports", get(instrument::instrument_ports))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_key,
        ));
    let ops = Router::new()
        .route("/metrics", get(metrics::metrics))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            auth::require_key,
        ))
        .route("/healthz", get(metrics::healthz));
    let mut app = Router::new()
        .nest("/api/v1", v1)
        .merge(ops)
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            metrics::count_requests,
        ))
        .with_state(state.clone())
        .merge(SwaggerUi::new("/api/docs").url("/api/openapi.json", ApiDoc::openapi()));
    if let Some(c) = cors(&state.config.api.cors_origins) {
        app = app.layer(c);
    }
    app.layer(tower_http::trace::TraceLayer::new_for_http())
}
