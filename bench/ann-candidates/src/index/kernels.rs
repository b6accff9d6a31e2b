//! The server's kernels (`server/src/index/kernels.rs`, compiled in unchanged); `distance`,
//! which the graph calls, also counts its calls per thread, so a run reports distance
//! evaluations per query beside FAISS's `hnsw_stats.ndis`.

// `kernels/real.rs` is a link to the server's file.
#[allow(dead_code)]
mod real;
pub use real::*;

thread_local! {
    pub static EVALS: std::cell::Cell<u64> = const { std::cell::Cell::new(0) };
}

#[inline]
pub fn distance(metric: crate::model::Metric, q: &[f32], row: &[f32]) -> f32 {
    EVALS.with(|c| c.set(c.get() + 1));
    real::distance(metric, q, row)
}
