//! Maximum cliques of a consistency graph: branch and bound over bitsets with a greedy
//! colouring bound (San Segundo's BBMC on Tomita's MCQ), capped by a number of search
//! nodes rather than by time, so that every node of a cluster finds the same clique
//! from the same graph. Past the cap it returns the best clique found so far, which
//! starts from a greedy one.

/// A set of vertices as a bitset.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Bits(pub Vec<u64>);

impl Bits {
    pub fn with_len(n: usize) -> Bits {
        Bits(vec![0; n.div_ceil(64)])
    }

    pub fn set(&mut self, i: usize) {
        let w = i / 64;
        if w >= self.0.len() {
            self.0.resize(w + 1, 0);
        }
        self.0[w] |= 1 << (i % 64);
    }

    pub fn clear(&mut self, i: usize) {
        if let Some(w) = self.0.get_mut(i / 64) {
            *w &= !(1 << (i % 64));
        }
    }

    pub fn has(&self, i: usize) -> bool {
        self.0.get(i / 64).is_some_and(|w| w >> (i % 64) & 1 == 1)
    }

    pub fn count(&self) -> usize {
        self.0.iter().map(|w| w.count_ones() as usize).sum()
    }

    pub fn is_empty(&self) -> bool {
        self.0.iter().all(|&w| w == 0)
    }

    fn first(&self) -> Option<usize> {
        self.0.iter().position(|&w| w != 0).map(|i| i * 64 + self.0[i].trailing_zeros() as usize)
    }

    /// `self ∧ other`.
    pub fn and(&self, other: &Bits) -> Bits {
        Bits(self.0.iter().zip(other.0.iter().chain(std::iter::repeat(&0))).map(|(a, b)| a & b).collect())
    }

    fn and_not_in_place(&mut self, other: &Bits) {
        for (a, b) in self.0.iter_mut().zip(&other.0) {
            *a &= !b;
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = usize> + '_ {
        self.0.iter().enumerate().flat_map(|(wi, &w)| {
            let mut w = w;
            std::iter::from_fn(move || {
                (w != 0).then(|| {
                    let b = w.trailing_zeros() as usize;
                    w &= w - 1;
                    wi * 64 + b
                })
            })
        })
    }
}

/// The search: the graph's rows, the node budget left, and the best clique so far.
struct Search<'a> {
    adj: &'a [Bits],
    budget: u64,
    best: Vec<usize>,
}

impl Search<'_> {
    fn expand(&mut self, r: &mut Vec<usize>, mut p: Bits) {
        // Colour `p` greedily: each class is an independent set, so a clique takes at
        // most one vertex per class; a vertex's class number bounds what it can add.
        let mut order = Vec::with_capacity(p.count());
        let mut colours = Vec::with_capacity(order.capacity());
        let mut uncoloured = p.clone();
        let mut k = 0;
        while !uncoloured.is_empty() {
            k += 1;
            let mut q = uncoloured.clone();
            while let Some(v) = q.first() {
                uncoloured.clear(v);
                q.clear(v);
                q.and_not_in_place(&self.adj[v]);
                order.push(v);
                colours.push(k);
            }
        }
        for i in (0..order.len()).rev() {
            if r.len() + colours[i] <= self.best.len() || self.budget == 0 {
                return;
            }
            self.budget -= 1;
            let v = order[i];
            r.push(v);
            let next = p.and(&self.adj[v]);
            if next.is_empty() {
                if r.len() > self.best.len() {
                    self.best = r.clone();
                }
            } else {
                self.expand(r, next);
            }
            r.pop();
            p.clear(v);
        }
    }
}

/// A maximum clique among `within` containing every vertex of `seed` (each of which must
/// be adjacent to all of `within`), larger than `at_least` vertices, if the search finds
/// one within `budget` nodes. `adj[v]` is v's neighbours (symmetric, no self-loops).
/// The answer is sorted.
pub fn max_clique_above(
    adj: &[Bits],
    seed: &[usize],
    within: &Bits,
    at_least: usize,
    budget: u64,
) -> Option<Vec<usize>> {
    let mut s = Search { adj, budget, best: Vec::new() };
    // Anything of `at_least` vertices or fewer is not an answer: stand in a bound of that size.
    s.best = vec![usize::MAX; at_least];
    let mut r = seed.to_vec();
    if within.is_empty() {
        if r.len() > at_least {
            s.best = r.clone();
        }
    } else {
        s.expand(&mut r, within.clone());
    }
    if s.best.len() > at_least && s.best.iter().all(|&v| v != usize::MAX) {
        s.best.sort_unstable();
        Some(s.best)
    } else {
        None
    }
}

/// A maximum clique of the vertices in `within`: a greedy clique first (highest degree
/// first), then branch and bound for anything larger.
pub fn max_clique(adj: &[Bits], within: &Bits, budget: u64) -> Vec<usize> {
    let greedy = greedy_clique(adj, within);
    match max_clique_above(adj, &[], within, greedy.len(), budget) {
        Some(better) => better,
        None => greedy,
    }
}

/// Repeatedly takes the candidate with the most neighbours among the candidates left
/// (lowest index on ties).
pub fn greedy_clique(adj: &[Bits], within: &Bits) -> Vec<usize> {
    let mut cand = within.clone();
    let mut out = Vec::new();
    while !cand.is_empty() {
        let v = cand.iter().max_by_key(|&v| (adj[v].and(&cand).count(), std::cmp::Reverse(v))).unwrap_or(0);
        out.push(v);
        cand = cand.and(&adj[v]);
    }
    out.sort_unstable();
    out
}

#[cfg(test)]
mod tests;
