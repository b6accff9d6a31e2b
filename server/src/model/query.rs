//! What a query asks for (retrieval, filters, re-ranking) and what it answers: the
//! request side before `Query::resolve` checks it, and the hits and timings after.

use super::{LocalFeatures, LocalModality, Pose, Rerank, RerankParams};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Modality {
    #[default]
    Both,
    Vision,
    Lidar,
}

impl Modality {
    pub fn includes(self, m: LocalModality) -> bool {
        matches!(
            (self, m),
            (Modality::Both, _) | (Modality::Vision, LocalModality::Vision) | (Modality::Lidar, LocalModality::Lidar)
        )
    }
}

/// Skip `robot_id`'s places newer than the query stamp minus `window_ns`: the usual
/// guard against "closing a loop" with the frames a robot has just recorded.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ExcludeRecent {
    pub robot_id: String,
    pub window_ns: i64,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Near {
    pub center: [f64; 3],
    pub radius_m: f64,
}

impl Near {
    /// The one definition of "inside" (closed ball, squared distances), shared by the
    /// filter and the spatial index so both answer alike at the boundary.
    pub fn contains(&self, pos: [f64; 3]) -> bool {
        let d2: f64 = pos.iter().zip(self.center.iter()).map(|(a, b)| (a - b) * (a - b)).sum();
        d2 <= self.radius_m * self.radius_m
    }
}

/// Conditions a place must meet to be retrieved; all set parts must hold.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Filter {
    pub robots: Vec<String>,
    pub exclude_robots: Vec<String>,
    pub sessions: Vec<String>,
    /// 0 means unbounded.
    pub stamp_min_ns: i64,
    /// 0 means unbounded.
    pub stamp_max_ns: i64,
    pub exclude_recent: Option<ExcludeRecent>,
    pub near: Option<Near>,
}

impl Filter {
    pub fn is_empty(&self) -> bool {
        *self == Filter::default()
    }
}

/// What the filter needs to know of a place.
pub struct PlaceKey<'a> {
    pub robot_id: &'a str,
    pub session_id: &'a str,
    pub stamp_ns: i64,
    pub position: Option<[f64; 3]>,
}

impl Filter {
    /// Whether a place passes; `query_stamp_ns` anchors `exclude_recent`.
    pub fn accepts(&self, p: &PlaceKey<'_>, query_stamp_ns: i64) -> bool {
        if !self.robots.is_empty() && !self.robots.iter().any(|r| r == p.robot_id) {
            return false;
        }
        if self.exclude_robots.iter().any(|r| r == p.robot_id) {
            return false;
        }
        if !self.sessions.is_empty() && !self.sessions.iter().any(|s| s == p.session_id) {
            return false;
        }
        if self.stamp_min_ns != 0 && p.stamp_ns < self.stamp_min_ns {
            return false;
        }
        if self.stamp_max_ns != 0 && p.stamp_ns > self.stamp_max_ns {
            return false;
        }
        if let Some(ex) = &self.exclude_recent {
            if ex.robot_id == p.robot_id && p.stamp_ns > query_stamp_ns.saturating_sub(ex.window_ns) {
                return false;
            }
        }
        if let Some(near) = &self.near {
            if !p.position.is_some_and(|pos| near.contains(pos)) {
                return false;
            }
        }
        true
    }
}

/// A query as the request gave it (model types, nothing checked yet); [`Query::resolve`] makes it a [`Resolved`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Query {
    pub channel: String,
    pub vector: Vec<f32>,
    pub vision: LocalFeatures,
    pub lidar: LocalFeatures,
    pub k: usize,
    pub candidates: usize,
    pub rerank: Rerank,
    pub modality: Modality,
    pub filter: Filter,
    pub params: RerankParams,
    pub stamp_ns: i64,
    pub seed: u64,
    /// PNG or JPEG instead of `vector` (and `vision`), for the channel's encoder.
    pub image: Vec<u8>,
    /// A LiDAR scan instead of `vector` (and `lidar`), for the channel's LiDAR encoder.
    pub cloud: super::PointCloud,
    /// Set by the engine from `cloud` (or a Localize keyframe's): the surface verified
    /// LiDAR transforms are refined against.
    pub lidar_surface: Option<std::sync::Arc<super::LidarSurface>>,
    /// Answer only once this node has applied this seq (read-your-writes across nodes).
    pub min_seq: Option<u64>,
    /// Skip the channel's ANN index: always the exact plan.
    pub exact: bool,
    /// The ANN search width for this query (0: the channel's `ef_search`).
    pub ef_search: usize,
    /// Record the verified hits as closures from `from_place` (`Engine::query_recording`).
    pub record_closures: bool,
    /// The stored place this query describes: where recorded closures start.
    pub from_place: u64,
}

impl Query {
    /// The query's settings without its data (descriptor, features, image, cloud): how a
    /// later verification of one of its hits runs, without copying the data first.
    pub fn settings(&self) -> Query {
        Query {
            channel: self.channel.clone(),
            vector: Vec::new(),
            vision: LocalFeatures::default(),
            lidar: LocalFeatures::default(),
            k: self.k,
            candidates: self.candidates,
            rerank: self.rerank,
            modality: self.modality,
            filter: self.filter.clone(),
            params: self.params,
            stamp_ns: self.stamp_ns,
            seed: self.seed,
            image: Vec::new(),
            cloud: Default::default(),
            lidar_surface: None,
            min_seq: self.min_seq,
            exact: self.exact,
            ef_search: self.ef_search,
            record_closures: false,
            from_place: 0,
        }
    }

    pub fn local(&self, modality: LocalModality) -> &LocalFeatures {
        modality.pick(&self.vision, &self.lidar)
    }
}

/// One result of a query.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Hit {
    pub place_id: u64,
    pub robot_id: String,
    pub session_id: String,
    pub stamp_ns: i64,
    pub pose: Option<Pose>,
    pub global_distance: f32,
    pub score: f32,
    pub inliers_vision: u32,
    pub inliers_lidar: u32,
    pub superfeature_matches: u32,
    /// Row-major 3×3, query pixels → place pixels.
    pub homography: Option<[f64; 9]>,
    /// Row-major 4×4, query frame → place frame.
    pub rigid_transform: Option<[f64; 16]>,
    pub is_match: bool,
    pub note: String,
    /// On a Scan Context channel: the yaw (query → place frame) of the best column shift.
    pub yaw_rad: Option<f64>,
    /// LiDAR RANSAC: the share of the candidate's keypoints on the query's surface once
    /// aligned (`verify::icp::overlap`); `None` where no transform was found.
    pub overlap: Option<f32>,
}

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Timing {
    pub retrieve_ms: f64,
    pub rerank_ms: f64,
    pub total_ms: f64,
    /// Of `total_ms`, the time spent encoding the query's image.
    pub encode_ms: f64,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct QueryResult {
    pub hits: Vec<Hit>,
    pub timing: Timing,
    /// The planner's choice and its reason, for the client and the logs.
    pub plan: String,
}
