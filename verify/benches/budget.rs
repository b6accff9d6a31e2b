//! What one period's choice costs: `budget::select` over 5 000 candidate pairs (the
//! issue's bound: 10 ms), beside the yardstick of Swarm-SLAM's greedy selection, which
//! is a sort by similarity, on the same candidates. `cargo bench -p placedb-verify --bench budget`.

use placedb_verify::budget::{select, Candidate, Limits, SuccessModel};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn candidates(rng: &mut StdRng, n: usize, robots: u32, priced: bool) -> Vec<Candidate> {
    (0..n)
        .map(|i| {
            let (ra, rb) = (rng.random_range(0..robots), rng.random_range(0..robots));
            let cost = |rng: &mut StdRng| if priced && rng.random_bool(0.8) { 180_000 } else { 0 };
            Candidate {
                a: i as u64 * 2,
                b: rng.random_range(0..n as u64 * 2),
                robot_a: ra,
                robot_b: rb,
                comp_a: ra,
                comp_b: if rb % 2 == 0 { rb } else { ra },
                p: rng.random_range(0.0..1.0),
                cost_a: cost(rng),
                cost_b: cost(rng),
            }
        })
        .collect()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let mut rng = StdRng::seed_from_u64(25);
    // A success model fitted to 10 000 outcomes, as a map's history holds at most.
    let history: Vec<(f32, bool)> = (0..10_000)
        .map(|_| {
            let d = rng.random_range(0.0..1.0f32);
            (d, rng.random_bool((1.0 - d as f64).clamp(0.0, 1.0)))
        })
        .collect();
    let t = Instant::now();
    let model = SuccessModel::fit(&history, 2.0);
    let fit_ms = t.elapsed().as_secs_f64() * 1e3;
    println!("success model fit on 10 000 outcomes: {fit_ms:.2} ms (p(0.2) = {:.3})", model.p(0.2));
    println!("{:<36} {:>12} {:>16}", "5 000 candidates", "select (ms)", "sort by sim (ms)");
    for (robots, priced) in [(3u32, false), (3, true), (8, false), (8, true)] {
        let cands = candidates(&mut rng, 5_000, robots, priced);
        let limits =
            Limits { pairs: 5 * robots as usize, bytes: if priced { vec![400_000; robots as usize] } else { vec![] } };
        let (mut ours, mut sort) = (Vec::new(), Vec::new());
        for _ in 0..20 {
            let t = Instant::now();
            let chosen = select(&cands, &limits, 4.0);
            ours.push(t.elapsed().as_secs_f64() * 1e3);
            assert!(!chosen.is_empty());
            let t = Instant::now();
            let mut order: Vec<usize> = (0..cands.len()).collect();
            order.sort_by(|&x, &y| cands[y].p.total_cmp(&cands[x].p));
            std::hint::black_box(&order[..limits.pairs]);
            sort.push(t.elapsed().as_secs_f64() * 1e3);
        }
        let label = format!("{robots} robots, {} pairs{}", limits.pairs, if priced { ", 400 KB each" } else { "" });
        println!("{label:<36} {:>12.3} {:>16.3}", median(ours), median(sort));
    }
}
