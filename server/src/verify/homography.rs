//! Homography between two images' matched pixel positions, robustly (RANSAC).
//!
//! Fits use the Hartley-normalised DLT: points are moved to zero mean and mean
//! distance √2, the 2n×9 system A·h = 0 is solved for its null vector, and H is
//! de-normalised. Over-determined fits (local optimisation, the final re-fit) take the
//! right singular vector of A for the smallest singular value (SVD of A itself, not of
//! AᵀA, which squares the condition number). A minimal 4-point sample has an exact
//! one-dimensional null space, found by Gaussian elimination with full pivoting on the
//! same normalised 8×9 A — the same solution at a fraction of an SVD's cost, which
//! matters because a wrong candidate runs the full 2000 samples.

use super::ransac::{self, Estimator, Fit, RansacParams};
use faer::Mat;

/// Row-major 3×3, mapping query pixels to candidate pixels.
pub type Homography = [f64; 9];

/// Fewest inliers for a homography to count as verified: a 4-point sample always fits
/// itself, so support must go beyond the sample.
pub const MIN_INLIERS: usize = 8;

struct Problem<'a> {
    src: &'a [[f64; 2]],
    dst: &'a [[f64; 2]],
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Signed doubled area of a triangle, or `None` when (nearly) collinear or coincident.
fn oriented(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> Option<f64> {
    let c = cross(o, a, b);
    let scale = (a[0] - o[0]).powi(2) + (a[1] - o[1]).powi(2) + (b[0] - o[0]).powi(2) + (b[1] - o[1]).powi(2);
    (c.abs() > 1e-6 * scale && scale > 0.0).then_some(c)
}

/// Hartley normalisation of the selected points: (T, normalised points).
fn normalise(p: &[[f64; 2]], idx: &[usize]) -> ([f64; 9], Vec<[f64; 2]>) {
    let n = idx.len() as f64;
    let (cx, cy) = idx.iter().fold((0.0, 0.0), |(x, y), &i| (x + p[i][0], y + p[i][1]));
    let (cx, cy) = (cx / n, cy / n);
    let mean = idx.iter().map(|&i| ((p[i][0] - cx).powi(2) + (p[i][1] - cy).powi(2)).sqrt()).sum::<f64>() / n;
    let s = if mean > 0.0 { std::f64::consts::SQRT_2 / mean } else { 1.0 };
    let t = [s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0];
    (t, idx.iter().map(|&i| [s * (p[i][0] - cx), s * (p[i][1] - cy)]).collect())
}

fn dlt_rows(x: [f64; 2], u: [f64; 2]) -> [[f64; 9]; 2] {
    [
        [-x[0], -x[1], -1.0, 0.0, 0.0, 0.0, u[0] * x[0], u[0] * x[1], u[0]],
        [0.0, 0.0, 0.0, -x[0], -x[1], -1.0, u[1] * x[0], u[1] * x[1], u[1]],
    ]
}

/// Null vector of an 8×9 matrix of rank 8 (Gaussian elimination, full pivoting).
fn null_vector_8x9(mut a: [[f64; 9]; 8]) -> Option<[f64; 9]> {
    let mut cols: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 8];
    for k in 0..8 {
        let (mut pr, mut pc, mut pv) = (k, k, 0.0);
        for (r, row) in a.iter().enumerate().skip(k) {
            for (c, v) in row.iter().enumerate().skip(k) {
                if v.abs() > pv {
                    (pr, pc, pv) = (r, c, v.abs());
                }
            }
        }
        if pv < 1e-10 {
            return None;
        }
        a.swap(k, pr);
        if pc != k {
            a.iter_mut().for_each(|row| row.swap(k, pc));
            cols.swap(k, pc);
        }
        let pivot = a[k];
        for row in a.iter_mut().skip(k + 1) {
            let f = row[k] / pivot[k];
            if f != 0.0 {
                row[k..].iter_mut().zip(&pivot[k..]).for_each(|(x, p)| *x -= f * p);
            }
        }
    }
    // The last (permuted) column is the free variable: set it to 1 and back-substitute.
    let mut y = [0.0; 9];
    y[8] = 1.0;
    for k in (0..8).rev() {
        let s: f64 = (k + 1..9).map(|c| a[k][c] * y[c]).sum();
        y[k] = -s / a[k][k];
    }
    let mut h = [0.0; 9];
    for (k, &c) in cols.iter().enumerate() {
        h[c] = y[k];
    }
    Some(h)
}

/// Null vector of the stacked DLT rows by SVD (smallest right singular vector).
fn null_vector_svd(rows: &[[f64; 9]]) -> Option<[f64; 9]> {
    // Pad to at least 9 rows so the SVD returns all nine right singular vectors.
    let m = rows.len().max(9);
    let a = Mat::<f64>::from_fn(m, 9, |i, j| rows.get(i).map_or(0.0, |r| r[j]));
    let svd = a.svd().ok()?;
    let v = svd.V();
    let h: [f64; 9] = std::array::from_fn(|i| v[(i, 8)]);
    h.iter().all(|x| x.is_finite()).then_some(h)
}

fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    std::array::from_fn(|k| {
        let (i, j) = (k / 3, k % 3);
        (0..3).map(|m| a[i * 3 + m] * b[m * 3 + j]).sum()
    })
}

/// Inverse of a Hartley normalisation `[s 0 tx; 0 s ty; 0 0 1]`.
fn inverse_similarity(t: &[f64; 9]) -> [f64; 9] {
    let s = t[0];
    [1.0 / s, 0.0, -t[2] / s, 0.0, 1.0 / s, -t[5] / s, 0.0, 0.0, 1.0]
}

/// Normalised DLT on the correspondences `idx` (at least 4).
pub fn fit_dlt(src: &[[f64; 2]], dst: &[[f64; 2]], idx: &[usize]) -> Option<Homography> {
    if idx.len() < 4 {
        return None;
    }
    let (ts, ns) = normalise(src, idx);
    let (td, nd) = normalise(dst, idx);
    let hn = if idx.len() == 4 {
        let mut a = [[0.0; 9]; 8];
        for k in 0..4 {
            let [r1, r2] = dlt_rows(ns[k], nd[k]);
            a[2 * k] = r1;
            a[2 * k + 1] = r2;
        }
        null_vector_8x9(a)?
    } else {
        let rows: Vec<[f64; 9]> = ns.iter().zip(&nd).flat_map(|(x, u)| dlt_rows(*x, *u)).collect();
        null_vector_svd(&rows)?
    };
    let h = mul3(&inverse_similarity(&td), &mul3(&hn, &ts));
    let scale = if h[8].abs() > 1e-12 { h[8] } else { h.iter().map(|v| v * v).sum::<f64>().sqrt() };
    if !(scale.is_finite() && scale != 0.0) {
        return None;
    }
    let h = h.map(|v| v / scale);
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// Where `h` takes point `x` (`None` at infinity).
pub fn apply(h: &Homography, x: [f64; 2]) -> Option<[f64; 2]> {
    let w = h[6] * x[0] + h[7] * x[1] + h[8];
    if w.abs() < 1e-12 {
        return None;
    }
    Some([(h[0] * x[0] + h[1] * x[1] + h[2]) / w, (h[3] * x[0] + h[4] * x[1] + h[5]) / w])
}

impl Estimator for Problem<'_> {
    type Model = Homography;
    const SAMPLE: usize = 4;

    /// No three points collinear in either image, and the same orientation of every
    /// triangle in both images (a real view of a plane cannot mirror it; this "oriented
    /// constraint" rejects most bad samples before solving).
    fn sample_ok(&self, s: &[usize]) -> bool {
        const TRIANGLES: [[usize; 3]; 4] = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]];
        TRIANGLES.iter().all(|t| {
            let a = oriented(self.src[s[t[0]]], self.src[s[t[1]]], self.src[s[t[2]]]);
            let b = oriented(self.dst[s[t[0]]], self.dst[s[t[1]]], self.dst[s[t[2]]]);
            matches!((a, b), (Some(a), Some(b)) if (a > 0.0) == (b > 0.0))
        })
    }

    fn fit(&self, idx: &[usize]) -> Option<Homography> {
        fit_dlt(self.src, self.dst, idx)
    }

    fn residual2(&self, h: &Homography, i: usize) -> f64 {
        match apply(h, self.src[i]) {
            Some(p) => (p[0] - self.dst[i][0]).powi(2) + (p[1] - self.dst[i][1]).powi(2),
            None => f64::INFINITY,
        }
    }

    fn correspondences(&self) -> usize {
        self.src.len()
    }
}

/// Robust homography `src → dst` with its inliers, or `None` when there is no model
/// with at least [`MIN_INLIERS`] support (too few points, degenerate, or no agreement).
pub fn ransac(src: &[[f64; 2]], dst: &[[f64; 2]], params: &RansacParams) -> Option<Fit<Homography>> {
    let n = src.len().min(dst.len());
    let problem = Problem { src: &src[..n], dst: &dst[..n] };
    let fit = ransac::run(&problem, params)?;
    (fit.inliers.len() >= MIN_INLIERS).then_some(fit)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use proptest::test_runner::RngSeed;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    /// A plausible inter-view homography: rotation, scale, shear, translation, and a
    /// mild perspective part, on a 224×224 keypoint grid.
    fn random_h(rng: &mut StdRng) -> Homography {
        let a: f64 = rng.random_range(-0.5..0.5);
        let s: f64 = rng.random_range(0.8..1.25);
        let (c, si) = (a.cos() * s, a.sin() * s);
        let sh = rng.random_range(-0.1..0.1);
        [
            c,
            -si + sh,
            rng.random_range(-30.0..30.0),
            si,
            c,
            rng.random_range(-30.0..30.0),
            rng.random_range(-4e-4..4e-4),
            rng.random_range(-4e-4..4e-4),
            1.0,
        ]
    }

    /// Correspondences: `n` true matches with Gaussian-ish noise, then outliers.
    fn scene(seed: u64, n: usize, outlier_share: f64, noise: f64) -> (Homography, Vec<[f64; 2]>, Vec<[f64; 2]>, usize) {
        let mut rng = StdRng::seed_from_u64(seed);
        let h = random_h(&mut rng);
        let outliers = (n as f64 * outlier_share).round() as usize;
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        while src.len() < n - outliers {
            let x = [rng.random_range(0.0..224.0), rng.random_range(0.0..224.0)];
            let Some(p) = apply(&h, x) else { continue };
            let e = [rng.random_range(-1.0..1.0) * noise, rng.random_range(-1.0..1.0) * noise];
            src.push(x);
            dst.push([p[0] + e[0], p[1] + e[1]]);
        }
        for _ in 0..outliers {
            src.push([rng.random_range(0.0..224.0), rng.random_range(0.0..224.0)]);
            dst.push([rng.random_range(-30.0..254.0), rng.random_range(-30.0..254.0)]);
        }
        (h, src, dst, n - outliers)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, rng_seed: RngSeed::Fixed(0x9ace), ..ProptestConfig::default() })]

        #[test]
        fn recovers_random_homographies_among_outliers(seed in 0u64..10_000, share in 0.3f64..0.7) {
            let (h, src, dst, true_n) = scene(seed, 200, share, 0.5);
            let fit = ransac(&src, &dst, &RansacParams::new(4.0, seed)).expect("a model");
            let found = fit.inliers.iter().filter(|&&i| i < true_n).count();
            prop_assert!(found as f64 >= 0.95 * true_n as f64, "found {found} of {true_n}");
            // Over the true inliers' (noise-free) positions the recovered model agrees with
            // the true one to well under the 4 px inlier threshold. (Image corners, outside
            // the points' support, are extrapolation and can drift further.)
            let errs: Vec<f64> = src[..true_n]
                .iter()
                .map(|x| {
                    let (a, b) = (apply(&h, *x).unwrap(), apply(&fit.model, *x).unwrap());
                    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
                })
                .collect();
            let mean = errs.iter().sum::<f64>() / errs.len() as f64;
            let max = errs.iter().cloned().fold(0.0, f64::max);
            prop_assert!(mean < 1.0 && max < 3.0, "model error mean {mean:.2} px, max {max:.2} px");
        }

        #[test]
        fn same_seed_same_result(seed in 0u64..1000) {
            let (_, src, dst, _) = scene(seed, 120, 0.5, 0.5);
            let p = RansacParams::new(4.0, 7);
            prop_assert_eq!(ransac(&src, &dst, &p), ransac(&src, &dst, &p));
        }
    }

    #[test]
    fn exact_on_four_and_on_many_noise_free_points() {
        let mut rng = StdRng::seed_from_u64(3);
        let h = random_h(&mut rng);
        let src: Vec<[f64; 2]> =
            (0..30).map(|_| [rng.random_range(0.0..224.0), rng.random_range(0.0..224.0)]).collect();
        let dst: Vec<[f64; 2]> = src.iter().map(|x| apply(&h, *x).unwrap()).collect();
        for idx in [vec![0, 1, 2, 3], (0..30).collect::<Vec<_>>()] {
            let got = fit_dlt(&src, &dst, &idx).unwrap();
            for (a, b) in got.iter().zip(h.iter()) {
                assert!((a - b).abs() < 1e-6 * b.abs().max(1.0), "{got:?} vs {h:?}");
            }
        }
    }

    #[test]
    fn degenerate_inputs_give_no_model() {
        let p = RansacParams::new(4.0, 1);
        // Fewer points than a sample.
        assert!(ransac(&[[0.0, 0.0]; 3], &[[1.0, 1.0]; 3], &p).is_none());
        // All collinear.
        let line: Vec<[f64; 2]> = (0..50).map(|i| [i as f64, 2.0 * i as f64]).collect();
        assert!(ransac(&line, &line, &p).is_none());
        // Duplicated points.
        assert!(ransac(&[[5.0, 5.0]; 40], &[[9.0, 1.0]; 40], &p).is_none());
        // All outliers: nothing beyond chance support.
        let (_, src, dst, _) = scene(9, 150, 1.0, 0.0);
        assert!(ransac(&src, &dst, &p).is_none());
    }
}
