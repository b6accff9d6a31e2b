//! A live map is the store plus in-memory indices. This module owns the write path
//! (validate → persist → index → acknowledge) and the query pipeline (retrieve with
//! filters inside the scan → fetch local features → re-rank → decide).
//!
//! All methods are blocking; the adapters call them from `spawn_blocking`, never from a
//! tokio worker. Per map, one writer at a time (a mutex around persist+index), while
//! queries only take a read lock on the indices for the duration of the scan, so a query
//! sees either all of a batch or none of it.

pub mod batches;
pub mod budget;
mod budget_verify;
mod budget_wins;
mod closure_reads;
mod closures;
mod clouds;
mod events;
mod follow;
#[cfg(test)]
mod follow_tests;
mod images;
#[cfg(test)]
mod lidar_tests;
mod live;
pub(crate) mod pool;
mod reads;
mod rerank;
mod robots;
pub mod snapshot;
#[cfg(test)]
mod tests;
mod traffic;
mod writes;

pub use crate::store::Event;
pub use budget_verify::PlaceLocals;
pub use events::{Retention, Subscription};
pub use reads::Stop;
pub use traffic::{RobotBytes, RobotCounters};
pub use writes::{Added, Deleted};

use crate::model::{Invalid, Limits, MapInfo};
use crate::store::{Store, StoreError};
use live::LiveMap;
use std::collections::HashMap;
use std::sync::{Arc, RwLock};
use std::time::Instant;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Invalid(#[from] Invalid),
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    AlreadyExists(String),
    #[error("{0}")]
    FailedPrecondition(String),
    #[error("{0}")]
    PermissionDenied(String),
    #[error("{0}")]
    Unimplemented(String),
    #[error("{0}")]
    OutOfRange(String),
    #[error("{0}")]
    ResourceExhausted(String),
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The client went away; nobody reads the answer.
    #[error("the client cancelled the request")]
    Cancelled,
    /// The store failed (an I/O error, a corrupt record); nothing of the request was
    /// applied. The text is for the operator's log, not the client.
    #[error("{0}")]
    Storage(String),
    /// The store cannot be reached now (a shared store restarting); retry later.
    #[error("{0}")]
    Unavailable(String),
    /// Another node kept writing the map first, however often this one caught up.
    #[error("{0}")]
    Aborted(String),
    /// A write that may or may not have been applied (its sync, or the commit's answer,
    /// was lost): a retry is safe with an idempotency key or explicit ids.
    #[error("{0}")]
    OutcomeUnknown(String),
    /// The server's own failure outside the store (the import spool, starting threads).
    #[error("{0}")]
    Internal(String),
}

impl From<StoreError> for Error {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Unavailable(_) => Error::Unavailable(e.to_string()),
            StoreError::Conflict(_) => Error::Aborted(e.to_string()),
            StoreError::NoMap(_) => Error::NotFound(e.to_string()),
            StoreError::Backend(_) | StoreError::Corrupt { .. } => Error::Storage(e.to_string()),
        }
    }
}

impl Error {
    /// The failure of a write's step after which its outcome is unknown (its sync; a
    /// shared store's commit whose answer was lost).
    pub(crate) fn outcome_unknown(e: StoreError) -> Error {
        Error::OutcomeUnknown(format!(
            "{e}: the change may or may not have been applied; retry with the same idempotency_key or explicit ids"
        ))
    }
}

pub type Result<T> = std::result::Result<T, Error>;

/// Engine-wide settings.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    pub limits: Limits,
    /// Threads of each query pool (scans; re-ranking) and of graph linking; bounds the CPU queries take.
    pub query_threads: usize,
    /// `Localize` skips the robot's own places this recent unless the query says otherwise.
    pub exclude_recent_window_ns: i64,
    pub retention: Retention,
    /// Longest a query may run, whatever deadline the client set (re-ranking stops then).
    pub query_timeout: std::time::Duration,
    /// Where snapshot uploads are written (and checked) before an import; leftovers of
    /// a crash are removed at start-up. `None`: the system temp directory, not cleaned.
    pub spool_dir: Option<std::path::PathBuf>,
    /// Largest snapshot an import may upload (`--max-snapshot-bytes`); `None`: the disk's.
    pub max_snapshot_bytes: Option<u64>,
    /// Start-up sets a corrupt place record aside (not indexed, named in the log and in
    /// `/metrics`, removable with DeletePlaces) instead of refusing to start.
    pub quarantine_corrupt: bool,
    /// Where models live and how many threads run them.
    pub encode: crate::encode::EncodeConfig,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            limits: Limits::default(),
            query_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            exclude_recent_window_ns: 30_000_000_000,
            retention: Retention::default(),
            spool_dir: None,
            max_snapshot_bytes: None,
            query_timeout: std::time::Duration::from_secs(30),
            quarantine_corrupt: false,
            encode: crate::encode::EncodeConfig::default(),
        }
    }
}

pub struct Engine {
    store: Arc<dyn Store>,
    config: EngineConfig,
    maps: RwLock<HashMap<String, Arc<LiveMap>>>,
    pools: pool::Pools,
    encoders: crate::encode::Encoders,
    /// Queries answered per plan (`reads::Plan::NAMES`), for `/metrics`.
    plans: [std::sync::atomic::AtomicU64; 5],
    /// Cleared by the follower while a shared store cannot be reached (health reports it).
    store_ok: std::sync::atomic::AtomicBool,
}

/// A stored place the indices can take: every global of a known channel and its length.
fn check_stored(schema: &crate::model::MapSchema, p: &crate::model::Place) -> std::result::Result<(), String> {
    for (name, v) in &p.globals {
        match schema.channel(name) {
            None => return Err(format!("a global descriptor of channel {name:?}, which the schema does not have")),
            Some((_, c)) if c.dim != v.len() => {
                return Err(format!("channel {name:?} holds {} values, the schema says {}", v.len(), c.dim))
            }
            Some(_) => {}
        }
    }
    Ok(())
}

fn now_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// A stored map loaded into memory: every place indexed (or quarantined, as `config`
/// says), the id counter reconciled with the ids found.
fn load_map(store: &dyn Store, config: &EngineConfig, stored: crate::store::StoredMap) -> Result<LiveMap> {
    let live = LiveMap::new(stored);
    {
        let mut st = live.write();
        let mut bad = None;
        store.for_each_place(live.at(), &mut |id, p| {
            let checked = p.and_then(|p| match check_stored(&live.schema, &p) {
                Ok(()) => Ok(p),
                Err(reason) => {
                    Err(StoreError::Corrupt { map: live.name.clone(), key: format!("place {id}"), reason })
                }
            });
            match checked {
                Ok(p) => st.index_place(&live.schema, &p),
                Err(e) if config.quarantine_corrupt && matches!(e, StoreError::Corrupt { .. }) => {
                    tracing::error!(map = live.name, id, error = %e, "quarantined: not indexed, delete it or restore it from a snapshot");
                    st.quarantined.insert(id);
                }
                Err(e) => drop(bad.get_or_insert(e)),
            }
        })?;
        if let Some(mut e) = bad {
            // Refuse clearly rather than index a vector that would misalign the matrix.
            if let StoreError::Corrupt { reason, .. } = &mut e {
                reason.push_str(" (start with --quarantine-corrupt to set such records aside and serve the rest)");
            }
            return Err(e.into());
        }
        // The counter must be above every stored id, whatever wrote them.
        let max_id = st.places.keys().chain(&st.quarantined).max().copied().unwrap_or(0);
        if st.next_id <= max_id {
            tracing::warn!(map = live.name, next_id = st.next_id, max_id, "next id raised above the largest stored id");
            st.next_id = max_id + 1;
        }
        st.spatial.rebuild_now();
    }
    *live.closures() = closures::ClosureBook::load(store.closures(live.at())?);
    Ok(live)
}

impl Engine {
    /// Loads every map from the store and rebuilds its in-memory indices.
    pub fn open(store: Arc<dyn Store>, config: EngineConfig) -> Result<Engine> {
        let started = Instant::now();
        let mut maps = HashMap::new();
        let mut total = 0usize;
        for stored in store.maps()? {
            let live = load_map(&*store, &config, stored)?;
            total += live.read().places.len();
            maps.insert(live.name.clone(), Arc::new(live));
        }
        tracing::info!(
            maps = maps.len(),
            places = total,
            elapsed_ms = started.elapsed().as_secs_f64() * 1e3,
            "indices rebuilt from storage"
        );
        tracing::info!(
            backend = if placedb_verify::avx512() { "avx512" } else { "portable" },
            "re-ranking kernels (PLACEDB_PORTABLE=1 forces the portable ones)"
        );
        tracing::info!(
            backend = if crate::index::fma_ok() { "avx2+fma" } else { "portable" },
            "distance kernels of the scan and the graph (PLACEDB_PORTABLE=1 forces the portable ones)"
        );
        let pools = pool::Pools::new(config.query_threads).map_err(Error::Internal)?;
        let encoders = crate::encode::Encoders::new(config.encode.clone()).map_err(Error::Internal)?;
        let engine = Engine {
            store,
            config,
            maps: RwLock::new(maps),
            pools,
            encoders,
            plans: Default::default(),
            // A node of a shared store is not ready until its follower has caught up once.
            store_ok: true.into(),
        };
        engine.store_ok.store(!engine.store.shared(), std::sync::atomic::Ordering::SeqCst);
        // Graphs are linked in the background; the exact scan answers until they cover the map.
        engine.live_maps().iter().for_each(|m| m.upkeep(engine.pools.threads()));
        engine.clear_spool_dir();
        Ok(engine)
    }

    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    /// The catalog of live maps, read. Taken briefly, never on a query pool.
    fn catalog(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, Arc<LiveMap>>> {
        pool::assert_off_pool("the map catalog");
        self.maps.read().unwrap_or_else(|e| e.into_inner())
    }

    fn catalog_mut(&self) -> std::sync::RwLockWriteGuard<'_, HashMap<String, Arc<LiveMap>>> {
        pool::assert_off_pool("the map catalog");
        self.maps.write().unwrap_or_else(|e| e.into_inner())
    }

    fn map(&self, name: &str) -> Result<Arc<LiveMap>> {
        self.catalog().get(name).cloned().ok_or_else(|| Error::NotFound(format!("map {name:?} does not exist")))
    }

    pub fn get_map(&self, name: &str) -> Result<MapInfo> {
        Ok(self.map(name)?.info())
    }

    fn live_maps(&self) -> Vec<Arc<LiveMap>> {
        self.catalog().values().cloned().collect()
    }

    pub fn list_maps(&self) -> Vec<MapInfo> {
        let mut infos: Vec<MapInfo> = self.live_maps().iter().map(|m| m.info()).collect();
        infos.sort_by(|a, b| a.name.cmp(&b.name));
        infos
    }

    /// Queries answered by each plan since start: (name, count).
    /// Graph rebuilds from live rows (`index/compact.rs`): (started, finished) since start.
    pub fn graph_rebuilds(&self) -> (u64, u64) {
        let n = |i: usize| live::GRAPH_REBUILDS[i].load(std::sync::atomic::Ordering::Relaxed);
        (n(0), n(1))
    }

    pub fn plan_counts(&self) -> Vec<(&'static str, u64)> {
        let n = |i: usize| self.plans[i].load(std::sync::atomic::Ordering::Relaxed);
        reads::Plan::NAMES.iter().enumerate().map(|(i, name)| (*name, n(i))).collect()
    }

    /// Total places across maps and bytes of in-memory vectors, for metrics.
    pub fn memory_summary(&self) -> MemorySummary {
        self.live_maps().iter().fold(MemorySummary::default(), |acc, m| {
            let st = m.read();
            MemorySummary {
                places: acc.places + st.places.len() as u64,
                vector_bytes: acc.vector_bytes + st.indices.iter().map(|i| i.vector_bytes() as u64).sum::<u64>(),
                quarantined: acc.quarantined + st.quarantined.len() as u64,
            }
        })
    }
}

/// What `/metrics` reports of the engine's memory.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MemorySummary {
    pub places: u64,
    pub vector_bytes: u64,
    /// Place records set aside at start-up because they did not decode.
    pub quarantined: u64,
}
