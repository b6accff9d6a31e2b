//! Strategies for `main.rs`: mostly valid requests, each part sometimes off in one
//! of the ways it can be (non-finite floats, lengths at and past the limits, bad enums).

use super::*;

pub(super) fn float() -> impl Strategy<Value = f32> {
    prop_oneof![
        6 => -2.0f32..2.0,
        1 => Just(0.0f32),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::MAX),
        1 => any::<f32>(),
    ]
}

pub(super) fn double() -> impl Strategy<Value = f64> {
    prop_oneof![8 => -100.0f64..100.0, 1 => Just(f64::NAN), 1 => Just(f64::NEG_INFINITY), 1 => any::<f64>()]
}

/// Finite, mostly.
pub(super) fn coordinate() -> impl Strategy<Value = f64> {
    prop_oneof![12 => -100.0f64..100.0, 1 => double()]
}

/// Around `n`: mostly exact, sometimes one off.
pub(super) fn near(n: usize) -> impl Strategy<Value = usize> {
    prop_oneof![24 => Just(n), 1 => Just(n + 1), 1 => Just(n.saturating_sub(1))]
}

/// About `len` values: mostly clean (finite, non-zero), sometimes with odd ones anywhere.
pub(super) fn floats(len: usize) -> BoxedStrategy<Vec<f32>> {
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
pub(super) fn text() -> BoxedStrategy<String> {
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
pub(super) fn features(dk: usize, dd: usize, sf: usize) -> BoxedStrategy<Option<pb::LocalFeatures>> {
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

pub(super) fn labels() -> impl Strategy<Value = std::collections::HashMap<String, String>> {
    prop_oneof![
        30 => prop::collection::hash_map(text(), text(), 0..3),
        1 => Just((0..65).map(|i| (format!("k{i}"), "v".to_string())).collect()),
    ]
}

pub(super) fn place() -> impl Strategy<Value = pb::Place> {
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
        cloud: None,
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
        locals_deferred: false,
    })
}

pub(super) fn count() -> impl Strategy<Value = u32> {
    prop_oneof![
        12 => prop::sample::select(vec![0u32, 1, 3, 5, 25]),
        1 => prop::sample::select(vec![1000u32, 1001, u32::MAX]),
    ]
}

/// An enum's wire value: mostly one it has (0, 1, 2), sometimes one it has not.
pub(super) fn enum_value() -> impl Strategy<Value = i32> {
    prop_oneof![24 => 0i32..3, 1 => Just(-1), 1 => Just(3)]
}

/// An optional tuning value: mostly in (0, 1], sometimes anything.
pub(super) fn tuning() -> impl Strategy<Value = Option<f32>> {
    prop::option::of(prop_oneof![12 => 0.05f32..1.0, 1 => float()])
}

pub(super) fn filter() -> BoxedStrategy<Option<pb::Filter>> {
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

pub(super) fn query() -> impl Strategy<Value = pb::QueryRequest> {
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
            cloud: None,
            record_closures: None,
            from_place: 0,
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
pub(super) fn local_schema(natural: u32) -> impl Strategy<Value = Option<pb::LocalSchema>> {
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

pub(super) fn schema_request() -> impl Strategy<Value = pb::CreateMapRequest> {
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
            schema: Some(pb::MapSchema {
                encoders: Vec::new(),
                lidar_encoders: Vec::new(),
                closures: None,
                budget: None,
                channels,
                vision,
                lidar,
                defaults,
            }),
        },
    )
}

/// A real request's encoding with a few bytes changed, inserted or removed.
pub(super) fn mutated(seed: Vec<u8>) -> impl Strategy<Value = Vec<u8>> {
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
