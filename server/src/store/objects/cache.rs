//! The node-local cache of local features fetched from the bucket (`--feature-cache-bytes`):
//! decoded features by object range, least recently used out first, bounded in bytes.
//! Memory only: a node that restarts fetches again (the bucket is the copy that lasts).

use crate::model::LocalFeatures;
use crate::sync::Locked;
use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// One place's features as the cache holds them.
pub type Features = Arc<(LocalFeatures, LocalFeatures)>;

/// A cached range: the map incarnation, the segment and the offset in it.
pub type Key = (u64, String, u64);

struct Entry {
    features: Features,
    bytes: u64,
    tick: u64,
}

#[derive(Default)]
struct Inner {
    entries: HashMap<Key, Entry>,
    /// tick → key: the oldest use first.
    order: BTreeMap<u64, Key>,
    tick: u64,
    bytes: u64,
}

/// Bounded by `capacity` bytes of stored (encoded) features; an entry larger than the
/// whole cache is not kept. One mutex, held only for map updates (never across I/O).
pub struct FeatureCache {
    capacity: u64,
    inner: Mutex<Inner>,
    pub hits: AtomicU64,
    pub misses: AtomicU64,
}

impl FeatureCache {
    pub fn new(capacity: u64) -> Self {
        FeatureCache { capacity, inner: Mutex::default(), hits: AtomicU64::new(0), misses: AtomicU64::new(0) }
    }

    pub fn get(&self, key: &Key) -> Option<Features> {
        let mut g = self.inner.locked();
        let inner = &mut *g;
        inner.tick += 1;
        let tick = inner.tick;
        let found = inner.entries.get_mut(key).map(|e| {
            inner.order.remove(&e.tick);
            e.tick = tick;
            e.features.clone()
        });
        if found.is_some() {
            inner.order.insert(tick, key.clone());
            self.hits.fetch_add(1, Ordering::Relaxed);
        } else {
            self.misses.fetch_add(1, Ordering::Relaxed);
        }
        found
    }

    /// Keeps `features` (`bytes`: their size in the bucket), evicting the least recently used.
    pub fn put(&self, key: Key, features: Features, bytes: u64) {
        if bytes > self.capacity {
            return;
        }
        let mut g = self.inner.locked();
        let inner = &mut *g;
        inner.tick += 1;
        let tick = inner.tick;
        if let Some(old) = inner.entries.insert(key.clone(), Entry { features, bytes, tick }) {
            inner.order.remove(&old.tick);
            inner.bytes -= old.bytes;
        }
        inner.order.insert(tick, key);
        inner.bytes += bytes;
        while inner.bytes > self.capacity {
            let Some((_, oldest)) = inner.order.pop_first() else { break };
            if let Some(e) = inner.entries.remove(&oldest) {
                inner.bytes -= e.bytes;
            }
        }
    }

    /// Bytes held now.
    pub fn bytes(&self) -> u64 {
        self.inner.locked().bytes
    }

    /// Drops every entry of a map incarnation (the map was deleted).
    pub fn forget_map(&self, uid: u64) {
        let mut g = self.inner.locked();
        let inner = &mut *g;
        let gone: Vec<(Key, u64, u64)> =
            inner.entries.iter().filter(|(k, _)| k.0 == uid).map(|(k, e)| (k.clone(), e.tick, e.bytes)).collect();
        for (k, tick, bytes) in gone {
            inner.entries.remove(&k);
            inner.order.remove(&tick);
            inner.bytes -= bytes;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f(n: usize) -> Features {
        Arc::new((LocalFeatures { keypoints: vec![0.0; n], ..Default::default() }, LocalFeatures::default()))
    }

    #[test]
    fn it_stays_within_its_bytes_and_drops_the_least_recently_used() {
        let c = FeatureCache::new(100);
        let k = |i: u64| (1, "s".to_string(), i);
        c.put(k(1), f(1), 40);
        c.put(k(2), f(2), 40);
        assert!(c.get(&k(1)).is_some(), "1 is now the most recently used");
        c.put(k(3), f(3), 40);
        assert_eq!(c.bytes(), 80);
        assert!(c.get(&k(2)).is_none(), "2 was the least recently used");
        assert_eq!(c.get(&k(1)).unwrap().0.keypoints.len(), 1);
        assert_eq!(c.get(&k(3)).unwrap().0.keypoints.len(), 3);
        c.put(k(4), f(4), 101);
        assert!(c.get(&k(4)).is_none(), "larger than the whole cache: not kept");
        c.put(k(1), f(5), 60);
        assert_eq!(c.bytes(), 100, "a key put again replaces its entry");
        assert_eq!((c.hits.load(Ordering::Relaxed), c.misses.load(Ordering::Relaxed)), (3, 2));
        c.put((2, "s".into(), 1), f(1), 0);
        c.forget_map(1);
        assert_eq!(c.bytes(), 0);
        assert!(c.get(&(2, "s".into(), 1)).is_some(), "another incarnation is kept");
    }

    #[test]
    fn a_zero_byte_cache_keeps_nothing() {
        let c = FeatureCache::new(0);
        c.put((1, "s".into(), 0), f(1), 1);
        assert!(c.get(&(1, "s".into(), 0)).is_none());
        assert_eq!(c.bytes(), 0);
    }
}
