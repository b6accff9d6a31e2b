//! Descriptor correspondences: all pairwise distances as one matrix product, then
//! mutual nearest neighbours with an optional Lowe ratio test. Shared by RANSAC
//! verification and Super-feature matching.

use crate::index::dot;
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
/// wide), as a row-major `|a| × |b|` matrix: `‖x‖² + ‖y‖² − 2⟨x, y⟩`, the norms written
/// first and the inner products accumulated onto them by one GEMM. Rounding can leave
/// entries a hair below zero; consumers clamp where it matters.
pub fn squared_distances(a: &[f32], b: &[f32], dim: usize) -> Vec<f32> {
    if dim == 0 {
        return Vec::new();
    }
    let (na, nb) = (a.len() / dim, b.len() / dim);
    if na == 0 || nb == 0 {
        return vec![0.0; na * nb];
    }
    let norms = |m: &[f32], n: usize| -> Vec<f32> {
        (0..n).map(|i| dot(&m[i * dim..(i + 1) * dim], &m[i * dim..(i + 1) * dim])).collect()
    };
    let (sa, sb) = (norms(a, na), norms(b, nb));
    let mut d = Vec::with_capacity(na * nb);
    for x in &sa {
        d.extend(sb.iter().map(|y| x + y));
    }
    let am = MatRef::from_row_major_slice(&a[..na * dim], na, dim);
    let bm = MatRef::from_row_major_slice(&b[..nb * dim], nb, dim);
    let dm = MatMut::from_row_major_slice_mut(&mut d, na, nb);
    matmul(dm, Accum::Add, am, bm.transpose(), -2.0f32, Par::Seq);
    d
}

/// `min` as a plain select: unlike `f32::min` (IEEE minNum, NaN-aware) this lowers to a
/// single vector instruction. Inputs here are finite.
#[inline(always)]
fn lesser(a: f32, b: f32) -> f32 {
    if b < a {
        b
    } else {
        a
    }
}

#[inline(always)]
fn greater(a: f32, b: f32) -> f32 {
    if b > a {
        b
    } else {
        a
    }
}

/// Index of the smallest value of `row`, that value, and the second-smallest value.
/// The minima come from a branch-free pass over 8 lanes (vectorised by the compiler);
/// the index is then found among the elements of the winning lane only. Ties: the
/// lowest index of the winning lane.
fn two_smallest(row: &[f32]) -> (usize, f32, f32) {
    let (mut m1, mut m2) = ([f32::INFINITY; 8], [f32::INFINITY; 8]);
    let chunks = row.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            m2[l] = lesser(m2[l], greater(m1[l], c[l]));
            m1[l] = lesser(m1[l], c[l]);
        }
    }
    let base = row.len() - rest.len();
    let (mut r1, mut r2, mut ri) = (f32::INFINITY, f32::INFINITY, usize::MAX);
    for (k, &x) in rest.iter().enumerate() {
        if x < r1 {
            (r2, r1, ri) = (r1, x, base + k);
        } else if x < r2 {
            r2 = x;
        }
    }
    let best = (0..8).fold(0, |b, l| if m1[l] < m1[b] { l } else { b });
    let lane_d2 = (0..8).filter(|&l| l != best).fold(m2[best], |acc, l| lesser(acc, m1[l]));
    let d1 = m1[best];
    if r1 < d1 {
        return (ri, r1, lesser(r2, d1));
    }
    let j = (best..base).step_by(8).find(|&j| row[j] == d1).unwrap_or(usize::MAX);
    (j, d1, lesser(lane_d2, r1))
}

/// Mutual nearest neighbours in a row-major `na × nb` squared-distance matrix.
///
/// With `ratio = Some(τ)`, a pair also needs `d1 / d2 ≤ τ` (Lowe), where `d1` and `d2`
/// are the *distances* from the query row to its nearest and second-nearest candidate
/// rows; a query row with a single candidate has no second neighbour and passes.
/// Each candidate row is matched at most once (on exact ties the first query row wins).
pub fn mutual_matches(d: &[f32], na: usize, nb: usize, ratio: Option<f32>) -> Vec<Match> {
    if na == 0 || nb == 0 {
        return Vec::new();
    }
    // Column minima in one streaming pass; row i is column j's nearest iff it attains it.
    let mut col_min = vec![f32::INFINITY; nb];
    for row in d.chunks_exact(nb).take(na) {
        col_min.iter_mut().zip(row).for_each(|(c, &v)| *c = lesser(*c, v));
    }
    let mut taken = vec![false; nb];
    let mut out = Vec::new();
    for (i, row) in d.chunks_exact(nb).take(na).enumerate() {
        let (j, d1, d2) = two_smallest(row);
        if j >= nb || d1 > col_min[j] || taken[j] {
            continue;
        }
        let (d1, d2) = (d1.max(0.0).sqrt(), d2.max(0.0).sqrt());
        if let Some(tau) = ratio {
            if d2.is_finite() && d1 > tau * d2 {
                continue;
            }
        }
        taken[j] = true;
        out.push(Match { query: i, candidate: j, distance: d1 });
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
    fn two_smallest_agrees_with_a_sort_for_every_length() {
        let mut rng = StdRng::seed_from_u64(5);
        for n in 1..40 {
            let row: Vec<f32> = (0..n).map(|_| rng.random_range(0.0..10.0)).collect();
            let (j, d1, d2) = two_smallest(&row);
            let mut sorted = row.clone();
            sorted.sort_by(f32::total_cmp);
            assert_eq!((row[j], d1), (sorted[0], sorted[0]), "n = {n}");
            assert_eq!(d2, if n > 1 { sorted[1] } else { f32::INFINITY }, "n = {n}");
        }
    }

    #[test]
    fn empty_sets_match_nothing() {
        assert!(match_descriptors(&[], &[1.0, 2.0], 2, None).is_empty());
        assert!(match_descriptors(&[1.0, 2.0], &[], 2, Some(0.8)).is_empty());
    }
}
