//! Place-recognition metrics (../shared/REFERENCE.md, "How results are judged"): Recall@N,
//! top-1 % recall, and precision–recall over the same-place threshold θ. Pure functions.

/// One answered query: for each returned hit in rank order, whether it is a positive
/// (within the radius of the query's true position), and the top-1 score.
#[derive(Clone, Debug, PartialEq)]
pub struct Ranked {
    pub positive: Vec<bool>,
    pub top_score: Option<f32>,
    /// The server's own same-place decision (`is_match`) on the top hit.
    pub top_match: bool,
}

/// (precision, recall) of the server's same-place decision on the top hit: a claimed
/// match is right when the top hit is a positive; recall is over all queries.
pub fn decision(queries: &[Ranked]) -> (f64, f64) {
    let claimed = queries.iter().filter(|q| q.top_match).count();
    let right = queries.iter().filter(|q| q.top_match && q.positive.first().copied().unwrap_or(false)).count();
    (if claimed > 0 { right as f64 / claimed as f64 } else { 1.0 }, right as f64 / queries.len().max(1) as f64)
}

/// Recall@1..=max_n: share of queries whose top N hold a positive. Every query given
/// here must have at least one positive in the database (the caller skips the others).
pub fn recall_at(queries: &[Ranked], max_n: usize) -> Vec<f64> {
    if queries.is_empty() {
        return vec![0.0; max_n];
    }
    (1..=max_n)
        .map(|n| queries.iter().filter(|q| q.positive.iter().take(n).any(|p| *p)).count() as f64 / queries.len() as f64)
        .collect()
}

/// N of "top-1 % recall": max(1, round(1 % of the database size)).
pub fn one_percent_n(database_size: usize) -> usize {
    ((database_size as f64 * 0.01).round() as usize).max(1)
}

/// A point of the precision–recall curve at threshold θ (accept top-1 when score > θ).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PrPoint {
    pub threshold: f32,
    pub precision: f64,
    pub recall: f64,
}

/// Sweeps θ over every distinct top-1 score, from the highest down. Recall is the share
/// of all queries whose accepted top-1 is a positive; precision the share of accepted
/// top-1s that are positives.
pub fn precision_recall(queries: &[Ranked]) -> Vec<PrPoint> {
    let mut scored: Vec<(f32, bool)> =
        queries.iter().filter_map(|q| q.top_score.map(|s| (s, q.positive.first().copied().unwrap_or(false)))).collect();
    scored.sort_by(|a, b| b.0.total_cmp(&a.0));
    let total = queries.len().max(1) as f64;
    let mut out = Vec::new();
    let (mut accepted, mut correct) = (0usize, 0usize);
    let mut i = 0;
    while i < scored.len() {
        let s = scored[i].0;
        // Accept every query scoring ≥ s, i.e. θ just below s.
        while i < scored.len() && scored[i].0 == s {
            accepted += 1;
            correct += scored[i].1 as usize;
            i += 1;
        }
        out.push(PrPoint { threshold: s, precision: correct as f64 / accepted as f64, recall: correct as f64 / total });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn q(positive: &[bool], score: f32) -> Ranked {
        Ranked { positive: positive.to_vec(), top_score: Some(score), top_match: false }
    }

    #[test]
    fn recall_at_n_on_a_hand_built_case() {
        // Positive first; positive third; never positive; positive second.
        let qs = [
            q(&[true, false, false], 9.0),
            q(&[false, false, true], 5.0),
            q(&[false, false, false], 7.0),
            q(&[false, true, false], 3.0),
        ];
        assert_eq!(recall_at(&qs, 3), vec![0.25, 0.5, 0.75]);
        assert_eq!(recall_at(&[], 2), vec![0.0, 0.0]);
    }

    #[test]
    fn one_percent_of_the_database() {
        assert_eq!(one_percent_n(10), 1);
        assert_eq!(one_percent_n(149), 1);
        assert_eq!(one_percent_n(150), 2);
        assert_eq!(one_percent_n(2500), 25);
    }

    #[test]
    fn precision_recall_sweeps_the_threshold() {
        let qs = [q(&[true], 9.0), q(&[false], 7.0), q(&[true], 5.0), q(&[false], 3.0)];
        let pr = precision_recall(&qs);
        let pts: Vec<(f32, f64, f64)> = pr.iter().map(|p| (p.threshold, p.precision, p.recall)).collect();
        assert_eq!(pts, vec![(9.0, 1.0, 0.25), (7.0, 0.5, 0.25), (5.0, 2.0 / 3.0, 0.5), (3.0, 0.5, 0.5)]);
    }
}
