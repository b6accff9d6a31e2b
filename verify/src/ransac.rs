//! The RANSAC loop shared by the homography and rigid estimators: seeded minimal
//! samples, a cheap sample check before solving, adaptive iteration count from the best
//! inlier ratio, and local optimisation (re-fit on the inliers) whenever the best model
//! improves (LO-RANSAC, Chum et al.).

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
    /// Fewest inliers for a model to count: smaller record supports are neither refined
    /// nor reported (a minimal sample always fits itself).
    const MIN_SUPPORT: usize;
    /// Squared residual of every correspondence under `m` into `out` (∞ where
    /// undefined), and how many are within `t2`. One pass over all points, so
    /// implementations can vectorise it.
    fn residuals2(&self, m: &Self::Model, t2: f32, out: &mut [f32]) -> usize;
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

/// SplitMix64 (Steele, Lea & Flood 2014): a seeded, tiny, fast generator for sample
/// indices. A wrong candidate draws 8000 indices per modality; a cryptographic
/// generator cost more than the rest of its sampling.
struct SplitMix64(u64);

/// SplitMix64's finaliser: a bijective 64-bit mix, also used to derive seeds.
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

impl SplitMix64 {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix64(self.0)
    }

    /// Uniform in `0..n` by multiply-high (Lemire); the bias, below n / 2⁶⁴, is nil here.
    fn below(&mut self, n: usize) -> usize {
        ((self.next() as u128 * n as u128) >> 64) as usize
    }
}

/// Indices of the residuals within `t2`.
fn within(res: &[f32], t2: f32) -> Vec<usize> {
    res.iter().enumerate().filter(|(_, &r)| r <= t2).map(|(i, _)| i).collect()
}

/// Residuals of every point under `m` into `res`, and the indices within `t2`.
fn inliers_of<E: Estimator>(e: &E, m: &E::Model, t2: f32, res: &mut [f32]) -> Vec<usize> {
    e.residuals2(m, t2, res);
    within(res, t2)
}

/// The points as f32 columns (all x, all y, …) for the vectorised residual passes.
pub fn f32_columns<const D: usize>(p: &[[f64; D]]) -> [Vec<f32>; D] {
    std::array::from_fn(|k| p.iter().map(|x| x[k] as f32).collect())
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
fn local_optimise<E: Estimator>(
    e: &E,
    mut best: Fit<E::Model>,
    t2: f32,
    max_points: usize,
    res: &mut [f32],
) -> Fit<E::Model> {
    for _ in 0..4 {
        let Some(m) = e.fit(&spread(&best.inliers, max_points)) else { break };
        let inl = inliers_of(e, &m, t2, res);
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
/// no model reached [`Estimator::MIN_SUPPORT`].
pub fn run<E: Estimator>(e: &E, p: &RansacParams) -> Option<Fit<E::Model>> {
    let n = e.correspondences();
    if n < E::SAMPLE {
        return None;
    }
    let t2 = (p.threshold * p.threshold) as f32;
    let mut rng = SplitMix64(p.seed);
    let mut res = vec![0.0f32; n];
    let mut best: Option<Fit<E::Model>> = None;
    let mut needed = p.max_iterations;
    let mut sample = [0usize; 8];
    let sample = &mut sample[..E::SAMPLE];
    let mut it = 0;
    while it < needed.min(p.max_iterations) {
        it += 1;
        for k in 0..E::SAMPLE {
            sample[k] = loop {
                let c = rng.below(n);
                if !sample[..k].contains(&c) {
                    break c;
                }
            };
        }
        if !e.sample_ok(sample) {
            continue;
        }
        let Some(m) = e.fit(sample) else { continue };
        let count = e.residuals2(&m, t2, &mut res);
        if count <= best.as_ref().map_or(0, |b| b.inliers.len()) {
            continue;
        }
        let mut fit = Fit { model: m, inliers: within(&res, t2) };
        // Refine only models that could be accepted: on a wrong candidate the record
        // supports are chance ones of a handful of points, and refining them is waste.
        if count >= E::MIN_SUPPORT {
            fit = local_optimise(e, fit, t2, LO_MAX_POINTS, &mut res);
        }
        needed = needed_iterations(fit.inliers.len() as f64 / n as f64, E::SAMPLE, p.confidence, p.max_iterations);
        best = Some(fit);
    }
    // The final re-fit never loses support, so what it returns still counts.
    let best = best.filter(|b| b.inliers.len() >= E::MIN_SUPPORT)?;
    Some(local_optimise(e, best, t2, usize::MAX, &mut res))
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

    #[test]
    fn sample_indices_are_uniform_and_seeded() {
        let (mut a, mut b) = (SplitMix64(7), SplitMix64(7));
        let mut counts = [0usize; 10];
        for _ in 0..100_000 {
            let x = a.below(10);
            assert_eq!(x, b.below(10));
            counts[x] += 1;
        }
        // Each bucket within 5 % of 10 000 (about five standard deviations).
        assert!(counts.iter().all(|&c| (9_500..=10_500).contains(&c)), "{counts:?}");
    }
}
