//! The write path: validate → stage (one atomic batch) → sync (group commit) → index
//! → acknowledge. Memory always shows what the store holds: once a batch is staged it
//! is indexed even if its sync fails (a later sync or a restart keeps it), so seqs are
//! never handed out twice.

use super::batches::Added;
use super::live::LiveMap;
use super::txn::{Changes, WriteTxn};
use super::{now_ns, Engine, Error, Result};
use crate::model::{validate_map_name, EventKind, Invalid, MapInfo, MapSchema, Place, PlaceSelector};
use crate::store::{BatchKey, Event, StoreError, StoredMap};
use std::collections::HashSet;
use std::sync::Arc;

/// Every id is below this, server-assigned ones included, so id arithmetic can never
/// overflow and every id the server hands out is one a client may send back.
const ID_LIMIT: u64 = 1 << 63;

/// A client may name any id below this, and above it only an id below the map's next id
/// (one the server has already reached, e.g. a place it assigned, deleted, added again).
/// So whatever ids robots pick, at least 2^62 ids remain for the server to assign.
const MAX_NEW_CLIENT_ID: u64 = 1 << 62;

/// What an acknowledged delete returns.
#[derive(Clone, Debug, PartialEq)]
pub struct Deleted {
    pub deleted: u64,
    pub last_seq: u64,
}

/// What a published write's places are to the indices.
#[derive(Clone, Copy, PartialEq, Eq)]
pub(super) enum Indexed {
    /// Places new to the map.
    New,
    /// Places indexed before, stored again (their local features arrived).
    Again,
}

impl Engine {
    /// Creates a map. The store call (an fsync) runs without the engine-wide maps lock,
    /// so other maps keep answering; the store itself refuses a name taken meanwhile.
    pub fn create_map(&self, name: &str, mut schema: MapSchema) -> Result<MapInfo> {
        validate_map_name(name, &self.config.limits)?;
        schema.validate(&self.config.limits)?;
        if let Some(c) = &mut schema.closures {
            c.validate("schema.closures")?;
            *c = c.with_defaults();
        }
        if let Some(b) = schema.budget.take() {
            schema.budget = Some(b.with_defaults()?);
        }
        self.check_encoders(&schema)?;
        let exists = || Error::AlreadyExists(format!("map {name:?} already exists"));
        let known = self.catalog().get(name).cloned();
        if let Some(old) = known {
            // On a shared store the name may have been freed by another node a moment
            // ago: the store decides, and a map it no longer holds is dropped here now
            // rather than at the follower's next round.
            if self.store.shared().map_or(Ok(true), |s| s.last_seq(old.at()).map(|l| l.is_some()))? {
                return Err(exists());
            }
            self.forget_map(&old);
        }
        let stored = StoredMap::new(name, schema, now_ns());
        match self.store.create_map(&stored) {
            Ok(true) => {}
            Ok(false) => return Err(exists()),
            Err(e) => {
                // Half a creation may be on disk; take it back so the name stays free
                // and a restart does not bring up a map the client was told failed.
                if let Err(undo) = self.store.delete_map(stored.at()) {
                    tracing::error!(map = name, error = %undo, "could not undo a failed CreateMap");
                }
                return Err(e.into());
            }
        }
        let live = Arc::new(LiveMap::new(stored));
        // The follower may have loaded this very incarnation already: keep its copy.
        let live = match self.catalog_mut().entry(name.to_string()) {
            std::collections::hash_map::Entry::Occupied(e) if e.get().uid == live.uid => e.get().clone(),
            std::collections::hash_map::Entry::Occupied(mut e) => {
                e.insert(live.clone());
                live
            }
            std::collections::hash_map::Entry::Vacant(e) => e.insert(live).clone(),
        };
        Ok(live.info())
    }

    /// Deletes a map. Holds only that map's writer lock across the store call, so other
    /// maps keep answering; queries on this one run until it is gone.
    pub fn delete_map(&self, name: &str) -> Result<()> {
        let live = self.map(name)?;
        let _writer = live.lock_writer();
        if live.read().deleted {
            return Err(Error::NoMap { map: name.to_string() });
        }
        let gone = || self.forget_map(&live);
        let deleted = self.store.delete_map(live.at());
        if let Ok(false) = deleted {
            // Another node deleted this incarnation first (and may have created the name
            // again): nothing of it is left to delete.
            self.forget_map(&live);
            return Err(Error::NoMap { map: name.to_string() });
        }
        if let Err(e) = deleted {
            // The store may have got as far as dropping the catalog entry, after which a
            // restart would not load the map: then it is gone now too, so no write is
            // acknowledged that a restart would lose.
            // `view` only reads; `maps()` would also drop unfinished imports under a running one.
            let still_there = self.store.view(live.at()).map(|v| v.is_some()).unwrap_or(true);
            if !still_there {
                gone();
            }
            return Err(e.into());
        }
        gone();
        Ok(())
    }

    /// Drops a map from this node (deleted here, or gone from a shared store): writers
    /// queued on it give up, and the catalog forgets this incarnation (not a newer one).
    pub(super) fn forget_map(&self, live: &Arc<LiveMap>) {
        live.write().deleted = true;
        let mut maps = self.catalog_mut();
        if maps.get(&live.name).is_some_and(|m| Arc::ptr_eq(m, live)) {
            maps.remove(&live.name);
        }
    }

    /// Adds a batch: every place is checked first, and either all are stored durably and
    /// indexed, or none is.
    pub fn add_places(&self, map: &str, places: Vec<Place>) -> Result<Added> {
        self.add_places_keyed(map, places, "")
    }

    /// [`Engine::add_places`] with an idempotency key (empty: none): a batch already
    /// stored under the key is answered as it was the first time (`batches.rs`).
    pub fn add_places_keyed(&self, map: &str, mut places: Vec<Place>, key: &str) -> Result<Added> {
        self.config.limits.check_batch("places", places.len())?;
        let key = super::batches::check_key(key)?;
        // Of the batch as sent, before encoders, ids and stamps fill it in.
        let keyed = key.map(|k| (k, super::batches::digest(&places)));
        let live = self.map(map)?;
        if places.is_empty() {
            return Err(Invalid::new("places", "the batch is empty").into());
        }
        let costly = places
            .iter()
            .any(|p| !p.image.is_empty() || !p.cloud.is_empty() || !p.vision.is_empty() || !p.lidar.is_empty());
        if let Some((k, digest)) = keyed.as_ref().filter(|_| costly) {
            // Before the encoders run and the features go to object storage: a retry of a
            // batch with images or features costs no inference and no upload (other
            // batches are looked up once, before staging). Looked up under the writer
            // lock, so an original that has staged has also counted its stage for the
            // sync that makes the answer durable.
            let found = {
                let _writer = live.lock_writer();
                self.store.batch(live.at(), k)?
            };
            if let Some(found) = found {
                return self.replay_batch(&live, found, digest);
            }
        }
        let deferred_with = |p: &Place| p.locals_deferred && (!p.vision.is_empty() || !p.lidar.is_empty());
        if let Some(i) = places.iter().position(deferred_with) {
            let why = "a deferred place carries no vision or lidar features (its robot uploads them when asked)";
            return Err(Invalid::new(format!("places[{i}].locals_deferred"), why).into());
        }
        self.encode_places(&live.schema, "places", &mut places)?;
        // Features an encoder made on the server need no upload.
        places.iter_mut().for_each(|p| p.locals_deferred &= p.vision.is_empty() && p.lidar.is_empty());
        for (i, p) in places.iter().enumerate() {
            live.schema.validate_place(&format!("places[{i}]"), p, &self.config.limits)?;
        }
        // Object storage: the features are put (and confirmed) before the writer lock,
        // so other writers never wait for the bucket; the catalog commit below references them.
        self.store.offload(live.at(), &mut places)?;
        let keyed = keyed.as_ref().map(|(k, d)| (*k, d));
        if self.store.shared().is_none() {
            return self.add_batch(&live, map, places, keyed);
        }
        self.retrying(&live, || self.add_batch(&live, map, places.clone(), keyed))
    }

    /// A failed `stage`: refused, except a shared store that lost its connection, where
    /// the commit may have landed before the answer was lost.
    pub(super) fn stage_failed(&self, e: StoreError) -> Error {
        match e {
            StoreError::Unavailable(_) if self.store.shared().is_some() => Error::outcome_unknown(e),
            e => e.into(),
        }
    }

    /// Runs a write again after catching up when another node wrote the map first (a
    /// shared store's `Conflict`): ids and seqs are then chosen afresh, and an explicit id
    /// the other node took is refused as ALREADY_EXISTS.
    pub(super) fn retrying<T>(&self, live: &Arc<LiveMap>, mut write: impl FnMut() -> Result<T>) -> Result<T> {
        const ATTEMPTS: usize = 16;
        for _ in 1..ATTEMPTS {
            match write() {
                Err(Error::Aborted(_)) => self.catch_up_map(live)?,
                done => return done,
            }
        }
        write()
    }

    fn add_batch(
        &self,
        live: &Arc<LiveMap>,
        map: &str,
        mut places: Vec<Place>,
        keyed: Option<(&str, &[u8; 32])>,
    ) -> Result<Added> {
        let mut seen = HashSet::new();
        for (i, p) in places.iter().enumerate() {
            if p.id >= ID_LIMIT {
                return Err(
                    Invalid::new(format!("places[{i}].id"), format!("must be below 2^63 (got {})", p.id)).into()
                );
            }
            if p.id != 0 && !seen.insert(p.id) {
                return Err(
                    Invalid::new(format!("places[{i}].id"), format!("id {} appears twice in the batch", p.id)).into()
                );
            }
        }

        let mut txn = WriteTxn::begin(live)?;
        if let Some((k, digest)) = keyed {
            // Again under the writer lock: a retry racing its original finds it staged.
            if let Some(found) = self.store.batch(live.at(), k)? {
                drop(txn); // the answer's sync runs outside it, like every sync
                return self.replay_batch(live, found, digest);
            }
        }
        {
            let st = live.read();
            if let Some((i, p)) =
                places.iter().enumerate().find(|(_, p)| p.id >= MAX_NEW_CLIENT_ID && p.id >= st.next_id)
            {
                return Err(Invalid::new(
                    format!("places[{i}].id"),
                    format!("must be below 2^62, or an id the server has already assigned in this map (got {})", p.id),
                )
                .into());
            }
            if let Some((i, p)) = places.iter().enumerate().find(|(_, p)| p.id != 0 && st.id_taken(p.id)) {
                return Err(Error::AlreadyExists(format!(
                    "places[{i}].id: place {} already exists in map {map:?}",
                    p.id
                )));
            }
        }
        // Server-assigned ids start above every id the batch names, so they cannot collide.
        let mut next_id = txn.next_id.max(seen.iter().max().map_or(0, |m| m + 1));
        let assigned = places.iter().filter(|p| p.id == 0).count() as u64;
        if assigned > ID_LIMIT.saturating_sub(next_id) {
            // Unreachable in practice (client ids leave 2^62 free), but never wrap or
            // hand out an id a client could not send back.
            return Err(Error::OutOfRange(format!(
                "map {map:?} has no ids left to assign (next id {next_id}); give the places explicit ids"
            )));
        }
        for p in places.iter_mut() {
            // Unstamped: the server's receive time, so the recent-window exclusion treats
            // the place by its real age (CONTRACT.md, "Stamps").
            if p.stamp_ns == 0 {
                p.stamp_ns = txn.time_ns;
            }
            if p.id == 0 {
                p.id = next_id;
                next_id += 1;
            } else {
                next_id = next_id.max(p.id + 1);
            }
            p.seq = txn.event(EventKind::Added, p.id, p.robot_id.clone());
        }
        txn.next_id = next_id;
        let batch = keyed.map(|(key, digest)| BatchKey {
            key: key.to_string(),
            digest: *digest,
            ids: places.iter().map(|p| p.id).collect(),
            last_seq: txn.seq,
            time_ns: txn.time_ns,
        });
        txn.stage(self, Changes { adds: &places, batches: batch.as_slice(), ..Default::default() })?;
        {
            let mut st = live.write();
            st.next_id = txn.next_id;
            st.last_seq = txn.seq;
            st.reserved.extend(places.iter().map(|p| (p.id, p.seq)));
            st.unindexed.extend(places.iter().map(|p| p.seq));
        }
        let (events, seq) = txn.release();
        self.publish_staged(live, &places, seq, events, Indexed::New)?;
        Ok(Added { ids: places.iter().map(|p| p.id).collect(), last_seq: seq })
    }

    /// After a stage of `places` (up to `seq`) and with the writer lock released: sync
    /// (outside the lock, so concurrent writers share syncs: group commit), then index
    /// (`Indexed::Again`: the ids were indexed before), publish and trim. Events may reach the
    /// channel out of seq order here; `Watch` fills gaps from the log.
    pub(super) fn publish_staged(
        &self,
        live: &Arc<LiveMap>,
        places: &[Place],
        seq: u64,
        events: Vec<Event>,
        indexed: Indexed,
    ) -> Result<()> {
        let synced = self.store.sync();
        {
            // Index even when the sync failed: the batch is staged whole in the store.
            // The client gets the error and a retry with the same ids gets ALREADY_EXISTS.
            let mut st = live.write();
            for p in places {
                st.unindexed.remove(&p.seq);
                // Still ours unless another node deleted (or re-added) the id after our
                // stage and the follower applied that first: then it is not ours to index.
                if st.reserved.get(&p.id) == Some(&p.seq) {
                    st.reserved.remove(&p.id);
                    if indexed == Indexed::Again {
                        st.unindex_place(p.id);
                    }
                    st.index_place(&live.schema, p);
                }
            }
            if synced.is_ok() {
                // A sync covers everything staged before it, so every seq up to ours is
                // durable (and up to what the follower applied meanwhile).
                let upto = seq.max(st.applied_seq);
                st.raise_durable(upto);
            }
        }
        live.note_applied();
        live.upkeep(self.pools.threads());
        synced.map_err(Error::outcome_unknown)?;
        events.into_iter().for_each(|e| drop(live.events.send(e)));
        self.trim_if_over(live);
        Ok(())
    }

    /// Deletes the ids that exist (unknown ids are ignored: deleting is idempotent).
    /// With `owner`, every existing id must belong to that robot, or nothing is deleted.
    pub fn delete_places(&self, map: &str, ids: &[u64], owner: Option<&str>) -> Result<Deleted> {
        self.config.limits.check_delete("ids", ids.len())?;
        let live = self.map(map)?;
        self.retrying(&live, || self.delete_ids(&live, ids, owner))
    }

    fn delete_ids(&self, live: &Arc<LiveMap>, ids: &[u64], owner: Option<&str>) -> Result<Deleted> {
        let writer = live.lock_writer();
        let existing = {
            let st = live.read();
            let mut seen = HashSet::new();
            let existing: Vec<(u64, String)> = ids
                .iter()
                .filter(|id| seen.insert(**id))
                .filter_map(|id| match st.places.get(id) {
                    Some(m) => Some((*id, m.robot_id.to_string())),
                    // Whose a quarantined record was is unknown: only an admin removes it.
                    None if st.quarantined.contains(id) && owner.is_none() => Some((*id, String::new())),
                    None => None,
                })
                .collect();
            existing
        };
        if let Some(owner) = owner {
            if let Some((id, robot)) = existing.iter().find(|(_, r)| r != owner) {
                return Err(Error::PermissionDenied(format!(
                    "ids: place {id} belongs to robot {robot:?}; robot {owner:?} may delete only its own places"
                )));
            }
        }
        self.delete_locked(live, writer, existing)
    }

    /// Deletes every place the selector matches (at least one condition is required).
    pub fn delete_where(&self, map: &str, sel: &PlaceSelector) -> Result<Deleted> {
        if sel.is_empty() {
            return Err(Invalid::new(
                "query",
                "a bulk delete needs at least one of robot, session, stamp_min_ns, stamp_max_ns (use DELETE /v1/maps/{map} to drop the whole map)",
            )
            .into());
        }
        let live = self.map(map)?;
        self.retrying(&live, || self.delete_selected(&live, sel))
    }

    fn delete_selected(&self, live: &Arc<LiveMap>, sel: &PlaceSelector) -> Result<Deleted> {
        let writer = live.lock_writer();
        let existing = {
            let st = live.read();
            let mut v: Vec<(u64, String)> = st
                .places
                .iter()
                .filter(|(_, m)| sel.matches(&m.robot_id, &m.session_id, m.stamp_ns))
                .map(|(id, m)| (*id, m.robot_id.to_string()))
                .collect();
            v.sort_unstable();
            v
        };
        self.delete_locked(live, writer, existing)
    }

    /// The shared tail of both deletes: stage under the writer lock, sync outside it.
    fn delete_locked(
        &self,
        live: &Arc<LiveMap>,
        writer: std::sync::MutexGuard<'_, ()>,
        existing: Vec<(u64, String)>,
    ) -> Result<Deleted> {
        let mut txn = WriteTxn::under(live, writer)?;
        if existing.is_empty() {
            return Ok(Deleted { deleted: 0, last_seq: txn.seq });
        }
        for (id, robot) in &existing {
            txn.event(EventKind::Deleted, *id, robot.clone());
        }
        let ids: Vec<u64> = existing.iter().map(|(id, _)| *id).collect();
        // The closures of deleted places are revoked in the same commit.
        let revoked = self.revoke_for(&mut txn, &ids);
        txn.stage(self, Changes { deletes: &ids, closures: &revoked, ..Default::default() })?;
        self.revoked(live, &revoked);
        {
            // Staged is what the store holds from now on, synced or not.
            let mut st = live.write();
            ids.iter().for_each(|id| {
                st.unindex_place(*id);
                // A write of the same id still syncing (features stored again) must not
                // index it after this delete, as for a followed delete.
                st.reserved.remove(id);
            });
            st.last_seq = txn.seq;
        }
        let (events, seq) = txn.release();
        live.upkeep(self.pools.threads());
        self.finish_write(live, seq, events)?;
        Ok(Deleted { deleted: ids.len() as u64, last_seq: seq })
    }
}
