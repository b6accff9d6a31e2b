//! Which backend `--store` names and opening it: the one place that knows every backend.

use super::contract::{Result, Store, StoreError};
use super::{PostgresStore, RedbStore, SledStore};

/// Which backend `--store` names: an embedded one, or a PostgreSQL URL.
#[derive(Clone, PartialEq, Eq)]
pub enum Backend {
    Redb,
    Sled,
    /// `postgres://USER@HOST:PORT/DB` (or `postgresql://`), optionally `?pool_size=N`.
    Postgres(String),
}

impl std::fmt::Debug for Backend {
    /// Logged at start-up: a PostgreSQL URL is shown without its password.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Backend::Redb => f.write_str("Redb"),
            Backend::Sled => f.write_str("Sled"),
            Backend::Postgres(url) => {
                let shown = match (url.find("://"), url.rfind('@')) {
                    (Some(s), Some(at)) if at > s => match url[s + 3..at].split_once(':') {
                        Some((user, _)) => format!("{}{user}:***{}", &url[..s + 3], &url[at..]),
                        None => url.clone(),
                    },
                    _ => url.clone(),
                };
                write!(f, "Postgres({shown:?})")
            }
        }
    }
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "redb" => Ok(Backend::Redb),
            "sled" => Ok(Backend::Sled),
            other if other.starts_with("postgres://") || other.starts_with("postgresql://") => {
                Ok(Backend::Postgres(other.to_string()))
            }
            other => Err(format!(
                "unknown store {other:?}: expected redb (default), sled or a postgres://USER@HOST:PORT/DB URL"
            )),
        }
    }
}

/// The file redb keeps inside the data directory.
pub const REDB_FILE: &str = "placedb.redb";

/// Opens the chosen backend in `dir` (PostgreSQL keeps nothing there but the import
/// spool). A directory that holds the other embedded backend's data is refused with
/// what to do, rather than silently starting an empty map set.
pub fn open(backend: &Backend, dir: &std::path::Path, cache_bytes: u64) -> Result<Box<dyn Store>> {
    if let Backend::Postgres(url) = backend {
        return Ok(Box::new(PostgresStore::open(url)?));
    }
    let has_sled = dir.join("conf").is_file() && dir.join("db").is_file();
    let has_redb = dir.join(REDB_FILE).is_file();
    match backend {
        Backend::Redb if has_sled && !has_redb => Err(StoreError::Backend(format!(
            "{} holds a sled database: start with --store sled (PLACEDB_STORE=sled) to open it, and move maps to redb with `placedb-cli map export` / `map import`",
            dir.display()
        ))),
        Backend::Sled if has_redb && !has_sled => Err(StoreError::Backend(format!(
            "{} holds a redb database ({REDB_FILE}): start with --store redb (the default)",
            dir.display()
        ))),
        Backend::Redb => Ok(Box::new(RedbStore::open(&dir.join(REDB_FILE), cache_bytes)?)),
        Backend::Sled => Ok(Box::new(SledStore::open(dir, cache_bytes)?)),
        Backend::Postgres(_) => unreachable!("opened above"),
    }
}
