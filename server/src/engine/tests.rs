//! Engine unit tests on the in-memory store, wrapped in `FaultyStore` where a test needs
//! a call to fail or block: the paths no end-to-end test reaches.

use super::{Engine, EngineConfig, Error, Retention};
use crate::model::{Channel, EventKind, LocalSchema, MapSchema, Metric, Place};
use crate::store::faulty::{FaultyStore, Gate};
use crate::store::{MemStore, Store};
use std::sync::atomic::Ordering;
use std::sync::Arc;

fn schema() -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        lidar_encoders: Vec::new(),
        channels: vec![Channel::new("g", 2, Metric::L2)],
        vision: LocalSchema::default(),
        lidar: LocalSchema::default(),
        defaults: Default::default(),
    }
}

fn place(id: u64) -> Place {
    let mut p = Place { id, robot_id: "r".into(), session_id: "s".into(), ..Place::default() };
    p.globals.insert("g".into(), vec![id as f32, 1.0]);
    p
}

fn faulty() -> (Arc<FaultyStore>, Engine) {
    faulty_with(EngineConfig { query_threads: 1, ..EngineConfig::default() })
}

fn faulty_with(config: EngineConfig) -> (Arc<FaultyStore>, Engine) {
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    let engine = Engine::open(store.clone(), config).unwrap();
    engine.create_map("m", schema()).unwrap();
    (store, engine)
}

/// What a restart would load: the engine rebuilt from the same store.
fn reopened(store: &Arc<FaultyStore>) -> Engine {
    Engine::open(store.clone(), EngineConfig { query_threads: 1, ..EngineConfig::default() }).unwrap()
}

/// The map as the store holds it now (its incarnation, for store calls).
fn stored(store: &dyn Store, name: &str) -> crate::store::StoredMap {
    store.maps().unwrap().into_iter().find(|m| m.name == name).expect("the map is stored")
}

fn seqs(store: &dyn Store) -> Vec<(u64, EventKind, u64)> {
    store.events(stored(store, "m").at(), 0, 1000).unwrap().into_iter().map(|e| (e.seq, e.kind, e.place_id)).collect()
}

#[test]
fn failed_sync_during_add_keeps_memory_and_store_agreeing() {
    let (store, engine) = faulty();
    store.faults.sync.store(1, Ordering::SeqCst);
    assert!(matches!(engine.add_places("m", vec![place(5)]), Err(Error::OutcomeUnknown(_))));
    // The batch is staged whole: memory shows it, and a retry is refused, not doubled.
    assert_eq!(engine.get_map("m").unwrap().place_count, 1);
    assert!(matches!(engine.add_places("m", vec![place(5)]), Err(Error::AlreadyExists(_))));
    let added = engine.add_places("m", vec![place(0)]).unwrap();
    assert_eq!((added.ids.clone(), added.last_seq), (vec![6], 2), "seq 1 is not handed out twice");
    assert_eq!(seqs(&*store), vec![(1, EventKind::Added, 5), (2, EventKind::Added, 6)]);
    assert_eq!(reopened(&store).get_map("m").unwrap().place_count, 2);
}

#[test]
fn failed_sync_during_delete_keeps_memory_and_store_agreeing() {
    let (store, engine) = faulty();
    engine.add_places("m", vec![place(1), place(2)]).unwrap();
    store.faults.sync.store(1, Ordering::SeqCst);
    assert!(matches!(engine.delete_places("m", &[1], None), Err(Error::OutcomeUnknown(_))));
    // The delete is staged: the place is gone from memory as from the store.
    assert_eq!(engine.get_map("m").unwrap().place_count, 1);
    assert!(matches!(engine.get_place("m", 1), Err(Error::NoPlace { id: 1, .. })));
    assert_eq!(engine.list_places("m", None, None, 0, 10).unwrap().len(), 1);
    let added = engine.add_places("m", vec![place(3)]).unwrap();
    assert_eq!(added.last_seq, 4, "the delete's seq 3 is not reused");
    assert_eq!(
        seqs(&*store),
        vec![(1, EventKind::Added, 1), (2, EventKind::Added, 2), (3, EventKind::Deleted, 1), (4, EventKind::Added, 3)]
    );
    let again = reopened(&store);
    assert_eq!(again.get_map("m").unwrap().place_count, 2);
    assert_eq!(again.get_map("m").unwrap().last_seq, 4);
}

#[test]
fn failed_stage_changes_nothing() {
    let (store, engine) = faulty();
    engine.add_places("m", vec![place(1)]).unwrap();
    store.faults.stage.store(2, Ordering::SeqCst);
    assert!(engine.add_places("m", vec![place(2)]).is_err());
    assert!(engine.delete_places("m", &[1], None).is_err());
    let info = engine.get_map("m").unwrap();
    assert_eq!((info.place_count, info.last_seq), (1, 1));
    assert_eq!(engine.add_places("m", vec![place(2)]).unwrap().last_seq, 2);
}

#[test]
fn create_map_failing_half_way_leaves_the_name_free() {
    let (store, engine) = faulty();
    store.faults.create_after_apply.store(true, Ordering::SeqCst);
    assert!(matches!(engine.create_map("new", schema()), Err(Error::Storage(_))));
    assert!(matches!(engine.get_map("new"), Err(Error::NoMap { .. })));
    assert!(store.maps().unwrap().iter().all(|m| m.name != "new"), "no half-created map for a restart to find");
    store.faults.create_after_apply.store(false, Ordering::SeqCst);
    engine.create_map("new", schema()).expect("the name is free, not ALREADY_EXISTS");
}

#[test]
fn delete_map_failing_after_the_catalog_removal_takes_the_map_down() {
    let (store, engine) = faulty();
    engine.add_places("m", vec![place(1)]).unwrap();
    store.faults.delete_after_apply.store(true, Ordering::SeqCst);
    assert!(engine.delete_map("m").is_err());
    // The store no longer has the map, so the engine must not acknowledge writes to it
    // that the next restart would drop.
    assert!(matches!(engine.add_places("m", vec![place(2)]), Err(Error::NoMap { .. })));
    assert!(matches!(engine.get_map("m"), Err(Error::NoMap { .. })));
    assert!(reopened(&store).list_maps().is_empty());
}

#[test]
fn delete_map_failing_before_any_change_keeps_the_map_serving() {
    let (store, engine) = faulty();
    engine.add_places("m", vec![place(1)]).unwrap();
    store.faults.delete_before_apply.store(true, Ordering::SeqCst);
    assert!(engine.delete_map("m").is_err());
    assert_eq!(engine.add_places("m", vec![place(2)]).unwrap().last_seq, 2);
    assert_eq!(reopened(&store).get_map("m").unwrap().place_count, 2);
}

#[test]
fn an_id_held_by_a_batch_still_syncing_is_refused() {
    let (store, engine) = faulty();
    let engine = Arc::new(engine);
    let (entered_tx, entered) = std::sync::mpsc::channel();
    let (release, release_rx) = std::sync::mpsc::channel();
    *store.gate.lock().unwrap() = Some(Gate { op: "sync", entered: entered_tx, release: release_rx });
    let first = std::thread::spawn({
        let engine = engine.clone();
        move || engine.add_places("m", vec![place(7)])
    });
    entered.recv().unwrap(); // the first batch is staged and waiting on its sync
    let second = engine.add_places("m", vec![place(7)]);
    assert!(matches!(second, Err(Error::AlreadyExists(_))), "got {second:?}");
    release.send(()).unwrap();
    assert_eq!(first.join().unwrap().unwrap().ids, vec![7]);
    assert_eq!(engine.list_places("m", None, None, 0, 10).unwrap().len(), 1, "one place, listed once");
}

#[test]
fn retention_refuses_a_resume_from_before_the_kept_log() {
    let config =
        EngineConfig { query_threads: 1, retention: Retention { events: 10, max_age_s: 0 }, ..Default::default() };
    let (store, engine) = faulty_with(config);
    for id in 1..=40 {
        engine.add_places("m", vec![place(id)]).unwrap();
    }
    let kept = store.events(stored(&*store, "m").at(), 0, 1000).unwrap();
    assert!(kept.len() <= 11, "log trimmed to about 10 (1 % slack), kept {}", kept.len());
    let first = kept[0].seq;
    assert!(matches!(engine.replay("m", 0, 10), Err(Error::OutOfRange(m)) if m.contains("snapshot")));
    assert!(matches!(engine.replay("m", first - 2, 10), Err(Error::OutOfRange(_))));
    assert_eq!(engine.replay("m", first - 1, 100).unwrap().len(), kept.len(), "from the oldest kept on, all of it");
    assert!(matches!(engine.replay("m", 41, 10), Err(Error::OutOfRange(m)) if m.contains("beyond")));
    assert!(engine.replay("m", 40, 10).unwrap().is_empty());
    assert_eq!(engine.get_map("m").unwrap().place_count, 40, "retention never drops places");
    assert!(matches!(reopened(&store).replay("m", 0, 10), Err(Error::OutOfRange(_))), "the same after a restart");
}

#[test]
fn retention_by_age_drops_old_events() {
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    store.create_map(&crate::store::StoredMap::new("m", schema(), 1)).unwrap();
    // A place logged at time 1 ns (long ago), written as an earlier run would have.
    let old = crate::store::Event {
        seq: 1,
        kind: EventKind::Added,
        place_id: 1,
        robot_id: "r".into(),
        time_ns: 1,
        closure: None,
    };
    let commit = crate::store::Commit {
        adds: &[place(1)],
        deletes: &[],
        events: &[old],
        next_id: 2,
        last_seq: 1,
        batches: &[],
        closures: &[],
    };
    store.commit(stored(&*store, "m").at(), &commit).unwrap();
    let config =
        EngineConfig { query_threads: 1, retention: Retention { events: 0, max_age_s: 3600 }, ..Default::default() };
    let engine = Engine::open(store.clone(), config).unwrap();
    engine.add_places("m", vec![place(2)]).unwrap();
    engine.trim_logs();
    assert_eq!(seqs(&*store), vec![(2, EventKind::Added, 2)], "the old event goes, the fresh one stays");
    assert!(matches!(engine.replay("m", 0, 10), Err(Error::OutOfRange(_))));
    assert_eq!(engine.replay("m", 1, 10).unwrap().len(), 1);
}

#[test]
fn a_write_to_a_map_gone_from_the_store_is_not_found() {
    // What a node sees when another deleted the map and it has not caught up yet.
    let (store, engine) = faulty();
    store.delete_map(stored(&*store, "m").at()).unwrap();
    match engine.add_places("m", vec![place(7)]) {
        Err(Error::NoMap { map }) => assert_eq!(map, "m"),
        r => panic!("{r:?}"),
    }
}

#[test]
fn a_retention_age_past_i64_nanoseconds_keeps_the_log() {
    // 10^12 days: the age in ns overflowed i64, the cutoff landed in the future and every
    // event was trimmed.
    let retention = Retention { events: 0, max_age_s: 86_400_000_000_000_000 };
    let (store, engine) = faulty_with(EngineConfig { query_threads: 1, retention, ..Default::default() });
    engine.add_places("m", vec![place(1), place(2)]).unwrap();
    engine.trim_logs();
    assert_eq!(seqs(&*store).len(), 2, "nothing is old enough to go");
}

#[test]
fn a_keyed_batch_is_stored_once_and_a_reused_key_is_refused() {
    let (store, engine) = faulty();
    let batch = vec![place(0), place(0)];
    // The first try's sync fails: its outcome is unknown to the client, which retries.
    store.faults.sync.store(1, Ordering::SeqCst);
    assert!(engine.add_places_keyed("m", batch.clone(), "k1").is_err());
    let retried = engine.add_places_keyed("m", batch.clone(), "k1").unwrap();
    assert_eq!(engine.get_map("m").unwrap().place_count, 2, "the retry added nothing");
    assert_eq!(retried.ids.len(), 2);
    // The retry's answer is as good as the original's would have been: durable, so a
    // read-your-writes query (`min_seq`) at its seq is answered.
    assert!(engine.durable_seq("m").unwrap() >= retried.last_seq);
    assert_eq!(engine.add_places_keyed("m", batch.clone(), "k1").unwrap(), retried, "and again");
    let other = vec![place(0)];
    match engine.add_places_keyed("m", other.clone(), "k1") {
        Err(Error::FailedPrecondition(m)) => assert!(m.contains("\"k1\""), "{m}"),
        r => panic!("a reused key: {r:?}"),
    }
    // A fresh key adds; keys survive a restart.
    engine.add_places_keyed("m", other, "k2").unwrap();
    let engine = reopened(&store);
    assert_eq!(engine.add_places_keyed("m", batch, "k1").unwrap(), retried);
    assert_eq!(engine.get_map("m").unwrap().place_count, 3);
}

/// Runs `f` on another thread and fails the test if it has not finished in 20 s: a
/// deadlock detector, not a timing assertion.
fn finishes<T: Send + 'static>(f: impl FnOnce() -> T + Send + 'static) -> T {
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || tx.send(f()).unwrap());
    rx.recv_timeout(std::time::Duration::from_secs(20)).expect("blocked behind another map's DeleteMap/CreateMap")
}

#[test]
fn a_slow_delete_or_create_map_does_not_stall_other_maps() {
    for op in ["delete_map", "create_map"] {
        let (store, engine) = faulty();
        let engine = Arc::new(engine);
        engine.create_map("slow", schema()).unwrap();
        let (entered_tx, entered) = std::sync::mpsc::channel();
        let (release, release_rx) = std::sync::mpsc::channel();
        *store.gate.lock().unwrap() = Some(Gate { op, entered: entered_tx, release: release_rx });
        let slow = std::thread::spawn({
            let engine = engine.clone();
            move || {
                if op == "delete_map" {
                    engine.delete_map("slow").map(|_| ())
                } else {
                    engine.create_map("new", schema()).map(|_| ())
                }
            }
        });
        entered.recv().unwrap(); // the store call is in progress
        let e = engine.clone();
        let listed = finishes(move || {
            e.add_places("m", vec![place(1)]).unwrap();
            e.get_map("m").unwrap();
            e.list_maps().len()
        });
        assert!(listed >= 2, "{op}: other maps answered");
        release.send(()).unwrap();
        slow.join().unwrap().unwrap();
    }
}

#[test]
fn concurrent_deletes_of_one_map_succeed_once() {
    let (_, engine) = faulty();
    let engine = Arc::new(engine);
    let results: Vec<_> = (0..4)
        .map(|_| {
            let e = engine.clone();
            std::thread::spawn(move || e.delete_map("m"))
        })
        .collect::<Vec<_>>()
        .into_iter()
        .map(|t| t.join().unwrap())
        .collect();
    assert_eq!(results.iter().filter(|r| r.is_ok()).count(), 1);
    assert!(results.iter().filter(|r| r.is_err()).all(|r| matches!(r, Err(Error::NoMap { .. }))));
}

#[test]
fn a_map_created_again_is_a_new_incarnation() {
    let (_, engine) = faulty();
    engine.add_places("m", vec![place(1), place(2)]).unwrap();
    let old = engine.get_map("m").unwrap().uid;
    assert!(engine.resume("m", 2, old, 10).unwrap().is_empty());
    engine.delete_map("m").unwrap();
    engine.create_map("m", schema()).unwrap();
    engine.add_places("m", vec![place(1), place(2), place(3)]).unwrap();
    let new = engine.get_map("m").unwrap().uid;
    assert_ne!(old, new);
    // Seq 2 exists in both incarnations: only the uid tells a stale resume apart.
    assert!(matches!(engine.resume("m", 2, old, 10), Err(Error::FailedPrecondition(m)) if m.contains("uid")));
    assert_eq!(engine.resume("m", 2, new, 10).unwrap().len(), 1);
    assert_eq!(engine.resume("m", 2, 0, 10).unwrap().len(), 1, "uid 0 is not checked");
}

#[test]
fn a_stored_vector_of_the_wrong_length_stops_start_up_naming_the_place() {
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    store.create_map(&crate::store::StoredMap::new("m", schema(), 1)).unwrap();
    let mut bad = place(9);
    bad.globals.insert("g".into(), vec![1.0, 2.0, 3.0]);
    let c = crate::store::Commit {
        adds: &[place(1), bad],
        deletes: &[],
        events: &[],
        next_id: 10,
        last_seq: 2,
        batches: &[],
        closures: &[],
    };
    store.commit(stored(&*store, "m").at(), &c).unwrap();
    let err = Engine::open(store, EngineConfig::default()).err().expect("start-up refused");
    let msg = err.to_string();
    assert!(msg.contains("place 9") && msg.contains("3 values"), "{msg}");
}

#[test]
fn next_id_is_raised_above_the_largest_stored_id_at_start_up() {
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    store.create_map(&crate::store::StoredMap::new("m", schema(), 1)).unwrap();
    // A counter behind the data (an older version, a hand-edited import): 1 while id 41 exists.
    let c = crate::store::Commit {
        adds: &[place(41)],
        deletes: &[],
        events: &[],
        next_id: 1,
        last_seq: 1,
        batches: &[],
        closures: &[],
    };
    store.commit(stored(&*store, "m").at(), &c).unwrap();
    let engine = reopened(&store);
    assert_eq!(engine.add_places("m", vec![place(0)]).unwrap().ids, vec![42]);
}

#[test]
fn a_corrupt_candidate_is_left_out_of_re_ranking_with_a_note() {
    use crate::model::{Filter, LocalFeatures, Modality, Query, Rerank, RerankParams};
    let store = Arc::new(FaultyStore::new(Arc::new(MemStore::new())));
    let engine = Engine::open(store.clone(), EngineConfig { query_threads: 1, ..EngineConfig::default() }).unwrap();
    let mut s = schema();
    s.vision = LocalSchema { descriptor_dim: 4, keypoint_dim: 2, ..Default::default() };
    engine.create_map("m", s).unwrap();
    let feats = |shift: f32| LocalFeatures {
        keypoints: (0..40).map(|i| (i * 7 % 50) as f32 + shift).collect(),
        descriptors: (0..80).map(|i| ((i * 13 % 17) as f32).sin()).collect(),
        ..Default::default()
    };
    let mut a = place(1);
    a.vision = feats(0.0);
    let mut b = place(2);
    b.vision = feats(1.0);
    engine.add_places("m", vec![a, b]).unwrap();
    store.faults.corrupt_local.store(1, Ordering::SeqCst);
    let q = Query {
        min_seq: None,
        exact: false,
        ef_search: 0,
        record_closures: false,
        from_place: 0,
        image: Vec::new(),
        cloud: Default::default(),
        lidar_surface: None,
        channel: String::new(),
        vector: vec![1.0, 1.0],
        vision: feats(0.5),
        lidar: LocalFeatures::default(),
        k: 2,
        candidates: 2,
        rerank: Rerank::Ransac,
        modality: Modality::Vision,
        filter: Filter::default(),
        params: RerankParams { threshold: Some(-1.0), ..Default::default() },
        stamp_ns: 0,
        seed: 1,
    };
    let hits = engine.query("m", q).expect("one unreadable candidate does not fail the query").hits;
    assert_eq!(hits.iter().map(|h| h.place_id).collect::<Vec<_>>(), vec![2, 1], "the unreadable one goes last");
    assert!(hits[1].note.contains("unreadable") && !hits[1].is_match, "{:?}", hits[1]);
    assert!(!hits[0].note.contains("unreadable"));
}

#[test]
fn a_re_ranked_query_stops_when_cancelled_or_past_its_deadline() {
    use crate::model::{Filter, LocalFeatures, Modality, Query, Rerank, RerankParams};
    use std::sync::atomic::AtomicBool;
    let (_, engine) = faulty();
    let mut s = schema();
    s.vision = LocalSchema { descriptor_dim: 2, keypoint_dim: 2, ..Default::default() };
    engine.create_map("v", s).unwrap();
    let feats = LocalFeatures { keypoints: vec![1.0; 8], descriptors: vec![0.5; 8], ..Default::default() };
    let mut p = place(1);
    p.vision = feats.clone();
    engine.add_places("v", vec![p]).unwrap();
    let q = Query {
        min_seq: None,
        exact: false,
        ef_search: 0,
        record_closures: false,
        from_place: 0,
        image: Vec::new(),
        cloud: Default::default(),
        lidar_surface: None,
        channel: String::new(),
        vector: vec![1.0, 1.0],
        vision: feats,
        lidar: LocalFeatures::default(),
        k: 1,
        candidates: 1,
        rerank: Rerank::Ransac,
        modality: Modality::Vision,
        filter: Filter::default(),
        params: RerankParams::default(),
        stamp_ns: 0,
        seed: 1,
    };
    let gone = super::Stop { deadline: None, cancelled: Some(Arc::new(AtomicBool::new(true))) };
    assert!(matches!(engine.query_until("v", q.clone(), gone), Err(Error::Cancelled)));
    let late = super::Stop { deadline: Some(std::time::Instant::now()), cancelled: None };
    assert!(matches!(engine.query_until("v", q.clone(), late), Err(Error::DeadlineExceeded(_))));
    assert_eq!(engine.query_until("v", q, super::Stop::default()).unwrap().hits.len(), 1);
}

#[test]
fn an_id_near_the_top_does_not_push_assigned_ids_past_what_a_client_may_send() {
    let (_, engine) = faulty();
    // The largest id a client may pick for a new place; 2^62 and above are refused.
    let top = (1u64 << 62) - 1;
    assert_eq!(engine.add_places("m", vec![place(top)]).unwrap().ids, [top]);
    for bad in [1u64 << 62, (1 << 63) - 1] {
        let e = engine.add_places("m", vec![place(bad)]).unwrap_err();
        assert!(matches!(e, Error::Invalid(_)), "{bad}: {e:?}");
    }
    // Later assigned ids continue above it...
    let assigned = engine.add_places("m", vec![place(0), place(0)]).unwrap().ids;
    assert_eq!(assigned, [top + 1, top + 2]);
    // ...and each one is an id a client may send back: delete it, add it again by id.
    engine.delete_places("m", &assigned, None).unwrap();
    assert_eq!(engine.add_places("m", vec![place(assigned[0]), place(assigned[1])]).unwrap().ids, assigned);
    // Ids the server has not reached yet stay refused above 2^62.
    assert!(matches!(engine.add_places("m", vec![place(top + 3)]), Err(Error::Invalid(_))));
    assert_eq!(engine.add_places("m", vec![place(0)]).unwrap().ids, [top + 3]);
}
