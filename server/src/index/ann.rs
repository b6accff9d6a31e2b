//! The HNSW side of a [`super::FlatIndex`] (the flat index calls it with its rows): rows are appended, never moved, and linked into the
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

    /// A node for the row just appended, not linked yet.
    pub(super) fn push_node(&mut self) {
        self.graph.push_node();
    }

    /// Rows `0..linked()` are in the graph.
    pub fn linked(&self) -> usize {
        self.linked.load(Ordering::Acquire)
    }

    /// Takes the link job if rows below `rows` are unlinked and no job holds it.
    pub fn claim(&self, rows: usize) -> bool {
        self.linked() < rows && self.busy.compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire).is_ok()
    }

    /// Links the next batch of the tail of `space`'s `rows` on the link pool (`threads`
    /// workers, fixed by the first call); returns how many rows it linked. Only the
    /// claimant calls it (so batches never overlap).
    pub fn step(&self, space: &Space, rows: usize, threads: usize) -> usize {
        use rayon::prelude::*;
        let from = self.linked();
        let to = (from + BATCH).min(rows);
        let link = |r: usize| self.graph.insert(space, r as u32);
        match link_pool(threads) {
            // One node per task: each insert is a whole graph search, far above rayon's overhead.
            Some(pool) => pool.install(|| (from..to).into_par_iter().with_max_len(1).for_each(link)),
            None => (from..to).for_each(link),
        }
        self.linked.store(to, Ordering::Release);
        to - from
    }

    /// Gives the link job back.
    pub fn release(&self) {
        self.busy.store(false, Ordering::Release);
    }

    /// The graph's best `ef` among its first `linked` nodes that `ok` accepts: (node, distance).
    pub fn search(
        &self,
        space: &Space,
        q: &[f32],
        k: usize,
        ef: usize,
        linked: u32,
        ok: &dyn Fn(u32) -> bool,
    ) -> Vec<(u32, f32)> {
        self.graph.search(space, q, k, ef, linked, ok)
    }

    /// Holds the link job exactly when `old` does (an index taking `old`'s place).
    pub(super) fn take_claim_of(&self, old: &Ann) {
        self.busy.store(old.busy.load(Ordering::Acquire), Ordering::Release);
    }
}
