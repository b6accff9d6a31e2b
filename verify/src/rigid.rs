//! Rigid SE(3) transform between matched 3-D points, robustly (RANSAC).
//!
//! Fits are Kabsch/Umeyama without scale: centre both sets, SVD of the 3×3 covariance
//! H = Σ (p − p̄)(q − q̄)ᵀ = U S Vᵀ, R = V diag(1, 1, sign det(V Uᵀ)) Uᵀ (the sign fix
//! keeps R a rotation, never a reflection), t = q̄ − R p̄.
//!
//! A rigid motion preserves distances, so a 3-point sample whose pairwise distances
//! differ between the two sets by more than twice the inlier threshold cannot be all
//! inliers; checking that first skips almost every solve on a wrong candidate.
//!
//! The 3×3 SVD is one-sided Jacobi (`svd.rs`): H V = W with orthogonal columns
//! σᵢ uᵢ. Three centred points span a plane, so H has rank 2 on every minimal sample;
//! u₃ is then completed as u₁ × u₂ (and v₃'s sign chosen to keep H = U Σ Vᵀ where σ₃ is
//! not zero), which the sign fix needs to be well defined.

use super::ransac::{self, Estimator, Fit, RansacParams};
use super::svd;

/// Rotation (row-major 3×3) and translation: `q = R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    pub r: [f64; 9],
    pub t: [f64; 3],
}

/// Fewest inliers for a rigid transform to count as verified (beyond a 3-point sample).
pub const MIN_INLIERS: usize = 6;

impl Rigid {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let r = &self.r;
        std::array::from_fn(|i| r[i * 3] * p[0] + r[i * 3 + 1] * p[1] + r[i * 3 + 2] * p[2] + self.t[i])
    }

    /// Row-major homogeneous 4×4.
    pub fn matrix(&self) -> [f64; 16] {
        let (r, t) = (&self.r, &self.t);
        [r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2], 0.0, 0.0, 0.0, 1.0]
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm2(a: [f64; 3]) -> f64 {
    a[0] * a[0] + a[1] * a[1] + a[2] * a[2]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross3(u: [f64; 3], v: [f64; 3]) -> [f64; 3] {
    [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
}

/// `h = U Σ Vᵀ` with singular values in decreasing order, as `[Uᵀ, Vᵀ]` (the singular
/// vectors as rows); `None` when the rank is below 2 (the rotation is not determined).
fn svd3(h: [[f64; 3]; 3]) -> Option<[[[f64; 3]; 3]; 2]> {
    let (w, v) = svd::jacobi(h);
    let col = |m: &[[f64; 3]; 3], j: usize| [m[0][j], m[1][j], m[2][j]];
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| norm2(col(&w, b)).total_cmp(&norm2(col(&w, a))));
    let (w, mut vt) = (order.map(|j| col(&w, j)), order.map(|j| col(&v, j)));
    let s: [f64; 3] = w.map(|c| norm2(c).sqrt());
    if !(s[0] > 0.0 && s[1] > 1e-12 * s[0]) {
        return None;
    }
    let u1 = w[0].map(|x| x / s[0]);
    // Re-orthogonalise u₂ against u₁ (Jacobi leaves them orthogonal to rounding).
    let u2 = sub(w[1], u1.map(|x| x * dot(u1, w[1])));
    let u2 = u2.map(|x| x / norm2(u2).sqrt());
    let u3 = cross3(u1, u2);
    if dot(u3, w[2]) < 0.0 {
        vt[2] = vt[2].map(|x| -x);
    }
    Some([[u1, u2, u3], vt])
}

fn collinear(a: [f64; 3], b: [f64; 3], c: [f64; 3]) -> bool {
    let (u, v) = (sub(b, a), sub(c, a));
    let x = cross3(u, v);
    let scale = norm2(u) * norm2(v);
    scale == 0.0 || norm2(x) <= 1e-6 * scale
}

/// Least-squares rigid transform on the correspondences `idx` (at least 3).
pub fn fit_kabsch(src: &[[f64; 3]], dst: &[[f64; 3]], idx: &[usize]) -> Option<Rigid> {
    if idx.len() < 3 {
        return None;
    }
    let n = idx.len() as f64;
    let mean = |p: &[[f64; 3]]| -> [f64; 3] {
        let s = idx.iter().fold([0.0; 3], |a, &i| [a[0] + p[i][0], a[1] + p[i][1], a[2] + p[i][2]]);
        [s[0] / n, s[1] / n, s[2] / n]
    };
    let (ps, qs) = (mean(src), mean(dst));
    let mut h = [[0.0f64; 3]; 3];
    for &i in idx {
        let (p, q) = (sub(src[i], ps), sub(dst[i], qs));
        for a in 0..3 {
            for b in 0..3 {
                h[a][b] += p[a] * q[b];
            }
        }
    }
    let [u, v] = svd3(h)?;
    // d = sign det(V Uᵀ) = det V · det U (both ±1).
    let det3 = |m: &[[f64; 3]; 3]| dot(m[0], cross3(m[1], m[2]));
    let d = if det3(&u) * det3(&v) < 0.0 { -1.0 } else { 1.0 };
    // Columns of U and V are the arrays' rows here: R = Σᵢ dᵢ vᵢ uᵢᵀ.
    let r: [f64; 9] = std::array::from_fn(|k| {
        let (i, j) = (k / 3, k % 3);
        v[0][i] * u[0][j] + v[1][i] * u[1][j] + d * v[2][i] * u[2][j]
    });
    let rigid = Rigid { r, t: sub(qs, Rigid { r, t: [0.0; 3] }.apply(ps)) };
    (rigid.r.iter().chain(rigid.t.iter()).all(|x| x.is_finite())).then_some(rigid)
}

struct Problem<'a> {
    src: &'a [[f64; 3]],
    dst: &'a [[f64; 3]],
    threshold: f64,
    /// The same points as f32 columns (x, y, z of src, then of dst) for the residual pass.
    cols: [Vec<f32>; 6],
}

/// Squared residuals `‖R p + t − q‖²` in f32 (micrometres at 100 m) as one
/// branch-free pass; returns how many are within `t2`.
#[inline(always)]
fn residuals(r: &[f32; 9], t: &[f32; 3], [px, py, pz, qx, qy, qz]: &[Vec<f32>; 6], t2: f32, out: &mut [f32]) -> usize {
    // u32 keeps the counter as wide as the f32 lanes.
    let mut count = 0u32;
    let points = px.iter().zip(py).zip(pz).zip(qx.iter().zip(qy).zip(qz));
    for (o, (((&x, &y), &z), ((&u, &v), &w))) in out.iter_mut().zip(points) {
        let ex = r[0] * x + r[1] * y + r[2] * z + t[0] - u;
        let ey = r[3] * x + r[4] * y + r[5] * z + t[1] - v;
        let ez = r[6] * x + r[7] * y + r[8] * z + t[2] - w;
        let d = ex * ex + ey * ey + ez * ez;
        *o = d;
        count += (d <= t2) as u32;
    }
    count as usize
}

/// [`residuals`] compiled for AVX-512.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn residuals_avx512(r: &[f32; 9], t: &[f32; 3], cols: &[Vec<f32>; 6], t2: f32, out: &mut [f32]) -> usize {
    residuals(r, t, cols, t2, out)
}

impl Estimator for Problem<'_> {
    type Model = Rigid;
    const SAMPLE: usize = 3;
    const MIN_SUPPORT: usize = MIN_INLIERS;

    fn sample_ok(&self, s: &[usize]) -> bool {
        let (p, q) = (self.src, self.dst);
        let slack = 2.0 * self.threshold;
        let consistent = [(0, 1), (0, 2), (1, 2)].iter().all(|&(a, b)| {
            let dp = norm2(sub(p[s[a]], p[s[b]])).sqrt();
            let dq = norm2(sub(q[s[a]], q[s[b]])).sqrt();
            (dp - dq).abs() <= slack
        });
        consistent && !collinear(p[s[0]], p[s[1]], p[s[2]]) && !collinear(q[s[0]], q[s[1]], q[s[2]])
    }

    fn fit(&self, idx: &[usize]) -> Option<Rigid> {
        fit_kabsch(self.src, self.dst, idx)
    }

    fn residuals2(&self, m: &Rigid, t2: f32, out: &mut [f32]) -> usize {
        let (r, t) = (m.r.map(|v| v as f32), m.t.map(|v| v as f32));
        #[cfg(target_arch = "x86_64")]
        if super::avx512() {
            // SAFETY: the CPU has AVX-512F.
            return unsafe { residuals_avx512(&r, &t, &self.cols, t2, out) };
        }
        residuals(&r, &t, &self.cols, t2, out)
    }

    fn correspondences(&self) -> usize {
        self.src.len()
    }
}

/// Robust rigid transform `src → dst` with its inliers, or `None` when no model has at
/// least [`MIN_INLIERS`] support.
pub fn ransac(src: &[[f64; 3]], dst: &[[f64; 3]], params: &RansacParams) -> Option<Fit<Rigid>> {
    let n = src.len().min(dst.len());
    let (src, dst) = (&src[..n], &dst[..n]);
    let ([px, py, pz], [qx, qy, qz]) = (ransac::f32_columns(src), ransac::f32_columns(dst));
    ransac::run(&Problem { src, dst, threshold: params.threshold, cols: [px, py, pz, qx, qy, qz] }, params)
}

/// The rotation about +z by `yaw` (radians), row-major.
pub fn yaw_rotation(yaw: f64) -> [f64; 9] {
    let (c, s) = (yaw.cos(), yaw.sin());
    [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0]
}

fn inliers_of(m: &Rigid, src: &[[f64; 3]], dst: &[[f64; 3]], t2: f64) -> Vec<usize> {
    (0..src.len()).filter(|&i| norm2(sub(m.apply(src[i]), dst[i])) <= t2).collect()
}

/// Rigid transform `src → dst` when its yaw is known to within `yaw_tol` (Scan Context's
/// column shift gives it to about a sector): with the rotation fixed, one match fixes the
/// translation, so every match is a hypothesis (at most 256 of them, spread evenly, at 9
/// yaws across the tolerance) and the best-supported one is refined by Kabsch on its
/// inliers until the support stops growing, which frees roll, pitch and the yaw's
/// residue. Deterministic; `None` below [`MIN_INLIERS`]. Where the outlier share is
/// high a 1-point search finds what a 3-point RANSAC needs 1/w³ samples for.
pub fn ransac_with_yaw(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    yaw: f64,
    yaw_tol: f64,
    threshold: f64,
) -> Option<Fit<Rigid>> {
    const YAWS: usize = 9;
    const HYPOTHESES: usize = 256;
    let n = src.len().min(dst.len());
    let (src, dst) = (&src[..n], &dst[..n]);
    if n < MIN_INLIERS {
        return None;
    }
    let t2 = threshold * threshold;
    let stride = n.div_ceil(HYPOTHESES).max(1);
    let mut best: Option<(usize, Rigid)> = None;
    for s in 0..YAWS {
        let a = yaw + yaw_tol * (2.0 * s as f64 / (YAWS - 1) as f64 - 1.0);
        let r = yaw_rotation(a);
        let turned: Vec<[f64; 3]> = src.iter().map(|&p| Rigid { r, t: [0.0; 3] }.apply(p)).collect();
        for h in (0..n).step_by(stride) {
            let t = sub(dst[h], turned[h]);
            let support = (0..n).filter(|&i| norm2(sub(sub(dst[i], turned[i]), t)) <= t2).count();
            if best.as_ref().is_none_or(|(b, _)| support > *b) {
                best = Some((support, Rigid { r, t }));
            }
        }
    }
    let (_, mut model) = best?;
    let mut inliers = inliers_of(&model, src, dst, t2);
    for _ in 0..4 {
        if inliers.len() < 3 {
            break;
        }
        let Some(refined) = fit_kabsch(src, dst, &inliers) else { break };
        let more = inliers_of(&refined, src, dst, t2);
        if more.len() < inliers.len() {
            break;
        }
        let done = more.len() == inliers.len();
        (model, inliers) = (refined, more);
        if done {
            break;
        }
    }
    (inliers.len() >= MIN_INLIERS).then_some(Fit { model, inliers })
}

/// The rigid transform `src → dst` from matched keypoints, using a yaw hint `(yaw,
/// tolerance)` where there is one: the yaw-seeded search and the plain 3-point RANSAC
/// both run and the better-supported fit wins (the seeded one on a tie), so a wrong
/// hint (an aliased column shift) costs nothing but the seeded search's time.
pub fn register(
    src: &[[f64; 3]],
    dst: &[[f64; 3]],
    yaw_hint: Option<(f64, f64)>,
    params: &RansacParams,
) -> Option<Fit<Rigid>> {
    let seeded = yaw_hint.and_then(|(yaw, tol)| ransac_with_yaw(src, dst, yaw, tol, params.threshold));
    let plain = ransac(src, dst, params);
    match (seeded, plain) {
        (Some(a), Some(b)) if b.inliers.len() > a.inliers.len() => Some(b),
        (Some(a), _) => Some(a),
        (None, b) => b,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use proptest::test_runner::RngSeed;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn random_rotation(rng: &mut StdRng) -> [f64; 9] {
        let q: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
        let [w, x, y, z] = q.map(|v| v / n);
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ]
    }

    fn rotation_angle_deg(a: &[f64; 9], b: &[f64; 9]) -> f64 {
        // trace(Aᵀ B) = 1 + 2 cos θ
        let tr: f64 = (0..3).map(|i| (0..3).map(|k| a[k * 3 + i] * b[k * 3 + i]).sum::<f64>()).sum();
        ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    }

    fn scene(seed: u64, n: usize, share: f64, noise: f64) -> (Rigid, Vec<[f64; 3]>, Vec<[f64; 3]>, usize) {
        let mut rng = StdRng::seed_from_u64(seed);
        let truth = Rigid { r: random_rotation(&mut rng), t: std::array::from_fn(|_| rng.random_range(-10.0..10.0)) };
        let outliers = (n as f64 * share).round() as usize;
        let (mut src, mut dst) = (Vec::new(), Vec::new());
        for k in 0..n {
            let p: [f64; 3] = std::array::from_fn(|_| rng.random_range(-30.0..30.0));
            src.push(p);
            if k < n - outliers {
                let q = truth.apply(p);
                dst.push(std::array::from_fn(|i| q[i] + rng.random_range(-1.0..1.0) * noise));
            } else {
                dst.push(std::array::from_fn(|_| rng.random_range(-40.0..40.0)));
            }
        }
        (truth, src, dst, n - outliers)
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, rng_seed: RngSeed::Fixed(0x9ace), ..ProptestConfig::default() })]

        #[test]
        fn recovers_random_rigid_transforms_among_outliers(seed in 0u64..10_000, share in 0.3f64..0.7) {
            let (truth, src, dst, true_n) = scene(seed, 150, share, 0.03);
            let fit = ransac(&src, &dst, &RansacParams::new(0.3, seed)).expect("a model");
            let found = fit.inliers.iter().filter(|&&i| i < true_n).count();
            prop_assert!(found as f64 >= 0.95 * true_n as f64, "found {found} of {true_n}");
            prop_assert!(rotation_angle_deg(&truth.r, &fit.model.r) < 0.5);
            let dt = norm2(sub(truth.t, fit.model.t)).sqrt();
            prop_assert!(dt < 0.1, "translation off by {dt:.3} m");
            let det = fit.model.r[0] * (fit.model.r[4] * fit.model.r[8] - fit.model.r[5] * fit.model.r[7])
                - fit.model.r[1] * (fit.model.r[3] * fit.model.r[8] - fit.model.r[5] * fit.model.r[6])
                + fit.model.r[2] * (fit.model.r[3] * fit.model.r[7] - fit.model.r[4] * fit.model.r[6]);
            prop_assert!((det - 1.0).abs() < 1e-9, "a rotation, not a reflection");
        }
    }

    #[test]
    fn kabsch_is_exact_without_noise_even_for_a_mirror_configuration() {
        let (truth, src, dst, _) = scene(5, 20, 0.0, 0.0);
        let idx: Vec<usize> = (0..20).collect();
        let got = fit_kabsch(&src, &dst, &idx).unwrap();
        assert!(rotation_angle_deg(&truth.r, &got.r) < 1e-4);
        // Planar points: the covariance is rank 2 and the reflection fix must pick R.
        let planar: Vec<[f64; 3]> = src.iter().map(|p| [p[0], p[1], 0.0]).collect();
        let moved: Vec<[f64; 3]> = planar.iter().map(|p| truth.apply(*p)).collect();
        let got = fit_kabsch(&planar, &moved, &idx).unwrap();
        assert!(rotation_angle_deg(&truth.r, &got.r) < 1e-4);
        // A minimal sample (three points, always rank 2) is exact too.
        for k in 0..17 {
            let got = fit_kabsch(&src, &dst, &[k, k + 1, k + 2]).unwrap();
            assert!(rotation_angle_deg(&truth.r, &got.r) < 1e-4, "sample {k}");
            assert!(norm2(sub(truth.t, got.t)) < 1e-12, "sample {k}");
        }
    }

    #[test]
    fn degenerate_inputs_give_no_model() {
        let p = RansacParams::new(0.3, 1);
        assert!(ransac(&[[0.0; 3]; 2], &[[0.0; 3]; 2], &p).is_none());
        let line: Vec<[f64; 3]> = (0..40).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert!(ransac(&line, &line, &p).is_none());
        assert!(ransac(&[[1.0, 2.0, 3.0]; 40], &[[1.0, 2.0, 3.0]; 40], &p).is_none());
        let (_, src, dst, _) = scene(3, 100, 1.0, 0.0);
        assert!(ransac(&src, &dst, &p).is_none());
    }

    /// A sensor-like motion: any yaw, a small tilt, a few metres.
    fn ground_motion(rng: &mut StdRng) -> (f64, Rigid) {
        let (yaw, tilt): (f64, f64) = (rng.random_range(-3.1..3.1), rng.random_range(-0.04..0.04));
        let (c, s, ct, st) = (yaw.cos(), yaw.sin(), tilt.cos(), tilt.sin());
        let r = [c, -s * ct, s * st, s, c * ct, -c * st, 0.0, st, ct];
        (yaw, Rigid { r, t: [rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-0.3..0.3)] })
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, rng_seed: RngSeed::Fixed(0x5ca7), ..ProptestConfig::default() })]

        #[test]
        fn a_yaw_known_to_half_a_sector_gives_the_transform_among_most_outliers(seed in 0u64..10_000, share in 0.5f64..0.9) {
            let mut rng = StdRng::seed_from_u64(seed);
            let (yaw, truth) = ground_motion(&mut rng);
            let n = 300;
            let outliers = (n as f64 * share) as usize;
            let (mut src, mut dst) = (Vec::new(), Vec::new());
            for k in 0..n {
                let p = [rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0), rng.random_range(-2.0..3.0)];
                src.push(p);
                dst.push(if k < n - outliers {
                    let q = truth.apply(p);
                    std::array::from_fn(|i| q[i] + rng.random_range(-0.05..0.05))
                } else {
                    [rng.random_range(-35.0..35.0), rng.random_range(-35.0..35.0), rng.random_range(-2.0..3.0)]
                });
            }
            // Scan Context's yaw: the nearest of 60 sectors, so up to 3° off.
            let sector = std::f64::consts::TAU / 60.0;
            let seeded = (yaw / sector).round() * sector;
            let fit = ransac_with_yaw(&src, &dst, seeded, sector / 2.0, 0.3).expect("a model");
            prop_assert!(rotation_angle_deg(&truth.r, &fit.model.r) < 0.5, "rotation off {:.2}°", rotation_angle_deg(&truth.r, &fit.model.r));
            let dt = norm2(sub(truth.t, fit.model.t)).sqrt();
            prop_assert!(dt < 0.1, "translation off by {dt:.3} m");
            let found = fit.inliers.iter().filter(|&&i| i < n - outliers).count();
            prop_assert!(found as f64 >= 0.95 * (n - outliers) as f64, "found {found} of {}", n - outliers);
        }
    }

    #[test]
    fn a_wrong_yaw_or_pure_outliers_give_no_model() {
        let (_, src, dst, _) = scene(3, 100, 1.0, 0.0);
        assert!(ransac_with_yaw(&src, &dst, 0.3, 0.05, 0.3).is_none());
        assert!(ransac_with_yaw(&src[..4], &dst[..4], 0.0, 0.05, 0.3).is_none());
    }
}
