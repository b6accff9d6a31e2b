//! The REST admin face (JSON following proto3's JSON mapping), for operators and scripts.

use super::{convert, ApiError, Code, Shared};
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{DefaultBodyLimit, Path, Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, Router};
use placedb_proto::v1 as pb;
use serde::de::DeserializeOwned;
use serde::Deserialize;
use serde_json::{json, Value};

/// Largest page of `GET /v1/maps/{map}/places`.
const MAX_PAGE: usize = 10_000;
const DEFAULT_PAGE: usize = 100;

pub fn router(shared: Shared, max_request_bytes: usize) -> Router {
    // Everything under /v1 is administration: it needs the admin token when auth is on.
    let admin = Router::new()
        .route("/v1/maps", get(list_maps).post(create_map))
        .route("/v1/maps/{map}", get(get_map).delete(delete_map))
        .route("/v1/maps/{map}/stats", get(stats))
        .route("/v1/maps/{map}/places", get(list_places).delete(delete_where))
        .route("/v1/maps/{map}/places/{id}", get(get_place).delete(delete_place))
        .route("/v1/maps/{map}/query", axum::routing::post(query))
        .route("/v1/maps/{map}/robots", get(list_robots).post(register_robot))
        .route("/v1/maps/{map}/robots/{robot}", axum::routing::delete(revoke_robot))
        .route("/v1/maps/{map}/snapshot", get(export_snapshot).post(import_snapshot))
        .merge(super::page::admin_routes())
        .route_layer(axum::middleware::from_fn_with_state(shared.clone(), admin_only));
    Router::new()
        .route("/healthz", get(|| async { "ok\n" }))
        .route("/metrics", get(metrics))
        .merge(super::page::public_routes())
        .merge(admin)
        .fallback(|| async { ApiError::new(Code::NotFound, "no such route; see the REST table in README.md") })
        .layer(DefaultBodyLimit::max(max_request_bytes))
        .with_state(shared)
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = match self.code {
            Code::Ok => StatusCode::OK,
            Code::InvalidArgument => StatusCode::BAD_REQUEST,
            Code::NotFound => StatusCode::NOT_FOUND,
            Code::AlreadyExists => StatusCode::CONFLICT,
            Code::FailedPrecondition => StatusCode::BAD_REQUEST,
            Code::PermissionDenied => StatusCode::FORBIDDEN,
            Code::Unauthenticated => StatusCode::UNAUTHORIZED,
            Code::ResourceExhausted => StatusCode::PAYLOAD_TOO_LARGE,
            Code::Unimplemented => StatusCode::NOT_IMPLEMENTED,
            Code::OutOfRange => StatusCode::BAD_REQUEST,
            Code::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            // Nobody is left to read it; 408 is the nearest standard status.
            Code::Cancelled => StatusCode::REQUEST_TIMEOUT,
            Code::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        };
        (status, Json(json!({"error": {"code": self.code.name(), "message": self.message}}))).into_response()
    }
}

type ApiResult = Result<Json<Value>, ApiError>;

/// Reads a JSON body into a proto message; size and syntax errors become our JSON errors.
fn body<T: DeserializeOwned>(body: Result<Bytes, BytesRejection>) -> Result<T, ApiError> {
    let bytes = body.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(Code::ResourceExhausted, format!("request body is too large: {}", r.body_text()))
        } else {
            ApiError::new(Code::InvalidArgument, format!("cannot read request body: {}", r.body_text()))
        }
    })?;
    if bytes.is_empty() {
        return Err(ApiError::new(Code::InvalidArgument, "request body is empty; expected a JSON object"));
    }
    serde_json::from_slice(&bytes)
        .map_err(|e| ApiError::new(Code::InvalidArgument, format!("malformed JSON body: {e}")))
}

/// Query-string parameters; a malformed one is a 400 in our JSON error shape.
fn query_params<T>(params: Result<Query<T>, axum::extract::rejection::QueryRejection>) -> Result<T, ApiError> {
    params.map(|Query(p)| p).map_err(|r| ApiError::new(Code::InvalidArgument, r.body_text()))
}

fn to_json<T: serde::Serialize>(v: &T) -> Value {
    serde_json::to_value(v).expect("proto messages always serialize")
}

/// Runs an engine call with metrics under the matched route name.
async fn call<T, F>(s: &Shared, route: &str, f: F) -> Result<T, ApiError>
where
    T: Send + 'static,
    F: FnOnce(&crate::engine::Engine) -> Result<T, ApiError> + Send + 'static,
{
    s.call("http", route, f).await
}

async fn admin_only(State(s): State<Shared>, req: axum::extract::Request, next: axum::middleware::Next) -> Response {
    let header = req.headers().get(axum::http::header::AUTHORIZATION).and_then(|v| v.to_str().ok());
    match s.identify(header).await.and_then(|who| who.require_admin().map_err(ApiError::from)) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

#[derive(Deserialize)]
struct RegisterRobot {
    robot_id: String,
}

async fn register_robot(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let req = body::<RegisterRobot>(raw)?;
    let robot_id = req.robot_id.clone();
    let (token, secret_hash) = crate::auth::new_robot_token(&map, &robot_id);
    let created_ns =
        call(&s, "POST /v1/maps/{map}/robots", move |e| Ok(e.register_robot(&map, &req.robot_id, secret_hash)?))
            .await?;
    // The token is shown once: only a hash of its secret is stored.
    Ok((StatusCode::CREATED, Json(json!({ "robot_id": robot_id, "token": token, "created_ns": created_ns }))))
}

async fn list_robots(State(s): State<Shared>, Path(map): Path<String>) -> ApiResult {
    let robots = call(&s, "GET /v1/maps/{map}/robots", move |e| Ok(e.robots(&map)?)).await?;
    let robots: Vec<Value> = robots.into_iter().map(|(r, t)| json!({ "robot_id": r, "created_ns": t })).collect();
    Ok(Json(json!({ "robots": robots })))
}

async fn revoke_robot(State(s): State<Shared>, Path((map, robot)): Path<(String, String)>) -> ApiResult {
    call(&s, "DELETE /v1/maps/{map}/robots/{robot}", move |e| Ok(e.revoke_robot(&map, &robot)?)).await?;
    Ok(Json(json!({ "revoked": true })))
}

async fn metrics(State(s): State<Shared>) -> impl IntoResponse {
    ([(axum::http::header::CONTENT_TYPE, "text/plain; version=0.0.4")], s.render_metrics())
}

async fn list_maps(State(s): State<Shared>) -> ApiResult {
    let maps = call(&s, "GET /v1/maps", |e| Ok(e.list_maps())).await?;
    let maps: Vec<Value> = maps.into_iter().map(|m| to_json(&convert::map_info_out(m))).collect();
    Ok(Json(json!({ "maps": maps })))
}

async fn create_map(
    State(s): State<Shared>,
    raw: Result<Bytes, BytesRejection>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let req = body::<pb::CreateMapRequest>(raw);
    let info = call(&s, "POST /v1/maps", move |e| {
        let req = req?;
        Ok(e.create_map(&req.name, convert::schema(req.schema)?)?)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(to_json(&convert::map_info_out(info)))))
}

async fn get_map(State(s): State<Shared>, Path(map): Path<String>) -> ApiResult {
    let info = call(&s, "GET /v1/maps/{map}", move |e| Ok(e.get_map(&map)?)).await?;
    Ok(Json(to_json(&convert::map_info_out(info))))
}

async fn delete_map(State(s): State<Shared>, Path(map): Path<String>) -> ApiResult {
    call(&s, "DELETE /v1/maps/{map}", move |e| Ok(e.delete_map(&map)?)).await?;
    Ok(Json(json!({ "deleted": true })))
}

async fn stats(State(s): State<Shared>, Path(map): Path<String>) -> ApiResult {
    let st = call(&s, "GET /v1/maps/{map}/stats", move |e| Ok(e.stats(&map)?)).await?;
    Ok(Json(json!({
        "place_count": st.place_count,
        "per_robot": st.per_robot,
        "per_session": st.per_session,
        "bytes_on_disk": st.bytes_on_disk,
        "last_seq": st.last_seq,
    })))
}

#[derive(Deserialize)]
struct ListParams {
    robot: Option<String>,
    session: Option<String>,
    after_seq: Option<u64>,
    limit: Option<usize>,
}

async fn list_places(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<ListParams>, axum::extract::rejection::QueryRejection>,
) -> ApiResult {
    let p = query_params(params)?;
    let limit = p.limit.unwrap_or(DEFAULT_PAGE);
    if limit == 0 || limit > MAX_PAGE {
        return Err(ApiError::new(Code::InvalidArgument, format!("limit: is {limit}; must be 1 to {MAX_PAGE}")));
    }
    let places = call(&s, "GET /v1/maps/{map}/places", move |e| {
        Ok(e.list_places(&map, p.robot.as_deref(), p.session.as_deref(), p.after_seq.unwrap_or(0), limit)?)
    })
    .await?;
    // A full page may have more behind it; the client resumes from the last seq it got.
    let next = (places.len() == limit).then(|| places.last().map(|p| p.seq)).flatten();
    let places: Vec<Value> = places.into_iter().map(|p| to_json(&convert::summary_out(p))).collect();
    Ok(Json(json!({ "places": places, "next_after_seq": next })))
}

#[derive(Deserialize)]
struct DeleteParams {
    robot: Option<String>,
    session: Option<String>,
    stamp_min_ns: Option<i64>,
    stamp_max_ns: Option<i64>,
}

async fn delete_where(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<DeleteParams>, axum::extract::rejection::QueryRejection>,
) -> ApiResult {
    let p = query_params(params)?;
    let sel = crate::model::PlaceSelector {
        robot: p.robot,
        session: p.session,
        stamp_min_ns: p.stamp_min_ns,
        stamp_max_ns: p.stamp_max_ns,
    };
    let crate::engine::Deleted { deleted, last_seq } =
        call(&s, "DELETE /v1/maps/{map}/places", move |e| Ok(e.delete_where(&map, &sel)?)).await?;
    Ok(Json(json!({ "deleted": deleted, "last_seq": last_seq })))
}

fn parse_id(id: &str) -> Result<u64, ApiError> {
    id.parse().map_err(|_| {
        ApiError::new(Code::InvalidArgument, format!("id: {id:?} is not a place id (an unsigned integer)"))
    })
}

async fn get_place(State(s): State<Shared>, Path((map, id)): Path<(String, String)>) -> ApiResult {
    let id = parse_id(&id)?;
    let place = call(&s, "GET /v1/maps/{map}/places/{id}", move |e| Ok(e.get_place(&map, id)?)).await?;
    Ok(Json(to_json(&convert::place_out(place))))
}

async fn delete_place(State(s): State<Shared>, Path((map, id)): Path<(String, String)>) -> ApiResult {
    let id = parse_id(&id)?;
    let (deleted, last_seq) = call(&s, "DELETE /v1/maps/{map}/places/{id}", move |e| {
        let crate::engine::Deleted { deleted: n, last_seq: seq } = e.delete_places(&map, &[id], None)?;
        if n == 0 {
            return Err(ApiError::new(Code::NotFound, format!("place {id} does not exist in map {map:?}")));
        }
        Ok((n, seq))
    })
    .await?;
    Ok(Json(json!({ "deleted": deleted, "last_seq": last_seq })))
}

async fn query(State(s): State<Shared>, Path(map): Path<String>, raw: Result<Bytes, BytesRejection>) -> ApiResult {
    let req = body::<pb::QueryRequest>(raw);
    let (stop, _cancel_on_drop) = super::CancelOnDrop::stop(None);
    let result = call(&s, "POST /v1/maps/{map}/query", move |e| {
        let req = req?;
        if !req.map.is_empty() && req.map != map {
            return Err(ApiError::new(
                Code::InvalidArgument,
                format!("map: body names {:?} but the path names {map:?}", req.map),
            ));
        }
        Ok(e.query_until(&map, convert::query(req)?, stop)?)
    })
    .await?;
    Ok(Json(to_json(&convert::query_result_out(result))))
}

/// `GET /v1/maps/{map}/snapshot`: the map's snapshot file, streamed as it is written.
async fn export_snapshot(State(s): State<Shared>, Path(map): Path<String>) -> Result<Response, ApiError> {
    use tokio_stream::StreamExt;
    let file = format!("attachment; filename=\"{map}.placedb-snapshot\"");
    let chunks = super::grpc::export_chunks(&s, "http", "GET /v1/maps/{map}/snapshot", map).await?;
    // An error after the first chunk can only cut the body short; the file's trailer
    // is then missing, so an import of it is refused as truncated.
    let body = axum::body::Body::from_stream(chunks.map(|c| c.map_err(|e| std::io::Error::other(e.message))));
    let headers = [
        (axum::http::header::CONTENT_TYPE, "application/octet-stream".to_string()),
        (axum::http::header::CONTENT_DISPOSITION, file),
    ];
    Ok((headers, body).into_response())
}

/// `POST /v1/maps/{map}/snapshot`: creates `map` from the snapshot file in the body
/// (at most `max_request_bytes`; larger files go over gRPC `ImportMap`).
async fn import_snapshot(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Result<(StatusCode, Json<Value>), ApiError> {
    let bytes = raw.map_err(|r| {
        if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(
                Code::ResourceExhausted,
                format!("snapshot is larger than the REST body limit ({}); use gRPC ImportMap", r.body_text()),
            )
        } else {
            ApiError::new(Code::InvalidArgument, format!("cannot read request body: {}", r.body_text()))
        }
    })?;
    let info = call(&s, "POST /v1/maps/{map}/snapshot", move |e| {
        e.check_import_name(&map)?;
        let mut spool = e.spool()?;
        spool.write(&bytes)?;
        Ok(e.import_map(&map, spool.finish()?)?)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(to_json(&convert::map_info_out(info)))))
}
