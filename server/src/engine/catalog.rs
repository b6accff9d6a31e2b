//! The engine and its catalog of live maps: opening every stored map into memory at
//! start-up, and finding a map by name. What runs on a map lives in the files beside it.

use super::closures::{closure_book, ClosureBook};
use super::error::{Error, Result};
use super::live::LiveMap;
use super::pool;
use crate::model::{Limits, MapInfo};
use crate::store::{Store, StoreError};
use crate::sync::RwLocked;
use std::collections::HashMap;
use std::sync::{Arc, RwLock};
use std::time::Instant;

/// How much of each map's event log is kept.
#[derive(Clone, Debug, PartialEq)]
pub struct Retention {
    /// Newest events kept per map (0: no count limit).
    pub events: u64,
    /// Events older than this many seconds are dropped (0: no age limit).
    pub max_age_s: u64,
}

impl Default for Retention {
    fn default() -> Self {
        Retention { events: 1_000_000, max_age_s: 30 * 24 * 3600 }
    }
}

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
    pub(super) store: Arc<dyn Store>,
    pub(super) config: EngineConfig,
    maps: RwLock<HashMap<String, Arc<LiveMap>>>,
    pub(super) pools: pool::Pools,
    pub(super) encoders: crate::encode::Encoders,
    /// Queries answered per plan (`reads::Plan::NAMES`), for `/metrics`.
    pub(super) plans: [std::sync::atomic::AtomicU64; 5],
    /// Cleared by the follower while a shared store cannot be reached (health reports it).
    pub(super) store_ok: std::sync::atomic::AtomicBool,
}

/// A stored place the indices can take: every global of a known channel and its length.
pub(super) fn check_stored(
    schema: &crate::model::MapSchema,
    p: &crate::model::Place,
) -> std::result::Result<(), String> {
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

/// A stored map loaded into memory: every place indexed (or quarantined, as `config`
/// says), the id counter reconciled with the ids found.
pub(super) fn load_map(store: &dyn Store, config: &EngineConfig, stored: crate::store::StoredMap) -> Result<LiveMap> {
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
    *closure_book(&live) = ClosureBook::load(store.closures(live.at())?);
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
        engine.store_ok.store(engine.store.shared().is_none(), std::sync::atomic::Ordering::SeqCst);
        // Graphs are linked in the background; the exact scan answers until they cover the map.
        engine.live_maps().iter().for_each(|m| m.upkeep(engine.pools.threads()));
        engine.clear_spool_dir();
        Ok(engine)
    }

    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    /// The catalog of live maps, read. Taken briefly, never on a query pool.
    pub(super) fn catalog(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, Arc<LiveMap>>> {
        pool::assert_off_pool("the map catalog");
        self.maps.read_locked()
    }

    pub(super) fn catalog_mut(&self) -> std::sync::RwLockWriteGuard<'_, HashMap<String, Arc<LiveMap>>> {
        pool::assert_off_pool("the map catalog");
        self.maps.write_locked()
    }

    pub(super) fn map(&self, name: &str) -> Result<Arc<LiveMap>> {
        self.catalog().get(name).cloned().ok_or_else(|| Error::NoMap { map: name.to_string() })
    }

    pub fn get_map(&self, name: &str) -> Result<MapInfo> {
        Ok(self.map(name)?.info())
    }

    pub(super) fn live_maps(&self) -> Vec<Arc<LiveMap>> {
        self.catalog().values().cloned().collect()
    }

    pub fn list_maps(&self) -> Vec<MapInfo> {
        let mut infos: Vec<MapInfo> = self.live_maps().iter().map(|m| m.info()).collect();
        infos.sort_by(|a, b| a.name.cmp(&b.name));
        infos
    }

    /// Graph rebuilds from live rows (`index/compact.rs`): (started, finished) since start.
    pub fn graph_rebuilds(&self) -> (u64, u64) {
        let n = |i: usize| super::live::GRAPH_REBUILDS[i].load(std::sync::atomic::Ordering::Relaxed);
        (n(0), n(1))
    }

    /// Object-storage counters for metrics (`--objects`).
    pub fn object_stats(&self) -> Option<crate::store::ObjectStats> {
        self.store.object_stats()
    }

    /// Housekeeping of the store: object storage's unreferenced segments go (errors are
    /// logged; the next round tries again).
    pub fn collect_garbage(&self) {
        if let Err(e) = self.store.collect_garbage() {
            tracing::warn!(error = %e, "collecting unreferenced objects failed; the next round retries");
        }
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
