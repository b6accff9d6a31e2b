//! The in-memory half of a live map: place metadata for filters, the global indices,
//! the counters, and the channel that feeds `Watch`.

use crate::index::spatial::SpatialIndex;
use crate::index::FlatIndex;
use crate::model::{MapInfo, MapSchema, Place, PlaceKey, Pose};
use crate::store::{Event, MapRef, StoredMap};
use crate::sync::{Locked, RwLocked};
use std::any::{Any, TypeId};
use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, OnceLock, RwLock};
use tokio::sync::broadcast;

/// Live events buffered per map before a slow subscriber has to catch up from the log.
const EVENT_CHANNEL: usize = 1024;

/// Graph rebuilds (`compact_upkeep`) started and finished since start, for `/metrics`.
pub(super) static GRAPH_REBUILDS: [AtomicU64; 2] = [AtomicU64::new(0), AtomicU64::new(0)];

/// What queries and filters need of a place, kept in memory (no descriptors).
#[derive(Clone, Debug)]
pub(super) struct PlaceMeta {
    pub robot_id: Arc<str>,
    pub session_id: Arc<str>,
    pub stamp_ns: i64,
    pub pose: Option<Pose>,
    pub labels: BTreeMap<String, String>,
    pub seq: u64,
    /// Stored without its local features (the budget asks its robot for them).
    pub locals_deferred: bool,
}

impl PlaceMeta {
    /// The place as a hit at global distance `distance`, scored by it.
    pub fn hit(&self, id: u64, distance: f32) -> crate::model::Hit {
        crate::model::Hit {
            place_id: id,
            // A plain copy, not `to_string`'s formatting machinery.
            robot_id: String::from(&*self.robot_id),
            session_id: String::from(&*self.session_id),
            stamp_ns: self.stamp_ns,
            pose: self.pose.clone(),
            global_distance: distance,
            score: -distance,
            ..Default::default()
        }
    }

    pub fn key(&self) -> PlaceKey<'_> {
        PlaceKey {
            robot_id: &self.robot_id,
            session_id: &self.session_id,
            stamp_ns: self.stamp_ns,
            position: self.pose.as_ref().map(Pose::position),
        }
    }
}

/// A map keyed by place id. foldhash, not SipHash: ids come from authenticated clients,
/// and the per-process random seed still keeps them from choosing colliding ids.
pub(super) type IdMap<V> = HashMap<u64, V, foldhash::fast::RandomState>;

pub(super) struct MapState {
    pub next_id: u64,
    /// Highest seq assigned (staged; possibly not yet durable).
    pub last_seq: u64,
    /// Highest seq known to be on disk: `Watch` never shows a change beyond it.
    pub durable_seq: u64,
    /// Oldest seq still in the event log (older ones were trimmed by retention).
    pub first_seq: u64,
    pub places: IdMap<PlaceMeta>,
    /// Ids staged by a writer that has not indexed them yet (its sync is in flight),
    /// with the seq that staged each: taken, so a concurrent batch naming one gets
    /// ALREADY_EXISTS; a writer indexes only the entries still carrying its own seq.
    pub reserved: HashMap<u64, u64>,
    /// Seqs staged here and not yet indexed: `durable_seq` stays below the first of them,
    /// so a `min_seq` read never answers without a change it covers (see [`MapState::cap`]).
    pub unindexed: BTreeSet<u64>,
    /// The highest seq the follower applied (shared stores; 0 elsewhere).
    pub applied_seq: u64,
    /// Place ids by the seq that added them, for paged listings.
    pub by_seq: BTreeMap<u64, u64>,
    /// Place ids by robot, so a query for a few robots scores only their places.
    pub by_robot: HashMap<Arc<str>, HashSet<u64>>,
    /// One index per schema channel, in schema order.
    pub indices: Vec<FlatIndex>,
    /// Positions of the places that have a pose, for `near` (places without one are not in it).
    pub spatial: SpatialIndex,
    /// Set when the map is deleted, so a writer queued behind the delete gives up.
    pub deleted: bool,
    /// Ids whose stored records did not decode at start-up (`--quarantine-corrupt`):
    /// not indexed, still on disk until a DeletePlaces names them.
    pub quarantined: BTreeSet<u64>,
}

pub(super) struct LiveMap {
    pub name: String,
    pub schema: MapSchema,
    pub created_ns: i64,
    pub uid: u64,
    /// Every committed change, in seq order, for `Watch` subscribers. A subscriber that
    /// falls behind the channel's capacity is served from the store's log instead.
    pub events: broadcast::Sender<Event>,
    /// Serialises writers; held across persist + index so seqs are assigned in order.
    pub writer: Mutex<()>,
    pub state: RwLock<MapState>,
    /// The store's robot generation last seen (shared stores): a change means a robot
    /// was registered or revoked on another node.
    pub robots_gen: AtomicU64,
    /// Signalled after `durable_seq` rises, for `min_seq` readers ([`LiveMap::wait_durable`]).
    /// Lock order: `applied_lock`, then `state`; the signaller takes it after `state`.
    applied: std::sync::Condvar,
    applied_lock: Mutex<()>,
    /// What the features built on the map keep per incarnation, one slot per type
    /// ([`LiveMap::feature`]): closures (`closures.rs`; lock order: after `writer`, before
    /// `state`), the bandwidth budget (`budget.rs`, a leaf) and stream traffic
    /// (`traffic.rs`, a leaf). The map drops them with itself and never names them.
    features: [OnceLock<(TypeId, Box<dyn Any + Send + Sync>)>; FEATURE_SLOTS],
}

/// Feature types a map can carry.
const FEATURE_SLOTS: usize = 4;

impl LiveMap {
    pub fn new(stored: StoredMap) -> Self {
        let schema = &stored.schema;
        let indices = (schema.channels.iter().enumerate())
            .map(|(i, c)| FlatIndex::with_index(schema.index_dim(i), c.metric, &c.index))
            .collect();
        LiveMap {
            name: stored.name,
            schema: stored.schema,
            created_ns: stored.created_ns,
            uid: stored.uid,
            events: broadcast::channel(EVENT_CHANNEL).0,
            writer: Mutex::new(()),
            robots_gen: AtomicU64::new(stored.robots_gen),
            applied: std::sync::Condvar::new(),
            applied_lock: Mutex::new(()),
            features: Default::default(),
            state: RwLock::new(MapState {
                next_id: stored.next_id,
                last_seq: stored.last_seq,
                durable_seq: stored.last_seq,
                first_seq: stored.first_seq,
                places: IdMap::default(),
                reserved: HashMap::new(),
                unindexed: BTreeSet::new(),
                applied_seq: 0,
                by_seq: BTreeMap::new(),
                by_robot: HashMap::new(),
                indices,
                spatial: SpatialIndex::default(),
                deleted: false,
                quarantined: BTreeSet::new(),
            }),
        }
    }

    /// The incarnation every store call about this map names.
    pub fn at(&self) -> MapRef<'_> {
        MapRef { name: &self.name, uid: self.uid }
    }

    /// The state of type `T` this incarnation keeps for a feature built on it, created
    /// empty on first use. The slots are claimed once each, so this never blocks.
    pub fn feature<T: Default + Send + 'static>(&self) -> &Mutex<T> {
        let want = TypeId::of::<T>();
        for slot in &self.features {
            let (id, state) = slot.get_or_init(|| (want, Box::new(Mutex::new(T::default()))));
            if *id == want {
                return state.downcast_ref().expect("a slot holds the type it is keyed by");
            }
        }
        panic!("more feature types than FEATURE_SLOTS")
    }

    pub fn read(&self) -> std::sync::RwLockReadGuard<'_, MapState> {
        super::pool::assert_off_pool("a map's state lock");
        self.state.read_locked()
    }

    pub fn write(&self) -> std::sync::RwLockWriteGuard<'_, MapState> {
        super::pool::assert_off_pool("a map's state lock");
        self.state.write_locked()
    }

    /// Wakes the readers waiting in [`LiveMap::wait_durable`]; call after raising
    /// `durable_seq`, with no lock held.
    pub fn note_applied(&self) {
        let _g = self.applied_lock.locked();
        self.applied.notify_all();
    }

    /// Whether `durable_seq` reached `seq` by `deadline`. Waits without any engine lock:
    /// the writer and state locks stay free for the writers and the follower.
    pub fn wait_durable(&self, seq: u64, deadline: std::time::Instant) -> bool {
        super::pool::assert_off_pool("a map's applied signal");
        let mut g = self.applied_lock.locked();
        loop {
            if self.read().durable_seq >= seq {
                return true;
            }
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            if left.is_zero() {
                return false;
            }
            g = self.applied.wait_timeout(g, left).unwrap_or_else(|e| e.into_inner()).0;
        }
    }

    pub fn lock_writer(&self) -> std::sync::MutexGuard<'_, ()> {
        super::pool::assert_off_pool("a map's writer lock");
        self.writer.locked()
    }

    pub fn info(&self) -> MapInfo {
        let st = self.read();
        MapInfo {
            name: self.name.clone(),
            schema: self.schema.clone(),
            place_count: st.places.len() as u64,
            last_seq: st.last_seq,
            created_ns: self.created_ns,
            uid: self.uid,
        }
    }
}

impl LiveMap {
    /// Rebuilds the spatial snapshot once enough has changed since the last one: the job
    /// is cut under the write lock (copying only the changes), built off it on a thread
    /// of its own, and installed under a brief write lock again. Queries meanwhile use the
    /// old snapshot + delta. Never on a query pool: installing waits for the write lock,
    /// which a scan waiting for that pool may hold (`pool.rs`).
    pub fn spatial_upkeep(self: &Arc<Self>) {
        let Some(job) = self.write().spatial.rebuild_job() else { return };
        let live = self.clone();
        let rebuild = move || {
            let built = job.build();
            let old = live.write().spatial.install(built);
            drop(old); // a whole tree: freed outside the lock
        };
        if let Err(e) = std::thread::Builder::new().name("placedb-spatial".into()).spawn(rebuild) {
            // The changes stay in the delta; the next write tries again.
            tracing::warn!(map = %self.name, error = %e, "cannot start a spatial-rebuild thread");
            self.write().spatial.abandon_rebuild();
        }
    }
}

impl LiveMap {
    /// The background work a write may leave: a spatial rebuild, graph links (on
    /// `threads` cores). Called with no engine lock held.
    pub fn upkeep(self: &Arc<Self>, threads: usize) {
        self.spatial_upkeep();
        self.ann_upkeep(threads);
        self.compact_upkeep(threads);
    }

    /// Rebuilds a graph channel from its live rows once its dead rows pass the threshold
    /// (`index/compact.rs`): cut under the read lock, built on a thread of its own,
    /// installed under a brief write lock; then the rows added meanwhile get linked.
    pub fn compact_upkeep(self: &Arc<Self>, threads: usize) {
        for channel in 0..self.schema.channels.len() {
            let Some(job) = self.read().indices[channel].compact_job() else { continue };
            let live = self.clone();
            GRAPH_REBUILDS[0].fetch_add(1, Ordering::Relaxed);
            let rebuild = move || {
                let started = std::time::Instant::now();
                let built = job.build(threads);
                let old = live.write().indices[channel].install_compacted(built);
                let freed = old.as_ref().map_or(0, |o| o.dead_rows());
                drop(old); // a whole index: freed outside the lock...
                crate::heap::trim(); // ...and given back to the kernel now, not at the next housekeeping
                tracing::info!(map = %live.name, channel, dead_rows_freed = freed, elapsed_s = started.elapsed().as_secs_f64(), "graph rebuilt from its live rows");
                GRAPH_REBUILDS[1].fetch_add(1, Ordering::Relaxed);
                live.ann_upkeep(threads);
            };
            let spawned = std::thread::Builder::new().name(format!("placedb-compact-{channel}")).spawn(rebuild);
            if let Err(e) = spawned {
                tracing::error!(map = %self.name, error = %e, "cannot start a graph rebuild; dead rows stay until the next try");
                self.write().indices[channel].abandon_compaction();
                GRAPH_REBUILDS[1].fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Links the unlinked rows of every channel with a graph, on a thread of its own
    /// using `threads` cores, in batches each under the read lock (`index/ann.rs`); one
    /// job per channel at a time. A job that finds rows appended after its last batch
    /// goes on, so none is left unlinked.
    pub fn ann_upkeep(self: &Arc<Self>, threads: usize) {
        for channel in 0..self.schema.channels.len() {
            if !self.read().indices[channel].ann_claim() {
                continue;
            }
            let live = self.clone();
            let job = move || loop {
                let st = live.read();
                let ix = &st.indices[channel];
                if st.deleted || ix.ann_step(threads) == 0 {
                    ix.ann_release();
                    if st.deleted || !ix.ann_claim() {
                        return;
                    }
                }
            };
            let spawned = std::thread::Builder::new().name(format!("placedb-link-{channel}")).spawn(job);
            if let Err(e) = spawned {
                tracing::error!(map = %self.name, error = %e, "cannot start a graph-linking thread; exact scans answer meanwhile");
                self.read().indices[channel].ann_release();
            }
        }
    }
}

impl MapState {
    pub fn index_place(&mut self, schema: &MapSchema, p: &Place) {
        for (name, v) in &p.globals {
            if let Some((i, _)) = schema.channel(name) {
                self.indices[i].insert(p.id, &schema.index_key(i, v));
            }
        }
        match &p.pose {
            Some(pose) => self.spatial.insert(p.id, pose.position()),
            None => self.spatial.remove(p.id),
        }
        self.forget_robot(p.id);
        let robot: Arc<str> = match self.by_robot.get_key_value(p.robot_id.as_str()) {
            Some((r, _)) => r.clone(),
            None => p.robot_id.as_str().into(),
        };
        self.by_robot.entry(robot.clone()).or_default().insert(p.id);
        self.places.insert(
            p.id,
            PlaceMeta {
                robot_id: robot,
                session_id: p.session_id.as_str().into(),
                stamp_ns: p.stamp_ns,
                pose: p.pose.clone(),
                labels: p.labels.clone(),
                seq: p.seq,
                locals_deferred: p.locals_deferred,
            },
        );
        self.by_seq.insert(p.seq, p.id);
    }

    /// Takes `id` out of its robot's set (the set goes when it empties).
    fn forget_robot(&mut self, id: u64) {
        let Some(m) = self.places.get(&id) else { return };
        if let Some(set) = self.by_robot.get_mut(&m.robot_id) {
            set.remove(&id);
            if set.is_empty() {
                self.by_robot.remove(&m.robot_id);
            }
        }
    }

    pub fn unindex_place(&mut self, id: u64) {
        self.forget_robot(id);
        if let Some(meta) = self.places.remove(&id) {
            self.by_seq.remove(&meta.seq);
        }
        self.quarantined.remove(&id);
        self.spatial.remove(id);
        self.indices.iter_mut().for_each(|ix| {
            ix.remove(id);
        });
    }

    /// Taken by a stored place or by a batch still syncing.
    pub fn id_taken(&self, id: u64) -> bool {
        self.places.contains_key(&id) || self.reserved.contains_key(&id) || self.quarantined.contains(&id)
    }

    /// Raises `durable_seq` towards `seq`, but never to or past a seq staged here and
    /// not yet indexed.
    pub fn raise_durable(&mut self, seq: u64) {
        let cap = self.unindexed.first().map_or(seq, |&s| seq.min(s - 1));
        self.durable_seq = self.durable_seq.max(cap);
    }
}
