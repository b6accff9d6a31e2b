//! The store's on-disk records (`server/src/store/records.rs`), compiled here from the
//! server's own source: the module is `pub(crate)` there, and the decoders are what the
//! `records` target fuzzes directly (the redb part of the target reaches the same code
//! through the public `RedbStore`).

// Everything `records.rs` names through `super::` (a glob, so the file can name more).
pub use placedb_server::store::*;

#[allow(dead_code)]
#[path = "../../server/src/store/records.rs"]
pub mod records;
