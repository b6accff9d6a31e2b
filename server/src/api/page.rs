//! The admin web page (`GET /`): static assets embedded in the binary, no CDN. The page
//! itself is public; everything it shows comes from the `/v1` REST routes with the admin
//! token the operator enters.

use super::Shared;
use axum::response::Html;
use axum::routing::get;
use axum::Router;

/// Routes anyone may fetch: the page and its assets.
pub fn public_routes() -> Router<Shared> {
    Router::new().route("/", get(|| async { Html(include_str!("page/index.html")) }))
}

/// Routes the page needs beyond the REST API; they sit behind the admin check.
pub fn admin_routes() -> Router<Shared> {
    Router::new()
}
