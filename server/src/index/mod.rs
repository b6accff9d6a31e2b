//! In-memory global-descriptor index: an exact scan over a contiguous row-major matrix.
//!
//! At 256-D a well-vectorised scan beats tree indices (a k-d tree only pays off in a few
//! dimensions, such as robot positions), and exactness lets filters run *inside* the scan, so a filtered top-k is the
//! true top-k among the eligible places rather than a short post-filtered list.
//! [`spatial`] is that k-d tree: it preselects the rows a `near` filter can accept, and
//! [`FlatIndex::search_among`] scans only those.

mod ann;
pub mod codes;
pub mod compact;
pub mod half;
pub mod hnsw;
mod kernels;
mod pages;
pub mod spatial;

pub use ann::Ann;
pub use kernels::{dot, fma_ok, normalize, squared_l2};

use crate::model::{IndexKind, IndexSpec, Metric};
use hnsw::Space;
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// Rows scanned per parallel task; below this a single thread is faster than the split.
const PAR_CHUNK_ROWS: usize = 8192;
/// Below this many rows the f32 scan is as fast as the coded one and its rescoring.
const CODED_MIN_ROWS: usize = 4096;

/// The reduced-precision rows an exact channel keeps for its scan.
#[derive(Clone, Copy, Debug, PartialEq)]
enum CodeKind {
    I8,
    F16,
    /// None: the scan reads the f32 rows.
    F32,
}

/// `PLACEDB_EXACT_CODES` = `i8` (the default), `f16` (where the CPU has F16C) or `f32`
/// (none; `PLACEDB_EXACT_F16=0` says the same): the A/B switch, answers are the same.
fn code_kind() -> CodeKind {
    static KIND: std::sync::OnceLock<CodeKind> = std::sync::OnceLock::new();
    *KIND.get_or_init(|| {
        let off = std::env::var("PLACEDB_EXACT_F16").is_ok_and(|v| v == "0");
        match std::env::var("PLACEDB_EXACT_CODES").as_deref() {
            _ if off => CodeKind::F32,
            Ok("f32") => CodeKind::F32,
            Ok("f16") if half::supported() => CodeKind::F16,
            Ok("f16") => CodeKind::F32,
            _ => CodeKind::I8,
        }
    })
}

/// An exact channel's coded rows, parallel to its f32 rows.
#[derive(Debug)]
enum Coded {
    I8(codes::CodedRows<codes::I8>),
    F16(codes::CodedRows<half::F16>),
}

/// Runs `$body` with `$rows` bound to the coded rows, whichever code they use.
macro_rules! with_rows {
    ($coded:expr, $rows:ident => $body:expr) => {
        match $coded {
            Coded::I8($rows) => $body,
            Coded::F16($rows) => $body,
        }
    };
}

impl Coded {
    fn new(kind: CodeKind, dim: usize) -> Option<Self> {
        match kind {
            CodeKind::I8 => Some(Coded::I8(codes::CodedRows::new(dim))),
            CodeKind::F16 => Some(Coded::F16(codes::CodedRows::new(dim))),
            CodeKind::F32 => None,
        }
    }
    fn push(&mut self, row: &[f32]) {
        with_rows!(self, r => r.push(row))
    }
    fn set(&mut self, i: usize, row: &[f32]) {
        with_rows!(self, r => r.set(i, row))
    }
    fn swap_remove(&mut self, i: usize) {
        with_rows!(self, r => r.swap_remove(i))
    }
    fn bytes(&self) -> usize {
        with_rows!(self, r => r.bytes())
    }
}

/// One chunk's first pass of the coded scan: its k smallest upper bounds, and the rows
/// kept with their lower bounds.
type Pass = (Vec<Bound>, Vec<(usize, f32)>);

/// An f32 kept in a max-heap by value.
#[derive(PartialEq)]
struct Bound(f32);
impl Eq for Bound {}
impl PartialOrd for Bound {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Bound {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0)
    }
}

/// One channel's vectors, stored ready for comparison (COSINE rows are L2-normalised).
#[derive(Debug)]
pub struct FlatIndex {
    dim: usize,
    metric: Metric,
    ids: Vec<u64>,
    data: Vec<f32>,
    row_of: HashMap<u64, usize>,
    /// Coded copies of `data` for the fast exact scan (`codes.rs`), when enabled.
    coded: Option<Coded>,
    /// The HNSW graph over the rows (`ann.rs`), for a channel that asked for one. Its
    /// nodes are row numbers, so rows never move: a removed row stays, marked [`DEAD`].
    ann: Option<Ann>,
    /// Ids changed since a rebuild of the live rows was cut (`compact.rs`); `None` when
    /// none is in flight.
    compacting: std::sync::Mutex<Option<Vec<u64>>>,
}

/// The id of a removed row in an index whose rows must not move (one with a graph).
const DEAD: u64 = u64::MAX;

/// A neighbour: place id and distance (smaller is closer for every metric).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Neighbor {
    pub id: u64,
    pub distance: f32,
}

/// Total order used for ranking: distance, then place id (deterministic ties).
fn rank(a: &Neighbor, b: &Neighbor) -> Ordering {
    a.distance.total_cmp(&b.distance).then(a.id.cmp(&b.id))
}

struct Ranked(Neighbor);
impl PartialEq for Ranked {
    fn eq(&self, o: &Self) -> bool {
        rank(&self.0, &o.0) == Ordering::Equal
    }
}
impl Eq for Ranked {}
impl PartialOrd for Ranked {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Ranked {
    fn cmp(&self, o: &Self) -> Ordering {
        rank(&self.0, &o.0)
    }
}

/// Keeps the k best neighbours seen so far (a max-heap on the rank order).
struct TopK {
    k: usize,
    heap: BinaryHeap<Ranked>,
}

impl TopK {
    fn new(k: usize) -> Self {
        TopK { k, heap: BinaryHeap::with_capacity(k + 1) }
    }
    fn push(&mut self, n: Neighbor) {
        if self.heap.len() < self.k {
            self.heap.push(Ranked(n));
        } else if let Some(worst) = self.heap.peek() {
            if rank(&n, &worst.0) == Ordering::Less {
                self.heap.pop();
                self.heap.push(Ranked(n));
            }
        }
    }
    fn into_sorted(self) -> Vec<Neighbor> {
        let mut v: Vec<Neighbor> = self.heap.into_iter().map(|r| r.0).collect();
        v.sort_by(rank);
        v
    }
}

impl FlatIndex {
    /// An exact index.
    pub fn new(dim: usize, metric: Metric) -> Self {
        Self::with_index(dim, metric, &IndexSpec::default())
    }

    /// The index a channel declares. An HNSW channel keeps no coded rows: its exact scans
    /// are the filtered fallback, and the graph's memory takes their place.
    pub fn with_index(dim: usize, metric: Metric, spec: &IndexSpec) -> Self {
        Self::with_codes(dim, metric, spec, code_kind())
    }

    fn with_codes(dim: usize, metric: Metric, spec: &IndexSpec, kind: CodeKind) -> Self {
        let ann = (spec.kind == IndexKind::Hnsw).then(|| Ann::new(spec));
        let coded = if ann.is_some() { None } else { Coded::new(kind, dim) };
        FlatIndex {
            dim,
            metric,
            ids: Vec::new(),
            data: Vec::new(),
            row_of: HashMap::new(),
            coded,
            ann,
            compacting: std::sync::Mutex::new(None),
        }
    }

    /// Places indexed.
    pub fn len(&self) -> usize {
        self.row_of.len()
    }

    pub fn is_empty(&self) -> bool {
        self.row_of.is_empty()
    }

    /// Inserts or replaces the vector of `id`. `v` must have the index's dim.
    pub fn insert(&mut self, id: u64, v: &[f32]) {
        debug_assert_eq!(v.len(), self.dim);
        let mut row = v.to_vec();
        if self.metric == Metric::Cosine {
            normalize(&mut row);
        }
        if self.ann.is_some() {
            self.log_change(id);
            return self.append_stable(id, &row);
        }
        match self.row_of.get(&id) {
            Some(&r) => {
                self.data[r * self.dim..(r + 1) * self.dim].copy_from_slice(&row);
                if let Some(h) = &mut self.coded {
                    h.set(r, &row);
                }
            }
            None => {
                self.row_of.insert(id, self.ids.len());
                self.ids.push(id);
                pages::reserve(&mut self.data, row.len());
                self.data.extend_from_slice(&row);
                if let Some(h) = &mut self.coded {
                    h.push(&row);
                }
            }
        }
    }

    /// Removes `id` (swap-remove: the last row takes its slot). Returns whether it was there.
    pub fn remove(&mut self, id: u64) -> bool {
        let Some(r) = self.row_of.remove(&id) else { return false };
        if self.ann.is_some() {
            self.ids[r] = DEAD;
            self.log_change(id);
            return true;
        }
        let last = self.ids.len() - 1;
        if r != last {
            let moved = self.ids[last];
            self.ids[r] = moved;
            self.data.copy_within(last * self.dim..(last + 1) * self.dim, r * self.dim);
            self.row_of.insert(moved, r);
        }
        self.ids.pop();
        self.data.truncate(last * self.dim);
        if let Some(h) = &mut self.coded {
            h.swap_remove(r);
        }
        true
    }

    fn distance(&self, q: &[f32], row: &[f32]) -> f32 {
        kernels::distance(self.metric, q, row)
    }

    /// The query as rows are stored (COSINE: normalised).
    fn prepare(&self, query: &[f32]) -> Vec<f32> {
        let mut q = query.to_vec();
        if self.metric == Metric::Cosine {
            normalize(&mut q);
        }
        q
    }

    /// Distances as reported: L2 is square-rooted (ranking used the squares).
    fn finish(&self, mut best: Vec<Neighbor>) -> Vec<Neighbor> {
        if self.metric == Metric::L2 {
            best.iter_mut().for_each(|nb| nb.distance = nb.distance.sqrt());
        }
        best
    }

    /// [`FlatIndex::search`] restricted to `ids` (unknown ids are skipped): the same
    /// distances and the same total order, so the same answer as a full scan whose
    /// filter accepts only `ids`, in time proportional to `ids`.
    pub fn search_among(
        &self,
        query: &[f32],
        k: usize,
        ids: &[u64],
        eligible: &(dyn Fn(u64) -> bool + Sync),
    ) -> Vec<Neighbor> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        let q = self.prepare(query);
        let mut top = TopK::new(k);
        for &id in ids {
            let Some(&r) = self.row_of.get(&id) else { continue };
            if eligible(id) {
                top.push(Neighbor { id, distance: self.distance(&q, &self.data[r * self.dim..(r + 1) * self.dim]) });
            }
        }
        self.finish(top.into_sorted())
    }

    /// Exact k nearest neighbours of `query` among the ids `eligible` accepts, best first,
    /// ties broken by id. Distances are final (L2 is square-rooted).
    pub fn search(&self, query: &[f32], k: usize, eligible: &(dyn Fn(u64) -> bool + Sync)) -> Vec<Neighbor> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        let q = self.prepare(query);
        if let Some(c) = self.coded.as_ref().filter(|_| self.ids.len() >= CODED_MIN_ROWS) {
            return self.finish(with_rows!(c, rows => self.search_coded(rows, &q, k, eligible)));
        }
        let scan = |start: usize, end: usize| {
            let mut top = TopK::new(k);
            for r in start..end {
                let id = self.ids[r];
                if id == DEAD || !eligible(id) {
                    continue;
                }
                let d = self.distance(&q, &self.data[r * self.dim..(r + 1) * self.dim]);
                top.push(Neighbor { id, distance: d });
            }
            top.into_sorted()
        };
        let n = self.ids.len();
        let best = if n <= PAR_CHUNK_ROWS {
            scan(0, n)
        } else {
            let parts: Vec<Vec<Neighbor>> = (0..n.div_ceil(PAR_CHUNK_ROWS))
                .into_par_iter()
                .map(|c| scan(c * PAR_CHUNK_ROWS, ((c + 1) * PAR_CHUNK_ROWS).min(n)))
                .collect();
            let mut top = TopK::new(k);
            parts.into_iter().flatten().for_each(|nb| top.push(nb));
            top.into_sorted()
        };
        self.finish(best)
    }

    /// Up to `n` ids spread evenly over the rows, for the planner's estimates.
    pub fn sample_ids(&self, n: usize) -> Vec<u64> {
        let step = (self.ids.len() / n.max(1)).max(1);
        self.ids.iter().step_by(step).copied().filter(|&id| id != DEAD).take(n).collect()
    }

    /// Bytes held by the vectors (for stats and memory reports), coded copies and the
    /// graph's links included.
    pub fn vector_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
            + self.coded.as_ref().map_or(0, Coded::bytes)
            + self.ann.as_ref().map_or(0, Ann::bytes)
    }

    /// Bounds `[lo, hi]` on the distance the f32 scan computes for row `r`, from its coded
    /// copy: the ranking distance is affine in `⟨q, x⟩` (COSINE `1 − ⟨q, x⟩`, INNER_PRODUCT
    /// `−⟨q, x⟩`, L2 `‖q‖² + ‖x‖² − 2⟨q, x⟩`), and `dot_bound` bounds the dot product.
    #[inline]
    fn distance_bounds<C: codes::Code>(
        &self,
        h: &codes::CodedRows<C>,
        r: usize,
        q: &[f32],
        q_norm: f32,
        q_sq: f32,
    ) -> (f32, f32) {
        const U: f32 = 1.0 / 16_777_216.0;
        let (a, b) = h.dot_bound(r, q, q_norm);
        match self.metric {
            Metric::Cosine | Metric::InnerProduct => {
                let base = if self.metric == Metric::Cosine { 1.0 } else { 0.0 };
                let pad = 4.0 * U * (base + a.abs() + b);
                (base - a - b - pad, base - a + b + pad)
            }
            Metric::L2 => {
                // ‖x‖ is stored rounded up by a few ulps; its lower bound comes off that.
                let x_hi = h.norm(r) * h.norm(r);
                let x_lo = x_hi * (1.0 - 1e-5);
                let gamma = 2.0 * (self.dim as f32 + 4.0) * U;
                let pad = 4.0 * U * (q_sq + x_hi + 2.0 * (a.abs() + b));
                let lo = ((q_sq * (1.0 - 1e-6) + x_lo - 2.0 * (a + b) - pad) * (1.0 - gamma)).max(0.0);
                let hi = (q_sq * (1.0 + 1e-6) + x_hi - 2.0 * (a - b) + pad) * (1.0 + gamma);
                (lo, hi)
            }
        }
    }

    /// The exact top-k from the coded rows: pass one keeps each row whose lower bound is
    /// within the k-th smallest upper bound seen (no row of the true top-k can fail that),
    /// pass two rescores the kept rows in f32 with the same `distance` and order as the
    /// f32 scan, so the answer is identical.
    fn search_coded<C: codes::Code>(
        &self,
        h: &codes::CodedRows<C>,
        q: &[f32],
        k: usize,
        eligible: &(dyn Fn(u64) -> bool + Sync),
    ) -> Vec<Neighbor> {
        let q_sq64 = q.iter().map(|x| f64::from(*x) * f64::from(*x)).sum::<f64>();
        let (q_norm, q_sq) = ((q_sq64.sqrt() * (1.0 + 1e-6)) as f32, q_sq64 as f32);
        let pass = |start: usize, end: usize| {
            let mut uppers: BinaryHeap<Bound> = BinaryHeap::with_capacity(k + 1);
            let mut kept: Vec<(usize, f32)> = Vec::new();
            let threshold = |u: &BinaryHeap<Bound>| {
                if u.len() < k {
                    f32::INFINITY
                } else {
                    u.peek().map_or(f32::INFINITY, |b| b.0)
                }
            };
            for r in start..end {
                if !eligible(self.ids[r]) {
                    continue;
                }
                let (lo, hi) = self.distance_bounds(h, r, q, q_norm, q_sq);
                if lo > threshold(&uppers) {
                    continue;
                }
                uppers.push(Bound(hi));
                if uppers.len() > k {
                    uppers.pop();
                }
                kept.push((r, lo));
                if kept.len() >= 8 * k + 1024 {
                    let t = threshold(&uppers);
                    kept.retain(|(_, lo)| *lo <= t);
                }
            }
            (uppers.into_vec(), kept)
        };
        let n = self.ids.len();
        let parts: Vec<Pass> = if n <= PAR_CHUNK_ROWS {
            vec![pass(0, n)]
        } else {
            (0..n.div_ceil(PAR_CHUNK_ROWS))
                .into_par_iter()
                .map(|c| pass(c * PAR_CHUNK_ROWS, ((c + 1) * PAR_CHUNK_ROWS).min(n)))
                .collect()
        };
        let mut uppers: Vec<f32> = parts.iter().flat_map(|(u, _)| u.iter().map(|b| b.0)).collect();
        let t = if uppers.len() < k { f32::INFINITY } else { *uppers.select_nth_unstable_by(k - 1, f32::total_cmp).1 };
        let mut top = TopK::new(k);
        for (r, lo) in parts.into_iter().flat_map(|(_, kept)| kept) {
            if lo <= t {
                let id = self.ids[r];
                top.push(Neighbor { id, distance: self.distance(q, &self.data[r * self.dim..(r + 1) * self.dim]) });
            }
        }
        top.into_sorted()
    }

    /// The f32 scan even where coded rows exist (tests compare the two).
    #[cfg(test)]
    fn search_f32_only(&self, query: &[f32], k: usize, eligible: &(dyn Fn(u64) -> bool + Sync)) -> Vec<Neighbor> {
        let ids: Vec<u64> = self.ids.clone();
        self.search_among(query, k, &ids, eligible)
    }
}

/// The index with a graph (`ann.rs`): rows appended and linked, approximate search.
impl FlatIndex {
    /// Insert or replace for an index with a graph: the row is appended (a replaced
    /// place's old row dies), and the graph gets an unlinked node for it.
    pub(super) fn append_stable(&mut self, id: u64, row: &[f32]) {
        if let Some(old) = self.row_of.remove(&id) {
            self.ids[old] = DEAD;
        }
        self.row_of.insert(id, self.ids.len());
        self.ids.push(id);
        pages::reserve(&mut self.data, row.len());
        self.data.extend_from_slice(row);
        if let Some(ann) = &mut self.ann {
            ann.push_node();
        }
    }

    /// `(linked rows, all rows)` for an index with a graph.
    pub fn ann_coverage(&self) -> Option<(usize, usize)> {
        self.ann.as_ref().map(|a| (a.linked(), self.ids.len()))
    }

    /// Takes the index's link job if there are unlinked rows and no job holds it.
    pub fn ann_claim(&self) -> bool {
        self.ann.as_ref().is_some_and(|a| a.claim(self.ids.len()))
    }

    /// Links the next batch of the tail on the link pool (`threads` workers, fixed by the
    /// first call); returns how many rows it linked. Only the claimant calls it (so
    /// batches never overlap).
    pub fn ann_step(&self, threads: usize) -> usize {
        let Some(a) = &self.ann else { return 0 };
        a.step(&Space { data: &self.data, dim: self.dim, metric: self.metric }, self.ids.len(), threads)
    }

    /// Gives the link job back.
    pub fn ann_release(&self) {
        if let Some(a) = &self.ann {
            a.release();
        }
    }

    /// Approximate top-k among the ids `eligible` accepts (every id when `None`): the
    /// graph's best `ef` linked rows plus an exact scan of the tail, with the exact scan's
    /// distances and order. `None` when the index has no graph.
    pub fn search_ann(
        &self,
        query: &[f32],
        k: usize,
        ef: usize,
        eligible: Option<&(dyn Fn(u64) -> bool + Sync)>,
    ) -> Option<Vec<Neighbor>> {
        let unfiltered = eligible.is_none();
        let eligible = eligible.unwrap_or(&|_| true);
        let a = self.ann.as_ref()?;
        if k == 0 || self.is_empty() {
            return Some(Vec::new());
        }
        let q = self.prepare(query);
        let linked = a.linked().min(self.ids.len());
        let space = Space { data: &self.data, dim: self.dim, metric: self.metric };
        let ok = |node: u32| {
            let id = self.ids[node as usize];
            id != DEAD && eligible(id)
        };
        // With no dead rows and no filter every node is a result: the walk then need not
        // read `ids` (another random load per scored node) until it has its answer.
        let all_live = |node: u32| node < linked as u32;
        let nothing_dead = self.row_of.len() == self.ids.len();
        let walk_ok: &dyn Fn(u32) -> bool = if nothing_dead && unfiltered { &all_live } else { &ok };
        let mut top = TopK::new(k);
        for (node, distance) in a.search(&space, &q, k, ef, linked as u32, walk_ok) {
            top.push(Neighbor { id: self.ids[node as usize], distance });
        }
        for r in linked..self.ids.len() {
            if ok(r as u32) {
                top.push(Neighbor { id: self.ids[r], distance: space.dist(&q, r as u32) });
            }
        }
        Some(self.finish(top.into_sorted()))
    }
}

#[cfg(test)]
mod tests;
