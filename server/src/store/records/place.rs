//! On-disk records of places and the change log (prost-encoded; the same rule as
//! `records.rs`: add fields, never renumber): a place's metadata and global vectors, its
//! local features under a key of their own, log entries and robot records.

use super::super::{Event, StoredRobot};
use crate::model::{EventKind, LocalAt, LocalFeatures, Place, Pose};
use std::collections::BTreeMap;

#[derive(Clone, PartialEq, prost::Message)]
pub struct PoseRecord {
    #[prost(double, tag = "1")]
    pub x: f64,
    #[prost(double, tag = "2")]
    pub y: f64,
    #[prost(double, tag = "3")]
    pub z: f64,
    #[prost(double, tag = "4")]
    pub qw: f64,
    #[prost(double, tag = "5")]
    pub qx: f64,
    #[prost(double, tag = "6")]
    pub qy: f64,
    #[prost(double, tag = "7")]
    pub qz: f64,
    #[prost(string, tag = "8")]
    pub frame: String,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct VectorRecord {
    #[prost(float, repeated, tag = "1")]
    pub values: Vec<f32>,
}

/// Everything about a place except its local features (kept under a separate key, so
/// start-up and filters never read them).
#[derive(Clone, PartialEq, prost::Message)]
pub struct PlaceRecord {
    #[prost(uint64, tag = "1")]
    pub id: u64,
    #[prost(string, tag = "2")]
    pub robot_id: String,
    #[prost(string, tag = "3")]
    pub session_id: String,
    #[prost(int64, tag = "4")]
    pub stamp_ns: i64,
    #[prost(message, optional, tag = "5")]
    pub pose: Option<PoseRecord>,
    #[prost(btree_map = "string, message", tag = "6")]
    pub globals: BTreeMap<String, VectorRecord>,
    #[prost(btree_map = "string, string", tag = "7")]
    pub labels: BTreeMap<String, String>,
    #[prost(uint64, tag = "8")]
    pub seq: u64,
    #[prost(bool, tag = "9")]
    pub locals_deferred: bool,
    /// Local features in object storage (`--objects`): the segment and byte range.
    #[prost(message, optional, tag = "10")]
    pub local_at: Option<LocalAtRecord>,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct LocalAtRecord {
    #[prost(string, tag = "1")]
    pub segment: String,
    #[prost(uint64, tag = "2")]
    pub offset: u64,
    #[prost(uint32, tag = "3")]
    pub len: u32,
}

/// Each field is a packed little-endian f32 array. On the wire a packed `repeated
/// float` and a `bytes` field are the same thing (tag, length, the raw floats), so
/// these were `repeated float` until the re-ranking budget showed prost decoding them
/// one element at a time; as bytes they are copied in bulk. Old data reads unchanged
/// (test `features_read_the_same_as_the_old_repeated_float_layout`).
#[derive(Clone, PartialEq, prost::Message)]
pub struct FeaturesRecord {
    #[prost(bytes = "vec", tag = "1")]
    pub keypoints: Vec<u8>,
    #[prost(bytes = "vec", tag = "2")]
    pub descriptors: Vec<u8>,
    #[prost(bytes = "vec", tag = "3")]
    pub scores: Vec<u8>,
    #[prost(bytes = "vec", tag = "4")]
    pub superfeatures: Vec<u8>,
}

fn to_le_bytes(v: &[f32]) -> Vec<u8> {
    // Sized up front: `flat_map(..).collect()` grew the vector as it went (perf, ingest).
    let mut out = Vec::with_capacity(4 * v.len());
    v.iter().for_each(|x| out.extend_from_slice(&x.to_le_bytes()));
    out
}

/// The floats of a stored array; a length that is not a whole number of floats means
/// a corrupt record.
fn from_le_bytes(b: &[u8]) -> Result<Vec<f32>, String> {
    if !b.len().is_multiple_of(4) {
        return Err(format!("a float array of {} bytes, not a multiple of 4", b.len()));
    }
    Ok(b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct LocalRecord {
    #[prost(message, optional, tag = "1")]
    pub vision: Option<FeaturesRecord>,
    #[prost(message, optional, tag = "2")]
    pub lidar: Option<FeaturesRecord>,
}

/// One entry of the per-map change log.
#[derive(Clone, PartialEq, prost::Message)]
pub struct EventRecord {
    /// 1 added, 2 deleted.
    #[prost(uint32, tag = "1")]
    pub kind: u32,
    #[prost(uint64, tag = "2")]
    pub place_id: u64,
    #[prost(string, tag = "3")]
    pub robot_id: String,
    /// Server time of the change (0 in logs written before retention existed).
    #[prost(int64, tag = "4")]
    pub time_ns: i64,
    /// Kind 3: the closure as of this change.
    #[prost(message, optional, tag = "5")]
    pub closure: Option<crate::store::closure_records::ClosureRecord>,
}

pub(super) fn features_record(f: &LocalFeatures) -> Option<FeaturesRecord> {
    (!f.is_empty()).then(|| FeaturesRecord {
        keypoints: to_le_bytes(&f.keypoints),
        descriptors: to_le_bytes(&f.descriptors),
        scores: to_le_bytes(&f.scores),
        superfeatures: to_le_bytes(&f.superfeatures),
    })
}

pub(super) fn features(r: Option<FeaturesRecord>) -> Result<LocalFeatures, String> {
    let r = r.unwrap_or_default();
    Ok(LocalFeatures {
        keypoints: from_le_bytes(&r.keypoints)?,
        descriptors: from_le_bytes(&r.descriptors)?,
        scores: from_le_bytes(&r.scores)?,
        superfeatures: from_le_bytes(&r.superfeatures)?,
    })
}

impl PlaceRecord {
    pub fn from_place(p: &Place) -> Self {
        PlaceRecord {
            id: p.id,
            robot_id: p.robot_id.clone(),
            session_id: p.session_id.clone(),
            stamp_ns: p.stamp_ns,
            pose: p.pose.as_ref().map(|q| PoseRecord {
                x: q.x,
                y: q.y,
                z: q.z,
                qw: q.qw,
                qx: q.qx,
                qy: q.qy,
                qz: q.qz,
                frame: q.frame.clone(),
            }),
            globals: p.globals.iter().map(|(k, v)| (k.clone(), VectorRecord { values: v.clone() })).collect(),
            labels: p.labels.clone(),
            seq: p.seq,
            locals_deferred: p.locals_deferred,
            local_at: p.local_at.as_ref().map(|a| LocalAtRecord {
                segment: a.segment.clone(),
                offset: a.offset,
                len: a.len,
            }),
        }
    }

    /// The place without local features (see `LocalRecord::fill`).
    pub fn into_place(self) -> Place {
        Place {
            id: self.id,
            robot_id: self.robot_id,
            session_id: self.session_id,
            stamp_ns: self.stamp_ns,
            pose: self.pose.map(|q| Pose {
                x: q.x,
                y: q.y,
                z: q.z,
                qw: q.qw,
                qx: q.qx,
                qy: q.qy,
                qz: q.qz,
                frame: q.frame,
            }),
            globals: self.globals.into_iter().map(|(k, v)| (k, v.values)).collect(),
            vision: LocalFeatures::default(),
            lidar: LocalFeatures::default(),
            labels: self.labels,
            seq: self.seq,
            image: Vec::new(),
            cloud: Default::default(),
            locals_deferred: self.locals_deferred,
            local_at: self.local_at.map(|a| LocalAt { segment: a.segment, offset: a.offset, len: a.len }),
        }
    }
}

impl LocalRecord {
    /// `None` when the place has no local features at all (nothing is written then).
    pub fn from_place(p: &Place) -> Option<Self> {
        let r = LocalRecord { vision: features_record(&p.vision), lidar: features_record(&p.lidar) };
        (r.vision.is_some() || r.lidar.is_some()).then_some(r)
    }

    /// Puts the local features into `p`; `Err` names what is corrupt.
    pub fn fill(self, p: &mut Place) -> Result<(), String> {
        p.vision = features(self.vision)?;
        p.lidar = features(self.lidar)?;
        Ok(())
    }
}

impl EventRecord {
    pub fn kind(&self) -> Option<EventKind> {
        match self.kind {
            1 => Some(EventKind::Added),
            2 => Some(EventKind::Deleted),
            3 => Some(EventKind::Closure),
            _ => None,
        }
    }
    pub fn new(e: &Event) -> Self {
        let kind = match e.kind {
            EventKind::Added => 1,
            EventKind::Deleted => 2,
            EventKind::Closure => 3,
        };
        let closure = e.closure.as_deref().map(crate::store::closure_records::ClosureRecord::of);
        EventRecord { kind, place_id: e.place_id, robot_id: e.robot_id.clone(), time_ns: e.time_ns, closure }
    }

    /// The event at `seq`; `Err` says what is corrupt.
    pub fn into_event(self, seq: u64) -> Result<Event, String> {
        let kind = self.kind().ok_or_else(|| format!("unknown event kind {}", self.kind))?;
        let closure = match (kind, self.closure) {
            (EventKind::Closure, Some(c)) => Some(Box::new(c.closure()?)),
            (EventKind::Closure, None) => return Err("closure event without its closure".into()),
            _ => None,
        };
        Ok(Event { seq, kind, place_id: self.place_id, robot_id: self.robot_id, time_ns: self.time_ns, closure })
    }
}

/// A registered robot of a map: the hash of its token's secret, never the token.
#[derive(Clone, PartialEq, prost::Message)]
pub struct RobotRecord {
    #[prost(string, tag = "1")]
    pub robot_id: String,
    #[prost(bytes = "vec", tag = "2")]
    pub secret_hash: Vec<u8>,
    #[prost(int64, tag = "3")]
    pub created_ns: i64,
}

impl RobotRecord {
    pub fn new(r: &StoredRobot) -> Self {
        RobotRecord { robot_id: r.robot_id.clone(), secret_hash: r.secret_hash.to_vec(), created_ns: r.created_ns }
    }

    /// The robot as the engine sees it; `Err` says what is corrupt.
    pub fn into_stored(self) -> Result<StoredRobot, String> {
        let secret_hash = self.secret_hash.as_slice().try_into().map_err(|_| "robot secret hash is not 32 bytes")?;
        Ok(StoredRobot { robot_id: self.robot_id, secret_hash, created_ns: self.created_ns })
    }
}
