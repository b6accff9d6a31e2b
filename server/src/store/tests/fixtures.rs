//! The conformance suite's backends: each opens a store over the same state as often as
//! a test asks (a real reopen for the disk backends; PostgreSQL on a database of its own).

use crate::model::{Channel, EventKind, LocalSchema, MapSchema, Metric, Place, RerankParams};
use crate::store::{Commit, Event, MapRef, MemStore, PostgresStore, RedbStore, SledStore, Store, StoredMap};
use std::sync::Arc;

/// Opens a backend over the same state as often as a test asks: a real reopen of the
/// same directory for the disk backends, the same instance for the in-memory one.
pub trait Fixture {
    fn open(&self) -> Arc<dyn Store>;
}

pub(super) struct Redb(pub tempfile::TempDir);
pub(super) struct Sled(pub tempfile::TempDir);
pub(super) struct Mem(pub Arc<MemStore>);
/// redb for the catalog, features in `object_store`'s in-memory bucket (kept across reopens).
pub(super) struct Objects(pub tempfile::TempDir, pub Arc<object_store::memory::InMemory>);

impl Fixture for Objects {
    fn open(&self) -> Arc<dyn Store> {
        let inner = Box::new(RedbStore::open(&self.0.path().join("placedb.redb"), 8 << 20).unwrap());
        let config = crate::store::objects::ObjectsConfig {
            url: "s3://conformance/p".into(),
            endpoint: None,
            cache_bytes: 1 << 20,
            grace: std::time::Duration::from_secs(3600),
        };
        Arc::new(crate::store::objects::over_client(inner, self.1.clone(), &config))
    }
}

impl Fixture for Redb {
    fn open(&self) -> Arc<dyn Store> {
        Arc::new(RedbStore::open(&self.0.path().join("placedb.redb"), 8 << 20).unwrap())
    }
}
impl Fixture for Sled {
    /// sled lets go of its file lock only when its flusher thread ends, a moment after the
    /// last handle drops: a reopen right after a drop waits for it (a bound, not a timing).
    fn open(&self) -> Arc<dyn Store> {
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
        loop {
            match SledStore::open(self.0.path(), 8 << 20) {
                Ok(s) => return Arc::new(s),
                Err(e) if e.to_string().contains("could not acquire lock") && std::time::Instant::now() < deadline => {
                    std::thread::sleep(std::time::Duration::from_millis(20))
                }
                Err(e) => panic!("open sled: {e}"),
            }
        }
    }
}
/// A fresh database on the server `PLACEDB_TEST_POSTGRES` names, dropped afterwards;
/// every `open` is a new store with new connections.
pub(crate) struct Postgres {
    admin: String,
    url: String,
    db: String,
}

impl Postgres {
    /// `None` (and a loud line) when `PLACEDB_TEST_POSTGRES` is not set.
    pub(crate) fn new() -> Option<Self> {
        let Ok(admin) = std::env::var("PLACEDB_TEST_POSTGRES") else {
            eprintln!(
                "SKIPPED: set PLACEDB_TEST_POSTGRES=postgres://USER@HOST:PORT/DB to run the PostgreSQL conformance tests"
            );
            return None;
        };
        let db = format!("placedb_t_{:016x}", rand::random::<u64>());
        let mut c = ::postgres::Client::connect(&admin, ::postgres::NoTls).expect("connect to PLACEDB_TEST_POSTGRES");
        c.batch_execute(&format!("CREATE DATABASE {db}")).unwrap();
        let url = with_database(&admin, &db);
        Some(Postgres { admin, url, db })
    }
}

/// `url` with its database name replaced (query parameters kept).
pub(super) fn with_database(url: &str, db: &str) -> String {
    let (base, query) = url.split_once('?').map_or((url, None), |(b, q)| (b, Some(q)));
    let host_end = base.find("://").map_or(0, |i| i + 3);
    let base = match base[host_end..].find('/') {
        Some(slash) => &base[..host_end + slash],
        None => base,
    };
    match query {
        Some(q) => format!("{base}/{db}?{q}"),
        None => format!("{base}/{db}"),
    }
}

impl Fixture for Postgres {
    fn open(&self) -> Arc<dyn Store> {
        Arc::new(PostgresStore::open(&format!("{}?pool_size=4", self.url)).unwrap())
    }
}

impl Drop for Postgres {
    fn drop(&mut self) {
        if let Ok(mut c) = ::postgres::Client::connect(&self.admin, ::postgres::NoTls) {
            let _ = c.batch_execute(&format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.db));
        }
    }
}

impl Fixture for Mem {
    fn open(&self) -> Arc<dyn Store> {
        self.0.clone()
    }
}

// ---- what the tests write ----

pub fn schema() -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        channels: vec![Channel::new("g", 2, Metric::L2)],
        vision: LocalSchema { descriptor_dim: 128, keypoint_dim: 2, ..Default::default() },
        lidar: LocalSchema { descriptor_dim: 32, keypoint_dim: 3, ..Default::default() },
        defaults: RerankParams { threshold: Some(3.5), ..Default::default() },
        lidar_encoders: Vec::new(),
    }
}

/// A map whose uid follows from its name, so that a test can name it with [`r`].
pub fn stored(name: &str) -> StoredMap {
    StoredMap { uid: uid_of(name), ..StoredMap::new(name, schema(), 42) }
}

pub fn uid_of(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ b as u64).wrapping_mul(0x100_0000_01b3)) | 1
}

/// The incarnation [`stored`] makes.
pub fn r(name: &str) -> MapRef<'_> {
    MapRef { name, uid: uid_of(name) }
}

/// A place with `rows` vision features (spanning many redb chunks at 300 rows).
pub fn place(id: u64, rows: usize) -> Place {
    let mut p = Place {
        id,
        robot_id: format!("r{}", id % 3),
        session_id: "s".into(),
        seq: id,
        stamp_ns: id as i64,
        ..Place::default()
    };
    p.globals.insert("g".into(), vec![id as f32, -1.5]);
    p.labels.insert("terrain".into(), "lava".into());
    p.vision.keypoints = (0..2 * rows).map(|i| (i as f32 * 0.37 + id as f32).sin()).collect();
    p.vision.descriptors = (0..128 * rows).map(|i| (i as f32 * 0.11 + id as f32).cos()).collect();
    p.lidar.keypoints = (0..3 * rows / 2).map(|i| i as f32 * 0.01).collect();
    p.lidar.descriptors = (0..32 * rows / 2).map(|i| i as f32 * -0.02).collect();
    p
}

pub fn meta(p: &Place) -> Place {
    Place { vision: Default::default(), lidar: Default::default(), ..p.clone() }
}

pub fn ev(seq: u64, kind: EventKind, id: u64, time_ns: i64) -> Event {
    Event { seq, kind, place_id: id, robot_id: format!("r{}", id % 3), time_ns, closure: None }
}

pub fn add(s: &dyn Store, map: &str, places: &[Place], first_seq: u64, time_ns: i64) -> u64 {
    let events: Vec<Event> =
        places.iter().enumerate().map(|(i, p)| ev(first_seq + i as u64, EventKind::Added, p.id, time_ns)).collect();
    let last = first_seq + places.len() as u64 - 1;
    let next_id = places.iter().map(|p| p.id + 1).max().unwrap();
    s.commit(
        r(map),
        &Commit { adds: places, deletes: &[], events: &events, next_id, last_seq: last, batches: &[], closures: &[] },
    )
    .unwrap();
    last
}
