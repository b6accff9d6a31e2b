//! The greedy selection against the exhaustive optimum on small inputs, and the success
//! model against the rate it was sampled from.

use super::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Random candidates among `places` places of `robots` robots in `comps` components.
fn world(rng: &mut StdRng, n: usize, places: u64, robots: u32, comps: u32, cost: bool) -> Vec<Candidate> {
    let robot_of = |p: u64| (p % robots as u64) as u32;
    (0..n)
        .map(|_| {
            let a = rng.random_range(0..places);
            let mut b = rng.random_range(0..places);
            if b == a {
                b = (a + 1) % places;
            }
            let (ra, rb) = (robot_of(a), robot_of(b));
            let price = |rng: &mut StdRng| if cost && rng.random_bool(0.7) { rng.random_range(1..10u64) } else { 0 };
            Candidate {
                a,
                b,
                robot_a: ra,
                robot_b: rb,
                comp_a: ra % comps,
                comp_b: rb % comps,
                p: rng.random_range(0.0..1.0),
                cost_a: price(rng),
                cost_b: price(rng),
            }
        })
        .collect()
}

/// The best feasible set of at most `limits.pairs` candidates, by enumeration.
fn optimum(cands: &[Candidate], limits: &Limits, weight: f64) -> f64 {
    let n = cands.len();
    let mut best = 0.0f64;
    for mask in 0u32..(1 << n) {
        if mask.count_ones() as usize > limits.pairs {
            continue;
        }
        let set: Vec<usize> = (0..n).filter(|i| mask & (1 << i) != 0).collect();
        if feasible(cands, &set, limits) {
            best = best.max(gain(cands, &set, weight));
        }
    }
    best
}

#[test]
fn without_connectivity_or_bytes_the_greedy_choice_is_the_optimum() {
    let mut rng = StdRng::seed_from_u64(1);
    for _ in 0..40 {
        let cands = world(&mut rng, 12, 8, 3, 1, false);
        let limits = Limits { pairs: rng.random_range(1..6), bytes: vec![] };
        let got = select(&cands, &limits, 10.0);
        assert!(feasible(&cands, &got, &limits));
        let (g, best) = (gain(&cands, &got, 10.0), optimum(&cands, &limits, 10.0));
        assert!((g - best).abs() < 1e-9, "greedy {g} vs optimum {best}");
    }
}

#[test]
fn with_connectivity_the_greedy_choice_is_within_its_bound_and_usually_optimal() {
    let mut rng = StdRng::seed_from_u64(2);
    let (mut optimal, runs) = (0, 60);
    for _ in 0..runs {
        let cands = world(&mut rng, 12, 9, 3, 3, false);
        let limits = Limits { pairs: rng.random_range(1..5), bytes: vec![] };
        let got = select(&cands, &limits, 5.0);
        let (g, best) = (gain(&cands, &got, 5.0), optimum(&cands, &limits, 5.0));
        assert!(g >= (1.0 - (-1f64).exp()) * best - 1e-9, "greedy {g} below the 1-1/e bound of {best}");
        optimal += usize::from(g >= best - 1e-9);
    }
    assert!(optimal * 10 >= runs * 8, "greedy optimal on {optimal} of {runs}");
}

#[test]
fn byte_allowances_are_never_exceeded_and_the_choice_stays_close_to_the_optimum() {
    let mut rng = StdRng::seed_from_u64(3);
    let (mut worst, mut sum, runs) = (1.0f64, 0.0, 60);
    for _ in 0..runs {
        let cands = world(&mut rng, 12, 9, 3, 2, true);
        let limits = Limits { pairs: rng.random_range(1..6), bytes: (0..3).map(|_| rng.random_range(5..25)).collect() };
        let got = select(&cands, &limits, 5.0);
        assert!(feasible(&cands, &got, &limits), "{got:?} overspends {limits:?}");
        let best = optimum(&cands, &limits, 5.0);
        let ratio = if best > 0.0 { gain(&cands, &got, 5.0) / best } else { 1.0 };
        worst = worst.min(ratio);
        sum += ratio;
    }
    assert!(sum / runs as f64 >= 0.9, "mean share of the optimum {}", sum / runs as f64);
    assert!(worst >= 0.5, "worst share of the optimum {worst}");
}

#[test]
fn a_shared_endpoint_is_paid_once() {
    let c = |b: u64| Candidate { a: 1, b, robot_a: 0, robot_b: 1, comp_a: 0, comp_b: 0, p: 0.5, cost_a: 10, cost_b: 0 };
    let cands = [c(2), c(3), c(4)];
    let limits = Limits { pairs: 3, bytes: vec![10, 10] };
    assert_eq!(select(&cands, &limits, 1.0), vec![0, 1, 2], "place 1's features serve all three");
    assert!(!feasible(&cands, &[0, 1], &Limits { pairs: 3, bytes: vec![9, 10] }));
}

#[test]
fn an_unconnected_robot_is_joined_before_more_closures_between_connected_ones() {
    // Robots 0 and 1 share a component; robot 2 is alone. A likelier pair between 0 and 1
    // loses to a less likely one that would connect robot 2.
    let pair = |a, b, ra, rb, p| Candidate {
        a,
        b,
        robot_a: ra,
        robot_b: rb,
        comp_a: if ra == 2 { 1 } else { 0 },
        comp_b: if rb == 2 { 1 } else { 0 },
        p,
        cost_a: 0,
        cost_b: 0,
    };
    let cands = [pair(1, 2, 0, 1, 0.9), pair(3, 4, 0, 2, 0.4)];
    assert_eq!(select(&cands, &Limits { pairs: 1, bytes: vec![] }, 2.0), vec![1]);
    assert_eq!(select(&cands, &Limits { pairs: 1, bytes: vec![] }, 0.0), vec![0]);
}

#[test]
fn the_success_model_falls_with_distance_and_learns_the_sampled_rate() {
    let mut rng = StdRng::seed_from_u64(4);
    // True rate: 0.9 below distance 0.3, 0.2 above.
    let truth = |d: f32| if d < 0.3 { 0.9 } else { 0.2 };
    let history: Vec<(f32, bool)> = (0..4000)
        .map(|_| {
            let d = rng.random_range(0.0..0.8f32);
            (d, rng.random_bool(truth(d)))
        })
        .collect();
    let m = SuccessModel::fit(&history, 2.0);
    let mut last = 1.0;
    for i in 0..80 {
        let d = i as f32 / 100.0;
        let p = m.p(d);
        assert!(p <= last + 1e-12, "p rises at {d}");
        last = p;
    }
    for d in [0.05f32, 0.25, 0.4, 0.7] {
        assert!((m.p(d) - truth(d)).abs() < 0.08, "p({d}) = {} vs {}", m.p(d), truth(d));
    }
    assert_eq!(m.outcomes(), 4000.0);
    let empty = SuccessModel::fit(&[], 2.0);
    assert!(empty.p(0.1) > empty.p(0.9), "the prior ranks by similarity");
}

#[test]
fn under_a_tight_allowance_pairs_that_share_an_upload_win() {
    // Robot 0 can send one keyframe's features this period. Three pairs share place 1;
    // one likelier pair needs place 9 alone.
    let pair = |a, b, p| Candidate { a, b, robot_a: 0, robot_b: 1, comp_a: 0, comp_b: 0, p, cost_a: 10, cost_b: 0 };
    let cands = [pair(9, 20, 0.9), pair(1, 21, 0.5), pair(1, 22, 0.5), pair(1, 23, 0.5)];
    let limits = Limits { pairs: 4, bytes: vec![10, 100] };
    let got = select(&cands, &limits, 0.0);
    assert_eq!(got, vec![1, 2, 3], "one upload serves three pairs");
    assert!((gain(&cands, &got, 0.0) - optimum(&cands, &limits, 0.0)).abs() < 1e-9);
}
