//! The pairwise test against ground truth: χ² calibration, drift growth, the closed form against the chain.

use super::*;
use crate::se3::{exp, Iso};
use rand::{Rng, SeedableRng};
use rand_distr_free::normal;

/// Standard normal samples without another dependency (Box–Muller).
mod rand_distr_free {
    use rand::Rng;
    pub fn normal(rng: &mut impl Rng) -> f64 {
        let (u, v): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

const NO_DRIFT: Drift = Drift { rot: 0.0, trans: 0.0 };

fn end(pose: Iso, along: f64) -> End {
    End { pose, along, drift: NO_DRIFT }
}

/// Two robots' frames `offset` apart; a place of robot A at `a_world` and one of robot B
/// at `b_world` (world poses); the closure between them as measured with `noise`.
fn closure(offset: &Iso, a_world: &Iso, b_world: &Iso, noise: [f64; 6], sig: (f64, f64)) -> Oriented {
    // Robot A's frame is the world's; B's poses are in its own frame: P_b = offset⁻¹ · world.
    let pa = *a_world;
    let pb = offset.inverse().compose(b_world);
    let z_true = b_world.inverse().compose(a_world);
    let z = z_true.compose(&exp(&noise));
    Oriented {
        from: end(pa, 0.0),
        to: end(pb, 0.0),
        z: Uncertain { t: z, cov: se3::diag(sig.0 * sig.0, sig.1 * sig.1) },
    }
}

fn sample(rng: &mut impl Rng, sig: (f64, f64)) -> [f64; 6] {
    let mut x = [0.0; 6];
    for (i, v) in x.iter_mut().enumerate() {
        *v = normal(rng) * if i < 3 { sig.0 } else { sig.1 };
    }
    x
}

fn random_pose(rng: &mut impl Rng) -> Iso {
    exp(&[0.0, 0.0, rng.random_range(-3.0..3.0), rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0), 0.0])
}

#[test]
fn true_closures_give_chi_square_distances_and_a_wrong_one_a_large_distance() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(3);
    let sig = (0.01, 0.05);
    let offset = exp(&[0.0, 0.0, 1.2, 30.0, -12.0, 0.5]);
    let (mut sum, mut inside, trials) = (0.0, 0, 2000);
    for _ in 0..trials {
        let (a1, a2) = (random_pose(&mut rng), random_pose(&mut rng));
        let b1 = a1.compose(&exp(&[0.0, 0.0, 0.3, 1.0, 0.5, 0.0]));
        let b2 = a2.compose(&exp(&[0.0, 0.0, -0.2, 0.5, -1.0, 0.0]));
        let c1 = closure(&offset, &a1, &b1, sample(&mut rng, sig), sig);
        let c2 = closure(&offset, &a2, &b2, sample(&mut rng, sig), sig);
        let d2 = distance2(&c1, &c2, 1.0);
        sum += d2;
        inside += (d2 < chi2_6(0.99)) as usize;
    }
    // E[χ²₆] = 6; 99 % of draws under the 0.99 quantile (first-order propagation: a few % slack).
    let mean = sum / trials as f64;
    assert!((mean - 6.0).abs() < 0.6, "mean squared distance {mean}");
    assert!(inside as f64 / trials as f64 > 0.97, "{inside} of {trials} inside");

    // A closure that says B's frame sits 2 m elsewhere is far outside.
    let (a1, a2) = (random_pose(&mut rng), random_pose(&mut rng));
    let c1 = closure(&offset, &a1, &a1, [0.0; 6], sig);
    let wrong = exp(&[0.0, 0.0, 0.0, 2.0, 0.0, 0.0]).compose(&offset);
    let c2 = closure(&wrong, &a2, &a2, [0.0; 6], sig);
    assert!(distance2(&c1, &c2, 1.0) > 100.0);
    // The flipped pair is the same test, up to where it is linearised.
    let d = distance2(&c1, &c2, 1.0);
    let f = distance2(&c1.flipped(), &c2.flipped(), 1.0);
    assert!((d - f).abs() / d < 0.05, "{d} vs {f}");
}

#[test]
fn drift_widens_the_test_with_distance_travelled() {
    let d = Drift::from_sigmas(0.002, 0.02);
    let near = d.over(2.0);
    let far = d.over(200.0);
    assert!((near[0] - (1e-8 + 8e-6)).abs() < 1e-12);
    // 200 m: the lever arm of 0.002 rad/√m dominates: 4e-6 · 200³ / 3 ≈ 10.7 m².
    assert!(far[35] > 10.0 && far[35] < 11.5, "{}", far[35]);
    assert!((chi2_6(0.99) - 16.812).abs() < 1e-9 && (chi2_6(0.95) - 12.592).abs() < 1e-9);
    let mid = chi2_6(0.98);
    assert!(mid > 14.449 && mid < 16.812);
}

#[test]
fn chain_propagates_a_known_covariance() {
    // Two stretches of odometry in a row: the variances add (rotation first moves the
    // second stretch's start, so its translation grows by the lever arm).
    let a = Uncertain { t: exp(&[0.0, 0.0, 0.0, 10.0, 0.0, 0.0]), cov: se3::diag(1e-4, 1e-2) };
    let b = Uncertain { t: Iso::IDENTITY, cov: se3::diag(1e-4, 1e-2) };
    let c = chain(&[a, b]);
    assert!((c.cov[0] - 2e-4).abs() < 1e-12);
    assert!((c.cov[21] - 2e-2).abs() < 1e-12, "x is along the lever: {}", c.cov[21]);
    let inv = a.inverse();
    // The inverse's translation variance picks up the rotation's lever arm: 1e-2 + 1e-4·100 across x.
    assert!((inv.cov[28] - 2e-2).abs() < 1e-9, "{}", inv.cov[28]);
}

#[test]
fn the_closed_form_matches_the_general_chain() {
    let mut rng = rand::rngs::StdRng::seed_from_u64(9);
    let drift = Drift::from_sigmas(0.002, 0.02);
    let e = |rng: &mut rand::rngs::StdRng, along: f64| End { pose: random_pose(rng), along, drift };
    for _ in 0..50 {
        let sig = (0.01, 0.05);
        let z = |rng: &mut rand::rngs::StdRng| Uncertain {
            t: random_pose(rng),
            cov: se3::diag(sig.0 * sig.0, sig.1 * sig.1),
        };
        let c1 = Oriented { from: e(&mut rng, 10.0), to: e(&mut rng, 300.0), z: z(&mut rng) };
        let c2 = Oriented { from: e(&mut rng, 90.0), to: e(&mut rng, 120.0), z: z(&mut rng) };
        let general = chain(&[odometry(&c1.from, &c2.from), c2.z.inverse(), odometry(&c2.to, &c1.to), c1.z]);
        let d_general = se3::mahalanobis2(&se3::log(&general.t), &general.cov).unwrap();
        let d = distance2(&c1, &c2, 1.0);
        assert!((d - d_general).abs() <= 1e-6 * d_general.max(1.0), "{d} vs {d_general}");
    }
}
