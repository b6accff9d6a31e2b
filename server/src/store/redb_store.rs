//! The redb backend, the default. One file, `placedb.redb`, in the data directory.
//!
//! Layout: table `catalog` maps a map name to its `MapRecord`, `headers` a map name to
//! its `HeaderRecord` (counters, byte count). Each map has five tables of its own (`redb_store/tables.rs`):
//! `places/<map>` id → `PlaceRecord` (metadata and globals: all start-up reads),
//! `local/<map>` (id, chunk) → a slice of the `LocalRecord`, `events/<map>` seq →
//! `EventRecord`, `robots/<map>` robot id → `RobotRecord`, `batches/<map>` idempotency key →
//! `BatchKey`. A transaction spans tables, so creating or deleting a map, and every commit, is atomic.
//!
//! Local features are cut into chunks because redb gives a value bigger than a page a
//! power-of-two run of 4 KiB pages: a 184 KB record whole would take 256 KiB. Chunks a
//! little under 16 KiB fill their runs (see `LOCAL_CHUNK`).
//!
//! `stage` commits without fsync (`Durability::None`); `sync` makes everything staged
//! before it durable with one fsync'd commit, shared by every writer waiting on it.

use super::closure_records::ClosureRecord;
use super::records::{EventRecord, HeaderRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use super::{BatchKey, Commit, Event, MapRef, MapView, Result, Store, StoreError, StoredMap, StoredRobot};
use crate::model::Place;
use prost::Message;
use redb::{Durability, ReadTransaction, ReadableDatabase, ReadableTable, WriteTransaction};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;

mod retention;
mod tables;
use tables::{be, corrupt, decode, Names, CATALOG, HEADERS, LOCAL_CHUNK};

pub struct RedbStore {
    db: redb::Database,
    /// Count of non-durable commits so far; `sync` fsyncs only if it is past `durable`.
    staged: AtomicU64,
    /// The `staged` count the last durable commit covered; its lock orders syncs.
    durable: Mutex<u64>,
}

/// Removes a place's local-feature chunks; returns the bytes they took.
fn remove_local(local: &mut redb::Table<(u64, u32), &[u8]>, id: u64) -> Result<i64> {
    let mut freed = 0;
    for i in 0u32.. {
        match local.remove((id, i)).map_err(be)? {
            Some(v) => freed += 12 + v.value().len() as i64,
            None => break,
        }
    }
    Ok(freed)
}

impl RedbStore {
    /// Opens (or creates) the database file; `cache_bytes` bounds redb's page cache.
    pub fn open(path: &Path, cache_bytes: u64) -> Result<Self> {
        let db = redb::Database::builder().set_cache_size(cache_bytes as usize).create(path).map_err(be)?;
        let store = RedbStore { db, staged: AtomicU64::new(0), durable: Mutex::new(0) };
        let tx = store.begin(Durability::Immediate)?;
        tx.open_table(CATALOG).map_err(be)?;
        tx.open_table(HEADERS).map_err(be)?;
        tx.commit().map_err(be)?;
        Ok(store)
    }

    fn begin(&self, durability: Durability) -> Result<WriteTransaction> {
        let mut tx = self.db.begin_write().map_err(be)?;
        // Durable commits save the allocator state, so reopening after a crash
        // (`kill -9`) does not walk the whole file to rebuild it.
        tx.set_quick_repair(matches!(durability, Durability::Immediate));
        tx.set_durability(durability).map_err(be)?;
        Ok(tx)
    }

    fn read(&self) -> Result<ReadTransaction> {
        self.db.begin_read().map_err(be)
    }

    fn header(tx: &WriteTransaction, map: &str) -> Result<HeaderRecord> {
        let headers = tx.open_table(HEADERS).map_err(be)?;
        let h = headers.get(map).map_err(be)?;
        match h {
            Some(v) => decode(map, "header", v.value()),
            None => Err(StoreError::NoMap(map.to_string())),
        }
    }

    /// Whether the catalog holds that incarnation (a failed read is an error, not "gone").
    fn holds(tx: &WriteTransaction, at: MapRef<'_>) -> Result<bool> {
        let catalog = tx.open_table(CATALOG).map_err(be)?;
        let rec = catalog.get(at.name).map_err(be)?;
        let rec = rec.map(|v| decode::<MapRecord>(at.name, "catalog", v.value())).transpose()?;
        Ok(rec.is_some_and(|r| r.uid() == at.uid))
    }

    /// `NoMap` unless the catalog holds that incarnation: every write checks it inside
    /// its own transaction.
    fn check_uid(tx: &WriteTransaction, at: MapRef<'_>) -> Result<()> {
        Self::holds(tx, at)?.then_some(()).ok_or_else(|| StoreError::NoMap(at.name.to_string()))
    }

    fn put_header(tx: &WriteTransaction, map: &str, h: &HeaderRecord) -> Result<()> {
        tx.open_table(HEADERS).map_err(be)?.insert(map, h.encode_to_vec().as_slice()).map_err(be)?;
        Ok(())
    }

    /// A write transaction that commits durably. The `durable` lock is taken *before*
    /// redb's write slot, in the same order as `sync`: the other order deadlocked against
    /// a concurrent sync (seen under 8 Localize sessions when the minute's retention trim
    /// ran; test `durable_writes_and_syncs_from_many_threads_finish`).
    fn begin_durable(&self) -> Result<DurableTx<'_>> {
        let guard = self.durable.locked();
        let covered = self.staged.load(Ordering::SeqCst);
        let tx = self.begin(Durability::Immediate)?;
        Ok(DurableTx { guard, covered, tx })
    }

    fn delete_tables(tx: &WriteTransaction, map: &str) -> Result<()> {
        let n = Names::of(map);
        tx.delete_table(n.places()).map_err(be)?;
        tx.delete_table(n.local()).map_err(be)?;
        tx.delete_table(n.events()).map_err(be)?;
        tx.delete_table(n.robots()).map_err(be)?;
        tx.delete_table(n.batches()).map_err(be)?;
        tx.delete_table(n.closures()).map_err(be)?;
        tx.open_table(HEADERS).map_err(be)?.remove(map).map_err(be)?;
        tx.open_table(CATALOG).map_err(be)?.remove(map).map_err(be)?;
        Ok(())
    }
}

struct DurableTx<'a> {
    guard: std::sync::MutexGuard<'a, u64>,
    /// Stages committed before this transaction began: durable once it commits.
    covered: u64,
    tx: WriteTransaction,
}

impl DurableTx<'_> {
    fn commit(mut self) -> Result<()> {
        self.tx.commit().map_err(be)?;
        *self.guard = (*self.guard).max(self.covered);
        Ok(())
    }
}

mod read;
use crate::sync::Locked;
use read::{read_place, robot, robots_of, stored_map, RedbView};

impl Store for RedbStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        let tx = self.read()?;
        let catalog = tx.open_table(CATALOG).map_err(be)?;
        let (mut out, mut unfinished) = (Vec::new(), Vec::new());
        for kv in catalog.iter().map_err(be)? {
            let (k, v) = kv.map_err(be)?;
            let map = stored_map(&tx, k.value(), v.value())?;
            if map.importing {
                unfinished.push(map);
            } else {
                out.push(map);
            }
        }
        drop((catalog, tx));
        for map in unfinished {
            // An import that never finished was never visible, so it goes.
            tracing::warn!(map = map.name, "dropping a map whose snapshot import did not finish");
            self.delete_map(map.at())?;
        }
        Ok(out)
    }

    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        let d = self.begin_durable()?;
        let tx = &d.tx;
        {
            let mut catalog = tx.open_table(CATALOG).map_err(be)?;
            if catalog.get(map.name.as_str()).map_err(be)?.is_some() {
                return Ok(false);
            }
            let rec = MapRecord {
                importing: map.importing,
                uid: map.uid,
                ..MapRecord::new(&map.name, &map.schema, map.created_ns)
            };
            catalog.insert(map.name.as_str(), rec.encode_to_vec().as_slice()).map_err(be)?;
        }
        let n = Names::of(&map.name);
        tx.open_table(n.places()).map_err(be)?;
        tx.open_table(n.local()).map_err(be)?;
        tx.open_table(n.events()).map_err(be)?;
        tx.open_table(n.robots()).map_err(be)?;
        Self::put_header(tx, &map.name, &HeaderRecord { next_id: map.next_id, last_seq: map.last_seq, bytes: 0 })?;
        d.commit()?;
        Ok(true)
    }

    fn finish_import(&self, at: MapRef<'_>) -> Result<()> {
        let name = at.name;
        let d = self.begin_durable()?;
        let tx = &d.tx;
        {
            let mut catalog = tx.open_table(CATALOG).map_err(be)?;
            let rec = catalog.get(name).map_err(be)?;
            let mut rec: MapRecord = match rec.map(|v| decode::<MapRecord>(name, "catalog", v.value())).transpose()? {
                Some(r) if r.uid() == at.uid => r,
                _ => return Err(StoreError::Backend(format!("map {name:?} vanished during import"))),
            };
            rec.importing = false;
            catalog.insert(name, rec.encode_to_vec().as_slice()).map_err(be)?;
        }
        d.commit()
    }

    fn delete_map(&self, at: MapRef<'_>) -> Result<bool> {
        let name = at.name;
        let d = self.begin_durable()?;
        let tx = &d.tx;
        if !Self::holds(tx, at)? {
            return Ok(false);
        }
        Self::delete_tables(tx, name)?;
        d.commit()?;
        Ok(true)
    }

    fn for_each_place(&self, at: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        let map = at.name;
        let tx = self.read()?;
        let n = Names::of(map);
        for kv in tx.open_table(n.places()).map_err(be)?.iter().map_err(be)? {
            let (k, v) = kv.map_err(be)?;
            let id = k.value();
            f(id, decode::<PlaceRecord>(map, format_args!("place {id}"), v.value()).map(PlaceRecord::into_place));
        }
        Ok(())
    }

    fn get_place(&self, at: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        let map = at.name;
        read_place(&self.read()?, map, id, with_local)
    }

    fn stage(&self, at: MapRef<'_>, c: &Commit<'_>) -> Result<()> {
        let map = at.name;
        let tx = self.begin(Durability::None)?;
        Self::check_uid(&tx, at)?;
        let mut header = Self::header(&tx, map)?;
        let mut delta: i64 = 0;
        {
            let n = Names::of(map);
            let mut places = tx.open_table(n.places()).map_err(be)?;
            let mut local = tx.open_table(n.local()).map_err(be)?;
            let mut events = tx.open_table(n.events()).map_err(be)?;
            for p in c.adds {
                let rec = PlaceRecord::from_place(p).encode_to_vec();
                delta += 8 + rec.len() as i64;
                // A place stored again (its deferred features arrived) replaces its record
                // and whatever features it had.
                if let Some(old) = places.insert(p.id, rec.as_slice()).map_err(be)? {
                    delta -= 8 + old.value().len() as i64;
                    delta -= remove_local(&mut local, p.id)?;
                }
                if let Some(l) = LocalRecord::from_place(p) {
                    for (i, chunk) in l.encode_to_vec().chunks(LOCAL_CHUNK).enumerate() {
                        delta += 12 + chunk.len() as i64;
                        local.insert((p.id, i as u32), chunk).map_err(be)?;
                    }
                }
            }
            for e in c.events {
                let rec = EventRecord::new(e).encode_to_vec();
                delta += 8 + rec.len() as i64;
                events.insert(e.seq, rec.as_slice()).map_err(be)?;
            }
            if !c.batches.is_empty() {
                let mut table = tx.open_table(n.batches()).map_err(be)?;
                for b in c.batches {
                    let rec = b.encode();
                    delta += (b.key.len() + rec.len()) as i64;
                    table.insert(b.key.as_str(), rec.as_slice()).map_err(be)?;
                }
            }
            if !c.closures.is_empty() {
                let mut table = tx.open_table(n.closures()).map_err(be)?;
                for cl in c.closures {
                    let rec = ClosureRecord::of(cl).encode_to_vec();
                    let old = table.insert(cl.id, rec.as_slice()).map_err(be)?;
                    delta += rec.len() as i64 + 8 - old.map_or(0, |v| v.value().len() as i64 + 8);
                }
            }
            for &id in c.deletes {
                if let Some(v) = places.remove(id).map_err(be)? {
                    delta -= 8 + v.value().len() as i64;
                }
                delta -= remove_local(&mut local, id)?;
            }
        }
        header.next_id = c.next_id;
        header.last_seq = c.last_seq;
        header.bytes = header.bytes.saturating_add_signed(delta);
        Self::put_header(&tx, map, &header)?;
        tx.commit().map_err(be)?;
        self.staged.fetch_add(1, Ordering::SeqCst);
        Ok(())
    }

    fn sync(&self) -> Result<()> {
        let target = self.staged.load(Ordering::SeqCst);
        let mut durable = self.durable.locked();
        if *durable >= target {
            // A sync that started after our stage already covered it (group commit).
            return Ok(());
        }
        let covered = self.staged.load(Ordering::SeqCst);
        self.begin(Durability::Immediate)?.commit().map_err(be)?;
        *durable = covered;
        Ok(())
    }

    fn events(&self, at: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        let map = at.name;
        let tx = self.read()?;
        let n = Names::of(map);
        let table = tx.open_table(n.events()).map_err(be)?;
        let mut out = Vec::new();
        for kv in table.range(after_seq.saturating_add(1)..).map_err(be)?.take(limit) {
            let (k, v) = kv.map_err(be)?;
            let seq = k.value();
            let rec: EventRecord = decode(map, format_args!("event {seq}"), v.value())?;
            out.push(rec.into_event(seq).map_err(|r| corrupt(map, format_args!("event {seq}"), r))?);
        }
        Ok(out)
    }

    fn closures(&self, at: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        let tx = self.read()?;
        read::closures_of(&tx, at.name)
    }

    fn batch(&self, at: MapRef<'_>, key: &str) -> Result<Option<BatchKey>> {
        read::batch_of(&self.read()?, at.name, key)
    }

    fn trim_batches(&self, at: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        self.drop_batches(at, older_than_ns, keep)
    }

    fn trim_events(&self, at: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        self.drop_events(at, below_seq, older_than_ns)
    }

    fn bytes_on_disk(&self, at: MapRef<'_>) -> Result<u64> {
        let map = at.name;
        let tx = self.read()?;
        let headers = tx.open_table(HEADERS).map_err(be)?;
        let h = headers.get(map).map_err(be)?;
        match h {
            Some(v) => Ok(decode::<HeaderRecord>(map, "header", v.value())?.bytes),
            None => Ok(0),
        }
    }

    fn view(&self, at: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        let map = at.name;
        let tx = self.read()?;
        let rec = {
            let catalog = tx.open_table(CATALOG).map_err(be)?;
            let v = catalog.get(map).map_err(be)?;
            v.map(|v| v.value().to_vec())
        };
        let Some(rec) = rec else { return Ok(None) };
        let map = stored_map(&tx, map, &rec)?;
        if map.uid != at.uid {
            return Ok(None);
        }
        Ok(Some(Box::new(RedbView { tx, map })))
    }

    fn consistent_views(&self) -> bool {
        true
    }

    fn put_robot(&self, at: MapRef<'_>, r: &StoredRobot) -> Result<bool> {
        let map = at.name;
        let d = self.begin_durable()?;
        let tx = &d.tx;
        Self::check_uid(tx, at)?;
        {
            let n = Names::of(map);
            let mut robots = tx.open_table(n.robots()).map_err(be)?;
            if robots.get(r.robot_id.as_str()).map_err(be)?.is_some() {
                return Ok(false);
            }
            let rec = RobotRecord::new(r);
            robots.insert(r.robot_id.as_str(), rec.encode_to_vec().as_slice()).map_err(be)?;
        }
        d.commit()?;
        Ok(true)
    }

    fn get_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        let map = at.name;
        let tx = self.read()?;
        let n = Names::of(map);
        let table = tx.open_table(n.robots()).map_err(be)?;
        let v = table.get(robot_id).map_err(be)?;
        v.map(|v| robot(map, v.value())).transpose()
    }

    fn robots(&self, at: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        let map = at.name;
        robots_of(&self.read()?, map)
    }

    fn delete_robot(&self, at: MapRef<'_>, robot_id: &str) -> Result<bool> {
        let map = at.name;
        let d = self.begin_durable()?;
        let tx = &d.tx;
        if !Self::holds(tx, at)? {
            return Ok(false);
        }
        let existed = tx.open_table(Names::of(map).robots()).map_err(be)?.remove(robot_id).map_err(be)?.is_some();
        d.commit()?;
        Ok(existed)
    }
}
