//! FPFH against its invariants: unchanged under a rigid motion, and matched across two
//! scans well enough for the rigid RANSAC to give the motion back.

use super::*;
use crate::{matching, rigid};
use rand::{rngs::StdRng, Rng, SeedableRng};

/// Points on the surfaces of a small scene around the sensor (which sits 1.8 m up): an
/// undulating ground and boxes of random sizes, so local shape differs from place to place.
fn scene(rng: &mut StdRng, n: usize) -> Vec<[f64; 3]> {
    let boxes: Vec<([f64; 3], [f64; 3])> = (0..12)
        .map(|_| {
            let c = [rng.random_range(-20.0..20.0), rng.random_range(-20.0..20.0), -1.8];
            let h = [rng.random_range(0.5..2.5), rng.random_range(0.5..2.5), rng.random_range(0.5..3.0)];
            (c, h)
        })
        .collect();
    let ground = |x: f64, y: f64| -1.8 + 0.3 * (x * 0.3).sin() * (y * 0.2).cos();
    (0..n)
        .map(|i| {
            if i % 3 == 0 {
                let (x, y) = (rng.random_range(-25.0..25.0), rng.random_range(-25.0..25.0));
                return [x, y, ground(x, y)];
            }
            // A point on one face of a box (sides and top).
            let (c, h) = boxes[rng.random_range(0..boxes.len())];
            let (u, v) = (rng.random_range(-1.0..1.0), rng.random_range(0.0..1.0));
            match rng.random_range(0..5) {
                0 => [c[0] + h[0], c[1] + u * h[1], c[2] + v * h[2]],
                1 => [c[0] - h[0], c[1] + u * h[1], c[2] + v * h[2]],
                2 => [c[0] + u * h[0], c[1] + h[1], c[2] + v * h[2]],
                3 => [c[0] + u * h[0], c[1] - h[1], c[2] + v * h[2]],
                _ => [c[0] + u * h[0], c[1] + (2.0 * v - 1.0) * h[1], c[2] + h[2]],
            }
        })
        .collect()
}

/// A rotation about z by `yaw` with a small tilt, and a translation.
fn motion(yaw: f64, tilt: f64, t: [f64; 3]) -> rigid::Rigid {
    let (c, s, ct, st) = (yaw.cos(), yaw.sin(), tilt.cos(), tilt.sin());
    // Rz(yaw) · Rx(tilt)
    let r = [c, -s * ct, s * st, s, c * ct, -c * st, 0.0, st, ct];
    rigid::Rigid { r, t }
}

fn flat(points: &[[f64; 3]]) -> Vec<f32> {
    points.iter().flat_map(|p| p.map(|c| c as f32)).collect()
}

fn angle_deg(a: &[f64; 9], b: &[f64; 9]) -> f64 {
    // trace(Aᵀ B) = 1 + 2 cos θ
    let tr: f64 = (0..3).map(|i| (0..3).map(|k| a[k * 3 + i] * b[k * 3 + i]).sum::<f64>()).sum();
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn descriptors_do_not_change_when_the_cloud_and_its_viewpoint_move() {
    let mut rng = StdRng::seed_from_u64(33);
    let pts = voxel_downsample(&flat(&scene(&mut rng, 20_000)), 0.5);
    let m = motion(1.1, 0.05, [3.0, -2.0, 0.4]);
    let moved: Vec<[f64; 3]> = pts.iter().map(|&p| m.apply(p)).collect();
    let p = FpfhParams::default();
    let a = features(&pts, &normals(&pts, p.normal_radius_m, [0.0; 3]), p.feature_radius_m);
    let b = features(&moved, &normals(&moved, p.normal_radius_m, m.t), p.feature_radius_m);
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 1000, "{} features", a.len());
    let same = a
        .iter()
        .zip(&b)
        .filter(|((i, x), (j, y))| i == j && x.iter().zip(y.iter()).all(|(u, v)| (u - v).abs() < 0.5))
        .count();
    assert!(same as f64 > 0.97 * a.len() as f64, "{same} of {} descriptors unchanged", a.len());
    for (_, d) in &a {
        for part in d.chunks_exact(11) {
            let s: f32 = part.iter().sum();
            assert!(s == 0.0 || (s - 100.0).abs() < 1e-3, "a part sums to {s}");
        }
    }
}

/// The server's path for two scans of one place: Scan Context's column shift gives the
/// yaw (to half a sector where the scene is not aliased), FPFH matches on keypoints,
/// and the registration seeded by that yaw gives the full transform.
#[test]
fn a_turned_moved_subsampled_scan_gives_its_transform_back_through_scan_context_and_fpfh() {
    let mut rng = StdRng::seed_from_u64(26);
    let (p, sc) = (FpfhParams::default(), crate::scan_context::ScanContextParams::default());
    for trial in 0..4 {
        let world = scene(&mut rng, 40_000);
        // The second scan: another sensor pose (turned any way, shifted up to 2 m), 70 % of the points.
        let m = motion(
            rng.random_range(-3.1..3.1),
            rng.random_range(-0.03..0.03),
            [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-0.2..0.2)],
        );
        let second: Vec<[f64; 3]> = world.iter().filter(|_| rng.random_bool(0.7)).map(|&q| m.apply(q)).collect();
        let (a, b) = (flat(&world), flat(&second));
        let (da, db) = (crate::scan_context::descriptor(&a, &sc), crate::scan_context::descriptor(&b, &sc));
        let (_, shift) = crate::scan_context::distance(&da, &db, &sc);
        let yaw = -sc.yaw_of_shift(shift);
        let sector = std::f64::consts::TAU / sc.sectors as f64;
        let (ka, fa) = keypoints_and_descriptors(&a, &p);
        let (kb, fb) = keypoints_and_descriptors(&b, &p);
        let matches = matching::match_descriptors(&fa, &fb, DIM, Some(0.9));
        let pt = |k: &[f32], i: usize| [k[3 * i] as f64, k[3 * i + 1] as f64, k[3 * i + 2] as f64];
        let src: Vec<[f64; 3]> = matches.iter().map(|x| pt(&ka, x.query)).collect();
        let dst: Vec<[f64; 3]> = matches.iter().map(|x| pt(&kb, x.candidate)).collect();
        let params = crate::RansacParams::new(p.voxel_m, trial);
        let fit = rigid::register(&src, &dst, Some((yaw, sector)), &params).expect("a transform");
        let rot = angle_deg(&fit.model.r, &m.r);
        let dt = (0..3).map(|i| (fit.model.t[i] - m.t[i]).powi(2)).sum::<f64>().sqrt();
        assert!(
            rot < 2.0 && dt < 0.3,
            "trial {trial}: rotation off {rot:.2}°, translation {dt:.2} m ({} matches, {} inliers)",
            matches.len(),
            fit.inliers.len()
        );
    }
}

#[test]
fn too_few_neighbours_give_no_normal_and_no_feature() {
    let pts = [[0.0, 0.0, 0.0], [5.0, 0.0, 0.0], [0.0, 5.0, 0.0]];
    let n = normals(&pts, 1.0, [0.0, 0.0, 10.0]);
    assert!(n.iter().all(Option::is_none));
    assert!(features(&pts, &n, 2.0).is_empty());
    assert_eq!(keypoints_and_descriptors(&[f32::NAN, 0.0, 0.0], &FpfhParams::default()), (vec![], vec![]));
}
