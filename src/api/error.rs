//! One error type for every handler. User mistakes become a 4xx whose message says what to
//! change; internal failures are logged with their detail and answered with a generic text.

use crate::queue::QueueError;
use crate::store::StoreError;
use crate::sweep::plan::PlanError;
use axum::Json;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

#[derive(Debug)]
pub enum ApiError {
    BadRequest(String),
    Unauthorized,
    NotFound(String),
    Conflict(String),
    /// The request is well-formed but cannot be carried out; `details` lists why (e.g. limit
    /// violations of a sweep plan).
    Unprocessable {
        message: String,
        details: serde_json::Value,
    },
    TooLarge(String),
    Unavailable(String),
    /// Logged in full; the client sees only that something failed inside.
    Internal(String),
}

#[derive(Serialize)]
struct ErrorBody<'a> {
    error: ErrorDetail<'a>,
}

#[derive(Serialize)]
struct ErrorDetail<'a> {
    code: &'a str,
    message: &'a str,
    #[serde(skip_serializing_if = "serde_json::Value::is_null")]
    details: &'a serde_json::Value,
}

impl ApiError {
    pub fn bad(msg: impl Into<String>) -> ApiError {
        ApiError::BadRequest(msg.into())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let null = serde_json::Value::Null;
        let (status, code, message, details) = match &self {
            ApiError::BadRequest(m) => (StatusCode::BAD_REQUEST, "bad_request", m.as_str(), &null),
            ApiError::Unauthorized => (
                StatusCode::UNAUTHORIZED,
                "unauthorized",
                "this call needs an API key: send `Authorization: Bearer <key>` or `X-Api-Key: <key>`",
                &null,
            ),
            ApiError::NotFound(m) => (StatusCode::NOT_FOUND, "not_found", m.as_str(), &null),
            ApiError::Conflict(m) => (StatusCode::CONFLICT, "conflict", m.as_str(), &null),
            ApiError::Unprocessable { message, details } => (
                StatusCode::UNPROCESSABLE_ENTITY,
                "unprocessable",
                message.as_str(),
                details,
            ),
            ApiError::TooLarge(m) => (
                StatusCode::PAYLOAD_TOO_LARGE,
                "too_large",
                m.as_str(),
                &null,
            ),
            ApiError::Unavailable(m) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "unavailable",
                m.as_str(),
                &null,
            ),
            ApiError::Internal(detail) => {
                tracing::error!(error = %detail, "internal error answering a request");
                (
                    StatusCode::INTERNAL_SERVER_ERROR,
                    "internal",
                    "internal error; the server log has the details",
                    &null,
                )
            }
        };
        let mut resp = (
            status,
            Json(ErrorBody {
                error: ErrorDetail {
                    code,
                    message,
                    details,
                },
            }),
        )
            .into_response();
        if status == StatusCode::UNAUTHORIZED {
            resp.headers_mut().insert(
                "www-authenticate",
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        resp
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::NotFound { .. } => ApiError::NotFound(e.to_string()),
            StoreError::Conflict(m) => ApiError::Conflict(m),
            other => ApiError::Internal(other.to_string()),
        }
    }
}

impl From<QueueError> for ApiError {
    fn from(e: QueueError) -> Self {
        match e {
            QueueError::Store(s) => s.into(),
            QueueError::NotFound { .. } => ApiError::NotFound(e.to_string()),
            QueueError::Transition { .. } | QueueError::Invalid { .. } => {
                ApiError::Conflict(e.to_string())
            }
        }
    }
}

impl From<PlanError> for ApiError {
    fn from(e: PlanError) -> Self {
        ApiError::BadRequest(e.to_string())
    }
}

pub type ApiResult<T> = Result<T, ApiError>;

#[cfg(test)]
mod tests {
    use super::*;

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
            StoreError::NotFound {
                what: "sample",
                id: 7,
            }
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
        let (s, b) = body(db.into()).await;
        assert_eq!(s, StatusCode::INTERNAL_SERVER_ERROR);
        assert!(!b.to_string().contains("get sample"), "{b}");
    }
}
