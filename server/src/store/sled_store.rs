//! The sled backend.
//!
//! Layout: tree `catalog` maps a map name to its `MapRecord`. Each map has its own tree
//! `map/<name>` holding, under one-byte prefixes, `h` → `HeaderRecord` (counters),
//! `p<id>` → `PlaceRecord`, `l<id>` → `LocalRecord`, `e<seq>` → `EventRecord`,
//! `r<robot id bytes>` → `RobotRecord`, with big-endian integers so keys sort
//! numerically. A commit touches only the map's own tree, so one `apply_batch` makes it atomic.

use super::records::{EventRecord, HeaderRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use super::{BatchKey, Commit, Event, MapRef, MapView, Result, Store, StoreError, StoredMap, StoredRobot};
use crate::model::Place;
use crate::sync::Locked;
use prost::Message;
use std::path::Path;

const CATALOG: &str = "catalog";
const HEADER: &[u8] = b"h";
const PLACE: u8 = b'p';
const LOCAL: u8 = b'l';
const EVENT: u8 = b'e';
const ROBOT: u8 = b'r';
/// `b` + idempotency key → [`BatchKey::encode`].
const BATCH: u8 = b'b';
/// `c` + closure id → `ClosureRecord`.
const CLOSURE: u8 = b'c';

pub struct SledStore {
    db: sled::Db,
    catalog: sled::Tree,
    /// Bytes (keys + values) per map, counted by one scan on first use and kept up to
    /// date by every change after it, so stats never re-read a map's blobs.
    sizes: std::sync::Mutex<std::collections::HashMap<String, u64>>,
}

fn backend(e: sled::Error) -> StoreError {
    StoreError::Backend(e.to_string())
}

fn key(prefix: u8, n: u64) -> [u8; 9] {
    let mut k = [0u8; 9];
    k[0] = prefix;
    k[1..].copy_from_slice(&n.to_be_bytes());
    k
}

fn batch_key(key: &str) -> Vec<u8> {
    let mut k = Vec::with_capacity(1 + key.len());
    k.push(BATCH);
    k.extend_from_slice(key.as_bytes());
    k
}

fn tree_name(map: &str) -> String {
    format!("map/{map}")
}

fn corrupt(map: &str, key: &[u8], reason: String) -> StoreError {
    StoreError::Corrupt { map: map.to_string(), key: String::from_utf8_lossy(key).into_owned(), reason }
}

fn decode<M: Message + Default>(map: &str, key: &[u8], bytes: &[u8]) -> Result<M> {
    M::decode(bytes).map_err(|e| corrupt(map, key, e.to_string()))
}

impl SledStore {
    /// Opens (or creates) the store in `dir`, dropping trees of maps whose deletion was
    /// interrupted after the catalog entry was already gone.
    /// `cache_bytes` bounds sled's page cache, the bulk of the server's memory beyond
    /// the global descriptors.
    pub fn open(dir: &Path, cache_bytes: u64) -> Result<Self> {
        let db = sled::Config::new().path(dir).cache_capacity(cache_bytes).open().map_err(backend)?;
        let catalog = db.open_tree(CATALOG).map_err(backend)?;
        let store = SledStore { db, catalog, sizes: Default::default() };
        for name in store.db.tree_names() {
            if let Some(map) = name.strip_prefix(b"map/") {
                if !store.catalog.contains_key(map).map_err(backend)? {
                    store.db.drop_tree(&name).map_err(backend)?;
                }
            }
        }
        Ok(store)
    }

    /// The map's tree, created if missing: for writes to a map in the catalog.
    fn tree(&self, map: &str) -> Result<sled::Tree> {
        self.db.open_tree(tree_name(map)).map_err(backend)
    }

    /// The map's tree for reads: `None` when the map is not in the catalog, so a read
    /// through a deleted map's name creates nothing (`open_tree` would create an empty
    /// orphan tree). A read racing a delete may still reopen it; `open` sweeps those.
    fn tree_if_exists(&self, map: &str) -> Result<Option<sled::Tree>> {
        if !self.catalog.contains_key(map.as_bytes()).map_err(backend)? {
            return Ok(None);
        }
        self.tree(map).map(Some)
    }

    fn robot_key(robot_id: &str) -> Vec<u8> {
        let mut k = vec![ROBOT];
        k.extend_from_slice(robot_id.as_bytes());
        k
    }

    fn robot(map: &str, k: &[u8], v: &[u8]) -> Result<StoredRobot> {
        let rec: RobotRecord = decode(map, k, v)?;
        rec.into_stored().map_err(|r| corrupt(map, k, r))
    }

    /// Adds `delta` bytes to a map's counted size, if it is being counted.
    fn count(&self, map: &str, delta: i64) {
        let mut sizes = self.sizes.locked();
        if let Some(n) = sizes.get_mut(map) {
            *n = n.saturating_add_signed(delta);
        }
    }

    fn counted(&self, map: &str) -> bool {
        self.sizes.locked().contains_key(map)
    }

    /// Every idempotency key of `map`.
    fn batches_of(&self, map: &str) -> Result<Vec<BatchKey>> {
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(Vec::new()) };
        let mut out = Vec::new();
        for kv in tree.scan_prefix([BATCH]) {
            let (k, v) = kv.map_err(backend)?;
            out.push(BatchKey::decode(map, &String::from_utf8_lossy(&k[1..]), &v)?);
        }
        Ok(out)
    }

    pub(super) fn closures_of(&self, map: &str) -> Result<Vec<crate::model::Closure>> {
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(Vec::new()) };
        let mut out = Vec::new();
        for kv in tree.scan_prefix([CLOSURE]) {
            let (k, v) = kv.map_err(backend)?;
            let rec = decode::<super::closure_records::ClosureRecord>(map, &k, &v)?;
            out.push(rec.closure().map_err(|r| corrupt(map, &k, r))?);
        }
        Ok(out)
    }

    /// Whether the catalog holds that incarnation (a failed read is an error, not "gone").
    fn holds(&self, at: MapRef<'_>) -> Result<bool> {
        let rec = self.catalog.get(at.name.as_bytes()).map_err(backend)?;
        let rec = rec.map(|v| decode::<MapRecord>(at.name, at.name.as_bytes(), &v)).transpose()?;
        Ok(rec.is_some_and(|r| r.uid() == at.uid))
    }

    /// `NoMap` unless the catalog holds that incarnation: every write checks it first
    /// (one process writes a sled store, under the engine's per-map writer lock).
    fn check_uid(&self, at: MapRef<'_>) -> Result<()> {
        self.holds(at)?.then_some(()).ok_or_else(|| StoreError::NoMap(at.name.to_string()))
    }

    fn flush(&self) -> Result<()> {
        self.db.flush().map(|_| ()).map_err(backend)
    }
}

impl Store for SledStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        let mut out = Vec::new();
        for kv in self.catalog.iter() {
            let (k, v) = kv.map_err(backend)?;
            let name = String::from_utf8_lossy(&k).into_owned();
            let map = self.stored_map(&name, &v)?;
            if map.importing {
                // An import that never finished: it was never visible, so it goes.
                tracing::warn!(map = name, "dropping a map whose snapshot import did not finish");
                self.delete_map(map.at())?;
                continue;
            }
            out.push(map);
        }
        Ok(out)
    }

    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        let rec = MapRecord {
            importing: map.importing,
            uid: map.uid,
            ..MapRecord::new(&map.name, &map.schema, map.created_ns)
        };
        // A leftover tree from an interrupted delete must not leak into the new map.
        self.db.drop_tree(tree_name(&map.name)).map_err(backend)?;
        let swapped = self
            .catalog
            .compare_and_swap(map.name.as_bytes(), None as Option<&[u8]>, Some(rec.encode_to_vec()))
            .map_err(backend)?;
        if swapped.is_err() {
            return Ok(false);
        }
        let header = HeaderRecord { next_id: map.next_id, last_seq: map.last_seq, bytes: 0 };
        self.tree(&map.name)?.insert(HEADER, header.encode_to_vec()).map_err(backend)?;
        self.flush()?;
        Ok(true)
    }

    fn finish_import(&self, at: MapRef<'_>) -> Result<()> {
        let name = at.name;
        self.check_uid(at)?;
        let v = self
            .catalog
            .get(name.as_bytes())
            .map_err(backend)?
            .ok_or_else(|| StoreError::Backend(format!("map {name:?} vanished during import")))?;
        let mut rec: MapRecord = decode(name, name.as_bytes(), &v)?;
        rec.importing = false;
        self.catalog.insert(name.as_bytes(), rec.encode_to_vec()).map_err(backend)?;
        self.flush()
    }

    fn delete_map(&self, at: MapRef<'_>) -> Result<bool> {
        let name = at.name;
        if !self.holds(at)? {
            return Ok(false);
        }
        self.sizes.locked().remove(name);
        let existed = self.catalog.remove(name.as_bytes()).map_err(backend)?.is_some();
        // The catalog entry goes first and durably: once it is gone the map is gone, and
        // `open` removes the tree if we stop before `drop_tree` finishes.
        self.flush()?;
        if existed {
            self.db.drop_tree(tree_name(name)).map_err(backend)?;
            self.flush()?;
        }
        Ok(existed)
    }

    fn for_each_place(&self, at: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        let map = at.name;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(()) };
        for kv in tree.scan_prefix([PLACE]) {
            let (k, v) = kv.map_err(backend)?;
            let id = k.get(1..9).and_then(|b| b.try_into().ok()).map_or(0, u64::from_be_bytes);
            f(id, decode::<PlaceRecord>(map, &k, &v).map(PlaceRecord::into_place));
        }
        Ok(())
    }

    fn get_place(&self, at: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        let map = at.name;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(None) };
        let pk = key(PLACE, id);
        let Some(v) = tree.get(pk).map_err(backend)? else { return Ok(None) };
        let mut place = decode::<PlaceRecord>(map, &pk, &v)?.into_place();
        if with_local {
            let lk = key(LOCAL, id);
            if let Some(l) = tree.get(lk).map_err(backend)? {
                decode::<LocalRecord>(map, &lk, &l)?.fill(&mut place).map_err(|r| corrupt(map, &lk, r))?;
            }
        }
        Ok(Some(place))
    }

    fn stage(&self, at: MapRef<'_>, c: &Commit<'_>) -> Result<()> {
        let map = at.name;
        self.check_uid(at)?;
        let tree = self.tree(map)?;
        let counted = self.counted(map);
        let mut delta: i64 = 0;
        let mut batch = sled::Batch::default();
        let mut put = |batch: &mut sled::Batch, k: &[u8], v: Vec<u8>| {
            delta += (k.len() + v.len()) as i64;
            batch.insert(k, v);
        };
        for p in c.adds {
            put(&mut batch, &key(PLACE, p.id), PlaceRecord::from_place(p).encode_to_vec());
            if let Some(local) = LocalRecord::from_place(p) {
                put(&mut batch, &key(LOCAL, p.id), local.encode_to_vec());
            }
        }
        for e in c.events {
            put(&mut batch, &key(EVENT, e.seq), EventRecord::new(e).encode_to_vec());
        }
        for b in c.batches {
            put(&mut batch, &batch_key(&b.key), b.encode());
        }
        for cl in c.closures {
            // A closure written again is counted again: sizes are an estimate here.
            put(&mut batch, &key(CLOSURE, cl.id), super::closure_records::ClosureRecord::of(cl).encode_to_vec());
        }
        for id in c.deletes {
            for k in [key(PLACE, *id), key(LOCAL, *id)] {
                if counted {
                    // Only a counted map pays for reading what it removes.
                    if let Some(v) = tree.get(k).map_err(backend)? {
                        delta -= (k.len() + v.len()) as i64;
                    }
                }
                batch.remove(&k);
            }
        }
        let header = HeaderRecord { next_id: c.next_id, last_seq: c.last_seq, bytes: 0 }.encode_to_vec();
        if counted {
            let old = tree.get(HEADER).map_err(backend)?.map_or(0, |v| HEADER.len() + v.len());
            delta += (HEADER.len() + header.len()) as i64 - old as i64;
        }
        batch.insert(HEADER, header);
        tree.apply_batch(batch).map_err(backend)?;
        self.count(map, delta);
        Ok(())
    }

    fn sync(&self) -> Result<()> {
        self.flush()
    }

    fn events(&self, at: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        let map = at.name;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(Vec::new()) };
        let mut out = Vec::new();
        for kv in tree.range(key(EVENT, after_seq.saturating_add(1))..=key(EVENT, u64::MAX)).take(limit) {
            let (k, v) = kv.map_err(backend)?;
            let rec: EventRecord = decode(map, &k, &v)?;
            let seq = u64::from_be_bytes(k[1..9].try_into().expect("event keys are 9 bytes"));
            out.push(rec.into_event(seq).map_err(|r| corrupt(map, &k, r))?);
        }
        Ok(out)
    }

    fn closures(&self, at: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        self.closures_of(at.name)
    }

    fn batch(&self, at: MapRef<'_>, key: &str) -> Result<Option<BatchKey>> {
        let map = at.name;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(None) };
        let found = tree.get(batch_key(key)).map_err(backend)?;
        found.map(|v| BatchKey::decode(map, key, &v)).transpose()
    }

    fn trim_batches(&self, at: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        let map = at.name;
        self.check_uid(at)?;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(0) };
        let keys = self.batches_of(map)?.into_iter().map(|b| (b.time_ns, b.key)).collect();
        let gone = super::batch_keys_to_drop(keys, older_than_ns, keep);
        if !gone.is_empty() {
            let mut batch = sled::Batch::default();
            gone.iter().for_each(|k| batch.remove(batch_key(k)));
            tree.apply_batch(batch).map_err(backend)?;
            self.flush()?;
        }
        Ok(gone.len())
    }

    fn trim_events(&self, at: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        let map = at.name;
        self.check_uid(at)?;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(1) };
        let mut batch = sled::Batch::default();
        let mut delta = 0i64;
        let mut first = None;
        for kv in tree.range(key(EVENT, 0)..=key(EVENT, u64::MAX)) {
            let (k, v) = kv.map_err(backend)?;
            let seq = u64::from_be_bytes(k[1..9].try_into().expect("event keys are 9 bytes"));
            let rec: EventRecord = decode(map, &k, &v)?;
            if seq < below_seq || (rec.time_ns != 0 && rec.time_ns < older_than_ns) {
                delta -= (k.len() + v.len()) as i64;
                batch.remove(k);
            } else {
                first = Some(seq);
                break;
            }
        }
        tree.apply_batch(batch).map_err(backend)?;
        self.flush()?;
        self.count(map, delta);
        match first {
            Some(seq) => Ok(seq),
            None => Ok(self.header(map)?.last_seq.saturating_add(1)),
        }
    }

    fn view(&self, at: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        let map = at.name;
        let Some(v) = self.catalog.get(map.as_bytes()).map_err(backend)? else { return Ok(None) };
        let stored = self.stored_map(map, &v)?;
        Ok((stored.uid == at.uid).then(|| Box::new(SledView { store: self, map: stored }) as Box<dyn MapView>))
    }

    fn consistent_views(&self) -> bool {
        false
    }

    fn put_robot(&self, at: MapRef<'_>, robot: &StoredRobot) -> Result<bool> {
        let map = at.name;
        self.check_uid(at)?;
        let k = Self::robot_key(&robot.robot_id);
        let swapped = self
            .tree(map)?
            .compare_and_swap(k, None as Option<&[u8]>, Some(Self::robot_record(robot)))
            .map_err(backend)?;
        if swapped.is_err() {
            return Ok(false);
        }
        self.flush()?;
        Ok(true)
    }

    fn get_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        let map = at.name;
        let k = Self::robot_key(robot_id);
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(None) };
        match tree.get(&k).map_err(backend)? {
            Some(v) => Ok(Some(Self::robot(map, &k, &v)?)),
            None => Ok(None),
        }
    }

    fn robots(&self, at: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        let map = at.name;
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(Vec::new()) };
        let mut out = Vec::new();
        for kv in tree.scan_prefix([ROBOT]) {
            let (k, v) = kv.map_err(backend)?;
            out.push(Self::robot(map, &k, &v)?);
        }
        Ok(out)
    }

    fn delete_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<bool> {
        let map = at.name;
        if !self.holds(at)? {
            return Ok(false);
        }
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(false) };
        let existed = tree.remove(Self::robot_key(robot_id)).map_err(backend)?.is_some();
        self.flush()?;
        Ok(existed)
    }

    fn bytes_on_disk(&self, at: MapRef<'_>) -> Result<u64> {
        let map = at.name;
        if let Some(n) = self.sizes.locked().get(map) {
            return Ok(*n);
        }
        // First use: one full scan (it reads every value, blobs included), then counted.
        let Some(tree) = self.tree_if_exists(map)? else { return Ok(0) };
        let mut total = 0u64;
        for kv in tree.iter() {
            let (k, v) = kv.map_err(backend)?;
            total += (k.len() + v.len()) as u64;
        }
        self.sizes.locked().entry(map.to_string()).or_insert(total);
        Ok(total)
    }
}

impl SledStore {
    fn header(&self, map: &str) -> Result<HeaderRecord> {
        // A missing header means the process stopped between creating the catalog
        // entry and the header: the map is simply empty.
        let Some(tree) = self.tree_if_exists(map)? else {
            return Ok(HeaderRecord { next_id: 1, last_seq: 0, bytes: 0 });
        };
        match tree.get(HEADER).map_err(backend)? {
            Some(h) => decode(map, HEADER, &h),
            None => Ok(HeaderRecord { next_id: 1, last_seq: 0, bytes: 0 }),
        }
    }

    fn stored_map(&self, name: &str, v: &[u8]) -> Result<StoredMap> {
        let rec: MapRecord = decode(name, name.as_bytes(), v)?;
        let header = self.header(name)?;
        let Some(tree) = self.tree_if_exists(name)? else {
            return Err(StoreError::Backend(format!("map {name:?} was deleted while being read")));
        };
        let first_seq = match tree.range(key(EVENT, 0)..=key(EVENT, u64::MAX)).next() {
            Some(kv) => {
                Some(u64::from_be_bytes(kv.map_err(backend)?.0[1..9].try_into().expect("event keys are 9 bytes")))
            }
            None => None,
        };
        rec.into_stored(&header, first_seq).map_err(|r| corrupt(name, b"catalog", r))
    }

    fn robot_record(r: &StoredRobot) -> Vec<u8> {
        RobotRecord::new(r).encode_to_vec()
    }
}

/// sled has no read snapshots: a view reads the live trees, so the engine keeps the
/// map's writers off while one is in use.
struct SledView<'a> {
    store: &'a SledStore,
    map: StoredMap,
}

impl MapView for SledView<'_> {
    fn map(&self) -> &StoredMap {
        &self.map
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        self.store.batches_of(&self.map.name)
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        self.store.closures_of(&self.map.name)
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        self.store.robots(self.map.at())
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        let name = &self.map.name;
        let Some(tree) = self.store.tree_if_exists(name)? else { return Ok(()) };
        for kv in tree.scan_prefix([PLACE]) {
            let (k, v) = kv.map_err(backend)?;
            let mut place = decode::<PlaceRecord>(name, &k, &v)?.into_place();
            if with_local {
                let lk = key(LOCAL, place.id);
                if let Some(l) = tree.get(lk).map_err(backend)? {
                    decode::<LocalRecord>(name, &lk, &l)?.fill(&mut place).map_err(|r| corrupt(name, &lk, r))?;
                }
            }
            f(place)?;
        }
        Ok(())
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        self.store.get_place(self.map.at(), id, with_local)
    }
}

#[cfg(test)]
mod tests;
