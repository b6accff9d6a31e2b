//! The graph against brute force on clustered rows (what encoders produce), and the
//! HNSW side of `FlatIndex` (`ann.rs`): tail, deletes, replaces, filters.
use super::super::{FlatIndex, Neighbor};
use super::*;
use crate::model::{IndexKind, IndexSpec};
use rand::{rngs::StdRng, Rng, SeedableRng};
use rayon::prelude::*;

/// `n` rows of `dim` around `centres` random centres, L2-normalised.
fn clustered(n: usize, dim: usize, centres: usize, seed: u64) -> Vec<f32> {
    let mut rng = StdRng::seed_from_u64(seed);
    let c: Vec<Vec<f32>> = (0..centres).map(|_| (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect()).collect();
    let mut out = Vec::with_capacity(n * dim);
    for _ in 0..n {
        let base = &c[rng.random_range(0..centres)];
        let mut v: Vec<f32> = base.iter().map(|x| x + rng.random_range(-0.35..0.35)).collect();
        super::super::normalize(&mut v);
        out.extend(v);
    }
    out
}

fn brute(s: &Space, q: &[f32], k: usize, ok: &dyn Fn(u32) -> bool) -> Vec<u32> {
    let n = s.data.len() / s.dim;
    let mut all: Vec<(f32, u32)> = (0..n as u32).filter(|&i| ok(i)).map(|i| (s.dist(q, i), i)).collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    all.into_iter().take(k).map(|x| x.1).collect()
}

fn build(data: &[f32], dim: usize, parallel: bool) -> Graph {
    let mut g = Graph::new(12, 80, 3);
    (0..data.len() / dim).for_each(|_| g.push_node());
    let s = Space { data, dim, metric: Metric::Cosine };
    if parallel {
        (0..g.nodes() as u32).into_par_iter().for_each(|i| g.insert(&s, i));
    } else {
        (0..g.nodes() as u32).for_each(|i| g.insert(&s, i));
    }
    g
}

fn recall(g: &Graph, s: &Space, queries: &[f32], k: usize, ef: usize, ok: &dyn Fn(u32) -> bool) -> f64 {
    let mut hit = 0usize;
    let mut total = 0usize;
    for q in queries.chunks(s.dim) {
        let truth = brute(s, q, k, ok);
        let got: Vec<u32> = g.search(s, q, k, ef, u32::MAX, ok).into_iter().map(|x| x.0).collect();
        assert!(got.iter().all(|&n| ok(n)), "a search returned a node the filter refuses");
        assert!(got.windows(2).all(|w| s.dist(q, w[0]) <= s.dist(q, w[1])), "not nearest first");
        hit += got.iter().filter(|n| truth.contains(n)).count();
        total += truth.len();
    }
    hit as f64 / total as f64
}

#[test]
fn recall_against_brute_force_sequential_and_parallel_builds() {
    let dim = 32;
    let data = clustered(6000, dim, 60, 1);
    let queries = clustered(100, dim, 60, 2);
    let s = Space { data: &data, dim, metric: Metric::Cosine };
    for parallel in [false, true] {
        let g = build(&data, dim, parallel);
        // Noise in all 32 dimensions makes this data hard (ef 128 finds ~0.95, and a
        // parallel build differs run to run); a correct graph approaches brute force as
        // the search widens.
        let r = recall(&g, &s, &queries, 10, 128, &|_| true);
        assert!(r >= 0.9, "recall@10 {r} at ef 128 (parallel {parallel})");
        let wide = recall(&g, &s, &queries, 10, 512, &|_| true);
        assert!(wide >= 0.985 && wide >= r, "recall@10 {wide} at ef 512 (parallel {parallel})");
    }
}

#[test]
fn filtered_search_returns_only_accepted_nodes_and_finds_most_of_the_filtered_top_k() {
    let dim = 24;
    let data = clustered(5000, dim, 40, 4);
    let queries = clustered(60, dim, 40, 5);
    let s = Space { data: &data, dim, metric: Metric::Cosine };
    let g = build(&data, dim, true);
    let ok = |n: u32| n.is_multiple_of(5); // 20 % of the nodes
    let r = recall(&g, &s, &queries, 10, 96, &ok);
    assert!(r >= 0.9, "filtered recall@10 {r}");
    // `limit` hides nodes past it (the unlinked tail) from the results.
    for q in queries.chunks(dim) {
        assert!(g.search(&s, q, 10, 64, 1000, &|_| true).iter().all(|x| x.0 < 1000));
    }
}

#[test]
fn an_empty_graph_and_a_one_node_graph_answer() {
    let data = clustered(1, 8, 1, 9);
    let s = Space { data: &data, dim: 8, metric: Metric::Cosine };
    let mut g = Graph::new(16, 100, 1);
    assert!(g.search(&s, &data, 5, 10, u32::MAX, &|_| true).is_empty());
    g.push_node();
    g.insert(&s, 0);
    assert_eq!(g.search(&s, &data, 5, 10, u32::MAX, &|_| true).iter().map(|x| x.0).collect::<Vec<_>>(), vec![0]);
}

fn hnsw_index(dim: usize) -> FlatIndex {
    let spec = IndexSpec { kind: IndexKind::Hnsw, m: 12, ef_construction: 80, ef_search: 64 };
    FlatIndex::with_index(dim, Metric::Cosine, &spec)
}

fn link_all(ix: &FlatIndex) {
    while ix.ann_claim() {
        while ix.ann_step(2) > 0 {}
        ix.ann_release();
    }
}

fn ids(found: &[Neighbor]) -> Vec<u64> {
    found.iter().map(|n| n.id).collect()
}

#[test]
fn the_unlinked_tail_is_searched_exactly_so_new_rows_are_found_at_once() {
    let dim = 16;
    let data = clustered(3000, dim, 30, 11);
    let mut ix = hnsw_index(dim);
    data.chunks(dim).enumerate().for_each(|(i, v)| ix.insert(i as u64 + 1, v));
    // Nothing linked yet: the ANN answer is the exact one.
    let q = &data[5 * dim..6 * dim];
    let exact = ix.search(q, 10, &|_| true);
    assert_eq!(ix.search_ann(q, 10, 32, None).unwrap(), exact);
    assert_eq!(ix.ann_coverage(), Some((0, 3000)));
    link_all(&ix);
    assert_eq!(ix.ann_coverage(), Some((3000, 3000)));
    let got = ix.search_ann(q, 10, 128, None).unwrap();
    assert_eq!(got[0].id, 6, "a stored row is its own nearest neighbour");
    // The same distances as the exact scan for every row both return.
    for n in &got {
        if let Some(e) = exact.iter().find(|e| e.id == n.id) {
            assert_eq!(e.distance, n.distance);
        }
    }
}

#[test]
fn removed_and_replaced_rows_are_never_returned_with_their_old_vectors() {
    let dim = 16;
    let data = clustered(2000, dim, 20, 12);
    let mut ix = hnsw_index(dim);
    data.chunks(dim).enumerate().for_each(|(i, v)| ix.insert(i as u64, v));
    link_all(&ix);
    let q = data[7 * dim..8 * dim].to_vec();
    assert_eq!(ix.search_ann(&q, 1, 64, None).unwrap()[0].id, 7);
    assert!(ix.remove(7));
    assert!(!ix.remove(7));
    assert_eq!(ix.len(), 1999);
    let after = ix.search_ann(&q, 20, 64, None).unwrap();
    assert!(!ids(&after).contains(&7), "a removed place came back");
    // Place 8 takes place 7's old vector: the graph still holds 8's old row, dead.
    ix.insert(8, &q);
    let got = ix.search_ann(&q, 3, 64, None).unwrap();
    assert_eq!(got[0].id, 8);
    assert!(got[0].distance.abs() < 1e-5);
    assert_eq!(ids(&got).iter().filter(|&&id| id == 8).count(), 1, "one answer per place");
    link_all(&ix);
    let got = ix.search_ann(&q, 3, 64, None).unwrap();
    assert_eq!((got[0].id, ids(&got).iter().filter(|&&id| id == 8).count()), (8, 1));
    // The exact scan skips the dead rows too.
    assert_eq!(ix.search(&q, 1, &|_| true)[0].id, 8);
    assert!(!ids(&ix.search(&q, 2000, &|_| true)).contains(&7));
}

#[test]
fn a_filtered_ann_query_returns_only_eligible_places() {
    let dim = 16;
    let data = clustered(4000, dim, 25, 13);
    let mut ix = hnsw_index(dim);
    data.chunks(dim).enumerate().for_each(|(i, v)| ix.insert(i as u64, v));
    link_all(&ix);
    let eligible = |id: u64| id % 4 == 1;
    let mut hit = 0;
    for qi in (0..4000).step_by(97) {
        let q = &data[qi * dim..(qi + 1) * dim];
        let got = ix.search_ann(q, 10, 96, Some(&eligible)).unwrap();
        assert!(got.iter().all(|n| eligible(n.id)));
        let exact = ids(&ix.search(q, 10, &eligible));
        hit += got.iter().filter(|n| exact.contains(&n.id)).count();
    }
    let total = 10 * (0..4000).step_by(97).count();
    assert!(hit as f64 / total as f64 >= 0.9, "filtered recall {hit}/{total}");
}

#[test]
fn the_byte_count_kept_as_links_change_matches_a_full_count() {
    let dim = 16;
    let data = clustered(3000, dim, 30, 15);
    let g = build(&data, dim, true);
    let lists: usize = g.upper.iter().map(|u| u.len()).sum();
    let links: usize = g.upper.iter().flat_map(|u| u.iter()).map(|l| l.lock().unwrap().len()).sum();
    assert!(lists > 0 && links > 0, "3000 nodes at m 12 have upper layers");
    assert_eq!((g.upper_lists, g.upper_links.load(Relaxed)), (lists, links));
    let want = g.links0.len() * 4
        + g.upper.len() * std::mem::size_of::<Box<[Mutex<Vec<u32>>]>>()
        + lists * std::mem::size_of::<Mutex<Vec<u32>>>()
        + links * 4;
    assert_eq!(g.bytes(), want);
}

#[test]
fn a_churned_graph_is_rebuilt_from_its_live_rows_with_the_changes_made_meanwhile() {
    use crate::index::compact::COMPACT_MIN_DEAD;
    let dim = 16;
    let n = 12_000u64;
    let data = clustered(n as usize + 400, dim, 40, 23);
    let row = |i: u64| &data[i as usize * dim..(i as usize + 1) * dim];
    let mut ix = hnsw_index(dim);
    (0..n).for_each(|i| ix.insert(i + 1, row(i)));
    link_all(&ix);
    assert!(ix.compact_job().is_none(), "nothing dead yet");
    // Retire the oldest 5 000 places: past the share and the minimum.
    (1..=5_000).for_each(|id| assert!(ix.remove(id)));
    assert!(ix.dead_rows() >= COMPACT_MIN_DEAD);
    let job = ix.compact_job().expect("a rebuild is due");
    assert!(ix.compact_job().is_none(), "one rebuild at a time");
    // While it is built: adds, deletes, and a replaced place.
    (n..n + 300).for_each(|i| ix.insert(i + 1, row(i)));
    (5_001..=5_100).for_each(|id| assert!(ix.remove(id)));
    ix.insert(6_000, row(n + 350));
    let built = job.build(2);
    let old = ix.install_compacted(built).expect("the job was in flight");
    assert!(old.dead_rows() >= 5_100);
    assert_eq!(ix.len(), (n - 5_100 + 300) as usize);
    assert_eq!(ix.dead_rows(), 101, "only the places removed or replaced during the rebuild left dead rows");
    let (linked, all) = ix.ann_coverage().unwrap();
    assert_eq!((all - linked), 300 + 1, "rows changed meanwhile are the new tail");
    link_all(&ix);
    // Every live place is installed at its own vector, the replaced one at its new one,
    // and no retired place comes back (exact search: this checks what the rebuild
    // installed). The graph must reach nearly all of them too; not all: a node that
    // parallel linking leaves with no in-links is unreachable at any beam (CI saw one
    // place of 75 missed at ef 512), a known HNSW limit, not a rebuild error.
    let (mut probes, mut reached) = (0, 0);
    for id in (5_101..=n + 300).step_by(97).chain([6_000]) {
        let v = if id == 6_000 { row(n + 350) } else { row(id - 1) };
        let got = ix.search(v, 1, &|_| true);
        assert_eq!(got[0].id, id, "place {id}");
        assert!(got[0].distance.abs() < 1e-5);
        probes += 1;
        reached += usize::from(ix.search_ann(v, 1, 512, None).unwrap()[0].id == id);
    }
    assert!(reached * 100 >= probes * 97, "the graph reaches {reached} of {probes} places at their own vectors");
    let mut hits = 0;
    for q in 0..50u64 {
        let v = row(n + 300 + q);
        let exact = ids(&ix.search(v, 10, &|_| true));
        let ann = ids(&ix.search_ann(v, 10, 128, None).unwrap());
        assert!(ann.iter().all(|id| *id > 5_100), "a retired place came back: {ann:?}");
        hits += ann.iter().filter(|id| exact.contains(id)).count();
    }
    assert!(hits as f64 / 500.0 >= 0.9, "recall@10 of the rebuilt graph: {}", hits as f64 / 500.0);
    assert!(ix.compact_job().is_none());
}
