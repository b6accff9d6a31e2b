//! Bytes on `Localize` streams per map and robot, by part, for `/metrics` and the map's
//! stats: what a robot on a thin link actually spent. Counted by the gRPC adapter as
//! encoded protobuf, on atomics it holds (no lock on a tokio worker); kept in memory
//! (counters restart with the process, as Prometheus expects).

use super::{Engine, Result};
use crate::sync::Locked;
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::Arc;

/// Robots counted per map; later ones share the `"(other robots)"` row, so a client
/// inventing robot ids cannot grow the server's memory or the metrics without bound.
const MAX_ROBOTS: usize = 10_000;
const OVERFLOW: &str = "(other robots)";

/// Bytes one robot sent and received.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct RobotBytes {
    /// Global descriptors.
    pub received_global: u64,
    /// Vision and LiDAR local features, keyframes' and uploads'.
    pub received_local: u64,
    /// The rest of each message (poses, labels, images, clouds, framing).
    pub received_other: u64,
    /// Answers and pushes to the robot.
    pub sent: u64,
}

/// One robot's live counters: [global, local, other, sent].
#[derive(Debug, Default)]
pub struct RobotCounters([AtomicU64; 4]);

impl RobotCounters {
    /// One message from the robot: bytes of global descriptors, local features, rest.
    pub fn received(&self, parts: [u64; 3]) {
        for (c, n) in self.0.iter().zip(parts) {
            c.fetch_add(n, Relaxed);
        }
    }

    /// One answer or push to the robot.
    pub fn sent(&self, bytes: u64) {
        self.0[3].fetch_add(bytes, Relaxed);
    }

    fn read(&self) -> RobotBytes {
        let v = |i: usize| self.0[i].load(Relaxed);
        RobotBytes { received_global: v(0), received_local: v(1), received_other: v(2), sent: v(3) }
    }
}

/// A map's counters by robot.
#[derive(Default)]
pub struct Traffic {
    robots: BTreeMap<String, Arc<RobotCounters>>,
}

impl Engine {
    /// `robot`'s counters on `map`, for a stream to add to as it goes.
    pub fn robot_counters(&self, map: &str, robot: &str) -> Result<Arc<RobotCounters>> {
        let live = self.map(map)?;
        let mut t = live.feature::<Traffic>().locked();
        let key = if t.robots.contains_key(robot) || t.robots.len() < MAX_ROBOTS { robot } else { OVERFLOW };
        Ok(t.robots.entry(key.to_string()).or_default().clone())
    }

    /// One map's counters by robot.
    pub fn robot_bytes(&self, map: &str) -> Result<BTreeMap<String, RobotBytes>> {
        let live = self.map(map)?;
        let t = live.feature::<Traffic>().locked();
        Ok(t.robots.iter().map(|(r, c)| (r.clone(), c.read())).collect())
    }

    /// Every map's counters, for `/metrics`: (map, robot, bytes).
    pub fn all_robot_bytes(&self) -> Vec<(String, String, RobotBytes)> {
        let mut out = Vec::new();
        for info in self.list_maps() {
            if let Ok(rows) = self.robot_bytes(&info.name) {
                out.extend(rows.into_iter().map(|(r, b)| (info.name.clone(), r, b)));
            }
        }
        out
    }
}
