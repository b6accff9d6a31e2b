//! The PostgreSQL backend: `--store postgres://USER@HOST:PORT/DB` (or `postgresql://`).
//! One node for now (issue #15); the schema is laid out for several nodes on one
//! database.
//!
//! Client: the synchronous `postgres` crate. The [`Store`] trait is blocking and is
//! called from `spawn_blocking` and engine threads, so a blocking client fits it without
//! a runtime of our own; `postgres` wraps `tokio-postgres` with a current-thread runtime
//! per connection, polled only while a call runs. Such a connection must not be dropped
//! inside an async context (its `Drop` blocks on that runtime), so the pool drops its
//! idle connections on a plain thread. A small pool (`Pool`) keeps at most `pool_size`
//! connections (URL parameter `pool_size`, default 16, stripped before the URL is
//! handed to the driver), each with its own prepared-statement cache. A connection that
//! failed (I/O, closed, FATAL) is dropped and the next call connects afresh; a read, or
//! a write whose `BEGIN` failed, is retried once on a new connection. Connections idle
//! for over a second are checked (`is_valid`) before reuse, so a PostgreSQL restart
//! costs a reconnect, not an error.
//!
//! Schema (`MIGRATIONS`, applied at start-up in one transaction under an advisory lock,
//! the version recorded in `placedb_schema_version`): `maps` (name → uid, `MapRecord`,
//! counters, byte count, importing flag) and, keyed by the map's uid so that a map
//! deleted and created again never sees old rows (and a node with a stale uid cannot
//! write into the new incarnation), `places` ((uid, id) → seq, `PlaceRecord`; index on
//! (uid, seq)), `local_features` ((uid, id) → one `LocalRecord` per place, STORAGE
//! EXTERNAL: TOAST stores it out of line without trying to compress float data),
//! `events` ((uid, seq) → time, `EventRecord`) and `robots` ((uid, robot id) →
//! `RobotRecord`). The per-map tables reference `maps(uid)` ON DELETE CASCADE, so a
//! DeleteMap is one statement. Records are the prost records the embedded stores use.
//!
//! Semantics: every `stage` is one committed transaction (durable: the connection sets
//! `synchronous_commit = on`), so `sync` has nothing left to do; a stage takes its map
//! row `FOR UPDATE`, which orders writers of one map. A [`MapView`] holds a
//! `REPEATABLE READ READ ONLY` transaction on a connection of its own.

mod listen;
mod pool;
mod reads;
mod schema;
mod tls;

use super::records::{EventRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use super::{BatchKey, Commit, Event, MapRef, MapView, Result, SharedStore, Store, StoreError, StoredMap, StoredRobot};
use crate::model::Place;
use pool::{be, Conn, Mode, Pool, SNAPSHOT};
use postgres::Config;
use prost::Message;
use reads::{
    corrupt, decode, place_of, read_place, read_robots, robot_of, sql_u64, stored_map, uid, walk, PostgresView, MAP,
    MAPS,
};
use std::cell::RefCell;
use std::time::Duration;

/// The incarnation's map row, locked: writers of one map (on any node) go one at a time,
/// and a writer holding an incarnation that was deleted (or replaced) finds no row.
const LOCK_MAP: &str = "SELECT last_seq, importing FROM maps WHERE uid = $1 AND name = $2 FOR UPDATE";
/// An unfinished import older than this (6 h) is taken for one whose node died.
const STALE_IMPORT_S: f64 = 6.0 * 3600.0;

fn now_ns() -> i64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos() as i64)
}

/// The channel every change notifies (payload: the map's name), for nodes that follow:
/// commits, map creation, import and deletion, robot registration and revocation.
const CHANNEL: &str = "placedb_changes";
/// Delivered when the transaction that runs it commits.
const NOTIFY: &str = "SELECT pg_notify($1, $2)";

fn no_map(map: &str) -> StoreError {
    StoreError::NoMap(map.to_string())
}

/// Key plus value bytes of a row, for the map's byte count (as the redb store counts).
fn row_bytes(key: usize, value: &[u8]) -> i64 {
    (key + value.len()) as i64
}

pub struct PostgresStore {
    pool: Pool,
    /// How to reach the database again, for the `LISTEN` connection.
    config: Config,
    tls: tls::Tls,
    /// A connection of its own that `LISTEN`s on [`CHANNEL`]; made on first wait.
    listener: std::sync::Mutex<Option<postgres::Client>>,
}

impl PostgresStore {
    /// Connects to `url` (which may carry a `pool_size` parameter) and brings the
    /// schema up to date.
    pub fn open(url: &str) -> Result<Self> {
        let (url, max) = pool::split_pool_size(url).map_err(StoreError::Backend)?;
        let (url, ca) = pool::take_param(&url, "ssl_ca");
        let mut config: Config = url.parse().map_err(be)?;
        let tls =
            tls::Tls::for_url(&mut config, ca.as_deref().map(std::path::Path::new)).map_err(StoreError::Backend)?;
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(10));
        }
        config.application_name("placedb");
        let store = PostgresStore {
            pool: Pool::new(config.clone(), tls.clone(), max),
            config,
            tls,
            listener: std::sync::Mutex::new(None),
        };
        store.pool.run_r(Mode::Write, schema::migrate)?;
        Ok(store)
    }

    /// A connection in a snapshot transaction, for a view or a walk of a map.
    fn snapshot(&self) -> Result<Conn> {
        let mut conn = self.pool.get()?;
        match conn.batch(SNAPSHOT) {
            Ok(()) => Ok(conn),
            Err(e) => {
                self.pool.discard(conn);
                Err(be(e))
            }
        }
    }
}

/// After `n` robot rows changed: the map's robot generation moves on and the others are
/// told, in the same transaction, so that every node re-checks its open robot streams.
fn robots_changed(s: &mut pool::Session<'_>, at: MapRef<'_>, n: u64) -> pool::PgResult<()> {
    if n > 0 {
        s.execute("UPDATE maps SET robots_gen = robots_gen + 1 WHERE uid = $1", &[&uid(at)])?;
        s.execute(NOTIFY, &[&CHANNEL, &at.name])?;
    }
    Ok(())
}

impl Store for PostgresStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        let rows = self.pool.run(Mode::Read, |s| s.query(MAPS, &[]))?;
        let mut out = Vec::new();
        for row in &rows {
            let map = stored_map(row)?;
            if map.importing {
                // An import that never finished was never visible, so it goes; but another
                // node may be running it now, so only once it is older than any import
                // takes (its creation time is when the import began).
                let age_s = (now_ns() - map.created_ns) as f64 / 1e9;
                if age_s > STALE_IMPORT_S {
                    tracing::warn!(map = map.name, age_s, "dropping a snapshot import that did not finish");
                    self.delete_map(map.at())?;
                }
            } else {
                out.push(map);
            }
        }
        Ok(out)
    }

    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        let rec = MapRecord { uid: map.uid, ..MapRecord::new(&map.name, &map.schema, map.created_ns) };
        let rec = rec.encode_to_vec();
        let n = self.pool.run(Mode::Write, |s| {
            let n = s.execute(
                "INSERT INTO maps (name, uid, record, next_id, last_seq, importing) VALUES ($1, $2, $3, $4, $5, $6) \
                 ON CONFLICT (name) DO NOTHING",
                &[&map.name, &(map.uid as i64), &rec, &sql_u64(map.next_id), &sql_u64(map.last_seq), &map.importing],
            )?;
            s.execute(NOTIFY, &[&CHANNEL, &map.name])?;
            Ok(n)
        })?;
        Ok(n == 1)
    }

    fn finish_import(&self, at: MapRef<'_>) -> Result<()> {
        let n = self.pool.run(Mode::Write, |s| {
            let n =
                s.execute("UPDATE maps SET importing = false WHERE uid = $1 AND name = $2", &[&uid(at), &at.name])?;
            s.execute(NOTIFY, &[&CHANNEL, &at.name])?;
            Ok(n)
        })?;
        if n == 0 {
            return Err(StoreError::Backend(format!("map {:?} vanished during import", at.name)));
        }
        Ok(())
    }

    fn delete_map(&self, at: MapRef<'_>) -> Result<bool> {
        // Every per-map row goes with it (ON DELETE CASCADE), in the same transaction.
        let n = self.pool.run(Mode::Write, |s| {
            let n = s.execute("DELETE FROM maps WHERE uid = $1 AND name = $2", &[&uid(at), &at.name])?;
            s.execute(NOTIFY, &[&CHANNEL, &at.name])?;
            Ok(n)
        })?;
        Ok(n == 1)
    }

    fn for_each_place(&self, map: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        let mut conn = self.snapshot()?;
        let walked = walk(&mut conn.session(), map, false, &mut |id, p| {
            f(id, p);
            Ok(())
        });
        match walked.and_then(|r| conn.batch("COMMIT").map(|_| r)) {
            Ok(r) => {
                self.pool.put(conn);
                r
            }
            Err(e) => {
                self.pool.discard(conn);
                Err(be(e))
            }
        }
    }

    fn get_place(&self, map: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        self.pool.run_r(Mode::Read, |s| read_place(s, map, id, with_local))
    }

    fn places_between(&self, map: MapRef<'_>, after_seq: u64, upto_seq: u64) -> Result<Vec<Place>> {
        // A range of the (map_uid, seq) index: one read, however large the table.
        let (after, upto) = (sql_u64(after_seq), sql_u64(upto_seq));
        let rows = self.pool.run(Mode::Read, |s| s.query(reads::PLACES_BETWEEN, &[&uid(map), &after, &upto]))?;
        rows.iter().map(|r| place_of(map.name, r)).collect()
    }

    fn stage(&self, at: MapRef<'_>, c: &Commit<'_>) -> Result<()> {
        let map = at.name;
        // Encoded once, outside the transaction (a retry after a failed BEGIN reuses it).
        let ids: Vec<i64> = c.adds.iter().map(|p| p.id as i64).collect();
        let seqs: Vec<i64> = c.adds.iter().map(|p| p.seq as i64).collect();
        let recs: Vec<Vec<u8>> = c.adds.iter().map(|p| PlaceRecord::from_place(p).encode_to_vec()).collect();
        let (mut local_ids, mut locals, mut bare) = (Vec::new(), Vec::new(), Vec::new());
        for p in c.adds {
            match LocalRecord::from_place(p) {
                Some(l) => {
                    local_ids.push(p.id as i64);
                    locals.push(l.encode_to_vec());
                }
                None => bare.push(p.id as i64),
            }
        }
        let ev_seqs: Vec<i64> = c.events.iter().map(|e| e.seq as i64).collect();
        let ev_times: Vec<i64> = c.events.iter().map(|e| e.time_ns).collect();
        let ev_recs: Vec<Vec<u8>> = c.events.iter().map(|e| EventRecord::new(e).encode_to_vec()).collect();
        let deletes: Vec<i64> = c.deletes.iter().map(|&id| sql_u64(id)).collect();
        let cl_ids: Vec<i64> = c.closures.iter().map(|cl| sql_u64(cl.id)).collect();
        let cl_recs: Vec<Vec<u8>> =
            c.closures.iter().map(|cl| super::closure_records::ClosureRecord::of(cl).encode_to_vec()).collect();
        let delta: i64 = recs.iter().map(|r| row_bytes(16, r)).sum::<i64>()
            + locals.iter().map(|r| row_bytes(16, r)).sum::<i64>()
            + ev_recs.iter().map(|r| row_bytes(16, r)).sum::<i64>();
        self.pool.run_r(Mode::Write, |s| {
            let uid = uid(at);
            let Some(row) = s.query_opt(LOCK_MAP, &[&uid, &map])? else { return Ok(Err(no_map(map))) };
            // Under the row lock: the log must continue where this node saw it end, or
            // another node wrote in between (its ids and seqs may be the ones we chose).
            let (stored_seq, importing): (i64, bool) = (row.get(0), row.get(1));
            if let Some(first) = c.events.first() {
                if !importing && stored_seq as u64 + 1 != first.seq {
                    return Ok(Err(StoreError::Conflict(map.to_string())));
                }
            }
            if !ids.is_empty() {
                s.execute(
                    "INSERT INTO places (map_uid, id, seq, record) SELECT $1::int8, * FROM unnest($2::int8[], $3::int8[], $4::bytea[]) \
                     ON CONFLICT (map_uid, id) DO UPDATE SET seq = excluded.seq, record = excluded.record",
                    &[&uid, &ids, &seqs, &recs],
                )?;
            }
            if !local_ids.is_empty() {
                s.execute(
                    "INSERT INTO local_features (map_uid, id, record) SELECT $1::int8, * FROM unnest($2::int8[], $3::bytea[]) \
                     ON CONFLICT (map_uid, id) DO UPDATE SET record = excluded.record",
                    &[&uid, &local_ids, &locals],
                )?;
            }
            // A place stored again without local features loses the old ones (and deletes
            // give their bytes back).
            let mut freed = 0i64;
            for gone in [&bare, &deletes] {
                if gone.is_empty() {
                    continue;
                }
                let del_local = s.query_one(
                    "WITH d AS (DELETE FROM local_features WHERE map_uid = $1 AND id = ANY($2::int8[]) RETURNING octet_length(record) AS n) \
                     SELECT coalesce(sum(n + 16), 0)::int8 FROM d",
                    &[&uid, gone],
                )?;
                freed += del_local.get::<_, i64>(0);
            }
            if !deletes.is_empty() {
                let del = s.query_one(
                    "WITH d AS (DELETE FROM places WHERE map_uid = $1 AND id = ANY($2::int8[]) RETURNING octet_length(record) AS n) \
                     SELECT coalesce(sum(n + 16), 0)::int8 FROM d",
                    &[&uid, &deletes],
                )?;
                freed += del.get::<_, i64>(0);
            }
            if !ev_seqs.is_empty() {
                s.execute(
                    "INSERT INTO events (map_uid, seq, time_ns, record) SELECT $1::int8, * FROM unnest($2::int8[], $3::int8[], $4::bytea[])",
                    &[&uid, &ev_seqs, &ev_times, &ev_recs],
                )?;
            }
            if !cl_ids.is_empty() {
                s.execute(
                    "INSERT INTO closures (map_uid, id, record) SELECT $1::int8, * FROM unnest($2::int8[], $3::bytea[]) \
                     ON CONFLICT (map_uid, id) DO UPDATE SET record = excluded.record",
                    &[&uid, &cl_ids, &cl_recs],
                )?;
            }
            // Under the map row's lock, like the seq check: a key another node stored
            // first is found by the engine's lookup after the Conflict catch-up.
            for b in c.batches {
                s.execute(
                    "INSERT INTO batches (map_uid, key, time_ns, record) VALUES ($1, $2, $3, $4)",
                    &[&uid, &b.key, &b.time_ns, &b.encode()],
                )?;
            }
            s.execute(
                "UPDATE maps SET next_id = greatest(next_id, $2), last_seq = $3, bytes = greatest(bytes + $4, 0) WHERE uid = $1",
                &[&uid, &sql_u64(c.next_id), &sql_u64(c.last_seq), &(delta - freed)],
            )?;
            // Delivered at commit, to every node listening.
            s.execute(NOTIFY, &[&CHANNEL, &map])?;
            Ok(Ok(()))
        })
    }

    fn sync(&self) -> Result<()> {
        // Every stage was a committed transaction with synchronous_commit on.
        Ok(())
    }

    fn events(&self, at: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        let map = at.name;
        let rows = self.pool.run(Mode::Read, |s| {
            s.query(
                "SELECT e.seq, e.record FROM events e WHERE e.map_uid = $1 AND e.seq > $2 ORDER BY e.seq LIMIT $3",
                &[&uid(at), &sql_u64(after_seq), &(limit.min(i64::MAX as usize) as i64)],
            )
        })?;
        rows.iter()
            .map(|r| {
                let seq = r.get::<_, i64>(0) as u64;
                let rec: EventRecord = decode(map, format_args!("event {seq}"), r.get::<_, &[u8]>(1))?;
                rec.into_event(seq).map_err(|e| corrupt(map, format_args!("event {seq}"), e))
            })
            .collect()
    }

    fn trim_events(&self, at: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        self.pool.run_r(Mode::Write, |s| {
            let uid = uid(at);
            let Some(row) = s.query_opt(LOCK_MAP, &[&uid, &at.name])? else { return Ok(Err(no_map(at.name))) };
            let last_seq: i64 = row.get(0);
            // The oldest event kept: the first neither below the count bound nor known old.
            let keep = s.query_opt(
                "SELECT seq FROM events WHERE map_uid = $1 AND seq >= $2 AND (time_ns = 0 OR time_ns >= $3) \
                 ORDER BY seq LIMIT 1",
                &[&uid, &sql_u64(below_seq), &older_than_ns],
            )?;
            let keep: i64 = keep.map_or(last_seq + 1, |r| r.get(0));
            let freed = s.query_one(
                "WITH d AS (DELETE FROM events WHERE map_uid = $1 AND seq < $2 RETURNING octet_length(record) AS n) \
                 SELECT coalesce(sum(n + 16), 0)::int8 FROM d",
                &[&uid, &keep],
            )?;
            s.execute(
                "UPDATE maps SET bytes = greatest(bytes - $2, 0) WHERE uid = $1",
                &[&uid, &freed.get::<_, i64>(0)],
            )?;
            Ok(Ok(keep as u64))
        })
    }

    fn closures(&self, at: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        self.pool.run_r(Mode::Read, |s| reads::read_closures(s, at))
    }

    fn batch(&self, at: MapRef<'_>, key: &str) -> Result<Option<BatchKey>> {
        let row = self.pool.run(Mode::Read, |s| {
            s.query_opt("SELECT b.record FROM batches b WHERE b.map_uid = $1 AND b.key = $2", &[&uid(at), &key])
        })?;
        row.map(|r| BatchKey::decode(at.name, key, r.get::<_, &[u8]>(0))).transpose()
    }

    fn trim_batches(&self, at: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        // The newest `keep` stay: a row goes if it sorts below the keep-th newest (by time,
        // then key; none when there are fewer) and is older than the cutoff.
        let offset = keep.saturating_sub(1).min(i64::MAX as usize) as i64;
        // The keep-th newest is found once (a CTE, not a subquery per row).
        let n = self.pool.run(Mode::Write, |s| {
            s.execute(
                "WITH edge AS (SELECT b.time_ns, b.key FROM batches b WHERE b.map_uid = $1 \
                          ORDER BY b.time_ns DESC, b.key DESC OFFSET $3 LIMIT 1) \
                 DELETE FROM batches b USING edge WHERE b.map_uid = $1 AND b.time_ns < $2 \
                 AND (b.time_ns, b.key) < (edge.time_ns, edge.key)",
                &[&uid(at), &older_than_ns, &offset],
            )
        })?;
        Ok(n as usize)
    }

    fn bytes_on_disk(&self, at: MapRef<'_>) -> Result<u64> {
        let row = self.pool.run(Mode::Read, |s| s.query_opt("SELECT bytes FROM maps WHERE uid = $1", &[&uid(at)]))?;
        Ok(row.map_or(0, |r| r.get::<_, i64>(0) as u64))
    }

    fn view(&self, at: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        let mut conn = self.snapshot()?;
        // The first read fixes the snapshot: the view sees the map as of now.
        let row = conn.session().query_opt(MAP, &[&at.name, &uid(at)]);
        match row {
            Ok(Some(row)) => match stored_map(&row) {
                Ok(m) => Ok(Some(Box::new(PostgresView { pool: &self.pool, conn: RefCell::new(Some(conn)), map: m }))),
                Err(e) => {
                    let _ = conn.batch("ROLLBACK");
                    self.pool.put(conn);
                    Err(e)
                }
            },
            Ok(None) => {
                let _ = conn.batch("ROLLBACK");
                self.pool.put(conn);
                Ok(None)
            }
            Err(e) => {
                self.pool.discard(conn);
                Err(be(e))
            }
        }
    }

    fn consistent_views(&self) -> bool {
        true
    }

    fn put_robot(&self, at: MapRef<'_>, r: &StoredRobot) -> Result<bool> {
        let rec = RobotRecord::new(r).encode_to_vec();
        self.pool.run_r(Mode::Write, |s| {
            let uid = uid(at);
            if s.query_opt(LOCK_MAP, &[&uid, &at.name])?.is_none() {
                return Ok(Err(no_map(at.name)));
            }
            let n = s.execute(
                "INSERT INTO robots (map_uid, robot_id, record) VALUES ($1, $2, $3) ON CONFLICT (map_uid, robot_id) DO NOTHING",
                &[&uid, &r.robot_id, &rec],
            )?;
            robots_changed(s, at, n)?;
            Ok(Ok(n == 1))
        })
    }

    fn get_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        let row = self.pool.run(Mode::Read, |s| {
            s.query_opt(
                "SELECT r.record FROM robots r WHERE r.map_uid = $1 AND r.robot_id = $2",
                &[&uid(at), &robot_id],
            )
        })?;
        row.map(|r| robot_of(at.name, &r)).transpose()
    }

    fn robots(&self, map: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        self.pool.run_r(Mode::Read, |s| read_robots(s, map))
    }

    fn delete_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<bool> {
        let n = self.pool.run(Mode::Write, |s| {
            let n = s.execute("DELETE FROM robots WHERE map_uid = $1 AND robot_id = $2", &[&uid(at), &robot_id])?;
            robots_changed(s, at, n)?;
            Ok(n)
        })?;
        Ok(n == 1)
    }

    fn shared(&self) -> Option<&dyn SharedStore> {
        Some(self)
    }
}

impl SharedStore for PostgresStore {
    fn heads(&self) -> Result<Vec<StoredMap>> {
        let rows = self.pool.run(Mode::Read, |s| s.query(MAPS, &[]))?;
        let maps = rows.iter().map(stored_map).collect::<Result<Vec<_>>>()?;
        Ok(maps.into_iter().filter(|m| !m.importing).collect())
    }

    fn last_seq(&self, at: MapRef<'_>) -> Result<Option<u64>> {
        let row =
            self.pool.run(Mode::Read, |s| s.query_opt("SELECT last_seq FROM maps WHERE uid = $1", &[&uid(at)]))?;
        Ok(row.map(|r| r.get::<_, i64>(0) as u64))
    }

    fn wait_for_change(&self, timeout: Duration) {
        self.wait_for_notification(timeout)
    }
}
