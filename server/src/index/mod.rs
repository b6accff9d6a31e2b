//! In-memory global-descriptor index: an exact scan over a contiguous row-major matrix.
//!
//! At 256-D a well-vectorised scan beats tree indices (a k-d tree only pays off in a few
//! dimensions, such as robot positions), and exactness lets filters run *inside* the scan, so a filtered top-k is the
//! true top-k among the eligible places rather than a short post-filtered list.
//! [`spatial`] is that k-d tree: it preselects the rows a `near` filter can accept, and
//! [`FlatIndex::search_among`] scans only those.

pub mod spatial;

use crate::model::Metric;
use rayon::prelude::*;
use std::cmp::Ordering;
use std::collections::{BinaryHeap, HashMap};

/// Rows scanned per parallel task; below this a single thread is faster than the split.
const PAR_CHUNK_ROWS: usize = 8192;

/// One channel's vectors, stored ready for comparison (COSINE rows are L2-normalised).
#[derive(Debug)]
pub struct FlatIndex {
    dim: usize,
    metric: Metric,
    ids: Vec<u64>,
    data: Vec<f32>,
    row_of: HashMap<u64, usize>,
}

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

/// Dot product written with independent accumulators so the compiler vectorises it.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

#[inline]
pub fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += (x - y) * (x - y);
    }
    s
}

/// L2-normalises in place; the caller has already refused zero vectors. The norm is
/// computed in f64, where the square of any finite f32 neither overflows (|x| up to
/// 3.4e38) nor underflows to zero (down to the subnormal 1.4e-45), so huge and tiny
/// vectors come out unit length like any other.
pub fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        v.iter_mut().for_each(|x| *x = (f64::from(*x) / n) as f32);
    }
}

impl FlatIndex {
    pub fn new(dim: usize, metric: Metric) -> Self {
        FlatIndex { dim, metric, ids: Vec::new(), data: Vec::new(), row_of: HashMap::new() }
    }

    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Inserts or replaces the vector of `id`. `v` must have the index's dim.
    pub fn insert(&mut self, id: u64, v: &[f32]) {
        debug_assert_eq!(v.len(), self.dim);
        let mut row = v.to_vec();
        if self.metric == Metric::Cosine {
            normalize(&mut row);
        }
        match self.row_of.get(&id) {
            Some(&r) => self.data[r * self.dim..(r + 1) * self.dim].copy_from_slice(&row),
            None => {
                self.row_of.insert(id, self.ids.len());
                self.ids.push(id);
                self.data.extend_from_slice(&row);
            }
        }
    }

    /// Removes `id` (swap-remove: the last row takes its slot). Returns whether it was there.
    pub fn remove(&mut self, id: u64) -> bool {
        let Some(r) = self.row_of.remove(&id) else { return false };
        let last = self.ids.len() - 1;
        if r != last {
            let moved = self.ids[last];
            self.ids[r] = moved;
            self.data.copy_within(last * self.dim..(last + 1) * self.dim, r * self.dim);
            self.row_of.insert(moved, r);
        }
        self.ids.pop();
        self.data.truncate(last * self.dim);
        true
    }

    fn distance(&self, q: &[f32], row: &[f32]) -> f32 {
        match self.metric {
            Metric::L2 => squared_l2(q, row),
            Metric::Cosine => 1.0 - dot(q, row),
            Metric::InnerProduct => -dot(q, row),
        }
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
        let scan = |start: usize, end: usize| {
            let mut top = TopK::new(k);
            for r in start..end {
                let id = self.ids[r];
                if !eligible(id) {
                    continue;
                }
                let d = self.distance(&q, &self.data[r * self.dim..(r + 1) * self.dim]);
                top.push(Neighbor { id, distance: d });
            }
            top.into_sorted()
        };
        let n = self.len();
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

    /// Bytes held by the vectors (for stats and memory reports).
    pub fn vector_bytes(&self) -> usize {
        self.data.len() * std::mem::size_of::<f32>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn brute(rows: &[(u64, Vec<f32>)], q: &[f32], k: usize, metric: Metric) -> Vec<u64> {
        let mut qn = q.to_vec();
        let mut all: Vec<Neighbor> = rows
            .iter()
            .map(|(id, v)| {
                let mut v = v.clone();
                let d = match metric {
                    Metric::L2 => squared_l2(q, &v).sqrt(),
                    Metric::Cosine => {
                        normalize(&mut v);
                        normalize(&mut qn);
                        1.0 - dot(&qn, &v)
                    }
                    Metric::InnerProduct => -dot(q, &v),
                };
                Neighbor { id: *id, distance: d }
            })
            .collect();
        all.sort_by(rank);
        all.into_iter().take(k).map(|n| n.id).collect()
    }

    #[test]
    fn matches_brute_force_for_every_metric_across_parallel_chunks() {
        let mut rng = StdRng::seed_from_u64(7);
        let dim = 19;
        let rows: Vec<(u64, Vec<f32>)> =
            (0..20_000u64).map(|i| (i * 3 + 1, (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())).collect();
        for metric in [Metric::L2, Metric::Cosine, Metric::InnerProduct] {
            let mut idx = FlatIndex::new(dim, metric);
            rows.iter().for_each(|(id, v)| idx.insert(*id, v));
            let q: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
            let got: Vec<u64> = idx.search(&q, 10, &|_| true).iter().map(|n| n.id).collect();
            assert_eq!(got, brute(&rows, &q, 10, metric), "{metric:?}");
        }
    }

    #[test]
    fn cosine_ranks_huge_and_tiny_vectors_as_at_scale_one() {
        let mut rng = StdRng::seed_from_u64(11);
        let dim = 8;
        let rows: Vec<(u64, Vec<f32>)> =
            (1..=300u64).map(|i| (i, (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())).collect();
        let q: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let ranking = |scale: f32| {
            let mut idx = FlatIndex::new(dim, Metric::Cosine);
            for (id, v) in &rows {
                idx.insert(*id, &v.iter().map(|x| x * scale).collect::<Vec<f32>>());
            }
            let q: Vec<f32> = q.iter().map(|x| x * scale).collect();
            idx.search(&q, 20, &|_| true)
        };
        let at_one = ranking(1.0);
        for scale in [1e30f32, 1e-30, 1e38] {
            let got = ranking(scale);
            let ids = |n: &[Neighbor]| n.iter().map(|n| n.id).collect::<Vec<u64>>();
            assert_eq!(ids(&got), ids(&at_one), "scale {scale}");
            for (g, a) in got.iter().zip(&at_one) {
                assert!((g.distance - a.distance).abs() < 1e-5, "scale {scale}: {g:?} vs {a:?}");
            }
        }
        for v in [[3e38f32, 3e38], [1e-40, 1e-40]] {
            let mut v = v;
            normalize(&mut v);
            assert!((v[0] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6, "{v:?}");
        }
    }

    #[test]
    fn ties_break_by_id_and_filter_is_inside_the_scan() {
        let mut idx = FlatIndex::new(2, Metric::L2);
        for id in [5u64, 3, 9, 1] {
            idx.insert(id, &[1.0, 1.0]);
        }
        idx.insert(7, &[0.0, 0.0]);
        let ids: Vec<u64> = idx.search(&[1.0, 1.0], 3, &|_| true).iter().map(|n| n.id).collect();
        assert_eq!(ids, vec![1, 3, 5]);
        // Only odd ids above 4: a post-filter of the top-3 would return just [5].
        let ids: Vec<u64> = idx.search(&[1.0, 1.0], 3, &|id| id > 4).iter().map(|n| n.id).collect();
        assert_eq!(ids, vec![5, 9, 7]);
    }

    #[test]
    fn remove_keeps_the_remaining_rows_searchable() {
        let mut idx = FlatIndex::new(1, Metric::L2);
        for id in 1..=4u64 {
            idx.insert(id, &[id as f32]);
        }
        assert!(idx.remove(2));
        assert!(!idx.remove(2));
        let got: Vec<(u64, f32)> = idx.search(&[0.0], 10, &|_| true).iter().map(|n| (n.id, n.distance)).collect();
        assert_eq!(got, vec![(1, 1.0), (3, 3.0), (4, 4.0)]);
    }
}
