//! Domain types and their validation. Nothing here knows about transport or storage:
//! the adapters in `api/` convert wire messages into these types, and `store/` has its
//! own on-disk records.

mod closure;
mod index;
mod lidar;
mod limits;
mod query;
mod resolved;
mod validate;

pub use closure::{Alignment, AlignmentState, Closure, ClosureConfig, ClosureState, RobotDrift, MAX_CLOSURES_PER_CALL};
pub use index::{IndexKind, IndexSpec};
pub use lidar::{LidarEncoder, LidarEncoderKind, LidarSurface, PointCloud};
pub use limits::Limits;
pub use query::{ExcludeRecent, Filter, Hit, Modality, Near, PlaceKey, Query, QueryResult, Rerank, Timing};
pub use resolved::{Resolved, Tuning};
pub use validate::{validate_map_name, Invalid};

use std::collections::BTreeMap;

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

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub qw: f64,
    pub qx: f64,
    pub qy: f64,
    pub qz: f64,
    pub frame: String,
}

impl Pose {
    pub fn position(&self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

/// Row-major local features of one modality (see `LocalSchema` for the row widths).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LocalFeatures {
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    pub scores: Vec<f32>,
    pub superfeatures: Vec<f32>,
}

impl LocalFeatures {
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
            && self.descriptors.is_empty()
            && self.scores.is_empty()
            && self.superfeatures.is_empty()
    }
}

/// One keyframe of one robot.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Place {
    /// 0 on input means "assign one".
    pub id: u64,
    pub robot_id: String,
    pub session_id: String,
    pub stamp_ns: i64,
    pub pose: Option<Pose>,
    pub globals: BTreeMap<String, Vec<f32>>,
    pub vision: LocalFeatures,
    pub lidar: LocalFeatures,
    pub labels: BTreeMap<String, String>,
    /// The map sequence number of the change that added this place (set by the engine).
    pub seq: u64,
    /// PNG or JPEG for the map's encoders; emptied once encoded, never stored.
    pub image: Vec<u8>,
    /// A LiDAR scan for the map's LiDAR encoders; emptied once encoded, never stored.
    pub cloud: PointCloud,
    /// Stored with globals and pose only; its robot uploads the local features when the
    /// map's bandwidth budget asks (docs/budget.md).
    pub locals_deferred: bool,
}

impl Place {
    pub fn local(&self, modality: LocalModality) -> &LocalFeatures {
        modality.pick(&self.vision, &self.lidar)
    }
}

/// A map's identity and counters, as reported to clients.
#[derive(Clone, Debug, PartialEq)]
pub struct MapInfo {
    pub name: String,
    pub schema: MapSchema,
    pub place_count: u64,
    pub last_seq: u64,
    pub created_ns: i64,
    /// The incarnation: new for every CreateMap or import of the name.
    pub uid: u64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EventKind {
    Added,
    Deleted,
    /// A closure was added or changed state (the event carries it).
    Closure,
}

/// Place metadata without descriptors, for listings.
#[derive(Clone, Debug, PartialEq)]
pub struct PlaceSummary {
    pub id: u64,
    pub robot_id: String,
    pub session_id: String,
    pub stamp_ns: i64,
    pub pose: Option<Pose>,
    pub labels: BTreeMap<String, String>,
    pub seq: u64,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct MapStats {
    pub place_count: u64,
    pub per_robot: BTreeMap<String, u64>,
    pub per_session: BTreeMap<String, u64>,
    pub bytes_on_disk: u64,
    pub last_seq: u64,
}

/// Which places a bulk delete removes; at least one condition must be set.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PlaceSelector {
    pub robot: Option<String>,
    pub session: Option<String>,
    pub stamp_min_ns: Option<i64>,
    pub stamp_max_ns: Option<i64>,
}

impl PlaceSelector {
    pub fn is_empty(&self) -> bool {
        *self == PlaceSelector::default()
    }
    pub fn matches(&self, robot: &str, session: &str, stamp_ns: i64) -> bool {
        self.robot.as_deref().is_none_or(|r| r == robot)
            && self.session.as_deref().is_none_or(|s| s == session)
            && self.stamp_min_ns.is_none_or(|m| stamp_ns >= m)
            && self.stamp_max_ns.is_none_or(|m| stamp_ns <= m)
    }
}
