//! From a robot's sensor messages to placedb keyframes, the one way both the bag
//! importer and the live bridge do it: the sensor's pose at the message's header
//! stamp (the robot's pose stream interpolated, times the extrinsic to the sensor's
//! frame), a new keyframe once the sensor moved or turned far enough, the payload
//! (a cloud's points, an image as PNG or JPEG) and an idempotency key that names the
//! message, so that a keyframe sent twice is stored once.

use crate::msgs;
use crate::poses::{Iso, TfTree, Track};
use crate::{cloud, image};
use placedb_proto::v1 as pb;
use sha2::{Digest, Sha256};

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub enum Sensor {
    Cloud,
    Image,
    Compressed,
}

impl Sensor {
    /// The sensor a message type is, if placedb reads it.
    pub fn of_type(msg_type: &str) -> Option<Sensor> {
        match msg_type {
            msgs::POINT_CLOUD2 => Some(Sensor::Cloud),
            msgs::IMAGE => Some(Sensor::Image),
            msgs::COMPRESSED_IMAGE => Some(Sensor::Compressed),
            _ => None,
        }
    }

    pub fn msg_type(self) -> &'static str {
        match self {
            Sensor::Cloud => msgs::POINT_CLOUD2,
            Sensor::Image => msgs::IMAGE,
            Sensor::Compressed => msgs::COMPRESSED_IMAGE,
        }
    }
}

/// What both front ends (`bag import`, `placedb-ros2`) take for keyframes and their
/// queries.
#[derive(Debug, Clone)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct KeyframeFlags {
    /// A new keyframe once the sensor moved this far (metres) since the last one...
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 1.0))]
    pub keyframe_m: f64,
    /// ... or turned this much (degrees). 0 for either keeps every message.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 15.0))]
    pub keyframe_deg: f64,
    /// Take the sensor at the robot's pose where no /tf_static joins their frames (no
    /// extrinsic applied).
    #[cfg_attr(feature = "clap", arg(long))]
    pub no_extrinsic: bool,
    /// Hits per keyframe.
    #[cfg_attr(feature = "clap", arg(long, default_value_t = 5))]
    pub k: u32,
    /// Re-ranking of each keyframe's hits: ransac, superfeatures or none (default: ransac
    /// where the map keeps local features, so verified hits become closures).
    #[cfg_attr(feature = "clap", arg(long))]
    pub rerank: Option<String>,
    /// Same-place threshold of the re-ranking (default: the map's).
    #[cfg_attr(feature = "clap", arg(long))]
    pub threshold: Option<f32>,
}

/// The query every keyframe of a session carries, once the map is seen to have the
/// encoders `sensor` needs; the error names what to change.
pub fn session_query(
    map: &str,
    schema: &pb::MapSchema,
    sensor: Sensor,
    topic: &str,
    f: &KeyframeFlags,
) -> Result<pb::QueryRequest, String> {
    match sensor {
        Sensor::Cloud if schema.lidar_encoders.is_empty() => {
            return Err(format!("map {map:?} has no LiDAR encoder to turn {topic}'s clouds into descriptors (map create --scan-context NAME)"));
        }
        Sensor::Image | Sensor::Compressed if schema.encoders.is_empty() => {
            return Err(format!(
                "map {map:?} has no image encoder to turn {topic}'s images into descriptors (see docs/encoders.md)"
            ));
        }
        _ => {}
    }
    let rerank = match f.rerank.as_deref() {
        Some("ransac") => pb::Rerank::Ransac,
        Some("superfeatures") => pb::Rerank::Superfeatures,
        Some("none") => pb::Rerank::None,
        Some(other) => return Err(format!("--rerank {other}: give ransac, superfeatures or none")),
        None => {
            let local = |l: &Option<pb::LocalSchema>| l.as_ref().is_some_and(|l| l.descriptor_dim > 0);
            let featured = match sensor {
                Sensor::Cloud => local(&schema.lidar) || schema.lidar_encoders.iter().any(|e| e.local_features),
                _ => local(&schema.vision),
            };
            if featured {
                pb::Rerank::Ransac
            } else {
                pb::Rerank::None
            }
        }
    };
    Ok(pb::QueryRequest {
        map: map.to_string(),
        k: f.k,
        rerank: rerank as i32,
        threshold: f.threshold,
        ..Default::default()
    })
}

/// A robot's pose over time: `child` (its body) in `parent` (its odometry frame), and
/// the TF tree for the extrinsic from the body to each sensor's frame.
#[derive(Default, Debug, Clone)]
pub struct Poses {
    pub parent: String,
    pub child: String,
    pub track: Track,
    pub tf: TfTree,
}

impl Poses {
    /// The sensor's pose in `parent` at `stamp`: the robot's pose then times the
    /// extrinsic to `sensor_frame`. `Ok(None)` outside the pose stream's span; an error
    /// a person can act on where no fixed transform joins the two frames.
    pub fn sensor_at(&self, stamp: i64, sensor_frame: &str, no_extrinsic: bool) -> Result<Option<Iso>, String> {
        let Some(body) = self.track.at(stamp) else { return Ok(None) };
        if no_extrinsic || sensor_frame.is_empty() || self.child.is_empty() || sensor_frame == self.child {
            return Ok(Some(body));
        }
        match self.tf.lookup(&self.child, sensor_frame, stamp) {
            Ok(Some(ext)) => Ok(Some(body.then(&ext))),
            Ok(None) => Ok(None),
            Err(e) => Err(format!(
                "the sensor's frame {sensor_frame:?} is not the pose's {:?} and no /tf_static joins them ({e}); publish or record /tf_static, or pass --no-extrinsic to take the sensor at the robot's pose",
                self.child
            )),
        }
    }
}

/// Keyframes by travel: the first pose, then each one that moved `min_m` metres or
/// turned `min_deg` degrees from the last keyframe (0 for either: every message).
#[derive(Debug, Clone)]
pub struct Selector {
    min_m: f64,
    min_rad: f64,
    last: Option<Iso>,
}

impl Selector {
    pub fn new(min_m: f64, min_deg: f64) -> Selector {
        Selector { min_m: min_m.max(0.0), min_rad: min_deg.max(0.0).to_radians(), last: None }
    }

    /// Whether a message at `pose` makes a keyframe.
    pub fn wants(&self, pose: &Iso) -> bool {
        let Some(last) = self.last else { return true };
        let (d, angle) = last.travel_to(pose);
        // A turn of exactly the threshold counts, whatever the rounding of acos.
        d >= self.min_m - 1e-9 || angle >= self.min_rad - 1e-9
    }

    /// A keyframe was made at `pose`: the next is measured from here.
    pub fn took(&mut self, pose: Iso) {
        self.last = Some(pose);
    }
}

/// What a keyframe carries for the map's encoders.
#[derive(Debug, Clone, PartialEq)]
pub enum Payload {
    Cloud { points: Vec<f32>, intensity: Vec<f32> },
    Image(Vec<u8>),
}

/// A sensor message's payload (its header is read once, by the caller, to pose it).
pub fn payload(sensor: Sensor, data: &[u8]) -> Result<Payload, String> {
    let cdr = |e: crate::cdr::CdrError| e.0;
    match sensor {
        Sensor::Cloud => {
            let pc = msgs::point_cloud2(data).map_err(cdr)?;
            let (points, intensity) = cloud::points(&pc)?;
            if points.is_empty() {
                return Err("the cloud has no finite point".into());
            }
            Ok(Payload::Cloud { points, intensity })
        }
        Sensor::Image => Ok(Payload::Image(image::raw(&msgs::image(data).map_err(cdr)?)?)),
        Sensor::Compressed => Ok(Payload::Image(image::compressed(&msgs::compressed_image(data).map_err(cdr)?)?)),
    }
}

/// The place of a keyframe: the robot's, stamped with the sensor message's header
/// stamp, posed in the odometry frame `frame`.
pub fn place(robot: &str, session: &str, stamp_ns: i64, pose: &Iso, frame: &str, payload: Payload) -> pb::Place {
    let mut p = pb::Place {
        robot_id: robot.to_string(),
        session_id: session.to_string(),
        stamp_ns,
        pose: Some(pb::Pose {
            x: pose.t[0],
            y: pose.t[1],
            z: pose.t[2],
            qw: pose.q[0],
            qx: pose.q[1],
            qy: pose.q[2],
            qz: pose.q[3],
            frame: frame.to_string(),
        }),
        ..Default::default()
    };
    match payload {
        Payload::Cloud { points, intensity } => p.cloud = Some(pb::PointCloud { points, intensity }),
        Payload::Image(bytes) => p.image = bytes,
    }
    p
}

/// The idempotency key of one message: the same message of the same robot's session
/// always gets the same key, whether it comes from a bag (at any path) or live.
pub fn key(robot: &str, session: &str, topic: &str, stamp_ns: i64, data: &[u8]) -> String {
    let mut h = Sha256::new();
    for part in [robot.as_bytes(), session.as_bytes(), topic.as_bytes()] {
        h.update((part.len() as u64).to_le_bytes());
        h.update(part);
    }
    h.update(stamp_ns.to_le_bytes());
    h.update(Sha256::digest(data));
    let hex: String = h.finalize()[..24].iter().map(|b| format!("{b:02x}")).collect();
    format!("ros1-{hex}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(x: f64, yaw_deg: f64) -> Iso {
        let h = yaw_deg.to_radians() / 2.0;
        Iso::new([x, 0.0, 0.0], [h.cos(), 0.0, 0.0, h.sin()])
    }

    #[test]
    fn keyframes_come_by_distance_or_turn_from_the_last_one() {
        let mut s = Selector::new(1.0, 15.0);
        let mut kept = Vec::new();
        let path = [(0.0, 0.0), (0.4, 0.0), (0.9, 0.0), (1.0, 0.0), (1.5, 10.0), (1.6, 16.0), (1.7, 16.0)];
        for (i, (x, yaw)) in path.iter().enumerate() {
            let p = at(*x, *yaw);
            if s.wants(&p) {
                s.took(p);
                kept.push(i);
            }
        }
        assert_eq!(kept, vec![0, 3, 5]);
        let mut every = Selector::new(0.0, 15.0);
        every.took(at(0.0, 0.0));
        assert!(every.wants(&at(0.0, 0.0)), "0 m keeps every message");
    }

    #[test]
    fn a_key_names_the_message_and_its_robot() {
        let k = key("a", "s", "/points", 5, b"abc");
        assert_eq!(k, key("a", "s", "/points", 5, b"abc"));
        assert!(k.len() <= 128 && k.starts_with("ros1-"));
        for other in [
            key("b", "s", "/points", 5, b"abc"),
            key("a", "s", "/points", 6, b"abc"),
            key("a", "s", "/points", 5, b"abd"),
            key("as", "", "/points", 5, b"abc"),
        ] {
            assert_ne!(k, other);
        }
    }
}
