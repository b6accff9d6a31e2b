//! Re-ranking cost of one query on one core: `cargo bench -p placedb-verify --bench rerank`.
//!
//! RANSAC: 25 candidates, vision 300 keypoints × 128-d, LiDAR 200 keypoints × 32-d,
//! 40 % of each candidate's keypoints true matches of the query's (the rest unrelated),
//! split into descriptor matching and model fitting; then the same with only one true
//! candidate and 24 unrelated ones (those run RANSAC to its 2000-sample cap).
//! Super-features: 25 candidates, 64 × 128 vision and 128 × 32 LiDAR sets.
//! Prints figures; asserts nothing. `PLACEDB_PORTABLE=1` runs the portable backend.

use placedb_verify::{homography, matching, rigid, superfeatures, RansacParams};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::hint::black_box;
use std::time::{Duration, Instant};

struct Side {
    kp: Vec<f32>,
    desc: Vec<f32>,
}

struct Candidate {
    vision: Side,
    lidar: Side,
}

fn rand_vec(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// A candidate whose first `share` of keypoints re-observe the query's under a fixed
/// homography / rigid motion, with descriptor noise; the rest are unrelated.
fn candidate(rng: &mut StdRng, q: &Candidate, share: f64) -> Candidate {
    let (nv, nl) = (q.vision.kp.len() / 2, q.lidar.kp.len() / 3);
    let (tv, tl) = ((nv as f64 * share) as usize, (nl as f64 * share) as usize);
    let mut v = Side { kp: Vec::new(), desc: Vec::new() };
    for i in 0..nv {
        if i < tv {
            let (x, y) = (q.vision.kp[2 * i] as f64, q.vision.kp[2 * i + 1] as f64);
            let w = 1e-4 * x - 5e-5 * y + 1.0;
            v.kp.push(((0.95 * x - 0.1 * y + 12.0) / w + rng.random_range(-0.5..0.5)) as f32);
            v.kp.push(((0.1 * x + 0.97 * y - 8.0) / w + rng.random_range(-0.5..0.5)) as f32);
            v.desc.extend(q.vision.desc[i * 128..(i + 1) * 128].iter().map(|d| d + rng.random_range(-0.05..0.05)));
        } else {
            v.kp.extend([rng.random_range(0.0f32..224.0), rng.random_range(0.0f32..224.0)]);
            v.desc.extend(rand_vec(rng, 128));
        }
    }
    let (c, s) = (0.4f32.cos(), 0.4f32.sin());
    let mut l = Side { kp: Vec::new(), desc: Vec::new() };
    for i in 0..nl {
        if i < tl {
            let p = &q.lidar.kp[3 * i..3 * i + 3];
            l.kp.extend(
                [c * p[0] - s * p[1] + 1.5, s * p[0] + c * p[1] - 2.0, p[2] + 0.3]
                    .map(|x| x + rng.random_range(-0.03..0.03)),
            );
            l.desc.extend(q.lidar.desc[i * 32..(i + 1) * 32].iter().map(|d| d + rng.random_range(-0.05..0.05)));
        } else {
            l.kp.extend((0..3).map(|_| rng.random_range(-30.0f32..30.0)));
            l.desc.extend(rand_vec(rng, 32));
        }
    }
    Candidate { vision: v, lidar: l }
}

fn pts<const D: usize>(kp: &[f32], rows: impl Iterator<Item = usize>) -> Vec<[f64; D]> {
    rows.map(|r| std::array::from_fn(|k| kp[r * D + k] as f64)).collect()
}

/// (matching, fitting, inliers of the best candidate) for one query.
fn ransac_query(q: &Candidate, cands: &[Candidate]) -> (Duration, Duration, usize) {
    let (mut t_match, mut t_fit, mut best) = (Duration::ZERO, Duration::ZERO, 0);
    let t = Instant::now();
    let (qv, ql) = (matching::QuerySet::new(&q.vision.desc, 128), matching::QuerySet::new(&q.lidar.desc, 32));
    t_match += t.elapsed();
    for (ci, c) in cands.iter().enumerate() {
        let t0 = Instant::now();
        let mv = qv.matches(&c.vision.desc, None);
        let ml = ql.matches(&c.lidar.desc, None);
        let t1 = Instant::now();
        let mut inliers = 0;
        if mv.len() >= 10 {
            let src = pts::<2>(&q.vision.kp, mv.iter().map(|m| m.query));
            let dst = pts::<2>(&c.vision.kp, mv.iter().map(|m| m.candidate));
            inliers +=
                homography::ransac(&src, &dst, &RansacParams::new(4.0, ci as u64)).map_or(0, |f| f.inliers.len());
        }
        if ml.len() >= 40 {
            let src = pts::<3>(&q.lidar.kp, ml.iter().map(|m| m.query));
            let dst = pts::<3>(&c.lidar.kp, ml.iter().map(|m| m.candidate));
            inliers += rigid::ransac(&src, &dst, &RansacParams::new(0.3, ci as u64)).map_or(0, |f| f.inliers.len());
        }
        let t2 = Instant::now();
        t_match += t1 - t0;
        t_fit += t2 - t1;
        best = best.max(black_box(inliers));
    }
    (t_match, t_fit, best)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn report(label: &str, runs: &mut [(Duration, Duration, usize)]) {
    runs.sort_by_key(|r| r.0 + r.1);
    let n = runs.len() as u32;
    let (m, f) = runs.iter().fold((Duration::ZERO, Duration::ZERO), |(a, b), r| (a + r.0, b + r.1));
    let p50 = &runs[runs.len() / 2];
    println!(
        "{label}: mean {:.2} ms/query (matching {:.2} + fitting {:.2}), p50 {:.2} ms, best candidate {} inliers, {} queries",
        ms((m + f) / n),
        ms(m / n),
        ms(f / n),
        ms(p50.0 + p50.1),
        p50.2,
        runs.len()
    );
}

fn main() {
    let mut rng = StdRng::seed_from_u64(42);
    let queries = 20;
    let make_query = |rng: &mut StdRng| Candidate {
        vision: Side {
            kp: (0..600).map(|_| rng.random_range(0.0f32..224.0)).collect(),
            desc: rand_vec(rng, 300 * 128),
        },
        lidar: Side { kp: (0..600).map(|_| rng.random_range(-30.0f32..30.0)).collect(), desc: rand_vec(rng, 200 * 32) },
    };
    println!(
        "re-ranking, one core, 25 candidates, vision 300×128-d, LiDAR 200×32-d ({} backend; PLACEDB_PORTABLE=1 forces the portable one)",
        if placedb_verify::avx512() { "AVX-512" } else { "portable" }
    );
    {
        // Descriptor matching alone, as a rate: how close the distance products run to
        // the core's multiply-add peak.
        let q = make_query(&mut rng);
        let cands: Vec<Candidate> = (0..25).map(|_| candidate(&mut rng, &q, 0.4)).collect();
        for (label, dim, query, side) in [
            ("vision", 128, &q.vision.desc, (|c: &Candidate| &c.vision.desc) as fn(&Candidate) -> &Vec<f32>),
            ("LiDAR", 32, &q.lidar.desc, |c: &Candidate| &c.lidar.desc),
        ] {
            let mut best = Duration::MAX;
            for _ in 0..20 {
                let t = Instant::now();
                let qs = matching::QuerySet::new(query, dim);
                for c in &cands {
                    black_box(qs.matches(side(c), None));
                }
                best = best.min(t.elapsed());
            }
            let rows = (query.len() / dim) as f64;
            let macs = 25.0 * rows * rows * dim as f64;
            println!(
                "{label} matching alone, 25 candidates: best {:.2} ms ({:.1} GMAC/s)",
                ms(best),
                macs / best.as_secs_f64() / 1e9
            );
        }
    }
    for (label, true_candidates) in
        [("RANSAC, all 25 candidates 40 % true matches", 25), ("RANSAC, 1 true candidate + 24 unrelated", 1)]
    {
        let mut runs = Vec::new();
        for _ in 0..queries {
            let q = make_query(&mut rng);
            let cands: Vec<Candidate> =
                (0..25).map(|i| candidate(&mut rng, &q, if i < true_candidates { 0.4 } else { 0.0 })).collect();
            runs.push(ransac_query(&q, &cands));
        }
        report(label, &mut runs);
    }

    let mut times = Vec::new();
    for _ in 0..200 {
        let qv = rand_vec(&mut rng, 64 * 128);
        let ql = rand_vec(&mut rng, 128 * 32);
        let cands: Vec<(Vec<f32>, Vec<f32>)> = (0..25)
            .map(|i| {
                if i == 0 {
                    (qv.iter().map(|x| x + 0.01).collect(), ql.iter().map(|x| x + 0.01).collect())
                } else {
                    (rand_vec(&mut rng, 64 * 128), rand_vec(&mut rng, 128 * 32))
                }
            })
            .collect();
        let t = Instant::now();
        let (sv, sl) = (matching::QuerySet::new(&qv, 128), matching::QuerySet::new(&ql, 32));
        let total: usize = cands
            .iter()
            .map(|(v, l)| superfeatures::count_matches(&sv, v, 0.8) + superfeatures::count_matches(&sl, l, 0.8))
            .sum();
        times.push(t.elapsed());
        black_box(total);
    }
    times.sort();
    println!(
        "Super-features, 25 candidates, 64×128 vision + 128×32 LiDAR: p50 {:.3} ms/query, mean {:.3} ms ({} queries)",
        ms(times[times.len() / 2]),
        ms(times.iter().sum::<Duration>() / times.len() as u32),
        times.len()
    );
}
