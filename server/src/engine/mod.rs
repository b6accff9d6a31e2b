//! A live map is the store plus in-memory indices. This module owns the write path
//! (validate → persist → index → acknowledge) and the query pipeline (retrieve with
//! filters inside the scan → fetch local features → re-rank → decide).
//!
//! All methods are blocking; the adapters call them from `spawn_blocking`, never from a
//! tokio worker. Per map, one writer at a time (a mutex around persist+index), while
//! queries only take a read lock on the indices for the duration of the scan, so a query
//! sees either all of a batch or none of it.

mod rerank;

use crate::index::FlatIndex;
use crate::model::{
    validate_map_name, EventKind, Hit, Invalid, Limits, MapInfo, MapSchema, MapStats, Place, PlaceKey, PlaceSelector,
    PlaceSummary, Pose, Query, QueryResult, Rerank, Timing,
};
pub use crate::store::Event;
use crate::store::{Commit, Store, StoreError, StoredMap};
use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;
use tokio::sync::broadcast;

/// Live events buffered per map before a slow subscriber has to catch up from the log.
const EVENT_CHANNEL: usize = 1024;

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
    #[error(transparent)]
    Store(#[from] StoreError),
}

pub type Result<T> = std::result::Result<T, Error>;

/// Client-chosen ids stay below this so id arithmetic can never overflow.
const MAX_CLIENT_ID: u64 = 1 << 63;

/// What queries and filters need of a place, kept in memory (no descriptors).
#[derive(Clone, Debug)]
struct PlaceMeta {
    robot_id: Arc<str>,
    session_id: Arc<str>,
    stamp_ns: i64,
    pose: Option<Pose>,
    labels: BTreeMap<String, String>,
    seq: u64,
}

impl PlaceMeta {
    fn key(&self) -> PlaceKey<'_> {
        PlaceKey {
            robot_id: &self.robot_id,
            session_id: &self.session_id,
            stamp_ns: self.stamp_ns,
            position: self.pose.as_ref().map(Pose::position),
        }
    }
}

struct MapState {
    next_id: u64,
    /// Highest seq assigned (staged; possibly not yet durable).
    last_seq: u64,
    /// Highest seq known to be on disk: `Watch` never shows a change beyond it.
    durable_seq: u64,
    places: HashMap<u64, PlaceMeta>,
    /// Place ids by the seq that added them, for paged listings.
    by_seq: BTreeMap<u64, u64>,
    /// One index per schema channel, in schema order.
    indices: Vec<FlatIndex>,
    /// Set when the map is deleted, so a writer queued behind the delete gives up.
    deleted: bool,
}

struct LiveMap {
    name: String,
    schema: MapSchema,
    created_ns: i64,
    /// Every committed change, in seq order, for `Watch` subscribers. A subscriber that
    /// falls behind the channel's capacity is served from the store's log instead.
    events: broadcast::Sender<Event>,
    /// Serialises writers; held across persist + index so seqs are assigned in order.
    writer: Mutex<()>,
    state: RwLock<MapState>,
}

impl LiveMap {
    fn new(stored: StoredMap) -> Self {
        let indices = stored.schema.channels.iter().map(|c| FlatIndex::new(c.dim, c.metric)).collect();
        LiveMap {
            name: stored.name,
            schema: stored.schema,
            created_ns: stored.created_ns,
            events: broadcast::channel(EVENT_CHANNEL).0,
            writer: Mutex::new(()),
            state: RwLock::new(MapState {
                next_id: stored.next_id,
                last_seq: stored.last_seq,
                durable_seq: stored.last_seq,
                places: HashMap::new(),
                by_seq: BTreeMap::new(),
                indices,
                deleted: false,
            }),
        }
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, MapState> {
        self.state.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, MapState> {
        self.state.write().unwrap_or_else(|e| e.into_inner())
    }

    fn info(&self) -> MapInfo {
        let st = self.read();
        MapInfo {
            name: self.name.clone(),
            schema: self.schema.clone(),
            place_count: st.places.len() as u64,
            last_seq: st.last_seq,
            created_ns: self.created_ns,
        }
    }
}

impl MapState {
    fn index_place(&mut self, schema: &MapSchema, p: &Place) {
        for (name, v) in &p.globals {
            if let Some((i, _)) = schema.channel(name) {
                self.indices[i].insert(p.id, v);
            }
        }
        self.places.insert(
            p.id,
            PlaceMeta {
                robot_id: p.robot_id.as_str().into(),
                session_id: p.session_id.as_str().into(),
                stamp_ns: p.stamp_ns,
                pose: p.pose.clone(),
                labels: p.labels.clone(),
                seq: p.seq,
            },
        );
        self.by_seq.insert(p.seq, p.id);
    }

    fn unindex_place(&mut self, id: u64) {
        if let Some(meta) = self.places.remove(&id) {
            self.by_seq.remove(&meta.seq);
        }
        self.indices.iter_mut().for_each(|ix| {
            ix.remove(id);
        });
    }
}

/// Engine-wide settings.
#[derive(Clone, Debug)]
pub struct EngineConfig {
    pub limits: Limits,
    /// Threads for scans and re-ranking; bounds how much CPU queries take together.
    pub query_threads: usize,
    /// `Localize` skips the robot's own places this recent unless the query says otherwise.
    pub exclude_recent_window_ns: i64,
}

impl Default for EngineConfig {
    fn default() -> Self {
        EngineConfig {
            limits: Limits::default(),
            query_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            exclude_recent_window_ns: 30_000_000_000,
        }
    }
}

pub struct Engine {
    store: Arc<dyn Store>,
    config: EngineConfig,
    maps: RwLock<HashMap<String, Arc<LiveMap>>>,
    pool: rayon::ThreadPool,
}

fn now_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

impl Engine {
    /// Loads every map from the store and rebuilds its in-memory indices.
    pub fn open(store: Arc<dyn Store>, config: EngineConfig) -> Result<Engine> {
        let started = Instant::now();
        let mut maps = HashMap::new();
        let mut total = 0usize;
        for stored in store.maps()? {
            let live = LiveMap::new(stored);
            {
                let mut st = live.write();
                store.for_each_place(&live.name, &mut |p| st.index_place(&live.schema, &p))?;
                total += st.places.len();
            }
            maps.insert(live.name.clone(), Arc::new(live));
        }
        tracing::info!(
            maps = maps.len(),
            places = total,
            elapsed_ms = started.elapsed().as_secs_f64() * 1e3,
            "indices rebuilt from storage"
        );
        tracing::info!(
            backend = if crate::verify::avx512() { "avx512" } else { "portable" },
            "re-ranking kernels (PLACEDB_PORTABLE=1 forces the portable ones)"
        );
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.query_threads.max(1))
            .thread_name(|i| format!("placedb-query-{i}"))
            .build()
            .map_err(|e| StoreError::Backend(format!("cannot start query threads: {e}")))?;
        Ok(Engine { store, config, maps: RwLock::new(maps), pool })
    }

    pub fn config(&self) -> &EngineConfig {
        &self.config
    }

    fn map(&self, name: &str) -> Result<Arc<LiveMap>> {
        self.maps
            .read()
            .unwrap_or_else(|e| e.into_inner())
            .get(name)
            .cloned()
            .ok_or_else(|| Error::NotFound(format!("map {name:?} does not exist")))
    }

    pub fn create_map(&self, name: &str, mut schema: MapSchema) -> Result<MapInfo> {
        validate_map_name(name, &self.config.limits)?;
        schema.validate(&self.config.limits)?;
        let mut maps = self.maps.write().unwrap_or_else(|e| e.into_inner());
        if maps.contains_key(name) {
            return Err(Error::AlreadyExists(format!("map {name:?} already exists")));
        }
        let stored = StoredMap { name: name.to_string(), schema, created_ns: now_ns(), next_id: 1, last_seq: 0 };
        if !self.store.create_map(&stored)? {
            return Err(Error::AlreadyExists(format!("map {name:?} already exists")));
        }
        let live = Arc::new(LiveMap::new(stored));
        maps.insert(name.to_string(), live.clone());
        Ok(live.info())
    }

    pub fn get_map(&self, name: &str) -> Result<MapInfo> {
        Ok(self.map(name)?.info())
    }

    pub fn list_maps(&self) -> Vec<MapInfo> {
        let maps: Vec<Arc<LiveMap>> = self.maps.read().unwrap_or_else(|e| e.into_inner()).values().cloned().collect();
        let mut infos: Vec<MapInfo> = maps.iter().map(|m| m.info()).collect();
        infos.sort_by(|a, b| a.name.cmp(&b.name));
        infos
    }

    pub fn delete_map(&self, name: &str) -> Result<()> {
        let mut maps = self.maps.write().unwrap_or_else(|e| e.into_inner());
        let live = maps.get(name).cloned().ok_or_else(|| Error::NotFound(format!("map {name:?} does not exist")))?;
        let _writer = live.writer.lock().unwrap_or_else(|e| e.into_inner());
        self.store.delete_map(name)?;
        live.write().deleted = true;
        maps.remove(name);
        Ok(())
    }

    /// Adds a batch: every place is checked first, and either all are stored durably and
    /// indexed, or none is. Returns the ids in request order and the map's last seq.
    pub fn add_places(&self, map: &str, mut places: Vec<Place>) -> Result<(Vec<u64>, u64)> {
        let live = self.map(map)?;
        if places.is_empty() {
            return Err(Invalid::new("places", "the batch is empty").into());
        }
        for (i, p) in places.iter().enumerate() {
            live.schema.validate_place(&format!("places[{i}]"), p, &self.config.limits)?;
        }
        let mut seen = HashSet::new();
        for (i, p) in places.iter().enumerate() {
            if p.id >= MAX_CLIENT_ID {
                return Err(
                    Invalid::new(format!("places[{i}].id"), format!("must be below 2^63 (got {})", p.id)).into()
                );
            }
            if p.id != 0 && !seen.insert(p.id) {
                return Err(
                    Invalid::new(format!("places[{i}].id"), format!("id {} appears twice in the batch", p.id)).into()
                );
            }
        }

        let writer = live.writer.lock().unwrap_or_else(|e| e.into_inner());
        let (mut next_id, mut seq) = {
            let st = live.read();
            if st.deleted {
                return Err(Error::NotFound(format!("map {map:?} does not exist")));
            }
            if let Some((i, p)) = places.iter().enumerate().find(|(_, p)| p.id != 0 && st.places.contains_key(&p.id)) {
                return Err(Error::AlreadyExists(format!(
                    "places[{i}].id: place {} already exists in map {map:?}",
                    p.id
                )));
            }
            (st.next_id, st.last_seq)
        };
        // Server-assigned ids start above every id the batch names, so they cannot collide.
        next_id = next_id.max(seen.iter().max().map_or(0, |m| m + 1));
        let mut events = Vec::with_capacity(places.len());
        for p in places.iter_mut() {
            if p.id == 0 {
                p.id = next_id;
                next_id += 1;
            } else {
                next_id = next_id.max(p.id + 1);
            }
            seq += 1;
            p.seq = seq;
            events.push(Event { seq, kind: EventKind::Added, place_id: p.id, robot_id: p.robot_id.clone() });
        }
        self.store.stage(map, &Commit { adds: &places, deletes: &[], events: &events, next_id, last_seq: seq })?;
        {
            let mut st = live.write();
            st.next_id = next_id;
            st.last_seq = seq;
        }
        drop(writer);
        // Durable outside the writer lock, so concurrent writers share syncs (group
        // commit); only then is the batch indexed, published and acknowledged. Events
        // may reach the channel out of seq order here; `Watch` fills gaps from the log.
        let synced = self.store.sync();
        {
            // Index even when the sync failed: the batch is staged whole in the store (a
            // later sync or a restart keeps it), so memory must show what the store holds.
            // The client gets the error and a retry with the same ids gets ALREADY_EXISTS.
            let mut st = live.write();
            for p in &places {
                st.index_place(&live.schema, p);
            }
            if synced.is_ok() {
                // A sync covers everything staged before it, so every seq up to ours is durable.
                st.durable_seq = st.durable_seq.max(seq);
            }
        }
        synced?;
        events.into_iter().for_each(|e| drop(live.events.send(e)));
        Ok((places.iter().map(|p| p.id).collect(), seq))
    }

    pub fn get_place(&self, map: &str, id: u64) -> Result<Place> {
        let live = self.map(map)?;
        self.store
            .get_place(&live.name, id, true)?
            .ok_or_else(|| Error::NotFound(format!("place {id} does not exist in map {map:?}")))
    }

    /// Deletes the ids that exist (unknown ids are ignored: deleting is idempotent).
    /// With `owner`, every existing id must belong to that robot, or nothing is deleted.
    /// Returns how many were deleted and the map's last seq.
    pub fn delete_places(&self, map: &str, ids: &[u64], owner: Option<&str>) -> Result<(u64, u64)> {
        let live = self.map(map)?;
        let _writer = live.writer.lock().unwrap_or_else(|e| e.into_inner());
        let (existing, seq) = {
            let st = live.read();
            let mut seen = HashSet::new();
            let existing: Vec<(u64, String)> = ids
                .iter()
                .filter(|id| seen.insert(**id))
                .filter_map(|id| st.places.get(id).map(|m| (*id, m.robot_id.to_string())))
                .collect();
            (existing, st.last_seq)
        };
        if let Some(owner) = owner {
            if let Some((id, robot)) = existing.iter().find(|(_, r)| r != owner) {
                return Err(Error::PermissionDenied(format!(
                    "ids: place {id} belongs to robot {robot:?}; robot {owner:?} may delete only its own places"
                )));
            }
        }
        self.delete_locked(&live, existing, seq)
    }

    /// Deletes every place the selector matches (at least one condition is required).
    pub fn delete_where(&self, map: &str, sel: &PlaceSelector) -> Result<(u64, u64)> {
        if sel.is_empty() {
            return Err(Invalid::new(
                "query",
                "a bulk delete needs at least one of robot, session, stamp_min_ns, stamp_max_ns (use DELETE /v1/maps/{map} to drop the whole map)",
            )
            .into());
        }
        let live = self.map(map)?;
        let _writer = live.writer.lock().unwrap_or_else(|e| e.into_inner());
        let (existing, seq) = {
            let st = live.read();
            let mut v: Vec<(u64, String)> = st
                .places
                .iter()
                .filter(|(_, m)| sel.matches(&m.robot_id, &m.session_id, m.stamp_ns))
                .map(|(id, m)| (*id, m.robot_id.to_string()))
                .collect();
            v.sort_unstable();
            (v, st.last_seq)
        };
        self.delete_locked(&live, existing, seq)
    }

    /// The shared tail of both deletes; the caller holds the map's writer lock.
    fn delete_locked(&self, live: &LiveMap, existing: Vec<(u64, String)>, mut seq: u64) -> Result<(u64, u64)> {
        if live.read().deleted {
            return Err(Error::NotFound(format!("map {:?} does not exist", live.name)));
        }
        if existing.is_empty() {
            return Ok((0, seq));
        }
        let events: Vec<Event> = existing
            .iter()
            .map(|(id, robot)| {
                seq += 1;
                Event { seq, kind: EventKind::Deleted, place_id: *id, robot_id: robot.clone() }
            })
            .collect();
        let ids: Vec<u64> = existing.iter().map(|(id, _)| *id).collect();
        let next_id = live.read().next_id;
        self.store.commit(&live.name, &Commit { adds: &[], deletes: &ids, events: &events, next_id, last_seq: seq })?;
        {
            let mut st = live.write();
            ids.iter().for_each(|id| st.unindex_place(*id));
            st.last_seq = seq;
            st.durable_seq = seq;
        }
        events.into_iter().for_each(|e| drop(live.events.send(e)));
        Ok((ids.len() as u64, seq))
    }

    /// Place metadata in seq order, after `after_seq`, at most `limit`.
    pub fn list_places(
        &self,
        map: &str,
        robot: Option<&str>,
        session: Option<&str>,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<PlaceSummary>> {
        let live = self.map(map)?;
        let st = live.read();
        Ok(st
            .by_seq
            .range(after_seq.saturating_add(1)..)
            .filter_map(|(_, id)| st.places.get(id).map(|m| (*id, m)))
            .filter(|(_, m)| robot.is_none_or(|r| *m.robot_id == *r) && session.is_none_or(|s| *m.session_id == *s))
            .take(limit)
            .map(|(id, m)| PlaceSummary {
                id,
                robot_id: m.robot_id.to_string(),
                session_id: m.session_id.to_string(),
                stamp_ns: m.stamp_ns,
                pose: m.pose.clone(),
                labels: m.labels.clone(),
                seq: m.seq,
            })
            .collect())
    }

    pub fn stats(&self, map: &str) -> Result<MapStats> {
        let live = self.map(map)?;
        let mut stats = {
            let st = live.read();
            let mut s = MapStats { place_count: st.places.len() as u64, last_seq: st.last_seq, ..MapStats::default() };
            for m in st.places.values() {
                *s.per_robot.entry(m.robot_id.to_string()).or_default() += 1;
                *s.per_session.entry(m.session_id.to_string()).or_default() += 1;
            }
            s
        };
        stats.bytes_on_disk = self.store.bytes_on_disk(&live.name)?;
        Ok(stats)
    }

    /// Retrieval (exact, filters inside the scan) and optional re-ranking.
    pub fn query(&self, map: &str, query: Query) -> Result<QueryResult> {
        let started = Instant::now();
        let live = self.map(map)?;
        let q = query.resolve(&live.schema, &self.config.limits)?;
        let (channel, _) = live.schema.channel(&q.channel).expect("resolve checked the channel");
        let wanted = if q.rerank == Rerank::None { q.k } else { q.candidates.max(q.k) };

        let hits: Vec<Hit> = {
            let st = live.read();
            let eligible = |id: u64| st.places.get(&id).is_some_and(|m| q.filter.accepts(&m.key(), q.stamp_ns));
            let found = if q.filter.is_empty() {
                self.pool.install(|| st.indices[channel].search(&q.vector, wanted, &|_| true))
            } else {
                self.pool.install(|| st.indices[channel].search(&q.vector, wanted, &eligible))
            };
            found
                .into_iter()
                .filter_map(|nb| {
                    let m = st.places.get(&nb.id)?;
                    Some(Hit {
                        place_id: nb.id,
                        robot_id: m.robot_id.to_string(),
                        session_id: m.session_id.to_string(),
                        stamp_ns: m.stamp_ns,
                        pose: m.pose.clone(),
                        global_distance: nb.distance,
                        score: -nb.distance,
                        ..Hit::default()
                    })
                })
                .collect()
        };
        let retrieved = Instant::now();

        let mut hits = match q.rerank {
            Rerank::None => rerank::decide_global(hits, &q),
            _ => rerank::rerank(self, &live.name, &live.schema, &q, hits)?,
        };
        hits.truncate(q.k);
        let done = Instant::now();
        Ok(QueryResult {
            hits,
            timing: Timing {
                retrieve_ms: (retrieved - started).as_secs_f64() * 1e3,
                rerank_ms: (done - retrieved).as_secs_f64() * 1e3,
                total_ms: (done - started).as_secs_f64() * 1e3,
            },
        })
    }

    /// Registers a robot on a map with the hash of its token's secret.
    pub fn register_robot(&self, map: &str, robot_id: &str, secret_hash: [u8; 32]) -> Result<i64> {
        let live = self.map(map)?;
        if robot_id.is_empty() || robot_id.len() > self.config.limits.max_string_len {
            return Err(
                Invalid::new("robot_id", format!("must be 1 to {} bytes", self.config.limits.max_string_len)).into()
            );
        }
        let robot = crate::store::StoredRobot { robot_id: robot_id.to_string(), secret_hash, created_ns: now_ns() };
        if !self.store.put_robot(&live.name, &robot)? {
            return Err(Error::AlreadyExists(format!(
                "robot {robot_id:?} is already registered on map {map:?}; revoke it first to issue a new token"
            )));
        }
        Ok(robot.created_ns)
    }

    /// Registered robots of a map: (robot id, registration time).
    pub fn robots(&self, map: &str) -> Result<Vec<(String, i64)>> {
        let live = self.map(map)?;
        Ok(self.store.robots(&live.name)?.into_iter().map(|r| (r.robot_id, r.created_ns)).collect())
    }

    pub fn revoke_robot(&self, map: &str, robot_id: &str) -> Result<()> {
        let live = self.map(map)?;
        if !self.store.delete_robot(&live.name, robot_id)? {
            return Err(Error::NotFound(format!("robot {robot_id:?} is not registered on map {map:?}")));
        }
        Ok(())
    }

    /// The stored secret hash of a registered robot.
    pub fn robot_secret_hash(&self, map: &str, robot_id: &str) -> Result<Option<[u8; 32]>> {
        let live = self.map(map)?;
        Ok(self.store.get_robot(&live.name, robot_id)?.map(|r| r.secret_hash))
    }

    /// A live-event receiver and the map's durable seq at the moment of subscribing:
    /// every later change reaches the receiver once durable (or, if it lags, is in the log).
    pub fn subscribe(&self, map: &str) -> Result<(broadcast::Receiver<Event>, u64)> {
        let live = self.map(map)?;
        let rx = live.events.subscribe();
        let seq = live.read().durable_seq;
        Ok((rx, seq))
    }

    /// The highest seq of the map known to be on disk.
    pub fn durable_seq(&self, map: &str) -> Result<u64> {
        Ok(self.map(map)?.read().durable_seq)
    }

    /// Logged changes with `seq > after_seq`, oldest first, at most `limit`.
    pub fn replay(&self, map: &str, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        let live = self.map(map)?;
        Ok(self.store.events(&live.name, after_seq, limit)?)
    }

    /// The place an event is about: the stored place for an addition (if it still
    /// exists), otherwise just its id and robot.
    pub fn event_place(&self, map: &str, e: &Event, with_local: bool) -> Result<Place> {
        if e.kind == EventKind::Added {
            if let Some(p) = self.store.get_place(map, e.place_id, with_local)? {
                return Ok(p);
            }
        }
        Ok(Place { id: e.place_id, robot_id: e.robot_id.clone(), ..Place::default() })
    }

    /// Total places across maps and bytes of in-memory vectors, for metrics.
    pub fn memory_summary(&self) -> (u64, u64) {
        let maps: Vec<Arc<LiveMap>> = self.maps.read().unwrap_or_else(|e| e.into_inner()).values().cloned().collect();
        maps.iter().fold((0, 0), |(n, b), m| {
            let st = m.read();
            (n + st.places.len() as u64, b + st.indices.iter().map(|i| i.vector_bytes() as u64).sum::<u64>())
        })
    }
}
