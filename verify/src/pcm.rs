//! Pairwise consistency of loop closures (PCM, Mangelson et al. 2018): two closures
//! between the same two trajectories are consistent when the cycle they close with
//! both trajectories' odometry returns to where it started, within the cycle's
//! uncertainty. The test is the squared Mahalanobis distance of the cycle error against
//! a χ²₆ quantile: squared, not its root (the anchors' users confuse the two).

use crate::se3::{self, Cov, Iso};

/// Odometry drift as a random walk over distance travelled: variance per metre of the
/// heading (rad²/m) and of the position (m²/m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drift {
    pub rot: f64,
    pub trans: f64,
}

/// The least variance any odometry stretch gets (a stretch of length 0 is still not
/// exact: stamps and poses are rounded).
const FLOOR_ROT: f64 = 1e-8;
const FLOOR_TRANS: f64 = 1e-6;

impl Drift {
    /// From one-sigma drift per square-root metre (rad/√m, m/√m).
    pub fn from_sigmas(rot_per_sqrt_m: f64, trans_per_sqrt_m: f64) -> Drift {
        Drift { rot: rot_per_sqrt_m * rot_per_sqrt_m, trans: trans_per_sqrt_m * trans_per_sqrt_m }
    }

    /// The covariance of the odometry over a stretch of `len` metres: heading variance
    /// grows with the length, position variance with the length plus the lever arm of
    /// the heading error (a random walk in heading integrated over a straight stretch
    /// gives `rot · len³ / 3` across the track; taken in every direction, conservatively).
    pub fn over(&self, len: f64) -> Cov {
        let l = len.abs();
        se3::diag(FLOOR_ROT + self.rot * l, FLOOR_TRANS + self.trans * l + self.rot * l * l * l / 3.0)
    }
}

/// The two chi-square quantiles the check uses, for 6 degrees of freedom.
pub fn chi2_6(confidence: f64) -> f64 {
    // χ²₆ quantiles at the confidences people pick; between them, log-linear in 1 − p.
    const TABLE: [(f64, f64); 9] = [
        (0.5, 5.348),
        (0.8, 8.558),
        (0.9, 10.645),
        (0.95, 12.592),
        (0.975, 14.449),
        (0.99, 16.812),
        (0.995, 18.548),
        (0.999, 22.458),
        (0.9999, 27.856),
    ];
    let p = confidence.clamp(TABLE[0].0, TABLE[TABLE.len() - 1].0);
    for w in TABLE.windows(2) {
        let ((p0, q0), (p1, q1)) = (w[0], w[1]);
        if p <= p1 {
            let f = ((1.0 - p).ln() - (1.0 - p0).ln()) / ((1.0 - p1).ln() - (1.0 - p0).ln());
            return q0 + f * (q1 - q0);
        }
    }
    TABLE[TABLE.len() - 1].1
}

/// A transform with the covariance of a right perturbation (`T · Exp(ξ)`, ξ ~ N(0, Σ)).
#[derive(Clone, Copy, Debug)]
pub struct Uncertain {
    pub t: Iso,
    pub cov: Cov,
}

impl Uncertain {
    pub fn inverse(&self) -> Uncertain {
        // (T Exp(ξ))⁻¹ = Exp(−ξ) T⁻¹ = T⁻¹ Exp(−Ad(T) ξ).
        Uncertain { t: self.t.inverse(), cov: se3::sandwich(&self.t.adjoint(), &self.cov) }
    }
}

/// The product `F₁ F₂ … Fₙ` and its covariance to first order: each factor's
/// perturbation moved to the right end through the factors after it.
pub fn chain(factors: &[Uncertain]) -> Uncertain {
    let mut suffix = Iso::IDENTITY;
    let mut cov = [0.0; 36];
    for f in factors.iter().rev() {
        let moved = if suffix == Iso::IDENTITY { f.cov } else { se3::sandwich(&suffix.inverse().adjoint(), &f.cov) };
        cov = se3::add(&cov, &moved);
        suffix = f.t.compose(&suffix);
    }
    Uncertain { t: suffix, cov }
}

/// One end of a closure as the check sees it: the place's pose in its trajectory's
/// frame, how far along the trajectory it is (metres), and that trajectory's drift.
#[derive(Clone, Copy, Debug)]
pub struct End {
    pub pose: Iso,
    pub along: f64,
    pub drift: Drift,
}

/// A closure oriented within its group: `z` maps the `from` place's frame into the `to`
/// place's, both ends on fixed sides of the trajectory pair.
#[derive(Clone, Copy, Debug)]
pub struct Oriented {
    pub from: End,
    pub to: End,
    pub z: Uncertain,
}

impl Oriented {
    /// The same closure seen the other way round.
    pub fn flipped(&self) -> Oriented {
        Oriented { from: self.to, to: self.from, z: self.z.inverse() }
    }

    /// What this closure says of the pair's frames: the transform from the `from`
    /// trajectory's frame to the `to` trajectory's (`P_to · z · P_from⁻¹`).
    pub fn frames(&self) -> Iso {
        self.to.pose.compose(&self.z.t).compose(&self.from.pose.inverse())
    }
}

fn odometry(a: &End, b: &End) -> Uncertain {
    let (t, (r, tr)) = odometry_iso(a, b);
    Uncertain { t, cov: se3::diag(r, tr) }
}

/// The odometry from `a` to `b` and its (rotation, translation) variances: the drift
/// model's covariance is isotropic per block, which [`iso_moved`] moves cheaply.
fn odometry_iso(a: &End, b: &End) -> (Iso, (f64, f64)) {
    let drift = Drift { rot: a.drift.rot.max(b.drift.rot), trans: a.drift.trans.max(b.drift.trans) };
    let c = drift.over(a.along - b.along);
    (a.pose.between(&b.pose), (c[0], c[21]))
}

/// `Ad(T) diag(r I, t I) Ad(T)ᵀ` in closed form: `[[r I, −r [p]×], [r [p]×, r [p]×[p]×ᵀ + t I]]`
/// with `p` the translation of `T` (the rotation drops out of an isotropic block).
fn iso_moved(t: &Iso, r: f64, tr: f64) -> se3::Cov {
    let p = t.t;
    let h = se3::hat(&p);
    let n2 = p[0] * p[0] + p[1] * p[1] + p[2] * p[2];
    let mut c = [0.0; 36];
    for i in 0..3 {
        c[i * 7] = r;
        for j in 0..3 {
            c[i * 6 + j + 3] = -r * h[i * 3 + j];
            c[(i + 3) * 6 + j] = r * h[i * 3 + j];
            let hh = if i == j { n2 } else { 0.0 } - p[i] * p[j];
            c[(i + 3) * 6 + j + 3] = r * hh + if i == j { tr } else { 0.0 };
        }
    }
    c
}

/// The squared Mahalanobis distance of the cycle two closures of one group close:
/// from c1's `from` place along its trajectory to c2's, across c2 backwards, along the
/// other trajectory back to c1's `to` place, and across c1. `scale` multiplies the
/// cycle's covariance (the self-calibration's factor; 1 as configured). Infinite when
/// the covariance is degenerate.
pub fn distance2(c1: &Oriented, c2: &Oriented, scale: f64) -> f64 {
    distance2_with(c1, c2, &c2.z.inverse(), scale)
}

/// [`distance2`] with c2's inverse given (a group keeps each member's): the same
/// product as [`chain`], written out so that the two odometry factors, isotropic per
/// block, are moved in closed form.
pub fn distance2_with(c1: &Oriented, c2: &Oriented, z2_inv: &Uncertain, scale: f64) -> f64 {
    let (f1, (r1, t1)) = odometry_iso(&c1.from, &c2.from);
    let (f3, (r3, t3)) = odometry_iso(&c2.to, &c1.to);
    let s3 = c1.z.t;
    let s2 = f3.compose(&s3);
    let s1 = z2_inv.t.compose(&s2);
    let e = f1.compose(&s1);
    let mut cov = se3::add(&iso_moved(&s1.inverse(), r1, t1), &se3::sandwich(&s2.inverse().adjoint(), &z2_inv.cov));
    cov = se3::add(&cov, &iso_moved(&s3.inverse(), r3, t3));
    cov = se3::add(&cov, &c1.z.cov);
    se3::mahalanobis2(&se3::log(&e), &se3::scale(&cov, scale)).unwrap_or(f64::INFINITY)
}

/// A closure between two places of one trajectory against that trajectory's own
/// odometry between them (squared Mahalanobis distance, as [`distance2`]).
pub fn self_distance2(c: &Oriented, scale: f64) -> f64 {
    let e = chain(&[odometry(&c.from, &c.to), c.z]);
    se3::mahalanobis2(&se3::log(&e.t), &se3::scale(&e.cov, scale)).unwrap_or(f64::INFINITY)
}

#[cfg(test)]
mod tests;
