//! Durable state. Everything sled-specific lives in `sled_store.rs` behind the small
//! [`Store`] trait, so the engine never sees the backend (sled 0.34 has open reports of
//! databases that fail to reopen after an abrupt stop; the seam lets us swap it).
//!
//! Every write is one atomic batch (`stage`) made durable by `sync`; the engine
//! acknowledges a client only after both have come back.

mod records;
mod sled_store;

pub use sled_store::SledStore;

use crate::model::{EventKind, MapSchema, Place};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("storage backend: {0}")]
    Backend(String),
    #[error("corrupt record {key} in map {map:?}: {reason}")]
    Corrupt { map: String, key: String, reason: String },
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// A map as stored: the immutable catalog part and the counters.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredMap {
    pub name: String,
    pub schema: MapSchema,
    pub created_ns: i64,
    pub next_id: u64,
    pub last_seq: u64,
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
}

pub trait Store: Send + Sync {
    /// Every map with its counters.
    fn maps(&self) -> Result<Vec<StoredMap>>;
    /// Creates a map; `false` if the name is taken (nothing is changed then).
    fn create_map(&self, map: &StoredMap) -> Result<bool>;
    /// Removes a map and all it holds; `false` if there was none.
    fn delete_map(&self, name: &str) -> Result<bool>;
    /// Calls `f` with every place of the map, without local features, in id order.
    fn for_each_place(&self, map: &str, f: &mut dyn FnMut(Place)) -> Result<()>;
    /// One place; local features are read only when asked for.
    fn get_place(&self, map: &str, id: u64, with_local: bool) -> Result<Option<Place>>;
    /// Applies a change atomically (all of it or none), not yet durably.
    fn stage(&self, map: &str, commit: &Commit<'_>) -> Result<()>;
    /// Makes every staged change durable. Concurrent writers stage under their map's
    /// lock and sync outside it, so one sync can cover several writers' changes.
    fn sync(&self) -> Result<()>;
    /// Applies a change atomically and durably.
    fn commit(&self, map: &str, commit: &Commit<'_>) -> Result<()> {
        self.stage(map, commit)?;
        self.sync()
    }
    /// Log entries with `seq > after_seq`, in seq order, at most `limit`.
    fn events(&self, map: &str, after_seq: u64, limit: usize) -> Result<Vec<Event>>;
    /// Approximate bytes the map occupies on disk (keys plus values).
    fn bytes_on_disk(&self, map: &str) -> Result<u64>;
    /// Registers a robot durably; `false` if it is already registered.
    fn put_robot(&self, map: &str, robot: &StoredRobot) -> Result<bool>;
    fn get_robot(&self, map: &str, robot_id: &str) -> Result<Option<StoredRobot>>;
    fn robots(&self, map: &str) -> Result<Vec<StoredRobot>>;
    /// Revokes a robot durably; `false` if there was none.
    fn delete_robot(&self, map: &str, robot_id: &str) -> Result<bool>;
}
