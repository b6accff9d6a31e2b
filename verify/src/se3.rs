//! Rigid transforms in 3-D for the loop-closure check: composition, inverse, the
//! exponential and logarithm maps, and the adjoint that moves a tangent-space covariance
//! from one frame to another. Tangent vectors are (rotation, translation), as the
//! covariances of the API are; perturbations are on the right (`T · Exp(ξ)`).

/// A rigid transform: `p ↦ R p + t`, `R` row-major.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Iso {
    pub r: [f64; 9],
    pub t: [f64; 3],
}

/// A 6×6 matrix, row-major, over (rotation, translation).
pub type Cov = [f64; 36];

impl Iso {
    pub const IDENTITY: Iso = Iso { r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], t: [0.0; 3] };

    /// From a row-major 4×4 matrix; `None` unless the last row is (0, 0, 0, 1) and the
    /// rotation block is orthonormal with determinant +1 (to 1e-6).
    pub fn from_matrix(m: &[f64]) -> Option<Iso> {
        if m.len() != 16 || m.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let bottom = [m[12], m[13], m[14], m[15]];
        if bottom.iter().zip([0.0, 0.0, 0.0, 1.0]).any(|(a, b)| (a - b).abs() > 1e-9) {
            return None;
        }
        let r = [m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]];
        let rtr = mul3(&transpose3(&r), &r);
        let off = (0..9).map(|i| (rtr[i] - if i % 4 == 0 { 1.0 } else { 0.0 }).abs()).fold(0.0, f64::max);
        (off < 1e-6 && det3(&r) > 0.0).then_some(Iso { r, t: [m[3], m[7], m[11]] })
    }

    /// From a position and a unit quaternion (w, x, y, z; normalised here).
    pub fn from_pose(p: [f64; 3], q: [f64; 4]) -> Iso {
        let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
        let (w, x, y, z) = if n > 0.0 { (q[0] / n, q[1] / n, q[2] / n, q[3] / n) } else { (1.0, 0.0, 0.0, 0.0) };
        let r = [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ];
        Iso { r, t: p }
    }

    pub fn matrix(&self) -> [f64; 16] {
        let (r, t) = (&self.r, &self.t);
        [r[0], r[1], r[2], t[0], r[3], r[4], r[5], t[1], r[6], r[7], r[8], t[2], 0.0, 0.0, 0.0, 1.0]
    }

    /// `self ∘ other`: apply `other` first.
    pub fn compose(&self, o: &Iso) -> Iso {
        let r = mul3(&self.r, &o.r);
        let rt = mulv(&self.r, &o.t);
        Iso { r, t: [rt[0] + self.t[0], rt[1] + self.t[1], rt[2] + self.t[2]] }
    }

    pub fn inverse(&self) -> Iso {
        let rt = transpose3(&self.r);
        let t = mulv(&rt, &self.t);
        Iso { r: rt, t: [-t[0], -t[1], -t[2]] }
    }

    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        let v = mulv(&self.r, &p);
        [v[0] + self.t[0], v[1] + self.t[1], v[2] + self.t[2]]
    }

    /// `self⁻¹ ∘ o` without forming the inverse.
    pub fn between(&self, o: &Iso) -> Iso {
        self.inverse().compose(o)
    }

    /// The adjoint: `T Exp(ξ) = Exp(Ad ξ) T`; a right-perturbation covariance Σ of
    /// `A` in `A ∘ B` becomes `Ad(B⁻¹) Σ Ad(B⁻¹)ᵀ` as a right perturbation of `A ∘ B`.
    pub fn adjoint(&self) -> Cov {
        let r = &self.r;
        let s = hat(&self.t);
        let sr = mul3(&s, r);
        let mut a = [0.0; 36];
        for i in 0..3 {
            for j in 0..3 {
                a[i * 6 + j] = r[i * 3 + j];
                a[(i + 3) * 6 + j + 3] = r[i * 3 + j];
                a[(i + 3) * 6 + j] = sr[i * 3 + j];
            }
        }
        a
    }

    /// The rotation as a unit quaternion (w, x, y, z), w ≥ 0.
    pub fn quaternion(&self) -> [f64; 4] {
        let r = &self.r;
        let tr = r[0] + r[4] + r[8];
        let q = if tr > 0.0 {
            let s = (tr + 1.0).sqrt() * 2.0;
            [s / 4.0, (r[7] - r[5]) / s, (r[2] - r[6]) / s, (r[3] - r[1]) / s]
        } else if r[0] > r[4] && r[0] > r[8] {
            let s = (1.0 + r[0] - r[4] - r[8]).sqrt() * 2.0;
            [(r[7] - r[5]) / s, s / 4.0, (r[1] + r[3]) / s, (r[2] + r[6]) / s]
        } else if r[4] > r[8] {
            let s = (1.0 + r[4] - r[0] - r[8]).sqrt() * 2.0;
            [(r[2] - r[6]) / s, (r[1] + r[3]) / s, s / 4.0, (r[5] + r[7]) / s]
        } else {
            let s = (1.0 + r[8] - r[0] - r[4]).sqrt() * 2.0;
            [(r[3] - r[1]) / s, (r[2] + r[6]) / s, (r[5] + r[7]) / s, s / 4.0]
        };
        if q[0] < 0.0 {
            [-q[0], -q[1], -q[2], -q[3]]
        } else {
            q
        }
    }

    /// Rotation angle in radians.
    pub fn angle(&self) -> f64 {
        let c = ((self.r[0] + self.r[4] + self.r[8] - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos()
    }
}

pub fn mul3(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    let mut c = [0.0; 9];
    for i in 0..3 {
        for j in 0..3 {
            c[i * 3 + j] = a[i * 3] * b[j] + a[i * 3 + 1] * b[3 + j] + a[i * 3 + 2] * b[6 + j];
        }
    }
    c
}

pub fn mulv(a: &[f64; 9], v: &[f64; 3]) -> [f64; 3] {
    [
        a[0] * v[0] + a[1] * v[1] + a[2] * v[2],
        a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
        a[6] * v[0] + a[7] * v[1] + a[8] * v[2],
    ]
}

pub fn transpose3(a: &[f64; 9]) -> [f64; 9] {
    [a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8]]
}

fn det3(a: &[f64; 9]) -> f64 {
    a[0] * (a[4] * a[8] - a[5] * a[7]) - a[1] * (a[3] * a[8] - a[5] * a[6]) + a[2] * (a[3] * a[7] - a[4] * a[6])
}

pub fn hat(v: &[f64; 3]) -> [f64; 9] {
    [0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0]
}

/// SO(3) exponential (Rodrigues).
pub fn exp_so3(w: [f64; 3]) -> [f64; 9] {
    let th2 = w[0] * w[0] + w[1] * w[1] + w[2] * w[2];
    let th = th2.sqrt();
    let (a, b) = if th < 1e-8 { (1.0 - th2 / 6.0, 0.5 - th2 / 24.0) } else { (th.sin() / th, (1.0 - th.cos()) / th2) };
    let k = hat(&w);
    let k2 = mul3(&k, &k);
    let mut r = [0.0; 9];
    for i in 0..9 {
        r[i] = if i % 4 == 0 { 1.0 } else { 0.0 } + a * k[i] + b * k2[i];
    }
    r
}

/// SO(3) logarithm: the rotation vector.
pub fn log_so3(r: &[f64; 9]) -> [f64; 3] {
    let c = ((r[0] + r[4] + r[8] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let th = c.acos();
    let v = [r[7] - r[5], r[2] - r[6], r[3] - r[1]];
    if th < 1e-6 {
        return [v[0] / 2.0, v[1] / 2.0, v[2] / 2.0];
    }
    if th > std::f64::consts::PI - 1e-4 {
        // Near π: the axis from the symmetric part's largest diagonal entry.
        let i = (0..3).max_by(|&a, &b| r[a * 4].total_cmp(&r[b * 4])).unwrap_or(0);
        let mut axis = [0.0; 3];
        axis[i] = ((r[i * 4] + 1.0) / 2.0).max(0.0).sqrt();
        for j in 0..3 {
            if j != i && axis[i] > 0.0 {
                axis[j] = (r[i * 3 + j] + r[j * 3 + i]) / (4.0 * axis[i]);
            }
        }
        let n = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt().max(1e-12);
        // The sign follows the skew part, so that the log is continuous where it can be.
        let s = if axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2] < 0.0 { -1.0 } else { 1.0 };
        return [s * th * axis[0] / n, s * th * axis[1] / n, s * th * axis[2] / n];
    }
    let k = th / (2.0 * th.sin());
    [k * v[0], k * v[1], k * v[2]]
}

/// The tangent vector (rotation, translation) of a transform: a "rotation then
/// translation" chart (`t` as is), cheap and exact enough for the small errors the
/// consistency test sees; [`exp`] is its inverse.
pub fn log(t: &Iso) -> [f64; 6] {
    let w = log_so3(&t.r);
    [w[0], w[1], w[2], t.t[0], t.t[1], t.t[2]]
}

pub fn exp(x: &[f64; 6]) -> Iso {
    Iso { r: exp_so3([x[0], x[1], x[2]]), t: [x[3], x[4], x[5]] }
}

/// `A Σ Aᵀ` for 6×6 matrices.
pub fn sandwich(a: &Cov, s: &Cov) -> Cov {
    let mut tmp = [0.0; 36];
    for i in 0..6 {
        for j in 0..6 {
            let mut acc = 0.0;
            for k in 0..6 {
                acc += a[i * 6 + k] * s[k * 6 + j];
            }
            tmp[i * 6 + j] = acc;
        }
    }
    let mut out = [0.0; 36];
    for i in 0..6 {
        for j in 0..6 {
            let mut acc = 0.0;
            for k in 0..6 {
                acc += tmp[i * 6 + k] * a[j * 6 + k];
            }
            out[i * 6 + j] = acc;
        }
    }
    out
}

pub fn add(a: &Cov, b: &Cov) -> Cov {
    let mut c = *a;
    for (x, y) in c.iter_mut().zip(b) {
        *x += y;
    }
    c
}

pub fn scale(a: &Cov, s: f64) -> Cov {
    let mut c = *a;
    for x in c.iter_mut() {
        *x *= s;
    }
    c
}

/// A block-diagonal covariance: `rot` on the rotation block, `trans` on the translation's.
pub fn diag(rot: f64, trans: f64) -> Cov {
    let mut c = [0.0; 36];
    for i in 0..3 {
        c[i * 7] = rot;
        c[(i + 3) * 7] = trans;
    }
    c
}

/// `xᵀ Σ⁻¹ x` by Cholesky; `None` when Σ is not positive definite.
pub fn mahalanobis2(x: &[f64; 6], s: &Cov) -> Option<f64> {
    let l = cholesky(s)?;
    // Forward substitution: L y = x, then the answer is |y|².
    let mut y = [0.0; 6];
    for i in 0..6 {
        let mut acc = x[i];
        for k in 0..i {
            acc -= l[i * 6 + k] * y[k];
        }
        y[i] = acc / l[i * 7];
    }
    Some(y.iter().map(|v| v * v).sum())
}

/// The lower Cholesky factor of a symmetric 6×6 matrix.
pub fn cholesky(s: &Cov) -> Option<Cov> {
    let mut l = [0.0; 36];
    for i in 0..6 {
        for j in 0..=i {
            let mut acc = s[i * 6 + j];
            for k in 0..j {
                acc -= l[i * 6 + k] * l[j * 6 + k];
            }
            if i == j {
                if acc.is_nan() || acc <= 0.0 {
                    return None;
                }
                l[i * 7] = acc.sqrt();
            } else {
                l[i * 6 + j] = acc / l[j * 7];
            }
        }
    }
    Some(l)
}

/// The inverse of a symmetric positive-definite 6×6 matrix.
pub fn inverse_spd(s: &Cov) -> Option<Cov> {
    let l = cholesky(s)?;
    let mut inv = [0.0; 36];
    for c in 0..6 {
        let mut e = [0.0; 6];
        e[c] = 1.0;
        let mut y = [0.0; 6];
        for i in 0..6 {
            let mut acc = e[i];
            for k in 0..i {
                acc -= l[i * 6 + k] * y[k];
            }
            y[i] = acc / l[i * 7];
        }
        let mut x = [0.0; 6];
        for i in (0..6).rev() {
            let mut acc = y[i];
            for k in i + 1..6 {
                acc -= l[k * 6 + i] * x[k];
            }
            x[i] = acc / l[i * 7];
        }
        for r in 0..6 {
            inv[r * 6 + c] = x[r];
        }
    }
    Some(inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Iso, b: &Iso) -> bool {
        a.r.iter().zip(&b.r).all(|(x, y)| (x - y).abs() < 1e-9)
            && a.t.iter().zip(&b.t).all(|(x, y)| (x - y).abs() < 1e-9)
    }

    #[test]
    fn exp_and_log_are_inverse_and_compose_with_inverse_is_identity() {
        let x = [0.3, -0.2, 1.1, 4.0, -2.0, 0.5];
        let t = exp(&x);
        let back = log(&t);
        assert!(x.iter().zip(&back).all(|(a, b)| (a - b).abs() < 1e-9), "{back:?}");
        assert!(close(&t.compose(&t.inverse()), &Iso::IDENTITY));
        assert!(close(&Iso::from_matrix(&t.matrix()).unwrap(), &t));
        for x in [[0.3, -0.2, 1.1, 0.0, 0.0, 0.0], [3.0, 0.1, 0.0, 1.0, 2.0, 3.0], [0.0, -3.1, 0.2, 0.0, 0.0, 0.0]] {
            let t = exp(&x);
            assert!(close(&Iso::from_pose(t.t, t.quaternion()), &t), "{x:?}");
        }
    }

    #[test]
    fn the_adjoint_moves_a_perturbation_across_a_transform() {
        let t = exp(&[0.4, 0.1, -0.7, 1.0, 2.0, 3.0]);
        let xi = [1e-6, -2e-6, 3e-6, 4e-6, 1e-6, -1e-6];
        let lhs = t.compose(&exp(&xi));
        let ad = t.adjoint();
        let mut v = [0.0; 6];
        for i in 0..6 {
            v[i] = (0..6).map(|k| ad[i * 6 + k] * xi[k]).sum();
        }
        // Exp(Ad ξ) T, to first order the same as T Exp(ξ).
        let w = exp_so3([v[0], v[1], v[2]]);
        let rhs = Iso { r: w, t: [v[3], v[4], v[5]] }.compose(&t);
        assert!(lhs.t.iter().zip(&rhs.t).all(|(a, b)| (a - b).abs() < 1e-10), "{lhs:?} {rhs:?}");
    }

    #[test]
    fn mahalanobis_of_a_diagonal_covariance_is_the_weighted_sum() {
        let s = diag(0.01, 4.0);
        let d = mahalanobis2(&[0.1, 0.0, 0.0, 2.0, 0.0, 0.0], &s).unwrap();
        assert!((d - 2.0).abs() < 1e-12);
        let inv = inverse_spd(&s).unwrap();
        assert!((inv[0] - 100.0).abs() < 1e-9 && (inv[35] - 0.25).abs() < 1e-12);
        assert!(Iso::from_matrix(&[1.0; 16]).is_none());
    }
}
