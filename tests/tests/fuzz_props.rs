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
//! (server/src/store/records_tests.rs, engine/snapshot/tests.rs).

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

// ---- strategies: mostly valid, each part sometimes off in one of the ways it can be --

fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -2.0f32..2.0,
        1 => Just(0.0f32),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::MAX),
        1 => any::<f32>(),
    ]
}

fn double() -> impl Strategy<Value = f64> {
    prop_oneof![8 => -100.0f64..100.0, 1 => Just(f64::NAN), 1 => Just(f64::NEG_INFINITY), 1 => any::<f64>()]
}

/// Finite, mostly.
fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![12 => -100.0f64..100.0, 1 => double()]
}

/// Around `n`: mostly exact, sometimes one off.
fn near(n: usize) -> impl Strategy<Value = usize> {
    prop_oneof![24 => Just(n), 1 => Just(n + 1), 1 => Just(n.saturating_sub(1))]
}

/// About `len` values: mostly clean (finite, non-zero), sometimes with odd ones anywhere.
fn floats(len: usize) -> BoxedStrategy<Vec<f32>> {
    near(len)
        .prop_flat_map(|n| {
            prop_oneof![
                12 => prop::collection::vec(prop_oneof![0.01f32..2.0, -2.0f32..-0.01], n),
                1 => prop::collection::vec(float(), n),
            ]
        })
        .boxed()
}

/// Strings around `max_string_len` (256 bytes), ASCII and not.
fn text() -> BoxedStrategy<String> {
    prop_oneof![
        60 => "[a-z0-9_]{0,8}",
        1 => Just("x".repeat(256)),
        1 => Just("x".repeat(257)),
        1 => Just("é".repeat(129)),
        1 => "\\PC{0,6}",
    ]
    .boxed()
}

/// Local features for a modality with `dk`-D keypoints, `dd`-D descriptors and `sf`
/// Super-feature values (the test schema's shapes, give or take one).
fn features(dk: usize, dd: usize, sf: usize) -> BoxedStrategy<Option<pb::LocalFeatures>> {
    let rows = (0usize..4).prop_flat_map(move |n| {
        let scores = prop_oneof![8 => Just(0), 8 => Just(n), 1 => Just(n + 1)];
        let sf = prop_oneof![Just(0), near(sf)];
        (floats(n * dk), floats(n * dd), scores.prop_flat_map(floats), sf.prop_flat_map(floats))
    });
    prop::option::of(rows.prop_map(|(keypoints, descriptors, scores, superfeatures)| pb::LocalFeatures {
        keypoints,
        descriptors,
        scores,
        superfeatures,
    }))
    .boxed()
}

fn labels() -> impl Strategy<Value = std::collections::HashMap<String, String>> {
    prop_oneof![
        30 => prop::collection::hash_map(text(), text(), 0..3),
        1 => Just((0..65).map(|i| (format!("k{i}"), "v".to_string())).collect()),
    ]
}

fn place() -> impl Strategy<Value = pb::Place> {
    let id = prop_oneof![
        8 => Just(0u64),
        2 => 1u64..6,
        1 => Just(1u64 << 62),
        1 => Just(1u64 << 63),
        1 => Just(u64::MAX),
        1 => any::<u64>(),
    ];
    let pose =
        prop::option::of(
            (coordinate(), coordinate(), coordinate(), coordinate(), text())
                .prop_map(|(x, y, z, qw, frame)| pb::Pose { x, y, z, qw, frame, ..Default::default() }),
        );
    let globals = prop_oneof![
        8 => floats(DIM as usize).prop_map(|values| [("g".to_string(), pb::Vector { values })].into()),
        1 => prop::collection::btree_map(
            prop::sample::select(vec!["g", "h", ""]).prop_map(String::from),
            floats(DIM as usize).prop_map(|values| pb::Vector { values }),
            0..3,
        ),
    ];
    let who = (id, text(), text(), any::<i64>(), pose, labels()).boxed();
    let what = (globals, features(2, 8, 12), features(3, 4, 0)).boxed();
    (who, what).prop_map(|((id, robot_id, session_id, stamp_ns, pose, labels), (g, vision, lidar))| pb::Place {
        image: Vec::new(),
        id,
        robot_id,
        session_id,
        stamp_ns,
        pose,
        global_descriptors: g.into_iter().collect(),
        vision,
        lidar,
        labels,
        seq: 0,
    })
}

fn count() -> impl Strategy<Value = u32> {
    prop_oneof![
        12 => prop::sample::select(vec![0u32, 1, 3, 5, 25]),
        1 => prop::sample::select(vec![1000u32, 1001, u32::MAX]),
    ]
}

/// An enum's wire value: mostly one it has (0, 1, 2), sometimes one it has not.
fn enum_value() -> impl Strategy<Value = i32> {
    prop_oneof![24 => 0i32..3, 1 => Just(-1), 1 => Just(3)]
}

/// An optional tuning value: mostly in (0, 1], sometimes anything.
fn tuning() -> impl Strategy<Value = Option<f32>> {
    prop::option::of(prop_oneof![12 => 0.05f32..1.0, 1 => float()])
}

fn filter() -> BoxedStrategy<Option<pb::Filter>> {
    let list = prop_oneof![
        30 => prop::collection::vec(text(), 0..3),
        1 => Just((0..257).map(|i| format!("r{i}")).collect::<Vec<_>>()),
    ];
    let window = prop_oneof![12 => 0i64..1_000_000_000_000, 1 => any::<i64>()];
    let recent =
        prop::option::of((text(), window).prop_map(|(robot_id, window_ns)| pb::ExcludeRecent { robot_id, window_ns }));
    let radius = prop_oneof![12 => 0.0f64..100.0, 1 => double()];
    let near = prop::option::of((prop::option::of((coordinate(), coordinate(), coordinate())), radius).prop_map(
        |(c, radius_m)| pb::Near { center: c.map(|(x, y, z)| pb::Pose { x, y, z, ..Default::default() }), radius_m },
    ));
    prop::option::of((list.clone(), list.clone(), list, any::<i64>(), any::<i64>(), recent, near).prop_map(
        |(robots, exclude_robots, sessions, stamp_min_ns, stamp_max_ns, exclude_recent, near)| pb::Filter {
            robots,
            exclude_robots,
            sessions,
            stamp_min_ns,
            stamp_max_ns,
            exclude_recent,
            near,
        },
    ))
    .boxed()
}

fn query() -> impl Strategy<Value = pb::QueryRequest> {
    let params = (
        prop::option::of(-2.0f32..2.0),
        tuning(),
        tuning(),
        tuning(),
        tuning(),
        prop::option::of(0u32..50),
        enum_value(),
        prop::option::of(any::<u64>()),
    )
        .boxed();
    let channel = prop_oneof![8 => prop::sample::select(vec!["", "g"]), 1 => Just("h")].prop_map(String::from);
    let shape = (
        channel,
        floats(DIM as usize),
        features(2, 8, 12),
        features(3, 4, 0),
        count(),
        count(),
        enum_value(),
        enum_value(),
        filter(),
    )
        .boxed();
    (shape, params).prop_map(
        |(
            (channel, global_descriptor, vision, lidar, k, candidates, rerank, modality, filter),
            (threshold, inlier_v, inlier_l, ratio_test, sf_ratio, min_matches, scoring, seed),
        )| pb::QueryRequest {
            // Forced exact half the time; ef_search from unset to past its limit of 4096.
            exact: seed.is_some_and(|s| s.is_multiple_of(2)),
            ef_search: seed.map(|s| (s % 6000) as u32),
            min_seq: None,
            image: Vec::new(),
            map: "m".into(),
            channel,
            global_descriptor,
            vision,
            lidar,
            k,
            candidates,
            rerank,
            modality,
            filter,
            threshold,
            stamp_ns: 0,
            seed,
            min_matches_vision: min_matches,
            min_matches_lidar: min_matches,
            inlier_threshold_vision: inlier_v,
            inlier_threshold_lidar: inlier_l,
            ratio_test,
            superfeature_ratio: sf_ratio,
            scoring,
        },
    )
}

/// One modality's schema; its keypoints are `natural`-D.
fn local_schema(natural: u32) -> impl Strategy<Value = Option<pb::LocalSchema>> {
    let keypoints = prop_oneof![
        8 => prop::sample::select(vec![(0u32, 0u32), (8, 0), (8, natural)]),
        1 => (prop::sample::select(vec![0u32, 4, 4097]), 0u32..5),
    ];
    let sf = prop_oneof![
        8 => prop::sample::select(vec![(0u32, 0u32), (4, 3)]),
        1 => (prop::sample::select(vec![0u32, 4, 4097]), prop::sample::select(vec![0u32, 3, 4097])),
    ];
    prop::option::of((keypoints, sf).prop_map(
        |((descriptor_dim, keypoint_dim), (superfeature_dim, superfeature_count))| pb::LocalSchema {
            descriptor_dim,
            keypoint_dim,
            superfeature_dim,
            superfeature_count,
        },
    ))
}

fn schema_request() -> impl Strategy<Value = pb::CreateMapRequest> {
    let name = prop_oneof![
        12 => prop::sample::select(vec!["g", "h", "a.b", "c-1"]).prop_map(String::from),
        1 => prop::sample::select(vec!["".to_string(), "a b".into(), "x".repeat(129)]),
    ];
    let dim = prop_oneof![12 => 1u32..16, 1 => prop::sample::select(vec![0u32, 4096, 4097])];
    let channel = (name, dim, enum_value().prop_map(|m| m + 1)).prop_map(|(name, dim, metric)| pb::DescriptorChannel {
        encoder: String::new(),
        // No index, HNSW with defaults, exact with a stray m (refused), HNSW with m past 64 at times.
        index: match dim % 4 {
            0 => None,
            1 => Some(pb::Index { kind: pb::IndexKind::IndexHnsw as i32, ..Default::default() }),
            2 => Some(pb::Index { m: 8, ..Default::default() }),
            _ => Some(pb::Index { kind: pb::IndexKind::IndexHnsw as i32, m: dim * 10, ..Default::default() }),
        },
        name,
        dim,
        metric,
    });
    let defaults = prop::option::of((prop::option::of(-2.0f32..2.0), tuning(), enum_value()).prop_map(
        |(threshold, ratio_test, scoring)| pb::RerankDefaults { threshold, ratio_test, scoring, ..Default::default() },
    ));
    let map_name = prop_oneof![
        12 => prop::sample::select(vec!["n", "n2", "m"]).prop_map(String::from),
        1 => prop::sample::select(vec!["".to_string(), "bad/name".into(), "x".repeat(129)]),
    ];
    (map_name, prop::collection::vec(channel, 1..3), local_schema(2), local_schema(3), defaults).prop_map(
        |(name, channels, vision, lidar, defaults)| pb::CreateMapRequest {
            name,
            schema: Some(pb::MapSchema { encoders: Vec::new(), channels, vision, lidar, defaults }),
        },
    )
}

/// A real request's encoding with a few bytes changed, inserted or removed.
fn mutated(seed: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
    let byte = prop_oneof![any::<u8>(), Just(0xFFu8), Just(0x7F)];
    prop::collection::vec((any::<prop::sample::Index>(), 0u8..4, byte), 0..6).prop_map(move |ops| {
        let mut b = seed.clone();
        for (at, op, byte) in ops {
            let i = if b.is_empty() { 0 } else { at.index(b.len()) };
            match op {
                0 if !b.is_empty() => b[i] = byte,
                1 => b.insert(i, byte),
                2 if !b.is_empty() => drop(b.remove(i)),
                _ => b.truncate(i),
            }
        }
        b
    })
}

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
    prop_assert!(!matches!(got, Err(Error::Store(_))), "a store error for a client's input: {got:?}");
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
    prop_assert!(!matches!(got, Err(Error::Store(_))), "a store error for a client's input: {got:?}");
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
    prop_assert!(!matches!(got, Err(Error::Store(_))), "a store error for a client's input: {got:?}");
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
        (1, pb::AddPlacesRequest { map: "m".into(), places: vec![p.clone()] }.encode_to_vec()),
        (2, q.encode_to_vec()),
        (3, pb::LocalizeRequest { keyframe: Some(p), query: Some(q), add: true }.encode_to_vec()),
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

// ---- REST bodies against the real server ------------------------------------------

/// Field names of the JSON mapping (both spellings), enum names, numbers as strings.
const WORDS: &[&str] = &[
    "name",
    "schema",
    "channels",
    "dim",
    "metric",
    "vision",
    "lidar",
    "descriptor_dim",
    "keypointDim",
    "keypoint_dim",
    "superfeature_dim",
    "superfeature_count",
    "defaults",
    "threshold",
    "scoring",
    "map",
    "channel",
    "global_descriptor",
    "globalDescriptor",
    "keypoints",
    "descriptors",
    "scores",
    "superfeatures",
    "k",
    "candidates",
    "rerank",
    "modality",
    "filter",
    "robots",
    "exclude_robots",
    "sessions",
    "stamp_min_ns",
    "exclude_recent",
    "robot_id",
    "window_ns",
    "near",
    "center",
    "radius_m",
    "ratio_test",
    "seed",
    "stamp_ns",
    "min_matches_vision",
    "inlier_threshold_lidar",
    "superfeature_ratio",
    "METRIC_COSINE",
    "METRIC_L2",
    "RERANK_RANSAC",
    "RERANK_SUPERFEATURES",
    "MODALITY_LIDAR",
    "SCORING_FUSED",
    "SCORING_NORMALIZED",
    "g",
    "18446744073709551615",
    "-1",
    "1e400",
    "NaN",
    "Infinity",
];

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(|n| json!(n)),
        any::<u64>().prop_map(|n| json!(n)),
        prop::sample::select(vec![0.5f64, -0.0, 1e300, -1e-300, 4.0, 4096.0, 4097.0]).prop_map(|f| json!(f)),
        prop::sample::select(WORDS).prop_map(|s| json!(s)),
        "\\PC{0,8}".prop_map(Value::String),
    ];
    leaf.prop_recursive(3, 32, 6, |inner| {
        let key = prop_oneof![3 => prop::sample::select(WORDS).prop_map(String::from), 1 => "[a-z_]{0,6}"];
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::vec((key, inner), 0..6).prop_map(|kv| Value::Object(kv.into_iter().collect())),
        ]
    })
}

/// `base` with the value at one path (up to three levels down) replaced by `v`.
fn replaced(mut base: Value, path: Vec<prop::sample::Index>, v: Value) -> Value {
    fn put(at: &mut Value, path: &[prop::sample::Index], v: Value) {
        let Some((i, rest)) = path.split_first() else { return *at = v };
        match at {
            Value::Object(o) if !o.is_empty() => {
                let k = o.keys().nth(i.index(o.len())).cloned().unwrap();
                put(o.get_mut(&k).unwrap(), rest, v)
            }
            Value::Array(a) if !a.is_empty() => {
                let n = a.len();
                put(&mut a[i.index(n)], rest, v)
            }
            _ => *at = v,
        }
    }
    put(&mut base, &path, v);
    base
}

/// Bodies for a route whose valid body is `base`: arbitrary JSON, `base` with a part
/// replaced, and `base`'s text with bytes changed.
fn bodies(base: Value) -> impl Strategy<Value = Vec<u8>> {
    let text = serde_json::to_vec(&base).unwrap();
    prop_oneof![
        2 => json_value().prop_map(|v| serde_json::to_vec(&v).unwrap()),
        3 => (prop::collection::vec(any::<prop::sample::Index>(), 1..4), json_value())
            .prop_map(move |(path, v)| serde_json::to_vec(&replaced(base.clone(), path, v)).unwrap()),
        2 => mutated(text),
    ]
}

fn valid_query() -> pb::QueryRequest {
    let mut rng = StdRng::seed_from_u64(8);
    let p = random_place(&mut rng, DIM as usize, "r2", 3);
    pb::QueryRequest {
        global_descriptor: p.global_descriptors["g"].values.clone(),
        vision: p.vision,
        lidar: p.lidar,
        k: 2,
        candidates: 3,
        rerank: pb::Rerank::Ransac as i32,
        filter: Some(pb::Filter { robots: vec!["r1".into()], ..Default::default() }),
        ..Default::default()
    }
}

/// What the server answers for `body` on `path`, checked: never a 5xx, and a 400 for
/// a body that is no JSON. Returns the status.
fn post(rt: &tokio::runtime::Runtime, s: &Server, path: &str, body: &[u8]) -> Result<u16, TestCaseError> {
    let (status, text) = rt.block_on(http_request(&s.http, "POST", path, Some(body), None));
    prop_assert!(status < 500, "POST {path} {:?}: {status} {text}", String::from_utf8_lossy(body));
    if serde_json::from_slice::<Value>(body).is_err() && !path.ends_with("/snapshot") {
        prop_assert_eq!(status, 400, "a body that is no JSON: {}", text);
    }
    Ok(status)
}

#[test]
fn arbitrary_json_bodies_never_get_a_5xx_from_the_real_server() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let s = rt.block_on(Server::start());
    rt.block_on(async {
        let c = s.client().await;
        c.create_map("m", wire_schema()).await.unwrap();
        c.add_places("m", seed_places()).await.unwrap();
    });
    let (limits, schema) = (Limits::default(), model_schema());
    // (route, status) pairs seen, to show both answers were reached.
    let statuses = std::cell::RefCell::new(std::collections::BTreeSet::new());

    let create = serde_json::to_value(pb::CreateMapRequest { name: "n".into(), schema: Some(wire_schema()) }).unwrap();
    let mut runner = TestRunner::new(config(300));
    runner
        .run(&bodies(create), |body| {
            let status = post(&rt, &s, "/v1/maps", &body)?;
            statuses.borrow_mut().insert(("/v1/maps", status));
            if let Ok(req) = serde_json::from_slice::<pb::CreateMapRequest>(&body) {
                let pure = convert::schema(req.schema.clone())
                    .and_then(|mut sc| validate_map_name(&req.name, &limits).and_then(|()| sc.validate(&limits)));
                if let Err(why) = pure {
                    prop_assert_eq!(status, 400, "validation refused: {}", why);
                } else {
                    prop_assert!(matches!(status, 201 | 409), "an accepted CreateMap: {status}");
                }
            }
            Ok(())
        })
        .unwrap();

    let query = serde_json::to_value(valid_query()).unwrap();
    let mut runner = TestRunner::new(config(300));
    runner
        .run(&bodies(query), |body| {
            let status = post(&rt, &s, "/v1/maps/m/query", &body)?;
            statuses.borrow_mut().insert(("query", status));
            if let Ok(req) = serde_json::from_slice::<pb::QueryRequest>(&body) {
                if !req.map.is_empty() && req.map != "m" {
                    prop_assert_eq!(status, 400);
                    return Ok(());
                }
                match convert::query(req).and_then(|q| q.resolve(&schema, &limits)) {
                    Err(why) => prop_assert_eq!(status, 400, "validation refused: {}", why),
                    Ok(q) if q.rerank == m::Rerank::None => prop_assert_eq!(status, 200),
                    Ok(_) => prop_assert!(matches!(status, 200 | 400), "{status}"),
                }
            }
            Ok(())
        })
        .unwrap();

    let mut runner = TestRunner::new(config(120));
    runner
        .run(&bodies(json!({ "robot_id": "r9" })), |body| {
            let status = post(&rt, &s, "/v1/maps/m/robots", &body)?;
            statuses.borrow_mut().insert(("robots", status));
            Ok(())
        })
        .unwrap();

    // Snapshot uploads: a real export with bytes changed, each under a fresh name.
    let export = rt.block_on(async {
        let mut file = Vec::new();
        s.client().await.export_map_to("m", &mut file, |_| {}).await.unwrap();
        file
    });
    let n = std::cell::Cell::new(0);
    let mut runner = TestRunner::new(config(80));
    runner
        .run(&mutated(export), |file| {
            n.set(n.get() + 1);
            let status = post(&rt, &s, &format!("/v1/maps/imp{}/snapshot", n.get()), &file)?;
            prop_assert!(matches!(status, 201 | 400), "snapshot upload: {status}");
            Ok(())
        })
        .unwrap();

    // The server still answers, and map m is as it was.
    let (status, _) = rt.block_on(s.http("GET", "/healthz", None));
    assert_eq!(status, 200);
    let (status, info) = rt.block_on(s.http_json("GET", "/v1/maps/m", None));
    assert_eq!(status, 200, "{info}");
    assert_eq!(info["place_count"], json!(SEEDED.len().to_string()), "{info}");
    let statuses = statuses.into_inner();
    for (route, status) in [("/v1/maps", 201), ("/v1/maps", 400), ("query", 200), ("query", 400), ("robots", 201)] {
        assert!(statuses.contains(&(route, status)), "no {status} from {route} in {statuses:?}");
    }
}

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
    {
        let store = RedbStore::open(&path, 1 << 20).unwrap();
        let map = StoredMap { last_seq: u64::MAX, ..StoredMap::new("m", model_schema(), 1) };
        assert!(store.create_map(&map).unwrap());
    }
    let store = RedbStore::open(&path, 1 << 20).unwrap();
    match store.maps() {
        Ok(maps) => assert_eq!(maps.iter().map(|m| m.last_seq).collect::<Vec<_>>(), [u64::MAX]),
        Err(e) => assert!(matches!(e, StoreError::Corrupt { .. }), "{e}"),
    }
    let trimmed = store.trim_events("m", 0, 0);
    assert!(trimmed.is_ok() || matches!(trimmed, Err(StoreError::Corrupt { .. })), "{trimmed:?}");
}
