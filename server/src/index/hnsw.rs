//! A hierarchical navigable small-world graph (Malkov & Yashunin, 2018) over a channel's
//! rows, for approximate top-k on large maps.
//!
//! Nodes are row numbers of the [`super::FlatIndex`] that owns the graph, and the vectors
//! are that index's rows: the graph adds only its links (layer 0: `2m` per node in one
//! flat array; upper layers, which hold ~1/m of the nodes, a short list each). Links are
//! atomics and every writer takes a striped lock on the node it rewrites, so nodes are
//! inserted in parallel while queries read the same graph under the map's read lock.
//! Readers take no lock on layer 0: a list being rewritten may read as a mix of old and
//! new entries, every one of them a real node, which only changes the path a search takes.
//!
//! Filters act on results, not on the walk: a search steps through every node but keeps
//! only those `ok` accepts, so a filtered answer holds eligible places only. With few
//! eligible nodes the walk grows long; the planner sends such queries to the exact scan.

use crate::model::Metric;
use std::cell::RefCell;
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicU32, Ordering::Relaxed};
use std::sync::Mutex;

/// Levels above 0 a node may have (a node's level is geometric with ratio 1/m).
const MAX_LEVEL: usize = 16;
/// Striped writer locks: a node's list is rewritten under `locks[node % STRIPES]`.
const STRIPES: usize = 4096;

/// The rows a graph links: a row-major matrix, stored ready to compare as in `FlatIndex`.
#[derive(Clone, Copy)]
pub struct Space<'a> {
    pub data: &'a [f32],
    pub dim: usize,
    pub metric: Metric,
}

impl Space<'_> {
    #[inline]
    pub fn row(&self, node: u32) -> &[f32] {
        let r = node as usize;
        &self.data[r * self.dim..(r + 1) * self.dim]
    }

    /// The ranking distance (squared for L2), as the exact scan computes it.
    #[inline]
    pub fn dist(&self, q: &[f32], node: u32) -> f32 {
        super::kernels::distance(self.metric, q, self.row(node))
    }
}

/// (distance, node), ordered by distance then node.
#[derive(Clone, Copy, PartialEq)]
struct Cand(f32, u32);
impl Eq for Cand {}
impl PartialOrd for Cand {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Cand {
    fn cmp(&self, o: &Self) -> Ordering {
        self.0.total_cmp(&o.0).then(self.1.cmp(&o.1))
    }
}

thread_local! {
    /// Per thread: a one-byte mark per node and the current mark, so a search needs no
    /// allocation and clears the table only every 255th time. One byte, not four: at 1M
    /// nodes the table is 1 MiB and stays in the core's L2 beside the walk's rows.
    static VISITED: RefCell<(Vec<u8>, u8)> = const { RefCell::new((Vec::new(), 0)) };
}

/// A search's visited set: the thread's marks and this search's mark.
struct Visited<'a> {
    marks: &'a mut [u8],
    mark: u8,
}

impl Visited<'_> {
    /// Marks `node`; true the first time this search sees it.
    #[inline]
    fn first_visit(&mut self, node: u32) -> bool {
        let slot = &mut self.marks[node as usize];
        let new = *slot != self.mark;
        *slot = self.mark;
        new
    }
}

/// Runs `f` with a fresh visited set over `n` nodes.
fn with_visited<R>(n: usize, f: impl FnOnce(&mut Visited) -> R) -> R {
    VISITED.with(|cell| {
        let mut guard = cell.borrow_mut();
        let (marks, mark) = &mut *guard;
        if marks.len() < n {
            marks.resize(n, 0);
        }
        *mark = mark.wrapping_add(1);
        if *mark == 0 {
            marks.fill(0);
            *mark = 1;
        }
        f(&mut Visited { marks, mark: *mark })
    })
}

/// The graph's links. `m` links per node on upper layers, `2m` on layer 0.
pub struct Graph {
    m: usize,
    ef_construction: usize,
    seed: u64,
    /// Per node `1 + 2m` slots: the count, then the neighbours.
    links0: Vec<AtomicU32>,
    /// Per node, its lists on layers 1..=level (empty for most nodes).
    upper: Vec<Box<[Mutex<Vec<u32>>]>>,
    /// How many upper-layer lists exist and how many links they hold, kept as they change
    /// so [`Graph::bytes`] (read by every `/metrics` scrape) need not visit every node.
    upper_lists: usize,
    upper_links: std::sync::atomic::AtomicUsize,
    locks: Box<[Mutex<()>]>,
    /// The entry node and its level; `None` until the first node is linked.
    entry: Mutex<Option<(u32, usize)>>,
}

impl Graph {
    pub fn new(m: usize, ef_construction: usize, seed: u64) -> Self {
        Graph {
            m: m.max(2),
            ef_construction: ef_construction.max(1),
            seed,
            links0: Vec::new(),
            upper: Vec::new(),
            upper_lists: 0,
            upper_links: std::sync::atomic::AtomicUsize::new(0),
            locks: (0..STRIPES).map(|_| Mutex::new(())).collect(),
            entry: Mutex::new(None),
        }
    }

    fn stride(&self) -> usize {
        1 + 2 * self.m
    }

    pub fn nodes(&self) -> usize {
        self.upper.len()
    }

    /// A node's level: geometric with ratio 1/m, from a hash of the node and the seed, so
    /// a rebuild of the same rows gives the same levels.
    fn level_of(&self, node: u32) -> usize {
        let mut z = (u64::from(node) ^ self.seed).wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        let u = ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64; // (0, 1]
        ((-u.ln() / (self.m as f64).ln()) as usize).min(MAX_LEVEL)
    }

    /// Makes room for the next node (unlinked until [`Graph::insert`] runs on it).
    pub fn push_node(&mut self) {
        let node = self.upper.len() as u32;
        let level = self.level_of(node);
        let stride = self.stride();
        super::pages::reserve(&mut self.links0, stride);
        self.links0.extend((0..stride).map(|_| AtomicU32::new(0)));
        self.upper.push((0..level).map(|_| Mutex::new(Vec::new())).collect());
        self.upper_lists += level;
    }

    /// Bytes of links (for memory reports).
    pub fn bytes(&self) -> usize {
        self.links0.len() * 4
            + self.upper.len() * std::mem::size_of::<Box<[Mutex<Vec<u32>>]>>()
            + self.upper_lists * std::mem::size_of::<Mutex<Vec<u32>>>()
            + self.upper_links.load(Relaxed) * 4
    }

    fn neighbours(&self, node: u32, level: usize, out: &mut Vec<u32>) {
        out.clear();
        if level == 0 {
            let base = node as usize * self.stride();
            let n = (self.links0[base].load(Relaxed) as usize).min(2 * self.m);
            out.extend((0..n).map(|i| self.links0[base + 1 + i].load(Relaxed)));
        } else if let Some(list) = self.upper[node as usize].get(level - 1) {
            out.extend_from_slice(&list.lock().unwrap_or_else(|e| e.into_inner()));
        }
    }

    /// Rewrites a list; the caller holds the node's stripe lock.
    fn set_neighbours(&self, node: u32, level: usize, list: &[u32]) {
        if level == 0 {
            let base = node as usize * self.stride();
            for (i, &n) in list.iter().take(2 * self.m).enumerate() {
                self.links0[base + 1 + i].store(n, Relaxed);
            }
            self.links0[base].store(list.len().min(2 * self.m) as u32, Relaxed);
        } else if let Some(l) = self.upper[node as usize].get(level - 1) {
            let mut held = l.lock().unwrap_or_else(|e| e.into_inner());
            self.upper_links.fetch_sub(held.len(), Relaxed);
            self.upper_links.fetch_add(list.len(), Relaxed);
            *held = list.to_vec();
        }
    }

    fn greedy(&self, s: &Space, q: &[f32], mut cur: Cand, level: usize, buf: &mut Vec<u32>) -> Cand {
        loop {
            let mut moved = false;
            self.neighbours(cur.1, level, buf);
            for &n in buf.iter() {
                let c = Cand(s.dist(q, n), n);
                if c < cur {
                    cur = c;
                    moved = true;
                }
            }
            if !moved {
                return cur;
            }
        }
    }

    /// Best-first search of one layer from `entries`: up to `ef` nodes that `ok` accepts,
    /// best first. Every node is walked through; only accepted ones are kept.
    fn search_layer(
        &self,
        s: &Space,
        q: &[f32],
        entries: &[Cand],
        ef: usize,
        level: usize,
        ok: impl Fn(u32) -> bool,
    ) -> Vec<Cand> {
        with_visited(self.nodes(), |visited| {
            let mut frontier: BinaryHeap<std::cmp::Reverse<Cand>> = BinaryHeap::new();
            let mut best: BinaryHeap<Cand> = BinaryHeap::with_capacity(ef + 1);
            for &e in entries {
                if visited.first_visit(e.1) {
                    frontier.push(std::cmp::Reverse(e));
                    if ok(e.1) {
                        best.push(e);
                    }
                }
            }
            while best.len() > ef {
                best.pop();
            }
            let mut buf = Vec::with_capacity(2 * self.m);
            while let Some(std::cmp::Reverse(c)) = frontier.pop() {
                if best.len() >= ef && best.peek().is_some_and(|w| c.0 > w.0) {
                    break;
                }
                // The next node to expand is most likely the frontier's best now: ask for
                // its links while this one's rows are scored.
                if let Some(std::cmp::Reverse(next)) = frontier.peek() {
                    self.prefetch_links(next.1, level);
                }
                self.neighbours(c.1, level, &mut buf);
                buf.retain(|&n| (n as usize) < self.nodes() && visited.first_visit(n));
                // The walk is bound by memory latency (random 1 KB rows): ask for the first
                // line of every new neighbour, and for whole rows `ROWS_AHEAD` rows before they
                // are scored, so several rows' loads overlap.
                buf.iter().for_each(|&n| prefetch(s.row(n).as_ptr().cast()));
                buf.iter().take(ROWS_AHEAD).for_each(|&n| prefetch_rest(s.row(n)));
                for (i, &n) in buf.iter().enumerate() {
                    if let Some(&later) = buf.get(i + ROWS_AHEAD) {
                        prefetch_rest(s.row(later));
                    }
                    let d = Cand(s.dist(q, n), n);
                    let worst = best.peek().map_or(f32::INFINITY, |w| w.0);
                    if best.len() < ef || d.0 < worst {
                        frontier.push(std::cmp::Reverse(d));
                        if ok(n) {
                            best.push(d);
                            if best.len() > ef {
                                best.pop();
                            }
                        }
                    }
                }
            }
            best.into_sorted_vec()
        })
    }

    /// Asks for the cache lines of a node's list on `level` (layer 0: in `links0`).
    #[inline]
    fn prefetch_links(&self, node: u32, level: usize) {
        if level == 0 {
            let base = node as usize * self.stride();
            if let Some(slots) = self.links0.get(base..base + self.stride()) {
                let p = slots.as_ptr().cast::<u8>();
                for off in (0..std::mem::size_of_val(slots)).step_by(64) {
                    prefetch(p.wrapping_add(off));
                }
            }
        }
    }

    /// The heuristic of the paper's algorithm 4: take candidates best first, keeping one
    /// only if it is closer to the base than to every one kept, so links spread out; with
    /// `refill`, fill the free slots with the nearest of those passed over (the paper's
    /// `keepPrunedConnections`). A new node's own lists are refilled (more links recall
    /// more per unit of `ef`); a neighbour's list pruned to take a back-link is not, so the
    /// next back-links are appended without another prune. Refilling those made every
    /// back-link a full O(m²) prune and the build 3.75× slower (100k × 256, m = 32: 89.7 s
    /// against 23.9 s); refilling them to 3/4 raised recall at small `ef` but lowered it at
    /// the `ef` that reach 0.98 (1M: 0.972 against 0.980 at ef 128), and made each step
    /// slower (`bench/ann-candidates`, `docs/bench/ann.md`).
    fn select(&self, s: &Space, sorted: &[Cand], keep: usize, refill: bool) -> Vec<u32> {
        let mut kept: Vec<Cand> = Vec::with_capacity(keep);
        let mut passed: Vec<Cand> = Vec::new();
        for &c in sorted {
            if kept.len() >= keep {
                break;
            }
            let row = s.row(c.1);
            if kept.iter().all(|k| s.dist(row, k.1) > c.0) {
                kept.push(c);
            } else {
                passed.push(c);
            }
        }
        if refill {
            let free = keep - kept.len();
            kept.extend(passed.into_iter().take(free));
        }
        kept.into_iter().map(|c| c.1).collect()
    }

    /// Links `node` (already pushed, its row in `s`). Safe to call for many nodes at once.
    pub fn insert(&self, s: &Space, node: u32) {
        let q = s.row(node);
        let level = self.upper[node as usize].len();
        let entry = *self.entry.lock().unwrap_or_else(|e| e.into_inner());
        let Some((ep, top)) = entry else {
            let mut e = self.entry.lock().unwrap_or_else(|e| e.into_inner());
            if e.is_none() {
                *e = Some((node, level));
                return;
            }
            drop(e);
            return self.insert(s, node);
        };
        let mut buf = Vec::new();
        let mut cur = Cand(s.dist(q, ep), ep);
        for l in (level + 1..=top).rev() {
            cur = self.greedy(s, q, cur, l, &mut buf);
        }
        let mut entries = vec![cur];
        for l in (0..=level.min(top)).rev() {
            let found = self.search_layer(s, q, &entries, self.ef_construction, l, |n| n != node);
            let cap = if l == 0 { 2 * self.m } else { self.m };
            let chosen = self.select(s, &found, cap, true);
            {
                let _g = self.locks[node as usize % STRIPES].lock().unwrap_or_else(|e| e.into_inner());
                self.set_neighbours(node, l, &chosen);
            }
            for &n in &chosen {
                let _g = self.locks[n as usize % STRIPES].lock().unwrap_or_else(|e| e.into_inner());
                self.neighbours(n, l, &mut buf);
                if buf.contains(&node) {
                    continue;
                }
                buf.push(node);
                if buf.len() > cap {
                    let base = s.row(n);
                    let mut c: Vec<Cand> = buf.iter().map(|&x| Cand(s.dist(base, x), x)).collect();
                    c.sort_unstable();
                    let pruned = self.select(s, &c, cap, false);
                    self.set_neighbours(n, l, &pruned);
                } else {
                    self.set_neighbours(n, l, &buf);
                }
            }
            if !found.is_empty() {
                entries = found;
            }
        }
        if level > top {
            let mut e = self.entry.lock().unwrap_or_else(|e| e.into_inner());
            if e.is_none_or(|(_, t)| level > t) {
                *e = Some((node, level));
            }
        }
    }

    /// Up to `k` nodes below `limit` that `ok` accepts, nearest first with their ranking
    /// distances; `ef` (≥ k) trades time for recall.
    pub fn search(
        &self,
        s: &Space,
        q: &[f32],
        k: usize,
        ef: usize,
        limit: u32,
        ok: &dyn Fn(u32) -> bool,
    ) -> Vec<(u32, f32)> {
        let entry = *self.entry.lock().unwrap_or_else(|e| e.into_inner());
        let Some((ep, top)) = entry else { return Vec::new() };
        let mut buf = Vec::new();
        let mut cur = Cand(s.dist(q, ep), ep);
        for l in (1..=top).rev() {
            cur = self.greedy(s, q, cur, l, &mut buf);
        }
        let found = self.search_layer(s, q, &[cur], ef.max(k), 0, |n| n < limit && ok(n));
        found.into_iter().take(k).map(|c| (c.1, c.0)).collect()
    }
}

/// Rows prefetched whole before they are scored. At 1M rows the graph-only bench
/// (`bench/ann-candidates`) measured ef 128 p50 311–324 µs with 2 against 355 µs with 1
/// (the next row only) and 369–400 µs with 3.
const ROWS_AHEAD: usize = 2;

/// Prefetches every cache line of `row` after the first.
#[inline]
fn prefetch_rest(row: &[f32]) {
    let p = row.as_ptr().cast::<u8>();
    for off in (64..std::mem::size_of_val(row)).step_by(64) {
        prefetch(p.wrapping_add(off));
    }
}

/// A hint to start loading the cache line at `p` (a no-op off x86-64).
#[inline]
fn prefetch(p: *const u8) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetching is a hint; it never faults, even on a bad address, and SSE
    // (which has it) is part of baseline x86-64.
    unsafe {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        _mm_prefetch::<_MM_HINT_T0>(p.cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

#[cfg(test)]
mod tests;
