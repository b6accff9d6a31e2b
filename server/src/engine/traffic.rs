//! Bytes on `Localize` streams per map and robot, by part, for `/metrics` and the map's
//! stats: what a robot on a thin link actually spent. Counted by the gRPC adapter as
//! encoded protobuf; kept in memory (counters restart with the process, as Prometheus
//! expects).

use super::{Engine, Result};
use std::collections::BTreeMap;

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

/// A map's counters by robot.
#[derive(Default)]
pub struct Traffic {
    robots: BTreeMap<String, RobotBytes>,
}

impl Traffic {
    fn row(&mut self, robot: &str) -> &mut RobotBytes {
        let key = if self.robots.contains_key(robot) || self.robots.len() < MAX_ROBOTS { robot } else { OVERFLOW };
        self.robots.entry(key.to_string()).or_default()
    }
}

impl Engine {
    /// Counts one message from `robot`: bytes of global descriptors, local features, rest.
    pub fn count_received(&self, map: &str, robot: &str, parts: [u64; 3]) {
        if let Ok(live) = self.map(map) {
            let mut t = live.traffic.lock().unwrap_or_else(|e| e.into_inner());
            let row = t.row(robot);
            row.received_global += parts[0];
            row.received_local += parts[1];
            row.received_other += parts[2];
        }
    }

    /// Counts one answer or push to `robot`.
    pub fn count_sent(&self, map: &str, robot: &str, bytes: u64) {
        if let Ok(live) = self.map(map) {
            live.traffic.lock().unwrap_or_else(|e| e.into_inner()).row(robot).sent += bytes;
        }
    }

    /// One map's counters by robot.
    pub fn robot_bytes(&self, map: &str) -> Result<BTreeMap<String, RobotBytes>> {
        let live = self.map(map)?;
        let t = live.traffic.lock().unwrap_or_else(|e| e.into_inner());
        Ok(t.robots.clone())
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
