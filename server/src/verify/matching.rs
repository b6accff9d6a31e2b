//! Descriptor correspondences: all pairwise distances as one matrix product, then
//! mutual nearest neighbours with an optional Lowe ratio test. Shared by RANSAC
//! verification and Super-feature matching.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// One correspondence: row `query` of the first set ↔ row `candidate` of the second.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub query: usize,
    pub candidate: usize,
    /// Euclidean descriptor distance.
    pub distance: f32,
}

/// Squared L2 distances between the rows of `a` and of `b` (both row-major, `dim`
/// wide), as a row-major `|a| × |b|` matrix: `‖x‖² + ‖y‖² − 2⟨x, y⟩`, with the inner
/// products from one GEMM.
pub fn squared_distances(a: &[f32], b: &[f32], dim: usize) -> Vec<f32> {
    if dim == 0 {
        return Vec::new();
    }
    let (na, nb) = (a.len() / dim, b.len() / dim);
    let mut d = vec![0.0f32; na * nb];
    if na == 0 || nb == 0 {
        return d;
    }
    let am = MatRef::from_row_major_slice(&a[..na * dim], na, dim);
    let bm = MatRef::from_row_major_slice(&b[..nb * dim], nb, dim);
    let dm = MatMut::from_row_major_slice_mut(&mut d, na, nb);
    matmul(dm, Accum::Replace, am, bm.transpose(), -2.0f32, Par::Seq);
    let norms = |m: &[f32], n: usize| -> Vec<f32> {
        (0..n).map(|i| m[i * dim..(i + 1) * dim].iter().map(|x| x * x).sum()).collect()
    };
    let (sa, sb) = (norms(a, na), norms(b, nb));
    for i in 0..na {
        let row = &mut d[i * nb..(i + 1) * nb];
        for (j, v) in row.iter_mut().enumerate() {
            *v = (*v + sa[i] + sb[j]).max(0.0);
        }
    }
    d
}

/// Index and squared distance of the nearest and second-nearest entries of `row`.
fn two_smallest(row: impl Iterator<Item = f32>) -> (usize, f32, f32) {
    let (mut best, mut d1, mut d2) = (usize::MAX, f32::INFINITY, f32::INFINITY);
    for (j, d) in row.enumerate() {
        if d < d1 {
            d2 = d1;
            d1 = d;
            best = j;
        } else if d < d2 {
            d2 = d;
        }
    }
    (best, d1, d2)
}

/// Mutual nearest neighbours in a row-major `na × nb` squared-distance matrix.
///
/// With `ratio = Some(τ)`, a pair also needs `d1 / d2 ≤ τ` (Lowe), where `d1` and `d2`
/// are the *distances* from the query row to its nearest and second-nearest candidate
/// rows; a query row with a single candidate has no second neighbour and passes.
pub fn mutual_matches(d: &[f32], na: usize, nb: usize, ratio: Option<f32>) -> Vec<Match> {
    if na == 0 || nb == 0 {
        return Vec::new();
    }
    // Nearest query row of every candidate column, in one pass over the matrix.
    let mut col_best = vec![(usize::MAX, f32::INFINITY); nb];
    for i in 0..na {
        for (j, &v) in d[i * nb..(i + 1) * nb].iter().enumerate() {
            if v < col_best[j].1 {
                col_best[j] = (i, v);
            }
        }
    }
    let mut out = Vec::new();
    for i in 0..na {
        let (j, d1, d2) = two_smallest(d[i * nb..(i + 1) * nb].iter().copied());
        if j == usize::MAX || col_best[j].0 != i {
            continue;
        }
        if let Some(tau) = ratio {
            if d2.is_finite() && d1.sqrt() > tau * d2.sqrt() {
                continue;
            }
        }
        out.push(Match { query: i, candidate: j, distance: d1.sqrt() });
    }
    out
}

/// Correspondences between two descriptor sets (row-major, `dim` wide).
pub fn match_descriptors(a: &[f32], b: &[f32], dim: usize, ratio: Option<f32>) -> Vec<Match> {
    if dim == 0 {
        return Vec::new();
    }
    let d = squared_distances(a, b, dim);
    mutual_matches(&d, a.len() / dim, b.len() / dim, ratio)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    #[test]
    fn gemm_distances_equal_direct_ones() {
        let mut rng = StdRng::seed_from_u64(1);
        let (na, nb, dim) = (17, 23, 33);
        let a: Vec<f32> = (0..na * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..nb * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let d = squared_distances(&a, &b, dim);
        for i in 0..na {
            for j in 0..nb {
                let direct: f32 = (0..dim).map(|k| (a[i * dim + k] - b[j * dim + k]).powi(2)).sum();
                assert!((d[i * nb + j] - direct).abs() < 1e-4, "({i},{j})");
            }
        }
    }

    #[test]
    fn mutual_nn_recovers_a_permutation_and_ratio_rejects_near_ties() {
        let mut rng = StdRng::seed_from_u64(2);
        let dim = 16;
        let a: Vec<f32> = (0..50 * dim).map(|_| rng.random_range(-1.0..1.0)).collect();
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
    fn empty_sets_match_nothing() {
        assert!(match_descriptors(&[], &[1.0, 2.0], 2, None).is_empty());
        assert!(match_descriptors(&[1.0, 2.0], &[], 2, Some(0.8)).is_empty());
    }
}
