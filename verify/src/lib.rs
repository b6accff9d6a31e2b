//! Pure algorithms for re-ranking: descriptor matching, robust model fitting and
//! Super-feature matching. Functions take slices and return numbers; nothing here knows
//! about storage, transport or the engine. Randomness is seeded by the caller.

pub mod alignment;
pub mod budget;
pub mod clique;
pub mod decide;
pub mod fpfh;
pub mod grid;
pub mod homography;
pub mod icp;
pub mod loop_sim;
pub mod loops;
pub mod matching;
pub mod pcm;
pub mod posegraph;
pub mod ransac;
pub mod rigid;
pub mod scan_context;
pub mod se3;
pub mod sim;
pub mod superfeatures;
pub mod svd;

pub use ransac::{Fit, RansacParams};

/// Whether the AVX-512 code paths run: the CPU has AVX-512F and `PLACEDB_PORTABLE` is
/// not set (both read once). The hot loops are written once in plain Rust; where this
/// holds, a `#[target_feature]` copy of the same code runs, which the compiler
/// vectorises 16 lanes wide, and descriptor matching uses its fused kernel. Setting
/// `PLACEDB_PORTABLE=1` forces the portable paths everywhere, to compare backends or
/// rule one out.
pub fn avx512() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var_os("PLACEDB_PORTABLE").is_none() && detected())
}

fn detected() -> bool {
    #[cfg(target_arch = "x86_64")]
    return std::is_x86_feature_detected!("avx512f");
    #[cfg(not(target_arch = "x86_64"))]
    false
}
