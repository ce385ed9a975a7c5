//! One error type for every handler and every rejection, and one JSON shape for all of them
//! ([`ErrorBody`]): malformed JSON, a bad path or query value, an unknown route or method, a
//! missing key, a body over the limit. User mistakes become a 4xx whose message says what to
//! change; internal failures are logged with their detail and answered with a generic text.

use crate::afm::AfmError;
use crate::physics::PhysicsError;
use crate::service::ServiceError;
use crate::sweep::plan::PlanError;
use axum::extract::multipart::MultipartError;
use axum::extract::rejection::{JsonRejection, PathRejection, QueryRejection};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;
use utoipa::ToSchema;

#[derive(Debug)]
pub enum ApiError {
    /// The request cannot be read: malformed JSON or multipart, a path or query value of the
    /// wrong type.
    BadRequest(String),
    Unauthorized,
    NotFound(String),
    MethodNotAllowed,
    Conflict(String),
    /// A conflict with structured detail (e.g. the limit violations of a sweep plan).
    ConflictWith {
        message: String,
        details: serde_json::Value,
    },
    /// The request is well-formed but a value in it cannot be used; `details` may list why
    /// (e.g. limit violations of a sweep plan).
    Unprocessable {
        message: String,
        details: serde_json::Value,
    },
    TooLarge(String),
    Unavailable(String),
    /// Logged in full; the client sees only that something failed inside.
    Internal(String),
}

/// The body of every error response.
#[derive(Serialize, ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Serialize, ToSchema)]
pub struct ErrorDetail {
    /// Stable machine-readable kind: bad_request, unauthorized, not_found,
    /// method_not_allowed, conflict, unprocessable, too_large, unavailable, internal.
    #[schema(example = "not_found")]
    pub code: String,
    /// What went wrong and, for user mistakes, what to change.
    pub message: String,
    /// Structured detail where there is some (e.g. the limit violations of a sweep plan).
    #[serde(skip_serializing_if = "Option::is_none")]
    #[schema(value_type = Option<Object>)]
    pub details: Option<serde_json::Value>,
}

impl ApiError {
    pub fn bad(msg: impl Into<String>) -> ApiError {
        ApiError::BadRequest(msg.into())
    }

    pub fn invalid(msg: impl Into<String>) -> ApiError {
        ApiError::Unprocessable {
            message: msg.into(),
            details: serde_json::Value::Null,
        }
    }

    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::Conflict(_) | ApiError::ConflictWith { .. } => StatusCode::CONFLICT,
            ApiError::Unprocessable { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::TooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let (code, message, details) = match self {
            ApiError::BadRequest(m) => ("bad_request", m, None),
            ApiError::Unauthorized => (
                "unauthorized",
                "this call needs an API key: send `Authorization: Bearer <key>` or `X-Api-Key: <key>`"
                    .to_string(),
                None,
            ),
            ApiError::NotFound(m) => ("not_found", m, None),
            ApiError::MethodNotAllowed => (
                "method_not_allowed",
                "this path does not take that method; the Allow header lists the ones it takes"
                    .to_string(),
                None,
            ),
            ApiError::Conflict(m) => ("conflict", m, None),
            ApiError::ConflictWith { message, details } => {
                ("conflict", message, Some(details).filter(|d| !d.is_null()))
            }
            ApiError::Unprocessable { message, details } => {
                ("unprocessable", message, Some(details).filter(|d| !d.is_null()))
            }
            ApiError::TooLarge(m) => ("too_large", m, None),
            ApiError::Unavailable(m) => ("unavailable", m, None),
            ApiError::Internal(detail) => {
                tracing::error!(error = %detail, "internal error answering a request");
                (
                    "internal",
                    "internal error; the server log has the details".to_string(),
                    None,
                )
            }
        };
        let body = ErrorBody {
            error: ErrorDetail {
                code: code.to_string(),
                message,
                details,
            },
        };
        let mut resp = (status, axum::Json(body)).into_response();
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert(
                "www-authenticate",
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}

impl From<ServiceError> for ApiError {
    fn from(e: ServiceError) -> Self {
        match e {
            ServiceError::NotFound { .. } => ApiError::NotFound(e.to_string()),
            ServiceError::Conflict(m) => ApiError::Conflict(m),
            // A value outside what its field's schema states: 422. Values that are each
            // valid but not usable together, or not with the configured stage (a plan with no
            // steps or too many, limit violations, an empty shutter range): 409.
            ServiceError::Invalid { .. } | ServiceError::Plan(PlanError::Field { .. }) => {
                ApiError::invalid(e.to_string())
            }
            ServiceError::Plan(PlanError::Shape(_)) => ApiError::Conflict(e.to_string()),
            ServiceError::Limits { ref violations } => ApiError::ConflictWith {
                details: serde_json::to_value(violations).unwrap_or_default(),
                message: e.to_string(),
            },
            ServiceError::Upload(a) => a.into(),
            ServiceError::Physics(p) => p.into(),
            ServiceError::Device(d @ crate::sweep::DeviceError::Bracket(_)) => {
                ApiError::Conflict(d.to_string())
            }
            ServiceError::Device(d) => ApiError::Unavailable(format!("instrument: {d}")),
            // The database's connection, not the request: 503, so a lab script retries
            // later rather than treating the request as broken (nothing was carried out).
            ServiceError::Store(s) if s.is_connection() => database_unavailable(),
            ServiceError::Store(s) => ApiError::Internal(s.to_string()),
            ServiceError::Queue(q) => ApiError::Internal(q.to_string()),
            ServiceError::Internal(m) => ApiError::Internal(m),
        }
    }
}

/// The store cannot be reached (its server is down or the connection pool timed out). The
/// cause is logged where it happened; the client is told only that nothing was done.
fn database_unavailable() -> ApiError {
    ApiError::Unavailable(
        "the database is unavailable; nothing was carried out, retry later (GET /healthz shows when it is back)".into(),
    )
}

/// A file that is not a usable AFM scan: the request was well-formed, its content is not.
impl From<AfmError> for ApiError {
    fn from(e: AfmError) -> Self {
        match e {
            AfmError::Io { .. } => ApiError::Internal(e.to_string()),
            other => ApiError::invalid(format!("upload rejected, nothing stored: {other}")),
        }
    }
}

/// A prediction the physics cannot make from these inputs.
impl From<PhysicsError> for ApiError {
    fn from(e: PhysicsError) -> Self {
        ApiError::invalid(e.to_string())
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        match r {
            JsonRejection::JsonDataError(e) => ApiError::invalid(format!(
                "request body: {}",
                std::error::Error::source(&e)
                    .map(|s| s.to_string())
                    .unwrap_or_else(|| e.body_text())
            )),
            JsonRejection::BytesRejection(e) if e.status() == StatusCode::PAYLOAD_TOO_LARGE => {
                ApiError::TooLarge(format!("request body too large: {}", e.body_text()))
            }
            JsonRejection::MissingJsonContentType(_) => {
                ApiError::bad("send the body as JSON with `Content-Type: application/json`")
            }
            other => ApiError::bad(format!("request body: {}", other.body_text())),
        }
    }
}

impl From<PathRejection> for ApiError {
    fn from(r: PathRejection) -> Self {
        ApiError::bad(format!("path: {}", r.body_text()))
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::bad(format!("query: {}", r.body_text()))
    }
}

impl From<MultipartError> for ApiError {
    fn from(e: MultipartError) -> Self {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::TooLarge(format!(
                "upload too large: {}; the limit is api.max_upload_mib",
                e.body_text()
            ))
        } else {
            ApiError::bad(format!("malformed multipart body: {}", e.body_text()))
        }
    }
}

impl From<axum::extract::multipart::MultipartRejection> for ApiError {
    fn from(r: axum::extract::multipart::MultipartRejection) -> Self {
        ApiError::bad(format!("multipart body: {}", r.body_text()))
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::StoreError;

    async fn body(e: ApiError) -> (StatusCode, serde_json::Value) {
        let r = e.into_response();
        let status = r.status();
        let bytes = axum::body::to_bytes(r.into_body(), 1 << 20).await.unwrap();
        (status, serde_json::from_slice(&bytes).unwrap())
    }

    #[tokio::test]
    async fn internal_errors_do_not_leak_and_user_errors_say_what_to_change() {
        let (s, b) = body(ApiError::Internal("disk /secret/path full".into())).await;
        assert_eq!(s, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(!b.to_string().contains("secret"), "{b}");
        assert_eq!(b["error"]["code"], "internal");
        let (s, b) = body(
            ServiceError::from(StoreError::NotFound {
                what: "sample",
                id: 7,
            })
            .into(),
        )
        .await;
        assert_eq!(
            (s, b["error"]["message"].as_str()),
            (StatusCode::NOT_FOUND, Some("sample 7 does not exist"))
        );
        let (s, b) = body(ApiError::Unprocessable {
            message: "m".into(),
            details: serde_json::json!([1]),
        })
        .await;
        assert_eq!(
            (s, &b["error"]["details"]),
            (StatusCode::UNPROCESSABLE_ENTITY, &serde_json::json!([1]))
        );
        let db = StoreError::Db {
            op: "get sample",
            source: sqlx::Error::PoolTimedOut,
        };
        let (s, b) = body(ServiceError::from(db).into()).await;
        assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
        assert!(!b.to_string().contains("get sample"), "{b}");
        assert_eq!(b["error"]["code"], "unavailable");
        // The same through the queue; a statement's own failure stays a 500.
        let db = StoreError::Db {
            op: "claim",
            source: sqlx::Error::PoolClosed,
        };
        let (s, _) = body(ServiceError::from(crate::queue::QueueError::from(db)).into()).await;
        assert_eq!(s, StatusCode::SERVICE_UNAVAILABLE);
        let db = StoreError::Db {
            op: "get sample",
            source: sqlx::Error::RowNotFound,
        };
        let (s, b) = body(ServiceError::from(db).into()).await;
        assert_eq!(s, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(!b.to_string().contains("get sample"), "{b}");
        let (s, b) = body(
            PhysicsError::BadRequest {
                field: "theta_v",
                why: "out of range".into(),
            }
            .into(),
        )
        .await;
        assert_eq!(s, StatusCode::UNPROCESSABLE_ENTITY);
        assert!(b["error"]["message"].as_str().unwrap().contains("theta_v"));
    }
}
