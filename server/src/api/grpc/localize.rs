//! One message of a `Localize` stream, as the adapter sees it: the map named, the caller
//! allowed to upload and to add, the message converted, the engine's use case
//! (`Engine::localize`) run, its answer converted back.

use super::super::{convert, convert_closures, ApiError, Code};
use crate::auth::Identity;
use crate::engine::LocalizeMessage;
use placedb_proto::v1 as pb;

/// One keyframe of a `Localize` session.
pub(super) fn localize_one(
    e: &crate::engine::Engine,
    who: &Identity,
    msg: pb::LocalizeRequest,
) -> Result<pb::LocalizeResponse, ApiError> {
    let q = msg.query.unwrap_or_default();
    if q.map.is_empty() {
        return Err(ApiError::new(Code::InvalidArgument, "query.map: names the map of the session"));
    }
    let map = q.map.clone();
    who.require_map(&map)?;
    if !msg.locals.is_empty() {
        who.require_writer(&map, who.owner().unwrap_or_default(), "locals")?;
    }
    if let (true, Some(keyframe)) = (msg.add, &msg.keyframe) {
        who.require_writer(&map, &keyframe.robot_id, "keyframe.robot_id")?;
    }
    let (own_vision, own_lidar, record_closures) = (q.vision.is_some(), q.lidar.is_some(), q.record_closures);
    let message = LocalizeMessage {
        query: convert::query(q)?,
        own_vision,
        own_lidar,
        record_closures,
        keyframe: msg.keyframe.map(convert::place),
        locals: msg.locals.into_iter().map(convert::place_locals).collect(),
        add: msg.add,
        idempotency_key: msg.idempotency_key,
    };
    let done = e.localize(&map, who.owner(), message)?;
    let resp = done.result.map(convert::query_result_out).unwrap_or_default();
    Ok(pb::LocalizeResponse {
        hits: resp.hits,
        place_id: done.place_id,
        timing: resp.timing,
        plan: resp.plan,
        refused: None,
        closures: done.closures.into_iter().map(convert_closures::closure_out).collect(),
        wanted: Vec::new(),
        for_place: done.place_id,
        replayed: done.replayed,
    })
}
