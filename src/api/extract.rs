//! Extractors that answer every rejection with the one JSON error shape ([`ApiError`]), never
//! axum's plain-text bodies: [`Json`] (body), [`Path`], [`Query`], and the pagination query
//! [`PageQuery`] shared by every list.

use super::ApiError;
use crate::service::Page;
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::response::{IntoResponse, Response};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use utoipa::IntoParams;

/// A JSON body (rejections: 400 unreadable, 413 too large, 422 wrong shape).
///
/// JSON has one number type, and JSON Schema's `integer` is any number without a fractional
/// part: `3.0` is an integer there. The body is therefore read as a JSON value first and such
/// numbers are made integers before the typed deserialisation, so an integer field accepts
/// every value its schema admits (a float field accepts integers anyway).
pub struct Json<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for Json<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &S) -> Result<Self, Self::Rejection> {
        let axum::Json(mut v) = axum::Json::<serde_json::Value>::from_request(req, state).await?;
        integral_floats_to_ints(&mut v);
        serde_json::from_value(v)
            .map(Json)
            .map_err(|e| ApiError::invalid(format!("request body: {e}")))
    }
}

/// Turns every float with no fractional part inside the i64 range into an integer.
fn integral_floats_to_ints(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Number(n) if n.is_f64() => {
            let f = n.as_f64().unwrap_or(f64::NAN);
            // 2^63 itself does not fit: the range is [-2^63, 2^63).
            if f.fract() == 0.0
                && (-9_223_372_036_854_775_808.0..9_223_372_036_854_775_808.0).contains(&f)
            {
                *v = serde_json::Value::from(f as i64);
            }
        }
        serde_json::Value::Array(a) => a.iter_mut().for_each(integral_floats_to_ints),
        serde_json::Value::Object(o) => o.values_mut().for_each(integral_floats_to_ints),
        _ => {}
    }
}

impl<T: Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integral_floats_become_integers_and_the_rest_stays() {
        let mut v = serde_json::json!({"a": 126.0, "b": [1.5, -3.0, 1e300], "c": "4.0", "d": 7});
        integral_floats_to_ints(&mut v);
        assert_eq!(
            v,
            serde_json::json!({"a": 126, "b": [1.5, -3, 1e300], "c": "4.0", "d": 7})
        );
        #[derive(Deserialize)]
        struct T {
            a: i64,
            b: Vec<f64>,
        }
        let t: T = serde_json::from_value(v).unwrap();
        assert_eq!((t.a, t.b[1]), (126, -3.0));
    }

    #[test]
    fn integer_query_values_may_be_written_as_integral_decimals_only() {
        let page = |q: &str| {
            let uri: axum::http::Uri = format!("/x?{q}").parse().unwrap();
            axum::extract::Query::<PageQuery>::try_from_uri(&uri).map(|q| q.0)
        };
        let p = page("limit=3.0&before=-12").unwrap();
        assert_eq!((p.limit, p.before), (Some(3), Some(-12)));
        assert_eq!(page("before=%2B7.000").unwrap().before, Some(7));
        assert_eq!(page("").unwrap().limit, None);
        assert_eq!(
            page("before=-9223372036854775808.0").unwrap().before,
            Some(i64::MIN)
        );
        for bad in [
            "limit=3.5",
            "limit=-1",
            "limit=1e2",
            "before=inf",
            "before=x",
            "limit=4294967296",
            "before=-9223372036854775809.0",
            "before=9223372036854775808",
            "before=1.0.0",
        ] {
            assert!(page(bad).is_err(), "{bad} accepted");
        }
    }
}

/// For an optional body field that may be left out but not given as `null`
/// (`#[serde(default, deserialize_with = "non_null")]`).
pub fn non_null<'de, D: serde::Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// For an optional integer query parameter (`#[serde(default, deserialize_with =
/// "super::extract::query_int")]`): a query value is text, and `3.0` spells the integer 3 as
/// JSON Schema reads `integer`, so integral decimals are taken too; anything else is a 400.
pub fn query_int<'de, D, T>(d: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: TryFrom<i64>,
{
    let text = String::deserialize(d)?;
    parse_query_int(&text)
        .and_then(|v| T::try_from(v).ok())
        .map(Some)
        .ok_or_else(|| serde::de::Error::custom(format!("{text:?} is not an integer in range")))
}

/// `text` as an i64: digits with an optional sign, or those followed by a decimal point and
/// zeros only (`-3.0`, `12.000`); no exponents, no `inf`/`nan`. The integer part is parsed as
/// an integer, not through a float, so the range is exactly i64's.
fn parse_query_int(text: &str) -> Option<i64> {
    let (int, frac) = text.split_once('.').unwrap_or((text, ""));
    if !frac.bytes().all(|c| c == b'0') {
        return None;
    }
    int.parse::<i64>().ok()
}

/// Path parameters (rejection: 400).
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Path), rejection(ApiError))]
pub struct Path<T>(pub T);

/// Query parameters (rejection: 400).
#[derive(FromRequestParts)]
#[from_request(via(axum::extract::Query), rejection(ApiError))]
pub struct Query<T>(pub T);

/// Pagination of a list: newest first, `limit` items with ids below `before`; the response's
/// `next_before` is the cursor of the next page.
#[derive(Clone, Copy, Debug, Default, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PageQuery {
    /// Items per page (default 100).
    #[param(minimum = 1, maximum = 500)]
    #[serde(default, deserialize_with = "query_int")]
    pub limit: Option<u32>,
    /// Only items with an id below this (the `next_before` of the previous page).
    #[serde(default, deserialize_with = "query_int")]
    pub before: Option<i64>,
}

impl PageQuery {
    pub fn page(&self) -> Result<Page, ApiError> {
        Ok(Page {
            limit: page_limit(self.limit)?,
            before: self.before,
        })
    }
}

/// A list's `limit` query value: [`Page::DEFAULT_LIMIT`] when absent, 1 to
/// [`Page::MAX_LIMIT`] otherwise (a 422 naming the value).
pub fn page_limit(limit: Option<u32>) -> Result<u32, ApiError> {
    let limit = limit.unwrap_or(Page::DEFAULT_LIMIT);
    if !(1..=Page::MAX_LIMIT).contains(&limit) {
        return Err(ApiError::invalid(format!(
            "limit {limit}: give 1 to {}",
            Page::MAX_LIMIT
        )));
    }
    Ok(limit)
}
