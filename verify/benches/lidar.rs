//! LiDAR encoding cost on one core: `cargo bench -p placedb-verify --bench lidar`.
//!
//! A 30 000-point synthetic scan (ground and boxes within 40 m, as a 32-beam scan of
//! open terrain returns): the Scan Context matrix (20 × 60, 80 m), its shift distance to
//! another scan, and FPFH on 0.5 m voxel keypoints (normals over 1 m, features over
//! 2.5 m). Issue 26's target is ≤ 20 ms per scan for the encoder. Prints figures;
//! asserts nothing.

use placedb_verify::{fpfh, scan_context};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::hint::black_box;
use std::time::Instant;

fn scan(rng: &mut StdRng, n: usize) -> Vec<f32> {
    let boxes: Vec<[f64; 4]> = (0..30)
        .map(|_| {
            [
                rng.random_range(-35.0..35.0),
                rng.random_range(-35.0..35.0),
                rng.random_range(0.5..2.5),
                rng.random_range(0.3..3.0),
            ]
        })
        .collect();
    (0..n)
        .flat_map(|_| {
            let (x, y) = (rng.random_range(-40.0..40.0), rng.random_range(-40.0..40.0));
            let z = boxes
                .iter()
                .filter(|b| (x - b[0]).abs() < b[2] && (y - b[1]).abs() < b[2])
                .map(|b| b[3] - 1.8)
                .fold(-1.8 + 0.2 * (x * 0.3).sin(), f64::max);
            [x as f32, y as f32, z as f32]
        })
        .collect()
}

fn median_ms(mut f: impl FnMut(), runs: usize) -> f64 {
    let mut t: Vec<f64> = (0..runs)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    t.sort_by(f64::total_cmp);
    t[runs / 2]
}

fn main() {
    let mut rng = StdRng::seed_from_u64(1);
    let (a, b) = (scan(&mut rng, 30_000), scan(&mut rng, 30_000));
    let p = scan_context::ScanContextParams::default();
    let sc = median_ms(|| drop(black_box(scan_context::descriptor(&a, &p))), 21);
    let (da, db) = (scan_context::descriptor(&a, &p), scan_context::descriptor(&b, &p));
    let dist = median_ms(
        || {
            black_box(scan_context::distance(&da, &db, &p));
        },
        21,
    );
    let f = fpfh::FpfhParams::default();
    let (kp, _) = fpfh::keypoints_and_descriptors(&a, &f);
    let fp = median_ms(|| drop(black_box(fpfh::keypoints_and_descriptors(&a, &f))), 5);
    println!("30 000 points: Scan Context {sc:.2} ms, shift distance {dist:.3} ms per candidate, FPFH {fp:.1} ms ({} keypoints)", kp.len() / 3);
}
