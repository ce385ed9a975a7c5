//! API keys: every mutating call needs one; read-only calls too unless `api.read_only_open`.
//! Keys are compared in constant time so response timing does not leak a prefix.

use super::{ApiError, AppState};
use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

fn presented_key(headers: &HeaderMap) -> Option<&str> {
    if let Some(v) = headers.get("x-api-key").and_then(|v| v.to_str().ok()) {
        return Some(v.trim());
    }
    let auth = headers.get("authorization")?.to_str().ok()?;
    let (scheme, key) = auth.split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
}

fn equal_ct(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

pub fn key_ok(keys: &[String], headers: &HeaderMap) -> bool {
    match presented_key(headers) {
        Some(k) => keys
            .iter()
            .fold(false, |ok, key| ok | equal_ct(key.as_bytes(), k.as_bytes())),
        None => false,
    }
}

pub async fn require_key(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let read_only = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if (read_only && state.service.config().api.read_only_open)
        || key_ok(&state.keys, req.headers())
    {
        return next.run(req).await;
    }
    ApiError::Unauthorized.into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_bearer_and_x_api_key_only_with_a_known_key() {
        let keys = vec!["s3cret-key".to_string()];
        let mut h = HeaderMap::new();
        assert!(!key_ok(&keys, &h));
        h.insert("authorization", "Bearer s3cret-key".parse().unwrap());
        assert!(key_ok(&keys, &h));
        h.insert("authorization", "Basic s3cret-key".parse().unwrap());
        assert!(!key_ok(&keys, &h));
        h.insert("x-api-key", "s3cret-kez".parse().unwrap());
        assert!(!key_ok(&keys, &h));
        h.insert("x-api-key", "s3cret-key".parse().unwrap());
        assert!(key_ok(&keys, &h));
    }
}
