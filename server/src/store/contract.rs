//! The contract every backend keeps: the [`Store`] trait, its errors, and what crosses it
//! (maps by incarnation, places, robots, the event log, commits, batch keys, views).

use crate::model::{EventKind, MapSchema, Place};

#[derive(Clone, Debug, thiserror::Error)]
pub enum StoreError {
    #[error("storage backend: {0}")]
    Backend(String),
    #[error("corrupt record {key} in map {map:?}: {reason}")]
    Corrupt { map: String, key: String, reason: String },
    /// The database cannot be reached now (a shared store restarting): retry later.
    #[error("storage unreachable: {0}")]
    Unavailable(String),
    /// Another node wrote the map first (a shared store): catch up and try again.
    #[error("map {0:?} was changed by another node")]
    Conflict(String),
    /// The map is not in the store (another node deleted it, on a shared store).
    #[error("map {0:?} does not exist")]
    NoMap(String),
    /// The storage refuses the write (object storage: permission, quota); the message
    /// names the bucket.
    #[error("{0}")]
    Refused(String),
}

/// Object-storage counters for `/metrics` (`--objects`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ObjectStats {
    pub put_bytes: u64,
    pub got_bytes: u64,
    pub cache_bytes: u64,
    pub cache_hits: u64,
    pub cache_misses: u64,
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// One incarnation of a map, as every per-map [`Store`] call names it: a map deleted and
/// created again under the same name is another incarnation, so a node (or a thread)
/// that still holds the old one cannot read or write the new one by mistake. A call
/// naming an incarnation that is gone answers `NoMap` (writes) or nothing (reads).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct MapRef<'a> {
    pub name: &'a str,
    pub uid: u64,
}

/// A map as stored: the immutable catalog part and the counters.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredMap {
    pub name: String,
    pub schema: MapSchema,
    pub created_ns: i64,
    /// The incarnation (`MapInfo.uid`).
    pub uid: u64,
    pub next_id: u64,
    pub last_seq: u64,
    /// Oldest seq still in the event log (`last_seq + 1` when the log is empty).
    pub first_seq: u64,
    /// Being imported from a snapshot: invisible until `finish_import`, and dropped at
    /// start-up if the import never finished.
    pub importing: bool,
    /// Changes whenever a robot of the map is registered or revoked, so that a node
    /// following others re-checks its open robot streams (0 where nobody follows).
    pub robots_gen: u64,
}

impl StoredMap {
    pub fn at(&self) -> MapRef<'_> {
        MapRef { name: &self.name, uid: self.uid }
    }

    /// A new, empty map.
    pub fn new(name: &str, schema: MapSchema, created_ns: i64) -> Self {
        StoredMap {
            name: name.to_string(),
            schema,
            created_ns,
            uid: new_uid(),
            next_id: 1,
            last_seq: 0,
            first_seq: 1,
            importing: false,
            robots_gen: 0,
        }
    }
}

/// A fresh, non-zero map incarnation id.
/// Seqs (and the ids the server assigns) stay below this: a stored or imported map at or
/// past it is refused, since no write could follow without overflowing.
pub const MAX_COUNTER: u64 = 1 << 62;

pub fn new_uid() -> u64 {
    rand::random::<u64>() | 1
}

/// A robot registered on a map.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredRobot {
    pub robot_id: String,
    pub secret_hash: [u8; 32],
    pub created_ns: i64,
}

/// One entry of a map's change log.
#[derive(Clone, Debug, PartialEq)]
pub struct Event {
    pub seq: u64,
    pub kind: EventKind,
    pub place_id: u64,
    pub robot_id: String,
    /// Server time of the change, for age-based log retention (0: unknown, older data).
    pub time_ns: i64,
    /// [`EventKind::Closure`]: the closure as of this change (`place_id` is its id).
    pub closure: Option<Box<crate::model::Closure>>,
}

/// A consistent read of one map, for snapshots: everything it returns is as of one
/// moment, whatever writes happen meanwhile (where [`Store::consistent_views`] holds).
pub trait MapView: Send {
    fn map(&self) -> &StoredMap;
    fn robots(&self) -> Result<Vec<StoredRobot>>;
    /// Every place, in id order; local features only when asked for.
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()>;
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>>;
    /// Every idempotency key of the map.
    fn batches(&self) -> Result<Vec<BatchKey>>;
    /// Every closure of the map, in id order.
    fn closures(&self) -> Result<Vec<crate::model::Closure>>;
}

/// One atomic change to a map: places to add (ids and seqs already assigned), ids to
/// delete, the log entries describing both, and the counters afterwards.
#[derive(Debug)]
pub struct Commit<'a> {
    pub adds: &'a [Place],
    pub deletes: &'a [u64],
    pub events: &'a [Event],
    pub next_id: u64,
    pub last_seq: u64,
    /// Idempotency keys stored in the same transaction: the one an AddPlaces came with,
    /// or those of an imported snapshot.
    pub batches: &'a [BatchKey],
    /// Closures to write (each replaces any stored under its id).
    pub closures: &'a [crate::model::Closure],
}

/// An AddPlaces batch sent with an idempotency key: what a retry with that key gets
/// back, and a digest of the batch as sent, so another batch under the key is refused.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchKey {
    pub key: String,
    pub digest: [u8; 32],
    pub ids: Vec<u64>,
    pub last_seq: u64,
    /// Server time of the batch, for retention.
    pub time_ns: i64,
}

impl BatchKey {
    /// digest, last_seq, time_ns, then the ids (little-endian); the key is the record's key.
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(48 + 8 * self.ids.len());
        out.extend_from_slice(&self.digest);
        out.extend_from_slice(&self.last_seq.to_le_bytes());
        out.extend_from_slice(&self.time_ns.to_le_bytes());
        self.ids.iter().for_each(|id| out.extend_from_slice(&id.to_le_bytes()));
        out
    }

    pub fn decode(map: &str, key: &str, b: &[u8]) -> Result<BatchKey> {
        let bad = || StoreError::Corrupt {
            map: map.to_string(),
            key: format!("batch key {key:?}"),
            reason: format!("{} bytes, not 48 + 8 per id", b.len()),
        };
        if b.len() < 48 || !(b.len() - 48).is_multiple_of(8) {
            return Err(bad());
        }
        let word = |i: usize| <[u8; 8]>::try_from(&b[i..i + 8]).map_err(|_| bad());
        Ok(BatchKey {
            key: key.to_string(),
            digest: b[..32].try_into().map_err(|_| bad())?,
            last_seq: u64::from_le_bytes(word(32)?),
            time_ns: i64::from_le_bytes(word(40)?),
            ids: (48..b.len()).step_by(8).map(|i| word(i).map(u64::from_le_bytes)).collect::<Result<_>>()?,
        })
    }
}

/// Which batch keys retention drops: those older than `older_than_ns` that are not
/// among the newest `keep` (by time, then key). `keys` is every (time_ns, key) of a map.
pub fn batch_keys_to_drop(mut keys: Vec<(i64, String)>, older_than_ns: i64, keep: usize) -> Vec<String> {
    if keys.len() <= keep {
        return Vec::new();
    }
    keys.sort_unstable();
    let excess = keys.len() - keep;
    keys.into_iter().take(excess).filter(|(t, _)| *t < older_than_ns).map(|(_, k)| k).collect()
}

pub trait Store: Send + Sync {
    /// Every map with its counters (maps still importing are not listed).
    fn maps(&self) -> Result<Vec<StoredMap>>;
    /// Creates a map durably; `false` if the name is taken (nothing is changed then).
    fn create_map(&self, map: &StoredMap) -> Result<bool>;
    /// Makes a map created with `importing` visible, durably.
    fn finish_import(&self, map: MapRef<'_>) -> Result<()>;
    /// Removes a map and all it holds; `false` if that incarnation is not there.
    fn delete_map(&self, map: MapRef<'_>) -> Result<bool>;
    /// Calls `f` with every place of the map (without local features, in id order): its
    /// id and the place, or why its record does not decode. Start-up decides what a
    /// corrupt record means (refuse, or quarantine it); other errors end the walk.
    fn for_each_place(&self, map: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()>;
    /// One place; local features are read only when asked for.
    fn get_place(&self, map: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>>;
    /// Several places, one result per id in order: re-ranking's read of its candidates.
    /// Called on a query pool (the default reads them in parallel there); object storage
    /// fetches the features of all of them concurrently.
    fn get_places(&self, map: MapRef<'_>, ids: &[u64], with_local: bool) -> Vec<Result<Option<Place>>> {
        use rayon::prelude::*;
        ids.par_iter().map(|&id| self.get_place(map, id, with_local)).collect()
    }
    /// Moves the local features of a batch about to be staged out of its places, before
    /// the writer lock is taken (object storage puts them and leaves a reference; other
    /// stores keep them inline and do nothing). `stage` takes places either way.
    fn offload(&self, _map: MapRef<'_>, _places: &mut [Place]) -> Result<()> {
        Ok(())
    }
    /// Housekeeping: deletes what no committed change references any more (object
    /// storage's orphaned segments); returns how many.
    fn collect_garbage(&self) -> Result<usize> {
        Ok(0)
    }
    /// Whether every service the store needs answers now (readiness).
    fn reachable(&self) -> bool {
        true
    }
    /// Object-storage counters; `None` without object storage.
    fn object_stats(&self) -> Option<ObjectStats> {
        None
    }
    /// The places stored with a seq in `(after_seq, upto_seq]` (without local features),
    /// in one read where the backend can: a node catching up reads the places of a page
    /// of the log at once (a place added in that page and not replaced since).
    fn places_between(&self, map: MapRef<'_>, after_seq: u64, upto_seq: u64) -> Result<Vec<Place>> {
        let mut out = Vec::new();
        for e in self.events(map, after_seq, (upto_seq - after_seq) as usize)? {
            if let Some(p) = self.get_place(map, e.place_id, false)?.filter(|p| p.seq == e.seq) {
                out.push(p);
            }
        }
        Ok(out)
    }
    /// Applies a change atomically (all of it or none), not yet durably.
    fn stage(&self, map: MapRef<'_>, commit: &Commit<'_>) -> Result<()>;
    /// Makes every staged change durable. Concurrent writers stage under their map's
    /// lock and sync outside it, so one sync can cover several writers' changes.
    fn sync(&self) -> Result<()>;
    /// Applies a change atomically and durably.
    fn commit(&self, map: MapRef<'_>, commit: &Commit<'_>) -> Result<()> {
        self.stage(map, commit)?;
        self.sync()
    }
    /// Log entries with `seq > after_seq`, in seq order, at most `limit`.
    fn events(&self, map: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>>;
    /// Drops the oldest events while `seq < below_seq` or (known) `time_ns < older_than_ns`,
    /// durably; returns the oldest seq kept (`last_seq + 1` if none is).
    fn trim_events(&self, map: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64>;
    /// The batch stored under an idempotency key, staged or durable.
    fn batch(&self, map: MapRef<'_>, key: &str) -> Result<Option<BatchKey>>;
    /// Every closure of the map, in id order.
    fn closures(&self, map: MapRef<'_>) -> Result<Vec<crate::model::Closure>>;
    /// Drops the batch keys [`batch_keys_to_drop`] names, durably; returns how many.
    fn trim_batches(&self, map: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize>;
    /// Approximate bytes the map occupies on disk (keys plus values).
    fn bytes_on_disk(&self, map: MapRef<'_>) -> Result<u64>;
    /// A read of the map as of now; `None` if there is no such map.
    fn view(&self, map: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>>;
    /// Whether a [`MapView`] is isolated from later writes (otherwise the caller must
    /// hold writers off while it reads).
    fn consistent_views(&self) -> bool;
    /// Registers a robot durably; `false` if it is already registered.
    fn put_robot(&self, map: MapRef<'_>, robot: &StoredRobot) -> Result<bool>;
    fn get_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>>;
    fn robots(&self, map: MapRef<'_>) -> Result<Vec<StoredRobot>>;
    /// Revokes a robot durably; `false` if there was none.
    fn delete_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<bool>;
    /// The shared capability of a store other processes write too (several nodes on one
    /// PostgreSQL): the engine then follows their changes, and `stage` answers
    /// `Conflict` when the map's log moved on since this node last looked. `None` for a
    /// store one process owns.
    fn shared(&self) -> Option<&dyn SharedStore> {
        None
    }
}

/// What a node following others needs of a shared store, beyond [`Store`].
pub trait SharedStore: Send + Sync {
    /// Every visible map with its counters (unlike `maps`, it never drops an unfinished
    /// import: another node may be running it).
    fn heads(&self) -> Result<Vec<StoredMap>>;
    /// The stored last seq of that incarnation (`None`: it is gone), read without
    /// locking it: a `min_seq` reader asks whether a write exists before waiting for it,
    /// and a follower whether a map it holds is still there.
    fn last_seq(&self, map: MapRef<'_>) -> Result<Option<u64>> {
        Ok(self.heads()?.into_iter().find(|m| m.at() == map).map(|m| m.last_seq))
    }
    /// Returns when another node may have changed something, or after `timeout`.
    fn wait_for_change(&self, timeout: std::time::Duration);
}
