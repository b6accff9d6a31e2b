//! Super-feature matching (UMF / LIT): a pair (s, s′) between two ordered sets counts
//! when (1) they are reciprocal nearest neighbours in L2, (2) they pass Lowe's ratio
//! test d1 / d2 ≤ τ, and (3) they carry the same Super-feature ID (row index).
//!
//! On (2): the paper's printed inequality is garbled, and the reference implementation
//! compares the nearest *distance* with the *index* of the second-nearest neighbour.
//! We use the classic form, with d2 the true distance to the second-nearest neighbour.

use super::matching::QuerySet;

/// Number of Super-feature pairs passing all three criteria; the candidate set
/// row-major, as wide as the query's.
pub fn count_matches(query: &QuerySet, candidate: &[f32], tau: f32) -> usize {
    query.matches(candidate, Some(tau)).iter().filter(|m| m.query == m.candidate).count()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn set(rng: &mut StdRng, n: usize, dim: usize) -> Vec<f32> {
        (0..n * dim).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    #[test]
    fn identical_sets_match_every_row() {
        let mut rng = StdRng::seed_from_u64(1);
        let a = set(&mut rng, 64, 16);
        assert_eq!(count_matches(&QuerySet::new(&a, 16), &a, 0.8), 64);
    }

    #[test]
    fn permuted_rows_match_nothing() {
        let mut rng = StdRng::seed_from_u64(2);
        let a = set(&mut rng, 32, 8);
        // Rotate rows by one: every vector still has its exact twin, under another ID.
        let b: Vec<f32> = (0..32).flat_map(|i| a[((i + 1) % 32) * 8..((i + 1) % 32) * 8 + 8].to_vec()).collect();
        assert_eq!(count_matches(&QuerySet::new(&a, 8), &b, 0.8), 0);
    }

    #[test]
    fn near_ties_fail_the_ratio_test() {
        // Query row 0 sits halfway between candidate rows 0 and 1 (d1/d2 ≈ 1).
        let q = [0.0f32, 0.0, 10.0, 10.0];
        let c = [1.0f32, 0.0, 10.0, 10.0, -1.0, 0.01];
        assert_eq!(count_matches(&QuerySet::new(&q, 2), &c, 1.0), 2, "without the ratio test both rows pass");
        assert_eq!(count_matches(&QuerySet::new(&q, 2), &c, 0.8), 1, "the ambiguous row is rejected");
    }

    #[test]
    fn sets_of_different_sizes_and_empty_sets() {
        let mut rng = StdRng::seed_from_u64(3);
        let a = set(&mut rng, 10, 4);
        assert_eq!(count_matches(&QuerySet::new(&a, 4), &a[..6 * 4], 0.8), 6);
        assert_eq!(count_matches(&QuerySet::new(&a, 4), &[], 0.8), 0);
    }
}
