//! Property tests of the clique search against an exhaustive one.

use super::*;
use rand::{Rng, SeedableRng};

fn graph(n: usize, p: f64, rng: &mut rand::rngs::StdRng) -> Vec<Bits> {
    let mut adj = vec![Bits::with_len(n); n];
    for i in 0..n {
        for j in i + 1..n {
            if rng.random_bool(p) {
                adj[i].set(j);
                adj[j].set(i);
            }
        }
    }
    adj
}

fn brute_force(adj: &[Bits]) -> usize {
    let n = adj.len();
    (0u32..1 << n)
        .filter(|m| {
            let vs: Vec<usize> = (0..n).filter(|&i| m >> i & 1 == 1).collect();
            vs.iter().all(|&a| vs.iter().all(|&b| a == b || adj[a].has(b)))
        })
        .map(|m| m.count_ones() as usize)
        .max()
        .unwrap_or(0)
}

fn is_clique(adj: &[Bits], c: &[usize]) -> bool {
    c.iter().all(|&a| c.iter().all(|&b| a == b || adj[a].has(b)))
}

#[test]
fn branch_and_bound_finds_the_exhaustive_maximum() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    for trial in 0..200 {
        let n = rng.random_range(1..15);
        let adj = graph(n, rng.random_range(0.1..0.9), &mut rng);
        let mut all = Bits::with_len(n);
        (0..n).for_each(|i| all.set(i));
        let c = max_clique(&adj, &all, u64::MAX);
        assert!(is_clique(&adj, &c), "trial {trial}: {c:?} is not a clique");
        assert_eq!(c.len(), brute_force(&adj), "trial {trial}");
    }
}

#[test]
fn a_planted_clique_among_sparse_outliers_is_found_and_the_budget_still_answers() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(11);
    let n = 600;
    let mut adj = graph(n, 0.05, &mut rng);
    let planted: Vec<usize> = (0..n).filter(|i| i % 7 == 3).collect();
    for &a in &planted {
        for &b in &planted {
            if a != b {
                adj[a].set(b);
            }
        }
    }
    let mut all = Bits::with_len(n);
    (0..n).for_each(|i| all.set(i));
    let c = max_clique(&adj, &all, 100_000);
    assert_eq!(c, planted);
    // With almost no budget it still answers a clique (the greedy one).
    let g = max_clique(&adj, &all, 1);
    assert!(is_clique(&adj, &g) && !g.is_empty());
}

#[test]
fn a_seeded_search_extends_the_seed_and_refuses_what_is_not_larger() {
    let mut adj = vec![Bits::with_len(5); 5];
    for (a, b) in [(0, 1), (0, 2), (1, 2), (2, 3), (3, 4), (2, 4)] {
        adj[a].set(b);
        adj[b].set(a);
    }
    // Vertex 2's neighbourhood {0, 1, 3, 4} holds cliques {0, 1} and {3, 4}.
    let within = adj[2].clone();
    let c = max_clique_above(&adj, &[2], &within, 2, u64::MAX).unwrap();
    assert!(c == vec![0, 1, 2] || c == vec![2, 3, 4], "{c:?}");
    assert_eq!(max_clique_above(&adj, &[2], &within, 3, u64::MAX), None);
}
