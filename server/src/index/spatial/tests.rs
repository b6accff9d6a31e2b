//! The spatial index against a brute-force oracle (a map of id → position filtered with
//! the same `Near::contains`), with the positions ground robots produce: z = 0, many
//! exact duplicates, points exactly on the query's boundary, and a few absurdly far ones.

use super::*;
use proptest::prelude::*;
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::BTreeMap;

fn oracle(all: &BTreeMap<u64, [f64; 3]>, near: &Near) -> Vec<u64> {
    all.iter().filter(|(_, p)| near.contains(**p)).map(|(id, _)| *id).collect()
}

fn got(ix: &SpatialIndex, near: &Near) -> Vec<u64> {
    let mut v = ix.within(near, usize::MAX).expect("no limit");
    v.sort_unstable();
    v
}

#[test]
fn a_rebuilt_tree_of_z0_duplicates_answers_like_brute_force() {
    let mut rng = StdRng::seed_from_u64(3);
    let mut ix = SpatialIndex::default();
    let mut all = BTreeMap::new();
    // 20k places on a 1 km plane, a third of them on 50 shared spots.
    let spots: Vec<[f64; 3]> =
        (0..50).map(|_| [rng.random_range(0.0..1000.0), rng.random_range(0.0..1000.0), 0.0]).collect();
    for id in 1..=20_000u64 {
        let p = if id % 3 == 0 {
            spots[rng.random_range(0..spots.len())]
        } else {
            [rng.random_range(0.0..1000.0), rng.random_range(0.0..1000.0), 0.0]
        };
        ix.insert(id, p);
        all.insert(id, p);
    }
    ix.rebuild_now();
    assert_eq!((ix.len(), ix.tree_len()), (20_000, 20_000));
    for i in 0..200 {
        let center = if i % 2 == 0 { spots[i % spots.len()] } else { all[&(i as u64 + 1)] };
        for radius in [0.0, 1.0, 20.0, 150.0] {
            let near = Near { center, radius_m: radius };
            assert_eq!(got(&ix, &near), oracle(&all, &near), "center {center:?} radius {radius}");
        }
        // A radius exactly at some place's distance: that place is on the boundary.
        let other = all[&rng.random_range(1..=20_000u64)];
        let r = other.iter().zip(center.iter()).map(|(a, b)| (a - b) * (a - b)).sum::<f64>().sqrt();
        let near = Near { center, radius_m: r };
        assert_eq!(got(&ix, &near), oracle(&all, &near), "boundary radius {r}");
    }
}

#[test]
fn the_limit_and_the_enclosing_ball_send_big_balls_to_the_full_scan() {
    let mut ix = SpatialIndex::default();
    for id in 1..=1000u64 {
        ix.insert(id, [id as f64, 0.0, 0.0]);
    }
    ix.rebuild_now();
    let near = Near { center: [500.0, 0.0, 0.0], radius_m: 10.0 };
    assert_eq!(ix.within(&near, 100).map(|v| v.len()), Some(21));
    assert_eq!(ix.within(&near, 20), None);
    // Encloses the whole box: no tree query, straight to None.
    assert_eq!(ix.within(&Near { center: [0.0; 3], radius_m: 1e6 }, 100), None);
    assert_eq!(ix.within(&Near { center: [0.0; 3], radius_m: 1e6 }, 1000).map(|v| v.len()), Some(1000));
}

#[test]
fn changes_made_while_a_rebuild_is_in_flight_survive_its_install() {
    let mut ix = SpatialIndex::with_min_churn(10);
    let mut all = BTreeMap::new();
    for id in 1..=100u64 {
        ix.insert(id, [id as f64, 0.0, 0.0]);
        all.insert(id, [id as f64, 0.0, 0.0]);
    }
    let job = ix.rebuild_job().expect("100 > 10 changes");
    assert!(ix.rebuild_job().is_none(), "one job at a time");
    // Meanwhile: delete, move, add, and re-add a deleted id elsewhere.
    for id in [5u64, 6, 7] {
        ix.remove(id);
        all.remove(&id);
    }
    ix.insert(10, [1e13, 0.0, 0.0]);
    all.insert(10, [1e13, 0.0, 0.0]);
    ix.insert(11, [-3.0, 0.0, 0.0]);
    all.insert(11, [-3.0, 0.0, 0.0]);
    ix.insert(500, [50.0, 0.0, 0.0]);
    all.insert(500, [50.0, 0.0, 0.0]);
    ix.insert(6, [60.0, 0.0, 0.0]);
    all.insert(6, [60.0, 0.0, 0.0]);
    ix.install(job.build());
    assert_eq!(ix.len(), all.len());
    assert_eq!(ix.tree_len(), 100 - 5, "ids 5, 6, 7, 10, 11 left the new tree");
    for (center, r) in [([0.0, 0.0, 0.0], 8.0), ([50.0, 0.0, 0.0], 11.0), ([1e13, 0.0, 0.0], 1.0), ([0.0; 3], 1e14)] {
        let near = Near { center, radius_m: r };
        assert_eq!(got(&ix, &near), oracle(&all, &near), "{near:?}");
    }
    // A job cut before rebuild_now is stale and ignored.
    let stale = ix.start_rebuild().unwrap();
    ix.rebuild_now();
    ix.remove(1);
    all.remove(&1);
    ix.install(stale.build());
    let near = Near { center: [0.0; 3], radius_m: 1e14 };
    assert_eq!(got(&ix, &near), oracle(&all, &near));
}

#[derive(Clone, Debug)]
enum Op {
    Insert(u64, [f64; 3]),
    Remove(u64),
    /// Cut a rebuild job (if none is pending).
    Cut,
    /// Build and install the pending job.
    Install,
    RebuildNow,
    Query([f64; 3], f64, usize),
}

/// Positions: a 4 × 4 grid at z = 0 (duplicates galore), a continuous plane at z = 0,
/// general 3-D points, and coordinates the tree must not hold.
fn position() -> impl Strategy<Value = [f64; 3]> {
    prop_oneof![
        4 => (0..4i32, 0..4i32).prop_map(|(x, y)| [f64::from(x) * 2.5, f64::from(y) * 2.5, 0.0]),
        4 => (-20.0..20.0f64, -20.0..20.0f64).prop_map(|(x, y)| [x, y, 0.0]),
        2 => (-20.0..20.0f64, -20.0..20.0f64, -5.0..5.0f64).prop_map(|(x, y, z)| [x, y, z]),
        1 => prop_oneof![Just([1e13, 0.0, 0.0]), Just([f64::MAX, -f64::MAX, 0.0]), Just([0.0, 0.0, -1e300])],
    ]
}

fn op() -> impl Strategy<Value = Op> {
    prop_oneof![
        8 => (0..200u64, position()).prop_map(|(id, p)| Op::Insert(id, p)),
        3 => (0..200u64).prop_map(Op::Remove),
        1 => Just(Op::Cut),
        1 => Just(Op::Install),
        1 => Just(Op::RebuildNow),
        4 => (position(), prop_oneof![Just(0.0), Just(2.5), 0.0..30.0f64, Just(1e200)], 0..300usize)
            .prop_map(|(c, r, l)| Op::Query(c, r, l)),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, rng_seed: proptest::test_runner::RngSeed::Fixed(13), ..ProptestConfig::default() })]

    #[test]
    fn interleaved_adds_deletes_rebuilds_and_queries_match_brute_force(ops in prop::collection::vec(op(), 1..400)) {
        let mut ix = SpatialIndex::with_min_churn(8);
        let mut all = BTreeMap::new();
        let mut pending = None;
        for op in ops {
            match op {
                Op::Insert(id, p) => {
                    ix.insert(id, p);
                    all.insert(id, p);
                    if pending.is_none() {
                        pending = ix.rebuild_job();
                    }
                }
                Op::Remove(id) => {
                    ix.remove(id);
                    all.remove(&id);
                }
                Op::Cut => pending = pending.or_else(|| ix.start_rebuild()),
                Op::Install => {
                    if let Some(job) = pending.take() {
                        ix.install(job.build());
                    }
                }
                Op::RebuildNow => {
                    ix.rebuild_now();
                    pending = None;
                }
                Op::Query(center, radius_m, limit) => {
                    let near = Near { center, radius_m };
                    let want = oracle(&all, &near);
                    let mut have = ix.within(&near, limit);
                    have.iter_mut().for_each(|v| v.sort_unstable());
                    if want.len() <= limit {
                        prop_assert_eq!(have, Some(want));
                    } else {
                        prop_assert_eq!(have, None);
                    }
                }
            }
            prop_assert_eq!(ix.len(), all.len());
        }
    }
}
