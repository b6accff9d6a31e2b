//! The RANSAC loop shared by the homography and rigid estimators: seeded minimal
//! samples, a cheap sample check before solving, adaptive iteration count from the best
//! inlier ratio, and local optimisation (re-fit on the inliers) whenever the best model
//! improves (LO-RANSAC, Chum et al.).

use rand::{rngs::StdRng, Rng, SeedableRng};

/// Knobs of one robust fit.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacParams {
    /// Inlier residual bound, in keypoint units (pixels, metres, voxels).
    pub threshold: f64,
    /// Probability of having drawn at least one all-inlier sample when stopping.
    pub confidence: f64,
    /// Upper bound on samples drawn.
    pub max_iterations: usize,
    pub seed: u64,
}

impl RansacParams {
    pub fn new(threshold: f64, seed: u64) -> Self {
        RansacParams { threshold, confidence: 0.995, max_iterations: 2000, seed }
    }
}

/// A fitted model and the indices of its inliers.
#[derive(Clone, Debug, PartialEq)]
pub struct Fit<M> {
    pub model: M,
    pub inliers: Vec<usize>,
}

/// One model family (homography, rigid transform) as the loop needs it.
pub trait Estimator {
    type Model: Copy;
    /// Points in a minimal sample.
    const SAMPLE: usize;
    /// Whether a minimal sample can possibly give a sound model; rejects degenerate or
    /// impossible samples before the (costlier) solve.
    fn sample_ok(&self, sample: &[usize]) -> bool;
    /// A model from the given correspondences (a minimal sample or a larger inlier set).
    fn fit(&self, idx: &[usize]) -> Option<Self::Model>;
    /// Squared residual of correspondence `i` under `m` (∞ when undefined).
    fn residual2(&self, m: &Self::Model, i: usize) -> f64;
    /// Number of correspondences.
    fn correspondences(&self) -> usize;
}

/// Samples needed so that, with inlier ratio `w`, an all-inlier sample of size `s` has
/// been drawn with probability `confidence`.
pub fn needed_iterations(w: f64, s: usize, confidence: f64, cap: usize) -> usize {
    if w >= 1.0 {
        return 1;
    }
    let p_good = w.powi(s as i32);
    if p_good <= f64::EPSILON {
        return cap;
    }
    let n = (1.0 - confidence).ln() / (1.0 - p_good).ln();
    if n.is_finite() {
        (n.ceil() as usize).clamp(1, cap)
    } else {
        cap
    }
}

fn inliers_of<E: Estimator>(e: &E, m: &E::Model, t2: f64) -> Vec<usize> {
    (0..e.correspondences()).filter(|&i| e.residual2(m, i) <= t2).collect()
}

/// Most correspondences a local-optimisation re-fit uses: an evenly spread subset, as in
/// LO-RANSAC' (Lebeda et al. 2012), keeps each inner fit cheap; the final re-fit after
/// the loop uses every inlier.
const LO_MAX_POINTS: usize = 64;

fn spread(idx: &[usize], max: usize) -> Vec<usize> {
    if idx.len() <= max {
        return idx.to_vec();
    }
    (0..max).map(|k| idx[k * idx.len() / max]).collect()
}

/// Re-fits on (a subset of) the inliers while that does not lose support, for a few
/// rounds: a least-squares model beats the minimal sample's even at equal count.
fn local_optimise<E: Estimator>(e: &E, mut best: Fit<E::Model>, t2: f64, max_points: usize) -> Fit<E::Model> {
    for _ in 0..4 {
        let Some(m) = e.fit(&spread(&best.inliers, max_points)) else { break };
        let inl = inliers_of(e, &m, t2);
        if inl.len() < best.inliers.len() {
            break;
        }
        let grew = inl.len() > best.inliers.len();
        best = Fit { model: m, inliers: inl };
        if !grew {
            break;
        }
    }
    best
}

/// Runs RANSAC; `None` when there are fewer correspondences than a minimal sample or
/// no sample gave a model.
pub fn run<E: Estimator>(e: &E, p: &RansacParams) -> Option<Fit<E::Model>> {
    let n = e.correspondences();
    if n < E::SAMPLE {
        return None;
    }
    let t2 = p.threshold * p.threshold;
    let mut rng = StdRng::seed_from_u64(p.seed);
    let mut best: Option<Fit<E::Model>> = None;
    let mut needed = p.max_iterations;
    let mut sample = [0usize; 8];
    let sample = &mut sample[..E::SAMPLE];
    let mut it = 0;
    while it < needed.min(p.max_iterations) {
        it += 1;
        for k in 0..E::SAMPLE {
            sample[k] = loop {
                let c = rng.random_range(0..n);
                if !sample[..k].contains(&c) {
                    break c;
                }
            };
        }
        if !e.sample_ok(sample) {
            continue;
        }
        let Some(m) = e.fit(sample) else { continue };
        // Count with early exit: stop once this model cannot beat the best one.
        let best_len = best.as_ref().map_or(0, |b| b.inliers.len());
        let mut count = 0;
        for i in 0..n {
            if e.residual2(&m, i) <= t2 {
                count += 1;
            } else if count + (n - i - 1) <= best_len {
                break;
            }
        }
        if count <= best_len {
            continue;
        }
        let fit = local_optimise(e, Fit { model: m, inliers: inliers_of(e, &m, t2) }, t2, LO_MAX_POINTS);
        needed = needed_iterations(fit.inliers.len() as f64 / n as f64, E::SAMPLE, p.confidence, p.max_iterations);
        best = Some(fit);
    }
    best.map(|b| local_optimise(e, b, t2, usize::MAX))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iteration_count_follows_the_textbook_formula() {
        // 50 % inliers, 4-point samples, 99.5 %: log(0.005) / log(1 − 0.0625) = 82.1.
        assert_eq!(needed_iterations(0.5, 4, 0.995, 2000), 83);
        assert_eq!(needed_iterations(0.0, 4, 0.995, 2000), 2000);
        assert_eq!(needed_iterations(1.0, 3, 0.995, 2000), 1);
        assert_eq!(needed_iterations(0.01, 4, 0.995, 2000), 2000);
    }
}
