//! A map's schema: its global-descriptor channels (metric, index, encoder), the image and
//! LiDAR encoders that fill them, local features, re-ranking defaults, closure checking and
//! the bandwidth budget. What a map is, fixed at CreateMap and validated in `validate.rs`.

use super::closure::ClosureConfig;
use super::invalid::Invalid;
use super::lidar::LidarEncoder;
use placedb_verify::scan_context::ScanContextParams;
use std::borrow::Cow;

/// How a global-descriptor channel compares vectors. Every metric is turned into a
/// distance where smaller is closer, so one top-k routine serves all three.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Metric {
    /// Euclidean distance.
    L2,
    /// `1 − cos(a, b)`; vectors are L2-normalised on the way in.
    Cosine,
    /// `−⟨a, b⟩`, so a larger inner product ranks first.
    InnerProduct,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Channel {
    pub name: String,
    pub dim: usize,
    pub metric: Metric,
    /// The encoder that fills this channel from an image; empty: clients send it.
    pub encoder: String,
    /// How queries find this channel's nearest rows (the proto's `Index`).
    pub index: IndexSpec,
}

impl Channel {
    /// A channel clients fill themselves, searched by the exact scan.
    pub fn new(name: &str, dim: usize, metric: Metric) -> Self {
        Channel { name: name.to_string(), dim, metric, encoder: String::new(), index: IndexSpec::default() }
    }
}

/// How an encoder's output becomes a global descriptor (the proto's `Pooling`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Pooling {
    /// The output is the descriptor.
    #[default]
    None,
    /// Token 0 of a `[1, T, C]` output.
    Cls,
    /// The mean of tokens 1..T.
    Mean,
    /// The generalised mean (p = 3) of tokens 1..T.
    Gem,
}

/// An ONNX model the server runs on images (the proto's `Encoder`; the pipeline is in
/// `encode/`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoder {
    pub name: String,
    /// A path relative to the server's model directory.
    pub model: String,
    pub input: String,
    pub output: String,
    pub width: usize,
    pub height: usize,
    /// Per RGB channel; empty: 0 and 1.
    pub mean: Vec<f32>,
    pub std: Vec<f32>,
    pub pooling: Pooling,
    pub normalize: bool,
    /// Patch tokens become the vision local features.
    pub local_features: bool,
}

/// Shape of one modality's local part; a zero dim means the map keeps no such part.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct LocalSchema {
    pub descriptor_dim: usize,
    pub keypoint_dim: usize,
    pub superfeature_dim: usize,
    pub superfeature_count: usize,
}

impl LocalSchema {
    pub fn has_keypoints(&self) -> bool {
        self.descriptor_dim > 0
    }
    pub fn has_superfeatures(&self) -> bool {
        self.superfeature_dim > 0
    }
}

/// How a query's candidates are re-ranked by their local features (the proto's `Rerank`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Rerank {
    #[default]
    None,
    Ransac,
    Superfeatures,
}

/// Re-ranking parameters. A map carries defaults; a query may override each field.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RerankParams {
    pub threshold: Option<f32>,
    pub min_matches_vision: Option<u32>,
    pub min_matches_lidar: Option<u32>,
    pub inlier_threshold_vision: Option<f32>,
    pub inlier_threshold_lidar: Option<f32>,
    pub ratio_test: Option<f32>,
    pub superfeature_ratio: Option<f32>,
    /// A query's choice, for its own re-rank kind; once the query is resolved, the mode
    /// it is scored with (`None`: counting).
    pub scoring: Option<Scoring>,
    /// A map's defaults, one per re-rank kind, so a RANSAC default never makes
    /// Super-feature queries fail (and the other way round).
    pub scoring_ransac: Option<Scoring>,
    pub scoring_superfeatures: Option<Scoring>,
}

/// How re-ranked candidates are scored; higher is better in every mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scoring {
    /// RANSAC: `inliers_vision + inliers_lidar`; Super-features: matches summed.
    Count,
    /// RANSAC only: the UMF reference code's fused score, negated so higher is better:
    /// `inliers_vision / query_vision_keypoints + inliers_lidar / lidar_matches − global_distance`.
    Fused,
    /// Super-features only: `matches / superfeature_count` per modality, summed.
    Normalized,
    /// RANSAC on a Scan Context channel's LiDAR features (#34): the column-shift
    /// similarity `1 − d`, lifted by what verification found (the share of the
    /// candidate's keypoints on the query's surface once aligned); see
    /// `engine::rerank::geometric` and docs/bench/lidar.md. The built-in there.
    Geometric,
}

impl RerankParams {
    /// Fields set in `over` win; the rest come from `self`.
    pub fn overridden_by(&self, over: &RerankParams) -> RerankParams {
        RerankParams {
            threshold: over.threshold.or(self.threshold),
            min_matches_vision: over.min_matches_vision.or(self.min_matches_vision),
            min_matches_lidar: over.min_matches_lidar.or(self.min_matches_lidar),
            inlier_threshold_vision: over.inlier_threshold_vision.or(self.inlier_threshold_vision),
            inlier_threshold_lidar: over.inlier_threshold_lidar.or(self.inlier_threshold_lidar),
            ratio_test: over.ratio_test.or(self.ratio_test),
            superfeature_ratio: over.superfeature_ratio.or(self.superfeature_ratio),
            scoring: over.scoring.or(self.scoring),
            scoring_ransac: over.scoring_ransac.or(self.scoring_ransac),
            scoring_superfeatures: over.scoring_superfeatures.or(self.scoring_superfeatures),
        }
    }

    /// The scoring a query of `kind` asked for: its own choice, else the map's default
    /// for that kind; `None` leaves it to the built-in (which depends on the channel).
    pub fn scoring_for(&self, kind: Rerank) -> Option<Scoring> {
        let default = match kind {
            Rerank::Ransac => self.scoring_ransac,
            Rerank::Superfeatures => self.scoring_superfeatures,
            Rerank::None => None,
        };
        self.scoring.or(default)
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MapSchema {
    pub channels: Vec<Channel>,
    pub vision: LocalSchema,
    pub lidar: LocalSchema,
    pub defaults: RerankParams,
    pub encoders: Vec<Encoder>,
    pub lidar_encoders: Vec<LidarEncoder>,
    /// Set: Localize records closures by default; either way AddClosures checks with it
    /// (defaults filled in at CreateMap).
    pub closures: Option<ClosureConfig>,
    /// Set: Localize verifies only the pairs the budget chooses (defaults filled in).
    pub budget: Option<Budget>,
}

/// A map's bandwidth budget, per robot (docs/budget.md).
#[derive(Clone, Debug, PartialEq)]
pub struct Budget {
    pub verifications_per_period: u32,
    pub period_s: f64,
    /// 0: no limit.
    pub uplink_bytes_per_s: u64,
}

impl Budget {
    /// Zero fields take the defaults; a bad period is refused.
    pub fn with_defaults(mut self) -> Result<Budget, Invalid> {
        if self.verifications_per_period == 0 {
            self.verifications_per_period = 5;
        }
        if self.period_s == 0.0 {
            self.period_s = 1.0;
        }
        if !(self.period_s.is_finite() && (0.01..=3600.0).contains(&self.period_s)) {
            return Err(Invalid::new(
                "schema.budget.period_s",
                format!("must be 0.01..3600 s (got {})", self.period_s),
            ));
        }
        if self.verifications_per_period > 100 {
            return Err(Invalid::new(
                "schema.budget.verifications_per_period",
                format!("must be at most 100 (got {})", self.verifications_per_period),
            ));
        }
        Ok(self)
    }

    /// The period as a duration, whatever the stored value (an imported snapshot is not
    /// checked as CreateMap checks): 0.01..3600 s, 1 s for a value that is not a number.
    pub fn period(&self) -> std::time::Duration {
        let s = if self.period_s.is_finite() { self.period_s.clamp(0.01, 3600.0) } else { 1.0 };
        std::time::Duration::from_secs_f64(s)
    }
}

impl MapSchema {
    /// The closure check's settings: the map's, or the defaults.
    pub fn closure_config(&self) -> ClosureConfig {
        self.closures.clone().unwrap_or_default().with_defaults()
    }

    pub fn channel(&self, name: &str) -> Option<(usize, &Channel)> {
        self.channels.iter().enumerate().find(|(_, c)| c.name == name)
    }
    pub fn encoder(&self, name: &str) -> Option<&Encoder> {
        self.encoders.iter().find(|e| e.name == name)
    }
    pub fn local(&self, modality: LocalModality) -> &LocalSchema {
        modality.pick(&self.vision, &self.lidar)
    }
}

/// The two local-feature modalities.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum LocalModality {
    Vision,
    Lidar,
}

impl LocalModality {
    pub const ALL: [LocalModality; 2] = [LocalModality::Vision, LocalModality::Lidar];
    pub fn name(self) -> &'static str {
        match self {
            LocalModality::Vision => "vision",
            LocalModality::Lidar => "lidar",
        }
    }

    /// The one of a (vision, lidar) pair that is this modality's.
    pub fn pick<'a, T>(self, vision: &'a T, lidar: &'a T) -> &'a T {
        match self {
            LocalModality::Vision => vision,
            LocalModality::Lidar => lidar,
        }
    }
}

/// The proto's `IndexKind`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum IndexKind {
    /// Every query scans the rows: exact, linear in the map.
    #[default]
    Exact,
    /// An HNSW graph (`index/hnsw.rs`) answers unfiltered and broadly filtered queries.
    Hnsw,
}

/// A channel's index. For HNSW, zeros are filled with the defaults when the map is
/// created (`MapSchema::validate`), so a stored schema always says what it runs.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IndexSpec {
    pub kind: IndexKind,
    /// Links per node on the upper layers (layer 0 has twice as many).
    pub m: u32,
    /// Candidates kept while linking a node: larger builds slower and recalls more.
    pub ef_construction: u32,
    /// Candidates a query keeps unless it sets its own `ef_search`.
    pub ef_search: u32,
}

impl MapSchema {
    pub fn lidar_encoder(&self, name: &str) -> Option<&LidarEncoder> {
        self.lidar_encoders.iter().find(|e| e.name == name)
    }

    /// The Scan Context shape of a channel that a LiDAR encoder fills.
    pub fn scan_context(&self, channel: usize) -> Option<ScanContextParams> {
        self.scan_context_of(&self.channels[channel])
    }

    fn scan_context_of(&self, c: &Channel) -> Option<ScanContextParams> {
        if c.encoder.is_empty() {
            return None;
        }
        self.lidar_encoder(&c.encoder).map(LidarEncoder::scan_context)
    }

    /// The length of the vectors channel `channel`'s index holds.
    pub fn index_dim(&self, channel: usize) -> usize {
        let c = &self.channels[channel];
        self.scan_context_of(c).map_or(c.dim, |p| p.rings)
    }

    /// What channel `channel`'s index holds for one of its vectors: the vector, or a
    /// Scan Context matrix's ring key.
    pub fn index_key<'a>(&self, channel: usize, v: &'a [f32]) -> Cow<'a, [f32]> {
        match self.scan_context(channel) {
            Some(p) => Cow::Owned(placedb_verify::scan_context::ring_key(v, &p)),
            None => Cow::Borrowed(v),
        }
    }

    /// Whether a LiDAR encoder fills the LiDAR local features.
    pub fn lidar_fills_locals(&self) -> bool {
        self.lidar_encoders.iter().any(|e| e.local_features)
    }
}
