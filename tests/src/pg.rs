//! A database of its own for each PostgreSQL end-to-end test, on the server that
//! `PLACEDB_TEST_POSTGRES` names (e.g. `postgres://root@127.0.0.1:5432/test`), dropped
//! afterwards. Without the variable, [`Db::new`] says SKIPPED on stderr and the test passes.

/// A fresh database, dropped with this value.
pub struct Db {
    /// The URL of `PLACEDB_TEST_POSTGRES` (where databases are created and dropped).
    pub admin: String,
    pub name: String,
    /// The URL of this database, for `--store`.
    pub url: String,
}

impl Db {
    pub fn new() -> Option<Db> {
        let Ok(admin) = std::env::var("PLACEDB_TEST_POSTGRES") else {
            eprintln!(
                "SKIPPED: set PLACEDB_TEST_POSTGRES=postgres://USER@HOST:PORT/DB to run the PostgreSQL end-to-end tests"
            );
            return None;
        };
        let name = format!("placedb_e2e_{:016x}", rand::random::<u64>());
        sql(&admin, format!("CREATE DATABASE {name}"));
        let base = admin.split('?').next().unwrap();
        let url = format!("{}/{name}", &base[..base.rfind('/').expect("a URL ending in /DB")]);
        Some(Db { admin, name, url })
    }
}

impl Drop for Db {
    fn drop(&mut self) {
        sql(&self.admin, format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name));
    }
}

/// One statement on its own thread (the sync client must not block a tokio worker).
pub fn sql(url: &str, stmt: String) {
    let url = url.to_string();
    std::thread::spawn(move || {
        let mut c = postgres::Client::connect(&url, postgres::NoTls).expect("connect to PLACEDB_TEST_POSTGRES");
        c.batch_execute(&stmt).unwrap_or_else(|e| panic!("{stmt}: {e}"));
    })
    .join()
    .unwrap();
}

/// Waits until `node` knows map `map` with at least `seq` applied (a bound on a hang,
/// not a timing: how fresh a follower is depends on the machine).
pub async fn applied(node: &placedb_client::Client, map: &str, seq: u64) -> placedb_client::pb::MapInfo {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    loop {
        if let Ok(info) = node.get_map(map).await {
            if info.last_seq >= seq {
                return info;
            }
        }
        assert!(std::time::Instant::now() < deadline, "the node did not apply seq {seq} of {map} within 30 s");
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}
