//! Local features in S3-compatible object storage (`--objects s3://BUCKET/PREFIX`): a
//! [`Store`] that wraps the catalog store (redb on one node, PostgreSQL for several) and
//! moves the bulk of every place — its local features, ~98 % of its bytes — into
//! immutable segment objects, one per batch. The catalog keeps each place's
//! `(segment, offset, len)` (`Place::local_at`), so a candidate's features are one ranged
//! GET, read through a bounded node-local cache. docs/scale.md has the byte budget.
//!
//! Order, and what a crash leaves (the issue-35 rules):
//! - A batch's segment is put, and confirmed by the bucket, before the catalog commit
//!   that references it ([`Store::offload`] runs before the writer lock; `stage` offloads
//!   whatever still carries features inline). A crash between the two leaves an object no
//!   committed place references: an orphan.
//! - Housekeeping ([`Store::collect_garbage`]) deletes a segment only when no committed
//!   place references it, no batch of this node is about to commit it, and it is older
//!   than the grace period; `stage` refuses to commit a segment put more than half the
//!   grace ago, so an old orphan never gains a reference (clocks agreeing within that).
//!   Deleted places and maps free their segments the same way.
//! - Every place this store returns has `local_at` cleared: the reference is the store's
//!   own, and a place read back and stored again carries its features inline.
//!
//! Locks: `pending` and the cache's mutex are leaves, held for map updates only, never
//! across a network call or a call into the inner store.

mod bucket;
mod cache;
mod segment;

use super::contract::*;
use super::records::LocalRecord;
use crate::model::{LocalAt, Place};
use crate::sync::Locked;
use bucket::Bucket;
use cache::{FeatureCache, Features};
use prost::Message;
use rayon::prelude::*;
use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

pub use bucket::parse_url;

/// `--objects` and its companions.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectsConfig {
    /// `s3://BUCKET/PREFIX`.
    pub url: String,
    /// An S3-compatible endpoint (MinIO, moto, R2…); `None`: AWS, by `AWS_REGION`.
    pub endpoint: Option<String>,
    /// The node-local cache of fetched features, bytes.
    pub cache_bytes: u64,
    /// How old an unreferenced segment must be before housekeeping deletes it.
    pub grace: Duration,
}

pub struct ObjectsStore {
    inner: Box<dyn Store>,
    bucket: Bucket,
    cache: FeatureCache,
    /// Segments put by this node whose batch has not committed yet, with the put's time.
    pending: Mutex<HashMap<String, Instant>>,
    /// Maps being imported (uid → name): `maps()` does not list them, but their places
    /// reference segments all the same.
    importing: Mutex<HashMap<u64, String>>,
    grace: Duration,
}

impl ObjectsStore {
    pub fn open(inner: Box<dyn Store>, c: &ObjectsConfig) -> Result<ObjectsStore> {
        let bucket = Bucket::open(&c.url, c.endpoint.as_deref())?;
        Ok(ObjectsStore::with_bucket(inner, bucket, c))
    }

    fn with_bucket(inner: Box<dyn Store>, bucket: Bucket, c: &ObjectsConfig) -> ObjectsStore {
        ObjectsStore {
            inner,
            bucket,
            cache: FeatureCache::new(c.cache_bytes),
            pending: Mutex::default(),
            importing: Mutex::default(),
            grace: c.grace,
        }
    }

    /// Puts one segment with the features of `places` that carry any, and leaves each of
    /// them with its `local_at` instead.
    fn put_segment(&self, map: MapRef<'_>, places: &mut [Place]) -> Result<()> {
        let with: Vec<usize> = (0..places.len()).filter(|&i| !inline_empty(&places[i])).collect();
        if with.is_empty() {
            return Ok(());
        }
        let records: Vec<Vec<u8>> = with
            .iter()
            .map(|&i| LocalRecord::from_place(&places[i]).map(|r| r.encode_to_vec()).unwrap_or_default())
            .collect();
        let (body, ranges) = segment::pack(&records);
        let name = segment::new_segment_name();
        // Pending before the put: housekeeping on this node never races it.
        self.pending.locked().insert(name.clone(), Instant::now());
        if let Err(e) = self.bucket.put_new(&segment::object_name(&self.bucket.prefix, map.uid, &name), body) {
            self.pending.locked().remove(&name);
            return Err(e);
        }
        for (&i, (offset, len)) in with.iter().zip(ranges) {
            let p = &mut places[i];
            p.local_at = Some(LocalAt { segment: name.clone(), offset, len });
            p.vision = Default::default();
            p.lidar = Default::default();
        }
        Ok(())
    }

    /// The features at each of `at` (in order), from the cache or fetched concurrently.
    fn features(&self, map: MapRef<'_>, at: &[&LocalAt]) -> Result<Vec<Result<Features>>> {
        let key = |a: &LocalAt| (map.uid, a.segment.clone(), a.offset);
        let mut out: Vec<Option<Result<Features>>> = at.iter().map(|a| self.cache.get(&key(a)).map(Ok)).collect();
        let missing: Vec<usize> = (0..at.len()).filter(|&i| out[i].is_none()).collect();
        if missing.is_empty() {
            return Ok(out.into_iter().flatten().collect());
        }
        let requests = missing
            .iter()
            .map(|&i| {
                let a = at[i];
                (segment::object_name(&self.bucket.prefix, map.uid, &a.segment), a.offset..a.offset + a.len as u64)
            })
            .collect();
        let got = self.bucket.get_ranges(requests)?;
        let decoded: Vec<Result<Features>> = got
            .into_par_iter()
            .zip(missing.par_iter())
            .map(|(bytes, &i)| {
                let a = at[i];
                let bytes = bytes.map_err(|e| in_map(e, map))?;
                let corrupt = |reason: String| StoreError::Corrupt {
                    map: map.name.to_string(),
                    key: format!("segment {} at {}+{}", a.segment, a.offset, a.len),
                    reason,
                };
                if bytes.len() != a.len as usize {
                    return Err(corrupt(format!("the bucket returned {} bytes", bytes.len())));
                }
                let rec = LocalRecord::decode(bytes.as_ref()).map_err(|e| corrupt(e.to_string()))?;
                let mut p = Place::default();
                rec.fill(&mut p).map_err(corrupt)?;
                let f: Features = Arc::new((p.vision, p.lidar));
                self.cache.put(key(a), f.clone(), a.len as u64);
                Ok(f)
            })
            .collect();
        for (r, &i) in decoded.into_iter().zip(&missing) {
            out[i] = Some(r);
        }
        Ok(out.into_iter().flatten().collect())
    }

    /// Fills the features of the places that keep them in the bucket; clears every
    /// `local_at`.
    fn fill(&self, map: MapRef<'_>, places: &mut [Result<Option<Place>>], with_local: bool) -> Result<()> {
        if with_local {
            let at: Vec<(usize, LocalAt)> = places
                .iter()
                .enumerate()
                .filter_map(|(i, p)| match p {
                    Ok(Some(p)) => p.local_at.clone().map(|a| (i, a)),
                    _ => None,
                })
                .collect();
            let refs: Vec<&LocalAt> = at.iter().map(|(_, a)| a).collect();
            for ((i, _), f) in at.iter().zip(self.features(map, &refs)?) {
                match f {
                    Ok(f) => {
                        if let Ok(Some(p)) = &mut places[*i] {
                            (p.vision, p.lidar) = (f.0.clone(), f.1.clone());
                        }
                    }
                    Err(e) => places[*i] = Err(e),
                }
            }
        }
        for p in places.iter_mut().flatten().flatten() {
            p.local_at = None;
        }
        Ok(())
    }

    /// Refuses a commit that references a segment this node did not put within half the
    /// grace period: housekeeping may already have judged it an orphan. A grace of 0
    /// (one node, tests) protects only this node's pending batches, and refuses nothing.
    fn check_fresh(&self, adds: &[Place]) -> Result<()> {
        if self.grace.is_zero() {
            return Ok(());
        }
        let pending = self.pending.locked();
        for p in adds {
            let Some(a) = &p.local_at else { continue };
            let fresh = pending.get(&a.segment).is_some_and(|t| t.elapsed() < self.grace / 2);
            if !fresh {
                return Err(StoreError::Unavailable(format!(
                    "object storage {}: segment {} of place {} was put too long ago to commit safely; send the batch again",
                    self.bucket.url, a.segment, p.id
                )));
            }
        }
        Ok(())
    }

    /// Every live incarnation's name, as housekeeping must see them: unfinished imports
    /// (of any node, on a shared store) included.
    fn live_maps(&self) -> Result<Vec<(u64, String)>> {
        let mut live: Vec<(u64, String)> = match self.inner.shared() {
            Some(s) => s.heads()?.into_iter().map(|m| (m.uid, m.name)).collect(),
            None => self.inner.maps()?.into_iter().map(|m| (m.uid, m.name)).collect(),
        };
        live.extend(self.importing.locked().iter().map(|(u, n)| (*u, n.clone())));
        Ok(live)
    }
}

/// The place carries no local features inline.
fn inline_empty(p: &Place) -> bool {
    p.vision.is_empty() && p.lidar.is_empty()
}

/// A bucket error of `map` (the bucket does not know map names).
fn in_map(e: StoreError, map: MapRef<'_>) -> StoreError {
    match e {
        StoreError::Corrupt { key, reason, .. } => StoreError::Corrupt { map: map.name.to_string(), key, reason },
        e => e,
    }
}

impl Store for ObjectsStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        self.inner.maps()
    }
    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        if map.importing {
            self.importing.locked().insert(map.uid, map.name.clone());
        }
        self.inner.create_map(map)
    }
    fn finish_import(&self, map: MapRef<'_>) -> Result<()> {
        let done = self.inner.finish_import(map);
        self.importing.locked().remove(&map.uid);
        done
    }
    fn delete_map(&self, map: MapRef<'_>) -> Result<bool> {
        let gone = self.inner.delete_map(map)?;
        self.importing.locked().remove(&map.uid);
        // Its segments go with the next housekeeping (no batch can commit to it now).
        self.cache.forget_map(map.uid);
        Ok(gone)
    }
    fn for_each_place(&self, map: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        self.inner.for_each_place(map, &mut |id, p| {
            f(
                id,
                p.map(|mut p| {
                    p.local_at = None;
                    p
                }),
            )
        })
    }
    fn get_place(&self, map: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        let mut one = [self.inner.get_place(map, id, with_local)];
        self.fill(map, &mut one, with_local)?;
        let [p] = one;
        p
    }
    fn get_places(&self, map: MapRef<'_>, ids: &[u64], with_local: bool) -> Vec<Result<Option<Place>>> {
        let mut places: Vec<Result<Option<Place>>> =
            ids.par_iter().map(|&id| self.inner.get_place(map, id, with_local)).collect();
        match self.fill(map, &mut places, with_local) {
            Ok(()) => places,
            // The fetch itself could not run: every place fails alike, with the cause
            // (an unreachable bucket stays UNAVAILABLE for the client).
            Err(e) => ids.iter().map(|_| Err(e.clone())).collect(),
        }
    }
    fn places_between(&self, map: MapRef<'_>, after_seq: u64, upto_seq: u64) -> Result<Vec<Place>> {
        let mut places = self.inner.places_between(map, after_seq, upto_seq)?;
        places.iter_mut().for_each(|p| p.local_at = None);
        Ok(places)
    }
    fn offload(&self, map: MapRef<'_>, places: &mut [Place]) -> Result<()> {
        self.put_segment(map, places)
    }
    fn stage(&self, map: MapRef<'_>, commit: &Commit<'_>) -> Result<()> {
        let offloaded;
        let mut commit = Commit { ..*commit };
        if commit.adds.iter().any(|p| !inline_empty(p)) {
            let mut adds = commit.adds.to_vec();
            self.put_segment(map, &mut adds)?;
            offloaded = adds;
            commit.adds = &offloaded;
        }
        self.check_fresh(commit.adds)?;
        self.inner.stage(map, &commit)?;
        // Referenced from now on (staged is visible to housekeeping's catalog read).
        let mut pending = self.pending.locked();
        for a in commit.adds.iter().filter_map(|p| p.local_at.as_ref()) {
            pending.remove(&a.segment);
        }
        Ok(())
    }
    fn sync(&self) -> Result<()> {
        self.inner.sync()
    }
    fn events(&self, map: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        self.inner.events(map, after_seq, limit)
    }
    fn trim_events(&self, map: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        self.inner.trim_events(map, below_seq, older_than_ns)
    }
    fn batch(&self, map: MapRef<'_>, key: &str) -> Result<Option<BatchKey>> {
        self.inner.batch(map, key)
    }
    fn closures(&self, map: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        self.inner.closures(map)
    }
    fn trim_batches(&self, map: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        self.inner.trim_batches(map, older_than_ns, keep)
    }
    fn bytes_on_disk(&self, map: MapRef<'_>) -> Result<u64> {
        self.inner.bytes_on_disk(map)
    }
    fn view(&self, map: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        let uid = map.uid;
        Ok(self.inner.view(map)?.map(|inner| Box::new(ObjectsView { inner, store: self, uid }) as Box<dyn MapView>))
    }
    fn consistent_views(&self) -> bool {
        self.inner.consistent_views()
    }
    fn put_robot(&self, map: MapRef<'_>, robot: &StoredRobot) -> Result<bool> {
        self.inner.put_robot(map, robot)
    }
    fn get_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        self.inner.get_robot(map, robot_id)
    }
    fn robots(&self, map: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        self.inner.robots(map)
    }
    fn delete_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<bool> {
        self.inner.delete_robot(map, robot_id)
    }
    fn shared(&self) -> Option<&dyn SharedStore> {
        self.inner.shared()
    }
    fn reachable(&self) -> bool {
        self.bucket.reachable() && self.inner.reachable()
    }
    fn object_stats(&self) -> Option<ObjectStats> {
        use std::sync::atomic::Ordering::Relaxed;
        Some(ObjectStats {
            put_bytes: self.bucket.put_bytes.load(Relaxed),
            got_bytes: self.bucket.got_bytes.load(Relaxed),
            cache_bytes: self.cache.bytes(),
            cache_hits: self.cache.hits.load(Relaxed),
            cache_misses: self.cache.misses.load(Relaxed),
        })
    }
    fn collect_garbage(&self) -> Result<usize> {
        // Order matters (see the module doc): what is pending, then what the catalog
        // references, then what the bucket holds. A segment committed after the catalog
        // read was pending before it, or is too young to go.
        let pending: HashSet<String> = {
            let mut p = self.pending.locked();
            // Past the grace it can no longer commit (`check_fresh`): an orphan like any
            // other. At a grace of 0 nothing is refused, so pending stays pending.
            p.retain(|_, t| self.grace.is_zero() || t.elapsed() < self.grace);
            p.keys().cloned().collect()
        };
        let mut referenced: HashMap<u64, HashSet<String>> = HashMap::new();
        for (uid, name) in self.live_maps()? {
            let refs = referenced.entry(uid).or_default();
            let mut walk = Ok(());
            self.inner.for_each_place(MapRef { name: &name, uid }, &mut |_, p| match p {
                Ok(p) => {
                    if let Some(a) = p.local_at {
                        refs.insert(a.segment);
                    }
                }
                // An undecodable record may reference anything: keep every segment of the map.
                Err(e) => walk = Err(e),
            })?;
            if walk.is_err() {
                tracing::warn!(map = %name, "a place record does not decode: none of the map's segments is collected");
                refs.insert(String::new());
            }
        }
        let mut deleted = 0;
        for o in self.bucket.list(&segment::maps_folder(&self.bucket.prefix))? {
            let segment::Listed::Segment { uid, segment } = segment::parse(&self.bucket.prefix, &o.name) else {
                continue;
            };
            let refs = referenced.get(&uid);
            if refs.is_some_and(|r| r.contains("")) {
                continue;
            }
            let is_referenced = refs.is_some_and(|r| r.contains(segment));
            if segment::collectable(is_referenced, pending.contains(segment), o.age, self.grace) {
                self.bucket.delete(&o.name)?;
                deleted += 1;
            }
        }
        if deleted > 0 {
            tracing::info!(deleted, bucket = %self.bucket.url, "unreferenced segments collected");
        }
        Ok(deleted)
    }
}

/// A snapshot's read of a map whose features are in the bucket: places come with their
/// features, fetched a page at a time (concurrently within the page).
struct ObjectsView<'a> {
    inner: Box<dyn MapView + 'a>,
    store: &'a ObjectsStore,
    uid: u64,
}

/// Places fetched at once by an export.
const VIEW_PAGE: usize = 64;

impl MapView for ObjectsView<'_> {
    fn map(&self) -> &StoredMap {
        self.inner.map()
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        self.inner.robots()
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        let name = self.inner.map().name.clone();
        let map = MapRef { name: &name, uid: self.uid };
        let mut page: Vec<Result<Option<Place>>> = Vec::with_capacity(VIEW_PAGE);
        let mut flush = |page: &mut Vec<Result<Option<Place>>>| -> Result<()> {
            self.store.fill(map, page, with_local)?;
            for p in page.drain(..) {
                if let Some(p) = p? {
                    f(p)?;
                }
            }
            Ok(())
        };
        self.inner.for_each_place(with_local, &mut |p| {
            page.push(Ok(Some(p)));
            if page.len() == VIEW_PAGE {
                flush(&mut page)?;
            }
            Ok(())
        })?;
        flush(&mut page)
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        let name = self.inner.map().name.clone();
        let mut one = [self.inner.get_place(id, with_local)];
        self.store.fill(MapRef { name: &name, uid: self.uid }, &mut one, with_local)?;
        let [p] = one;
        p
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        self.inner.batches()
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        self.inner.closures()
    }
}

/// An `ObjectsStore` over any `object_store` client, for unit tests (the in-memory one).
#[cfg(test)]
pub(crate) fn over_client(
    inner: Box<dyn Store>,
    client: Arc<dyn object_store::ObjectStore>,
    c: &ObjectsConfig,
) -> ObjectsStore {
    let bucket = Bucket::with_client(&c.url, &parse_url(&c.url).expect("a test URL").1, client).expect("a runtime");
    ObjectsStore::with_bucket(inner, bucket, c)
}

#[cfg(test)]
mod tests;
