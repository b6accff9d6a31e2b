//! A seeded multi-robot world for the closure check's tests and benchmark: robots drive
//! laps of a shared loop with drifting odometry, each in its own frame; true closures
//! join places within 1.5 m, with measurement noise; random outliers and a mutually
//! consistent aliasing group (robot 1 as if it were elsewhere) can be mixed in.

use crate::loops::{Input, Traj};
use crate::pcm::{Drift, End, Oriented, Uncertain};
use crate::posegraph::Track;
use crate::se3::{self, Iso};
use crate::sim::Rng;

pub const STEP_M: f64 = 2.0;
pub const STEP_ROT: f64 = 0.002;
pub const STEP_TRANS: f64 = 0.02;
pub const CLOSURE_ROT: f64 = 0.01;
pub const CLOSURE_TRANS: f64 = 0.05;

pub struct Keyframe {
    pub traj: Traj,
    pub truth: Iso,
    pub odom: Iso,
    pub along: f64,
    pub stamp: i64,
}

pub struct World {
    pub keyframes: Vec<Keyframe>,
    /// Each robot's frame → the world (its true start pose).
    pub frames: Vec<Iso>,
    pub closures: Vec<(usize, usize, Iso, bool)>,
}

pub fn normal(rng: &mut Rng) -> f64 {
    let (u, v) = (rng.uniform(1e-12, 1.0), rng.uniform(0.0, 1.0));
    (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
}

fn noise(rng: &mut Rng, rot: f64, trans: f64) -> Iso {
    // Mostly yaw and planar motion, a little roll and pitch.
    se3::exp(&[
        normal(rng) * rot * 0.3,
        normal(rng) * rot * 0.3,
        normal(rng) * rot,
        normal(rng) * trans,
        normal(rng) * trans,
        normal(rng) * trans * 0.3,
    ])
}

/// `robots` robots, `per_robot` keyframes each, on a loop of radius 40 m; each starts at
/// its own point of the loop.
pub fn world(robots: usize, per_robot: usize, seed: u64) -> World {
    let mut rng = Rng::new(seed);
    let radius = 40.0;
    let dtheta = STEP_M / radius;
    let mut keyframes = Vec::new();
    let mut frames = Vec::new();
    for r in 0..robots {
        let start = r as f64 * 2.1;
        let at = |k: usize| {
            let th = start + k as f64 * dtheta;
            se3::exp(&[0.0, 0.0, th + std::f64::consts::FRAC_PI_2, radius * th.cos(), radius * th.sin(), 0.0])
        };
        let g0 = at(0);
        frames.push(g0);
        let mut odom = Iso::IDENTITY;
        for k in 0..per_robot {
            if k > 0 {
                let step = at(k - 1).between(&at(k));
                odom = odom.compose(&step).compose(&noise(&mut rng, STEP_ROT, STEP_TRANS));
            }
            keyframes.push(Keyframe { traj: r as Traj, truth: at(k), odom, along: k as f64 * STEP_M, stamp: k as i64 });
        }
    }
    World { keyframes, frames, closures: Vec::new() }
}

impl World {
    /// True closures between places within 1.5 m (of one robot: at least 20 keyframes
    /// apart), at most `max` of them, chosen evenly.
    pub fn true_closures(&mut self, max: usize, seed: u64) {
        let mut rng = Rng::new(seed);
        let mut all = Vec::new();
        for (i, a) in self.keyframes.iter().enumerate() {
            for (j, b) in self.keyframes.iter().enumerate().skip(i + 1) {
                let close = dist(&a.truth, &b.truth) < 1.5;
                let apart = a.traj != b.traj || (b.stamp - a.stamp).abs() > 20;
                if close && apart {
                    all.push((i, j));
                }
            }
        }
        let every = all.len().div_ceil(max.max(1)).max(1);
        for &(i, j) in all.iter().step_by(every) {
            let z = self.keyframes[j].truth.between(&self.keyframes[i].truth);
            self.closures.push((i, j, z.compose(&noise(&mut rng, CLOSURE_ROT, CLOSURE_TRANS)), true));
        }
    }

    /// Closures between random places with random transforms, `share` of the total.
    pub fn outliers(&mut self, share: f64, seed: u64) {
        let mut rng = Rng::new(seed);
        let n = (self.closures.len() as f64 * share / (1.0 - share)).round() as usize;
        for _ in 0..n {
            let (i, j) = (index(&mut rng, self.keyframes.len()), index(&mut rng, self.keyframes.len()));
            if i == j {
                continue;
            }
            let z =
                se3::exp(&[0.0, 0.0, rng.uniform(-3.1, 3.1), rng.uniform(-10.0, 10.0), rng.uniform(-10.0, 10.0), 0.0]);
            self.closures.push((i, j, z, false));
        }
    }

    /// `n` closures between robots 0 and 1 as if robot 1 had driven `wrong ∘` its true
    /// path: consistent among themselves, all wrong.
    pub fn aliasing(&mut self, n: usize, wrong: &Iso, seed: u64) {
        let mut rng = Rng::new(seed);
        let mut found = Vec::new();
        for (i, a) in self.keyframes.iter().enumerate().filter(|(_, k)| k.traj == 0) {
            for (j, b) in self.keyframes.iter().enumerate().filter(|(_, k)| k.traj == 1) {
                let fake = wrong.compose(&b.truth);
                if dist(&a.truth, &fake) < 1.5 && dist(&a.truth, &b.truth) > 5.0 {
                    found.push((i, j, fake.between(&a.truth)));
                }
            }
        }
        let every = found.len().div_ceil(n.max(1)).max(1);
        for &(i, j, z) in found.iter().step_by(every).take(n) {
            self.closures.push((i, j, z.compose(&noise(&mut rng, CLOSURE_ROT, CLOSURE_TRANS)), false));
        }
    }

    /// The closures as the graph takes them, ids 1, 2, … in a seeded shuffled order.
    pub fn inputs(&self, drift: Drift, seed: u64) -> Vec<Input> {
        let mut order: Vec<usize> = (0..self.closures.len()).collect();
        let mut rng = Rng::new(seed);
        for i in (1..order.len()).rev() {
            order.swap(i, index(&mut rng, i + 1));
        }
        let cov = se3::diag(CLOSURE_ROT * CLOSURE_ROT, CLOSURE_TRANS * CLOSURE_TRANS);
        order
            .iter()
            .enumerate()
            .map(|(n, &k)| {
                let (i, j, z, _) = self.closures[k];
                let (a, b) = (&self.keyframes[i], &self.keyframes[j]);
                let end = |kf: &Keyframe| End { pose: kf.odom, along: kf.along, drift };
                Input {
                    id: n as u64 + 1,
                    from_traj: a.traj,
                    to_traj: b.traj,
                    from_place: i as u64,
                    to_place: j as u64,
                    from_stamp: a.stamp,
                    to_stamp: b.stamp,
                    c: Oriented { from: end(a), to: end(b), z: Uncertain { t: z, cov } },
                    temporal: false,
                }
            })
            .collect()
    }

    /// Whether input `id` (from [`World::inputs`] with the same seed) is a true closure.
    pub fn truth_of(&self, seed: u64) -> Vec<bool> {
        let mut order: Vec<usize> = (0..self.closures.len()).collect();
        let mut rng = Rng::new(seed);
        for i in (1..order.len()).rev() {
            order.swap(i, index(&mut rng, i + 1));
        }
        order.iter().map(|&k| self.closures[k].3).collect()
    }
}

impl World {
    /// Each robot's keyframes as the pose graph takes its tracks (ids are keyframe indices).
    pub fn tracks(&self, drift: Drift) -> std::collections::BTreeMap<Traj, Track> {
        let mut out: std::collections::BTreeMap<Traj, Track> = Default::default();
        for (i, k) in self.keyframes.iter().enumerate() {
            let t = out.entry(k.traj).or_default();
            t.ids.push(i as u64);
            t.poses.push(k.odom);
            t.along.push(k.along);
            t.drift = Some(drift);
        }
        out
    }
}

/// The drift the world's odometry has, per √m.
pub fn true_drift() -> Drift {
    Drift::from_sigmas(STEP_ROT / STEP_M.sqrt(), STEP_TRANS / STEP_M.sqrt())
}

fn dist(a: &Iso, b: &Iso) -> f64 {
    a.t.iter().zip(&b.t).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

fn index(rng: &mut Rng, n: usize) -> usize {
    (rng.uniform(0.0, n as f64) as usize).min(n - 1)
}
