//! Which candidate pairs to verify in one period of a bandwidth budget, and the success
//! model that prices them.
//!
//! The gain of verifying a set S of pairs is what it is expected to find:
//! `Σ p_i` (closures) plus `weight ×` the expected number of unconnected robot-component
//! pairs that S joins, `Σ_{c<d} (1 − Π_{i ∈ S between c and d} (1 − p_i))`. The first
//! term is modular and the second submodular, so the greedy choice by marginal gain is
//! within `1 − 1/e` of the best set under the pair budget alone (Nemhauser et al. 1978);
//! with byte allowances per robot it stays feasible, and the tests measure how close.
//! An endpoint's bytes are paid once per period however many chosen pairs share it.

/// One candidate pair: two places, their robots' component ids (robots already joined by
/// accepted closures share one), the success probability, and what fetching each
/// endpoint's local features would cost its robot (0 when the server has them).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    pub a: u64,
    pub b: u64,
    pub robot_a: u32,
    pub robot_b: u32,
    pub comp_a: u32,
    pub comp_b: u32,
    pub p: f64,
    pub cost_a: u64,
    pub cost_b: u64,
}

/// What one period may spend: pairs in all, and bytes per robot (indexed by robot id;
/// a robot past the end has no limit).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Limits {
    pub pairs: usize,
    pub bytes: Vec<u64>,
}

impl Limits {
    fn allowance(&self, robot: u32) -> u64 {
        self.bytes.get(robot as usize).copied().unwrap_or(u64::MAX)
    }
}

fn comp_key(c: &Candidate) -> Option<(u32, u32)> {
    (c.comp_a != c.comp_b).then(|| (c.comp_a.min(c.comp_b), c.comp_a.max(c.comp_b)))
}

/// The expected gain of verifying `chosen` (indices into `cands`).
pub fn gain(cands: &[Candidate], chosen: &[usize], weight: f64) -> f64 {
    let mut miss: std::collections::HashMap<(u32, u32), f64> = Default::default();
    let mut total = 0.0;
    for &i in chosen {
        let c = &cands[i];
        total += c.p;
        if let Some(k) = comp_key(c) {
            *miss.entry(k).or_insert(1.0) *= 1.0 - c.p;
        }
    }
    total + weight * miss.values().map(|m| 1.0 - m).sum::<f64>()
}

/// Whether `chosen` fits `limits` (each endpoint paid once).
pub fn feasible(cands: &[Candidate], chosen: &[usize], limits: &Limits) -> bool {
    if chosen.len() > limits.pairs {
        return false;
    }
    let mut paid = std::collections::HashSet::new();
    let mut spent: std::collections::HashMap<u32, u64> = Default::default();
    for &i in chosen {
        let c = &cands[i];
        for (place, robot, cost) in [(c.a, c.robot_a, c.cost_a), (c.b, c.robot_b, c.cost_b)] {
            if cost > 0 && paid.insert(place) {
                *spent.entry(robot).or_default() += cost;
            }
        }
    }
    spent.iter().all(|(&r, &s)| s <= limits.allowance(r))
}

/// The greedy choice: repeatedly the affordable pair of largest marginal gain (ties: the
/// lower index), until the pair budget is spent or nothing affordable gains anything.
/// O(pairs × candidates).
pub fn select(cands: &[Candidate], limits: &Limits, weight: f64) -> Vec<usize> {
    let mut chosen = Vec::new();
    let mut taken = vec![false; cands.len()];
    let mut miss: std::collections::HashMap<(u32, u32), f64> = Default::default();
    let mut paid: std::collections::HashSet<u64> = Default::default();
    let mut spent: std::collections::HashMap<u32, u64> = Default::default();
    let cost_of = |c: &Candidate, paid: &std::collections::HashSet<u64>| {
        let mut by_robot = [(c.robot_a, 0u64), (c.robot_b, 0u64)];
        if c.cost_a > 0 && !paid.contains(&c.a) {
            by_robot[0].1 = c.cost_a;
        }
        if c.cost_b > 0 && !paid.contains(&c.b) && c.b != c.a {
            by_robot[1].1 = c.cost_b;
        }
        by_robot
    };
    while chosen.len() < limits.pairs {
        let mut best: Option<(usize, f64)> = None;
        for (i, c) in cands.iter().enumerate() {
            if taken[i] {
                continue;
            }
            let [(ra, ca), (rb, cb)] = cost_of(c, &paid);
            let room =
                |r: u32, b: u64| b == 0 || spent.get(&r).copied().unwrap_or(0).saturating_add(b) <= limits.allowance(r);
            let fits = if ra == rb { room(ra, ca + cb) } else { room(ra, ca) && room(rb, cb) };
            if !fits {
                continue;
            }
            let joined = comp_key(c).map_or(0.0, |k| miss.get(&k).copied().unwrap_or(1.0) * c.p);
            let g = c.p + weight * joined;
            if g > 0.0 && best.is_none_or(|(_, bg)| g > bg) {
                best = Some((i, g));
            }
        }
        let Some((i, _)) = best else { break };
        let c = &cands[i];
        for (r, b) in cost_of(c, &paid) {
            *spent.entry(r).or_default() += b;
        }
        for (place, cost) in [(c.a, c.cost_a), (c.b, c.cost_b)] {
            if cost > 0 {
                paid.insert(place);
            }
        }
        if let Some(k) = comp_key(c) {
            *miss.entry(k).or_insert(1.0) *= 1.0 - c.p;
        }
        taken[i] = true;
        chosen.push(i);
    }
    chosen
}

/// P(verification succeeds | global distance), fitted to a map's verified history: the
/// outcomes sorted by distance, pooled into blocks whose success rate falls with distance
/// (pool-adjacent-violators), each block's rate shrunk towards the prior by `PRIOR_WEIGHT`
/// pseudo-outcomes. With no history it is the prior: `1 − d / 2` for a cosine distance,
/// clamped to [0.01, 0.99] — the similarity order Swarm-SLAM's greedy selection uses.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SuccessModel {
    /// (largest distance in the block, successes, outcomes), by distance.
    blocks: Vec<(f32, f64, f64)>,
}

/// Pseudo-outcomes of the prior in every block.
pub const PRIOR_WEIGHT: f64 = 2.0;

fn prior(d: f32) -> f64 {
    (1.0 - d as f64 / 2.0).clamp(0.01, 0.99)
}

impl SuccessModel {
    /// Fits the model to `(global distance, verified)` outcomes, in any order.
    pub fn fit(history: &[(f32, bool)]) -> SuccessModel {
        let mut h: Vec<(f32, bool)> = history.iter().copied().filter(|(d, _)| d.is_finite()).collect();
        h.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut blocks: Vec<(f32, f64, f64)> = Vec::new();
        for (d, ok) in h {
            blocks.push((d, f64::from(u8::from(ok)), 1.0));
            // Success must not rise with distance: merge while the last block beats the one before.
            while blocks.len() > 1 {
                let (d1, s1, n1) = blocks[blocks.len() - 1];
                let (_, s0, n0) = blocks[blocks.len() - 2];
                if s1 / n1 <= s0 / n0 {
                    break;
                }
                blocks.pop();
                let last = blocks.last_mut().expect("two blocks");
                *last = (d1, s0 + s1, n0 + n1);
            }
        }
        SuccessModel { blocks }
    }

    /// The estimated success probability at global distance `d`.
    pub fn p(&self, d: f32) -> f64 {
        let i = self.blocks.partition_point(|b| b.0 < d);
        match self.blocks.get(i).or(self.blocks.last()) {
            Some(&(_, s, n)) => (s + PRIOR_WEIGHT * prior(d)) / (n + PRIOR_WEIGHT),
            None => prior(d),
        }
    }

    /// Outcomes the model was fitted to.
    pub fn outcomes(&self) -> f64 {
        self.blocks.iter().map(|b| b.2).sum()
    }
}

#[cfg(test)]
#[path = "budget_tests.rs"]
mod tests;
