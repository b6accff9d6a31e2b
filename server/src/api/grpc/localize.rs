//! One message of a `Localize` stream: its uploads of deferred local features stored,
//! then its keyframe encoded once if it is an image or a cloud, queried with the
//! keyframe's own defaults, added if asked, its verified hits recorded as closures on
//! maps that check them. On a map with a bandwidth budget an added keyframe is queried
//! by its global descriptor only and its hits become the budget's candidates.

use super::super::{convert, ApiError, Code};
use crate::auth::Identity;
use placedb_proto::v1 as pb;

/// One keyframe of a `Localize` session: query (own recent places excluded by
/// default), then add it if asked.
pub(super) fn localize_one(
    e: &crate::engine::Engine,
    who: &Identity,
    msg: pb::LocalizeRequest,
) -> Result<pb::LocalizeResponse, ApiError> {
    let mut q = msg.query.unwrap_or_default();
    if q.map.is_empty() {
        return Err(ApiError::new(Code::InvalidArgument, "query.map: names the map of the session"));
    }
    let map = q.map.clone();
    who.require_map(&map)?;
    if !msg.locals.is_empty() {
        who.require_writer(&map, who.owner().unwrap_or_default(), "locals")?;
        e.upload_locals(&map, who.owner(), msg.locals.into_iter().map(convert::place_locals).collect())?;
    }
    let Some(mut keyframe) = msg.keyframe else {
        if q.global_descriptor.is_empty() && q.image.is_empty() && q.cloud.is_none() {
            // An upload alone: acknowledged with neither `wanted` nor `for_place`.
            return Ok(pb::LocalizeResponse::default());
        }
        return Err(ApiError::new(
            Code::InvalidArgument,
            "keyframe: is required (only an upload of locals may omit it)",
        ));
    };
    if msg.add {
        who.require_writer(&map, &keyframe.robot_id, "keyframe.robot_id")?;
    }
    if keyframe.locals_deferred && (keyframe.vision.is_some() || keyframe.lidar.is_some()) {
        return Err(ApiError::new(
            Code::InvalidArgument,
            "keyframe.locals_deferred: a deferred keyframe carries no vision or lidar features (send them when asked)",
        ));
    }
    let mut surface = None;
    let encoded = !keyframe.image.is_empty() || keyframe.cloud.is_some();
    if encoded {
        // Encoded once: the descriptors serve both the query and the add.
        let mut kf = convert::place(keyframe);
        surface = e.encode_keyframe(&map, &mut kf)?;
        // Features an encoder made on the server need no upload.
        kf.locals_deferred &= kf.vision.is_empty() && kf.lidar.is_empty();
        keyframe = convert::place_out(kf);
    }
    let key = if msg.add { msg.idempotency_key } else { String::new() };
    if e.batch_stored(&map, &key)? {
        // Stored by an earlier run: the same place again, nothing queried or recorded.
        let place_id = e.add_places_keyed(&map, vec![convert::place(keyframe)], &key)?.ids[0];
        return Ok(pb::LocalizeResponse { place_id, for_place: place_id, replayed: true, ..Default::default() });
    }
    if q.global_descriptor.is_empty() {
        let info = e.get_map(&map)?;
        // Default: the first channel the keyframe fills (a cloud-only keyframe on a map
        // whose first channel is the camera's queries its LiDAR channel).
        let channel = if q.channel.is_empty() {
            let mut names = info.schema.channels.iter().map(|c| &c.name);
            let first = names.clone().find(|n| keyframe.global_descriptors.contains_key(*n));
            first.or(names.next()).cloned().unwrap_or_default()
        } else {
            q.channel.clone()
        };
        q.channel = channel.clone();
        q.global_descriptor = keyframe.global_descriptors.get(&channel).map(|v| v.values.clone()).ok_or_else(|| {
            ApiError::new(
                Code::InvalidArgument,
                format!("keyframe.global_descriptors: has no {channel:?} channel to query with"),
            )
        })?;
    }
    if q.vision.is_none() {
        q.vision = keyframe.vision.clone();
    }
    if q.lidar.is_none() {
        q.lidar = keyframe.lidar.clone();
    }
    if q.stamp_ns == 0 {
        q.stamp_ns = keyframe.stamp_ns;
    }
    let featureless = |f: &Option<pb::LocalFeatures>| f.as_ref().is_none_or(|f| f.descriptors.is_empty());
    if encoded && q.rerank == pb::Rerank::Ransac as i32 && featureless(&q.vision) && featureless(&q.lidar) {
        // The encoders found nothing to verify with (a sparse or blank scan): the
        // keyframe is still answered and added, by its global descriptor alone.
        q.rerank = pb::Rerank::None as i32;
    }
    let filter = q.filter.get_or_insert_with(Default::default);
    if filter.exclude_recent.is_none() {
        filter.exclude_recent = Some(pb::ExcludeRecent {
            robot_id: keyframe.robot_id.clone(),
            window_ns: e.config().exclude_recent_window_ns,
        });
    }
    let record = q.record_closures.unwrap_or_else(|| e.map_records_closures(&map));
    let mut query = convert::query(q)?;
    query.lidar_surface = surface;
    let budgeted = msg.add && e.budget_of(&map)?.is_some();
    let template = budgeted.then(|| query.settings());
    if budgeted {
        // Global only now: the budget chooses which of these hits to verify.
        query.rerank = crate::model::Rerank::None;
    }
    let result = e.query(&map, query)?;
    let place_id = if msg.add { e.add_places_keyed(&map, vec![convert::place(keyframe)], &key)?.ids[0] } else { 0 };
    if let Some(template) = template {
        e.budget_offer(&map, place_id, &result.hits, template, record)?;
    }
    let closures = if place_id != 0 && !budgeted && record {
        let owner = who.owner();
        e.record_hits(&map, place_id, &result.hits, "localize", owner)?
    } else {
        Vec::new()
    };
    let resp = convert::query_result_out(result);
    let closures = closures.into_iter().map(super::super::convert_closures::closure_out).collect();
    Ok(pb::LocalizeResponse {
        hits: resp.hits,
        place_id,
        timing: resp.timing,
        plan: resp.plan,
        refused: None,
        closures,
        wanted: Vec::new(),
        for_place: place_id,
        replayed: false,
    })
}
