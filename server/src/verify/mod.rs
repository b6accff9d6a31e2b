//! Pure algorithms for re-ranking: descriptor matching, robust model fitting and
//! Super-feature matching. Functions take slices and return numbers; nothing here knows
//! about storage, transport or the engine.
