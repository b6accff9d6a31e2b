//! The budget's writes and verifications: deferred local features stored when their
//! robot uploads them (the place stored again, at a new seq, with its features), and a
//! chosen pair verified with its keyframe's query once both ends have features.

use super::budget_wins::Cand;
use super::live::LiveMap;
use super::txn::{Changes, WriteTxn};
use super::{rerank, Engine, Error, Result, Stop};
use crate::model::{EventKind, Hit, Invalid, LocalFeatures, Place, Rerank};
use std::sync::Arc;

/// One upload: a place's local features.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlaceLocals {
    pub place_id: u64,
    pub vision: LocalFeatures,
    pub lidar: LocalFeatures,
}

fn floats(f: &LocalFeatures) -> usize {
    f.keypoints.len() + f.descriptors.len() + f.scores.len() + f.superfeatures.len()
}

impl Engine {
    /// Stores uploaded local features of deferred places: all are checked first (the
    /// place belongs to `owner` when set, the features fit the schema), then stored
    /// together, then the chosen pairs they complete are verified. A place that already
    /// has its features (a resend after a reconnect, or an upload through another node)
    /// or is no longer in the map (deleted meanwhile) is acknowledged and left as it is.
    pub fn upload_locals(&self, map: &str, owner: Option<&str>, locals: Vec<PlaceLocals>) -> Result<Vec<u64>> {
        self.config.limits.check_batch("locals", locals.len())?;
        let live = self.map(map)?;
        let mut updates = Vec::new();
        let mut settled = Vec::new();
        let mut bytes = 0u64;
        for (i, l) in locals.into_iter().enumerate() {
            let field = format!("locals[{i}]");
            let Some(mut place) = self.store.get_place(live.at(), l.place_id, false)? else {
                settled.push(l.place_id);
                continue;
            };
            if let Some(o) = owner.filter(|o| *o != place.robot_id) {
                return Err(Error::PermissionDenied(format!(
                    "{field}.place_id: place {} belongs to robot {:?}; this token uploads only robot {o:?}'s features",
                    l.place_id, place.robot_id
                )));
            }
            if l.vision.is_empty() && l.lidar.is_empty() {
                return Err(Invalid::new(field, "carries no vision or lidar features").into());
            }
            if !place.locals_deferred || updates.iter().any(|p: &Place| p.id == place.id) {
                settled.push(place.id);
                continue;
            }
            bytes += 4 * (floats(&l.vision) + floats(&l.lidar)) as u64;
            place.vision = l.vision;
            place.lidar = l.lidar;
            place.locals_deferred = false;
            live.schema.validate_place(&field, &place, &self.config.limits)?;
            updates.push(place);
        }
        let ids: Vec<u64> = updates.iter().map(|p| p.id).collect();
        if !updates.is_empty() {
            self.retrying(&live, || self.store_again(&live, updates.clone()))?;
        }
        // The pairs waiting on any of them can go on (or, for a place gone, be dropped).
        self.budget_arrived(&live, &[ids.as_slice(), &settled].concat(), ids.len(), bytes);
        Ok(ids)
    }

    /// Stores existing places again (same ids, new seqs, one `Added` event each): a
    /// place's features are part of its record, and every store replaces a record
    /// written under the same id.
    fn store_again(&self, live: &Arc<LiveMap>, mut places: Vec<Place>) -> Result<()> {
        let changed = |id: u64| {
            Error::FailedPrecondition(format!(
                "locals: place {id} changed while its features were stored; send them again"
            ))
        };
        let mut txn = match WriteTxn::begin(live) {
            Err(Error::NoMap { .. }) if !places.is_empty() => return Err(changed(places[0].id)),
            txn => txn?,
        };
        {
            let st = live.read();
            // The record read before is still the place's (not deleted, or added again).
            if let Some(p) = places.iter().find(|p| st.places.get(&p.id).map(|m| m.seq) != Some(p.seq)) {
                return Err(changed(p.id));
            }
        }
        for p in places.iter_mut() {
            p.seq = txn.event(EventKind::Added, p.id, p.robot_id.clone());
        }
        txn.stage(self, Changes { adds: &places, ..Default::default() })?;
        {
            let mut st = live.write();
            st.last_seq = txn.seq;
            st.reserved.extend(places.iter().map(|p| (p.id, p.seq)));
            st.unindexed.extend(places.iter().map(|p| p.seq));
        }
        let (events, seq) = txn.release();
        self.publish_staged(live, &places, seq, events, super::writes::Indexed::Again)?;
        Ok(())
    }

    /// Verifies chosen pairs whose ends have features; a pair one of whose places was
    /// deleted meanwhile is dropped. A failure (a store error) is logged and ends only
    /// that pair: the upload or the period that completed it has succeeded.
    pub(super) fn verify_ready(&self, live: &Arc<LiveMap>, ready: Vec<Cand>) {
        for c in ready {
            let hits = match self.verify_pair(live, &c) {
                Ok(Some(hits)) => hits,
                Ok(None) => {
                    super::budget::book(live).forget(&c);
                    continue;
                }
                Err(e) => {
                    tracing::warn!(map = live.name, from = c.q, to = c.h, error = %e, "budget: a chosen pair could not be verified");
                    super::budget::book(live).forget(&c);
                    continue;
                }
            };
            let closures = if c.record && hits.first().is_some_and(|h| h.is_match) {
                self.record_hits(&live.name, c.q, &hits, "budget", None).unwrap_or_else(|e| {
                    tracing::warn!(map = live.name, from = c.q, error = %e, "budget: a verified pair's closure was not recorded");
                    Vec::new()
                })
            } else {
                Vec::new()
            };
            super::budget::book(live).outcome(&c, hits, closures);
        }
    }

    fn verify_pair(&self, live: &Arc<LiveMap>, c: &Cand) -> Result<Option<Vec<Hit>>> {
        let Some(q_place) = self.store.get_place(live.at(), c.q, true)? else { return Ok(None) };
        let Some(hit) = live.read().places.get(&c.h).map(|m| m.hit(c.h, c.distance)) else { return Ok(None) };
        let mut query = (*c.template).clone();
        let Some(v) = q_place.globals.get(&query.channel) else { return Ok(None) };
        query.vector = v.clone();
        query.vision = q_place.vision;
        query.lidar = q_place.lidar;
        query.k = 1;
        query.candidates = 1;
        query.filter = Default::default();
        if query.rerank == Rerank::None {
            query.rerank = Rerank::Ransac;
        }
        let q = query.resolve(&live.schema, &self.config.limits)?;
        let stop = Stop { deadline: Some(std::time::Instant::now() + self.config.query_timeout), cancelled: None };
        let hits = rerank::rerank(self, live.at(), &live.schema, &q, vec![hit], &stop)?;
        Ok(Some(hits))
    }
}
