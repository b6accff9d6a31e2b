//! The read side of the redb store: catalog entries, places (with their chunked local
//! features), robots, and the isolated view a snapshot export reads from.

use super::tables::{be, corrupt, decode, Names, HEADERS};
use crate::model::Place;
use crate::store::records::{HeaderRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use crate::store::{BatchKey, MapView, Result, StoredMap, StoredRobot};
use redb::{ReadTransaction, ReadableTable};

/// The map's catalog entry and counters as of `tx`.
pub(super) fn stored_map(tx: &ReadTransaction, name: &str, rec: &[u8]) -> Result<StoredMap> {
    let rec: MapRecord = decode(name, "catalog", rec)?;
    let headers = tx.open_table(HEADERS).map_err(be)?;
    let header: HeaderRecord = match headers.get(name).map_err(be)? {
        Some(v) => decode(name, "header", v.value())?,
        None => return Err(corrupt(name, "header", "missing")),
    };
    let n = Names::of(name);
    let first_seq = tx.open_table(n.events()).map_err(be)?.first().map_err(be)?.map(|(k, _)| k.value());
    rec.into_stored(&header, first_seq).map_err(|r| corrupt(name, "catalog", r))
}

/// A table that files of older versions may lack: `None` then.
fn optional<K: redb::Key + 'static, V: redb::Value + 'static>(
    tx: &ReadTransaction,
    def: redb::TableDefinition<'_, K, V>,
) -> Result<Option<redb::ReadOnlyTable<K, V>>> {
    match tx.open_table(def) {
        Ok(t) => Ok(Some(t)),
        Err(redb::TableError::TableDoesNotExist(_)) => Ok(None),
        Err(e) => Err(be(e)),
    }
}

/// The idempotency key `key` of `map` as of `tx`, if stored.
pub(super) fn batch_of(tx: &ReadTransaction, map: &str, key: &str) -> Result<Option<BatchKey>> {
    let Some(table) = optional(tx, Names::of(map).batches())? else { return Ok(None) };
    let found = table.get(key).map_err(be)?;
    found.map(|v| BatchKey::decode(map, key, v.value())).transpose()
}

/// Every idempotency key of `map` as of `tx` (none in files of older versions).
pub(super) fn batches_of(tx: &ReadTransaction, map: &str) -> Result<Vec<BatchKey>> {
    let Some(table) = optional(tx, Names::of(map).batches())? else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for kv in table.iter().map_err(be)? {
        let (k, v) = kv.map_err(be)?;
        out.push(BatchKey::decode(map, k.value(), v.value())?);
    }
    Ok(out)
}

/// Every closure of `map` as of `tx`, in id order (none in files of older versions).
pub(super) fn closures_of(tx: &ReadTransaction, map: &str) -> Result<Vec<crate::model::Closure>> {
    let Some(table) = optional(tx, Names::of(map).closures())? else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for kv in table.iter().map_err(be)? {
        let (k, v) = kv.map_err(be)?;
        let what = format_args!("closure {}", k.value());
        let rec: crate::store::closure_records::ClosureRecord = decode(map, what, v.value())?;
        out.push(rec.closure().map_err(|r| corrupt(map, format_args!("closure {}", k.value()), r))?);
    }
    Ok(out)
}

pub(super) fn read_place(tx: &ReadTransaction, map: &str, id: u64, with_local: bool) -> Result<Option<Place>> {
    let n = Names::of(map);
    let places = tx.open_table(n.places()).map_err(be)?;
    let Some(v) = places.get(id).map_err(be)? else { return Ok(None) };
    let mut place = decode::<PlaceRecord>(map, format_args!("place {id}"), v.value())?.into_place();
    if with_local {
        fill_local(tx, &n, map, &mut place)?;
    }
    Ok(Some(place))
}

fn fill_local(tx: &ReadTransaction, n: &Names, map: &str, place: &mut Place) -> Result<()> {
    let local = tx.open_table(n.local()).map_err(be)?;
    let mut bytes = Vec::new();
    for kv in local.range((place.id, 0)..=(place.id, u32::MAX)).map_err(be)? {
        let (_, v) = kv.map_err(be)?;
        bytes.extend_from_slice(v.value());
    }
    if !bytes.is_empty() {
        let key = format!("local {}", place.id);
        decode::<LocalRecord>(map, &key, &bytes)?.fill(place).map_err(|r| corrupt(map, &key, r))?;
    }
    Ok(())
}

pub(super) fn robot(map: &str, v: &[u8]) -> Result<StoredRobot> {
    let rec: RobotRecord = decode(map, "robot", v)?;
    let key = rec.robot_id.clone();
    rec.into_stored().map_err(|r| corrupt(map, key, r))
}

pub(super) fn robots_of(tx: &ReadTransaction, map: &str) -> Result<Vec<StoredRobot>> {
    let n = Names::of(map);
    let table = tx.open_table(n.robots()).map_err(be)?;
    let mut out = Vec::new();
    for kv in table.iter().map_err(be)? {
        out.push(robot(map, kv.map_err(be)?.1.value())?);
    }
    Ok(out)
}

/// One read transaction: redb's MVCC keeps what it sees fixed while writers go on.
pub(super) struct RedbView {
    pub(super) tx: ReadTransaction,
    pub(super) map: StoredMap,
}

impl MapView for RedbView {
    fn map(&self) -> &StoredMap {
        &self.map
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        robots_of(&self.tx, &self.map.name)
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        let name = &self.map.name;
        let n = Names::of(name);
        for kv in self.tx.open_table(n.places()).map_err(be)?.iter().map_err(be)? {
            let (k, v) = kv.map_err(be)?;
            let mut place = decode::<PlaceRecord>(name, format_args!("place {}", k.value()), v.value())?.into_place();
            if with_local {
                fill_local(&self.tx, &n, name, &mut place)?;
            }
            f(place)?;
        }
        Ok(())
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        read_place(&self.tx, &self.map.name, id, with_local)
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        batches_of(&self.tx, &self.map.name)
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        closures_of(&self.tx, &self.map.name)
    }
}
