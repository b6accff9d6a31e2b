//! placedb's kernels and graph, compiled from the server's own files: `hnsw.rs`,
//! `pages.rs` and `kernels/real.rs` are links to `server/src/index/`, and `kernels.rs`
//! wraps the real kernels to count distance evaluations.

pub mod kernels;
pub use kernels::dot;

#[allow(dead_code)]
mod pages;

#[allow(dead_code)]
pub mod hnsw;
