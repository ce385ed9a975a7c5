//! API keys: every mutating call needs one; read-only calls (and `/metrics`) too unless
//! reads are open (`api.read_only_open`; when unset, open only on a loopback listen address).
//!
//! Core types: [`Keys`], the accepted keys as SHA-256 digests plus the failed-attempt limiter,
//! and the [`require_key`] middleware. Flow: the presented key (either header) is hashed once
//! and compared with every accepted digest in constant time (no early exit, equal lengths, so
//! timing reveals neither a prefix nor a length); a failure is counted against the client's
//! address, and an address with `api.auth_failures_per_minute` failures in the last minute is
//! answered 429 without checking, until the window has passed.
//!
//! Configured keys are either plain text or stored hashes `sha256:<64 hex digits>` (the digest
//! of the key's UTF-8 bytes, e.g. `printf %s "$KEY" | sha256sum`). SHA-256 rather than a
//! password hash (argon2) because API keys here are long random tokens (the generated one has
//! 192 bits): a slow hash only protects low-entropy secrets against offline guessing, while a
//! fast one keeps every authenticated request cheap; config validation refuses keys shorter
//! than 8 characters, and the rate limit bounds online guessing.

use super::{AppState, ErrorBody, error::ErrorDetail};
use axum::Json;
use axum::extract::{ConnectInfo, Request, State};
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Prefix of a configured key given as its SHA-256 digest.
pub const SHA256_PREFIX: &str = "sha256:";

/// The window of the failed-attempt limit.
pub const FAIL_WINDOW: Duration = Duration::from_secs(60);

type Digest32 = [u8; 32];

/// Why a configured key cannot be used.
#[derive(Debug, thiserror::Error)]
#[error("api.keys entry {index}: {message}")]
pub struct KeyError {
    pub index: usize,
    pub message: String,
}

/// The accepted keys and the failed-attempt limiter.
#[derive(Debug)]
pub struct Keys {
    digests: Vec<Digest32>,
    /// Failures allowed per client address and window; 0 disables the limit.
    fail_limit: u32,
    fails: Mutex<HashMap<IpAddr, (Instant, u32)>>,
}

fn digest(bytes: &[u8]) -> Digest32 {
    Sha256::digest(bytes).into()
}

/// Parses `sha256:<hex>` into its digest; `None` when the text is not of that form.
fn parse_hash(text: &str) -> Result<Option<Digest32>, String> {
    let Some(hex) = text.strip_prefix(SHA256_PREFIX) else {
        return Ok(None);
    };
    if hex.len() != 64 || !hex.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!(
            "a stored hash must be `{SHA256_PREFIX}` followed by 64 hex digits, got {} characters",
            hex.len()
        ));
    }
    let mut d = [0u8; 32];
    for (i, byte) in d.iter_mut().enumerate() {
        *byte = u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).map_err(|e| e.to_string())?;
    }
    Ok(Some(d))
}

/// Checks one configured key entry (plain or `sha256:` hash), for config validation.
pub fn check_key_entry(text: &str) -> Result<(), String> {
    parse_hash(text).map(|_| ())
}

impl Keys {
    /// From configured entries (plain keys or `sha256:` hashes) and the failure limit per
    /// minute (0: unlimited).
    pub fn new(entries: &[String], fail_limit: u32) -> Result<Keys, KeyError> {
        let digests = entries
            .iter()
            .enumerate()
            .map(|(index, e)| match parse_hash(e) {
                Ok(Some(d)) => Ok(d),
                Ok(None) => Ok(digest(e.as_bytes())),
                Err(message) => Err(KeyError { index, message }),
            })
            .collect::<Result<_, _>>()?;
        Ok(Keys {
            digests,
            fail_limit,
            fails: Mutex::new(HashMap::new()),
        })
    }

    /// Whether any presented key is an accepted one (either header may carry it; both schemes
    /// are documented as alternatives). Every comparison runs, whatever matches.
    pub fn accepts(&self, headers: &HeaderMap) -> bool {
        presented_keys(headers).fold(false, |ok, k| {
            let d = digest(k.as_bytes());
            ok | self
                .digests
                .iter()
                .fold(false, |hit, key| hit | equal_ct(key, &d))
        })
    }

    /// Seconds until `ip` may try again, if it is over the limit now.
    fn locked(&self, ip: IpAddr, now: Instant) -> Option<u64> {
        if self.fail_limit == 0 {
            return None;
        }
        let fails = self.fails.lock().unwrap_or_else(|p| p.into_inner());
        let (since, n) = fails.get(&ip)?;
        // The window is half-open: at its end nothing is left and the address is free again
        // (record_failure starts a new window from that instant).
        let left = FAIL_WINDOW
            .checked_sub(now.duration_since(*since))
            .filter(|d| !d.is_zero())?;
        (*n >= self.fail_limit).then(|| left.as_secs().max(1))
    }

    fn record_failure(&self, ip: IpAddr, now: Instant) {
        if self.fail_limit == 0 {
            return;
        }
        let mut fails = self.fails.lock().unwrap_or_else(|p| p.into_inner());
        // Bounded memory: forget windows that have passed once the table grows.
        if fails.len() > 4096 {
            fails.retain(|_, (since, _)| now.duration_since(*since) < FAIL_WINDOW);
        }
        let e = fails.entry(ip).or_insert((now, 0));
        if now.duration_since(e.0) >= FAIL_WINDOW {
            *e = (now, 0);
        }
        e.1 += 1;
        if e.1 == self.fail_limit {
            tracing::warn!(client = %ip, limit = self.fail_limit, "too many failed API key attempts; refusing this client for the rest of the minute");
        }
    }
}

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

/// Constant-time equality of two digests (fixed length, no early exit).
fn equal_ct(a: &Digest32, b: &Digest32) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn too_many(retry_after: u64) -> Response {
    let body = ErrorBody {
        error: ErrorDetail {
            code: "too_many_requests".into(),
            message: format!(
                "too many requests with a missing or wrong API key from this address; try again in {retry_after} s"
            ),
            details: None,
        },
    };
    let mut r = (StatusCode::TOO_MANY_REQUESTS, Json(body)).into_response();
    r.headers_mut().insert(
        header::RETRY_AFTER,
        HeaderValue::from_str(&retry_after.to_string()).expect("digits are a header value"),
    );
    r
}

pub async fn require_key(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let read_only = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if read_only && state.service.config().read_only_open() {
        return next.run(req).await;
    }
    // Without connection info (a router driven directly, as in unit tests) every request
    // counts against one shared address.
    let ip = req
        .extensions()
        .get::<ConnectInfo<SocketAddr>>()
        .map_or(IpAddr::V4(Ipv4Addr::UNSPECIFIED), |c| c.0.ip());
    let now = Instant::now();
    if let Some(retry_after) = state.keys.locked(ip, now) {
        return too_many(retry_after);
    }
    if state.keys.accepts(req.headers()) {
        return next.run(req).await;
    }
    state.keys.record_failure(ip, now);
    super::ApiError::Unauthorized.into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys(entries: &[&str], limit: u32) -> Keys {
        Keys::new(
            &entries.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
            limit,
        )
        .unwrap()
    }

    #[test]
    fn accepts_bearer_and_x_api_key_only_with_a_known_key() {
        let keys = keys(&["s3cret-key"], 0);
        let mut h = HeaderMap::new();
        assert!(!keys.accepts(&h));
        h.insert("authorization", "Bearer s3cret-key".parse().unwrap());
        assert!(keys.accepts(&h));
        h.insert("authorization", "Basic s3cret-key".parse().unwrap());
        assert!(!keys.accepts(&h));
        h.insert("x-api-key", "s3cret-kez".parse().unwrap());
        assert!(!keys.accepts(&h));
        h.insert("x-api-key", "s3cret-key".parse().unwrap());
        assert!(keys.accepts(&h));
        // A wrong key in one header does not hide a right one in the other.
        h.insert("x-api-key", "s3cret-kez".parse().unwrap());
        h.insert("authorization", "Bearer s3cret-key".parse().unwrap());
        assert!(keys.accepts(&h));
        // A prefix or an extension of the key is not the key.
        let mut h = HeaderMap::new();
        h.insert("x-api-key", "s3cret-ke".parse().unwrap());
        assert!(!keys.accepts(&h));
        h.insert("x-api-key", "s3cret-key2".parse().unwrap());
        assert!(!keys.accepts(&h));
    }

    #[test]
    fn a_stored_sha256_hash_accepts_its_key_only() {
        // The SHA-256 of "s3cret-key", from coreutils: printf %s s3cret-key | sha256sum
        let hash = "sha256:817b823905cc7853f381992575a9041fcdb17fc70e776707abfb4d7c59ecbf3f";
        let k = Keys::new(&[hash.to_string()], 0).unwrap();
        let mut h = HeaderMap::new();
        h.insert("x-api-key", "s3cret-key".parse().unwrap());
        assert!(k.accepts(&h));
        h.insert("x-api-key", "s3cret-kez".parse().unwrap());
        assert!(!k.accepts(&h));
        // The hash text itself is not a key.
        h.insert("x-api-key", hash.parse().unwrap());
        assert!(!k.accepts(&h));
        assert!(Keys::new(&["sha256:abc".to_string()], 0).is_err());
        assert!(Keys::new(&[format!("sha256:{}", "g".repeat(64))], 0).is_err());
    }

    #[test]
    fn failures_past_the_limit_lock_the_address_for_the_window_only() {
        let k = keys(&["s3cret-key"], 3);
        let ip: IpAddr = "192.0.2.7".parse().unwrap();
        let other: IpAddr = "192.0.2.8".parse().unwrap();
        let t0 = Instant::now();
        for _ in 0..2 {
            k.record_failure(ip, t0);
            assert_eq!(k.locked(ip, t0), None);
        }
        k.record_failure(ip, t0);
        assert_eq!(k.locked(ip, t0 + Duration::from_secs(1)), Some(59));
        assert_eq!(k.locked(other, t0), None);
        assert_eq!(k.locked(ip, t0 + FAIL_WINDOW), None);
        // A new window starts from zero.
        k.record_failure(ip, t0 + FAIL_WINDOW);
        assert_eq!(k.locked(ip, t0 + FAIL_WINDOW), None);
        assert_eq!(keys(&["s3cret-key"], 0).locked(ip, t0), None);
    }
}
