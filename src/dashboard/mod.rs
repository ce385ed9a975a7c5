//! The browser dashboard the lab watches sweeps from, served by the daemon at `/`.
//!
//! A framework-free page: `index.html`, `app.css` and the plain-JavaScript module `app.js`,
//! embedded in the binary with `include_str!` (no CDN, no network and no Node build at run
//! time). The page is a client of the same HTTP API a lab script uses — it reads `/api/v1/…`,
//! listens to the event stream `GET /api/v1/events` (server-sent events from the service's
//! event bus; polling with `ETag`/`If-None-Match` when the stream is down) and calls the same
//! routes to change anything, so no workflow has a second copy here. Buttons that change
//! something ask for the API key once and keep it in the browser's `sessionStorage`; a 401 is
//! shown as such. Plots in the page are drawn client-side as SVG with the tick rules of
//! [`crate::service::plot`] (decade ticks on a log axis), whose PNG/SVG the page also links.
//!
//! [`routes`] is merged into [`crate::api::router`]; the files are fixed at build time, so each
//! answer carries a content tag (the API's conditional-GET layer) and a reload costs a 304.

use axum::Router;
use axum::http::header;
use axum::response::IntoResponse;
use axum::routing::get;

const INDEX: &str = include_str!("index.html");
const SCRIPT: &str = include_str!("app.js");
const STYLE: &str = include_str!("app.css");

fn asset(content_type: &'static str, body: &'static str) -> impl IntoResponse {
    (
        [
            (header::CONTENT_TYPE, content_type),
            (header::CACHE_CONTROL, "no-cache"),
        ],
        body,
    )
}

/// `/` (the page), `/dashboard/app.js` and `/dashboard/app.css`; open to everyone (the page
/// holds no data: what it shows comes from the API under the API's own key rules).
pub fn routes<S: Clone + Send + Sync + 'static>() -> Router<S> {
    Router::new()
        .route(
            "/",
            get(|| async { asset("text/html; charset=utf-8", INDEX) }),
        )
        .route(
            "/dashboard/app.js",
            get(|| async { asset("text/javascript; charset=utf-8", SCRIPT) }),
        )
        .route(
            "/dashboard/app.css",
            get(|| async { asset("text/css; charset=utf-8", STYLE) }),
        )
}
