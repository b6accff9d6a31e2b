//! The HNSW side of a [`FlatIndex`]: rows are appended, never moved, and linked into the
//! graph by a background job in short batches, each under the map's read lock (queries
//! go on; a writer waits at most one batch). Rows not linked yet — the tail — are scanned
//! exactly by every ANN query, so a new place is found the moment its write returns.
//!
//! A removed row stays in the graph, marked dead: it still routes searches but is never
//! returned, so deletes need no relinking. Once dead rows pass a share of the index the
//! live ones are rebuilt into a fresh index off the lock (`compact.rs`), which then takes
//! the old one's place.
//!
//! Linking runs on one persistent pool (`placedb-graph-N`), so its threads and their
//! visited tables live across batches. Its jobs take no engine lock, so a linking thread
//! may hold the map's read guard while it waits for them (ARCHITECTURE.md, "Locks and pools").

use super::hnsw::{Graph, Space};
use super::{FlatIndex, Neighbor, TopK, DEAD};
use crate::model::IndexSpec;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

/// Nodes linked per batch of the job (one read-lock hold, tens of ms at 1M rows).
const BATCH: usize = 128;

/// The process's graph-linking threads, started on first use with `threads` workers
/// (`None` if they could not start: the caller links on its own thread then). Its jobs
/// only insert nodes (HNSW stripe locks, never an engine lock).
fn link_pool(threads: usize) -> Option<&'static rayon::ThreadPool> {
    static POOL: std::sync::OnceLock<Option<rayon::ThreadPool>> = std::sync::OnceLock::new();
    POOL.get_or_init(|| {
        let built = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.clamp(1, 64))
            .thread_name(|i| format!("placedb-graph-{i}"))
            .build();
        built.map_err(|e| tracing::error!(error = %e, "cannot start graph-linking threads; linking on one")).ok()
    })
    .as_ref()
}

pub struct Ann {
    pub(super) spec: IndexSpec,
    graph: Graph,
    /// Rows `0..linked` are in the graph; the rest is the tail.
    linked: AtomicUsize,
    /// A link job is running (at most one per index).
    busy: AtomicBool,
}

impl std::fmt::Debug for Ann {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Ann {{ nodes: {}, linked: {} }}", self.graph.nodes(), self.linked.load(Ordering::Relaxed))
    }
}

impl Ann {
    pub fn new(spec: &IndexSpec) -> Self {
        Ann {
            spec: *spec,
            graph: Graph::new(spec.m as usize, spec.ef_construction as usize, 0x0070_6c61_6365_6462),
            linked: AtomicUsize::new(0),
            busy: AtomicBool::new(false),
        }
    }

    pub fn bytes(&self) -> usize {
        self.graph.bytes()
    }

    /// Holds the link job exactly when `old` does (an index taking `old`'s place).
    pub(super) fn take_claim_of(&self, old: &Ann) {
        self.busy.store(old.busy.load(Ordering::Acquire), Ordering::Release);
    }
}

impl FlatIndex {
    /// Insert or replace for an index with a graph: the row is appended (a replaced
    /// place's old row dies), and the graph gets an unlinked node for it.
    pub(super) fn append_stable(&mut self, id: u64, row: &[f32]) {
        if let Some(old) = self.row_of.remove(&id) {
            self.ids[old] = DEAD;
        }
        self.row_of.insert(id, self.ids.len());
        self.ids.push(id);
        super::pages::reserve(&mut self.data, row.len());
        self.data.extend_from_slice(row);
        if let Some(ann) = &mut self.ann {
            ann.graph.push_node();
        }
    }

    /// `(linked rows, all rows)` for an index with a graph.
    pub fn ann_coverage(&self) -> Option<(usize, usize)> {
        self.ann.as_ref().map(|a| (a.linked.load(Ordering::Acquire), self.ids.len()))
    }

    /// Takes the index's link job if there are unlinked rows and no job holds it.
    pub fn ann_claim(&self) -> bool {
        let Some(a) = &self.ann else { return false };
        a.linked.load(Ordering::Acquire) < self.ids.len()
            && a.busy.compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire).is_ok()
    }

    /// Links the next batch of the tail on the link pool (`threads` workers, fixed by the
    /// first call); returns how many rows it linked. Only the claimant calls it (so
    /// batches never overlap).
    pub fn ann_step(&self, threads: usize) -> usize {
        use rayon::prelude::*;
        let Some(a) = &self.ann else { return 0 };
        let from = a.linked.load(Ordering::Acquire);
        let to = (from + BATCH).min(self.ids.len());
        let space = Space { data: &self.data, dim: self.dim, metric: self.metric };
        let link = |r: usize| a.graph.insert(&space, r as u32);
        match link_pool(threads) {
            // One node per task: each insert is a whole graph search, far above rayon's overhead.
            Some(pool) => pool.install(|| (from..to).into_par_iter().with_max_len(1).for_each(link)),
            None => (from..to).for_each(link),
        }
        a.linked.store(to, Ordering::Release);
        to - from
    }

    /// Gives the link job back.
    pub fn ann_release(&self) {
        if let Some(a) = &self.ann {
            a.busy.store(false, Ordering::Release);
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
        let linked = a.linked.load(Ordering::Acquire).min(self.ids.len());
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
        for (node, distance) in a.graph.search(&space, &q, k, ef, linked as u32, walk_ok) {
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
