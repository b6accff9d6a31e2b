//! Unit tests of the correspondence search (`matching.rs`): both backends against a
//! brute-force reference, ties, ratio test and degenerate shapes.
use super::*;
use rand::{rngs::StdRng, Rng, SeedableRng};

fn rand_set(rng: &mut StdRng, n: usize, dim: usize) -> Vec<f32> {
    (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect()
}

#[test]
fn gemm_distances_equal_direct_ones() {
    let mut rng = StdRng::seed_from_u64(1);
    let (na, nb, dim) = (17, 23, 33);
    let (a, b) = (rand_set(&mut rng, na, dim), rand_set(&mut rng, nb, dim));
    let d = squared_distances(&a, &b, dim);
    for i in 0..na {
        for j in 0..nb {
            let direct: f32 = (0..dim).map(|k| (a[i * dim + k] - b[j * dim + k]).powi(2)).sum();
            assert!((d[i * nb + j] - direct).abs() < 1e-4, "({i},{j})");
        }
    }
}

/// The backend this CPU runs against the portable one, on sizes that leave partial
/// row blocks and column tiles; on a CPU without AVX-512 both are the portable one.
#[test]
fn both_backends_agree() {
    let mut rng = StdRng::seed_from_u64(3);
    for (na, nb, dim) in
        [(1, 1, 1), (7, 33, 5), (64, 64, 128), (90, 50, 20), (300, 300, 128), (200, 190, 32), (9, 2, 3)]
    {
        let (a, mut b) = (rand_set(&mut rng, na, dim), rand_set(&mut rng, nb, dim));
        // Some exact twins, so that there are mutual pairs and exact ties to break.
        for j in (0..nb.min(na)).step_by(3) {
            b[j * dim..(j + 1) * dim].copy_from_slice(&a[j * dim..(j + 1) * dim]);
        }
        let (f, g) = (QuerySet::new(&a, dim).nearest(&b), nearest_generic(&a, &b, dim));
        assert_eq!(f.best, g.best, "{na}×{nb}×{dim}");
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() <= 1e-4 * (1.0 + q.abs()));
        assert!(close(&f.d1, &g.d1) && close(&f.col_min, &g.col_min), "{na}×{nb}×{dim}");
        let finite_d2 = |v: &[f32]| v.iter().map(|x| if x.is_finite() { *x } else { -1.0 }).collect::<Vec<_>>();
        assert!(close(&finite_d2(&f.d2), &finite_d2(&g.d2)), "{na}×{nb}×{dim}");
        let pairs = |n: &Nearest| mutual(n, Some(0.8)).iter().map(|m| (m.query, m.candidate)).collect::<Vec<_>>();
        assert_eq!(pairs(&f), pairs(&g), "{na}×{nb}×{dim}");
    }
}

/// Bands of one, a few and all rows give the same reductions as one whole matrix.
#[test]
fn tiling_the_portable_backend_changes_nothing() {
    let mut rng = StdRng::seed_from_u64(4);
    for (na, nb, dim) in [(1, 1, 1), (37, 29, 16), (130, 7, 8), (5, 200, 3)] {
        let (a, mut b) = (rand_set(&mut rng, na, dim), rand_set(&mut rng, nb, dim));
        for j in (0..nb.min(na)).step_by(4) {
            b[j * dim..(j + 1) * dim].copy_from_slice(&a[j * dim..(j + 1) * dim]);
        }
        let whole = nearest_tiled(&a, &b, dim, usize::MAX);
        // The GEMM may block a smaller product differently: equal up to rounding.
        let close = |x: &[f32], y: &[f32]| {
            x.len() == y.len() && x.iter().zip(y).all(|(p, q)| p == q || (p - q).abs() <= 1e-5 * (1.0 + q.abs()))
        };
        for tile in [1, nb, 3 * nb + 1, 10 * nb] {
            let t = nearest_tiled(&a, &b, dim, tile);
            assert_eq!(t.best, whole.best, "{na}×{nb}×{dim}, tile {tile}");
            assert!(close(&t.d1, &whole.d1) && close(&t.d2, &whole.d2), "{na}×{nb}×{dim}, tile {tile}");
            assert!(close(&t.col_min, &whole.col_min), "{na}×{nb}×{dim}, tile {tile}");
        }
    }
}

#[test]
fn ties_go_to_the_lowest_column() {
    // Candidate rows 3 and 20 and 37 are all exact copies of the only query row.
    let dim = 4;
    let q = [0.5f32, -0.25, 1.0, 2.0];
    let mut c: Vec<f32> = (0..40 * dim).map(|i| 10.0 + i as f32).collect();
    for j in [37, 20, 3] {
        c[j * dim..(j + 1) * dim].copy_from_slice(&q);
    }
    let n = QuerySet::new(&q, dim).nearest(&c);
    assert_eq!((n.best[0], n.d1[0], n.d2[0]), (3, 0.0, 0.0));
    assert_eq!(match_descriptors(&q, &c, dim, None).len(), 1);
}

#[test]
fn mutual_nn_recovers_a_permutation_and_ratio_rejects_near_ties() {
    let mut rng = StdRng::seed_from_u64(2);
    let dim = 16;
    let a = rand_set(&mut rng, 50, dim);
    let perm: Vec<usize> = (0..50).map(|i| (i * 7) % 50).collect();
    let mut b = vec![0.0; 50 * dim];
    for (i, &p) in perm.iter().enumerate() {
        for k in 0..dim {
            b[p * dim + k] = a[i * dim + k] + rng.random_range(-0.01..0.01);
        }
    }
    let m = match_descriptors(&a, &b, dim, Some(0.8));
    assert_eq!(m.len(), 50);
    assert!(m.iter().all(|m| perm[m.query] == m.candidate));

    // Two candidates equally close to the query: mutual NN may hold, ratio must not.
    let q = [0.0f32, 0.0];
    let c = [1.0f32, 0.0, -1.0, 0.0];
    assert_eq!(match_descriptors(&q, &c, 2, None).len(), 1);
    assert!(match_descriptors(&q, &c, 2, Some(0.8)).is_empty());
}

#[test]
fn two_smallest_agrees_with_a_sort_for_every_length() {
    let mut rng = StdRng::seed_from_u64(5);
    for n in 1..40 {
        let row: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..10.0)).collect();
        let (j, d1, d2) = two_smallest(&row);
        let mut sorted = row.clone();
        sorted.sort_by(f32::total_cmp);
        assert_eq!((row[j], d1), (sorted[0], sorted[0]), "n = {n}");
        assert_eq!(d2, if n > 1 { sorted[1] } else { f32::INFINITY }, "n = {n}");
        // The minimum twice: the lower index wins and the runner-up is the minimum.
        if n > 1 {
            let mut tied = row.clone();
            let (p, q) = (rng.random_range(0..n), rng.random_range(0..n));
            if p != q {
                tied[p] = -1.0;
                tied[q] = -1.0;
                assert_eq!(two_smallest(&tied), (p.min(q), -1.0, -1.0), "n = {n}, at {p} and {q}");
            }
        }
    }
}

#[test]
fn empty_sets_match_nothing() {
    assert!(match_descriptors(&[], &[1.0, 2.0], 2, None).is_empty());
    assert!(match_descriptors(&[1.0, 2.0], &[], 2, Some(0.8)).is_empty());
}
