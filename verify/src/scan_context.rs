//! Scan Context (Kim & Kim, IROS 2018), the LiDAR place descriptor loop-closure systems
//! use (SC-LeGO-LOAM, SC-A-LOAM): the scan's points binned in polar coordinates around
//! the sensor — `rings` radial bands out to `max_range_m` by `sectors` azimuth wedges —
//! each cell holding the highest point in it. A rotation of the sensor about its vertical
//! axis shifts the matrix's columns, so two scans of one place match up to a column
//! shift, and that shift is the yaw between them. The ring key (each ring's mean) does
//! not change under the shift: it is what a k-NN index searches first (the paper's two
//! phases: ring-key retrieval, then the shift distance over the candidates).
//!
//! Layout: row-major, ring `r` (0 nearest) by sector `s` (0 starting at azimuth −π,
//! counter-clockwise). Pure functions on slices.

use std::f64::consts::PI;

/// The descriptor's shape. `Default` is the paper's: 20 rings, 60 sectors, 80 m.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ScanContextParams {
    pub rings: usize,
    pub sectors: usize,
    pub max_range_m: f64,
    /// Added to every height so that the ground below a sensor mounted this high counts
    /// as above zero (an empty cell is 0); heights below −offset clamp to 0.
    pub height_offset_m: f64,
}

impl Default for ScanContextParams {
    fn default() -> Self {
        ScanContextParams { rings: 20, sectors: 60, max_range_m: 80.0, height_offset_m: 2.0 }
    }
}

impl ScanContextParams {
    /// The matrix's length (`rings × sectors`).
    pub fn len(&self) -> usize {
        self.rings * self.sectors
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The yaw (radians, counter-clockwise about +z) that a column shift stands for.
    pub fn yaw_of_shift(&self, shift: usize) -> f64 {
        let yaw = 2.0 * PI * shift as f64 / self.sectors as f64;
        if yaw > PI {
            yaw - 2.0 * PI
        } else {
            yaw
        }
    }
}

/// The Scan Context of `points` (x, y, z in the sensor frame, row-major). Points beyond
/// the range, at the sensor's own axis, or not finite are left out.
pub fn descriptor(points: &[f32], p: &ScanContextParams) -> Vec<f32> {
    let mut sc = vec![0f32; p.len()];
    for pt in points.chunks_exact(3) {
        let (x, y, z) = (pt[0] as f64, pt[1] as f64, pt[2] as f64);
        if !(x.is_finite() && y.is_finite() && z.is_finite()) {
            continue;
        }
        let range = x.hypot(y);
        // Heights past the range are strays (and would overflow the ring key's sums).
        if range >= p.max_range_m || range <= 1e-9 || z.abs() > p.max_range_m {
            continue;
        }
        let ring = ((range / p.max_range_m) * p.rings as f64) as usize;
        let azimuth = y.atan2(x) + PI; // [0, 2π]
        let sector = ((azimuth / (2.0 * PI)) * p.sectors as f64) as usize % p.sectors;
        let h = (z + p.height_offset_m).max(0.0) as f32;
        let cell = &mut sc[ring.min(p.rings - 1) * p.sectors + sector];
        *cell = cell.max(h);
    }
    sc
}

/// Each ring's mean height: invariant to the column shift, the vector ring-key
/// retrieval indexes.
pub fn ring_key(sc: &[f32], p: &ScanContextParams) -> Vec<f32> {
    // Summed in f64: a client-sent matrix of huge finite values must not give inf.
    sc.chunks_exact(p.sectors)
        .map(|ring| (ring.iter().map(|&v| v as f64).sum::<f64>() / p.sectors as f64) as f32)
        .collect()
}

/// The paper's distance between two Scan Contexts and the shift that attains it: over
/// every column shift `k`, the mean over column pairs of `1 − cos(q_j, c_(j−k))`,
/// counting only pairs where both columns hold points. `k` is such that `query` looks
/// like `candidate` turned by [`ScanContextParams::yaw_of_shift`]`(k)`. `(1.0, 0)` when
/// no shift pairs any columns (an empty scan).
pub fn distance(query: &[f32], candidate: &[f32], p: &ScanContextParams) -> (f64, usize) {
    let (rings, sectors) = (p.rings, p.sectors);
    let norms = |m: &[f32]| -> Vec<f64> {
        (0..sectors).map(|s| (0..rings).map(|r| (m[r * sectors + s] as f64).powi(2)).sum::<f64>().sqrt()).collect()
    };
    let (nq, nc) = (norms(query), norms(candidate));
    let mut best = (1.0f64, 0usize);
    let mut found = false;
    for k in 0..sectors {
        let (mut sum, mut pairs) = (0.0, 0usize);
        for j in 0..sectors {
            let c = (j + sectors - k) % sectors;
            if nq[j] == 0.0 || nc[c] == 0.0 {
                continue;
            }
            let dot: f64 = (0..rings).map(|r| query[r * sectors + j] as f64 * candidate[r * sectors + c] as f64).sum();
            sum += 1.0 - dot / (nq[j] * nc[c]);
            pairs += 1;
        }
        if pairs > 0 {
            let d = sum / pairs as f64;
            if !found || d < best.0 {
                best = (d, k);
                found = true;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    /// A scene around the sensor: ground at −1.8 m, boxes ("rocks") of random heights.
    fn scene(rng: &mut StdRng, n: usize) -> Vec<[f64; 3]> {
        let rocks: Vec<([f64; 2], f64, f64)> = (0..40)
            .map(|_| {
                (
                    [rng.random_range(-60.0..60.0), rng.random_range(-60.0..60.0)],
                    rng.random_range(0.5..3.0),
                    rng.random_range(0.2..4.0),
                )
            })
            .collect();
        (0..n)
            .map(|_| {
                let (x, y) = (rng.random_range(-75.0..75.0), rng.random_range(-75.0..75.0));
                let z = rocks
                    .iter()
                    .filter(|(c, r, _)| (x - c[0]).abs() < *r && (y - c[1]).abs() < *r)
                    .map(|(_, _, h)| *h - 1.8)
                    .fold(-1.8 + 0.05 * (x * 0.1).sin(), f64::max);
                [x, y, z]
            })
            .collect()
    }

    fn flat(points: &[[f64; 3]], yaw: f64, shift: [f64; 2]) -> Vec<f32> {
        let (c, s) = (yaw.cos(), yaw.sin());
        points
            .iter()
            .flat_map(|p| {
                [(c * p[0] - s * p[1] + shift[0]) as f32, (s * p[0] + c * p[1] + shift[1]) as f32, p[2] as f32]
            })
            .collect()
    }

    #[test]
    fn a_turned_scan_is_the_same_matrix_shifted_and_the_shift_gives_the_yaw() {
        let p = ScanContextParams::default();
        let mut rng = StdRng::seed_from_u64(26);
        let gap = |a: &[f32], b: &[f32]| {
            let (ka, kb) = (ring_key(a, &p), ring_key(b, &p));
            ka.iter().zip(&kb).map(|(x, y)| (x - y).abs()).sum::<f32>() / ka.iter().sum::<f32>()
        };
        for _ in 0..10 {
            let pts = scene(&mut rng, 30_000);
            let k = rng.random_range(0..p.sectors);
            let a = descriptor(&flat(&pts, 0.0, [0.0; 2]), &p);
            // A turn by whole sectors: the same matrix, its columns shifted by k (up to
            // points on a sector's edge).
            let b = descriptor(&flat(&pts, p.yaw_of_shift(k) + 1e-9, [0.0; 2]), &p);
            assert!(gap(&a, &b) < 1e-3, "ring keys differ by {} after a turn", gap(&a, &b));
            let (d, found) = distance(&b, &a, &p);
            assert_eq!(found, k, "the shift found (distance {d})");
            assert!(d < 0.01, "distance {d} after a whole-sector turn");
            // Any other yaw: found to the nearest sector, the distance still small.
            let yaw = rng.random_range(-PI..PI);
            let b = descriptor(&flat(&pts, yaw, [0.0; 2]), &p);
            assert!(gap(&a, &b) < 0.1, "ring keys differ by {} after a turn", gap(&a, &b));
            let (d, found) = distance(&b, &a, &p);
            let off = (p.yaw_of_shift(found) - yaw + PI).rem_euclid(2.0 * PI) - PI;
            assert!(off.abs() <= 2.0 * PI / p.sectors as f64, "yaw {yaw} found as {}", p.yaw_of_shift(found));
            assert!(d < 0.2, "distance {d} after a turn by {yaw}");
        }
    }

    #[test]
    fn a_subsampled_moved_copy_is_nearer_than_another_place() {
        let p = ScanContextParams::default();
        let mut rng = StdRng::seed_from_u64(7);
        for _ in 0..10 {
            let here = scene(&mut rng, 30_000);
            let elsewhere = scene(&mut rng, 30_000);
            let half: Vec<[f64; 3]> = here.iter().copied().filter(|_| rng.random_bool(0.5)).collect();
            let yaw = rng.random_range(-PI..PI);
            let q = descriptor(&flat(&half, yaw, [rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)]), &p);
            let same = distance(&q, &descriptor(&flat(&here, 0.0, [0.0; 2]), &p), &p).0;
            let other = distance(&q, &descriptor(&flat(&elsewhere, 0.0, [0.0; 2]), &p), &p).0;
            assert!(same < other, "same place {same} vs another {other}");
        }
    }

    #[test]
    fn empty_far_and_broken_points_leave_the_matrix_empty() {
        let p = ScanContextParams::default();
        let pts = [0.0, 0.0, 1.0, 100.0, 0.0, 0.0, f32::NAN, 1.0, 1.0, 1.0, f32::INFINITY, 0.0];
        let sc = descriptor(&pts, &p);
        assert!(sc.iter().all(|v| *v == 0.0));
        assert_eq!(distance(&sc, &sc, &p), (1.0, 0));
        assert_eq!(descriptor(&[], &p).len(), 1200);
    }
}
