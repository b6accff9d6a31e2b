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

/// The better of two greedy choices: by marginal gain, and by gain per byte still to
/// fetch, where a pair's gain counts the pairs its uploads would make free (the
/// vertex cover's saving: one keyframe's features serve every chosen pair it is in). The
/// better of the two is within `(1 − 1/e) / 2` of the optimum under one byte allowance
/// without the look-ahead (Leskovec et al. 2007); the tests measure it with.
/// O(pairs × candidates × pairs per place).
pub fn select(cands: &[Candidate], limits: &Limits, weight: f64) -> Vec<usize> {
    let by_gain = greedy(cands, limits, weight, false);
    if cands.iter().all(|c| c.cost_a == 0 && c.cost_b == 0) {
        return by_gain;
    }
    let by_ratio = greedy(cands, limits, weight, true);
    if gain(cands, &by_ratio, weight) > gain(cands, &by_gain, weight) {
        by_ratio
    } else {
        by_gain
    }
}

/// Repeatedly the affordable pair of largest marginal gain (or, `per_byte`, gain plus
/// what its uploads would make free, per byte plus one; ties: the lower index), until
/// the pair budget is spent or nothing gains anything.
fn greedy(cands: &[Candidate], limits: &Limits, weight: f64, per_byte: bool) -> Vec<usize> {
    // Dense numbers for places, robots and component pairs: the inner loop runs
    // pairs × candidates times and must not hash.
    let mut places: std::collections::HashMap<u64, u32> = Default::default();
    let mut comps: std::collections::HashMap<(u32, u32), u32> = Default::default();
    let mut dense = Vec::with_capacity(cands.len());
    let mut robots = 0u32;
    for c in cands {
        let mut id = |p: u64| {
            let n = places.len() as u32;
            *places.entry(p).or_insert(n)
        };
        let (a, b) = (id(c.a), id(c.b));
        let k = comp_key(c).map(|k| {
            let n = comps.len() as u32;
            *comps.entry(k).or_insert(n)
        });
        robots = robots.max(c.robot_a.max(c.robot_b) + 1);
        dense.push((a, b, k));
    }
    let mut at: Vec<Vec<usize>> = vec![Vec::new(); if per_byte { places.len() } else { 0 }];
    if per_byte {
        for (i, &(a, b, _)) in dense.iter().enumerate() {
            at[a as usize].push(i);
            if b != a {
                at[b as usize].push(i);
            }
        }
    }
    let allowance: Vec<u64> = (0..robots).map(|r| limits.allowance(r)).collect();
    let mut spent = vec![0u64; robots as usize];
    let mut paid = vec![false; places.len()];
    let mut miss = vec![1.0f64; comps.len()];
    let mut taken = vec![false; cands.len()];
    let mut chosen = Vec::new();
    let mut buf: Vec<f64> = Vec::new();
    // What fetching each end of pair `i` would still cost (a place shared by both ends once).
    let cost_of = |i: usize, paid: &[bool]| {
        let (c, (a, b, _)) = (&cands[i], dense[i]);
        let ca = if paid[a as usize] { 0 } else { c.cost_a };
        let cb = if paid[b as usize] || b == a { 0 } else { c.cost_b };
        (ca, cb)
    };
    while chosen.len() < limits.pairs {
        let mut best: Option<(usize, f64)> = None;
        for (i, c) in cands.iter().enumerate() {
            if taken[i] {
                continue;
            }
            let (ca, cb) = cost_of(i, &paid);
            let (ra, rb) = (c.robot_a as usize, c.robot_b as usize);
            let room = |r: usize, b: u64| b == 0 || spent[r].saturating_add(b) <= allowance[r];
            let fits = if ra == rb { room(ra, ca + cb) } else { room(ra, ca) && room(rb, cb) };
            if !fits {
                continue;
            }
            let (a, b, k) = dense[i];
            let g = c.p + weight * k.map_or(0.0, |k| miss[k as usize] * c.p);
            let g = if per_byte && ca + cb > 0 {
                // The other pairs at this pair's unpaid places that would then cost nothing.
                let free = |e: u32, cost: u64| cost == 0 || paid[e as usize] || e == a || e == b;
                buf.clear();
                for (e, cost) in [(a, ca), (b, cb)] {
                    if cost == 0 {
                        continue;
                    }
                    for &j in &at[e as usize] {
                        let (dj, d) = (dense[j], &cands[j]);
                        // Once per pair: one that also touches `a` was counted there.
                        let twice = e == b && ca > 0 && (dj.0 == a || dj.1 == a);
                        if j != i && !taken[j] && !twice && free(dj.0, d.cost_a) && free(dj.1, d.cost_b) {
                            buf.push(d.p);
                        }
                    }
                }
                let left = limits.pairs - chosen.len() - 1;
                if buf.len() > left {
                    // Only the likeliest of them fit in the pairs left.
                    buf.sort_by(|x, y| y.total_cmp(x));
                    buf.truncate(left);
                }
                (g + buf.iter().sum::<f64>()) / (1 + ca + cb) as f64
            } else {
                g
            };
            if g > 0.0 && best.is_none_or(|(_, bg)| g > bg) {
                best = Some((i, g));
            }
        }
        let Some((i, _)) = best else { break };
        let (c, (a, b, k)) = (&cands[i], dense[i]);
        let (ca, cb) = cost_of(i, &paid);
        spent[c.robot_a as usize] += ca;
        spent[c.robot_b as usize] += cb;
        paid[a as usize] |= c.cost_a > 0;
        paid[b as usize] |= c.cost_b > 0;
        if let Some(k) = k {
            miss[k as usize] *= 1.0 - c.p;
        }
        taken[i] = true;
        chosen.push(i);
    }
    chosen
}

/// P(verification succeeds | global distance), fitted to a map's verified history: the
/// outcomes sorted by distance, pooled into blocks whose success rate falls with distance
/// (pool-adjacent-violators), each block's rate shrunk towards the prior by `PRIOR_WEIGHT`
/// pseudo-outcomes. The prior is `1 − d / scale`, clamped to [0.01, 0.99]: the similarity
/// order Swarm-SLAM's greedy selection uses, on the caller's scale of distances (2 for
/// cosine; the engine passes twice the median candidate distance, so any metric works).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SuccessModel {
    /// (largest distance in the block, successes, outcomes), by distance.
    blocks: Vec<(f32, f64, f64)>,
    scale: f32,
}

/// Pseudo-outcomes of the prior in every block.
pub const PRIOR_WEIGHT: f64 = 2.0;

fn prior(d: f32, scale: f32) -> f64 {
    let scale = if scale > 0.0 && scale.is_finite() { scale } else { 2.0 };
    (1.0 - d as f64 / scale as f64).clamp(0.01, 0.99)
}

impl SuccessModel {
    /// Fits the model to `(global distance, verified)` outcomes, in any order.
    pub fn fit(history: &[(f32, bool)], scale: f32) -> SuccessModel {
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
        SuccessModel { blocks, scale }
    }

    /// The estimated success probability at global distance `d`.
    pub fn p(&self, d: f32) -> f64 {
        let i = self.blocks.partition_point(|b| b.0 < d);
        match self.blocks.get(i).or(self.blocks.last()) {
            Some(&(_, s, n)) => (s + PRIOR_WEIGHT * prior(d, self.scale)) / (n + PRIOR_WEIGHT),
            None => prior(d, self.scale),
        }
    }

    /// Outcomes the model was fitted to.
    pub fn outcomes(&self) -> f64 {
        self.blocks.iter().map(|b| b.2).sum()
    }
}

#[cfg(test)]
mod tests;
