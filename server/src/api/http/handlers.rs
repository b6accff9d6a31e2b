//! The REST handlers, and the few hand-made JSON bodies with their schemas next to them
//! (every other body is a proto message, described from the descriptor set).

use super::extract::{body, call, query_params};
use crate::api::openapi::{array, int, nullable, object, reference, string, uint, with_text, Body};
use crate::api::{convert, ApiError, Code, Shared};
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use placedb_proto::v1 as pb;
use serde::{Deserialize, Serialize};
use serde_json::{json, Value};
use std::collections::BTreeMap;

/// Largest page of `GET /v1/maps/{map}/places`.
pub const MAX_PAGE: usize = 10_000;
pub const DEFAULT_PAGE: usize = 100;

type Answer<T> = Result<Json<T>, ApiError>;
type Created<T> = Result<(StatusCode, Json<T>), ApiError>;

/// `{"maps": [MapInfo]}`
#[derive(Serialize)]
pub struct MapList {
    maps: Vec<pb::MapInfo>,
}

impl MapList {
    pub const BODY: Body = Body::Json("MapList", || object(&[("maps", array(reference("MapInfo")))]));
}

#[derive(Serialize)]
pub struct MapDeleted {
    deleted: bool,
}

impl MapDeleted {
    pub const BODY: Body = Body::Json("MapDeleted", || object(&[("deleted", json!({"const": true}))]));
}

/// The counts of `GET /v1/maps/{map}/stats`; numbers, not the proto mapping's strings.
#[derive(Serialize)]
pub struct Stats {
    place_count: u64,
    per_robot: BTreeMap<String, u64>,
    per_session: BTreeMap<String, u64>,
    bytes_on_disk: u64,
    last_seq: u64,
    robot_bytes: BTreeMap<String, crate::engine::RobotBytes>,
}

impl Stats {
    pub const BODY: Body = Body::Json("MapStats", || {
        let counts = |text| with_text(json!({"type": "object", "additionalProperties": uint()}), text);
        object(&[
            ("place_count", uint()),
            ("per_robot", counts("Places per robot id.")),
            ("per_session", counts("Places per session id.")),
            ("bytes_on_disk", uint()),
            ("last_seq", with_text(uint(), "The seq of the map's latest change.")),
            (
                "robot_bytes",
                with_text(
                    json!({"type": "object", "additionalProperties": object(&[
                        ("received_global", uint()),
                        ("received_local", uint()),
                        ("received_other", uint()),
                        ("sent", uint()),
                    ])}),
                    "Bytes on Localize streams per robot since the server started (docs/budget.md).",
                ),
            ),
        ])
    });
}

#[derive(Serialize)]
pub struct PlacePage {
    places: Vec<pb::Place>,
    next_after_seq: Option<u64>,
}

impl PlacePage {
    pub const BODY: Body = Body::Json("PlacePage", || {
        object(&[
            ("places", with_text(array(reference("Place")), "In seq order, without local features.")),
            (
                "next_after_seq",
                with_text(nullable(uint()), "After a full page: the `after_seq` of the next one (null: no more)."),
            ),
        ])
    });
}

#[derive(Serialize)]
pub struct PlacesDeleted {
    deleted: u64,
    last_seq: u64,
}

impl PlacesDeleted {
    pub const BODY: Body = Body::Json("PlacesDeleted", || {
        object(&[("deleted", with_text(uint(), "How many places were deleted.")), ("last_seq", uint())])
    });
}

#[derive(Deserialize)]
pub struct RegisterRobot {
    robot_id: String,
}

impl RegisterRobot {
    pub const BODY: Body = Body::Json(
        "RegisterRobot",
        || json!({"type": "object", "required": ["robot_id"], "properties": {"robot_id": string()}}),
    );
}

#[derive(Serialize)]
pub struct RobotToken {
    robot_id: String,
    token: String,
    created_ns: i64,
}

impl RobotToken {
    pub const BODY: Body = Body::Json("RobotToken", || {
        object(&[
            ("robot_id", string()),
            ("token", with_text(string(), "The robot's bearer token; only a hash of it is kept, so it is shown once.")),
            ("created_ns", int()),
        ])
    });
}

#[derive(Serialize)]
pub struct RobotList {
    robots: Vec<Robot>,
}

#[derive(Serialize)]
struct Robot {
    robot_id: String,
    created_ns: i64,
}

impl RobotList {
    pub const BODY: Body = Body::Json("RobotList", || {
        object(&[("robots", array(object(&[("robot_id", string()), ("created_ns", int())])))])
    });
}

#[derive(Serialize)]
pub struct Revoked {
    revoked: bool,
}

impl Revoked {
    pub const BODY: Body = Body::Json("Revoked", || object(&[("revoked", json!({"const": true}))]));
}

/// On the blocking pool: the figures take each map's read lock, which a tokio worker
/// must never wait for (a writer queued on one map would stall every task on it).
pub async fn metrics(State(s): State<Shared>) -> Response {
    match tokio::task::spawn_blocking(move || s.render_metrics()).await {
        Ok(text) => ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], text).into_response(),
        Err(_) => {
            (StatusCode::INTERNAL_SERVER_ERROR, "rendering the metrics failed; see the server log").into_response()
        }
    }
}

pub async fn list_maps(State(s): State<Shared>) -> Answer<MapList> {
    let maps = call(&s, "GET /v1/maps", |e| Ok(e.list_maps())).await?;
    Ok(Json(MapList { maps: maps.into_iter().map(convert::map_info_out).collect() }))
}

pub async fn create_map(State(s): State<Shared>, raw: Result<Bytes, BytesRejection>) -> Created<pb::MapInfo> {
    let req = body::<pb::CreateMapRequest>(raw);
    let info = call(&s, "POST /v1/maps", move |e| {
        let req = req?;
        Ok(e.create_map(&req.name, convert::schema(req.schema)?)?)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(convert::map_info_out(info))))
}

pub async fn get_map(State(s): State<Shared>, Path(map): Path<String>) -> Answer<pb::MapInfo> {
    let info = call(&s, "GET /v1/maps/{map}", move |e| Ok(e.get_map(&map)?)).await?;
    Ok(Json(convert::map_info_out(info)))
}

pub async fn delete_map(State(s): State<Shared>, Path(map): Path<String>) -> Answer<MapDeleted> {
    call(&s, "DELETE /v1/maps/{map}", move |e| Ok(e.delete_map(&map)?)).await?;
    Ok(Json(MapDeleted { deleted: true }))
}

pub async fn stats(State(s): State<Shared>, Path(map): Path<String>) -> Answer<Stats> {
    let (st, robot_bytes) =
        call(&s, "GET /v1/maps/{map}/stats", move |e| Ok((e.stats(&map)?, e.robot_bytes(&map)?))).await?;
    Ok(Json(Stats {
        robot_bytes,
        place_count: st.place_count,
        per_robot: st.per_robot,
        per_session: st.per_session,
        bytes_on_disk: st.bytes_on_disk,
        last_seq: st.last_seq,
    }))
}

#[derive(Deserialize)]
pub struct ListParams {
    robot: Option<String>,
    session: Option<String>,
    after_seq: Option<u64>,
    limit: Option<usize>,
}

pub async fn list_places(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<ListParams>, QueryRejection>,
) -> Answer<PlacePage> {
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
    let next_after_seq = (places.len() == limit).then(|| places.last().map(|p| p.seq)).flatten();
    Ok(Json(PlacePage { places: places.into_iter().map(convert::summary_out).collect(), next_after_seq }))
}

#[derive(Deserialize)]
pub struct DeleteParams {
    robot: Option<String>,
    session: Option<String>,
    stamp_min_ns: Option<i64>,
    stamp_max_ns: Option<i64>,
}

pub async fn delete_where(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<DeleteParams>, QueryRejection>,
) -> Answer<PlacesDeleted> {
    let p = query_params(params)?;
    let sel = crate::model::PlaceSelector {
        robot: p.robot,
        session: p.session,
        stamp_min_ns: p.stamp_min_ns,
        stamp_max_ns: p.stamp_max_ns,
    };
    let crate::engine::Deleted { deleted, last_seq } =
        call(&s, "DELETE /v1/maps/{map}/places", move |e| Ok(e.delete_where(&map, &sel)?)).await?;
    Ok(Json(PlacesDeleted { deleted, last_seq }))
}

fn parse_id(id: &str) -> Result<u64, ApiError> {
    id.parse().map_err(|_| {
        ApiError::new(Code::InvalidArgument, format!("id: {id:?} is not a place id (an unsigned integer)"))
    })
}

pub async fn get_place(State(s): State<Shared>, Path((map, id)): Path<(String, String)>) -> Answer<pb::Place> {
    let id = parse_id(&id)?;
    let place = call(&s, "GET /v1/maps/{map}/places/{id}", move |e| Ok(e.get_place(&map, id)?)).await?;
    Ok(Json(convert::place_out(place)))
}

pub async fn delete_place(State(s): State<Shared>, Path((map, id)): Path<(String, String)>) -> Answer<PlacesDeleted> {
    let id = parse_id(&id)?;
    let (deleted, last_seq) = call(&s, "DELETE /v1/maps/{map}/places/{id}", move |e| {
        let crate::engine::Deleted { deleted: n, last_seq: seq } = e.delete_places(&map, &[id], None)?;
        if n == 0 {
            return Err(ApiError::new(Code::NotFound, format!("place {id} does not exist in map {map:?}")));
        }
        Ok((n, seq))
    })
    .await?;
    Ok(Json(PlacesDeleted { deleted, last_seq }))
}

/// A body may name its map; it must be the path's.
fn same_map(body: &str, path: &str) -> Result<(), ApiError> {
    if body.is_empty() || body == path {
        return Ok(());
    }
    Err(ApiError::new(Code::InvalidArgument, format!("map: body names {body:?} but the path names {path:?}")))
}

/// `AddPlaces` in proto3 JSON (images base64, as proto3 JSON writes bytes).
pub async fn add_places(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Created<pb::AddPlacesResponse> {
    let req = body::<pb::AddPlacesRequest>(raw);
    let added = call(&s, "POST /v1/maps/{map}/places", move |e| {
        let req = req?;
        same_map(&req.map, &map)?;
        e.config().limits.check_batch("places", req.places.len())?;
        let places = req.places.into_iter().map(convert::place).collect();
        Ok(e.add_places_keyed(&map, places, &req.idempotency_key)?)
    })
    .await?;
    Ok((StatusCode::CREATED, Json(pb::AddPlacesResponse { ids: added.ids, last_seq: added.last_seq })))
}

pub async fn query(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Answer<Value> {
    let req = body::<pb::QueryRequest>(raw);
    let (stop, _cancel_on_drop) = crate::api::CancelOnDrop::stop(None);
    let result = call(&s, "POST /v1/maps/{map}/query", move |e| {
        let req = req?;
        same_map(&req.map, &map)?;
        // REST is the operator's face (admin only): no robot owns the recorded closures.
        Ok(e.query_recording(&map, convert::query(req)?, stop, None)?)
    })
    .await?;
    Ok(Json(query_json(&convert::query_result_out(result))))
}

/// A query's answer in proto3 JSON. Its distances and scores can be infinite (an L2 or
/// inner-product distance past the f32 range, from huge descriptors): proto3 JSON writes
/// those as "Infinity" / "-Infinity" / "NaN", where pbjson (through serde_json) would
/// write null, which a proto3 JSON parser reads as 0, the best distance. Every other float
/// the REST API answers with was checked finite on its way in.
pub(super) fn query_json(r: &pb::QueryResponse) -> Value {
    let mut v = serde_json::to_value(r).expect("proto messages serialize");
    let special = |x: f64| {
        Value::from(if x.is_nan() {
            "NaN"
        } else if x > 0.0 {
            "Infinity"
        } else {
            "-Infinity"
        })
    };
    if let Some(hits) = v.get_mut("hits").and_then(Value::as_array_mut) {
        for (h, j) in r.hits.iter().zip(hits) {
            for (key, x) in [("global_distance", h.global_distance), ("score", h.score)] {
                if !x.is_finite() {
                    j[key] = special(x.into());
                }
            }
            for (key, xs) in [("homography", &h.homography), ("rigid_transform", &h.rigid_transform)] {
                for (i, x) in xs.iter().enumerate().filter(|(_, x)| !x.is_finite()) {
                    j[key][i] = special(*x);
                }
            }
        }
    }
    v
}

pub async fn register_robot(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Created<RobotToken> {
    let req = body::<RegisterRobot>(raw)?;
    let robot_id = req.robot_id.clone();
    let (token, secret_hash) = crate::auth::new_robot_token(&map, &robot_id);
    let created_ns =
        call(&s, "POST /v1/maps/{map}/robots", move |e| Ok(e.register_robot(&map, &req.robot_id, secret_hash)?))
            .await?;
    // The token is shown once: only a hash of its secret is stored.
    Ok((StatusCode::CREATED, Json(RobotToken { robot_id, token, created_ns })))
}

pub async fn list_robots(State(s): State<Shared>, Path(map): Path<String>) -> Answer<RobotList> {
    let robots = call(&s, "GET /v1/maps/{map}/robots", move |e| Ok(e.robots(&map)?)).await?;
    let robots = robots.into_iter().map(|(robot_id, created_ns)| Robot { robot_id, created_ns }).collect();
    Ok(Json(RobotList { robots }))
}

pub async fn revoke_robot(State(s): State<Shared>, Path((map, robot)): Path<(String, String)>) -> Answer<Revoked> {
    call(&s, "DELETE /v1/maps/{map}/robots/{robot}", move |e| Ok(e.revoke_robot(&map, &robot)?)).await?;
    Ok(Json(Revoked { revoked: true }))
}

/// `GET /v1/maps/{map}/snapshot`: the map's snapshot file, streamed as it is written.
pub async fn export_snapshot(State(s): State<Shared>, Path(map): Path<String>) -> Result<Response, ApiError> {
    use tokio_stream::StreamExt;
    let file = format!("attachment; filename=\"{map}.placedb-snapshot\"");
    let chunks = crate::api::snapshots::export_chunks(&s, "http", "GET /v1/maps/{map}/snapshot", map).await?;
    // An error after the first chunk can only cut the body short; the file's trailer
    // is then missing, so an import of it is refused as truncated.
    let body = axum::body::Body::from_stream(chunks.map(|c| c.map_err(|e| std::io::Error::other(e.message))));
    let headers = [(header::CONTENT_TYPE, "application/octet-stream".to_string()), (header::CONTENT_DISPOSITION, file)];
    Ok((headers, body).into_response())
}

/// `POST /v1/maps/{map}/snapshot`: creates `map` from the snapshot file in the body,
/// streamed into the import spool as it arrives (as gRPC `ImportMap` does), so its size
/// is bounded by `--max-snapshot-bytes` and the spool's disk, not by memory.
pub async fn import_snapshot(
    State(s): State<Shared>,
    Path(map): Path<String>,
    body: axum::body::Body,
) -> Created<pb::MapInfo> {
    let mut body = body.into_data_stream();
    // The name is checked (and the spool opened) before the first byte is read.
    let mut spool = crate::api::snapshots::spool_chunk(&s, None, &map, Vec::new()).await?;
    while let Some(chunk) = tokio_stream::StreamExt::next(&mut body).await {
        let chunk =
            chunk.map_err(|e| ApiError::new(Code::InvalidArgument, format!("reading the snapshot body: {e}")))?;
        spool = crate::api::snapshots::spool_chunk(&s, Some(spool), &map, chunk.to_vec()).await?;
    }
    let info = call(&s, "POST /v1/maps/{map}/snapshot", move |e| Ok(e.import_map(&map, spool.finish()?)?)).await?;
    Ok((StatusCode::CREATED, Json(convert::map_info_out(info))))
}
