//! The store's on-disk records (`server/src/store/records.rs`), compiled here from the
//! server's own source: the module is `pub(crate)` there, and the decoders are what the
//! `records` target fuzzes directly (the redb part of the target reaches the same code
//! through the public `RedbStore`).

pub use placedb_server::store::{Event, StoredMap, StoredRobot};

#[allow(dead_code)]
#[path = "../../server/src/store/records.rs"]
pub mod records;
