//! Compares HNSW implementations on one clustered data set: placedb's own graph
//! (`server/src/index/hnsw.rs`, compiled in unchanged), `hnsw_rs` and `instant-distance`.
//! Same vectors, same queries, ef_construction = 100 for all; m links on upper layers and
//! 2m on layer 0, with m = 16 (placedb, hnsw_rs) and m = 32 (placedb, and instant-distance,
//! whose registry release fixes M = 32). See README.md for the results and how parameters
//! were matched.
//!
//! Env: `N` (default 100000) and `Q` (default 300) shrink the run for a smoke test;
//! `ONLY` is a comma list of `placedb` (both m), `placedb16`, `placedb32`, `hnsw_rs`,
//! `hnsw_rs_kernel` and `instant`; `DATA`, `SEED`, `BATCH` and `HIST` are in README.md.

use rand::distr::weighted::WeightedIndex;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, LogNormal, Normal};
use rayon::prelude::*;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering::Relaxed};
use std::time::{Duration, Instant};

mod model {
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    #[allow(dead_code)]
    pub enum Metric {
        L2,
        Cosine,
        InnerProduct,
    }
}

mod index;

use index::dot;
use index::hnsw::{Graph, Space};
use model::Metric;

const DIM: usize = 256;
const CENTRES: usize = 2000;
/// m for placedb's first row and for hnsw_rs.
const M: usize = 16;
/// instant-distance 0.6.1's `const M` (not settable); placedb's second row uses it too.
const M_INSTANT: usize = 32;
const EF_CONSTRUCTION: usize = 100;
const K: usize = 25;
const EFS: [usize; 5] = [16, 32, 64, 128, 256];
const TIMED_PASSES: usize = 5;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

/// `n` database vectors and `q` queries, row-major, L2-normalised, clustered.
fn make_data(n: usize, q: usize) -> (Vec<f32>, Vec<f32>) {
    if let Ok(dir) = std::env::var("DATA") {
        return (read_f32(&format!("{dir}/x{n}.f32"), n), read_f32(&format!("{dir}/q{n}.f32"), q));
    }
    let mut rng = StdRng::seed_from_u64(42);
    let gauss = Normal::new(0.0f32, 1.0).unwrap();
    let mut centres = vec![0.0f32; CENTRES * DIM];
    for c in centres.chunks_exact_mut(DIM) {
        c.iter_mut().for_each(|x| *x = gauss.sample(&mut rng));
        normalise(c);
    }
    let lognormal = LogNormal::new(0.0f64, 1.0).unwrap();
    let weights: Vec<f64> = (0..CENTRES).map(|_| lognormal.sample(&mut rng)).collect();
    // SPREAD (default 0.35) sets the noise norm; the 1M bench of scripts/bench-ann uses 0.75.
    let base_spread = std::env::var("SPREAD").ok().and_then(|v| v.parse().ok()).unwrap_or(0.35f32);
    let spread: Vec<f32> = (0..CENTRES).map(|_| base_spread * rng.random_range(0.7f32..1.3)).collect();
    let pick = WeightedIndex::new(&weights).unwrap();
    let mut draw = |count: usize| {
        let mut out = vec![0.0f32; count * DIM];
        for row in out.chunks_exact_mut(DIM) {
            let c = pick.sample(&mut rng);
            let sd = spread[c] / (DIM as f32).sqrt();
            for (x, &m) in row.iter_mut().zip(&centres[c * DIM..(c + 1) * DIM]) {
                *x = m + sd * gauss.sample(&mut rng);
            }
            normalise(row);
        }
        out
    };
    let base = draw(n);
    let queries = draw(q);
    (base, queries)
}

/// `rows` × DIM little-endian f32 from a file (`DATA`: vectors written by numpy's
/// `tofile`, e.g. the clustered set of `tools/bench/ann_ab.py`, so FAISS runs on the same).
fn read_f32(path: &str, rows: usize) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert_eq!(bytes.len(), rows * DIM * 4, "{path}: expected {rows} x {DIM} f32");
    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect()
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    v.iter_mut().for_each(|x| *x = (f64::from(*x) / n) as f32);
}

/// Exact top-K by brute force (cosine = dot on normalised rows), per query.
fn ground_truth(base: &[f32], queries: &[f32]) -> Vec<Vec<u32>> {
    queries
        .par_chunks_exact(DIM)
        .map(|q| {
            let mut d: Vec<(f32, u32)> =
                base.chunks_exact(DIM).enumerate().map(|(i, r)| (-dot(q, r), i as u32)).collect();
            d.select_nth_unstable_by(K - 1, |a, b| a.0.total_cmp(&b.0));
            d.truncate(K);
            d.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
            d.into_iter().map(|x| x.1).collect()
        })
        .collect()
}

/// Counts heap bytes (live and peak) so each build's memory is measured exactly, whatever
/// the allocator keeps from the candidate before (RSS would carry that over).
struct Counting;
static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let p = unsafe { System.alloc(l) };
        if !p.is_null() {
            let now = LIVE.fetch_add(l.size(), Relaxed) + l.size();
            PEAK.fetch_max(now, Relaxed);
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) };
        LIVE.fetch_sub(l.size(), Relaxed);
    }
}
#[global_allocator]
static ALLOC: Counting = Counting;

fn mib(bytes: usize) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

/// One candidate, built: answers one query at a time with the ids of its top K.
trait Index {
    fn search(&mut self, q: &[f32], ef: usize) -> Vec<u32>;
}

struct Placedb<'a> {
    g: Graph,
    space: Space<'a>,
}
impl Index for Placedb<'_> {
    fn search(&mut self, q: &[f32], ef: usize) -> Vec<u32> {
        self.g.search(&self.space, q, K, ef, u32::MAX, &|_| true).into_iter().map(|x| x.0).collect()
    }
}

fn build_placedb(base: &[f32], m: usize) -> Placedb<'_> {
    let n = base.len() / DIM;
    let space = Space { data: base, dim: DIM, metric: Metric::Cosine };
    let mut g = Graph::new(m, EF_CONSTRUCTION, env_usize("SEED", 42) as u64);
    for _ in 0..n {
        g.push_node();
    }
    // BATCH=b links in batches of b consecutive rows, each batch in parallel: the order in
    // which the server's link job inserts rows as they arrive (`server/src/index/ann.rs`).
    match env_usize("BATCH", 0) {
        0 => (0..n as u32).into_par_iter().for_each(|i| g.insert(&space, i)),
        b => (0..n as u32)
            .step_by(b)
            .for_each(|s| (s..(s + b as u32).min(n as u32)).into_par_iter().for_each(|i| g.insert(&space, i))),
    }
    Placedb { g, space }
}

/// placedb's 8-accumulator dot as an `hnsw_rs` distance (1 - dot, as its DistDot).
#[derive(Clone, Copy, Default)]
struct KernelDot;
impl hnsw_rs::prelude::Distance<f32> for KernelDot {
    fn eval(&self, a: &[f32], b: &[f32]) -> f32 {
        1.0 - dot(a, b)
    }
}

struct HnswRs<D: hnsw_rs::prelude::Distance<f32> + Send + Sync + 'static>(hnsw_rs::hnsw::Hnsw<'static, f32, D>);
impl<D: hnsw_rs::prelude::Distance<f32> + Send + Sync> Index for HnswRs<D> {
    fn search(&mut self, q: &[f32], ef: usize) -> Vec<u32> {
        self.0.search(q, K, ef).into_iter().map(|x| x.d_id as u32).collect()
    }
}

fn build_hnsw_rs<D: hnsw_rs::prelude::Distance<f32> + Send + Sync>(base: &[f32], dist: D) -> HnswRs<D> {
    let n = base.len() / DIM;
    // max_nb_connection = m: hnsw_rs keeps m links on upper layers and 2m on layer 0,
    // and draws levels with scale 1/ln(m), as placedb does. 16 = its NB_LAYER_MAX.
    let mut h = hnsw_rs::hnsw::Hnsw::new(M, n, 16, EF_CONSTRUCTION, dist);
    let rows: Vec<(&[f32], usize)> = base.chunks_exact(DIM).enumerate().map(|(i, r)| (r, i)).collect();
    h.parallel_insert_slice(&rows);
    h.set_searching_mode(true);
    HnswRs(h)
}

/// A 256-f32 vector with cosine distance (1 - dot on normalised rows, placedb's kernel).
#[derive(Clone)]
struct Vec256([f32; DIM]);
impl instant_distance::Point for Vec256 {
    fn distance(&self, other: &Self) -> f32 {
        1.0 - dot(&self.0, &other.0)
    }
}

struct InstantIdx {
    h: instant_distance::Hnsw<Vec256>,
    /// The ef_search the index was built with (0.6.1 fixes it at build time).
    ef: usize,
    /// Internal point id -> row number (the builder shuffles points).
    row_of: Vec<u32>,
    search: instant_distance::Search,
}
impl Index for InstantIdx {
    fn search(&mut self, q: &[f32], ef: usize) -> Vec<u32> {
        assert_eq!(ef, self.ef, "instant-distance 0.6.1 searches with the ef_search it was built with");
        let p = Vec256(q.try_into().unwrap());
        self.h.search(&p, &mut self.search).take(K).map(|it| self.row_of[it.pid.into_inner() as usize]).collect()
    }
}

fn build_instant(base: &[f32], ef: usize) -> InstantIdx {
    let points: Vec<Vec256> = base.chunks_exact(DIM).map(|r| Vec256(r.try_into().unwrap())).collect();
    // The registry release, unmodified: `const M = 32`, so 2M = 64 links on layer 0 and M = 32
    // on the upper layers; layer sizes from mL = 1/ln(M) (the default). ef_search is set on
    // the Builder and fixed in the built index.
    let (h, ids) =
        instant_distance::Builder::default().ef_construction(EF_CONSTRUCTION).ef_search(ef).seed(42).build_hnsw(points);
    let mut row_of = vec![0u32; ids.len()];
    for (row, pid) in ids.iter().enumerate() {
        row_of[pid.into_inner() as usize] = row as u32;
    }
    InstantIdx { h, ef, row_of, search: instant_distance::Search::default() }
}

struct Row {
    name: String,
    build: Duration,
    peak_mib: f64,
    kept_mib: f64,
    /// (ef, recall@K, p50 µs, p99 µs)
    points: Vec<(usize, f64, f64, f64)>,
}

fn measure(idx: &mut dyn Index, efs: &[usize], queries: &[f32], truth: &[Vec<u32>]) -> Vec<(usize, f64, f64, f64)> {
    efs.iter()
        .map(|&ef| {
            let mut hits = 0usize;
            let evals_before = index::kernels::EVALS.with(|c| c.get());
            let mut per_query = Vec::new();
            let mut first = Vec::new();
            for (q, t) in queries.chunks_exact(DIM).zip(truth) {
                let t0 = Instant::now();
                let got = idx.search(q, ef);
                first.push(t0.elapsed().as_secs_f64() * 1e6);
                let h = got.iter().filter(|g| t.contains(g)).count();
                per_query.push(h);
                hits += h;
            }
            if std::env::var("HIST").is_ok() {
                let mut hist = [0usize; K + 1];
                per_query.iter().for_each(|&h| hist[h] += 1);
                eprintln!("  ef {ef:>3}: queries by hits (0..={K}): {hist:?}");
            }
            let evals = index::kernels::EVALS.with(|c| c.get()) - evals_before;
            first.sort_by(f64::total_cmp);
            eprintln!("  ef {ef:>3}: first pass p50 {:.0} µs", first[first.len() / 2]);
            if evals > 0 {
                eprintln!("  ef {ef:>3}: {:.0} distance evaluations per query", evals as f64 / truth.len() as f64);
            }
            let recall = hits as f64 / (truth.len() * K) as f64;
            // Per query the best of TIMED_PASSES runs: the VM is shared, and a preempted
            // run would otherwise set the tail.
            let mut lat = vec![f64::INFINITY; truth.len()];
            for _ in 0..TIMED_PASSES {
                for (q, best) in queries.chunks_exact(DIM).zip(lat.iter_mut()) {
                    let t0 = Instant::now();
                    let got = idx.search(q, ef);
                    *best = best.min(t0.elapsed().as_secs_f64() * 1e6);
                    std::hint::black_box(got);
                }
            }
            lat.sort_by(f64::total_cmp);
            let pct = |p: f64| lat[((lat.len() as f64 * p) as usize).min(lat.len() - 1)];
            (ef, recall, pct(0.50), pct(0.99))
        })
        .collect()
}

/// Builds one index, then measures it at each of `efs`.
fn run<'a>(
    name: String,
    efs: &[usize],
    queries: &[f32],
    truth: &[Vec<u32>],
    build: impl FnOnce() -> Box<dyn Index + 'a>,
) -> Row {
    let before = LIVE.load(Relaxed);
    PEAK.store(before, Relaxed);
    let t0 = Instant::now();
    let mut idx = build();
    let build_time = t0.elapsed();
    let peak = mib(PEAK.load(Relaxed) - before);
    let kept = mib(LIVE.load(Relaxed).saturating_sub(before));
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    eprintln!(
        "{name}: built in {:.1} s, heap peak +{peak:.0} MiB, kept {kept:.0} MiB (loadavg {})",
        build_time.as_secs_f64(),
        load.trim()
    );
    let points = measure(idx.as_mut(), efs, queries, truth);
    for p in &points {
        eprintln!("  ef {:>3}: recall {:.4}  p50 {:.0} µs  p99 {:.0} µs", p.0, p.1, p.2, p.3);
    }
    Row { name, build: build_time, peak_mib: peak, kept_mib: kept, points }
}

fn main() {
    let n = env_usize("N", 100_000);
    let q = env_usize("Q", 300);
    let only = std::env::var("ONLY").unwrap_or_default();
    let want = |name: &str| only.is_empty() || only.split(',').any(|s| s.trim() == name);
    let t0 = Instant::now();
    let (base, queries) = make_data(n, q);
    eprintln!("data: {n} x {DIM} + {q} queries in {:.1} s", t0.elapsed().as_secs_f64());
    let t0 = Instant::now();
    let truth = ground_truth(&base, &queries);
    eprintln!("ground truth (exact top-{K}) in {:.1} s", t0.elapsed().as_secs_f64());

    let mut rows = Vec::new();
    for (key, m) in [("placedb16", M), ("placedb32", M_INSTANT)] {
        if want("placedb") || want(key) {
            let name = format!("placedb (server/src/index/hnsw.rs), m = {m}");
            rows.push(run(name, &EFS, &queries, &truth, || Box::new(build_placedb(&base, m))));
        }
    }
    if want("hnsw_rs") {
        rows.push(run(format!("hnsw_rs 0.3.5, DistDot, m = {M}"), &EFS, &queries, &truth, || {
            Box::new(build_hnsw_rs(&base, hnsw_rs::prelude::DistDot))
        }));
    }
    if want("hnsw_rs_kernel") {
        let name = format!("hnsw_rs 0.3.5, placedb dot kernel, m = {M}");
        rows.push(run(name, &EFS, &queries, &truth, || Box::new(build_hnsw_rs(&base, KernelDot))));
    }
    if want("instant") {
        // One build per ef_search: 0.6.1 takes it on the Builder and keeps it in the index.
        for (i, &ef) in EFS.iter().enumerate() {
            let name =
                format!("instant-distance 0.6.1, M = {M_INSTANT} (build {} of {}, ef_search = {ef})", i + 1, EFS.len());
            rows.push(run(name, &[ef], &queries, &truth, || Box::new(build_instant(&base, ef))));
        }
    }

    println!(
        "\n{n} vectors x {DIM} dims, {q} queries, ef_construction = {EF_CONSTRUCTION}, k = {K}, threads = {}\n",
        rayon::current_num_threads()
    );
    println!("| candidate | build (s) | heap peak during build (MiB) | index heap (MiB) | ef_search | recall@{K} | p50 (µs) | p99 (µs) |");
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in &rows {
        for (i, p) in r.points.iter().enumerate() {
            let (name, build, mem, kept) = if i == 0 {
                let f = |x: f64| format!("{x:.0}");
                (r.name.clone(), format!("{:.1}", r.build.as_secs_f64()), f(r.peak_mib), f(r.kept_mib))
            } else {
                Default::default()
            };
            println!("| {name} | {build} | {mem} | {kept} | {} | {:.4} | {:.0} | {:.0} |", p.0, p.1, p.2, p.3);
        }
    }
}
