//! API keys: every mutating call needs one; read-only calls too unless `api.read_only_open`.
//! Keys are compared in constant time so response timing does not leak a prefix.

use super::{ApiError, AppState};
use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

/// The keys a request presents: `X-Api-Key`, and the token of `Authorization: Bearer`.
fn presented_keys(headers: &HeaderMap) -> impl Iterator<Item = &str> {
    let api_key = headers
        .get_all("x-api-key")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .map(str::trim);
    let bearer = headers
        .get_all("authorization")
        .iter()
        .filter_map(|v| v.to_str().ok())
        .filter_map(|auth| {
            let (scheme, key) = auth.split_once(' ')?;
            scheme.eq_ignore_ascii_case("bearer").then(|| key.trim())
        });
    api_key.chain(bearer)
}

fn equal_ct(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Whether any presented key is an accepted one (either header may carry it; both schemes
/// are documented as alternatives).
pub fn key_ok(keys: &[String], headers: &HeaderMap) -> bool {
    presented_keys(headers).fold(false, |ok, k| {
        ok | keys.iter().fold(false, |hit, key| {
            hit | equal_ct(key.as_bytes(), k.as_bytes())
        })
    })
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
        // A wrong key in one header does not hide a right one in the other.
        h.insert("x-api-key", "s3cret-kez".parse().unwrap());
        h.insert("authorization", "Bearer s3cret-key".parse().unwrap());
        assert!(key_ok(&keys, &h));
    }
}
