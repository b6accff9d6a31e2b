//! The store's on-disk records (`server/src/store/records.rs`), which the `records`
//! target fuzzes directly (the redb part of the target reaches the same code through the
//! public `RedbStore`).

pub use placedb_server::store::records;
