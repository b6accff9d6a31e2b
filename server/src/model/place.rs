//! A place (one keyframe: globals, local features, robot, session, stamp, pose, labels)
//! and what is read back about places and maps.

use super::lidar::PointCloud;
use super::schema::{LocalModality, MapSchema};
use std::collections::BTreeMap;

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
    /// Where the local features are kept when they live in object storage
    /// (`--objects`): set and read by the store alone (`store/objects`), never on the wire.
    pub local_at: Option<LocalAt>,
}

/// A place's local features as a byte range of an immutable object (a segment).
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub struct LocalAt {
    /// The segment's name under the map's prefix.
    pub segment: String,
    pub offset: u64,
    pub len: u32,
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
