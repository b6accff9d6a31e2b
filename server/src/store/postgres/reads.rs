//! The PostgreSQL store's reads: the queries, decoding rows into the store's types
//! (a bad record is `Corrupt`, naming the map and key), the paged walk of a map, and
//! `PostgresView`, the snapshot a `MapView` reads through.

use super::pool::{be, Conn, PgResult, Pool, Session};
use crate::model::Place;
use crate::store::records::{LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use crate::store::{BatchKey, MapRef, MapView, Result, StoreError, StoredMap, StoredRobot};
use postgres::Row;
use prost::Message;
use std::cell::RefCell;

/// Places read per round trip when walking a map.
pub(super) const PAGE: i64 = 512;

macro_rules! map_columns {
    () => {
        "SELECT m.name, m.uid, m.record, m.next_id, m.last_seq, m.importing, \
         coalesce((SELECT min(e.seq) FROM events e WHERE e.map_uid = m.uid), m.last_seq + 1), m.robots_gen FROM maps m"
    };
}
pub(super) const MAP: &str = concat!(map_columns!(), " WHERE m.name = $1 AND m.uid = $2");
pub(super) const MAPS: &str = concat!(map_columns!(), " ORDER BY m.name COLLATE \"C\"");
// Per-map rows are keyed by the incarnation's uid: one that is gone has none left.
pub(super) const GET_PLACE: &str =
    "SELECT p.id, p.record, NULL::bytea FROM places p WHERE p.map_uid = $1 AND p.id = $2";
pub(super) const GET_PLACE_LOCAL: &str = "SELECT p.id, p.record, l.record FROM places p \
     LEFT JOIN local_features l ON l.map_uid = p.map_uid AND l.id = p.id WHERE p.map_uid = $1 AND p.id = $2";
pub(super) const PLACES_BETWEEN: &str =
    "SELECT p.id, p.record, NULL::bytea FROM places p WHERE p.map_uid = $1 AND p.seq > $2 AND p.seq <= $3 ORDER BY p.seq";
pub(super) const PAGE_PLACES: &str = "SELECT p.id, p.record, NULL::bytea FROM places p \
     WHERE p.map_uid = $1 AND p.id > $2 ORDER BY p.id LIMIT $3";
pub(super) const PAGE_PLACES_LOCAL: &str = "SELECT p.id, p.record, l.record FROM places p \
     LEFT JOIN local_features l ON l.map_uid = p.map_uid AND l.id = p.id \
     WHERE p.map_uid = $1 AND p.id > $2 ORDER BY p.id LIMIT $3";
pub(super) const ROBOTS: &str = "SELECT r.record FROM robots r WHERE r.map_uid = $1 ORDER BY r.robot_id COLLATE \"C\"";

/// The uid as its BIGINT column holds it.
pub(super) fn uid(at: MapRef<'_>) -> i64 {
    at.uid as i64
}

pub(super) fn corrupt(map: &str, key: impl std::fmt::Display, reason: impl std::fmt::Display) -> StoreError {
    StoreError::Corrupt { map: map.to_string(), key: key.to_string(), reason: reason.to_string() }
}

pub(super) fn decode<M: Message + Default>(map: &str, key: impl std::fmt::Display, bytes: &[u8]) -> Result<M> {
    M::decode(bytes).map_err(|e| corrupt(map, key, e))
}

pub(super) fn stored_map(row: &Row) -> Result<StoredMap> {
    let name: String = row.get(0);
    let rec: MapRecord = decode(&name, "maps.record", row.get::<_, &[u8]>(2))?;
    let schema = rec.schema().ok_or_else(|| {
        corrupt(&name, "maps.record", "unknown metric, pooling, index or LiDAR encoder kind in schema")
    })?;
    Ok(StoredMap {
        schema,
        created_ns: rec.created_ns,
        uid: row.get::<_, i64>(1) as u64,
        next_id: row.get::<_, i64>(3) as u64,
        last_seq: row.get::<_, i64>(4) as u64,
        first_seq: row.get::<_, i64>(6) as u64,
        importing: row.get(5),
        robots_gen: row.get::<_, i64>(7) as u64,
        name,
    })
}

/// A place from `(id, record, local record or NULL)`.
pub(super) fn place_of(map: &str, row: &Row) -> Result<Place> {
    let id = row.get::<_, i64>(0);
    let mut place = decode::<PlaceRecord>(map, format_args!("place {id}"), row.get::<_, &[u8]>(1))?.into_place();
    if let Some(local) = row.get::<_, Option<&[u8]>>(2) {
        let key = format!("local {id}");
        decode::<LocalRecord>(map, &key, local)?.fill(&mut place).map_err(|r| corrupt(map, &key, r))?;
    }
    Ok(place)
}

pub(super) fn robot_of(map: &str, row: &Row) -> Result<StoredRobot> {
    let rec: RobotRecord = decode(map, "robot", row.get::<_, &[u8]>(0))?;
    let key = rec.robot_id.clone();
    rec.into_stored().map_err(|r| corrupt(map, key, r))
}

pub(super) fn read_place(
    s: &mut Session<'_>,
    at: MapRef<'_>,
    id: u64,
    with_local: bool,
) -> PgResult<Result<Option<Place>>> {
    let row = s.query_opt(if with_local { GET_PLACE_LOCAL } else { GET_PLACE }, &[&uid(at), &sql_u64(id)])?;
    Ok(row.map(|r| place_of(at.name, &r)).transpose())
}

/// Every closure of the map, in id order.
pub(super) fn read_closures(s: &mut Session<'_>, at: MapRef<'_>) -> PgResult<Result<Vec<crate::model::Closure>>> {
    let rows = s.query("SELECT c.id, c.record FROM closures c WHERE c.map_uid = $1 ORDER BY c.id", &[&uid(at)])?;
    Ok(rows
        .iter()
        .map(|r| {
            let key = format!("closure {}", r.get::<_, i64>(0));
            let rec: crate::store::closure_records::ClosureRecord = decode(at.name, &key, r.get::<_, &[u8]>(1))?;
            rec.closure().map_err(|e| corrupt(at.name, &key, e))
        })
        .collect())
}

pub(super) fn read_robots(s: &mut Session<'_>, at: MapRef<'_>) -> PgResult<Result<Vec<StoredRobot>>> {
    Ok(s.query(ROBOTS, &[&uid(at)])?.iter().map(|r| robot_of(at.name, r)).collect())
}

/// Every place of `map` in id order, a page per round trip (inside a snapshot, so the
/// pages agree with each other).
pub(super) fn walk(
    s: &mut Session<'_>,
    at: MapRef<'_>,
    with_local: bool,
    f: &mut dyn FnMut(u64, Result<Place>) -> Result<()>,
) -> PgResult<Result<()>> {
    let mut after = 0i64;
    loop {
        let rows = s.query(if with_local { PAGE_PLACES_LOCAL } else { PAGE_PLACES }, &[&uid(at), &after, &PAGE])?;
        for row in &rows {
            if let Err(e) = f(row.get::<_, i64>(0) as u64, place_of(at.name, row)) {
                return Ok(Err(e));
            }
        }
        match rows.last() {
            Some(last) if rows.len() as i64 == PAGE => after = last.get(0),
            _ => return Ok(Ok(())),
        }
    }
}

/// A `REPEATABLE READ READ ONLY` transaction on a connection of its own, ended (and
/// the connection given back) when the view is dropped.
pub(super) struct PostgresView<'a> {
    pub(super) pool: &'a Pool,
    pub(super) conn: RefCell<Option<Conn>>,
    pub(super) map: StoredMap,
}

impl PostgresView<'_> {
    fn with<T>(&self, f: impl FnOnce(&mut Session<'_>) -> PgResult<Result<T>>) -> Result<T> {
        let mut conn = self.conn.borrow_mut();
        let c = conn.as_mut().ok_or_else(|| StoreError::Backend("the view's connection failed".into()))?;
        match f(&mut c.session()) {
            Ok(r) => r,
            Err(e) => {
                if let Some(c) = conn.take() {
                    self.pool.discard(c);
                }
                Err(be(e))
            }
        }
    }
}

impl Drop for PostgresView<'_> {
    fn drop(&mut self) {
        if let Some(mut c) = self.conn.get_mut().take() {
            match c.batch("ROLLBACK") {
                Ok(()) => self.pool.put(c),
                Err(_) => self.pool.discard(c),
            }
        }
    }
}

impl MapView for PostgresView<'_> {
    fn map(&self) -> &StoredMap {
        &self.map
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        self.with(|s| read_robots(s, self.map.at()))
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        self.with(|s| walk(s, self.map.at(), with_local, &mut |_, p| p.and_then(&mut *f)))
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        self.with(|s| read_place(s, self.map.at(), id, with_local))
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        self.with(|s| read_closures(s, self.map.at()))
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        let name = &self.map.name;
        self.with(|s| {
            let rows = s.query("SELECT b.key, b.record FROM batches b WHERE b.map_uid = $1", &[&uid(self.map.at())])?;
            Ok(rows.iter().map(|r| BatchKey::decode(name, r.get::<_, &str>(0), r.get::<_, &[u8]>(1))).collect())
        })
    }
}

/// Ids and seqs stay below 2^63 (the engine refuses larger ids), so BIGINT holds them.
pub(super) fn sql_u64(v: u64) -> i64 {
    v.min(i64::MAX as u64) as i64
}
