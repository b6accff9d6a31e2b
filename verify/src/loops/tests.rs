//! The closure graph on simulated 3-robot worlds against their truth: outliers, aliasing, calibration, replay.

use super::*;
use crate::decide::{decide, State};
use crate::loop_sim::{true_drift, world, World};
use crate::pcm::Drift;

/// Precision and recall of the accepted set against the world's truth.
fn score(w: &World, g: &Graph, seed: u64) -> (f64, f64, usize) {
    let truth = w.truth_of(seed);
    let d = decide(g);
    let accepted: Vec<u64> = d.states.iter().filter(|(_, s)| s.0 == State::Accepted).map(|(&id, _)| id).collect();
    let good = accepted.iter().filter(|&&id| truth[id as usize - 1]).count();
    let total_true = truth.iter().filter(|&&t| t).count();
    let precision = if accepted.is_empty() { 1.0 } else { good as f64 / accepted.len() as f64 };
    (precision, good as f64 / total_true as f64, accepted.len())
}

fn run(w: &World, drift: Drift, seed: u64) -> Graph {
    let mut g = Graph::new(Config::default());
    for input in w.inputs(drift, seed) {
        g.add(input);
    }
    g.refresh();
    g
}

#[test]
fn random_outliers_are_rejected_and_true_closures_accepted_at_every_level() {
    for (share, seed) in [(0.0, 1), (0.3, 2), (0.7, 3), (0.9, 4)] {
        let mut w = world(3, 160, seed);
        w.true_closures(150, seed);
        w.outliers(share, seed + 100);
        let g = run(&w, true_drift(), seed);
        let (p, r, n) = score(&w, &g, seed);
        assert!(p >= 0.999, "outliers {share}: precision {p} over {n} accepted");
        assert!(r >= 0.9, "outliers {share}: recall {r}");
    }
}

#[test]
fn a_consistent_aliasing_group_is_outvoted_by_the_third_robot() {
    let mut w = world(3, 160, 9);
    w.true_closures(120, 9);
    let wrong = crate::se3::exp(&[0.0, 0.0, 1.68, 12.0, -7.0, 0.0]);
    w.aliasing(60, &wrong, 10);
    let g = run(&w, true_drift(), 9);
    let (p, r, _) = score(&w, &g, 9);
    assert!(p >= 0.99 && r >= 0.85, "precision {p}, recall {r}");
    let d = decide(&g);
    let a = crate::alignment::align(&g, &d, 1, 0, None);
    assert_eq!(a.state, crate::alignment::AlignState::Aligned);
    // Robot 1's frame in robot 0's: the truth is frames[0]⁻¹ · frames[1].
    let truth = w.frames[0].between(&w.frames[1]);
    let err = truth.between(&a.frames.t);
    assert!(err.angle().to_degrees() < 5.0, "rotation off by {}°", err.angle().to_degrees());
}

#[test]
fn with_two_robots_an_aliasing_group_leaves_the_alignment_ambiguous() {
    let mut w = world(2, 160, 12);
    w.true_closures(40, 12);
    let truth_count = w.closures.len();
    let wrong = crate::se3::exp(&[0.0, 0.0, 1.68, 12.0, -7.0, 0.0]);
    w.aliasing(truth_count + 10, &wrong, 13);
    let g = run(&w, true_drift(), 12);
    let d = decide(&g);
    let a = crate::alignment::align(&g, &d, 1, 0, None);
    assert_eq!(a.state, crate::alignment::AlignState::Ambiguous, "never a confident wrong answer");
    let truth = w.truth_of(12);
    assert!(d.states.iter().all(|(&id, s)| s.0 != State::Accepted || truth[id as usize - 1]));
}

#[test]
fn an_optimistic_drift_model_is_calibrated() {
    let mut w = world(3, 160, 21);
    w.true_closures(150, 21);
    w.outliers(0.3, 22);
    let d = true_drift();
    // 4× too small in variance: the isotropic model is pessimistic across the other
    // directions, so the check still passes the true closures.
    let g = run(&w, Drift { rot: d.rot / 4.0, trans: d.trans / 4.0 }, 21);
    let (p, r, _) = score(&w, &g, 21);
    assert!(p >= 0.999 && r >= 0.85, "4×: precision {p}, recall {r}");
    // 64× too small: the calibration scales it back; without it, recall collapses.
    let small = Drift { rot: d.rot / 64.0, trans: d.trans / 64.0 };
    let g = run(&w, small, 21);
    assert!(g.scale >= 4.0, "scale {}", g.scale);
    let (p, r, _) = score(&w, &g, 21);
    assert!(p >= 0.999 && r >= 0.85, "64×: precision {p}, recall {r}");
    let mut fixed = Graph::new(Config { calibrate: false, ..Config::default() });
    w.inputs(small, 21).into_iter().for_each(|i| fixed.add(i));
    fixed.refresh();
    let (_, r_fixed, _) = score(&w, &fixed, 21);
    assert!(r_fixed < r, "calibrated recall {r}, fixed {r_fixed}");
    // 64× too large: tightened (with a 4× margin), still every true closure in.
    let large = Drift { rot: d.rot * 64.0, trans: d.trans * 64.0 };
    let g = run(&w, large, 21);
    assert!(g.scale < 1.0, "scale {}", g.scale);
    let (p, r, _) = score(&w, &g, 21);
    assert!(p >= 0.999 && r >= 0.95, "64× too large: precision {p}, recall {r}");
}

#[test]
fn replaying_the_closures_in_order_builds_the_same_graph() {
    let mut w = world(3, 120, 31);
    w.true_closures(80, 31);
    w.outliers(0.5, 32);
    let inputs = w.inputs(true_drift(), 31);
    let mut live = Graph::new(Config::default());
    for (k, input) in inputs.iter().enumerate() {
        live.add(*input);
        if k % 17 == 0 {
            live.refresh();
        }
    }
    live.refresh();
    let again = run(&w, true_drift(), 31);
    let (a, b) = (decide(&live), decide(&again));
    assert_eq!(a.states, b.states);
    // Removing a closure and replaying is the same as never having added it.
    let gone = inputs[5].id;
    live.remove(gone);
    live.refresh();
    let mut without = Graph::new(Config::default());
    inputs.iter().filter(|i| i.id != gone).for_each(|i| without.add(*i));
    without.refresh();
    assert_eq!(decide(&live).states, decide(&without).states);
}

#[test]
fn a_pessimistic_drift_model_lets_no_outlier_in_at_90_percent() {
    // 16× too large a variance with 90 % random outliers: the loose sets that the
    // calibration used to read are full of outliers there, so it never tightened, and
    // outliers that fit within 4σ of the truth joined the largest sets.
    let d = true_drift();
    let large = Drift { rot: d.rot * 16.0, trans: d.trans * 16.0 };
    let (mut wrong, mut right, mut total) = (0, 0, 0);
    for seed in 1..=6u64 {
        let mut w = world(3, 200, seed);
        w.true_closures(70, seed);
        w.outliers(0.9, seed + 300);
        let g = run(&w, large, seed);
        let (p, r, n) = score(&w, &g, seed);
        let good = (p * n as f64).round() as usize;
        wrong += n - good;
        right += good;
        total += (good as f64 / r.max(1e-9)).round() as usize;
    }
    assert_eq!(wrong, 0, "{wrong} outliers accepted beside {right} true closures");
    assert!(right as f64 >= 0.95 * total as f64, "recall {right} of {total}");
}
