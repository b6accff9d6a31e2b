//! The schema and its migrations, applied at start-up in one transaction.

use super::super::{Result, StoreError};
use super::pool::{PgResult, Session};

/// Serialises the migrations of nodes that start together (an arbitrary constant).
const MIGRATION_LOCK: i64 = 0x0070_6c61_6365_6462;

/// Each entry is one schema version; never edit one that shipped, append a new one.
const MIGRATIONS: &[&str] = &[
    r#"
CREATE TABLE maps (
    name TEXT PRIMARY KEY,
    uid BIGINT NOT NULL UNIQUE,
    record BYTEA NOT NULL,
    next_id BIGINT NOT NULL,
    last_seq BIGINT NOT NULL,
    bytes BIGINT NOT NULL DEFAULT 0,
    importing BOOLEAN NOT NULL DEFAULT false
);
CREATE TABLE places (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    id BIGINT NOT NULL,
    seq BIGINT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, id)
);
CREATE INDEX places_by_seq ON places (map_uid, seq);
CREATE TABLE local_features (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    id BIGINT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, id)
);
ALTER TABLE local_features ALTER COLUMN record SET STORAGE EXTERNAL;
CREATE TABLE events (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    seq BIGINT NOT NULL,
    time_ns BIGINT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, seq)
);
CREATE TABLE robots (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    robot_id TEXT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, robot_id)
);
"#,
    r#"
CREATE TABLE batches (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    key TEXT NOT NULL,
    time_ns BIGINT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, key)
);
"#,
    // Bumped by every robot registration and revocation, so that following nodes see
    // a change of robots in the map heads they already poll.
    r#"
ALTER TABLE maps ADD COLUMN robots_gen BIGINT NOT NULL DEFAULT 0;
"#,
    // Loop closures, each as of its latest change (its history is in the event log).
    r#"
CREATE TABLE closures (
    map_uid BIGINT NOT NULL REFERENCES maps (uid) ON DELETE CASCADE,
    id BIGINT NOT NULL,
    record BYTEA NOT NULL,
    PRIMARY KEY (map_uid, id)
);
"#,
];

/// Applies the migrations this database lacks; refuses a schema newer than this build.
pub fn migrate(s: &mut Session<'_>) -> PgResult<Result<()>> {
    s.c.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])?;
    s.c.batch_execute("CREATE TABLE IF NOT EXISTS placedb_schema_version (version INT NOT NULL)")?;
    let have: Option<i32> = s.c.query_one("SELECT max(version) FROM placedb_schema_version", &[])?.get(0);
    let have = have.unwrap_or(0) as usize;
    if have > MIGRATIONS.len() {
        return Ok(Err(StoreError::Backend(format!(
            "the database's schema is version {have}, newer than this placedb knows ({}): upgrade placedb",
            MIGRATIONS.len()
        ))));
    }
    for (i, m) in MIGRATIONS.iter().enumerate().skip(have) {
        s.c.batch_execute(m)?;
        s.c.execute("INSERT INTO placedb_schema_version (version) VALUES ($1)", &[&(i as i32 + 1)])?;
        tracing::info!(version = i + 1, "PostgreSQL schema migrated");
    }
    Ok(Ok(()))
}
