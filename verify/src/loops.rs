//! The closure graph: closures grouped by trajectory pair, each group's consistency
//! graph and its largest consistent sets kept up to date as closures arrive, and the
//! self-calibration of the drift model. Everything is a function of the closures in the
//! order they were added (no clocks, no randomness), so every node that replays the
//! same closures builds the same graph. `decide.rs` turns the graph into states and
//! alignments.

use crate::clique::{self, Bits};
use crate::pcm::{self, Oriented, Uncertain};
use crate::se3::{self, Iso};

/// A trajectory (a robot's session), numbered by the caller.
pub type Traj = u32;

/// How the check runs; built by the engine from the map's `ClosureConfig`.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// χ²₆ quantile the squared Mahalanobis distance of a cycle must stay under.
    pub threshold: f64,
    pub min_group: usize,
    pub temporal_k: usize,
    pub ambiguity_ratio: f64,
    /// Estimate the drift model's scale from the closures (off: the model as given).
    pub calibrate: bool,
    /// Branch-and-bound nodes one clique search may visit.
    pub budget: u64,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            threshold: pcm::chi2_6(0.99),
            min_group: 3,
            temporal_k: 3,
            ambiguity_ratio: 0.5,
            calibrate: true,
            budget: 200_000,
        }
    }
}

/// One closure as the graph takes it: ids, trajectories and stamps of both places, the
/// constraint, and whether it waits for later keyframes (Localize's own).
#[derive(Clone, Copy, Debug)]
pub struct Input {
    pub id: u64,
    pub from_traj: Traj,
    pub to_traj: Traj,
    pub from_place: u64,
    pub to_place: u64,
    pub from_stamp: i64,
    pub to_stamp: i64,
    pub c: Oriented,
    pub temporal: bool,
}

/// A closure inside its group, oriented from the lower trajectory to the higher, or
/// within one trajectory from the later place to the earlier.
#[derive(Clone, Copy, Debug)]
pub struct Member {
    pub input: Input,
    pub c: Oriented,
    /// `c` is the input seen the other way round.
    pub flipped: bool,
    /// `c.z` inverted, kept for the pairwise tests.
    pub z_inv: crate::pcm::Uncertain,
    /// A closure within one trajectory that its own odometry contradicts (checked with
    /// the drift model between its two places): never in a consistent set.
    pub contradicts_odometry: bool,
}

impl Member {
    /// The place and stamp on the side of the keyframe that made it (its `from`).
    pub fn keyframe(&self) -> (u64, i64) {
        (self.input.from_place, self.input.from_stamp)
    }

    /// The places at `c`'s two ends: (its `from`, its `to`).
    pub fn places(&self) -> (u64, u64) {
        let (f, t) = (self.input.from_place, self.input.to_place);
        if self.flipped {
            (t, f)
        } else {
            (f, t)
        }
    }
}

/// The squared distance of consistency-graph edges kept for the loose search, relative
/// to the threshold: the self-calibration looks for the true set at 16× the variance.
const LOOSE: f64 = 16.0;
/// The calibration factor's range and the pairs of each loose set it samples.
const SCALE_MIN: f64 = 1.0 / 16.0;
const SCALE_MAX: f64 = 16.0;
const SAMPLE_STEPS: usize = 3;
/// Samples of the largest sets a raise of the scale needs.
const RAISE_SAMPLES: usize = 90;

/// One trajectory pair's closures and the consistency among them.
#[derive(Clone, Debug, Default)]
pub struct Group {
    pub members: Vec<Member>,
    pub alive: Bits,
    /// Squared distances at scale 1, lower triangle: pair (i, j), i < j, at j(j−1)/2 + i.
    d2: Vec<f32>,
    strict: Vec<Bits>,
    loose: Vec<Bits>,
    /// The largest consistent set at the current scale, the largest one disjoint from
    /// it, and the largest at the loose threshold (member indices, sorted).
    pub best: Vec<usize>,
    pub second: Vec<usize>,
    loose_best: Vec<usize>,
    /// `second` is recomputed from scratch (never grown), so that it is a function of
    /// `best` and the graph alone; stale until [`Graph::refresh`].
    stale: bool,
    /// What `best` and `second` say of the pair's frames, as of the last refresh.
    pub frames: [Option<crate::pcm::Uncertain>; 2],
    frames_of: [Vec<usize>; 2],
}

impl Group {
    fn d2(&self, i: usize, j: usize) -> f32 {
        let (i, j) = if i < j { (i, j) } else { (j, i) };
        self.d2[j * (j - 1) / 2 + i]
    }

    fn push(&mut self, m: Member, cfg: &Config, scale: f64) {
        let v = self.members.len();
        let mut strict = Bits::with_len(v + 1);
        let mut loose = Bits::with_len(v + 1);
        for (u, other) in self.members.iter().enumerate() {
            let live = self.alive.has(u) && !other.contradicts_odometry && !m.contradicts_odometry;
            let d = if live { pcm::distance2_with(&other.c, &m.c, &m.z_inv, 1.0) } else { f64::INFINITY };
            self.d2.push(d as f32);
            if d < cfg.threshold * scale {
                strict.set(u);
                self.strict[u].set(v);
            }
            if d < cfg.threshold * LOOSE {
                loose.set(u);
                self.loose[u].set(v);
            }
        }
        self.members.push(m);
        self.strict.push(strict);
        self.loose.push(loose);
        self.alive.set(v);
        self.grow(v, cfg);
    }

    /// Takes vertex `v` into the kept sets: a set through `v` replaces one only when larger.
    fn grow(&mut self, v: usize, cfg: &Config) {
        grow(&self.strict, &self.alive, &mut self.best, v, cfg.budget);
        grow(&self.loose, &self.alive, &mut self.loose_best, v, cfg.budget);
        self.stale = true;
    }

    /// The cached frames of slot `k` if they were computed for exactly `set`.
    fn best_frames_for(&self, set: &[usize], k: usize) -> Option<crate::pcm::Uncertain> {
        (self.frames_of[k] == set).then_some(self.frames[k]).flatten()
    }

    fn refresh(&mut self, cfg: &Config) {
        if self.stale {
            let mut rest = self.alive.clone();
            self.best.iter().for_each(|&b| rest.clear(b));
            let second = clique::max_clique(&self.strict, &rest, cfg.budget);
            // The frames are recomputed only for a set that changed, warm-started.
            let old = [self.best_frames_for(&self.best, 0), self.best_frames_for(&second, 1)];
            self.second = second;
            let sets = [self.best.clone(), self.second.clone()];
            for (k, set) in sets.iter().enumerate() {
                self.frames[k] = match old[k] {
                    Some(f) => Some(f),
                    None if set.is_empty() => None,
                    None => Some(average(self, set, None)),
                };
            }
            self.frames_of = sets;
            self.stale = false;
        }
    }

    /// Rebuilds the kept sets from nothing, taking the live members in order: what a
    /// node that had seen them arrive one by one would hold.
    fn replay(&mut self, cfg: &Config, scale: f64) {
        let n = self.members.len();
        for i in 0..n {
            self.strict[i] = Bits::with_len(n);
            for j in 0..n {
                if i != j && (self.d2(i, j) as f64) < cfg.threshold * scale {
                    self.strict[i].set(j);
                }
            }
        }
        self.best.clear();
        self.second.clear();
        self.loose_best.clear();
        let alive: Vec<usize> = self.alive.iter().collect();
        let all = std::mem::replace(&mut self.alive, Bits::with_len(n));
        for v in alive {
            self.alive.set(v);
            self.grow(v, cfg);
        }
        debug_assert_eq!(self.alive, all);
    }

    /// Squared distances sampled within the loose set and within the largest set, for
    /// the calibration.
    fn samples(&self, loose: &mut Vec<f64>, strict: &mut Vec<f64>) {
        for (set, out) in [(&self.loose_best, loose), (&self.best, strict)] {
            if set.len() < 6 {
                continue;
            }
            for i in 0..set.len() {
                for step in 1..=SAMPLE_STEPS.min(set.len() - 1) {
                    out.push(self.d2(set[i], set[(i + step) % set.len()]) as f64);
                }
            }
        }
    }

    pub fn is_consistent(&self, i: usize, j: usize) -> bool {
        self.strict[i].has(j)
    }
}

/// `best` grown by vertex `v` if the largest set through `v` among `alive` is larger.
fn grow(adj: &[Bits], alive: &Bits, best: &mut Vec<usize>, v: usize, budget: u64) {
    let nb = adj[v].and(alive);
    if nb.count() + 1 > best.len() {
        if let Some(c) = clique::max_clique_above(adj, &[v], &nb, best.len(), budget) {
            *best = c;
        }
    }
}

/// The calibration factor for a measured ratio of the loose sets' 90th percentile to
/// χ²₆'s, from the `current` one: a clearly optimistic model (ratio past 2^0.75 of the
/// current factor) is scaled up to the nearest power of two; a clearly pessimistic one
/// (ratio under a quarter of it: a drift model can be conservative in some directions
/// and right in others, so only a large margin counts) is tightened, keeping a 4×
/// margin; anything between keeps the current factor.
fn scale_for(raw: f64, current: f64) -> f64 {
    if raw > current * 2f64.powf(0.75) {
        2f64.powi(raw.log2().round() as i32).clamp(SCALE_MIN, SCALE_MAX)
    } else if raw < current / 4.0 {
        2f64.powi((4.0 * raw).log2().ceil() as i32).clamp(SCALE_MIN, current)
    } else {
        current
    }
}

/// Every group, keyed by (lower, higher) trajectory, and the calibration factor.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub cfg: Config,
    pub groups: std::collections::BTreeMap<(Traj, Traj), Group>,
    /// Where each closure is: its group and member index.
    pub index: std::collections::HashMap<u64, ((Traj, Traj), usize)>,
    /// The factor the drift model's variance is multiplied by (1 as configured).
    pub scale: f64,
}

impl Graph {
    pub fn new(cfg: Config) -> Graph {
        Graph { cfg, scale: 1.0, ..Graph::default() }
    }

    pub fn add(&mut self, input: Input) {
        let key = (input.from_traj.min(input.to_traj), input.from_traj.max(input.to_traj));
        let own = key.0 == key.1;
        // One orientation per group, so that two closures of one revisit close a short
        // cycle: within a trajectory, a closure given from the earlier place to the later
        // would otherwise meet the others across the whole stretch between them, whose
        // drift hides any error.
        let flipped = if own { input.c.from.along < input.c.to.along } else { input.from_traj > input.to_traj };
        let c = if flipped { input.c.flipped() } else { input.c };
        let contradicts_odometry = own && pcm::self_distance2(&c, LOOSE) >= self.cfg.threshold;
        let g = self.groups.entry(key).or_default();
        self.index.insert(input.id, (key, g.members.len()));
        g.push(Member { input, c, flipped, z_inv: c.z.inverse(), contradicts_odometry }, &self.cfg, self.scale);
        if self.cfg.calibrate {
            self.calibrate();
        }
    }

    /// Takes a closure out (one of its places was deleted): the group's sets are rebuilt.
    pub fn remove(&mut self, id: u64) -> bool {
        let Some((key, v)) = self.index.remove(&id) else { return false };
        if let Some(g) = self.groups.get_mut(&key) {
            g.alive.clear(v);
            for row in g.strict.iter_mut().chain(g.loose.iter_mut()) {
                row.clear(v);
            }
            g.replay(&self.cfg, self.scale);
        }
        if self.cfg.calibrate {
            self.calibrate();
        }
        true
    }

    /// Re-estimates the drift model's scale from the loose sets, and tightens it from the
    /// largest sets: their squared distances should follow χ²₆ once the model is right,
    /// so their 90th percentile should be 10.6 ([`scale_for`] says what is done about
    /// it). The factor moves in powers of two and only when the estimate is clearly off
    /// (hysteresis), and then every group is rebuilt at the new threshold.
    fn calibrate(&mut self) {
        let (mut loose, mut strict) = (Vec::new(), Vec::new());
        self.groups.values().for_each(|g| g.samples(&mut loose, &mut strict));
        if loose.len() < 30 {
            return;
        }
        let q90 = |v: &mut Vec<f64>| {
            let at = v.len() * 9 / 10;
            *v.select_nth_unstable_by(at, f64::total_cmp).1
        };
        let raw = q90(&mut loose) / pcm::chi2_6(0.9);
        let strict_q90 = (strict.len() >= 30).then(|| q90(&mut strict));
        // Raising the scale needs the threshold to bind on the largest sets too (their
        // distances crowd it at the current scale): a pessimistic model's loose sets can
        // take in outliers, whose distances alone would ask for a larger scale.
        // Early on, with many outliers, a largest set can be outliers that happen to
        // agree, so raising also waits for the sets to hold ~30 members in all.
        let binding =
            strict.len() >= RAISE_SAMPLES && strict_q90.is_some_and(|q| q > 0.6 * self.cfg.threshold * self.scale);
        let mut target = match scale_for(raw, self.scale) {
            up if up > self.scale && !binding => self.scale,
            t => t,
        };
        // A pessimistic model shows in the largest sets too: outliers only add to their
        // distances, so when even they sit far under χ²₆ the model is too wide, however
        // many outliers its loose sets (16× wider still) took in.
        if let Some(tight) = strict_q90.map(|q| scale_for(q / pcm::chi2_6(0.9), self.scale)) {
            if tight < self.scale {
                target = target.min(tight);
            }
        }
        if target == self.scale {
            return;
        }
        self.scale = target;
        let (cfg, scale) = (self.cfg.clone(), self.scale);
        self.groups.values_mut().for_each(|g| g.replay(&cfg, scale));
    }

    /// Brings every group's second set up to date; call before deciding.
    pub fn refresh(&mut self) {
        let cfg = self.cfg.clone();
        self.groups.values_mut().for_each(|g| g.refresh(&cfg));
    }

    pub fn member(&self, id: u64) -> Option<&Member> {
        let (key, v) = self.index.get(&id)?;
        self.groups.get(key).map(|g| &g.members[*v])
    }
}

/// What a set of closures says of the pair's frames: a robust (Weiszfeld, in the
/// tangent space) average of each closure's `P_to · z · P_from⁻¹`. With `near`, each
/// weighs `1 / (1 + (d / 20 m)²)` by its distance `d` along the higher trajectory from
/// `near` (metres along it) on the higher trajectory's side (`near.0`) or the lower's. The covariance is the weighted spread of the closures plus
/// their own uncertainty over the effective count.
pub fn average(g: &Group, set: &[usize], near: Option<(bool, f64)>) -> Uncertain {
    let samples: Vec<Iso> = set.iter().map(|&v| g.members[v].c.frames()).collect();
    let prior: Vec<f64> = set
        .iter()
        .map(|&v| {
            let c = &g.members[v].c;
            near.map_or(1.0, |(hi, a)| {
                1.0 / (1.0 + (((if hi { c.to.along } else { c.from.along }) - a) / 20.0).powi(2))
            })
        })
        .collect();
    let own = set.iter().fold([0.0; 36], |acc, &v| se3::add(&acc, &g.members[v].c.z.cov));
    let own = se3::scale(&own, 1.0 / set.len().max(1) as f64);
    let (sr, st) = (own[0].max(1e-8).sqrt(), own[21].max(1e-8).sqrt());
    let mut mean = samples[0];
    let mut w = prior.clone();
    for _ in 0..20 {
        let mut step = [0.0; 6];
        let mut total = 0.0;
        for (k, s) in samples.iter().enumerate() {
            let r = se3::log(&mean.between(s));
            let norm = ((r[0] * r[0] + r[1] * r[1] + r[2] * r[2]) / (sr * sr)
                + (r[3] * r[3] + r[4] * r[4] + r[5] * r[5]) / (st * st))
                .sqrt();
            w[k] = prior[k] / norm.max(1e-3);
            total += w[k];
            for i in 0..6 {
                step[i] += w[k] * r[i];
            }
        }
        step.iter_mut().for_each(|x| *x /= total);
        mean = mean.compose(&se3::exp(&step));
        if step.iter().map(|x| x.abs()).fold(0.0, f64::max) < 1e-10 {
            break;
        }
    }
    let (sum, sum2) = (prior.iter().sum::<f64>(), prior.iter().map(|p| p * p).sum::<f64>());
    let n_eff = (sum * sum / sum2.max(1e-300)).max(1.0);
    let mut spread = [0.0; 36];
    for (k, s) in samples.iter().enumerate() {
        let r = se3::log(&mean.between(s));
        for i in 0..6 {
            for j in 0..6 {
                spread[i * 6 + j] += prior[k] * r[i] * r[j] / sum;
            }
        }
    }
    let spread = se3::scale(&spread, n_eff / (n_eff - 1.0).max(1.0));
    Uncertain { t: mean, cov: se3::add(&spread, &se3::scale(&own, 1.0 / n_eff)) }
}

#[cfg(test)]
mod tests;
