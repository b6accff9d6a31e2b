//! The admin web page (`GET /`): static assets embedded in the binary, no CDN. The page
//! itself is public; everything it shows comes from the `/v1` REST routes with the admin
//! token the operator enters, plus one route of its own behind the admin check:
//! `GET /v1/maps/{map}/events?after_seq=N`, the map's changes as server-sent events — the
//! gRPC `Watch` stream (the same [`Watcher`], so the same replay-then-live stitching, no
//! gaps, durable changes only) in proto3 JSON, counted against `max_watch_streams` and
//! ended when shutdown starts.

use super::watch::{Budgeted, Watcher, WATCH_BUFFER_BYTES};
use super::{ApiError, Code, Shared};
use axum::extract::rejection::QueryRejection;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::sse::{Event, KeepAlive, Sse};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use placedb_proto::v1 as pb;
use serde::Deserialize;
use std::convert::Infallible;
use std::sync::Arc;
use tokio::sync::Semaphore;
use tokio_stream::{Stream, StreamExt};

/// Events queued for one page before the stream waits for it to read.
const EVENTS_BUFFER: usize = 64;

/// Routes anyone may fetch: the page and its assets.
pub fn public_routes() -> Router<Shared> {
    Router::new()
        .route("/", get(|| async { Html(include_str!("page/index.html")) }))
        .route("/page/style.css", get(|| asset("text/css; charset=utf-8", include_str!("page/style.css"))))
        .route("/page/app.js", get(|| asset(JS, include_str!("page/app.js"))))
        .route("/page/panels.js", get(|| asset(JS, include_str!("page/panels.js"))))
        .route("/page/plot.js", get(|| asset(JS, include_str!("page/plot.js"))))
        .route("/page/net.js", get(|| asset(JS, include_str!("page/net.js"))))
}

const JS: &str = "text/javascript; charset=utf-8";

async fn asset(content_type: &'static str, body: &'static str) -> Response {
    ([(header::CONTENT_TYPE, content_type), (header::CACHE_CONTROL, "no-cache")], body).into_response()
}

/// Routes the page needs beyond the REST API; they sit behind the admin check.
pub fn admin_routes() -> Router<Shared> {
    Router::new().route("/v1/maps/{map}/events", get(events))
}

#[derive(Deserialize)]
struct EventParams {
    after_seq: Option<u64>,
}

/// `GET /v1/maps/{map}/events?after_seq=N`: every change with `seq > N` from the log, then
/// live ones, as SSE `change` events (`id:` is the seq, `data:` a `MapEvent` in proto3
/// JSON, without descriptors). The stream ends with one `error` event
/// (`{"code","message"}`: `UNAVAILABLE` at shutdown, `NOT_FOUND` when the map is deleted)
/// or when the page goes.
async fn events(
    State(s): State<Shared>,
    Path(map): Path<String>,
    headers: HeaderMap,
    params: Result<Query<EventParams>, QueryRejection>,
) -> Result<Response, ApiError> {
    let after_seq = params.map_err(|r| ApiError::new(Code::InvalidArgument, r.body_text()))?.0.after_seq.unwrap_or(0);
    // Subscribed before the token is checked, as `Watch` does (the admin check has passed;
    // this keeps what it established for the stream).
    let revocations = s.engine.revocations();
    let auth = s.authenticate(headers.get(header::AUTHORIZATION).and_then(|v| v.to_str().ok())).await?;
    let Ok(slot) = s.watch_streams.clone().try_acquire_owned() else {
        let n = s.max_watch_streams;
        let mut refused = ApiError::new(
            Code::ResourceExhausted,
            format!(
                "max_watch_streams: {n} Watch and event streams are open, the most this server allows; close one or raise max_watch_streams"
            ),
        )
        .into_response();
        *refused.status_mut() = StatusCode::TOO_MANY_REQUESTS;
        return Ok(refused);
    };
    let m = map.clone();
    let sub = s
        .call("http", "GET /v1/maps/{map}/events", move |e| {
            let sub = e.subscribe(&m)?;
            // Refuses a resume from beyond the map or from before its retained log.
            e.resume(&m, after_seq, 0, 0)?;
            Ok(sub)
        })
        .await?;
    let (tx, rx) = tokio::sync::mpsc::channel(EVENTS_BUFFER);
    let req = pb::WatchRequest { map, after_seq, omit_local_features: true, robots: vec![], uid: sub.uid };
    let w =
        Watcher { shared: s.clone(), req, tx, budget: Arc::new(Semaphore::new(WATCH_BUFFER_BYTES)), closures: false };
    tokio::spawn(async move {
        let _slot = slot;
        w.run(sub.events, sub.durable_seq, auth, revocations).await;
    });
    Ok(Sse::new(sse_events(Budgeted::new(rx))).keep_alive(KeepAlive::default()).into_response())
}

/// The watcher's events as SSE events; its closing status becomes an `error` event.
fn sse_events(events: Budgeted<pb::MapEvent>) -> impl Stream<Item = Result<Event, Infallible>> {
    events.map(|item| {
        Ok(match item {
            Ok(mut ev) => {
                if let Some(p) = ev.place.as_mut() {
                    // The page draws places; descriptors would only cost bandwidth.
                    p.global_descriptors.clear();
                }
                let data = serde_json::to_string(&ev).expect("proto messages always serialize");
                Event::default().event("change").id(ev.seq.to_string()).data(data)
            }
            Err(status) => {
                let data = serde_json::json!({ "code": code_name(status.code()), "message": status.message() });
                Event::default().event("error").data(data.to_string())
            }
        })
    })
}

/// A gRPC code as its canonical name (`NotFound` → `NOT_FOUND`), as REST errors spell it.
fn code_name(code: tonic::Code) -> String {
    let mut out = String::new();
    for (i, c) in format!("{code:?}").chars().enumerate() {
        if c.is_ascii_uppercase() && i > 0 {
            out.push('_');
        }
        out.push(c.to_ascii_uppercase());
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn code_names_follow_grpc_spelling() {
        assert_eq!(super::code_name(tonic::Code::Unavailable), "UNAVAILABLE");
        assert_eq!(super::code_name(tonic::Code::NotFound), "NOT_FOUND");
        assert_eq!(super::code_name(tonic::Code::Unauthenticated), "UNAUTHENTICATED");
    }
}
