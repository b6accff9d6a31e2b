//! The redb backend's tables: the two shared ones and each map's own, by name.

use crate::store::{Result, StoreError};
use prost::Message;
use redb::TableDefinition;

pub(super) const CATALOG: TableDefinition<&str, &[u8]> = TableDefinition::new("catalog");
pub(super) const HEADERS: TableDefinition<&str, &[u8]> = TableDefinition::new("headers");

/// Bytes of a local-feature chunk: a 16 KiB leaf (a power-of-two run of four pages)
/// minus redb's ~84 B of leaf overhead. Measured on 3 000 × 184 KB records: 1.03 ×
/// the payload allocated, against 1.43 × for whole values and 1.07 × for 64 KiB chunks;
/// chunks under 8 KiB are as tight but twice the entries and slower.
pub(crate) const LOCAL_CHUNK: usize = 16_300;

type Places<'a> = TableDefinition<'a, u64, &'static [u8]>;
type Locals<'a> = TableDefinition<'a, (u64, u32), &'static [u8]>;
type Robots<'a> = TableDefinition<'a, &'static str, &'static [u8]>;

/// The names of one map's tables.
pub(super) struct Names {
    places: String,
    local: String,
    events: String,
    robots: String,
    batches: String,
    closures: String,
}

impl Names {
    pub(super) fn of(map: &str) -> Self {
        Names {
            places: format!("places/{map}"),
            local: format!("local/{map}"),
            events: format!("events/{map}"),
            robots: format!("robots/{map}"),
            batches: format!("batches/{map}"),
            closures: format!("closures/{map}"),
        }
    }
    pub(super) fn places(&self) -> Places<'_> {
        TableDefinition::new(&self.places)
    }
    pub(super) fn local(&self) -> Locals<'_> {
        TableDefinition::new(&self.local)
    }
    pub(super) fn events(&self) -> Places<'_> {
        TableDefinition::new(&self.events)
    }
    pub(super) fn robots(&self) -> Robots<'_> {
        TableDefinition::new(&self.robots)
    }
    /// Idempotency key → [`BatchKey::encode`]; missing in data directories of older versions.
    pub(super) fn batches(&self) -> Robots<'_> {
        TableDefinition::new(&self.batches)
    }
    /// Closure id → `ClosureRecord`; missing in data directories of older versions.
    pub(super) fn closures(&self) -> Places<'_> {
        TableDefinition::new(&self.closures)
    }
}

/// A redb error as the store reports it.
pub(super) fn be(e: impl std::fmt::Display) -> StoreError {
    StoreError::Backend(e.to_string())
}

/// A record that does not decode: which map, which key, why.
pub(super) fn corrupt(map: &str, key: impl std::fmt::Display, reason: impl std::fmt::Display) -> StoreError {
    StoreError::Corrupt { map: map.to_string(), key: key.to_string(), reason: reason.to_string() }
}

pub(super) fn decode<M: Message + Default>(map: &str, key: impl std::fmt::Display, bytes: &[u8]) -> Result<M> {
    M::decode(bytes).map_err(|e| corrupt(map, key, e))
}
