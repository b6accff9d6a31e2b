//! REST for loop closures: `GET/POST /v1/maps/{map}/closures`, `GET .../alignment`.

use super::extract::{body, call, query_params};
use crate::api::convert_closures as cc;
use crate::api::{ApiError, Shared};
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use axum::Json;
use placedb_proto::v1 as pb;
use serde::Deserialize;

#[derive(Deserialize)]
pub struct ClosureParams {
    robot: Option<String>,
    /// pending, accepted, rejected or revoked.
    state: Option<String>,
    after_seq: Option<u64>,
    limit: Option<u32>,
}

#[derive(Deserialize)]
pub struct AlignmentParams {
    robot: String,
    session: Option<String>,
    near_place: Option<u64>,
}

fn state(s: &str) -> Result<crate::model::ClosureState, ApiError> {
    use crate::model::ClosureState as S;
    Ok(match s {
        "pending" => S::Pending,
        "accepted" => S::Accepted,
        "rejected" => S::Rejected,
        "revoked" => S::Revoked,
        _ => {
            return Err(crate::model::Invalid::new(
                "state",
                format!("{s:?}: must be pending, accepted, rejected or revoked"),
            )
            .into())
        }
    })
}

pub async fn list_closures(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<ClosureParams>, QueryRejection>,
) -> Result<Json<pb::ListClosuresResponse>, ApiError> {
    let p = query_params(params)?;
    let st = p.state.as_deref().map(state).transpose()?;
    let list = call(&s, "GET /v1/maps/{map}/closures", move |e| {
        let robot = p.robot.unwrap_or_default();
        Ok(e.list_closures(&map, &robot, st, p.after_seq.unwrap_or(0), p.limit.unwrap_or(0) as usize)?)
    })
    .await?;
    Ok(Json(pb::ListClosuresResponse { closures: list.into_iter().map(cc::closure_out).collect() }))
}

pub async fn add_closures(
    State(s): State<Shared>,
    Path(map): Path<String>,
    raw: Result<Bytes, BytesRejection>,
) -> Result<(StatusCode, Json<pb::AddClosuresResponse>), ApiError> {
    let req = body::<pb::AddClosuresRequest>(raw);
    let added = call(&s, "POST /v1/maps/{map}/closures", move |e| {
        let req = req?;
        if !req.map.is_empty() && req.map != map {
            return Err(ApiError::new(
                crate::api::Code::InvalidArgument,
                format!("map: body names {:?} but the path names {map:?}", req.map),
            ));
        }
        Ok(e.add_closures(&map, req.closures.into_iter().map(cc::closure).collect(), None)?)
    })
    .await?;
    Ok((
        StatusCode::CREATED,
        Json(pb::AddClosuresResponse {
            ids: added.iter().map(|c| c.id).collect(),
            states: added.iter().map(|c| cc::state_out(c.state) as i32).collect(),
        }),
    ))
}

pub async fn alignment(
    State(s): State<Shared>,
    Path(map): Path<String>,
    params: Result<Query<AlignmentParams>, QueryRejection>,
) -> Result<Json<pb::Alignment>, ApiError> {
    let p = query_params(params)?;
    let a = call(&s, "GET /v1/maps/{map}/alignment", move |e| {
        Ok(e.alignment(&map, &p.robot, p.session.as_deref().unwrap_or(""), p.near_place.unwrap_or(0))?)
    })
    .await?;
    Ok(Json(cc::alignment_out(a)))
}
