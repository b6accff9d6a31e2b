//! Unit tests of the exact scan (`mod.rs`) and its coded paths (`codes.rs`: int8, f16).
use super::*;
use rand::{rngs::StdRng, Rng, SeedableRng};

fn brute(rows: &[(u64, Vec<f32>)], q: &[f32], k: usize, metric: Metric) -> Vec<u64> {
    let mut qn = q.to_vec();
    let mut all: Vec<Neighbor> = rows
        .iter()
        .map(|(id, v)| {
            let mut v = v.clone();
            let d = match metric {
                Metric::L2 => squared_l2(q, &v).sqrt(),
                Metric::Cosine => {
                    normalize(&mut v);
                    normalize(&mut qn);
                    1.0 - dot(&qn, &v)
                }
                Metric::InnerProduct => -dot(q, &v),
            };
            Neighbor { id: *id, distance: d }
        })
        .collect();
    all.sort_by(rank);
    all.into_iter().take(k).map(|n| n.id).collect()
}

#[test]
fn matches_brute_force_for_every_metric_across_parallel_chunks() {
    let mut rng = StdRng::seed_from_u64(7);
    let dim = 19;
    let rows: Vec<(u64, Vec<f32>)> =
        (0..20_000u64).map(|i| (i * 3 + 1, (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())).collect();
    for metric in [Metric::L2, Metric::Cosine, Metric::InnerProduct] {
        let mut idx = FlatIndex::new(dim, metric);
        rows.iter().for_each(|(id, v)| idx.insert(*id, v));
        let q: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let got: Vec<u64> = idx.search(&q, 10, &|_| true).iter().map(|n| n.id).collect();
        assert_eq!(got, brute(&rows, &q, 10, metric), "{metric:?}");
    }
}

#[test]
fn cosine_ranks_huge_and_tiny_vectors_as_at_scale_one() {
    let mut rng = StdRng::seed_from_u64(11);
    let dim = 8;
    let rows: Vec<(u64, Vec<f32>)> =
        (1..=300u64).map(|i| (i, (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect())).collect();
    let q: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
    let ranking = |scale: f32| {
        let mut idx = FlatIndex::new(dim, Metric::Cosine);
        for (id, v) in &rows {
            idx.insert(*id, &v.iter().map(|x| x * scale).collect::<Vec<f32>>());
        }
        let q: Vec<f32> = q.iter().map(|x| x * scale).collect();
        idx.search(&q, 20, &|_| true)
    };
    let at_one = ranking(1.0);
    for scale in [1e30f32, 1e-30, 1e38] {
        let got = ranking(scale);
        let ids = |n: &[Neighbor]| n.iter().map(|n| n.id).collect::<Vec<u64>>();
        assert_eq!(ids(&got), ids(&at_one), "scale {scale}");
        for (g, a) in got.iter().zip(&at_one) {
            assert!((g.distance - a.distance).abs() < 1e-5, "scale {scale}: {g:?} vs {a:?}");
        }
    }
    for v in [[3e38f32, 3e38], [1e-40, 1e-40]] {
        let mut v = v;
        normalize(&mut v);
        assert!((v[0] - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-6, "{v:?}");
    }
}

#[test]
fn ties_break_by_id_and_filter_is_inside_the_scan() {
    let mut idx = FlatIndex::new(2, Metric::L2);
    for id in [5u64, 3, 9, 1] {
        idx.insert(id, &[1.0, 1.0]);
    }
    idx.insert(7, &[0.0, 0.0]);
    let ids: Vec<u64> = idx.search(&[1.0, 1.0], 3, &|_| true).iter().map(|n| n.id).collect();
    assert_eq!(ids, vec![1, 3, 5]);
    // Only odd ids above 4: a post-filter of the top-3 would return just [5].
    let ids: Vec<u64> = idx.search(&[1.0, 1.0], 3, &|id| id > 4).iter().map(|n| n.id).collect();
    assert_eq!(ids, vec![5, 9, 7]);
}

/// Rows that make the f16 bounds work hard: tight clusters, exact duplicates (ties
/// broken by id), magnitudes from 1e-3 to 1e3 (L2, inner product).
fn hard_rows(rng: &mut StdRng, n: usize, dim: usize) -> Vec<(u64, Vec<f32>)> {
    let centres: Vec<Vec<f32>> = (0..20).map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
    (0..n as u64)
        .map(|i| {
            let c = &centres[(i % 20) as usize];
            let scale = 10f32.powi((i % 7) as i32 - 3);
            let v = match i % 5 {
                0 => c.clone(),
                _ => c.iter().map(|x| x + rng.random_range(-0.01..0.01)).collect(),
            };
            (i * 2 + 1, v.into_iter().map(|x| x * scale).collect())
        })
        .collect()
}

#[test]
fn the_coded_scans_answer_exactly_what_the_f32_scan_does() {
    let mut kinds = vec![CodeKind::I8];
    if half::supported() {
        kinds.push(CodeKind::F16);
    } else {
        eprintln!("SKIPPED the f16 half: this CPU has no AVX2/FMA/F16C");
    }
    let mut rng = StdRng::seed_from_u64(23);
    for (n, dim, kind) in kinds.iter().flat_map(|&c| [(5000usize, 7usize, c), (20_000, 64, c), (12_000, 256, c)]) {
        let rows = hard_rows(&mut rng, n, dim);
        for metric in [Metric::L2, Metric::Cosine, Metric::InnerProduct] {
            let mut idx = FlatIndex::with_codes(dim, metric, &IndexSpec::default(), kind);
            rows.iter().for_each(|(id, v)| idx.insert(*id, v));
            // Replacing and removing keep the coded copies in step.
            idx.insert(rows[3].0, &rows[4].1);
            idx.remove(rows[10].0);
            assert!(idx.coded.is_some() && idx.len() >= CODED_MIN_ROWS);
            for k in [1usize, 25, 300] {
                let q: Vec<f32> = match k {
                    1 => rows[rng.random_range(0..n)].1.clone(),
                    _ => rows[rng.random_range(0..n)].1.iter().map(|x| x + rng.random_range(-0.05..0.05)).collect(),
                };
                let odd = |id: u64| id % 4 == 1;
                for filter in [&(|_| true) as &(dyn Fn(u64) -> bool + Sync), &odd] {
                    let fast = idx.search(&q, k, filter);
                    let exact = idx.search_f32_only(&q, k, filter);
                    assert_eq!(fast, exact, "{kind:?} {metric:?} n {n} dim {dim} k {k}");
                }
            }
        }
    }
}

#[test]
fn remove_keeps_the_remaining_rows_searchable() {
    let mut idx = FlatIndex::new(1, Metric::L2);
    for id in 1..=4u64 {
        idx.insert(id, &[id as f32]);
    }
    assert!(idx.remove(2));
    assert!(!idx.remove(2));
    let got: Vec<(u64, f32)> = idx.search(&[0.0], 10, &|_| true).iter().map(|n| (n.id, n.distance)).collect();
    assert_eq!(got, vec![(1, 1.0), (3, 3.0), (4, 4.0)]);
}
