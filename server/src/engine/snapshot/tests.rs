//! Export and import through the engine, across backends (memory → sled → redb).

use super::format;
use crate::engine::{Engine, EngineConfig, Error};
use crate::model::{Channel, LocalFeatures, LocalSchema, MapSchema, Metric, Place};
use crate::store::{MemStore, RedbStore, SledStore, Store};
use std::sync::Arc;

fn schema() -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        channels: vec![Channel::new("g", 2, Metric::L2)],
        vision: LocalSchema { descriptor_dim: 2, keypoint_dim: 2, ..Default::default() },
        lidar: LocalSchema::default(),
        defaults: Default::default(),
        lidar_encoders: Vec::new(),
    }
}

fn place(i: u64) -> Place {
    let mut p = Place { robot_id: "r".into(), session_id: "s".into(), stamp_ns: i as i64, ..Place::default() };
    p.globals.insert("g".into(), vec![i as f32, 1.0]);
    if i.is_multiple_of(2) {
        p.vision = LocalFeatures { keypoints: vec![1.0, 2.0], descriptors: vec![0.5, i as f32], ..Default::default() };
    }
    p
}

fn engine(store: impl Store + 'static) -> Engine {
    Engine::open(Arc::new(store), EngineConfig { query_threads: 1, ..EngineConfig::default() }).unwrap()
}

fn export(e: &Engine, map: &str) -> Vec<u8> {
    let mut out = Vec::new();
    let done = e.export_map(map, &mut out).unwrap();
    assert_eq!(done.bytes, out.len() as u64);
    out
}

/// Whether the store holds nothing under `name`, not even an unfinished import.
fn name_free(e: &Engine, name: &str) -> bool {
    let probe = crate::store::StoredMap::new(name, schema(), 1);
    let free = e.store.create_map(&probe).unwrap();
    if free {
        e.store.delete_map(probe.at()).unwrap();
    }
    free
}

fn import(e: &Engine, map: &str, bytes: &[u8]) -> crate::engine::Result<crate::model::MapInfo> {
    let mut spool = e.spool().unwrap();
    spool.write(bytes).unwrap();
    e.import_map(map, spool.finish().unwrap())
}

#[test]
fn a_map_moves_between_backends_unchanged() {
    let src = engine(MemStore::new());
    src.create_map("m", schema()).unwrap();
    for chunk in (1..=300).collect::<Vec<u64>>().chunks(100) {
        src.add_places("m", chunk.iter().map(|i| place(*i)).collect()).unwrap();
    }
    src.delete_places("m", &[3, 4], None).unwrap();
    src.register_robot("m", "r", [7; 32]).unwrap();
    let file = export(&src, "m");

    let dir = tempfile::tempdir().unwrap();
    let sled = engine(SledStore::open(&dir.path().join("sled"), 1 << 20).unwrap());
    let info = import(&sled, "copy", &file).unwrap();
    assert_eq!((info.place_count, info.last_seq), (298, 302));
    for id in [1, 2, 5, 150, 300] {
        assert_eq!(sled.get_place("copy", id).unwrap(), src.get_place("m", id).unwrap(), "place {id}");
    }
    assert!(sled.get_place("copy", 3).is_err(), "deleted places stay deleted");
    assert_eq!(sled.robot_secret_hash("copy", "r").unwrap(), Some([7; 32]));
    let added = sled.add_places("copy", vec![place(0)]).unwrap();
    assert_eq!((added.ids, added.last_seq), (vec![301], 303), "counters carry over");
    assert!(matches!(sled.replay("copy", 1, 10), Err(Error::OutOfRange(_))), "the log starts empty");

    // sled → redb: a sled export (writer lock held) reads back the same.
    let again = export(&sled, "copy");
    let redb = engine(RedbStore::open(&dir.path().join("x.redb"), 1 << 20).unwrap());
    let info = import(&redb, "copy", &again).unwrap();
    assert_eq!((info.place_count, info.last_seq), (299, 303));
    assert_eq!(redb.get_place("copy", 301).unwrap(), sled.get_place("copy", 301).unwrap());
    assert!(matches!(import(&redb, "copy", &again), Err(Error::AlreadyExists(_))));
    assert!(matches!(import(&redb, "bad/name", &again), Err(Error::Invalid(_))));
}

#[test]
fn a_damaged_file_creates_nothing() {
    let src = engine(MemStore::new());
    src.create_map("m", schema()).unwrap();
    src.add_places("m", (1..=5).map(place).collect()).unwrap();
    let file = export(&src, "m");
    let dst = engine(MemStore::new());
    let mut flipped = file.clone();
    flipped[file.len() / 2] ^= 0x10;
    for (bad, expect) in [
        (&file[..file.len() - 1], format!("truncated after {} bytes", file.len() - 1)),
        (&flipped[..], "checksum mismatch".to_string()),
        (&b"hello"[..], "not a placedb snapshot".to_string()),
    ] {
        let e = import(&dst, "n", bad).unwrap_err();
        assert!(e.to_string().contains(&expect), "{e}");
        assert!(dst.get_map("n").is_err());
        assert!(dst.store.maps().unwrap().is_empty() && name_free(&dst, "n"));
    }
    // A whole file that breaks a rule (here: a place the schema refuses) is removed again.
    let mut w = format::SnapshotWriter::new(Vec::new()).unwrap();
    let mut r = SnapshotReaderFrames::read(&file);
    if let Some(format::Frame::Place(p)) = r.iter_mut().find(|f| matches!(f, format::Frame::Place(_))) {
        p.place.as_mut().unwrap().globals.clear();
    }
    r.iter().for_each(|f| w.write(f).unwrap());
    let e = import(&dst, "n", &w.finish().unwrap().0).unwrap_err();
    assert!(e.to_string().contains("file.places[0]"), "{e}");
    assert!(name_free(&dst, "n"), "the half-imported map is gone");
}

struct SnapshotReaderFrames;

impl SnapshotReaderFrames {
    fn read(b: &[u8]) -> Vec<format::Frame> {
        let mut r = format::SnapshotReader::new(b).unwrap();
        std::iter::from_fn(|| r.next_frame().unwrap()).collect()
    }
}

#[test]
fn idempotency_keys_travel_with_the_snapshot_through_every_backend() {
    let src = engine(MemStore::new());
    src.create_map("m", schema()).unwrap();
    let batch: Vec<Place> = (1..=3).map(place).collect();
    let first = src.add_places_keyed("m", batch.clone(), "rover-7").unwrap();
    let dir = tempfile::tempdir().unwrap();
    let sled = engine(SledStore::open(&dir.path().join("sled"), 1 << 20).unwrap());
    import(&sled, "copy", &export(&src, "m")).unwrap();
    let redb = engine(RedbStore::open(&dir.path().join("x.redb"), 1 << 20).unwrap());
    import(&redb, "copy", &export(&sled, "copy")).unwrap();
    for e in [&sled, &redb] {
        // A robot retrying against the restored map is answered once, and a reused key
        // is still told apart.
        assert_eq!(e.add_places_keyed("copy", batch.clone(), "rover-7").unwrap(), first);
        assert_eq!(e.get_map("copy").unwrap().place_count, 3);
        assert!(matches!(
            e.add_places_keyed("copy", batch[..1].to_vec(), "rover-7"),
            Err(Error::FailedPrecondition(_))
        ));
    }
}
