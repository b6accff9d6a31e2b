//! Several nodes on one store, as engines (no follower threads: each test calls
//! `catch_up` where a follower would have run): the orders of events that real
//! processes reach only by chance, made deterministic. The PostgreSQL ones skip (with a
//! line) unless `PLACEDB_TEST_POSTGRES` is set.

use super::{Engine, EngineConfig, Error, Stop};
use crate::model::Query;
use crate::model::{Channel, MapSchema, Metric, Place};
use crate::store::faulty::{FaultyStore, Gate};
use crate::store::tests::{Fixture, Postgres};
use crate::store::{Commit, Event, MemStore};
use std::sync::Arc;
use std::time::{Duration, Instant};

fn schema(dim: usize) -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        channels: vec![Channel::new("g", dim, Metric::L2)],
        vision: Default::default(),
        lidar: Default::default(),
        defaults: Default::default(),
        lidar_encoders: Vec::new(),
    }
}

fn place(id: u64, dim: usize) -> Place {
    let mut p = Place { id, robot_id: "r".into(), session_id: "s".into(), stamp_ns: 1, ..Place::default() };
    p.globals.insert("g".into(), (0..dim).map(|i| (id + i as u64) as f32).collect());
    p
}

fn config() -> EngineConfig {
    EngineConfig { query_threads: 1, ..EngineConfig::default() }
}

/// The database (dropped with it), node A, node B, and B's store (which can be gated).
type Nodes = (Postgres, Arc<Engine>, Arc<Engine>, Arc<FaultyStore>);

/// Two nodes' engines on one fresh PostgreSQL database.
fn two_nodes() -> Option<Nodes> {
    let db = Postgres::new()?;
    let a = Engine::open(db.open(), config()).unwrap();
    let b_store = Arc::new(FaultyStore::new(db.open()));
    let b = Engine::open(b_store.clone(), config()).unwrap();
    Some((db, Arc::new(a), Arc::new(b), b_store))
}

/// B adds place `id` on a thread of its own; returns once the add is committed in the
/// database and waits (in its sync) before indexing, with the handle and the release.
fn add_held_before_indexing(
    b: &Arc<Engine>,
    b_store: &FaultyStore,
    id: u64,
) -> (std::thread::JoinHandle<super::Result<super::Added>>, std::sync::mpsc::Sender<()>) {
    let (entered_tx, entered) = std::sync::mpsc::channel();
    let (release, release_rx) = std::sync::mpsc::channel();
    *b_store.gate.lock().unwrap() = Some(Gate { op: "sync", entered: entered_tx, release: release_rx });
    let adding = std::thread::spawn({
        let b = b.clone();
        move || b.add_places("m", vec![place(id, 2)])
    });
    entered.recv().unwrap();
    (adding, release)
}

/// [`two_nodes`] with map `m` (2-d) created on A and known to B.
fn two_nodes_with_map() -> Option<Nodes> {
    let nodes = two_nodes()?;
    nodes.1.create_map("m", schema(2)).unwrap();
    nodes.2.catch_up().unwrap();
    Some(nodes)
}

fn query(v: Vec<f32>, min_seq: Option<u64>) -> Query {
    Query { vector: v, k: 1, candidates: 1, min_seq, ..Query::default() }
}

#[test]
fn a_node_that_missed_a_delete_and_create_cannot_write_into_the_new_map() {
    let Some((_db, a, b, _)) = two_nodes_with_map() else { return };
    // B deletes the map and creates it again with another schema; A has not caught up.
    b.delete_map("m").unwrap();
    b.create_map("m", schema(3)).unwrap();
    match a.add_places("m", vec![place(7, 2)]) {
        Err(Error::NoMap { map }) => assert_eq!(map, "m"),
        other => panic!("a write validated against the old incarnation landed: {other:?}"),
    }
    b.catch_up().unwrap();
    assert_eq!(b.get_map("m").unwrap().place_count, 0, "the new map holds nothing of the old schema");
    // Once caught up, A writes into the new incarnation with its schema.
    a.catch_up().unwrap();
    a.add_places("m", vec![place(8, 3)]).unwrap();
}

#[test]
fn a_followed_record_that_does_not_fit_the_schema_is_quarantined_not_indexed() {
    let Some((db, a, b, _)) = two_nodes() else { return };
    a.create_map("m", schema(2)).unwrap();
    a.add_places("m", vec![place(1, 2)]).unwrap();
    b.catch_up().unwrap();
    // A row written by something that skipped validation (a bug, an older build).
    let store = db.open();
    let stored = store.maps().unwrap().remove(0);
    let bad = Place { seq: 2, ..place(2, 3) };
    let ev = Event {
        seq: 2,
        kind: crate::model::EventKind::Added,
        place_id: 2,
        robot_id: "r".into(),
        time_ns: 1,
        closure: None,
    };
    let c = Commit { adds: &[bad], deletes: &[], events: &[ev], next_id: 3, last_seq: 2, batches: &[], closures: &[] };
    store.commit(stored.at(), &c).unwrap();
    assert_eq!(b.catch_up().unwrap(), 1);
    assert_eq!(b.get_map("m").unwrap().place_count, 1, "the bad row is not indexed");
    assert_eq!(b.map("m").unwrap().read().quarantined.len(), 1);
    let hit = &b.query("m", query(vec![1.0, 2.0], None)).unwrap().hits[0];
    assert_eq!((hit.place_id, hit.global_distance), (1, 0.0), "the index is not misaligned");
}

#[test]
fn catch_up_keeps_a_map_created_here_after_it_read_the_heads() {
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    let engine = Engine::open(store.clone(), config()).unwrap();
    // The follower read the catalog (no maps) just before this node created one.
    *store.faults.frozen_heads.lock().unwrap() = Some(Vec::new());
    engine.create_map("m", schema(2)).unwrap();
    engine.catch_up().unwrap();
    engine.add_places("m", vec![place(1, 2)]).expect("the new map is still there");
    // A map really gone from the store is dropped.
    let stored = store.inner.maps().unwrap().remove(0);
    store.inner.delete_map(stored.at()).unwrap();
    engine.catch_up().unwrap();
    assert!(matches!(engine.get_map("m"), Err(Error::NoMap { .. })));
}

#[test]
fn a_min_seq_read_waits_without_the_writer_lock_and_within_its_deadline() {
    let Some((_db, a, b, _)) = two_nodes_with_map() else { return };
    let seq = a.add_places("m", vec![place(1, 2)]).unwrap().last_seq;
    // A writer of B holds the map's writer lock (here: the test) while a reader asks
    // for A's write on B.
    let live = b.map("m").unwrap();
    let writer = live.lock_writer();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn({
        let b = b.clone();
        move || {
            let stop = Stop { deadline: Some(Instant::now() + Duration::from_millis(300)), cancelled: None };
            tx.send(b.query_until("m", query(vec![1.0, 2.0], Some(seq)), stop)).unwrap();
        }
    });
    let answer = rx.recv_timeout(Duration::from_secs(20)).expect("the reader waited on the writer lock");
    assert!(matches!(answer, Err(Error::Unavailable(ref m)) if m.contains("min_seq")), "{answer:?}");
    drop(writer);
    // A reader waiting when the follower applies the write is answered then.
    let waiting = std::thread::spawn({
        let b = b.clone();
        move || {
            let stop = Stop { deadline: Some(Instant::now() + Duration::from_secs(20)), cancelled: None };
            b.query_until("m", query(vec![1.0, 2.0], Some(seq)), stop)
        }
    });
    b.catch_up().unwrap();
    assert_eq!(waiting.join().unwrap().unwrap().hits[0].place_id, 1);
}

#[test]
fn a_delete_followed_between_a_local_stage_and_its_index_is_not_undone() {
    let Some((_db, a, b, b_store)) = two_nodes_with_map() else { return };
    // B's add is staged (committed in the database) and waits before indexing.
    let (adding, release) = add_held_before_indexing(&b, &b_store, 7);
    // A sees the place and deletes it; B's follower applies the delete first.
    a.catch_up().unwrap();
    assert_eq!(a.delete_places("m", &[7], None).unwrap().deleted, 1);
    b.catch_up().unwrap();
    release.send(()).unwrap();
    adding.join().unwrap().unwrap();
    assert!(matches!(b.get_place("m", 7), Err(Error::NoPlace { id: 7, .. })), "the deleted place came back on B");
    assert_eq!(b.get_map("m").unwrap().place_count, 0);
}

#[test]
fn a_place_deleted_and_added_again_within_one_page_is_followed() {
    let Some((_db, a, b, _)) = two_nodes_with_map() else { return };
    a.add_places("m", vec![place(5, 2)]).unwrap();
    a.delete_places("m", &[5], None).unwrap();
    let again = Place { labels: [("again".to_string(), "yes".to_string())].into(), ..place(5, 2) };
    a.add_places("m", vec![again]).unwrap();
    assert_eq!(b.catch_up().unwrap(), 3, "one page: added, deleted, added again");
    let p = b.get_place("m", 5).expect("the re-added place is indexed on B");
    assert_eq!(p.labels["again"], "yes");
    assert!(matches!(b.add_places("m", vec![place(5, 2)]), Err(Error::AlreadyExists(_))));
}

#[test]
fn a_stale_node_deleting_a_map_created_again_elsewhere_gets_not_found() {
    let Some((_db, a, b, _)) = two_nodes_with_map() else { return };
    a.delete_map("m").unwrap();
    a.create_map("m", schema(2)).unwrap();
    a.add_places("m", vec![place(1, 2)]).unwrap();
    // B still holds the first incarnation: its delete must not remove the second.
    assert!(matches!(b.delete_map("m"), Err(Error::NoMap { .. })));
    assert_eq!(a.get_map("m").unwrap().place_count, 1);
    b.catch_up().unwrap();
    assert_eq!(b.get_map("m").unwrap().place_count, 1);
}

#[test]
fn a_min_seq_read_waits_for_an_earlier_local_write_still_being_indexed() {
    let Some((_db, a, b, b_store)) = two_nodes_with_map() else { return };
    // B's add of place 1 (seq 1) is committed and waits before indexing...
    let (adding, release) = add_held_before_indexing(&b, &b_store, 1);
    // ...while A adds place 2 (seq 2) and B's follower applies it.
    let seq = a.add_places("m", vec![place(2, 2)]).unwrap().last_seq;
    b.catch_up().unwrap();
    let stop = || Stop { deadline: Some(Instant::now() + Duration::from_millis(200)), cancelled: None };
    let early = b.query_until("m", Query { k: 2, candidates: 2, ..query(vec![1.0, 2.0], Some(seq)) }, stop());
    assert!(matches!(early, Err(Error::Unavailable(_))), "answered seq {seq} without seq 1: {early:?}");
    release.send(()).unwrap();
    adding.join().unwrap().unwrap();
    let q = Query { k: 2, candidates: 2, ..query(vec![1.0, 2.0], Some(seq)) };
    assert_eq!(b.query_until("m", q, stop()).unwrap().hits.len(), 2);
}
