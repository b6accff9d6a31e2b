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
