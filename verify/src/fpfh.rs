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
//!
//! A place's features are computed only at keypoints: one support point per cell of a
//! coarser `keypoint_voxel_m` grid (the one nearest the cell's centroid). Describing
//! every support point cost 243 ms on a 30 000-point scan at a 0.5 m support, and
//! gives RANSAC mostly redundant, ambiguous matches on flat ground.

use crate::grid::{Grid, HashMap};
use std::f64::consts::PI;

/// 3 angles × 11 bins.
pub const DIM: usize = 33;
const BINS: usize = 11;

/// Voxel sizes and radii, in metres. `Default`: a 1 m support (normals over 2 voxels,
/// as Open3D's examples), features over 3 m, keypoints 2 m apart and at most 512,
/// which keeps a 30 000-point scan near 35 ms on one core; a 0.5 m support costs ~3×.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FpfhParams {
    /// The support cloud's voxel (normals and histograms are computed on it).
    pub voxel_m: f64,
    /// The keypoint grid's cell: one described point per cell.
    pub keypoint_voxel_m: f64,
    pub normal_radius_m: f64,
    pub feature_radius_m: f64,
    /// At most this many keypoints: past it, those whose surroundings are least flat
    /// (highest surface variation: rocks, edges, outcrops) are kept. Matching cost grows
    /// with the square of the count, storage linearly (144 bytes a keypoint).
    pub max_keypoints: usize,
}

impl Default for FpfhParams {
    fn default() -> Self {
        FpfhParams {
            voxel_m: 1.0,
            keypoint_voxel_m: 2.0,
            normal_radius_m: 2.0,
            feature_radius_m: 3.0,
            max_keypoints: 512,
        }
    }
}

/// One centroid per occupied voxel of `points` (x, y, z row-major; non-finite points
/// left out), ordered by voxel so the result does not depend on the input's order.
pub fn voxel_downsample(points: &[f32], voxel_m: f64) -> Vec<[f64; 3]> {
    let mut cells: HashMap<[i64; 3], ([f64; 3], usize)> = HashMap::default();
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
    oriented(points, radius, viewpoint).into_iter().map(|o| o.map(|(n, _)| n)).collect()
}

/// Each point's normal and surface variation `λ_min / Σλ` of its neighbourhood's
/// covariance (0 on a plane, 1/3 at most: how far from flat the point's surroundings are).
fn oriented(points: &[[f64; 3]], radius: f64, viewpoint: [f64; 3]) -> Vec<Option<([f64; 3], f64)>> {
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
            // The columns of w are λᵢ vᵢ for a symmetric cov: their norms are the eigenvalues.
            let lambda = |j: usize| (0..3).map(|r| w[r][j] * w[r][j]).sum::<f64>().sqrt();
            let total = lambda(0) + lambda(1) + lambda(2);
            let variation = if total > 0.0 { lambda(k) / total } else { 0.0 };
            let s = if dot(normal, sub(viewpoint, p)) < 0.0 { -1.0 } else { 1.0 };
            Some((normal.map(|c| s * c / len), variation))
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
    let all: Vec<usize> = (0..points.len()).collect();
    features_at(points, normals, radius, &all)
}

/// [`features`] at the points `at` only: SPFHs are computed for them and their
/// neighbours, nothing else.
pub fn features_at(
    points: &[[f64; 3]],
    normals: &[Option<[f64; 3]>],
    radius: f64,
    at: &[usize],
) -> Vec<(usize, [f32; DIM])> {
    let grid = Grid::new(points, radius);
    let mut near = Vec::new();
    let mut spfh: Vec<Option<Box<[f64; DIM]>>> = vec![None; points.len()];
    let mut spfh_of = |i: usize, near: &mut Vec<usize>| -> [f64; DIM] {
        **spfh[i].get_or_insert_with(|| {
            let mut h = [0.0f64; DIM];
            let (p, Some(n)) = (points[i], normals[i]) else { return Box::new(h) };
            grid.within(p, radius, near);
            for &j in near.iter().filter(|&&j| j != i) {
                let Some(m) = normals[j] else { continue };
                if let Some(f) = pair_features(p, n, points[j], m) {
                    h[bin(f[0], -1.0, 1.0)] += 1.0;
                    h[BINS + bin(f[1], -1.0, 1.0)] += 1.0;
                    h[2 * BINS + bin(f[2], -PI, PI)] += 1.0;
                }
            }
            normalise(&mut h);
            Box::new(h)
        })
    };
    let mut out = Vec::with_capacity(at.len());
    let mut scratch = Vec::new();
    for &i in at.iter().filter(|&&i| normals[i].is_some()) {
        grid.within(points[i], radius, &mut near);
        near.retain(|&j| j != i && normals[j].is_some());
        let mut h = spfh_of(i, &mut scratch);
        let k = near.len().max(1) as f64;
        for &j in &near {
            let w = dist2(points[i], points[j]).sqrt().max(1e-6);
            let sj = spfh_of(j, &mut scratch);
            (0..DIM).for_each(|b| h[b] += sj[b] / (k * w));
        }
        normalise(&mut h);
        out.push((i, h.map(|v| v as f32)));
    }
    out
}

/// One point per `cell` of a grid over `points` (those with a normal): the one nearest
/// its cell's centroid, so both scans of a place pick points at the same spots. In cell
/// order, so the result does not depend on the input's order.
pub fn keypoint_indices(points: &[[f64; 3]], normals: &[Option<[f64; 3]>], cell: f64) -> Vec<usize> {
    let mut cells: HashMap<[i64; 3], Vec<usize>> = HashMap::default();
    for (i, p) in points.iter().enumerate().filter(|(i, _)| normals[*i].is_some()) {
        cells.entry(p.map(|c| (c / cell).floor() as i64)).or_default().push(i);
    }
    let mut picked: Vec<([i64; 3], usize)> = cells
        .into_iter()
        .map(|(key, ids)| {
            let n = ids.len() as f64;
            let c = ids.iter().fold([0.0; 3], |m, &i| std::array::from_fn(|k| m[k] + points[i][k] / n));
            let best = ids.iter().copied().min_by(|&a, &b| dist2(points[a], c).total_cmp(&dist2(points[b], c)));
            (key, best.expect("a cell holds a point"))
        })
        .collect();
    picked.sort_unstable_by_key(|(k, _)| *k);
    picked.into_iter().map(|(_, i)| i).collect()
}

/// What [`describe`] gives for one scan.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Described {
    /// Keypoints (x, y, z row-major) and their 33-d descriptors (row-major): a place's
    /// LiDAR local features.
    pub keypoints: Vec<f32>,
    pub descriptors: Vec<f32>,
    /// The support points that have a normal, and those normals: the dense surface a
    /// query's transform is refined against (`icp.rs`).
    pub surface: Vec<[f64; 3]>,
    pub normals: Vec<[f64; 3]>,
}

/// The whole pipeline on a sensor-frame scan; normals turn towards the sensor (the origin).
pub fn describe(points: &[f32], p: &FpfhParams) -> Described {
    describe_support(voxel_downsample(points, p.voxel_m), p)
}

/// [`describe`] from the voxel support (`voxel_downsample`'s output), so a caller can
/// bound its size before the costly part.
pub fn describe_support(kp: Vec<[f64; 3]>, p: &FpfhParams) -> Described {
    let frames = oriented(&kp, p.normal_radius_m, [0.0; 3]);
    let n: Vec<Option<[f64; 3]>> = frames.iter().map(|o| o.map(|(n, _)| n)).collect();
    let mut at = keypoint_indices(&kp, &n, p.keypoint_voxel_m);
    if at.len() > p.max_keypoints {
        let variation = |i: &usize| frames[*i].map_or(0.0, |(_, v)| v);
        at.sort_by(|a, b| variation(b).total_cmp(&variation(a)).then(a.cmp(b)));
        at.truncate(p.max_keypoints);
        at.sort_unstable();
    }
    let f = features_at(&kp, &n, p.feature_radius_m, &at);
    let (surface, normals) = kp.iter().zip(&n).filter_map(|(p, n)| Some((*p, (*n)?))).unzip();
    Described {
        keypoints: f.iter().flat_map(|(i, _)| kp[*i].map(|c| c as f32)).collect(),
        descriptors: f.iter().flat_map(|(_, d)| d.iter().copied()).collect(),
        surface,
        normals,
    }
}

/// [`describe`]'s keypoints and descriptors.
pub fn keypoints_and_descriptors(points: &[f32], p: &FpfhParams) -> (Vec<f32>, Vec<f32>) {
    let d = describe(points, p);
    (d.keypoints, d.descriptors)
}

#[cfg(test)]
mod tests;
