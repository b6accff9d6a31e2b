//! The engine: every use case both faces call. A live map is the store plus in-memory
//! indices (`live.rs`); the `Engine` and its catalog of maps are in `catalog.rs`; each
//! other file is one job on a map: the write path (validate → persist → index →
//! acknowledge), the query pipeline (retrieve with filters inside the scan → fetch local
//! features → re-rank → decide), closures, the budget, Localize, snapshots. This file is
//! the module list.
//!
//! All methods are blocking; the adapters call them from `spawn_blocking`, never from a
//! tokio worker. Per map, one writer at a time (a mutex around persist+index), while
//! queries only take a read lock on the indices for the duration of the scan, so a query
//! sees either all of a batch or none of it.

pub mod batches;
pub mod budget;
mod budget_verify;
mod budget_wins;
mod catalog;
mod clock;
mod closures;
mod encode;
mod error;
mod events;
mod follow;
#[cfg(test)]
mod follow_tests;
#[cfg(test)]
mod lidar_tests;
mod live;
mod localize;
pub(crate) mod pool;
mod reads;
mod rerank;
mod robots;
pub mod snapshot;
mod stop;
#[cfg(test)]
mod tests;
mod traffic;
mod txn;
mod writes;

pub use crate::store::Event;
pub use batches::Added;
pub use budget_verify::PlaceLocals;
pub use events::Subscription;
pub use localize::{LocalizeMessage, Localized};
pub use traffic::{RobotBytes, RobotCounters};
pub use writes::Deleted;

pub use catalog::{Engine, EngineConfig, MemorySummary, Retention};
use clock::now_ns;
pub use error::{Error, Result};
pub use stop::Stop;
