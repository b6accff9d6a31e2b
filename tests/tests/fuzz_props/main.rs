//! The fuzzers' properties on stable, in the normal test run (seeded, modest case
//! counts; `scripts/fuzz` runs the libFuzzer targets in `fuzz/` where nightly exists):
//!
//! - request validation: arbitrary prost bytes (mutated encodings of real requests)
//!   and arbitrary-but-structured messages near every limit go through the conversion
//!   and validation the gRPC handlers run, with the default `Limits`, and into an engine:
//!   what validation refuses the engine refuses as invalid, what it accepts converts
//!   back to the same wire message and is served (stored places read back as sent, a
//!   query without re-ranking answers, a schema creates a map that reads back as sent);
//! - REST bodies: arbitrary and mutated JSON against the real server on loopback, for
//!   every route that takes a body: never a 5xx, a body that is no JSON is a 400, what
//!   validation refuses is a 400, and the server answers normally afterwards.
//!
//! The store's record decoders and the snapshot reader have their own property tests
//! (server/src/store/records/tests.rs, engine/snapshot/tests.rs).

use placedb_client::pb;
use placedb_server::api::convert;
use placedb_server::engine::{Engine, EngineConfig, Error};
use placedb_server::model::{self as m, validate_map_name, Invalid, Limits};
use placedb_server::store::MemStore;
use placedb_tests::{http_request, random_place, Server};
use proptest::prelude::*;
use proptest::test_runner::{Config, RngSeed, TestCaseError, TestRunner};
use prost::Message;
use rand::{rngs::StdRng, SeedableRng};
use serde_json::{json, Value};
use std::sync::Arc;

const DIM: u32 = 4;
/// Ids of the places every engine here starts with.
const SEEDED: [u64; 2] = [1, 2];

fn config(cases: u32) -> Config {
    Config { cases, rng_seed: RngSeed::Fixed(0x5eed_f022), failure_persistence: None, ..Config::default() }
}

fn wire_schema() -> pb::MapSchema {
    placedb_tests::schema(DIM, pb::Metric::Cosine)
}

fn model_schema() -> m::MapSchema {
    let mut s = convert::schema(Some(wire_schema())).unwrap();
    s.validate(&Limits::default()).unwrap();
    s
}

fn seed_places() -> Vec<pb::Place> {
    let mut rng = StdRng::seed_from_u64(11);
    SEEDED.iter().map(|&id| pb::Place { id, ..random_place(&mut rng, DIM as usize, "r1", id as i64) }).collect()
}

/// A fresh engine on a MemStore with map `m` ([`wire_schema`]) and the [`SEEDED`] places.
fn engine() -> Engine {
    let engine = Engine::open(Arc::new(MemStore::new()), EngineConfig { query_threads: 1, ..EngineConfig::default() })
        .expect("engine over a MemStore");
    engine.create_map("m", model_schema()).unwrap();
    engine.add_places("m", seed_places().into_iter().map(convert::place).collect()).unwrap();
    engine
}

mod strategies;
use strategies::*;

// ---- the checks the fuzz targets make, on one decoded request ---------------------

thread_local! {
    /// (accepted, refused) by validation in this test's cases, so each test can show
    /// that it reached both sides.
    static SEEN: std::cell::Cell<(u32, u32)> = const { std::cell::Cell::new((0, 0)) };
}

fn count_seen(accepted: bool) {
    SEEN.with(|s| {
        let (a, r) = s.get();
        s.set(if accepted { (a + 1, r) } else { (a, r + 1) })
    })
}

/// (accepted, refused) so far, and starts counting again.
fn tally() -> (u32, u32) {
    SEEN.with(|s| s.replace((0, 0)))
}

fn is_invalid<T>(r: &Result<T, Error>) -> bool {
    matches!(r, Err(Error::Invalid(_)))
}

fn check_add(e: &Engine, places: Vec<pb::Place>) -> Result<(), TestCaseError> {
    let (s, limits) = (model_schema(), Limits::default());
    let pure: Result<(), Invalid> = if places.is_empty() {
        Err(Invalid::new("places", "the batch is empty"))
    } else {
        places.iter().enumerate().try_for_each(|(i, p)| {
            let place = convert::place(p.clone());
            s.validate_place(&format!("places[{i}]"), &place, &limits)?;
            assert_eq!(convert::place(convert::place_out(place.clone())), place, "place → wire → place");
            Ok(())
        })
    };
    let mut seen = std::collections::HashSet::new();
    let bad_ids = places.iter().any(|p| p.id != 0 && (p.id >= 1 << 62 || !seen.insert(p.id) || SEEDED.contains(&p.id)));
    let got = e.add_places("m", places.iter().cloned().map(convert::place).collect());
    prop_assert!(
        !matches!(got, Err(Error::Storage(_) | Error::Internal(_) | Error::OutcomeUnknown(_))),
        "a store error for a client's input: {got:?}"
    );
    count_seen(pure.is_ok());
    match pure {
        Err(why) => prop_assert!(is_invalid(&got), "validation refused ({why}) but add_places answered {got:?}"),
        Ok(()) if bad_ids => {
            prop_assert!(matches!(got, Err(Error::Invalid(_) | Error::AlreadyExists(_))), "bad ids: {got:?}")
        }
        Ok(()) => {
            let added = got.map_err(|e| TestCaseError::fail(format!("accepted places refused: {e}")))?;
            for (sent, id) in places.into_iter().zip(added.ids) {
                let back = e.get_place("m", id).expect("an added place reads back");
                let seq = back.seq;
                prop_assert_eq!(convert::place_out(back), placedb_tests::as_stored(sent, id, seq));
            }
        }
    }
    Ok(())
}

fn check_query(e: &Engine, req: pb::QueryRequest) -> Result<(), TestCaseError> {
    let Ok(q) = convert::query(req) else { return Ok(()) }; // refused before the engine
    let pure = q.clone().resolve(&model_schema(), &Limits::default());
    let got = e.query("m", q);
    prop_assert!(
        !matches!(got, Err(Error::Storage(_) | Error::Internal(_) | Error::OutcomeUnknown(_))),
        "a store error for a client's input: {got:?}"
    );
    count_seen(pure.is_ok());
    match pure {
        Err(why) => prop_assert!(is_invalid(&got), "validation refused ({why}) but query answered {got:?}"),
        Ok(q) if q.rerank == m::Rerank::None => {
            let res = got.map_err(|e| TestCaseError::fail(format!("an accepted query refused: {e}")))?;
            prop_assert!(res.hits.len() <= q.k);
        }
        Ok(_) => prop_assert!(got.is_ok() || is_invalid(&got), "re-ranked query: {got:?}"),
    }
    Ok(())
}

fn check_create(e: &Engine, req: pb::CreateMapRequest) -> Result<(), TestCaseError> {
    let limits = Limits::default();
    let Ok(mut s) = convert::schema(req.schema.clone()) else { return Ok(()) }; // refused before the engine
    let pure = validate_map_name(&req.name, &limits).and_then(|()| s.clone().validate(&limits));
    let got = e.create_map(&req.name, s.clone());
    prop_assert!(
        !matches!(got, Err(Error::Storage(_) | Error::Internal(_) | Error::OutcomeUnknown(_))),
        "a store error for a client's input: {got:?}"
    );
    count_seen(pure.is_ok());
    match pure {
        Err(why) => prop_assert!(is_invalid(&got), "validation refused ({why}) but create_map answered {got:?}"),
        Ok(()) if req.name == "m" => prop_assert!(matches!(got, Err(Error::AlreadyExists(_))), "{got:?}"),
        Ok(()) => {
            s.validate(&limits).unwrap();
            let info = got.map_err(|e| TestCaseError::fail(format!("an accepted schema refused: {e}")))?;
            prop_assert_eq!(&info.schema, &s);
            let mut back = convert::schema(Some(convert::schema_out(&s))).unwrap();
            back.validate(&limits).unwrap();
            prop_assert_eq!(&back, &s, "schema → wire → schema");
        }
    }
    Ok(())
}

fn check_watch(e: &Engine, req: pb::WatchRequest) -> Result<(), TestCaseError> {
    let got = e.resume("m", req.after_seq, req.uid, 16);
    prop_assert!(
        matches!(got, Ok(_) | Err(Error::OutOfRange(_) | Error::FailedPrecondition(_) | Error::Invalid(_))),
        "resume({}, {}): {got:?}",
        req.after_seq,
        req.uid
    );
    Ok(())
}

/// Decodes `bytes` as request `kind` and runs its checks on a fresh engine.
fn check_bytes(kind: usize, bytes: &[u8]) -> Result<(), TestCaseError> {
    let e = engine();
    match kind {
        0 => match pb::CreateMapRequest::decode(bytes) {
            Ok(r) => check_create(&e, r),
            Err(_) => Ok(()),
        },
        1 => match pb::AddPlacesRequest::decode(bytes) {
            Ok(r) => check_add(&e, r.places),
            Err(_) => Ok(()),
        },
        2 => match pb::QueryRequest::decode(bytes) {
            Ok(r) => check_query(&e, r),
            Err(_) => Ok(()),
        },
        3 => match pb::LocalizeRequest::decode(bytes) {
            Ok(r) => {
                check_query(&e, r.query.unwrap_or_default())?;
                check_add(&e, r.keyframe.into_iter().collect())
            }
            Err(_) => Ok(()),
        },
        _ => match pb::WatchRequest::decode(bytes) {
            Ok(r) => check_watch(&e, r),
            Err(_) => Ok(()),
        },
    }
}

/// Real requests of each kind, encoded.
fn real_encodings() -> Vec<(usize, Vec<u8>)> {
    let mut rng = StdRng::seed_from_u64(5);
    let p = random_place(&mut rng, DIM as usize, "r2", 9);
    let q = pb::QueryRequest {
        map: "m".into(),
        global_descriptor: p.global_descriptors["g"].values.clone(),
        vision: p.vision.clone(),
        k: 2,
        rerank: pb::Rerank::Ransac as i32,
        ..Default::default()
    };
    vec![
        (0, pb::CreateMapRequest { name: "n".into(), schema: Some(wire_schema()) }.encode_to_vec()),
        (1, pb::AddPlacesRequest { map: "m".into(), places: vec![p.clone()], ..Default::default() }.encode_to_vec()),
        (2, q.encode_to_vec()),
        (
            3,
            pb::LocalizeRequest { keyframe: Some(p), query: Some(q), add: true, locals: vec![], ..Default::default() }
                .encode_to_vec(),
        ),
        (4, pb::WatchRequest { map: "m".into(), after_seq: 1, ..Default::default() }.encode_to_vec()),
    ]
}

#[test]
fn mutated_and_arbitrary_prost_bytes_are_validated_consistently() {
    let mut runner = TestRunner::new(config(1000));
    let seeds = real_encodings();
    let input = (0..seeds.len()).prop_flat_map(move |i| {
        let (kind, seed) = seeds[i].clone();
        (Just(kind), prop_oneof![4 => mutated(seed), 1 => prop::collection::vec(any::<u8>(), 0..64)])
    });
    runner.run(&input, |(kind, bytes)| check_bytes(kind, &bytes)).unwrap();
    let (accepted, refused) = tally();
    assert!(accepted > 20 && refused > 2, "mutated requests: {accepted} accepted, {refused} refused");
}

#[test]
fn structured_places_are_validated_consistently() {
    let mut runner = TestRunner::new(config(1000));
    runner.run(&prop::collection::vec(place(), 0..3), |places| check_add(&engine(), places)).unwrap();
    let (accepted, refused) = tally();
    assert!(accepted > 20 && refused > 20, "places: {accepted} accepted, {refused} refused");
}

#[test]
fn structured_queries_are_validated_consistently() {
    let mut runner = TestRunner::new(config(1000));
    runner.run(&query(), |q| check_query(&engine(), q)).unwrap();
    let (accepted, refused) = tally();
    assert!(accepted > 20 && refused > 20, "queries: {accepted} accepted, {refused} refused");
}

#[test]
fn structured_schemas_are_validated_consistently() {
    let mut runner = TestRunner::new(config(1000));
    runner.run(&schema_request(), |r| check_create(&engine(), r)).unwrap();
    let (accepted, refused) = tally();
    assert!(accepted > 20 && refused > 20, "schemas: {accepted} accepted, {refused} refused");
}

mod rest;

// ---- regressions for what the fuzzers found ----------------------------------------

/// `map` exported as a snapshot file with its header's `last_seq` set to `last_seq`
/// (re-framed and re-checksummed, so it passes `verify`).
fn with_last_seq(file: &[u8], last_seq: u64) -> Vec<u8> {
    use placedb_server::engine::snapshot::format::{Frame, SnapshotReader, SnapshotWriter};
    let mut r = SnapshotReader::new(std::io::Cursor::new(file)).unwrap();
    let mut w = SnapshotWriter::new(Vec::new()).unwrap();
    while let Some(mut frame) = r.next_frame().unwrap() {
        if let Frame::Header(h) = &mut frame {
            h.last_seq = last_seq;
        }
        w.write(&frame).unwrap();
    }
    w.finish().unwrap().0
}

/// Found by `fuzz/snapshot`: `Engine::import_map` sets `first_seq: header.last_seq + 1`
/// (server/src/engine/snapshot/mod.rs), which overflows for a `last_seq` of u64::MAX: a
/// panic in a debug build (REST 500), a wrapped `first_seq` of 0 in a release build,
/// after which the map's next write overflows its seq too.
#[test]
fn a_snapshot_claiming_the_largest_seq_is_no_server_fault() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let s = rt.block_on(Server::start());
    let file = rt.block_on(async {
        let c = s.client().await;
        c.create_map("m", wire_schema()).await.unwrap();
        c.add_places("m", seed_places()).await.unwrap();
        let mut file = Vec::new();
        c.export_map_to("m", &mut file, |_| {}).await.unwrap();
        file
    });
    let crafted = with_last_seq(&file, u64::MAX);
    let (status, text) = rt.block_on(http_request(&s.http, "POST", "/v1/maps/big/snapshot", Some(&crafted), None));
    assert!(matches!(status, 201 | 400), "import of a file with last_seq u64::MAX: {status} {text}");
    if status == 201 {
        // Accepted: the map must still take a write (its next seq is past u64::MAX).
        let p = pb::Place { id: 0, ..seed_places()[0].clone() };
        let added = rt.block_on(async { s.client().await.add_places("big", vec![p]).await });
        let code = added.as_ref().err().and_then(|e| e.code());
        assert!(!matches!(code, Some(tonic::Code::Internal | tonic::Code::Unknown)), "{added:?}");
    }
    let (status, _) = rt.block_on(s.http("GET", "/healthz", None));
    assert_eq!(status, 200);
}

/// Found by `fuzz/records`: a stored header with `last_seq` u64::MAX and an empty event
/// log makes `MapRecord::into_stored` (server/src/store/records.rs, `header.last_seq + 1`)
/// and `RedbStore::trim_events` overflow: start-up panics instead of naming the record.
#[test]
fn a_stored_map_at_the_largest_seq_reopens_without_a_panic() {
    use placedb_server::store::{RedbStore, Store, StoreError, StoredMap};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("placedb.redb");
    let map = StoredMap { last_seq: u64::MAX, ..StoredMap::new("m", model_schema(), 1) };
    {
        let store = RedbStore::open(&path, 1 << 20).unwrap();
        assert!(store.create_map(&map).unwrap());
    }
    let store = RedbStore::open(&path, 1 << 20).unwrap();
    match store.maps() {
        Ok(maps) => assert_eq!(maps.iter().map(|m| m.last_seq).collect::<Vec<_>>(), [u64::MAX]),
        Err(e) => assert!(matches!(e, StoreError::Corrupt { .. }), "{e}"),
    }
    let trimmed = store.trim_events(map.at(), 0, 0);
    assert!(trimmed.is_ok() || matches!(trimmed, Err(StoreError::Corrupt { .. })), "{trimmed:?}");
}
