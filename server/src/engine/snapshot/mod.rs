//! Map snapshots: a consistent point-in-time export of one map while it keeps serving
//! writes, and import of such a file under a name (also the way to move a map between
//! backends). The file format is in `format.rs`; docs/snapshots.md describes both.
//!
//! Export reads one [`MapView`](crate::store::MapView). Where the store's views are
//! isolated from later writes (redb, memory) the writer lock is held only while the
//! view is taken, so the snapshot ends on a batch boundary and writes go on meanwhile;
//! sled's views are not isolated, so there the map's writer lock is held for the whole
//! export (writes to that map wait; queries do not).
//!
//! Import is all or nothing: the adapters spool the upload to a file, [`format::verify`]
//! checks its framing and checksum before anything is created, then the map is created
//! with `importing` set (invisible, dropped at start-up if never finished), filled in
//! batches, finished, indexed and made live. Any failure removes it again.

pub mod format;

use super::live::LiveMap;
use super::{now_ns, Engine, Error, Result};
use crate::model::{validate_map_name, Invalid, MapInfo};
use crate::store::records::{LocalRecord, PlaceRecord, RobotRecord};
use crate::store::{Commit, StoreError, StoredMap};
use format::{BatchFrame, FormatError, Frame, HeaderFrame, PlaceFrame, SnapshotReader, SnapshotWriter};
use std::collections::HashSet;
use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

/// Places per commit during an import.
const IMPORT_BATCH: usize = 256;
/// Bytes per chunk handed to the transport during an export.
pub const CHUNK_BYTES: usize = 1 << 20;
/// Client-chosen ids stay below this (as in `writes.rs`).
const MAX_ID: u64 = 1 << 63;

/// What an export wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct Exported {
    pub bytes: u64,
    pub places: u64,
    pub last_seq: u64,
}

fn invalid(e: FormatError) -> Error {
    Invalid::new("file", e.0).into()
}

fn corrupt(reason: impl Into<String>) -> Error {
    Invalid::new("file", format!("corrupt snapshot: {}", reason.into())).into()
}

fn io(what: &str, e: std::io::Error) -> Error {
    Error::Internal(format!("{what}: {e}"))
}

impl Engine {
    /// Writes a snapshot of `name` to `out` (see the module notes on consistency). An
    /// error from `out` (the client went away) aborts the export.
    pub fn export_map(&self, name: &str, out: &mut dyn Write) -> Result<Exported> {
        let live = self.map(name)?;
        let writer = live.lock_writer();
        let view = self.store.view(live.at())?.ok_or_else(|| Error::NoMap { map: name.to_string() })?;
        // Isolated views need no lock beyond this point; sled's keep writers off.
        let _writer = if self.store.consistent_views() {
            drop(writer);
            None
        } else {
            Some(writer)
        };
        let map = view.map().clone();
        let mut order = Vec::new();
        view.for_each_place(false, &mut |p| {
            order.push((p.seq, p.id));
            Ok(())
        })?;
        order.sort_unstable();
        let robots = view.robots()?;
        let closures = view.closures()?;
        let batches = view.batches()?.into_iter().map(|b| BatchFrame {
            key: b.key,
            digest: b.digest.to_vec(),
            ids: b.ids,
            last_seq: b.last_seq,
            time_ns: b.time_ns,
        });
        let aborted = |e: std::io::Error| Error::FailedPrecondition(format!("the snapshot stream was closed: {e}"));
        let mut w = SnapshotWriter::new(out).map_err(aborted)?;
        w.write(&Frame::Header(HeaderFrame {
            map: Some(crate::store::records::MapRecord::new(&map.name, &map.schema, map.created_ns)),
            next_id: map.next_id,
            last_seq: map.last_seq,
            robot_count: robots.len() as u64,
            place_count: order.len() as u64,
            exported_ns: now_ns(),
            batches: batches.collect(),
            closure_count: closures.len() as u64,
        }))
        .map_err(aborted)?;
        for r in robots {
            w.write(&Frame::Robot(RobotRecord::new(&r))).map_err(aborted)?;
        }
        for (_, id) in &order {
            let p = view.get_place(*id, true)?.ok_or_else(|| StoreError::Corrupt {
                map: name.to_string(),
                key: format!("place {id}"),
                reason: "listed by the view but not readable from it".into(),
            })?;
            let frame = PlaceFrame { place: Some(PlaceRecord::from_place(&p)), local: LocalRecord::from_place(&p) };
            w.write(&Frame::Place(frame)).map_err(aborted)?;
        }
        for c in &closures {
            w.write(&Frame::Closure(crate::store::closure_records::ClosureRecord::of(c))).map_err(aborted)?;
        }
        let (_, bytes) = w.finish().map_err(aborted)?;
        Ok(Exported { bytes, places: order.len() as u64, last_seq: map.last_seq })
    }

    /// Refuses an import name up front: invalid, or taken.
    pub fn check_import_name(&self, name: &str) -> Result<()> {
        validate_map_name(name, &self.config.limits)?;
        if self.catalog().contains_key(name) {
            return Err(Error::AlreadyExists(format!("map {name:?} already exists")));
        }
        Ok(())
    }

    /// Creates map `name` from the snapshot file at `path`: all of it or nothing.
    pub fn import_map(&self, name: &str, path: &Path) -> Result<MapInfo> {
        self.check_import_name(name)?;
        let open = || std::fs::File::open(path).map(BufReader::new).map_err(|e| io("opening the snapshot", e));
        format::verify(open()?).map_err(invalid)?;
        let mut r = SnapshotReader::new(open()?).map_err(invalid)?;
        let Some(Frame::Header(header)) = r.next_frame().map_err(invalid)? else {
            return Err(corrupt("no header frame"));
        };
        let rec = header.map.clone().ok_or_else(|| corrupt("the header has no map"))?;
        let mut schema = rec.schema().ok_or_else(|| corrupt("the schema names a metric this server does not know"))?;
        schema.validate(&self.config.limits).map_err(|e| Invalid::new(format!("file.{}", e.field), e.reason))?;
        // Counters a write could not follow (found by fuzzing: u64::MAX overflowed).
        if header.last_seq >= crate::store::MAX_COUNTER {
            return Err(Invalid::new("file.last_seq", format!("{} is not below 2^62", header.last_seq)).into());
        }
        if header.next_id >= 2 * crate::store::MAX_COUNTER {
            return Err(Invalid::new("file.next_id", format!("{} is not below 2^63", header.next_id)).into());
        }
        let stored = StoredMap {
            name: name.to_string(),
            schema,
            created_ns: rec.created_ns,
            // An import is a new incarnation: seqs of the source do not resume into it.
            uid: crate::store::new_uid(),
            next_id: header.next_id.max(1),
            last_seq: header.last_seq,
            first_seq: header.last_seq + 1,
            importing: true,
            robots_gen: 0,
        };
        if !self.store.create_map(&stored)? {
            return Err(Error::AlreadyExists(format!("map {name:?} already exists")));
        }
        let live = LiveMap::new(StoredMap { importing: false, ..stored.clone() });
        let filled = self
            .fill_import(&live, &stored, &header, &mut r)
            .and_then(|()| Ok(self.store.finish_import(stored.at())?));
        if let Err(e) = filled {
            if let Err(undo) = self.store.delete_map(stored.at()) {
                tracing::error!(map = name, error = %undo, "could not remove a failed import");
            }
            return Err(e);
        }
        live.write().spatial.rebuild_now();
        let live = Arc::new(live);
        self.catalog_mut().insert(name.to_string(), live.clone());
        live.ann_upkeep(self.pools.threads());
        tracing::info!(map = name, places = header.place_count, last_seq = header.last_seq, "map imported");
        Ok(live.info())
    }

    /// Robots and places from `r` into the (importing) map, indexed into `live`.
    fn fill_import(
        &self,
        live: &LiveMap,
        stored: &StoredMap,
        header: &HeaderFrame,
        r: &mut SnapshotReader<BufReader<std::fs::File>>,
    ) -> Result<()> {
        let limits = &self.config.limits;
        let (mut robots, mut places, mut last_seq) = (0u64, 0u64, 0u64);
        let mut closures = Vec::new();
        let mut ids = HashSet::new();
        let mut batch = Vec::with_capacity(IMPORT_BATCH);
        let commit = |batch: &mut Vec<crate::model::Place>| -> Result<()> {
            let c = Commit {
                adds: batch,
                deletes: &[],
                events: &[],
                next_id: stored.next_id,
                last_seq: stored.last_seq,
                batches: &[],
                closures: &[],
            };
            self.store.commit(stored.at(), &c)?;
            let mut st = live.write();
            batch.iter().for_each(|p| st.index_place(&live.schema, p));
            batch.clear();
            Ok(())
        };
        while let Some(frame) = r.next_frame().map_err(invalid)? {
            match frame {
                Frame::Header(_) => return Err(corrupt("a second header frame")),
                Frame::Closure(rec) => {
                    // The reader allows no place after a closure: every place is in.
                    if !batch.is_empty() {
                        commit(&mut batch)?;
                    }
                    let field = format!("file.closures[{}]", closures.len());
                    let c = rec.closure().map_err(|e| Invalid::new(field.clone(), e))?;
                    if !c.gone {
                        c.validate(&field).map_err(|e| Invalid::new(e.field, e.reason))?;
                        let st = live.read();
                        if ![c.from_place, c.to_place].iter().all(|p| st.places.contains_key(p)) {
                            return Err(Invalid::new(field, "names a place the file does not hold").into());
                        }
                    }
                    let last = closures.last().map_or(0, |p: &crate::model::Closure| p.id);
                    if c.id <= last || c.seq > stored.last_seq || c.id > stored.last_seq {
                        return Err(Invalid::new(
                            field,
                            format!("id {} or seq {} out of order or above the map's last seq", c.id, c.seq),
                        )
                        .into());
                    }
                    closures.push(c);
                }
                Frame::Robot(rr) => {
                    let field = format!("file.robots[{robots}]");
                    if rr.robot_id.is_empty() || rr.robot_id.len() > limits.max_string_len {
                        return Err(Invalid::new(field, "robot_id must be 1 to max_string_len bytes").into());
                    }
                    let robot = rr.into_stored().map_err(|r| Invalid::new(field.clone(), r))?;
                    if !self.store.put_robot(stored.at(), &robot)? {
                        return Err(Invalid::new(field, format!("robot {:?} appears twice", robot.robot_id)).into());
                    }
                    robots += 1;
                }
                Frame::Place(pf) => {
                    let field = format!("file.places[{places}]");
                    let mut p = pf.place.ok_or_else(|| corrupt(format!("{field} has no place record")))?.into_place();
                    // A snapshot carries features inline; a bucket reference means nothing here.
                    p.local_at = None;
                    if let Some(local) = pf.local {
                        local.fill(&mut p).map_err(|e| Invalid::new(format!("{field}.local"), e))?;
                    }
                    live.schema.validate_place(&field, &p, limits).map_err(|e| Invalid::new(e.field, e.reason))?;
                    if p.id == 0 || p.id >= MAX_ID || p.id >= stored.next_id || !ids.insert(p.id) {
                        return Err(Invalid::new(
                            format!("{field}.id"),
                            format!("id {} is 0, repeated, or not below the map's next id {}", p.id, stored.next_id),
                        )
                        .into());
                    }
                    if p.seq <= last_seq || p.seq > stored.last_seq {
                        return Err(Invalid::new(
                            format!("{field}.seq"),
                            format!("seq {} is out of order or above the map's last seq {}", p.seq, stored.last_seq),
                        )
                        .into());
                    }
                    last_seq = p.seq;
                    places += 1;
                    batch.push(p);
                    if batch.len() == IMPORT_BATCH {
                        commit(&mut batch)?;
                    }
                }
            }
        }
        if !batch.is_empty() {
            commit(&mut batch)?;
        }
        if (robots, places) != (header.robot_count, header.place_count) {
            return Err(corrupt(format!(
                "the header promises {} robots and {} places, the file holds {robots} and {places}",
                header.robot_count, header.place_count
            )));
        }
        if closures.len() as u64 != header.closure_count {
            return Err(corrupt(format!(
                "the header promises {} closures, the file holds {}",
                header.closure_count,
                closures.len()
            )));
        }
        let keys = import_keys(&header.batches, stored.last_seq)?;
        let c = Commit {
            adds: &[],
            deletes: &[],
            events: &[],
            next_id: stored.next_id,
            last_seq: stored.last_seq,
            batches: &keys,
            closures: &closures,
        };
        self.store.commit(stored.at(), &c)?;
        *crate::engine::closures::closure_book(live) = crate::engine::closures::ClosureBook::load(closures);
        Ok(())
    }
}

/// An `io::Write` that hands out chunks of [`CHUNK_BYTES`] to `send` (`false`: the
/// receiver is gone, and the write fails).
pub struct ChunkWriter<F: FnMut(Vec<u8>) -> bool> {
    buf: Vec<u8>,
    send: F,
}

impl<F: FnMut(Vec<u8>) -> bool> ChunkWriter<F> {
    pub fn new(send: F) -> Self {
        ChunkWriter { buf: Vec::with_capacity(CHUNK_BYTES), send }
    }

    fn ship(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let chunk = std::mem::replace(&mut self.buf, Vec::with_capacity(CHUNK_BYTES));
        if (self.send)(chunk) {
            Ok(())
        } else {
            Err(std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the client went away"))
        }
    }
}

impl<F: FnMut(Vec<u8>) -> bool> Write for ChunkWriter<F> {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        let n = b.len().min(CHUNK_BYTES - self.buf.len());
        self.buf.extend_from_slice(&b[..n]);
        if self.buf.len() == CHUNK_BYTES {
            self.ship()?;
        }
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.ship()
    }
}

/// The snapshot's idempotency keys, checked as a client's would be.
fn import_keys(frames: &[BatchFrame], last_seq: u64) -> Result<Vec<crate::store::BatchKey>> {
    let mut seen = HashSet::new();
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let field = || format!("file.batches[{i}]");
            let digest: [u8; 32] =
                f.digest.as_slice().try_into().map_err(|_| Invalid::new(field(), "digest is not 32 bytes"))?;
            if super::batches::check_key(&f.key)?.is_none() || !seen.insert(f.key.as_str()) || f.last_seq > last_seq {
                return Err(
                    Invalid::new(field(), "an empty, repeated or over-long key, or a seq past the map's").into()
                );
            }
            Ok(crate::store::BatchKey {
                key: f.key.clone(),
                digest,
                ids: f.ids.clone(),
                last_seq: f.last_seq,
                time_ns: f.time_ns,
            })
        })
        .collect()
}

/// Names of spool files start with this, so start-up can remove a crash's leftovers.
const SPOOL_PREFIX: &str = ".placedb-import-";

impl Engine {
    /// A new spool file for an upload, in the configured spool directory.
    pub fn spool(&self) -> Result<Spool> {
        let dir = self.config.spool_dir.clone().unwrap_or_else(std::env::temp_dir);
        Spool::create(&dir, self.config.max_snapshot_bytes)
    }

    /// Removes spool files a crashed import left behind.
    pub(crate) fn clear_spool_dir(&self) {
        let Some(Ok(entries)) = self.config.spool_dir.as_ref().map(std::fs::read_dir) else { return };
        for e in entries.flatten() {
            if e.file_name().to_string_lossy().starts_with(SPOOL_PREFIX) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
}

/// An uploaded snapshot on its way to disk; the file is removed when this is dropped.
pub struct Spool {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
    pub bytes: u64,
    limit: Option<u64>,
}

impl Spool {
    fn create(dir: &Path, limit: Option<u64>) -> Result<Spool> {
        static N: AtomicU64 = AtomicU64::new(0);
        std::fs::create_dir_all(dir).map_err(|e| spool_io(dir, "creating the import spool directory", e))?;
        let n = N.fetch_add(1, Ordering::Relaxed);
        let path = dir.join(format!("{SPOOL_PREFIX}{}-{n}.snapshot", std::process::id()));
        let file = std::fs::File::create(&path).map_err(|e| spool_io(dir, "creating the import spool file", e))?;
        Ok(Spool { file: std::io::BufWriter::with_capacity(CHUNK_BYTES, file), path, bytes: 0, limit })
    }

    /// Appends an upload's next bytes; past `--max-snapshot-bytes`, or on a full disk,
    /// RESOURCE_EXHAUSTED (the spool file goes when this is dropped).
    pub fn write(&mut self, data: &[u8]) -> Result<()> {
        let total = self.bytes.saturating_add(data.len() as u64);
        if let Some(limit) = self.limit.filter(|l| total > *l) {
            return Err(Error::ResourceExhausted(format!(
                "the snapshot is larger than max_snapshot_bytes ({limit} bytes); raise --max-snapshot-bytes"
            )));
        }
        self.file.write_all(data).map_err(|e| self.io(e))?;
        self.bytes = total;
        Ok(())
    }

    /// Flushes what was written; the path to import from.
    pub fn finish(&mut self) -> Result<&Path> {
        self.file.flush().map_err(|e| self.io(e))?;
        Ok(&self.path)
    }

    fn io(&self, e: std::io::Error) -> Error {
        spool_io(self.path.parent().unwrap_or(Path::new(".")), "spooling the snapshot", e)
    }
}

/// A spool I/O error: a full disk is the client's to act on (RESOURCE_EXHAUSTED naming
/// the spool), anything else the operator's.
fn spool_io(dir: &Path, what: &str, e: std::io::Error) -> Error {
    let full = matches!(e.kind(), std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded);
    if full {
        return Error::ResourceExhausted(format!(
            "{what}: the import spool {} has no space left for this snapshot; free space there or import a smaller one",
            dir.display()
        ));
    }
    io(what, e)
}

impl Drop for Spool {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests;
