//! LiDAR encoding cost on one core: `cargo bench -p placedb-verify --bench lidar`.
//!
//! A 30 000-point synthetic scan (`sim::Terrain`: ground and rocks within 40 m, denser
//! near the sensor, as a spinning LiDAR's): the Scan Context matrix (20 × 60, 80 m), its
//! shift distance to another scan, and FPFH at three settings (the default first), each
//! with the time of its stages. Issue 26's target is ≤ 20 ms per scan for the encoder.
//! Prints figures; asserts nothing.

use placedb_verify::sim::{Rng, Terrain};
use placedb_verify::{fpfh, scan_context};
use std::hint::black_box;
use std::time::Instant;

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
    let mut rng = Rng::new(1);
    let terrain = Terrain::new(&mut rng);
    let (a, b) = (terrain.scan(&mut rng, [0.0, 0.0, 0.0], 30_000), terrain.scan(&mut rng, [40.0, 5.0, 1.0], 30_000));
    let p = scan_context::ScanContextParams::default();
    let sc = median_ms(|| drop(black_box(scan_context::descriptor(&a, &p))), 21);
    let (da, db) = (scan_context::descriptor(&a, &p), scan_context::descriptor(&b, &p));
    let dist = median_ms(
        || {
            black_box(scan_context::distance(&da, &db, &p));
        },
        21,
    );
    println!("30 000 points: Scan Context {sc:.2} ms, shift distance {dist:.3} ms per candidate");
    let configs = [(1.0, 2.0, 2.0, 3.0, 512), (1.0, 2.0, 2.0, 3.0, usize::MAX), (0.5, 2.0, 1.0, 2.5, usize::MAX)];
    for (voxel_m, keypoint_voxel_m, normal_radius_m, feature_radius_m, max_keypoints) in configs {
        let f = fpfh::FpfhParams { voxel_m, keypoint_voxel_m, normal_radius_m, feature_radius_m, max_keypoints };
        let (kp, _) = fpfh::keypoints_and_descriptors(&a, &f);
        let fp = median_ms(|| drop(black_box(fpfh::keypoints_and_descriptors(&a, &f))), 5);
        println!("FPFH {f:?}: {fp:.1} ms ({} keypoints)", kp.len() / 3);
        stages(&a, &f);
    }
}

fn stages(a: &[f32], f: &fpfh::FpfhParams) {
    let t = Instant::now();
    let kp = fpfh::voxel_downsample(a, f.voxel_m);
    let t1 = t.elapsed().as_secs_f64() * 1e3;
    let n = fpfh::normals(&kp, f.normal_radius_m, [0.0; 3]);
    let t2 = t.elapsed().as_secs_f64() * 1e3;
    let at = fpfh::keypoint_indices(&kp, &n, f.keypoint_voxel_m);
    let t3 = t.elapsed().as_secs_f64() * 1e3;
    let _ = black_box(fpfh::features_at(&kp, &n, f.feature_radius_m, &at));
    let t4 = t.elapsed().as_secs_f64() * 1e3;
    println!(
        "  stages: voxel {t1:.1} normals {:.1} keypoints {:.1} features {:.1} ms ({} support)",
        t2 - t1,
        t3 - t2,
        t4 - t3,
        kp.len()
    );
}
