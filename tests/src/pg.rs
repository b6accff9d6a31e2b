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

impl Db {
    /// Restarts the PostgreSQL server (`pg_ctlcluster 15 main restart`) where that works,
    /// unless `$env` is `sim`; otherwise terminates every connection to this database,
    /// which is what its clients see of a restart. Says which it did.
    pub fn restart_server(&self, env: &str) -> &'static str {
        if std::env::var(env).map_or(true, |v| v != "sim") {
            let restarted = std::process::Command::new("pg_ctlcluster").args(["15", "main", "restart"]).status();
            if restarted.is_ok_and(|s| s.success()) {
                return "PostgreSQL restarted";
            }
        }
        let stmt = format!(
            "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = '{}' AND pid <> pg_backend_pid()",
            self.name
        );
        sql(&self.admin, stmt);
        "every PostgreSQL connection terminated"
    }

    /// A map's last seq as the database holds it.
    pub fn map_last_seq(&self, map: &str) -> u64 {
        let (url, map) = (self.url.clone(), map.to_string());
        std::thread::spawn(move || {
            let mut c = postgres::Client::connect(&url, postgres::NoTls).expect("connect");
            let row = c.query_one("SELECT last_seq FROM maps WHERE name = $1", &[&map]).expect("the map's head");
            row.get::<_, i64>(0) as u64
        })
        .join()
        .unwrap()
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
