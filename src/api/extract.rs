//! Extractors that answer every rejection with the one JSON error shape ([`ApiError`]), never
//! axum's plain-text bodies: [`Json`] (body), [`Path`], [`Query`], and the pagination query
//! [`PageQuery`] shared by every list.

use super::ApiError;
use crate::service::Page;
use axum::extract::{FromRequest, FromRequestParts};
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use utoipa::IntoParams;

/// A JSON body (rejections: 400 unreadable, 413 too large, 422 wrong shape).
#[derive(FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct Json<T>(pub T);

impl<T: Serialize> IntoResponse for Json<T> {
    fn into_response(self) -> Response {
        axum::Json(self.0).into_response()
    }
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
    pub limit: Option<u32>,
    /// Only items with an id below this (the `next_before` of the previous page).
    pub before: Option<i64>,
}

impl PageQuery {
    pub fn page(&self) -> Result<Page, ApiError> {
        let limit = self.limit.unwrap_or(Page::DEFAULT_LIMIT);
        if !(1..=Page::MAX_LIMIT).contains(&limit) {
            return Err(ApiError::invalid(format!(
                "limit {limit}: give 1 to {}",
                Page::MAX_LIMIT
            )));
        }
        Ok(Page {
            limit,
            before: self.before,
        })
    }
}
