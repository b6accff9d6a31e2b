//! Homography between two images' matched pixel positions, robustly (RANSAC).
//!
//! Fits use the Hartley-normalised DLT: points are moved to zero mean and mean
//! distance √2, the 2n×9 system A·h = 0 is solved for its null vector, and H is
//! de-normalised. Over-determined fits (local optimisation, the final re-fit) take the
//! right singular vector of A for the smallest singular value — SVD of A itself, not of
//! AᵀA, which squares the condition number: A is reduced to its triangular factor R
//! (Householder, same right singular vectors) and R goes through Jacobi SVD
//! (`svd.rs`). A minimal 4-point sample has an exactly one-dimensional null space, the
//! unique homography through the four points; it is computed in closed form from the
//! two projective bases (H = B_dst · B_src⁻¹, Hartley & Zisserman §A5.1 / Heckbert's
//! square-to-quad), on the same normalised points — the same solution at a fraction of
//! the cost, which matters because a wrong candidate runs the full 2000 samples.

use super::ransac::{self, Estimator, Fit, RansacParams};
use super::svd;

/// Row-major 3×3, mapping query pixels to candidate pixels.
pub type Homography = [f64; 9];

/// Fewest inliers for a homography to count as verified: a 4-point sample always fits
/// itself, so support must go beyond the sample.
pub const MIN_INLIERS: usize = 8;

struct Problem<'a> {
    src: &'a [[f64; 2]],
    dst: &'a [[f64; 2]],
    /// The same points as f32 columns, for the vectorised residual pass.
    cols: [Vec<f32>; 4],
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

/// Hartley normalisation `[s 0 −s·cx; 0 s −s·cy; 0 0 1]` of the selected points, as
/// `(s, cx, cy)`.
fn normaliser(p: &[[f64; 2]], idx: &[usize]) -> (f64, f64, f64) {
    let n = idx.len() as f64;
    let (cx, cy) = idx.iter().fold((0.0, 0.0), |(x, y), &i| (x + p[i][0], y + p[i][1]));
    let (cx, cy) = (cx / n, cy / n);
    let mean = idx.iter().map(|&i| ((p[i][0] - cx).powi(2) + (p[i][1] - cy).powi(2)).sqrt()).sum::<f64>() / n;
    let s = if mean > 0.0 { std::f64::consts::SQRT_2 / mean } else { 1.0 };
    (s, cx, cy)
}

fn normalised((s, cx, cy): (f64, f64, f64), x: [f64; 2]) -> [f64; 2] {
    [s * (x[0] - cx), s * (x[1] - cy)]
}

fn dlt_rows(x: [f64; 2], u: [f64; 2]) -> [[f64; 9]; 2] {
    [
        [-x[0], -x[1], -1.0, 0.0, 0.0, 0.0, u[0] * x[0], u[0] * x[1], u[0]],
        [0.0, 0.0, 0.0, -x[0], -x[1], -1.0, u[1] * x[0], u[1] * x[1], u[1]],
    ]
}

/// Adjugate of a row-major 3×3 (the inverse times the determinant).
fn adjugate(m: &[f64; 9]) -> [f64; 9] {
    [
        m[4] * m[8] - m[5] * m[7],
        m[2] * m[7] - m[1] * m[8],
        m[1] * m[5] - m[2] * m[4],
        m[5] * m[6] - m[3] * m[8],
        m[0] * m[8] - m[2] * m[6],
        m[2] * m[3] - m[0] * m[5],
        m[3] * m[7] - m[4] * m[6],
        m[1] * m[6] - m[0] * m[7],
        m[0] * m[4] - m[1] * m[3],
    ]
}

/// The projective basis of four points: the matrix taking e₁, e₂, e₃ and (1, 1, 1) to
/// them (each up to scale). Columns are λᵢ·pᵢ with λ = adj([p₀ p₁ p₂]) · p₃.
fn basis(p: [[f64; 2]; 4]) -> [f64; 9] {
    let m = [p[0][0], p[1][0], p[2][0], p[0][1], p[1][1], p[2][1], 1.0, 1.0, 1.0];
    let a = adjugate(&m);
    let l: [f64; 3] = std::array::from_fn(|i| a[3 * i] * p[3][0] + a[3 * i + 1] * p[3][1] + a[3 * i + 2]);
    std::array::from_fn(|k| m[k] * l[k % 3])
}

/// The homography through exactly four normalised correspondences.
fn four_point(x: [[f64; 2]; 4], u: [[f64; 2]; 4]) -> [f64; 9] {
    mul3(&basis(u), &adjugate(&basis(x)))
}

/// Null vector of the stacked DLT rows: the right singular vector of the smallest
/// singular value, from the SVD of A's triangular factor.
fn null_vector(rows: &mut [[f64; 9]]) -> Option<[f64; 9]> {
    let (w, v) = svd::jacobi(svd::triangular_factor(rows));
    let j = svd::smallest_column(&w);
    let h: [f64; 9] = std::array::from_fn(|i| v[i][j]);
    h.iter().all(|x| x.is_finite()).then_some(h)
}

fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    std::array::from_fn(|k| {
        let (i, j) = (k / 3, k % 3);
        (0..3).map(|m| a[i * 3 + m] * b[m * 3 + j]).sum()
    })
}

/// Normalised DLT on the correspondences `idx` (at least 4).
pub fn fit_dlt(src: &[[f64; 2]], dst: &[[f64; 2]], idx: &[usize]) -> Option<Homography> {
    if idx.len() < 4 {
        return None;
    }
    let (ts, td) = (normaliser(src, idx), normaliser(dst, idx));
    let hn = if idx.len() == 4 {
        four_point(
            std::array::from_fn(|k| normalised(ts, src[idx[k]])),
            std::array::from_fn(|k| normalised(td, dst[idx[k]])),
        )
    } else {
        let mut rows: Vec<[f64; 9]> =
            idx.iter().flat_map(|&i| dlt_rows(normalised(ts, src[i]), normalised(td, dst[i]))).collect();
        null_vector(&mut rows)?
    };
    // H = T_dst⁻¹ · Hn · T_src.
    let t_src = [ts.0, 0.0, -ts.0 * ts.1, 0.0, ts.0, -ts.0 * ts.2, 0.0, 0.0, 1.0];
    let t_dst_inv = [1.0 / td.0, 0.0, td.1, 0.0, 1.0 / td.0, td.2, 0.0, 0.0, 1.0];
    let h = mul3(&t_dst_inv, &mul3(&hn, &t_src));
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

/// Squared reprojection errors in f32 (far below a pixel's precision for any image
/// size) as one branch-free pass, +∞ where a point maps to infinity; returns how many
/// are within `t2`.
#[inline(always)]
fn reprojection(h: &[f32; 9], [sx, sy, dx, dy]: &[Vec<f32>; 4], t2: f32, out: &mut [f32]) -> usize {
    // u32 keeps the counter as wide as the f32 lanes.
    let mut count = 0u32;
    for ((((o, &x), &y), &u), &v) in out.iter_mut().zip(sx).zip(sy).zip(dx).zip(dy) {
        let w = h[6] * x + h[7] * y + h[8];
        let iw = 1.0 / w;
        let ex = (h[0] * x + h[1] * y + h[2]) * iw - u;
        let ey = (h[3] * x + h[4] * y + h[5]) * iw - v;
        let r = ex * ex + ey * ey;
        let r = if w.abs() > 1e-12 && !r.is_nan() { r } else { f32::INFINITY };
        *o = r;
        count += (r <= t2) as u32;
    }
    count as usize
}

/// [`reprojection`] compiled for AVX-512.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn reprojection_avx512(h: &[f32; 9], cols: &[Vec<f32>; 4], t2: f32, out: &mut [f32]) -> usize {
    reprojection(h, cols, t2, out)
}

impl Estimator for Problem<'_> {
    type Model = Homography;
    const SAMPLE: usize = 4;
    const MIN_SUPPORT: usize = MIN_INLIERS;

    /// No three points collinear in either image, and the same orientation of every
    /// triangle in both images (a real view of a plane cannot mirror it; this "oriented
    /// constraint" rejects most bad samples before solving).
    fn sample_ok(&self, s: &[usize]) -> bool {
        const TRIANGLES: [[usize; 3]; 4] = [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]];
        let p: [[f64; 2]; 4] = std::array::from_fn(|k| self.src[s[k]]);
        let q: [[f64; 2]; 4] = std::array::from_fn(|k| self.dst[s[k]]);
        // The orientation test alone rejects most random samples, so it runs first and
        // without branches (its outcome is a coin flip the predictor cannot learn); the
        // dearer degeneracy test runs only on samples that pass it.
        let agree = TRIANGLES
            .iter()
            .fold(true, |ok, &[a, b, c]| ok & ((cross(p[a], p[b], p[c]) > 0.0) == (cross(q[a], q[b], q[c]) > 0.0)));
        agree
            && TRIANGLES
                .iter()
                .all(|&[a, b, c]| oriented(p[a], p[b], p[c]).is_some() && oriented(q[a], q[b], q[c]).is_some())
    }

    fn fit(&self, idx: &[usize]) -> Option<Homography> {
        fit_dlt(self.src, self.dst, idx)
    }

    fn residuals2(&self, h: &Homography, t2: f32, out: &mut [f32]) -> usize {
        let h = h.map(|v| v as f32);
        #[cfg(target_arch = "x86_64")]
        if super::avx512() {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { reprojection_avx512(&h, &self.cols, t2, out) };
        }
        reprojection(&h, &self.cols, t2, out)
    }

    fn correspondences(&self) -> usize {
        self.src.len()
    }
}

/// Robust homography `src → dst` with its inliers, or `None` when there is no model
/// with at least [`MIN_INLIERS`] support (too few points, degenerate, or no agreement).
pub fn ransac(src: &[[f64; 2]], dst: &[[f64; 2]], params: &RansacParams) -> Option<Fit<Homography>> {
    let n = src.len().min(dst.len());
    let (src, dst) = (&src[..n], &dst[..n]);
    let ([sx, sy], [dx, dy]) = (ransac::f32_columns(src), ransac::f32_columns(dst));
    ransac::run(&Problem { src, dst, cols: [sx, sy, dx, dy] }, params)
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
    fn closed_form_four_point_equals_the_svd_solution() {
        let mut rng = StdRng::seed_from_u64(4);
        let well_spread = |p: &[[f64; 2]; 4]| {
            [[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]].iter().all(|t| cross(p[t[0]], p[t[1]], p[t[2]]).abs() > 0.1)
        };
        let mut checked = 0;
        while checked < 200 {
            let x: [[f64; 2]; 4] = std::array::from_fn(|_| [rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5)]);
            let u: [[f64; 2]; 4] = std::array::from_fn(|_| [rng.random_range(-1.5..1.5), rng.random_range(-1.5..1.5)]);
            if !(well_spread(&x) && well_spread(&u)) {
                continue;
            }
            checked += 1;
            let closed = four_point(x, u);
            let mut rows: Vec<[f64; 9]> = (0..4).flat_map(|k| dlt_rows(x[k], u[k])).collect();
            let svd = null_vector(&mut rows).unwrap();
            // The same null vector up to scale and sign.
            let unit = |h: [f64; 9]| {
                let n = h.iter().map(|v| v * v).sum::<f64>().sqrt();
                h.map(|v| v / n)
            };
            let (a, b) = (unit(closed), unit(svd));
            let sign = if a.iter().zip(&b).map(|(p, q)| p * q).sum::<f64>() < 0.0 { -1.0 } else { 1.0 };
            let off = a.iter().zip(&b).map(|(p, q)| (p - sign * q).abs()).fold(0.0, f64::max);
            assert!(off < 1e-9, "{closed:?} vs {svd:?}");
        }
    }

    #[test]
    fn both_residual_passes_agree() {
        let (h, src, dst, _) = scene(11, 77, 0.4, 0.5);
        let ([sx, sy], [dx, dy]) = (ransac::f32_columns(&src), ransac::f32_columns(&dst));
        let cols = [sx, sy, dx, dy];
        let h = h.map(|v| v as f32);
        let mut a = vec![0.0; 77];
        let n = reprojection(&h, &cols, 16.0, &mut a);
        assert!(n > 40, "{n} inliers");
        #[cfg(target_arch = "x86_64")]
        if super::super::avx512() {
            let mut b = vec![0.0; 77];
            // SAFETY: checked just above.
            assert_eq!(unsafe { reprojection_avx512(&h, &cols, 16.0, &mut b) }, n);
            assert!(a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + x.abs())));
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
