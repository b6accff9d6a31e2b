//! The query pools, and the rule that keeps them from deadlocking (ARCHITECTURE.md,
//! "Locks and pools").
//!
//! A rayon worker that waits for the other half of a `join` runs whatever job is queued
//! meanwhile. So a job that waits for a map lock can end up on the stack of a worker
//! whose own caller holds that lock's read guard, and never finish: the freeze of issue
//! 22 (a spatial rebuild waited for the write lock on the pool that a scan, holding the
//! read guard, was waiting for). The rule: **no pool job takes an engine lock**. Pool jobs
//! get borrowed data from their caller and touch only the store, which never waits for
//! a map lock. Every map and catalog lock asserts it is not taken on a pool worker
//! ([`assert_off_pool`]), so a violation fails the first test that reaches it.
//!
//! Two pools, so a thread that holds a map's read guard while it waits (a scan) waits
//! only for other scans — short, compute only — and never behind re-ranking, whose jobs
//! read the store and run up to the query timeout.

use std::cell::Cell;

thread_local! {
    static ON_POOL: Cell<bool> = const { Cell::new(false) };
}

/// True on a worker thread of either query pool.
pub(crate) fn on_pool() -> bool {
    ON_POOL.with(Cell::get)
}

/// Panics in debug builds when `lock` is about to be taken on a pool worker (see the
/// module doc); release builds skip the check.
#[track_caller]
pub(crate) fn assert_off_pool(lock: &str) {
    debug_assert!(!on_pool(), "{lock} taken on a query-pool worker: pool jobs must take no engine lock");
}

pub(super) struct Pools {
    /// Parallel exact scans: the caller holds the map's read guard while it waits.
    scan: rayon::ThreadPool,
    /// Re-ranking: each candidate reads its local features from the store and is scored.
    rerank: rayon::ThreadPool,
}

impl Pools {
    pub fn new(threads: usize) -> Result<Pools, String> {
        let build = |name: &'static str| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads.max(1))
                .thread_name(move |i| format!("placedb-{name}-{i}"))
                .start_handler(|_| ON_POOL.with(|c| c.set(true)))
                .build()
                .map_err(|e| format!("cannot start the {name} threads: {e}"))
        };
        Ok(Pools { scan: build("scan")?, rerank: build("rerank")? })
    }

    /// Runs a scan on the scan pool. `f` must take no engine lock.
    pub fn scan<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.scan.install(f)
    }

    /// Runs re-ranking on the re-rank pool. `f` must take no engine lock, and the caller
    /// holds none (it may wait behind other queries' re-ranking).
    pub fn rerank<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.rerank.install(f)
    }

    /// Threads per pool (`--query-threads`).
    pub fn threads(&self) -> usize {
        self.scan.current_num_threads()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn workers_are_marked_and_callers_are_not() {
        let pools = Pools::new(2).unwrap();
        assert!(!on_pool());
        assert!(pools.scan(on_pool));
        assert!(pools.rerank(on_pool));
    }

    #[test]
    #[should_panic(expected = "taken on a query-pool worker")]
    #[cfg(debug_assertions)]
    fn a_lock_taken_on_a_worker_fails_loudly() {
        let pools = Pools::new(1).unwrap();
        // rayon hands a worker's panic back to the caller of `install`.
        pools.scan(|| assert_off_pool("a map lock"));
    }
}
