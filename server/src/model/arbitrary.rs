//! Arbitrary model values for the round-trip property tests of every conversion that
//! writes them out and reads them back (wire: `api/convert.rs`; disk: `store/records.rs`):
//! each conversion pair is written twice, field by field, and these tests are what holds
//! the two halves to each other.

use super::*;
use proptest::collection::{btree_map, vec};
use proptest::option;
use proptest::prelude::*;

fn name() -> impl Strategy<Value = String> {
    "[a-z][a-z0-9_]{0,7}"
}

fn floats(max: usize) -> impl Strategy<Value = Vec<f32>> {
    vec(-1e3f32..1e3, 0..max)
}

pub fn features() -> impl Strategy<Value = LocalFeatures> {
    (floats(12), floats(24), floats(6), floats(8)).prop_map(|(keypoints, descriptors, scores, superfeatures)| {
        LocalFeatures { keypoints, descriptors, scores, superfeatures }
    })
}

pub fn pose() -> impl Strategy<Value = Pose> {
    (vec(-1e4f64..1e4, 7), "[a-z]{0,5}").prop_map(|(v, frame)| Pose {
        x: v[0],
        y: v[1],
        z: v[2],
        qw: v[3],
        qx: v[4],
        qy: v[5],
        qz: v[6],
        frame,
    })
}

/// A stored place as the engine hands it to the store and the adapters: no image or
/// cloud (the encoders consume those before a place is stored).
pub fn place() -> impl Strategy<Value = Place> {
    (
        (1u64..1 << 62, name(), name(), any::<i64>(), option::of(pose())),
        (btree_map(name(), floats(8), 0..3), features(), features(), btree_map(name(), name(), 0..3)),
        (1u64..1 << 40, any::<bool>()),
    )
        .prop_map(
            |((id, robot_id, session_id, stamp_ns, pose), (globals, vision, lidar, labels), (seq, deferred))| Place {
                id,
                robot_id,
                session_id,
                stamp_ns,
                pose,
                globals,
                vision,
                lidar,
                labels,
                seq,
                image: Vec::new(),
                cloud: PointCloud::default(),
                locals_deferred: deferred,
                local_at: None,
            },
        )
}

fn metric() -> impl Strategy<Value = Metric> {
    prop_oneof![Just(Metric::L2), Just(Metric::Cosine), Just(Metric::InnerProduct)]
}

fn channel() -> impl Strategy<Value = Channel> {
    // As stored: an exact channel has no graph parameters, an HNSW one has all three
    // (CreateMap fills zeros with the defaults).
    let index = prop_oneof![
        Just(IndexSpec::default()),
        (1u32..64, 1u32..512, 1u32..512).prop_map(|(m, ef_construction, ef_search)| IndexSpec {
            kind: IndexKind::Hnsw,
            m,
            ef_construction,
            ef_search
        }),
    ];
    (name(), 1usize..4096, metric(), prop_oneof![Just(String::new()), name()], index)
        .prop_map(|(name, dim, metric, encoder, index)| Channel { name, dim, metric, encoder, index })
}

fn local_schema() -> impl Strategy<Value = LocalSchema> {
    (0usize..512, 0usize..4, 0usize..512, 0usize..64).prop_map(|(d, k, sd, sc)| LocalSchema {
        descriptor_dim: d,
        keypoint_dim: k,
        superfeature_dim: sd,
        superfeature_count: sc,
    })
}

/// A map's re-ranking defaults as the server holds them: the one-for-both `scoring` is
/// folded into the per-kind fields at CreateMap, and each kind holds a scoring it can use.
fn params() -> impl Strategy<Value = RerankParams> {
    let ransac = prop_oneof![Just(Scoring::Count), Just(Scoring::Fused), Just(Scoring::Geometric)];
    let superfeatures = prop_oneof![Just(Scoring::Count), Just(Scoring::Normalized)];
    (
        (option::of(0f32..100.0), option::of(0u32..1000), option::of(0u32..1000), option::of(0f32..10.0)),
        (option::of(0f32..10.0), option::of(0f32..1.0), option::of(0f32..1.0)),
        (Just(None), option::of(ransac), option::of(superfeatures)),
    )
        .prop_map(|((threshold, mmv, mml, itv), (itl, ratio, sfr), (scoring, scoring_ransac, scoring_sf))| {
            RerankParams {
                threshold,
                min_matches_vision: mmv,
                min_matches_lidar: mml,
                inlier_threshold_vision: itv,
                inlier_threshold_lidar: itl,
                ratio_test: ratio,
                superfeature_ratio: sfr,
                scoring,
                scoring_ransac,
                scoring_superfeatures: scoring_sf,
            }
        })
}

fn encoder() -> impl Strategy<Value = Encoder> {
    (
        (name(), name(), name(), name(), 0usize..1024, 0usize..1024),
        (vec(0f32..1.0, 0..4), vec(0.1f32..1.0, 0..4)),
        (
            prop_oneof![Just(Pooling::None), Just(Pooling::Cls), Just(Pooling::Mean), Just(Pooling::Gem)],
            any::<bool>(),
            any::<bool>(),
        ),
    )
        .prop_map(
            |((name, model, input, output, width, height), (mean, std), (pooling, normalize, local_features))| {
                Encoder { name, model, input, output, width, height, mean, std, pooling, normalize, local_features }
            },
        )
}

fn lidar_encoder() -> impl Strategy<Value = LidarEncoder> {
    (
        (name(), 0usize..64, 0usize..128, 0f64..200.0, any::<bool>()),
        (0f64..5.0, 0f64..2.0, 0f64..2.0, 0f64..3.0, 0f64..5.0, 0usize..2000),
    )
        .prop_map(
            |(
                (name, rings, sectors, max_range_m, local_features),
                (h, voxel, kvoxel, normal, feature, max_keypoints),
            )| {
                LidarEncoder {
                    name,
                    kind: LidarEncoderKind::ScanContext,
                    rings,
                    sectors,
                    max_range_m,
                    local_features,
                    sensor_height_m: h,
                    voxel_m: voxel,
                    keypoint_voxel_m: kvoxel,
                    normal_radius_m: normal,
                    feature_radius_m: feature,
                    max_keypoints,
                }
            },
        )
}

fn closure_config() -> impl Strategy<Value = ClosureConfig> {
    (
        (0f64..0.1, 0f64..1.0, 0f64..1.0, 0u32..10, 0u32..10, 0f64..10.0),
        (prop_oneof![Just(String::new()), name()], prop_oneof![Just(String::new()), name()], 0f64..0.1, 0f64..1.0),
        (any::<bool>(), vec((name(), 0f64..0.1, 0f64..1.0), 0..3)),
    )
        .prop_map(
            |((rd, td, confidence, min_group, temporal_k, ambiguity), (ar, asess, crs, cts), (fixed, drift))| {
                ClosureConfig {
                    rotation_drift_rad: rd,
                    translation_drift_m: td,
                    confidence,
                    min_group,
                    temporal_k,
                    ambiguity_ratio: ambiguity,
                    anchor_robot_id: ar,
                    anchor_session_id: asess,
                    closure_rotation_sigma_rad: crs,
                    closure_translation_sigma_m: cts,
                    fixed_drift: fixed,
                    robot_drift: drift
                        .into_iter()
                        .map(|(robot_id, r, t)| RobotDrift { robot_id, rotation_drift_rad: r, translation_drift_m: t })
                        .collect(),
                }
            },
        )
}

fn budget() -> impl Strategy<Value = Budget> {
    (0u32..1000, 0f64..60.0, 0u64..1 << 30).prop_map(|(v, period_s, up)| Budget {
        verifications_per_period: v,
        period_s,
        uplink_bytes_per_s: up,
    })
}

pub fn schema() -> impl Strategy<Value = MapSchema> {
    (
        (vec(channel(), 1..4), local_schema(), local_schema(), params()),
        (vec(encoder(), 0..2), vec(lidar_encoder(), 0..2), option::of(closure_config()), option::of(budget())),
    )
        .prop_map(|((channels, vision, lidar, defaults), (encoders, lidar_encoders, closures, budget))| {
            MapSchema { channels, vision, lidar, defaults, encoders, lidar_encoders, closures, budget }
        })
}

fn closure_state() -> impl Strategy<Value = ClosureState> {
    prop_oneof![
        Just(ClosureState::Pending),
        Just(ClosureState::Accepted),
        Just(ClosureState::Rejected),
        Just(ClosureState::Revoked)
    ]
}

pub fn closure() -> impl Strategy<Value = Closure> {
    (
        (1u64..1 << 40, 1u64..1 << 40, 1u64..1 << 40, vec(-10f64..10.0, 16), vec(-1f64..1.0, 36)),
        (
            0u32..1000,
            closure_state(),
            "[a-z ]{0,12}",
            1u64..1 << 40,
            prop_oneof![Just("query".to_string()), Just("localize".to_string())],
            any::<bool>(),
        ),
    )
        .prop_map(
            |((id, from_place, to_place, transform, covariance), (inliers, state, reason, seq, source, gone))| {
                Closure { id, from_place, to_place, transform, covariance, inliers, state, reason, seq, source, gone }
            },
        )
}
