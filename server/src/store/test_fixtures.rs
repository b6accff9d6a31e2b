//! The conformance suite's backends: each opens a store over the same state as often as
//! a test asks (a real reopen for the disk backends; PostgreSQL on a database of its own).

use crate::store::{MemStore, PostgresStore, RedbStore, SledStore, Store};
use std::sync::Arc;

/// Opens a backend over the same state as often as a test asks: a real reopen of the
/// same directory for the disk backends, the same instance for the in-memory one.
pub trait Fixture {
    fn open(&self) -> Arc<dyn Store>;
}

pub(super) struct Redb(pub tempfile::TempDir);
pub(super) struct Sled(pub tempfile::TempDir);
pub(super) struct Mem(pub Arc<MemStore>);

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
