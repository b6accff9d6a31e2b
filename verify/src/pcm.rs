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
    let drift = Drift { rot: a.drift.rot.max(b.drift.rot), trans: a.drift.trans.max(b.drift.trans) };
    Uncertain { t: a.pose.between(&b.pose), cov: drift.over(a.along - b.along) }
}

/// The squared Mahalanobis distance of the cycle two closures of one group close:
/// from c1's `from` place along its trajectory to c2's, across c2 backwards, along the
/// other trajectory back to c1's `to` place, and across c1. `scale` multiplies the
/// cycle's covariance (the self-calibration's factor; 1 as configured). Infinite when
/// the covariance is degenerate.
pub fn distance2(c1: &Oriented, c2: &Oriented, scale: f64) -> f64 {
    let e = chain(&[odometry(&c1.from, &c2.from), c2.z.inverse(), odometry(&c2.to, &c1.to), c1.z]);
    let cov = se3::scale(&e.cov, scale);
    se3::mahalanobis2(&se3::log(&e.t), &cov).unwrap_or(f64::INFINITY)
}

#[cfg(test)]
#[path = "pcm_tests.rs"]
mod tests;
