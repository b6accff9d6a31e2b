//! FPFH, Fast Point Feature Histograms (Rusu et al., ICRA 2009): a 33-d local shape
//! descriptor of a point cloud, as PCL and Open3D compute it, for matching scans whose
//! matches then go to the rigid RANSAC (`rigid.rs`) for the transform between them.
//!
//! The steps: the cloud is thinned to one point per voxel (the centroid), each point gets
//! a normal (the least-variance axis of its neighbours within `normal_radius_m`, turned
//! towards the sensor), each point's SPFH is the histogram of three angles (α, φ, θ of the
//! Darboux frame, 11 bins each) to its neighbours within `feature_radius_m`, and its FPFH
//! is its SPFH plus the distance-weighted mean of its neighbours' SPFHs, each 11-bin part
//! scaled to sum to 100. Pure functions on slices; neighbours come from a hash grid.

use std::collections::HashMap;
use std::f64::consts::PI;

/// 3 angles × 11 bins.
pub const DIM: usize = 33;
const BINS: usize = 11;

/// Voxel size and radii, in metres. `Default`: Open3D's usual choice for outdoor scans
/// (normals over 2 voxels, features over 5).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FpfhParams {
    pub voxel_m: f64,
    pub normal_radius_m: f64,
    pub feature_radius_m: f64,
}

impl Default for FpfhParams {
    fn default() -> Self {
        FpfhParams { voxel_m: 0.5, normal_radius_m: 1.0, feature_radius_m: 2.5 }
    }
}

/// One centroid per occupied voxel of `points` (x, y, z row-major; non-finite points
/// left out), ordered by voxel so the result does not depend on the input's order.
pub fn voxel_downsample(points: &[f32], voxel_m: f64) -> Vec<[f64; 3]> {
    let mut cells: HashMap<[i64; 3], ([f64; 3], usize)> = HashMap::new();
    for p in points.chunks_exact(3) {
        let p = [p[0] as f64, p[1] as f64, p[2] as f64];
        if !p.iter().all(|c| c.is_finite()) {
            continue;
        }
        let key = p.map(|c| (c / voxel_m).floor() as i64);
        let e = cells.entry(key).or_insert(([0.0; 3], 0));
        (0..3).for_each(|i| e.0[i] += p[i]);
        e.1 += 1;
    }
    let mut v: Vec<([i64; 3], [f64; 3])> = cells.into_iter().map(|(k, (s, n))| (k, s.map(|c| c / n as f64))).collect();
    v.sort_unstable_by_key(|(k, _)| *k);
    v.into_iter().map(|(_, p)| p).collect()
}

/// Points hashed into cubes of one radius, for radius queries.
struct Grid<'a> {
    points: &'a [[f64; 3]],
    cell: f64,
    cells: HashMap<[i64; 3], Vec<usize>>,
}

impl<'a> Grid<'a> {
    fn new(points: &'a [[f64; 3]], cell: f64) -> Self {
        let mut cells: HashMap<[i64; 3], Vec<usize>> = HashMap::new();
        for (i, p) in points.iter().enumerate() {
            cells.entry(p.map(|c| (c / cell).floor() as i64)).or_default().push(i);
        }
        Grid { points, cell, cells }
    }

    /// Indices of the points within `radius` (≤ the cell size) of `q`, `q` itself included.
    fn within(&self, q: [f64; 3], radius: f64, out: &mut Vec<usize>) {
        out.clear();
        let c = q.map(|v| (v / self.cell).floor() as i64);
        for dx in -1..=1 {
            for dy in -1..=1 {
                for dz in -1..=1 {
                    let Some(ids) = self.cells.get(&[c[0] + dx, c[1] + dy, c[2] + dz]) else { continue };
                    out.extend(ids.iter().copied().filter(|&i| dist2(self.points[i], q) <= radius * radius));
                }
            }
        }
    }
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(u: [f64; 3], v: [f64; 3]) -> [f64; 3] {
    [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = sub(a, b);
    dot(d, d)
}

/// Each point's normal from its neighbours within `radius`, turned towards `viewpoint`;
/// `None` where fewer than 3 neighbours span it.
pub fn normals(points: &[[f64; 3]], radius: f64, viewpoint: [f64; 3]) -> Vec<Option<[f64; 3]>> {
    let grid = Grid::new(points, radius);
    let mut near = Vec::new();
    points
        .iter()
        .map(|&p| {
            grid.within(p, radius, &mut near);
            if near.len() < 3 {
                return None;
            }
            let n = near.len() as f64;
            let mean = near.iter().fold([0.0; 3], |m, &i| {
                let q = points[i];
                [m[0] + q[0] / n, m[1] + q[1] / n, m[2] + q[2] / n]
            });
            let mut cov = [[0.0; 3]; 3];
            for &i in &near {
                let d = sub(points[i], mean);
                (0..3).for_each(|r| (0..3).for_each(|c| cov[r][c] += d[r] * d[c]));
            }
            let (w, v) = crate::svd::jacobi(cov);
            let k = crate::svd::smallest_column(&w);
            let normal = [v[0][k], v[1][k], v[2][k]];
            let len = dot(normal, normal).sqrt();
            if len < 1e-12 {
                return None;
            }
            let s = if dot(normal, sub(viewpoint, p)) < 0.0 { -1.0 } else { 1.0 };
            Some(normal.map(|c| s * c / len))
        })
        .collect()
}

/// The three Darboux-frame angles between oriented points `(p, n)` and `(q, m)`, with the
/// source chosen as PCL does (the one whose normal makes the smaller angle with the line),
/// so the pair gives the same angles either way round.
fn pair_features(p: [f64; 3], n: [f64; 3], q: [f64; 3], m: [f64; 3]) -> Option<[f64; 3]> {
    let d = sub(q, p);
    let len = dot(d, d).sqrt();
    if len < 1e-12 {
        return None;
    }
    let d = d.map(|c| c / len);
    let (u, nt, d) = if dot(n, d).abs() >= dot(m, d).abs() { (n, m, d) } else { (m, n, d.map(|c| -c)) };
    let v = cross(u, d);
    let vl = dot(v, v).sqrt();
    if vl < 1e-12 {
        return None;
    }
    let v = v.map(|c| c / vl);
    let w = cross(u, v);
    Some([dot(v, nt), dot(u, d), dot(w, nt).atan2(dot(u, nt))])
}

fn bin(value: f64, lo: f64, hi: f64) -> usize {
    (((value - lo) / (hi - lo)) * BINS as f64).clamp(0.0, (BINS - 1) as f64) as usize
}

/// Each 11-bin part scaled to sum to 100 (left at 0 when empty).
fn normalise(h: &mut [f64; DIM]) {
    for part in h.chunks_exact_mut(BINS) {
        let s: f64 = part.iter().sum();
        if s > 0.0 {
            part.iter_mut().for_each(|v| *v *= 100.0 / s);
        }
    }
}

/// FPFH of every point that has a normal, over its neighbours within `radius`:
/// `(index into points, descriptor)`.
pub fn features(points: &[[f64; 3]], normals: &[Option<[f64; 3]>], radius: f64) -> Vec<(usize, [f32; DIM])> {
    let grid = Grid::new(points, radius);
    let mut near = Vec::new();
    let mut neighbours: Vec<Vec<usize>> = Vec::with_capacity(points.len());
    let mut spfh = vec![[0.0f64; DIM]; points.len()];
    for (i, &p) in points.iter().enumerate() {
        grid.within(p, radius, &mut near);
        near.retain(|&j| j != i && normals[j].is_some());
        if let Some(n) = normals[i] {
            for &j in &near {
                if let Some(f) = pair_features(p, n, points[j], normals[j].expect("kept above")) {
                    spfh[i][bin(f[0], -1.0, 1.0)] += 1.0;
                    spfh[i][BINS + bin(f[1], -1.0, 1.0)] += 1.0;
                    spfh[i][2 * BINS + bin(f[2], -PI, PI)] += 1.0;
                }
            }
            normalise(&mut spfh[i]);
        }
        neighbours.push(near.clone());
    }
    let mut out = Vec::new();
    for (i, near) in neighbours.iter().enumerate() {
        if normals[i].is_none() {
            continue;
        }
        let mut h = spfh[i];
        let k = near.len().max(1) as f64;
        for &j in near {
            let w = dist2(points[i], points[j]).sqrt().max(1e-6);
            (0..DIM).for_each(|b| h[b] += spfh[j][b] / (k * w));
        }
        normalise(&mut h);
        out.push((i, h.map(|v| v as f32)));
    }
    out
}

/// The whole pipeline on a sensor-frame scan: voxel keypoints (x, y, z row-major) and
/// their 33-d FPFH descriptors (row-major), as a place's LiDAR local features. Normals
/// turn towards the sensor (the origin).
pub fn keypoints_and_descriptors(points: &[f32], p: &FpfhParams) -> (Vec<f32>, Vec<f32>) {
    let kp = voxel_downsample(points, p.voxel_m);
    let n = normals(&kp, p.normal_radius_m, [0.0; 3]);
    let f = features(&kp, &n, p.feature_radius_m);
    let keypoints = f.iter().flat_map(|(i, _)| kp[*i].map(|c| c as f32)).collect();
    let descriptors = f.iter().flat_map(|(_, d)| d.iter().copied()).collect();
    (keypoints, descriptors)
}

#[cfg(test)]
#[path = "fpfh_tests.rs"]
mod tests;
