//! The Localize use case: one message of a robot's `Localize` stream. Its uploads of
//! deferred local features are stored; its keyframe is encoded once if it is an image or
//! a cloud, queried with the keyframe's own defaults (its descriptor, features, stamp,
//! the robot's own recent places excluded), added if asked, and its verified hits are
//! recorded as closures on maps that check them. On a map with a bandwidth budget an
//! added keyframe is queried by its global descriptor only and its hits become the
//! budget's candidates. The adapter converts and authorises; everything else is here.

use super::{Engine, Error, PlaceLocals, Result};
use crate::model::{Closure, ExcludeRecent, Filter, Invalid, Place, Query, QueryResult, Rerank};

/// One message of a `Localize` stream, converted.
pub struct LocalizeMessage {
    /// The query as sent: an empty vector, vision, LiDAR or stamp takes the keyframe's.
    pub query: Query,
    /// The query carried vision or LiDAR features of its own (possibly empty ones).
    pub own_vision: bool,
    pub own_lidar: bool,
    /// The query's own `record_closures`; unset: the map's (`MapSchema::closures`).
    pub record_closures: Option<bool>,
    pub keyframe: Option<Place>,
    /// Deferred local features the robot uploads with this message.
    pub locals: Vec<PlaceLocals>,
    pub add: bool,
    pub idempotency_key: String,
}

/// What a `Localize` message is answered with.
#[derive(Default)]
pub struct Localized {
    /// The keyframe's query; `None` when none ran (an upload alone, a replay).
    pub result: Option<QueryResult>,
    /// The added keyframe's id (0 when not added).
    pub place_id: u64,
    /// The closures its verified hits became, with their states now.
    pub closures: Vec<Closure>,
    /// Stored by an earlier run under the same idempotency key: nothing queried or recorded.
    pub replayed: bool,
}

impl Engine {
    /// One `Localize` message on `map`; `owner` is the robot whose token sent it.
    pub fn localize(&self, map: &str, owner: Option<&str>, msg: LocalizeMessage) -> Result<Localized> {
        let LocalizeMessage {
            mut query,
            own_vision,
            own_lidar,
            record_closures,
            keyframe,
            locals,
            add,
            idempotency_key,
        } = msg;
        if !locals.is_empty() {
            self.upload_locals(map, owner, locals)?;
        }
        let Some(mut keyframe) = keyframe else {
            if query.vector.is_empty() && query.image.is_empty() && query.cloud.is_empty() {
                // An upload alone: acknowledged with neither `wanted` nor `for_place`.
                return Ok(Localized::default());
            }
            return Err(Invalid::new("keyframe", "is required (only an upload of locals may omit it)").into());
        };
        if keyframe.locals_deferred && (!keyframe.vision.is_empty() || !keyframe.lidar.is_empty()) {
            return Err(Invalid::new(
                "keyframe.locals_deferred",
                "a deferred keyframe carries no vision or lidar features (send them when asked)",
            )
            .into());
        }
        let encoded = !keyframe.image.is_empty() || !keyframe.cloud.is_empty();
        let surface = if encoded {
            // Encoded once: the descriptors serve both the query and the add.
            let surface = self.encode_keyframe(map, &mut keyframe)?;
            // Features an encoder made on the server need no upload.
            keyframe.locals_deferred &= keyframe.vision.is_empty() && keyframe.lidar.is_empty();
            surface
        } else {
            None
        };
        let key = if add { idempotency_key } else { String::new() };
        if self.batch_stored(map, &key)? {
            // Stored by an earlier run: the same place again, nothing queried or recorded.
            let place_id = self.add_places_keyed(map, vec![keyframe], &key)?.ids[0];
            return Ok(Localized { place_id, replayed: true, ..Default::default() });
        }
        self.keyframe_defaults(map, &mut query, &keyframe, own_vision, own_lidar)?;
        if encoded
            && query.rerank == Rerank::Ransac
            && query.vision.descriptors.is_empty()
            && query.lidar.descriptors.is_empty()
        {
            // The encoders found nothing to verify with (a sparse or blank scan): the
            // keyframe is still answered and added, by its global descriptor alone.
            query.rerank = Rerank::None;
        }
        let record = record_closures.unwrap_or_else(|| self.map_records_closures(map));
        query.lidar_surface = surface;
        let budgeted = add && self.budget_of(map)?.is_some();
        let template = budgeted.then(|| query.settings());
        if budgeted {
            // Global only now: the budget chooses which of these hits to verify.
            query.rerank = Rerank::None;
        }
        let result = self.query(map, query)?;
        let place_id = if add { self.add_places_keyed(map, vec![keyframe], &key)?.ids[0] } else { 0 };
        if let Some(template) = template {
            self.budget_offer(map, place_id, &result.hits, template, record)?;
        }
        let closures = if place_id != 0 && !budgeted && record {
            self.record_hits(map, place_id, &result.hits, "localize", owner)?
        } else {
            Vec::new()
        };
        Ok(Localized { result: Some(result), place_id, closures, replayed: false })
    }

    /// What a keyframe lends the query it did not set: the descriptor of the first channel
    /// the keyframe fills (or of the query's channel), its features and its stamp, and an
    /// exclusion of the robot's own recent places.
    fn keyframe_defaults(
        &self,
        map: &str,
        q: &mut Query,
        keyframe: &Place,
        own_vision: bool,
        own_lidar: bool,
    ) -> Result<()> {
        if q.vector.is_empty() {
            let info = self.get_map(map)?;
            // Default: the first channel the keyframe fills (a cloud-only keyframe on a map
            // whose first channel is the camera's queries its LiDAR channel).
            let channel = if q.channel.is_empty() {
                let mut names = info.schema.channels.iter().map(|c| &c.name);
                let first = names.clone().find(|n| keyframe.globals.contains_key(*n));
                first.or(names.next()).cloned().unwrap_or_default()
            } else {
                q.channel.clone()
            };
            q.vector = keyframe.globals.get(&channel).cloned().ok_or_else(|| {
                Error::from(Invalid::new(
                    "keyframe.global_descriptors",
                    format!("has no {channel:?} channel to query with"),
                ))
            })?;
            q.channel = channel;
        }
        if !own_vision {
            q.vision = keyframe.vision.clone();
        }
        if !own_lidar {
            q.lidar = keyframe.lidar.clone();
        }
        if q.stamp_ns == 0 {
            q.stamp_ns = keyframe.stamp_ns;
        }
        let filter: &mut Filter = &mut q.filter;
        if filter.exclude_recent.is_none() {
            filter.exclude_recent = Some(ExcludeRecent {
                robot_id: keyframe.robot_id.clone(),
                window_ns: self.config().exclude_recent_window_ns,
            });
        }
        Ok(())
    }
}
