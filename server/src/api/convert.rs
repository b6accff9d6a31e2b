//! Wire messages ⇄ domain types. The only place that knows both; shapes and values are
//! checked in `model`, here we only refuse what has no domain meaning (unknown enums).

use crate::model::{self as m, Invalid};
use placedb_proto::v1 as pb;

mod lidar;

pub fn metric(field: &str, v: i32) -> Result<m::Metric, Invalid> {
    match pb::Metric::try_from(v) {
        Ok(pb::Metric::L2) => Ok(m::Metric::L2),
        Ok(pb::Metric::Cosine) => Ok(m::Metric::Cosine),
        Ok(pb::Metric::InnerProduct) => Ok(m::Metric::InnerProduct),
        _ => Err(Invalid::new(field, "metric must be METRIC_L2, METRIC_COSINE or METRIC_INNER_PRODUCT")),
    }
}

fn index(field: &str, ix: Option<pb::Index>) -> Result<m::IndexSpec, Invalid> {
    let Some(ix) = ix else { return Ok(m::IndexSpec::default()) };
    let kind = match pb::IndexKind::try_from(ix.kind) {
        Ok(pb::IndexKind::IndexExact) => m::IndexKind::Exact,
        Ok(pb::IndexKind::IndexHnsw) => m::IndexKind::Hnsw,
        Err(_) => return Err(Invalid::new(format!("{field}.kind"), "must be INDEX_EXACT or INDEX_HNSW")),
    };
    Ok(m::IndexSpec { kind, m: ix.m, ef_construction: ix.ef_construction, ef_search: ix.ef_search })
}

fn metric_out(v: m::Metric) -> pb::Metric {
    match v {
        m::Metric::L2 => pb::Metric::L2,
        m::Metric::Cosine => pb::Metric::Cosine,
        m::Metric::InnerProduct => pb::Metric::InnerProduct,
    }
}

fn local_schema(s: Option<pb::LocalSchema>) -> m::LocalSchema {
    let s = s.unwrap_or_default();
    m::LocalSchema {
        descriptor_dim: s.descriptor_dim as usize,
        keypoint_dim: s.keypoint_dim as usize,
        superfeature_dim: s.superfeature_dim as usize,
        superfeature_count: s.superfeature_count as usize,
    }
}

fn local_schema_out(s: &m::LocalSchema) -> pb::LocalSchema {
    pb::LocalSchema {
        descriptor_dim: s.descriptor_dim as u32,
        keypoint_dim: s.keypoint_dim as u32,
        superfeature_dim: s.superfeature_dim as u32,
        superfeature_count: s.superfeature_count as u32,
    }
}

fn scoring(field: &str, value: i32) -> Result<Option<m::Scoring>, Invalid> {
    match pb::Scoring::try_from(value) {
        Ok(pb::Scoring::Default) => Ok(None),
        Ok(pb::Scoring::Count) => Ok(Some(m::Scoring::Count)),
        Ok(pb::Scoring::Fused) => Ok(Some(m::Scoring::Fused)),
        Ok(pb::Scoring::Normalized) => Ok(Some(m::Scoring::Normalized)),
        Ok(pb::Scoring::Geometric) => Ok(Some(m::Scoring::Geometric)),
        Err(_) => Err(Invalid::new(field, format!("unknown value {value}"))),
    }
}

/// Re-ranking parameters; `scoring` is the query's own choice (map defaults: see
/// [`defaults`]).
fn params(field: &str, d: Option<pb::RerankDefaults>) -> Result<m::RerankParams, Invalid> {
    let d = d.unwrap_or_default();
    Ok(m::RerankParams {
        threshold: d.threshold,
        min_matches_vision: d.min_matches_vision,
        min_matches_lidar: d.min_matches_lidar,
        inlier_threshold_vision: d.inlier_threshold_vision,
        inlier_threshold_lidar: d.inlier_threshold_lidar,
        ratio_test: d.ratio_test,
        superfeature_ratio: d.superfeature_ratio,
        scoring: scoring(field, d.scoring)?,
        scoring_ransac: None,
        scoring_superfeatures: None,
    })
}

/// A map's defaults: the per-kind scoring fields, with the one-for-both `scoring` filling
/// the kind it applies to.
fn defaults(d: Option<pb::RerankDefaults>) -> Result<m::RerankParams, Invalid> {
    let d = d.unwrap_or_default();
    let shared = scoring("schema.defaults.scoring", d.scoring)?;
    let ransac = scoring("schema.defaults.scoring_ransac", d.scoring_ransac)?;
    let superfeatures = scoring("schema.defaults.scoring_superfeatures", d.scoring_superfeatures)?;
    if ransac == Some(m::Scoring::Normalized) {
        return Err(Invalid::new(
            "schema.defaults.scoring_ransac",
            "must be SCORING_COUNT, SCORING_FUSED or SCORING_GEOMETRIC",
        ));
    }
    if matches!(superfeatures, Some(m::Scoring::Fused | m::Scoring::Geometric)) {
        return Err(Invalid::new(
            "schema.defaults.scoring_superfeatures",
            "must be SCORING_COUNT or SCORING_NORMALIZED",
        ));
    }
    let fits = |kinds: &[m::Scoring]| shared.filter(|s| kinds.contains(s) || *s == m::Scoring::Count);
    Ok(m::RerankParams {
        scoring: None,
        scoring_ransac: ransac.or(fits(&[m::Scoring::Fused, m::Scoring::Geometric])),
        scoring_superfeatures: superfeatures.or(fits(&[m::Scoring::Normalized])),
        ..params("schema.defaults", Some(pb::RerankDefaults { scoring: 0, ..d }))?
    })
}

pub fn schema(s: Option<pb::MapSchema>) -> Result<m::MapSchema, Invalid> {
    let s = s.ok_or_else(|| Invalid::new("schema", "is required"))?;
    let channels = s
        .channels
        .into_iter()
        .enumerate()
        .map(|(i, c)| {
            Ok(m::Channel {
                metric: metric(&format!("schema.channels[{i}].metric"), c.metric)?,
                index: index(&format!("schema.channels[{i}].index"), c.index)?,
                name: c.name,
                dim: c.dim as usize,
                encoder: c.encoder,
            })
        })
        .collect::<Result<Vec<_>, Invalid>>()?;
    let encoders = s
        .encoders
        .into_iter()
        .enumerate()
        .map(|(i, e)| {
            let pooling = match pb::Pooling::try_from(e.pooling) {
                Ok(pb::Pooling::None) => m::Pooling::None,
                Ok(pb::Pooling::Cls) => m::Pooling::Cls,
                Ok(pb::Pooling::Mean) => m::Pooling::Mean,
                Ok(pb::Pooling::Gem) => m::Pooling::Gem,
                Err(_) => {
                    return Err(Invalid::new(
                        format!("schema.encoders[{i}].pooling"),
                        format!("unknown value {}", e.pooling),
                    ))
                }
            };
            Ok(m::Encoder {
                name: e.name,
                model: e.model,
                input: e.input,
                output: e.output,
                width: e.width as usize,
                height: e.height as usize,
                mean: e.mean,
                std: e.std,
                pooling,
                normalize: e.normalize,
                local_features: e.local_features,
            })
        })
        .collect::<Result<Vec<_>, Invalid>>()?;
    Ok(m::MapSchema {
        channels,
        vision: local_schema(s.vision),
        lidar: local_schema(s.lidar),
        defaults: defaults(s.defaults)?,
        encoders,
        lidar_encoders: lidar::lidar_encoders(s.lidar_encoders)?,
        closures: s.closures.map(super::convert_closures::config),
        budget: s.budget.map(|b| m::Budget {
            verifications_per_period: b.verifications_per_period,
            period_s: b.period_s,
            uplink_bytes_per_s: b.uplink_bytes_per_s,
        }),
    })
}

fn pooling_out(p: m::Pooling) -> i32 {
    (match p {
        m::Pooling::None => pb::Pooling::None,
        m::Pooling::Cls => pb::Pooling::Cls,
        m::Pooling::Mean => pb::Pooling::Mean,
        m::Pooling::Gem => pb::Pooling::Gem,
    }) as i32
}

fn scoring_out(s: Option<m::Scoring>) -> i32 {
    (match s {
        None => pb::Scoring::Default,
        Some(m::Scoring::Count) => pb::Scoring::Count,
        Some(m::Scoring::Fused) => pb::Scoring::Fused,
        Some(m::Scoring::Normalized) => pb::Scoring::Normalized,
        Some(m::Scoring::Geometric) => pb::Scoring::Geometric,
    }) as i32
}

pub fn schema_out(s: &m::MapSchema) -> pb::MapSchema {
    let d = &s.defaults;
    pb::MapSchema {
        channels: s
            .channels
            .iter()
            .map(|c| pb::DescriptorChannel {
                name: c.name.clone(),
                dim: c.dim as u32,
                metric: metric_out(c.metric) as i32,
                encoder: c.encoder.clone(),
                index: (c.index.kind != m::IndexKind::Exact).then_some(pb::Index {
                    kind: pb::IndexKind::IndexHnsw as i32,
                    m: c.index.m,
                    ef_construction: c.index.ef_construction,
                    ef_search: c.index.ef_search,
                }),
            })
            .collect(),
        encoders: s
            .encoders
            .iter()
            .map(|e| pb::Encoder {
                name: e.name.clone(),
                model: e.model.clone(),
                input: e.input.clone(),
                output: e.output.clone(),
                width: e.width as u32,
                height: e.height as u32,
                mean: e.mean.clone(),
                std: e.std.clone(),
                pooling: pooling_out(e.pooling),
                normalize: e.normalize,
                local_features: e.local_features,
            })
            .collect(),
        lidar_encoders: lidar::lidar_encoders_out(&s.lidar_encoders),
        closures: s.closures.as_ref().map(super::convert_closures::config_out),
        budget: s.budget.as_ref().map(|b| pb::BandwidthBudget {
            verifications_per_period: b.verifications_per_period,
            period_s: b.period_s,
            uplink_bytes_per_s: b.uplink_bytes_per_s,
        }),
        vision: Some(local_schema_out(&s.vision)),
        lidar: Some(local_schema_out(&s.lidar)),
        defaults: Some(pb::RerankDefaults {
            threshold: d.threshold,
            min_matches_vision: d.min_matches_vision,
            min_matches_lidar: d.min_matches_lidar,
            inlier_threshold_vision: d.inlier_threshold_vision,
            inlier_threshold_lidar: d.inlier_threshold_lidar,
            ratio_test: d.ratio_test,
            superfeature_ratio: d.superfeature_ratio,
            // The one-for-both field echoes a non-counting default, for older clients.
            scoring: match (d.scoring_ransac, d.scoring_superfeatures) {
                (Some(m::Scoring::Fused), _) => pb::Scoring::Fused,
                (Some(m::Scoring::Geometric), _) => pb::Scoring::Geometric,
                (_, Some(m::Scoring::Normalized)) => pb::Scoring::Normalized,
                _ => pb::Scoring::Default,
            } as i32,
            scoring_ransac: scoring_out(d.scoring_ransac),
            scoring_superfeatures: scoring_out(d.scoring_superfeatures),
        }),
    }
}

pub fn map_info_out(i: m::MapInfo) -> pb::MapInfo {
    pb::MapInfo {
        schema: Some(schema_out(&i.schema)),
        name: i.name,
        place_count: i.place_count,
        last_seq: i.last_seq,
        created_ns: i.created_ns,
        uid: i.uid,
    }
}

fn pose(p: pb::Pose) -> m::Pose {
    m::Pose { x: p.x, y: p.y, z: p.z, qw: p.qw, qx: p.qx, qy: p.qy, qz: p.qz, frame: p.frame }
}

fn pose_out(p: m::Pose) -> pb::Pose {
    pb::Pose { x: p.x, y: p.y, z: p.z, qw: p.qw, qx: p.qx, qy: p.qy, qz: p.qz, frame: p.frame }
}

fn features(f: Option<pb::LocalFeatures>) -> m::LocalFeatures {
    let f = f.unwrap_or_default();
    m::LocalFeatures {
        keypoints: f.keypoints,
        descriptors: f.descriptors,
        scores: f.scores,
        superfeatures: f.superfeatures,
    }
}

fn features_out(f: m::LocalFeatures) -> Option<pb::LocalFeatures> {
    if f.is_empty() {
        return None;
    }
    Some(pb::LocalFeatures {
        keypoints: f.keypoints,
        descriptors: f.descriptors,
        scores: f.scores,
        superfeatures: f.superfeatures,
    })
}

pub fn place(p: pb::Place) -> m::Place {
    m::Place {
        id: p.id,
        robot_id: p.robot_id,
        session_id: p.session_id,
        stamp_ns: p.stamp_ns,
        pose: p.pose.map(pose),
        globals: p.global_descriptors.into_iter().map(|(k, v)| (k, v.values)).collect(),
        vision: features(p.vision),
        lidar: features(p.lidar),
        labels: p.labels.into_iter().collect(),
        // The server assigns seqs; whatever a client sent is ignored.
        seq: 0,
        image: p.image,
        cloud: lidar::cloud(p.cloud),
        locals_deferred: p.locals_deferred,
        local_at: None,
    }
}

pub fn place_out(p: m::Place) -> pb::Place {
    pb::Place {
        id: p.id,
        robot_id: p.robot_id,
        session_id: p.session_id,
        stamp_ns: p.stamp_ns,
        pose: p.pose.map(pose_out),
        global_descriptors: p.globals.into_iter().map(|(k, values)| (k, pb::Vector { values })).collect(),
        vision: features_out(p.vision),
        lidar: features_out(p.lidar),
        labels: p.labels.into_iter().collect(),
        seq: p.seq,
        image: Vec::new(),
        cloud: None,
        locals_deferred: p.locals_deferred,
    }
}

pub fn summary_out(p: m::PlaceSummary) -> pb::Place {
    pb::Place {
        id: p.id,
        robot_id: p.robot_id,
        session_id: p.session_id,
        stamp_ns: p.stamp_ns,
        pose: p.pose.map(pose_out),
        labels: p.labels.into_iter().collect(),
        seq: p.seq,
        ..pb::Place::default()
    }
}

fn filter(f: Option<pb::Filter>) -> m::Filter {
    let f = f.unwrap_or_default();
    m::Filter {
        robots: f.robots,
        exclude_robots: f.exclude_robots,
        sessions: f.sessions,
        stamp_min_ns: f.stamp_min_ns,
        stamp_max_ns: f.stamp_max_ns,
        exclude_recent: f.exclude_recent.map(|e| m::ExcludeRecent { robot_id: e.robot_id, window_ns: e.window_ns }),
        near: f.near.map(|n| {
            let c = n.center.unwrap_or_default();
            m::Near { center: [c.x, c.y, c.z], radius_m: n.radius_m }
        }),
    }
}

pub fn query(q: pb::QueryRequest) -> Result<m::Query, Invalid> {
    let rerank = match pb::Rerank::try_from(q.rerank) {
        Ok(pb::Rerank::None) => m::Rerank::None,
        Ok(pb::Rerank::Ransac) => m::Rerank::Ransac,
        Ok(pb::Rerank::Superfeatures) => m::Rerank::Superfeatures,
        Err(_) => return Err(Invalid::new("rerank", format!("unknown value {}", q.rerank))),
    };
    let modality = match pb::Modality::try_from(q.modality) {
        Ok(pb::Modality::Both) => m::Modality::Both,
        Ok(pb::Modality::Vision) => m::Modality::Vision,
        Ok(pb::Modality::Lidar) => m::Modality::Lidar,
        Err(_) => return Err(Invalid::new("modality", format!("unknown value {}", q.modality))),
    };
    Ok(m::Query {
        channel: q.channel,
        vector: q.global_descriptor,
        vision: features(q.vision),
        lidar: features(q.lidar),
        k: q.k as usize,
        candidates: q.candidates as usize,
        rerank,
        modality,
        filter: filter(q.filter),
        params: params(
            "scoring",
            Some(pb::RerankDefaults {
                threshold: q.threshold,
                min_matches_vision: q.min_matches_vision,
                min_matches_lidar: q.min_matches_lidar,
                inlier_threshold_vision: q.inlier_threshold_vision,
                inlier_threshold_lidar: q.inlier_threshold_lidar,
                ratio_test: q.ratio_test,
                superfeature_ratio: q.superfeature_ratio,
                scoring: q.scoring,
                ..Default::default()
            }),
        )?,
        stamp_ns: q.stamp_ns,
        seed: q.seed.unwrap_or(0),
        image: q.image,
        cloud: lidar::cloud(q.cloud),
        lidar_surface: None,
        min_seq: q.min_seq,
        exact: q.exact,
        ef_search: match q.ef_search {
            Some(0) => return Err(Invalid::new("ef_search", "must be at least 1 (leave it unset for the channel's)")),
            v => v.unwrap_or(0) as usize,
        },
        record_closures: q.record_closures == Some(true),
        from_place: q.from_place,
    })
}

pub fn query_result_out(r: m::QueryResult) -> pb::QueryResponse {
    pb::QueryResponse {
        hits: r.hits.into_iter().map(hit_out).collect(),
        timing: Some(pb::Timing {
            retrieve_ms: r.timing.retrieve_ms,
            rerank_ms: r.timing.rerank_ms,
            total_ms: r.timing.total_ms,
            encode_ms: r.timing.encode_ms,
        }),
        plan: r.plan,
    }
}

pub fn hit_out(h: m::Hit) -> pb::Hit {
    pb::Hit {
        place_id: h.place_id,
        robot_id: h.robot_id,
        session_id: h.session_id,
        stamp_ns: h.stamp_ns,
        pose: h.pose.map(pose_out),
        global_distance: h.global_distance,
        score: h.score,
        inliers_vision: h.inliers_vision,
        inliers_lidar: h.inliers_lidar,
        superfeature_matches: h.superfeature_matches,
        homography: h.homography.map(|a| a.to_vec()).unwrap_or_default(),
        rigid_transform: h.rigid_transform.map(|a| a.to_vec()).unwrap_or_default(),
        is_match: h.is_match,
        note: h.note,
        yaw_rad: h.yaw_rad,
        overlap: h.overlap,
    }
}

pub fn modality_out(m: m::Modality) -> i32 {
    (match m {
        m::Modality::Both => pb::Modality::Both,
        m::Modality::Vision => pb::Modality::Vision,
        m::Modality::Lidar => pb::Modality::Lidar,
    }) as i32
}

/// An upload of deferred local features.
pub fn place_locals(l: pb::PlaceLocals) -> crate::engine::PlaceLocals {
    crate::engine::PlaceLocals { place_id: l.place_id, vision: features(l.vision), lidar: features(l.lidar) }
}

#[cfg(test)]
mod tests;
