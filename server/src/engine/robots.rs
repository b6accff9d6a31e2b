//! Robots registered on a map: their token hashes live in the store, read per request.

use super::{now_ns, Engine, Error, Result};
use crate::model::Invalid;
use std::sync::LazyLock;
use tokio::sync::watch;

/// Bumped after every revocation so that open robot streams (`Watch`) re-check their
/// token at once instead of at their next event. Process-wide rather than per engine: a
/// revocation anywhere makes each open robot stream re-read its own robot record (one
/// store read); revocations are rare.
static REVOCATIONS: LazyLock<watch::Sender<u64>> = LazyLock::new(|| watch::Sender::new(0));

/// Makes every open robot stream of this process re-check its token: after a local
/// revocation, or when the follower sees a map's robots change on another node.
pub(super) fn announce_revocation() {
    REVOCATIONS.send_modify(|n| *n += 1);
}

impl Engine {
    /// Registers a robot on a map with the hash of its token's secret.
    pub fn register_robot(&self, map: &str, robot_id: &str, secret_hash: [u8; 32]) -> Result<i64> {
        let live = self.map(map)?;
        if robot_id.is_empty() || robot_id.len() > self.config.limits.max_string_len {
            return Err(
                Invalid::new("robot_id", format!("must be 1 to {} bytes", self.config.limits.max_string_len)).into()
            );
        }
        let robot = crate::store::StoredRobot { robot_id: robot_id.to_string(), secret_hash, created_ns: now_ns() };
        if !self.store.put_robot(live.at(), &robot)? {
            return Err(Error::AlreadyExists(format!(
                "robot {robot_id:?} is already registered on map {map:?}; revoke it first to issue a new token"
            )));
        }
        Ok(robot.created_ns)
    }

    /// Registered robots of a map: (robot id, registration time).
    pub fn robots(&self, map: &str) -> Result<Vec<(String, i64)>> {
        let live = self.map(map)?;
        Ok(self.store.robots(live.at())?.into_iter().map(|r| (r.robot_id, r.created_ns)).collect())
    }

    pub fn revoke_robot(&self, map: &str, robot_id: &str) -> Result<()> {
        let live = self.map(map)?;
        if !self.store.delete_robot(live.at(), robot_id)? {
            return Err(Error::NotFound(format!("robot {robot_id:?} is not registered on map {map:?}")));
        }
        announce_revocation();
        Ok(())
    }

    /// Changes after every revocation (see `REVOCATIONS`); subscribe before checking a
    /// token so that no revocation can fall between the check and the subscription.
    pub fn revocations(&self) -> watch::Receiver<u64> {
        REVOCATIONS.subscribe()
    }

    /// The stored secret hash of a registered robot.
    pub fn robot_secret_hash(&self, map: &str, robot_id: &str) -> Result<Option<[u8; 32]>> {
        let live = self.map(map)?;
        Ok(self.store.get_robot(live.at(), robot_id)?.map(|r| r.secret_hash))
    }
}
