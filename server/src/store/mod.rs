//! Durable state behind the small [`Store`] trait, so the engine never sees the backend:
//! redb (the default: bounded memory, crash-safe copy-on-write B-trees), sled (kept for
//! existing data directories; its memory grows with what was written since start-up),
//! and an in-memory store for engine unit tests. `tests.rs` is one conformance suite
//! that runs against all of them; `faulty.rs` fails calls on demand.
//!
//! Every write is one atomic batch (`stage`) made durable by `sync`; the engine
//! acknowledges a client only after both have come back.

/// Public (with `records`) for the fuzz targets, which decode the on-disk records directly.
pub mod closure_records;
mod contract;
#[cfg(test)]
pub mod faulty;
mod mem_store;
pub mod objects;
mod open;
mod postgres;
pub mod records;
mod redb_store;
mod sled_store;
#[cfg(test)]
pub(crate) mod tests;

pub use contract::*;
pub use mem_store::MemStore;
pub use open::{open, Backend, REDB_FILE};
pub use postgres::PostgresStore;
pub use redb_store::RedbStore;
pub use sled_store::SledStore;
