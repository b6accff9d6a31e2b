//! One conformance suite for every backend (tantivy's directory test suite is the
//! model): each test is a function over a [`Fixture`], and `conformance!` runs all of
//! them against redb, sled and the in-memory store.

use super::{BatchKey, Commit, MemStore, RedbStore, Store, StoredMap, StoredRobot};
use crate::model::{EventKind, Place};
use std::sync::Arc;

pub(crate) mod fixtures;
pub use fixtures::Fixture;
pub(crate) use fixtures::Postgres;
use fixtures::{add, ev, meta, place, r, schema, stored, Mem, Objects, Redb, Sled};

pub fn round_trip_survives_reopen(f: &dyn Fixture) {
    let big = place(7, 300);
    let small = place(8, 1);
    let bare = Place { id: 9, seq: 3, ..Place::default() };
    let m = stored("m");
    {
        let s = f.open();
        assert!(s.create_map(&m).unwrap());
        assert!(!s.create_map(&stored("m")).unwrap(), "a taken name is refused");
        add(&*s, "m", &[big.clone(), small.clone(), bare.clone()], 1, 5);
    }
    let s = f.open();
    let maps = s.maps().unwrap();
    assert_eq!(maps.len(), 1);
    assert_eq!((maps[0].next_id, maps[0].last_seq, maps[0].first_seq), (10, 3, 1));
    assert_eq!(maps[0].schema, schema());
    assert_eq!(maps[0].created_ns, 42);
    assert_eq!(maps[0].uid, m.uid, "the incarnation survives a reopen");
    assert_eq!(s.get_place(r("m"), 7, true).unwrap().unwrap(), big, "every float comes back");
    assert_eq!(s.get_place(r("m"), 8, true).unwrap().unwrap(), small);
    assert_eq!(s.get_place(r("m"), 9, true).unwrap().unwrap(), bare);
    assert_eq!(s.get_place(r("m"), 7, false).unwrap().unwrap(), meta(&big), "no local features unless asked");
    assert!(s.get_place(r("m"), 10, true).unwrap().is_none());
    let mut seen = Vec::new();
    s.for_each_place(r("m"), &mut |_, p| seen.push(p.unwrap())).unwrap();
    assert_eq!(seen, vec![meta(&big), meta(&small), bare], "metadata only, in id order");
}

pub fn staged_batches_share_one_sync(f: &dyn Fixture) {
    {
        let s = f.open();
        s.create_map(&stored("m")).unwrap();
        for id in 1..=5u64 {
            let e = [ev(id, EventKind::Added, id, 1)];
            let c = Commit {
                adds: &[place(id, 2)],
                deletes: &[],
                events: &e,
                next_id: id + 1,
                last_seq: id,
                batches: &[],
                closures: &[],
            };
            s.stage(r("m"), &c).unwrap();
            assert!(s.get_place(r("m"), id, true).unwrap().is_some(), "a staged batch is readable at once");
        }
        s.sync().unwrap();
        s.sync().unwrap();
    }
    let s = f.open();
    assert_eq!(s.maps().unwrap()[0].last_seq, 5);
    for id in 1..=5 {
        assert_eq!(s.get_place(r("m"), id, true).unwrap().unwrap(), place(id, 2));
    }
}

pub fn deletes_remove_places_and_features(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    add(&*s, "m", &[place(1, 50), place(2, 50), place(3, 50)], 1, 1);
    let e = [ev(4, EventKind::Deleted, 2, 1), ev(5, EventKind::Deleted, 99, 1)];
    s.commit(
        r("m"),
        &Commit {
            adds: &[place(4, 3)],
            deletes: &[2, 99],
            events: &e,
            next_id: 5,
            last_seq: 5,
            batches: &[],
            closures: &[],
        },
    )
    .unwrap();
    drop(s);
    let s = f.open();
    assert!(s.get_place(r("m"), 2, true).unwrap().is_none());
    assert_eq!(s.get_place(r("m"), 3, true).unwrap().unwrap(), place(3, 50), "a neighbour's features are untouched");
    let mut ids = Vec::new();
    s.for_each_place(r("m"), &mut |id, p| ids.push((id, p.unwrap().id))).unwrap();
    assert_eq!(ids, vec![(1, 1), (3, 3), (4, 4)], "the key's id is the place's");
    // A place added again under a deleted id carries only its new features.
    let e = [ev(6, EventKind::Added, 2, 1)];
    s.commit(
        r("m"),
        &Commit {
            adds: &[place(2, 1)],
            deletes: &[],
            events: &e,
            next_id: 5,
            last_seq: 6,
            batches: &[],
            closures: &[],
        },
    )
    .unwrap();
    assert_eq!(s.get_place(r("m"), 2, true).unwrap().unwrap(), place(2, 1));
}

pub fn events_in_seq_order_with_limits(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    add(&*s, "m", &[place(1, 1), place(2, 1), place(3, 1)], 1, 77);
    let e = [ev(4, EventKind::Deleted, 1, 78)];
    s.commit(
        r("m"),
        &Commit { adds: &[], deletes: &[1], events: &e, next_id: 4, last_seq: 4, batches: &[], closures: &[] },
    )
    .unwrap();
    let all = s.events(r("m"), 0, 100).unwrap();
    assert_eq!(all.iter().map(|e| e.seq).collect::<Vec<_>>(), vec![1, 2, 3, 4]);
    assert_eq!(all[3], ev(4, EventKind::Deleted, 1, 78), "kind, place, robot and time round-trip");
    assert_eq!(s.events(r("m"), 1, 2).unwrap().iter().map(|e| e.seq).collect::<Vec<_>>(), vec![2, 3]);
    assert!(s.events(r("m"), 4, 10).unwrap().is_empty());
    assert!(s.events(r("m"), u64::MAX, 10).unwrap().is_empty());
}

pub fn trim_drops_the_oldest_events(f: &dyn Fixture) {
    {
        let s = f.open();
        s.create_map(&stored("m")).unwrap();
        add(&*s, "m", &[place(1, 1), place(2, 1)], 1, 100);
        add(&*s, "m", &[place(3, 1), place(4, 1)], 3, 0); // time unknown (old logs)
        add(&*s, "m", &[place(5, 1), place(6, 1)], 5, 300);
        assert_eq!(s.trim_events(r("m"), 0, 50).unwrap(), 1, "nothing is older than 50");
        assert_eq!(s.trim_events(r("m"), 0, 200).unwrap(), 3, "age stops at an event of unknown time");
        assert_eq!(s.trim_events(r("m"), 5, 0).unwrap(), 5, "by count");
    }
    let s = f.open();
    assert_eq!(s.maps().unwrap()[0].first_seq, 5, "the trimmed start survives a reopen");
    assert_eq!(s.events(r("m"), 0, 10).unwrap().iter().map(|e| e.seq).collect::<Vec<_>>(), vec![5, 6]);
    assert_eq!(s.trim_events(r("m"), 100, 0).unwrap(), 7, "an emptied log starts after the last seq");
    assert_eq!(s.maps().unwrap()[0].first_seq, 7);
    assert!(s.get_place(r("m"), 1, false).unwrap().is_some(), "trimming the log keeps the places");
}

pub fn deleted_map_leaves_nothing_behind(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    s.create_map(&stored("other")).unwrap();
    add(&*s, "m", &[place(1, 20)], 1, 1);
    add(&*s, "other", &[place(1, 2)], 1, 1);
    let robot = StoredRobot { robot_id: "r".into(), secret_hash: [7; 32], created_ns: 1 };
    assert!(s.put_robot(r("m"), &robot).unwrap());
    assert!(s.delete_map(r("m")).unwrap());
    assert!(!s.delete_map(r("m")).unwrap());
    drop(s);
    let s = f.open();
    assert_eq!(s.maps().unwrap().iter().map(|m| m.name.as_str()).collect::<Vec<_>>(), vec!["other"]);
    assert!(s.create_map(&stored("m")).unwrap());
    assert!(s.get_place(r("m"), 1, true).unwrap().is_none(), "a new map under an old name starts empty");
    assert!(s.events(r("m"), 0, 10).unwrap().is_empty());
    assert!(s.robots(r("m")).unwrap().is_empty());
    assert_eq!(s.maps().unwrap().iter().find(|m| m.name == "m").unwrap().last_seq, 0);
    assert_eq!(s.get_place(r("other"), 1, true).unwrap().unwrap(), place(1, 2), "other maps untouched");
}

pub fn robots_register_once(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    let a = StoredRobot { robot_id: "rover-a".into(), secret_hash: [1; 32], created_ns: 5 };
    let b = StoredRobot { robot_id: "rover-b".into(), secret_hash: [2; 32], created_ns: 6 };
    assert!(s.put_robot(r("m"), &a).unwrap());
    assert!(!s.put_robot(r("m"), &StoredRobot { secret_hash: [9; 32], ..a.clone() }).unwrap());
    assert!(s.put_robot(r("m"), &b).unwrap());
    drop(s);
    let s = f.open();
    assert_eq!(s.get_robot(r("m"), "rover-a").unwrap().unwrap(), a, "the first registration stands");
    assert_eq!(s.robots(r("m")).unwrap(), vec![a.clone(), b.clone()]);
    assert!(s.delete_robot(r("m"), "rover-a").unwrap());
    assert!(!s.delete_robot(r("m"), "rover-a").unwrap());
    assert!(s.get_robot(r("m"), "rover-a").unwrap().is_none());
}

pub fn byte_count_follows_adds_and_deletes(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    let empty = s.bytes_on_disk(r("m")).unwrap();
    add(&*s, "m", &[place(1, 100), place(2, 100)], 1, 1);
    let two = s.bytes_on_disk(r("m")).unwrap();
    assert!(two >= empty + 2 * 4 * 128 * 100, "at least the descriptors: {empty} -> {two}");
    let e = [ev(3, EventKind::Deleted, 1, 1)];
    s.commit(
        r("m"),
        &Commit { adds: &[], deletes: &[1], events: &e, next_id: 3, last_seq: 3, batches: &[], closures: &[] },
    )
    .unwrap();
    let one = s.bytes_on_disk(r("m")).unwrap();
    assert!(one < two - 4 * 128 * 90, "a delete gives its bytes back: {two} -> {one}");
    drop(s);
    assert_eq!(f.open().bytes_on_disk(r("m")).unwrap(), one, "the count survives a reopen");
}

pub fn unfinished_import_is_invisible_and_dropped(f: &dyn Fixture) {
    let s = f.open();
    let hidden = StoredMap { importing: true, ..stored("imp") };
    assert!(s.create_map(&hidden).unwrap());
    add(&*s, "imp", &[place(1, 2)], 1, 1);
    s.create_map(&StoredMap { importing: true, ..stored("done") }).unwrap();
    s.finish_import(r("done")).unwrap();
    drop(s);
    let s = f.open();
    let names: Vec<String> = s.maps().unwrap().into_iter().map(|m| m.name).collect();
    assert_eq!(names, vec!["done".to_string()]);
    assert!(s.create_map(&stored("imp")).unwrap(), "the unfinished import's name is free again");
    assert!(s.get_place(r("imp"), 1, false).unwrap().is_none());
}

pub fn views_read_one_moment(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    add(&*s, "m", &[place(1, 10), place(2, 10)], 1, 1);
    let robot = StoredRobot { robot_id: "r".into(), secret_hash: [3; 32], created_ns: 9 };
    s.put_robot(r("m"), &robot).unwrap();
    assert!(s.view(r("nope")).unwrap().is_none());
    let view = s.view(r("m")).unwrap().unwrap();
    assert_eq!((view.map().last_seq, view.map().next_id), (2, 3));
    if s.consistent_views() {
        let e = [ev(3, EventKind::Deleted, 1, 1), ev(4, EventKind::Added, 3, 1)];
        s.commit(
            r("m"),
            &Commit {
                adds: &[place(3, 1)],
                deletes: &[1],
                events: &e,
                next_id: 4,
                last_seq: 4,
                batches: &[],
                closures: &[],
            },
        )
        .unwrap();
    }
    let mut seen = Vec::new();
    view.for_each_place(true, &mut |p| {
        seen.push(p);
        Ok(())
    })
    .unwrap();
    assert_eq!(seen, vec![place(1, 10), place(2, 10)], "the view does not see later writes");
    assert_eq!(view.get_place(1, true).unwrap().unwrap(), place(1, 10));
    assert_eq!(view.robots().unwrap(), vec![robot]);
}

/// Writers syncing while others commit durably (robots, trims) from other threads: all
/// of it finishes. redb once took its two locks in opposite orders here and hung.
pub fn durable_writes_and_syncs_from_many_threads_finish(f: &dyn Fixture) {
    let s = f.open();
    s.create_map(&stored("m")).unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    for t in 0..4u64 {
        let (s, tx) = (s.clone(), tx.clone());
        std::thread::spawn(move || {
            for i in 0..60u64 {
                if t < 2 {
                    let id = 1 + t * 1000 + i;
                    let c = Commit {
                        adds: &[place(id, 1)],
                        deletes: &[],
                        events: &[],
                        next_id: id + 1,
                        last_seq: id,
                        batches: &[],
                        closures: &[],
                    };
                    s.stage(r("m"), &c).unwrap();
                    s.sync().unwrap();
                } else {
                    let robot = StoredRobot { robot_id: format!("r{t}-{i}"), secret_hash: [1; 32], created_ns: 1 };
                    s.put_robot(r("m"), &robot).unwrap();
                    s.trim_events(r("m"), 0, 0).unwrap();
                }
            }
            tx.send(()).unwrap();
        });
    }
    for _ in 0..4 {
        rx.recv_timeout(std::time::Duration::from_secs(60)).expect("a store call is stuck (deadlock)");
    }
    assert_eq!(s.robots(r("m")).unwrap().len(), 120);
}

pub fn batch_keys_are_stored_with_the_batch_and_trimmed(f: &dyn Fixture) {
    let key = |k: &str, ids: Vec<u64>, time_ns: i64| BatchKey {
        key: k.into(),
        digest: [k.len() as u8; 32],
        last_seq: ids.len() as u64,
        ids,
        time_ns,
    };
    {
        let s = f.open();
        s.create_map(&stored("m")).unwrap();
        assert_eq!(s.batch(r("m"), "k1").unwrap(), None);
        let mut seq = 0;
        for (i, (k, t)) in [("k1", 10), ("k2", 20), ("k3", 30), ("k4", 40)].into_iter().enumerate() {
            let id = i as u64 + 1;
            seq += 1;
            let b = key(k, vec![id], t);
            let e = [ev(seq, EventKind::Added, id, 1)];
            let c = Commit {
                adds: &[place(id, 1)],
                deletes: &[],
                events: &e,
                next_id: id + 1,
                last_seq: seq,
                batches: std::slice::from_ref(&b),
                closures: &[],
            };
            s.stage(r("m"), &c).unwrap();
            assert_eq!(s.batch(r("m"), k).unwrap(), Some(b), "a staged key is found at once");
        }
        s.sync().unwrap();
    }
    let s = f.open();
    assert_eq!(s.batch(r("m"), "k2").unwrap(), Some(key("k2", vec![2], 20)), "keys survive a reopen");
    // Keep the newest 2, drop only what is older than 25 as well: k1 and k2 go.
    assert_eq!(s.trim_batches(r("m"), 25, 2).unwrap(), 2);
    assert_eq!(s.batch(r("m"), "k1").unwrap(), None);
    assert_eq!(s.batch(r("m"), "k2").unwrap(), None);
    assert!(s.batch(r("m"), "k3").unwrap().is_some());
    // Within the count nothing goes, however old.
    assert_eq!(s.trim_batches(r("m"), i64::MAX, 2).unwrap(), 0);
    assert!(s.batch(r("m"), "k4").unwrap().is_some());
    // Keys belong to their map: a new map of the same name starts without them.
    s.delete_map(r("m")).unwrap();
    s.create_map(&stored("m")).unwrap();
    assert_eq!(s.batch(r("m"), "k4").unwrap(), None);
}

mod incarnation;
use incarnation::*;

macro_rules! conformance {
    ($backend:ident, $fixture:expr) => {
        conformance!(@mod $backend, $fixture; byte_count_follows_adds_and_deletes);
    };
    // Local features in a bucket: the store's own bytes on disk leave them out.
    ($backend:ident, $fixture:expr, features_elsewhere) => {
        conformance!(@mod $backend, $fixture;);
    };
    (@mod $backend:ident, $fixture:expr; $($extra:ident),*) => {
        mod $backend {
            use super::*;
            conformance!(@each $fixture; round_trip_survives_reopen, staged_batches_share_one_sync,
                deletes_remove_places_and_features, events_in_seq_order_with_limits,
                trim_drops_the_oldest_events, deleted_map_leaves_nothing_behind, robots_register_once,
                unfinished_import_is_invisible_and_dropped,
                views_read_one_moment, durable_writes_and_syncs_from_many_threads_finish,
                batch_keys_are_stored_with_the_batch_and_trimmed, a_stale_incarnation_cannot_write_the_new_one
                $(, $extra)*);
        }
    };
    (@each $fixture:expr; $($test:ident),*) => {
        $(#[test] fn $test() { super::$test(&$fixture); })*
    };
}

conformance!(redb, Redb(tempfile::tempdir().unwrap()));
conformance!(sled, Sled(tempfile::tempdir().unwrap()));
conformance!(mem, Mem(Arc::new(MemStore::new())));
conformance!(
    objects,
    Objects(tempfile::tempdir().unwrap(), Arc::new(object_store::memory::InMemory::new())),
    features_elsewhere
);
// Skipped (with a line on stderr) unless PLACEDB_TEST_POSTGRES names a server.
conformance!(
    postgres,
    match Postgres::new() {
        Some(f) => f,
        None => return,
    }
);

#[test]
fn redb_chunks_keep_the_file_near_the_payload() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.redb");
    let s = RedbStore::open(&path, 8 << 20).unwrap();
    s.create_map(&stored("m")).unwrap();
    let places: Vec<Place> = (1..=200).map(|id| place(id, 300)).collect();
    for (i, batch) in places.chunks(10).enumerate() {
        add(&s, "m", batch, 1 + 10 * i as u64, 1);
    }
    let payload = s.bytes_on_disk(r("m")).unwrap();
    drop(s);
    let file = std::fs::metadata(&path).unwrap().len();
    assert!((file as f64) < 1.25 * payload as f64, "file {file} B for {payload} B of records");
}
