//! Store records from arbitrary bytes: every decoder of `store/records.rs` directly, then
//! the same bytes laid into a real redb file (catalog, headers, places, chunked local
//! features, events, robots) and read back through the public `RedbStore` and a start-up
//! (`Engine::open`), then exported as a snapshot and imported into a fresh engine. No
//! input may panic, allocate without bound, or hang.
//!
//! Input: [`placedb_fuzz::parts`], the tag's low 3 bits saying what a part is:
//! 0 catalog `[name len u8][name][MapRecord]`, 1 header `[name len u8][name][HeaderRecord]`,
//! 2 place `[id u64 LE][PlaceRecord]`, 3 local chunk `[id u64 LE][chunk u32 LE][bytes]`,
//! 4 event `[seq u64 LE][EventRecord]`, 5 robot `[key len u8][key][RobotRecord]`.
//! Parts 2-5 belong to the first catalog entry's map (`m` without one).
#![no_main]

use libfuzzer_sys::fuzz_target;
use placedb_fuzz::store::records::{EventRecord, HeaderRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use placedb_server::model::Place;
use placedb_server::store::{RedbStore, Store};
use prost::Message;
use redb::{ReadableDatabase, TableDefinition};
use std::sync::Arc;

const CATALOG: TableDefinition<&str, &[u8]> = TableDefinition::new("catalog");
const HEADERS: TableDefinition<&str, &[u8]> = TableDefinition::new("headers");

#[derive(Default)]
struct Layout<'a> {
    catalog: Vec<(String, &'a [u8])>,
    headers: Vec<(String, &'a [u8])>,
    places: Vec<(u64, &'a [u8])>,
    locals: Vec<(u64, u32, &'a [u8])>,
    events: Vec<(u64, &'a [u8])>,
    robots: Vec<(String, &'a [u8])>,
}

fn named(b: &[u8]) -> Option<(String, &[u8])> {
    let (&n, rest) = b.split_first()?;
    let n = (n as usize).min(rest.len());
    Some((String::from_utf8_lossy(&rest[..n]).into_owned(), &rest[n..]))
}

fn keyed(b: &[u8]) -> Option<(u64, &[u8])> {
    (b.len() >= 8).then(|| (u64::from_le_bytes(b[..8].try_into().unwrap()), &b[8..]))
}

fn layout(data: &[u8]) -> Layout<'_> {
    let mut l = Layout::default();
    for (tag, b) in placedb_fuzz::parts(data) {
        match tag & 7 {
            0 => l.catalog.extend(named(b)),
            1 => l.headers.extend(named(b)),
            2 => l.places.extend(keyed(b)),
            3 => {
                if let Some((id, rest)) = keyed(b) {
                    if rest.len() >= 4 {
                        l.locals.push((id, u32::from_le_bytes(rest[..4].try_into().unwrap()), &rest[4..]));
                    }
                }
            }
            4 => l.events.extend(keyed(b)),
            _ => l.robots.extend(named(b)),
        }
    }
    l
}

/// A decoded message re-encodes to bytes that decode and re-encode the same.
fn stable<M: Message + Default>(m: &M) {
    let once = m.encode_to_vec();
    let again = M::decode(once.as_slice()).expect("a re-encoded record decodes").encode_to_vec();
    assert_eq!(once, again, "re-encoding a decoded record is not stable");
}

/// Every decoder and conversion on one blob.
fn decoders(b: &[u8], header: &HeaderRecord, first_seq: Option<u64>) {
    if let Ok(r) = MapRecord::decode(b) {
        stable(&r);
        let _ = r.schema();
        let _ = r.uid();
        let _ = r.clone().into_stored(header, first_seq);
    }
    if let Ok(r) = HeaderRecord::decode(b) {
        stable(&r);
    }
    if let Ok(r) = PlaceRecord::decode(b) {
        stable(&r);
        let p = r.clone().into_place();
        // What the store reads back is what it would write again.
        assert_eq!(PlaceRecord::from_place(&p).encode_to_vec(), r.encode_to_vec(), "PlaceRecord round trip");
    }
    if let Ok(r) = LocalRecord::decode(b) {
        stable(&r);
        let mut p = Place::default();
        if r.fill(&mut p).is_ok() {
            let back = LocalRecord::from_place(&p);
            let mut q = Place::default();
            if let Some(back) = back {
                back.fill(&mut q).expect("a LocalRecord the store wrote reads back");
            }
            let bits = |p: &Place| {
                [&p.vision, &p.lidar]
                    .iter()
                    .flat_map(|f| [&f.keypoints, &f.descriptors, &f.scores, &f.superfeatures])
                    .map(|v| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>())
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&p), bits(&q), "LocalRecord round trip");
        }
    }
    if let Ok(r) = EventRecord::decode(b) {
        stable(&r);
        let _ = r.into_event(first_seq.unwrap_or(1));
    }
    if let Ok(r) = RobotRecord::decode(b) {
        stable(&r);
        if let Ok(s) = r.into_stored() {
            assert_eq!(RobotRecord::new(&s).into_stored().expect("robot round trip"), s);
        }
    }
}

fn write_redb(path: &std::path::Path, l: &Layout<'_>, map: &str) -> Result<(), redb::Error> {
    let db = redb::Database::create(path)?;
    let tx = db.begin_write()?;
    {
        let mut catalog = tx.open_table(CATALOG)?;
        for (k, v) in &l.catalog {
            catalog.insert(k.as_str(), *v)?;
        }
        let mut headers = tx.open_table(HEADERS)?;
        for (k, v) in &l.headers {
            headers.insert(k.as_str(), *v)?;
        }
        let (p, lo, e, r) =
            (format!("places/{map}"), format!("local/{map}"), format!("events/{map}"), format!("robots/{map}"));
        let mut places = tx.open_table(TableDefinition::<u64, &[u8]>::new(&p))?;
        for (k, v) in &l.places {
            places.insert(*k, *v)?;
        }
        let mut local = tx.open_table(TableDefinition::<(u64, u32), &[u8]>::new(&lo))?;
        for (id, chunk, v) in &l.locals {
            local.insert((*id, *chunk), *v)?;
        }
        let mut events = tx.open_table(TableDefinition::<u64, &[u8]>::new(&e))?;
        for (k, v) in &l.events {
            events.insert(*k, *v)?;
        }
        let mut robots = tx.open_table(TableDefinition::<&str, &[u8]>::new(&r))?;
        for (k, v) in &l.robots {
            robots.insert(k.as_str(), *v)?;
        }
    }
    tx.commit()?;
    // Proves the file is whole before the store opens it.
    drop(db.begin_read()?);
    Ok(())
}

fn through_redb(l: &Layout<'_>) {
    let map = l.catalog.first().map_or("m", |(n, _)| n.as_str()).to_string();
    let path = placedb_fuzz::scratch().join("records.redb");
    let _ = std::fs::remove_file(&path);
    write_redb(&path, l, &map).expect("writing the test database");
    let store = Arc::new(RedbStore::open(&path, 1 << 20).expect("open the database just written"));
    let _ = store.maps();
    let _ = store.for_each_place(&map, &mut |_, _| {});
    let ids = l.places.iter().map(|(k, _)| *k).chain(l.locals.iter().map(|(k, _, _)| *k));
    for id in ids.take(16) {
        let _ = store.get_place(&map, id, true);
        let _ = store.get_place(&map, id, false);
    }
    let _ = store.events(&map, 0, 64);
    if let Some((seq, _)) = l.events.first() {
        let _ = store.events(&map, seq.saturating_sub(1), 4);
    }
    let _ = store.robots(&map);
    for (k, _) in l.robots.iter().take(4) {
        let _ = store.get_robot(&map, k);
    }
    let _ = store.bytes_on_disk(&map);
    if let Ok(Some(view)) = store.view(&map) {
        let _ = view.robots();
        let _ = view.for_each_place(true, &mut |_| Ok(()));
        if let Some((id, _)) = l.places.first() {
            let _ = view.get_place(*id, true);
        }
    }
    // Start-up over the same data, then what a running server would do with it.
    if let Ok(engine) = placedb_fuzz::engine_over(store.clone()) {
        for info in engine.list_maps() {
            let _ = engine.stats(&info.name);
            let _ = engine.list_places(&info.name, None, None, 0, 100);
            let _ = engine.resume(&info.name, 0, 0, 16);
            let mut file = Vec::new();
            if engine.export_map(&info.name, &mut file).is_ok() {
                let copy = placedb_fuzz::blank_engine(2);
                let spooled = placedb_fuzz::scratch().join("records-export.snapshot");
                std::fs::write(&spooled, &file).expect("write the export");
                let _ = copy.import_map("copy", &spooled);
            }
        }
        engine.trim_logs();
    }
    let _ = store.trim_events(&map, u64::MAX, i64::MAX);
    drop(store);
    let _ = std::fs::remove_file(&path);
}

fuzz_target!(|data: &[u8]| {
    let l = layout(data);
    let header = l.headers.first().and_then(|(_, b)| HeaderRecord::decode(*b).ok()).unwrap_or_default();
    let first_seq = l.events.iter().map(|(s, _)| *s).min();
    let blobs = l.catalog.iter().chain(&l.headers).chain(&l.robots).map(|(_, b)| *b);
    let blobs = blobs.chain(l.places.iter().map(|(_, b)| *b)).chain(l.events.iter().map(|(_, b)| *b));
    for b in blobs.chain(l.locals.iter().map(|(_, _, b)| *b)) {
        decoders(b, &header, first_seq);
    }
    through_redb(&l);
});
