//! On-disk records, prost-encoded. These tags are the storage format: add fields, never
//! renumber. They mirror the model types but are kept apart from both the model (which
//! is not serializable) and the wire contract (which may evolve on its own).

use crate::model::{self, MapSchema, Metric};

#[derive(Clone, PartialEq, prost::Message)]
pub struct ChannelRecord {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(uint32, tag = "2")]
    pub dim: u32,
    /// 1 L2, 2 COSINE, 3 INNER_PRODUCT.
    #[prost(uint32, tag = "3")]
    pub metric: u32,
    #[prost(string, tag = "4")]
    pub encoder: String,
    #[prost(message, optional, tag = "5")]
    pub index: Option<IndexRecord>,
}

/// `model::IndexSpec`; kind 0 exact, 1 HNSW (as the proto). Absent: exact (older maps).
#[derive(Clone, Copy, PartialEq, prost::Message)]
pub struct IndexRecord {
    #[prost(uint32, tag = "1")]
    pub kind: u32,
    #[prost(uint32, tag = "2")]
    pub m: u32,
    #[prost(uint32, tag = "3")]
    pub ef_construction: u32,
    #[prost(uint32, tag = "4")]
    pub ef_search: u32,
}

/// `model::Encoder`; pooling 0 none, 1 CLS, 2 mean, 3 GeM (as the proto).
#[derive(Clone, PartialEq, prost::Message)]
pub struct EncoderRecord {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(string, tag = "2")]
    pub model: String,
    #[prost(string, tag = "3")]
    pub input: String,
    #[prost(string, tag = "4")]
    pub output: String,
    #[prost(uint32, tag = "5")]
    pub width: u32,
    #[prost(uint32, tag = "6")]
    pub height: u32,
    #[prost(float, repeated, tag = "7")]
    pub mean: Vec<f32>,
    #[prost(float, repeated, tag = "8")]
    pub std: Vec<f32>,
    #[prost(uint32, tag = "9")]
    pub pooling: u32,
    #[prost(bool, tag = "10")]
    pub normalize: bool,
    #[prost(bool, tag = "11")]
    pub local_features: bool,
}

impl EncoderRecord {
    fn of(e: &model::Encoder) -> Self {
        let pooling = match e.pooling {
            model::Pooling::None => 0,
            model::Pooling::Cls => 1,
            model::Pooling::Mean => 2,
            model::Pooling::Gem => 3,
        };
        let (name, model, input, output) = (e.name.clone(), e.model.clone(), e.input.clone(), e.output.clone());
        let (width, height, mean, std) = (e.width as u32, e.height as u32, e.mean.clone(), e.std.clone());
        EncoderRecord {
            name,
            model,
            input,
            output,
            width,
            height,
            mean,
            std,
            pooling,
            normalize: e.normalize,
            local_features: e.local_features,
        }
    }
    /// `None` for a pooling this build does not know.
    fn encoder(&self) -> Option<model::Encoder> {
        let pooling = [model::Pooling::None, model::Pooling::Cls, model::Pooling::Mean, model::Pooling::Gem]
            .get(self.pooling as usize)
            .copied()?;
        Some(model::Encoder {
            name: self.name.clone(),
            model: self.model.clone(),
            input: self.input.clone(),
            output: self.output.clone(),
            width: self.width as usize,
            height: self.height as usize,
            mean: self.mean.clone(),
            std: self.std.clone(),
            pooling,
            normalize: self.normalize,
            local_features: self.local_features,
        })
    }
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct LocalSchemaRecord {
    #[prost(uint32, tag = "1")]
    pub descriptor_dim: u32,
    #[prost(uint32, tag = "2")]
    pub keypoint_dim: u32,
    #[prost(uint32, tag = "3")]
    pub superfeature_dim: u32,
    #[prost(uint32, tag = "4")]
    pub superfeature_count: u32,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct DefaultsRecord {
    #[prost(float, optional, tag = "1")]
    pub threshold: Option<f32>,
    #[prost(uint32, optional, tag = "2")]
    pub min_matches_vision: Option<u32>,
    #[prost(uint32, optional, tag = "3")]
    pub min_matches_lidar: Option<u32>,
    #[prost(float, optional, tag = "4")]
    pub inlier_threshold_vision: Option<f32>,
    #[prost(float, optional, tag = "5")]
    pub inlier_threshold_lidar: Option<f32>,
    #[prost(float, optional, tag = "6")]
    pub ratio_test: Option<f32>,
    #[prost(float, optional, tag = "7")]
    pub superfeature_ratio: Option<f32>,
    /// One default for both kinds, as maps made before the per-kind fields stored it:
    /// 1 count, 2 fused, 3 normalised. Read only; new records write the two below.
    #[prost(uint32, optional, tag = "8")]
    pub scoring: Option<u32>,
    /// The RANSAC and Super-feature defaults, coded as `scoring`.
    #[prost(uint32, optional, tag = "9")]
    pub scoring_ransac: Option<u32>,
    #[prost(uint32, optional, tag = "10")]
    pub scoring_superfeatures: Option<u32>,
}

fn scoring_code(s: Option<model::Scoring>) -> Option<u32> {
    s.map(|s| match s {
        model::Scoring::Count => 1,
        model::Scoring::Fused => 2,
        model::Scoring::Normalized => 3,
        model::Scoring::Geometric => 4,
    })
}

fn scoring_of(code: Option<u32>) -> Option<model::Scoring> {
    match code {
        Some(1) => Some(model::Scoring::Count),
        Some(2) => Some(model::Scoring::Fused),
        Some(3) => Some(model::Scoring::Normalized),
        Some(4) => Some(model::Scoring::Geometric),
        _ => None,
    }
}

/// A map's catalog entry: what never changes after creation.
#[derive(Clone, PartialEq, prost::Message)]
pub struct MapRecord {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(message, repeated, tag = "2")]
    pub channels: Vec<ChannelRecord>,
    #[prost(message, optional, tag = "3")]
    pub vision: Option<LocalSchemaRecord>,
    #[prost(message, optional, tag = "4")]
    pub lidar: Option<LocalSchemaRecord>,
    #[prost(message, optional, tag = "5")]
    pub defaults: Option<DefaultsRecord>,
    #[prost(int64, tag = "6")]
    pub created_ns: i64,
    /// Set while a snapshot import is in progress; such a map is dropped at start-up.
    #[prost(bool, tag = "7")]
    pub importing: bool,
    /// The incarnation; 0 in maps created before it existed (their `created_ns` stands in).
    #[prost(uint64, tag = "8")]
    pub uid: u64,
    #[prost(message, repeated, tag = "9")]
    pub encoders: Vec<EncoderRecord>,
    #[prost(message, repeated, tag = "10")]
    pub lidar_encoders: Vec<LidarEncoderRecord>,
    #[prost(message, optional, tag = "11")]
    pub closures: Option<super::closure_records::ClosureConfigRecord>,
    #[prost(message, optional, tag = "12")]
    pub budget: Option<BudgetRecord>,
}

/// `model::Budget`, stored with its defaults filled in.
#[derive(Clone, PartialEq, prost::Message)]
pub struct BudgetRecord {
    #[prost(uint32, tag = "1")]
    pub verifications_per_period: u32,
    #[prost(double, tag = "2")]
    pub period_s: f64,
    #[prost(uint64, tag = "3")]
    pub uplink_bytes_per_s: u64,
}

/// `model::LidarEncoder`, stored with its defaults filled in; kind 1 Scan Context (as the proto).
#[derive(Clone, PartialEq, prost::Message)]
pub struct LidarEncoderRecord {
    #[prost(string, tag = "1")]
    pub name: String,
    #[prost(uint32, tag = "2")]
    pub kind: u32,
    #[prost(uint32, tag = "3")]
    pub rings: u32,
    #[prost(uint32, tag = "4")]
    pub sectors: u32,
    #[prost(double, tag = "5")]
    pub max_range_m: f64,
    #[prost(bool, tag = "6")]
    pub local_features: bool,
    #[prost(double, tag = "7")]
    pub sensor_height_m: f64,
    #[prost(double, tag = "8")]
    pub voxel_m: f64,
    #[prost(double, tag = "9")]
    pub keypoint_voxel_m: f64,
    #[prost(double, tag = "10")]
    pub normal_radius_m: f64,
    #[prost(double, tag = "11")]
    pub feature_radius_m: f64,
    #[prost(uint32, tag = "12")]
    pub max_keypoints: u32,
}

impl LidarEncoderRecord {
    fn of(e: &model::LidarEncoder) -> Self {
        LidarEncoderRecord {
            name: e.name.clone(),
            kind: match e.kind {
                model::LidarEncoderKind::ScanContext => 1,
            },
            rings: e.rings as u32,
            sectors: e.sectors as u32,
            max_range_m: e.max_range_m,
            local_features: e.local_features,
            sensor_height_m: e.sensor_height_m,
            voxel_m: e.voxel_m,
            keypoint_voxel_m: e.keypoint_voxel_m,
            normal_radius_m: e.normal_radius_m,
            feature_radius_m: e.feature_radius_m,
            max_keypoints: e.max_keypoints as u32,
        }
    }

    /// `None` for a kind this build does not know.
    fn encoder(&self) -> Option<model::LidarEncoder> {
        let kind = match self.kind {
            1 => model::LidarEncoderKind::ScanContext,
            _ => return None,
        };
        Some(model::LidarEncoder {
            name: self.name.clone(),
            kind,
            rings: self.rings as usize,
            sectors: self.sectors as usize,
            max_range_m: self.max_range_m,
            local_features: self.local_features,
            sensor_height_m: self.sensor_height_m,
            voxel_m: self.voxel_m,
            keypoint_voxel_m: self.keypoint_voxel_m,
            normal_radius_m: self.normal_radius_m,
            feature_radius_m: self.feature_radius_m,
            max_keypoints: self.max_keypoints as usize,
        })
    }
}

/// A map's counters, rewritten atomically with every change.
#[derive(Clone, PartialEq, prost::Message)]
pub struct HeaderRecord {
    #[prost(uint64, tag = "1")]
    pub next_id: u64,
    #[prost(uint64, tag = "2")]
    pub last_seq: u64,
    /// Bytes of the map's records (keys plus values), kept by the redb backend.
    #[prost(uint64, tag = "3")]
    pub bytes: u64,
}

fn metric_code(m: Metric) -> u32 {
    match m {
        Metric::L2 => 1,
        Metric::Cosine => 2,
        Metric::InnerProduct => 3,
    }
}

fn metric_from(code: u32) -> Option<Metric> {
    match code {
        1 => Some(Metric::L2),
        2 => Some(Metric::Cosine),
        3 => Some(Metric::InnerProduct),
        _ => None,
    }
}

fn local_schema_record(s: &model::LocalSchema) -> LocalSchemaRecord {
    LocalSchemaRecord {
        descriptor_dim: s.descriptor_dim as u32,
        keypoint_dim: s.keypoint_dim as u32,
        superfeature_dim: s.superfeature_dim as u32,
        superfeature_count: s.superfeature_count as u32,
    }
}

fn local_schema(r: Option<LocalSchemaRecord>) -> model::LocalSchema {
    let r = r.unwrap_or_default();
    model::LocalSchema {
        descriptor_dim: r.descriptor_dim as usize,
        keypoint_dim: r.keypoint_dim as usize,
        superfeature_dim: r.superfeature_dim as usize,
        superfeature_count: r.superfeature_count as usize,
    }
}

impl MapRecord {
    pub fn new(name: &str, s: &MapSchema, created_ns: i64) -> Self {
        let d = &s.defaults;
        MapRecord {
            name: name.to_string(),
            channels: s
                .channels
                .iter()
                .map(|c| ChannelRecord {
                    name: c.name.clone(),
                    dim: c.dim as u32,
                    metric: metric_code(c.metric),
                    encoder: c.encoder.clone(),
                    index: (c.index.kind != model::IndexKind::Exact).then_some(IndexRecord {
                        kind: 1,
                        m: c.index.m,
                        ef_construction: c.index.ef_construction,
                        ef_search: c.index.ef_search,
                    }),
                })
                .collect(),
            vision: Some(local_schema_record(&s.vision)),
            lidar: Some(local_schema_record(&s.lidar)),
            defaults: Some(DefaultsRecord {
                threshold: d.threshold,
                min_matches_vision: d.min_matches_vision,
                min_matches_lidar: d.min_matches_lidar,
                inlier_threshold_vision: d.inlier_threshold_vision,
                inlier_threshold_lidar: d.inlier_threshold_lidar,
                ratio_test: d.ratio_test,
                superfeature_ratio: d.superfeature_ratio,
                scoring: None,
                scoring_ransac: scoring_code(d.scoring_ransac),
                scoring_superfeatures: scoring_code(d.scoring_superfeatures),
            }),
            created_ns,
            importing: false,
            uid: 0,
            encoders: s.encoders.iter().map(EncoderRecord::of).collect(),
            lidar_encoders: s.lidar_encoders.iter().map(LidarEncoderRecord::of).collect(),
            closures: s.closures.as_ref().map(super::closure_records::ClosureConfigRecord::of),
            budget: s.budget.as_ref().map(|b| BudgetRecord {
                verifications_per_period: b.verifications_per_period,
                period_s: b.period_s,
                uplink_bytes_per_s: b.uplink_bytes_per_s,
            }),
        }
    }

    /// The map as the engine sees it, from its catalog entry and header; `first_seq` is
    /// the oldest logged seq (`header.last_seq + 1` for an empty log). `Err` says why the
    /// record is unusable.
    pub fn into_stored(self, header: &HeaderRecord, first_seq: Option<u64>) -> Result<super::StoredMap, String> {
        let schema = self.schema().ok_or("unknown metric, pooling, index or LiDAR encoder kind in schema")?;
        if header.last_seq >= super::MAX_COUNTER || header.next_id >= 2 * super::MAX_COUNTER {
            return Err(format!(
                "counters past what any write could follow (last_seq {}, next_id {})",
                header.last_seq, header.next_id
            ));
        }
        Ok(super::StoredMap {
            uid: self.uid(),
            name: self.name,
            schema,
            created_ns: self.created_ns,
            next_id: header.next_id,
            last_seq: header.last_seq,
            first_seq: first_seq.unwrap_or(header.last_seq + 1),
            importing: self.importing,
            robots_gen: 0,
        })
    }

    /// The stored incarnation, or for older maps one derived from the creation time.
    pub fn uid(&self) -> u64 {
        if self.uid != 0 {
            self.uid
        } else {
            self.created_ns as u64 | 1
        }
    }

    /// `None` when the record names a metric this build does not know (a newer format).
    pub fn schema(&self) -> Option<MapSchema> {
        let channels = self
            .channels
            .iter()
            .map(|c| {
                let (name, dim, encoder) = (c.name.clone(), c.dim as usize, c.encoder.clone());
                let index = match c.index {
                    None => model::IndexSpec::default(),
                    Some(ix) => model::IndexSpec {
                        kind: match ix.kind {
                            0 => model::IndexKind::Exact,
                            1 => model::IndexKind::Hnsw,
                            _ => return None,
                        },
                        m: ix.m,
                        ef_construction: ix.ef_construction,
                        ef_search: ix.ef_search,
                    },
                };
                Some(model::Channel { name, dim, metric: metric_from(c.metric)?, encoder, index })
            })
            .collect::<Option<Vec<_>>>()?;
        let encoders = self.encoders.iter().map(EncoderRecord::encoder).collect::<Option<Vec<_>>>()?;
        let lidar_encoders = self.lidar_encoders.iter().map(LidarEncoderRecord::encoder).collect::<Option<Vec<_>>>()?;
        let d = self.defaults.clone().unwrap_or_default();
        Some(MapSchema {
            channels,
            encoders,
            lidar_encoders,
            closures: self.closures.as_ref().map(super::closure_records::ClosureConfigRecord::config),
            budget: self.budget.as_ref().map(|b| model::Budget {
                verifications_per_period: b.verifications_per_period,
                period_s: b.period_s,
                uplink_bytes_per_s: b.uplink_bytes_per_s,
            }),
            vision: local_schema(self.vision.clone()),
            lidar: local_schema(self.lidar.clone()),
            defaults: model::RerankParams {
                threshold: d.threshold,
                min_matches_vision: d.min_matches_vision,
                min_matches_lidar: d.min_matches_lidar,
                inlier_threshold_vision: d.inlier_threshold_vision,
                inlier_threshold_lidar: d.inlier_threshold_lidar,
                ratio_test: d.ratio_test,
                superfeature_ratio: d.superfeature_ratio,
                scoring: None,
                // An older record's one default fills the kind it applies to.
                scoring_ransac: scoring_of(d.scoring_ransac).or(match scoring_of(d.scoring) {
                    s @ Some(model::Scoring::Count | model::Scoring::Fused | model::Scoring::Geometric) => s,
                    _ => None,
                }),
                scoring_superfeatures: scoring_of(d.scoring_superfeatures).or(match scoring_of(d.scoring) {
                    s @ Some(model::Scoring::Count | model::Scoring::Normalized) => s,
                    _ => None,
                }),
            },
        })
    }
}

mod place;
pub use place::*;

#[cfg(test)]
mod tests;
