//! Place positions for the `near` filter: which places lie inside a ball, without
//! looking at the others.
//!
//! kiddo's [`ImmutableKdTree`] holds a snapshot of the positions; it is never mutated,
//! because kiddo 6.3's `MutableKdTree::add` refuses (and drops) a point once a full leaf
//! shares its split value, which is what ground robots (z = 0) and robots parked in one
//! spot (duplicates) produce. Changes since the snapshot live beside it: a small `delta`
//! of added places scanned brute force, and a `gone` set of snapshot ids deleted or
//! moved. Past a few per cent of churn the owner cuts a [`RebuildJob`] (cheap, under its
//! lock), builds it elsewhere (the expensive part, off the lock) and [`install`]s the
//! result; changes made meanwhile are replayed onto the new snapshot.
//!
//! Answers are exact: the tree is asked with a slightly larger radius (so float rounding
//! in its own distance and pruning arithmetic cannot lose a boundary point) and every
//! candidate is then checked with [`Near::contains`], the same test the filter applies.
//!
//! [`install`]: SpatialIndex::install

use crate::model::Near;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use std::collections::{HashMap, HashSet};
use std::sync::Arc;

type Tree = ImmutableKdTree<f64, 3>;

/// Positions with a coordinate beyond this (metres) stay out of the tree and are always
/// scanned: kiddo documents `f64::MAX` coordinates as unsupported, and squared distances
/// near the f64 limit would make the radius slack meaningless. No robot map is that big.
const MAX_TREE_COORD: f64 = 1e12;

/// Relative slack on the squared radius asked of the tree; float error in a 3-D squared
/// distance is a few ulps (~1e-15), so this is a safe superset and costs nothing.
const RADIUS_SLACK: f64 = 1e-9;

/// Rebuild once the delta and gone set together exceed this share of the snapshot ...
const REBUILD_SHARE: f64 = 0.03;

/// ... and this many entries: below it, scanning the delta costs less than rebuilding.
pub const MIN_REBUILD_CHURN: usize = 4096;

/// The positions at one moment, in an immutable tree whose item `i` is `ids[i]`.
pub struct Snapshot {
    tree: Option<Tree>,
    /// Sorted, so membership is a binary search.
    ids: Vec<u64>,
    /// Positions aligned with `ids` (the tree does not hand points back by item).
    pos: Vec<[f64; 3]>,
    /// Bounding box of the tree's points: a ball enclosing it preselects nothing.
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Snapshot {
    fn empty() -> Self {
        Snapshot { tree: None, ids: Vec::new(), pos: Vec::new(), lo: [0.0; 3], hi: [0.0; 3] }
    }

    /// Builds from `points` (any order; ids unique).
    fn build(mut points: Vec<(u64, [f64; 3])>) -> Option<Self> {
        if points.is_empty() {
            return Some(Snapshot::empty());
        }
        points.sort_unstable_by_key(|(id, _)| *id);
        let (ids, pos): (Vec<u64>, Vec<[f64; 3]>) = points.into_iter().unzip();
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &pos {
            for d in 0..3 {
                lo[d] = lo[d].min(p[d]);
                hi[d] = hi[d].max(p[d]);
            }
        }
        match Tree::new_from_slice(&pos) {
            Ok(tree) => Some(Snapshot { tree: Some(tree), ids, pos, lo, hi }),
            Err(e) => {
                tracing::error!(error = %e, points = ids.len(), "spatial index rebuild failed; the delta keeps serving");
                None
            }
        }
    }

    fn contains(&self, id: u64) -> bool {
        self.ids.binary_search(&id).is_ok()
    }

    /// Whether the ball covers every point of the tree (so the tree would return all).
    fn ball_encloses_box(&self, near: &Near) -> bool {
        let far2: f64 = (0..3)
            .map(|d| {
                let off = (near.center[d] - self.lo[d]).abs().max((self.hi[d] - near.center[d]).abs());
                off * off
            })
            .sum();
        far2 <= near.radius_m * near.radius_m
    }
}

/// The work of one rebuild, cut under the owner's lock and run anywhere.
pub struct RebuildJob {
    generation: u64,
    base: Arc<Snapshot>,
    gone: HashSet<u64>,
    delta: Vec<(u64, [f64; 3])>,
}

/// A rebuilt snapshot, ready for [`SpatialIndex::install`] (`None`: the build failed).
pub struct Built {
    generation: u64,
    snapshot: Option<Snapshot>,
}

impl RebuildJob {
    /// The expensive part (O(n log n), ~0.5 s per million places): call it off the lock.
    pub fn build(self) -> Built {
        let base = &self.base;
        let mut points: Vec<(u64, [f64; 3])> =
            base.ids.iter().zip(&base.pos).filter(|(id, _)| !self.gone.contains(id)).map(|(id, p)| (*id, *p)).collect();
        points.extend(self.delta);
        Built { generation: self.generation, snapshot: Snapshot::build(points) }
    }
}

/// The spatial index of one map: snapshot + delta + gone set (see the module docs).
pub struct SpatialIndex {
    snap: Arc<Snapshot>,
    /// Places added (or moved) since the snapshot.
    delta: HashMap<u64, [f64; 3]>,
    /// Snapshot ids no longer at their snapshot position (deleted or moved into `delta`).
    gone: HashSet<u64>,
    /// Places with a coordinate beyond [`MAX_TREE_COORD`], always scanned.
    far: HashMap<u64, [f64; 3]>,
    /// While a rebuild is in flight: the ids changed since it was cut, replayed on install.
    building: Option<Vec<u64>>,
    /// Bumped by [`SpatialIndex::rebuild_now`], so a job cut before it is not installed.
    generation: u64,
    min_churn: usize,
}

impl Default for SpatialIndex {
    fn default() -> Self {
        Self::with_min_churn(MIN_REBUILD_CHURN)
    }
}

impl SpatialIndex {
    /// An empty index that asks for a rebuild only past `min_churn` changes (tests use small values).
    pub fn with_min_churn(min_churn: usize) -> Self {
        SpatialIndex {
            snap: Arc::new(Snapshot::empty()),
            delta: HashMap::new(),
            gone: HashSet::new(),
            far: HashMap::new(),
            building: None,
            generation: 0,
            min_churn,
        }
    }

    /// Places held (snapshot − gone + delta + far).
    pub fn len(&self) -> usize {
        self.snap.ids.len() - self.gone.len() + self.delta.len() + self.far.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Places served by the tree rather than scanned (for tests and logs).
    pub fn tree_len(&self) -> usize {
        self.snap.ids.len() - self.gone.len()
    }

    /// Sets (or moves) the position of `id`.
    pub fn insert(&mut self, id: u64, pos: [f64; 3]) {
        self.remove(id);
        if pos.iter().all(|c| c.abs() <= MAX_TREE_COORD) {
            self.delta.insert(id, pos);
        } else {
            self.far.insert(id, pos);
        }
    }

    /// Forgets `id` (no-op when absent).
    pub fn remove(&mut self, id: u64) {
        if let Some(changed) = &mut self.building {
            changed.push(id);
        }
        if self.delta.remove(&id).is_none() && self.far.remove(&id).is_none() && self.snap.contains(id) {
            self.gone.insert(id);
        }
    }

    /// The ids inside the ball (exactly those [`Near::contains`] accepts), unordered, or
    /// `None` when more than `limit` are inside (the caller then scans everything, which
    /// is cheaper at that share). A ball enclosing the tree's bounding box answers
    /// `None` at once without asking the tree, unless the tree is empty.
    pub fn within(&self, near: &Near, limit: usize) -> Option<Vec<u64>> {
        let mut out = Vec::new();
        if let Some(tree) = &self.snap.tree {
            if self.snap.ball_encloses_box(near) && self.tree_len() > limit {
                return None;
            }
            let r2 = near.radius_m * near.radius_m;
            let asked = r2 * (1.0 + RADIUS_SLACK) + f64::MIN_POSITIVE;
            for hit in tree.query(&near.center).within::<SquaredEuclidean<f64>>(asked).unsorted().execute() {
                let i = hit.item as usize;
                let id = self.snap.ids[i];
                if near.contains(self.snap.pos[i]) && !self.gone.contains(&id) {
                    out.push(id);
                }
            }
        }
        for (id, pos) in self.delta.iter().chain(self.far.iter()) {
            if near.contains(*pos) {
                out.push(*id);
            }
        }
        (out.len() <= limit).then_some(out)
    }

    /// A rebuild to run off the lock, when the churn passed the threshold and none is in
    /// flight. Cutting it copies only the delta and gone set.
    pub fn rebuild_job(&mut self) -> Option<RebuildJob> {
        let churn = self.delta.len() + self.gone.len();
        let threshold = self.min_churn.max((self.snap.ids.len() as f64 * REBUILD_SHARE) as usize);
        if churn <= threshold {
            return None;
        }
        self.start_rebuild()
    }

    /// A rebuild whatever the churn, unless one is in flight.
    pub fn start_rebuild(&mut self) -> Option<RebuildJob> {
        if self.building.is_some() {
            return None;
        }
        self.building = Some(Vec::new());
        Some(self.cut())
    }

    fn cut(&self) -> RebuildJob {
        RebuildJob {
            generation: self.generation,
            base: self.snap.clone(),
            gone: self.gone.clone(),
            delta: self.delta.iter().map(|(id, p)| (*id, *p)).collect(),
        }
    }

    /// Replaces the snapshot with a built one, replaying the changes made since its job
    /// was cut: those ids leave the new tree (gone) and, if still present, stay in the delta.
    /// Returns the replaced snapshot, for the caller to free outside its lock.
    pub fn install(&mut self, built: Built) -> Option<Arc<Snapshot>> {
        if built.generation != self.generation {
            return None;
        }
        let mut changed = self.building.take()?;
        let snap = built.snapshot?;
        changed.sort_unstable();
        changed.dedup();
        let mut delta = HashMap::new();
        let mut gone = HashSet::new();
        for id in changed {
            if snap.contains(id) {
                gone.insert(id);
            }
            if let Some(p) = self.delta.get(&id) {
                delta.insert(id, *p);
            }
        }
        self.delta = delta;
        self.gone = gone;
        Some(std::mem::replace(&mut self.snap, Arc::new(snap)))
    }

    /// Forgets the job in flight (its thread could not start): the next one is cut afresh.
    pub fn abandon_rebuild(&mut self) {
        self.generation += 1;
        self.building = None;
    }

    /// Rebuilds in place (start-up and imports, before anyone queries), and drops any job in flight.
    pub fn rebuild_now(&mut self) {
        self.generation += 1;
        self.building = Some(Vec::new());
        let built = self.cut().build();
        self.install(built);
        self.building = None;
    }
}

#[cfg(test)]
mod tests;
