//! A synthetic terrain and LiDAR-like scans of it, for tests and benchmarks that need
//! two scans of one place with a known relative pose (the measured simulator on real
//! elevation data is `tools/lidar/terrain.py`). Seeded; no dependencies.

use std::f64::consts::TAU;

/// A seeded uniform source (splitmix64).
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        lo + (hi - lo) * (crate::ransac::mix64(self.0) >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// Terrain as a height field in world coordinates: gentle ground and flat-topped rocks
/// (`[x, y, half width, height]`) over a 300 × 120 m strip centred on the origin.
pub struct Terrain(Vec<[f64; 4]>);

impl Terrain {
    pub fn new(rng: &mut Rng) -> Self {
        let rock =
            |r: &mut Rng| [r.uniform(-150.0, 150.0), r.uniform(-60.0, 60.0), r.uniform(0.5, 3.0), r.uniform(0.3, 3.5)];
        Terrain((0..400).map(|_| rock(rng)).collect())
    }

    pub fn height(&self, x: f64, y: f64) -> f64 {
        let ground = 0.4 * (0.11 * x).sin() * (0.07 * y).cos();
        self.0.iter().filter(|r| (x - r[0]).abs() < r[2] && (y - r[1]).abs() < r[2]).fold(ground, |h, r| h.max(r[3]))
    }

    /// A scan from a sensor 1.8 m up at `[x, y, yaw]`: `n` surface points within 40 m,
    /// x, y, z row-major in the sensor's frame. Two thirds fall on the height field,
    /// denser near the sensor as a spinning LiDAR's are; a third on the rocks' faces that
    /// look towards the sensor (what gives a scan its vertical structure), by apparent size.
    pub fn scan(&self, rng: &mut Rng, at: [f64; 3], n: usize) -> Vec<f32> {
        let [x0, y0, yaw] = at;
        let z0 = self.height(x0, y0) + 1.8;
        let (c, s) = (yaw.cos(), yaw.sin());
        let mut points = Vec::with_capacity(3 * n);
        let mut push = |wx: f64, wy: f64, wz: f64| {
            let (dx, dy) = (wx - x0, wy - y0);
            points.extend([(c * dx + s * dy) as f32, (-s * dx + c * dy) as f32, (wz - z0) as f32]);
        };
        let ground = 2 * n / 3;
        for _ in 0..ground {
            let r = rng.uniform(1.0, 40.0).powf(1.3) / 40f64.powf(0.3);
            let a = rng.uniform(0.0, TAU);
            let (wx, wy) = (x0 + r * a.cos(), y0 + r * a.sin());
            push(wx, wy, self.height(wx, wy));
        }
        // Faces (rock, outward normal) that look towards the sensor, weighted by their
        // solid angle (area over squared distance).
        let mut faces = Vec::new();
        for (i, r) in self.0.iter().enumerate() {
            let d2 = (r[0] - x0).powi(2) + (r[1] - y0).powi(2);
            if d2 > 38.0f64.powi(2) || d2 < (r[2] + 1.0).powi(2) {
                continue;
            }
            for normal in [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]] {
                let centre = [r[0] + normal[0] * r[2], r[1] + normal[1] * r[2]];
                if normal[0] * (x0 - centre[0]) + normal[1] * (y0 - centre[1]) > 0.0 {
                    faces.push((i, normal, 2.0 * r[2] * r[3] / d2));
                }
            }
        }
        let total: f64 = faces.iter().map(|f| f.2).sum();
        for _ in ground..n {
            let Some(&(i, normal, _)) = (total > 0.0)
                .then(|| {
                    let mut pick = rng.uniform(0.0, total);
                    faces.iter().find(|f| {
                        pick -= f.2;
                        pick <= 0.0
                    })
                })
                .flatten()
                .or(faces.last())
            else {
                break;
            };
            let r = self.0[i];
            let along = rng.uniform(-r[2], r[2]);
            let (wx, wy) = (r[0] + normal[0] * r[2] + normal[1] * along, r[1] + normal[1] * r[2] + normal[0] * along);
            let foot = self.height(wx + normal[0] * 0.05, wy + normal[1] * 0.05);
            push(wx, wy, rng.uniform(foot, r[3].max(foot)));
        }
        points
    }
}

/// The relative pose a verified hit reports for a query scan at `q` against a place
/// scanned at `p` (both `[x, y, yaw]`): the yaw `q − p` and the query sensor's position
/// in the place's frame, `R_pᵀ (t_q − t_p)` (x, y).
pub fn relative(p: [f64; 3], q: [f64; 3]) -> (f64, [f64; 2]) {
    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
    let (c, s) = (p[2].cos(), p[2].sin());
    (q[2] - p[2], [c * dx + s * dy, -s * dx + c * dy])
}

/// `a` wrapped into `[−π, π)`.
pub fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(TAU) - std::f64::consts::PI
}
