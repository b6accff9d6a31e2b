//! Pure algorithms for re-ranking: descriptor matching, robust model fitting and
//! Super-feature matching. Functions take slices and return numbers; nothing here knows
//! about storage, transport or the engine. Randomness is seeded by the caller.

pub mod homography;
pub mod matching;
pub mod ransac;
pub mod rigid;
pub mod superfeatures;
pub mod svd;

pub use ransac::{Fit, RansacParams};

/// Whether this CPU has AVX-512F (std caches the answer). The hot loops are written
/// once in plain Rust; where this holds, a `#[target_feature]` copy of the same code
/// runs, which the compiler vectorises 16 lanes wide.
pub(crate) fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}
