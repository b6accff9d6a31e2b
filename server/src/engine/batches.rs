//! Idempotent batches: an AddPlaces sent with `idempotency_key` is stored with its key,
//! so a retry after an "outcome unknown" answer (INTERNAL, UNAVAILABLE, a lost
//! connection) gets the first answer back instead of storing the batch twice.
//!
//! The key is written in the batch's own store transaction and looked up under the
//! map's writer lock, so a retry racing its original sees it once the original has
//! staged. On a shared store another node's key is found after the `Conflict` catch-up
//! that its write forces on this node. A digest of the batch as sent tells a true retry
//! from another batch reusing the key.

use super::live::LiveMap;
use super::{now_ns, Engine, Result};
use crate::model::{Invalid, LocalFeatures, Place};
use crate::store::BatchKey;
use sha2::{Digest, Sha256};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Longest key accepted, in bytes.
pub const MAX_KEY_BYTES: usize = 128;
/// Keys kept per map at least (the newest), whatever their age...
pub const KEEP_KEYS: usize = 100_000;
/// ... and every key younger than this, however many.
pub const KEEP_AGE_NS: i64 = 24 * 3600 * 1_000_000_000;

/// Checks a key as the client sent it: `None` for an absent (empty) one.
pub fn check_key(key: &str) -> std::result::Result<Option<&str>, Invalid> {
    if key.is_empty() {
        return Ok(None);
    }
    if key.chars().any(char::is_control) {
        return Err(Invalid::new("idempotency_key", "holds a control character; use printable text"));
    }
    if key.len() > MAX_KEY_BYTES {
        return Err(Invalid::new("idempotency_key", format!("is {} bytes, the limit is {MAX_KEY_BYTES}", key.len())));
    }
    Ok(Some(key))
}

/// SHA-256 over every field of the batch as sent (before ids, stamps or encoders are
/// filled in), each length-prefixed so that no two batches share an encoding.
pub fn digest(places: &[Place]) -> [u8; 32] {
    let mut h = Sha256::new();
    let bytes = |h: &mut Sha256, b: &[u8]| {
        h.update((b.len() as u64).to_le_bytes());
        h.update(b);
    };
    let floats = |h: &mut Sha256, v: &[f32]| {
        let raw: Vec<u8> = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        bytes(h, &raw);
    };
    let locals = |h: &mut Sha256, l: &LocalFeatures| {
        for part in [&l.keypoints, &l.descriptors, &l.scores, &l.superfeatures] {
            floats(h, part);
        }
    };
    h.update((places.len() as u64).to_le_bytes());
    for p in places {
        h.update(p.id.to_le_bytes());
        bytes(&mut h, p.robot_id.as_bytes());
        bytes(&mut h, p.session_id.as_bytes());
        h.update(p.stamp_ns.to_le_bytes());
        match &p.pose {
            None => h.update([0]),
            Some(pose) => {
                h.update([1]);
                for x in [pose.x, pose.y, pose.z, pose.qw, pose.qx, pose.qy, pose.qz] {
                    h.update(x.to_le_bytes());
                }
                bytes(&mut h, pose.frame.as_bytes());
            }
        }
        h.update((p.globals.len() as u64).to_le_bytes());
        for (name, v) in &p.globals {
            bytes(&mut h, name.as_bytes());
            floats(&mut h, v);
        }
        locals(&mut h, &p.vision);
        locals(&mut h, &p.lidar);
        h.update((p.labels.len() as u64).to_le_bytes());
        for (k, v) in &p.labels {
            bytes(&mut h, k.as_bytes());
            bytes(&mut h, v.as_bytes());
        }
        bytes(&mut h, &p.image);
    }
    // Clouds after every place, so a batch without any hashes as it always did (keys
    // stored before clouds existed still match their retries).
    for (i, p) in places.iter().enumerate().filter(|(_, p)| !p.cloud.is_empty()) {
        h.update((i as u64).to_le_bytes());
        floats(&mut h, &p.cloud.points);
        floats(&mut h, &p.cloud.intensity);
    }
    h.finalize().into()
}

/// What an acknowledged `AddPlaces` returns.
#[derive(Clone, Debug, PartialEq)]
pub struct Added {
    /// The places' ids, in request order.
    pub ids: Vec<u64>,
    /// The map's last seq after the batch.
    pub last_seq: u64,
}

impl Engine {
    /// Whether this node has a batch stored under `key` on `map` (an empty key: never).
    /// Lets a Localize keyframe that carries a key skip its query when it is a replay
    /// (a bag imported again); the add that follows still replays through
    /// [`Engine::add_places_keyed`], which checks that the batch is the same.
    pub fn batch_stored(&self, map: &str, key: &str) -> Result<bool> {
        let Some(key) = check_key(key)? else { return Ok(false) };
        let live = self.map(map)?;
        let _writer = live.lock_writer();
        Ok(self.store.batch(live.at(), key)?.is_some())
    }

    /// Drops each map's batch keys past retention ([`KEEP_KEYS`], [`KEEP_AGE_NS`]); run
    /// periodically by the server.
    pub fn trim_batch_keys(&self) {
        let cutoff = now_ns().saturating_sub(KEEP_AGE_NS);
        for live in self.live_maps() {
            match self.store.trim_batches(live.at(), cutoff, KEEP_KEYS) {
                Ok(0) => {}
                Ok(n) => tracing::debug!(map = live.name, dropped = n, "idempotency keys past retention dropped"),
                Err(e) => tracing::warn!(map = live.name, error = %e, "idempotency key retention failed; will retry"),
            }
        }
    }

    /// The answer the batch stored under a key gave (`found`), once it is as durable,
    /// indexed and applied here as an answer to the original would be: synced (the
    /// original's sync may be the failure the client retries after), its places out of
    /// `reserved`, and on a shared store this node caught up to it. Refused if the key
    /// came with another batch. Called with no engine lock held.
    pub(super) fn replay_batch(&self, live: &Arc<LiveMap>, found: BatchKey, digest: &[u8; 32]) -> Result<Added> {
        if found.digest != *digest {
            return Err(super::Error::FailedPrecondition(format!(
                "idempotency_key {:?} was used for a different batch on map {:?}; use a fresh key per batch",
                found.key, live.name
            )));
        }
        self.store.sync().map_err(super::Error::outcome_unknown)?;
        if self.store.shared().is_some() {
            self.wait_applied(live, found.last_seq, None)?;
        }
        // The original indexes its places right after its own sync: wait for that (a
        // bound on a stuck original, not a timing).
        let deadline = Instant::now() + INDEX_WAIT;
        loop {
            let indexed = !found.ids.iter().any(|id| live.read().reserved.contains_key(id));
            if indexed {
                let mut st = live.write();
                if st.last_seq >= found.last_seq {
                    // Durable: the sync above covers every stage before it.
                    st.raise_durable(found.last_seq);
                }
                drop(st);
                live.note_applied();
                break;
            }
            if Instant::now() >= deadline {
                return Err(super::Error::outcome_unknown(crate::store::StoreError::Unavailable(
                    "the batch under this key is still being written".into(),
                )));
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        Ok(Added { ids: found.ids, last_seq: found.last_seq })
    }
}

/// Longest a retry waits for its original to index the batch.
const INDEX_WAIT: Duration = Duration::from_secs(30);

#[cfg(test)]
mod tests {
    use super::*;

    fn place(robot: &str, v: f32) -> Place {
        Place { robot_id: robot.into(), globals: [("g".to_string(), vec![v, 0.0])].into(), ..Place::default() }
    }

    #[test]
    fn the_digest_tells_batches_apart_and_repeats_for_the_same_one() {
        let a = vec![place("r", 1.0), place("r", 2.0)];
        assert_eq!(digest(&a), digest(&a.clone()));
        assert_ne!(digest(&a), digest(&[place("r", 1.0), place("r", 2.5)]));
        assert_ne!(digest(&a), digest(&[place("r", 2.0), place("r", 1.0)]), "order counts");
        // Length prefixes: moving a byte between adjacent strings changes the digest.
        let mut b = place("ab", 1.0);
        b.session_id = "c".into();
        let mut c = place("a", 1.0);
        c.session_id = "bc".into();
        assert_ne!(digest(&[b]), digest(&[c]));
        // A cloud counts; a batch without one hashes as before clouds existed.
        let mut d = place("r", 1.0);
        d.cloud.points = vec![1.0, 2.0, 3.0];
        assert_ne!(digest(&[d.clone()]), digest(&[place("r", 1.0)]));
        d.cloud.points[2] = 3.5;
        assert_ne!(
            digest(&[d.clone()]),
            digest(&[{
                let mut e = d.clone();
                e.cloud.points[2] = 3.0;
                e
            }])
        );
    }

    #[test]
    fn keys_are_optional_and_bounded() {
        assert_eq!(check_key("").unwrap(), None);
        assert_eq!(check_key("k1").unwrap(), Some("k1"));
        assert!(check_key(&"x".repeat(MAX_KEY_BYTES)).is_ok());
        let e = check_key(&"x".repeat(MAX_KEY_BYTES + 1)).unwrap_err();
        assert!(e.to_string().contains("idempotency_key"), "{e}");
        // PostgreSQL's TEXT cannot hold NUL: refused alike on every backend.
        assert!(check_key("a\u{0}b").is_err());
    }
}
