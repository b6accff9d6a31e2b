//! Point-to-plane ICP (Chen & Medioni 1992; the small-angle linearisation of Low 2004):
//! refines a rigid transform found by RANSAC on sparse keypoints against a dense surface
//! with normals. FPFH keypoints sit one per 2 m cell, so two scans' keypoints of one
//! spot lie up to ~1 m apart and the RANSAC transform inherits that; the stored
//! keypoints are real surface points, though, so pulling them onto the query's surface
//! along its normals gives the transform to a few centimetres where the geometry pins
//! it down. Directions the surface does not constrain (flat ground leaves x, y and yaw
//! free) get no update: the 6 × 6 normal equations are solved on their well-conditioned
//! eigen-directions only.

use crate::grid::Grid;
use crate::rigid::Rigid;

/// Correspondences farther apart than this share of the first gate are dropped as the
/// fit tightens: the gate halves twice, to a quarter.
const SCHEDULE: [f64; 8] = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5, 0.25, 0.25];

/// Eigen-directions (of the scaled normal equations) weaker than this share of the
/// strongest are left alone.
const CONDITION: f64 = 1e-2;

fn cross(u: [f64; 3], v: [f64; 3]) -> [f64; 3] {
    [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
}

/// `R(ω) = exp([ω]×)` (Rodrigues), row-major.
fn rotation(w: [f64; 3]) -> [f64; 9] {
    let th = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if th < 1e-12 {
        return [1.0, -w[2], w[1], w[2], 1.0, -w[0], -w[1], w[0], 1.0];
    }
    let k = w.map(|c| c / th);
    let (s, c) = th.sin_cos();
    let v = 1.0 - c;
    [
        c + k[0] * k[0] * v,
        k[0] * k[1] * v - k[2] * s,
        k[0] * k[2] * v + k[1] * s,
        k[1] * k[0] * v + k[2] * s,
        c + k[1] * k[1] * v,
        k[1] * k[2] * v - k[0] * s,
        k[2] * k[0] * v - k[1] * s,
        k[2] * k[1] * v + k[0] * s,
        c + k[2] * k[2] * v,
    ]
}

fn mul(a: &[f64; 9], b: &[f64; 9]) -> [f64; 9] {
    std::array::from_fn(|i| (0..3).map(|k| a[(i / 3) * 3 + k] * b[k * 3 + i % 3]).sum())
}

/// The inverse of a rigid transform.
pub fn inverse(m: &Rigid) -> Rigid {
    let r = [m.r[0], m.r[3], m.r[6], m.r[1], m.r[4], m.r[7], m.r[2], m.r[5], m.r[8]];
    let t = std::array::from_fn(|i| -(r[i * 3] * m.t[0] + r[i * 3 + 1] * m.t[1] + r[i * 3 + 2] * m.t[2]));
    Rigid { r, t }
}

/// `init` (mapping `src` into the surface's frame) refined so that `src` lies on the
/// surface (`surface` points with `normals`, gridded with a cell of at least `gate`),
/// matching each source point to its nearest surface point within a gate that starts
/// at `gate` and tightens to a quarter. `None` when fewer than 6 points ever correspond.
pub fn point_to_plane(
    src: &[[f64; 3]],
    surface: &Grid<'_>,
    normals: &[[f64; 3]],
    init: Rigid,
    gate: f64,
) -> Option<Rigid> {
    let mut m = init;
    let target = surface.points();
    for share in SCHEDULE {
        let (mut ata, mut atb, mut n) = ([[0.0f64; 6]; 6], [0.0f64; 6], 0usize);
        for &p in src {
            let q = m.apply(p);
            let Some(j) = surface.nearest(q, gate * share) else { continue };
            let nj = normals[j];
            let r = (0..3).map(|k| nj[k] * (q[k] - target[j][k])).sum::<f64>();
            let c = cross(q, nj);
            let row = [c[0], c[1], c[2], nj[0], nj[1], nj[2]];
            for a in 0..6 {
                atb[a] += row[a] * r;
                for b in 0..6 {
                    ata[a][b] += row[a] * row[b];
                }
            }
            n += 1;
        }
        if n < 6 {
            return None;
        }
        // Solve AᵀA δ = −Aᵀr on the eigen-directions AᵀA pins down, its rows and columns
        // scaled to unit diagonal first: a rotation moves points at 20 m some 400× as
        // much as a translation does, so unscaled eigenvalues would compare units.
        let d: [f64; 6] = std::array::from_fn(|k| if ata[k][k] > 0.0 { 1.0 / ata[k][k].sqrt() } else { 0.0 });
        let scaled: [[f64; 6]; 6] = std::array::from_fn(|a| std::array::from_fn(|b| d[a] * ata[a][b] * d[b]));
        let (w, v) = crate::svd::jacobi(scaled);
        let lambda: Vec<f64> = (0..6).map(|j| (0..6).map(|r| w[r][j] * w[r][j]).sum::<f64>().sqrt()).collect();
        let top = lambda.iter().cloned().fold(0.0, f64::max);
        let mut delta = [0.0f64; 6];
        for j in (0..6).filter(|&j| lambda[j] > CONDITION * top) {
            let proj: f64 = (0..6).map(|r| v[r][j] * d[r] * atb[r]).sum();
            (0..6).for_each(|r| delta[r] -= d[r] * v[r][j] * proj / lambda[j]);
        }
        let step = rotation([delta[0], delta[1], delta[2]]);
        let t = std::array::from_fn(|i| (0..3).map(|k| step[i * 3 + k] * m.t[k]).sum::<f64>() + delta[3 + i]);
        m = Rigid { r: mul(&step, &m.r), t };
    }
    Some(m)
}

/// How well `src` (moved by `m` into the surface's frame) lies on the surface after a fit:
/// the share of its points with a surface point within `gate` that, where the surface has
/// `normals`, they also touch along its normal to `gate / 4`. A keypoint inlier count
/// says that matched descriptors agree; this says that the two scans' geometry does,
/// including the keypoints whose descriptors matched nothing.
pub fn overlap(src: &[[f64; 3]], surface: &Grid<'_>, normals: Option<&[[f64; 3]]>, m: &Rigid, gate: f64) -> f64 {
    if src.is_empty() {
        return 0.0;
    }
    let target = surface.points();
    let on = src
        .iter()
        .filter(|&&p| {
            let q = m.apply(p);
            let Some(j) = surface.nearest(q, gate) else { return false };
            normals.is_none_or(|n| (0..3).map(|k| n[j][k] * (q[k] - target[j][k])).sum::<f64>().abs() <= gate / 4.0)
        })
        .count();
    on as f64 / src.len() as f64
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::{Rng, Terrain};

    fn yaw_tilt(yaw: f64, t: [f64; 3]) -> Rigid {
        let (c, s) = (yaw.cos(), yaw.sin());
        Rigid { r: [c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0], t }
    }

    /// A place scanned at (x, 0) heading 0 and a revisit at (x + dx, dy) heading `yaw`:
    /// the place's keypoints, the revisit's description and the true place → revisit
    /// transform (the inverse of revisit → place = yaw, (dx, dy)).
    fn revisit(
        terrain: &Terrain,
        rng: &mut Rng,
        x: f64,
        (yaw, dx, dy): (f64, f64, f64),
    ) -> (Vec<[f64; 3]>, crate::fpfh::Described, Rigid) {
        let p = crate::fpfh::FpfhParams::default();
        let place = crate::fpfh::describe(&terrain.scan(rng, [x, 0.0, 0.0], 12_000), &p);
        let query = crate::fpfh::describe(&terrain.scan(rng, [x + dx, dy, yaw], 12_000), &p);
        let src = place.keypoints.chunks_exact(3).map(|k| [k[0] as f64, k[1] as f64, k[2] as f64]).collect();
        (src, query, inverse(&yaw_tilt(yaw, [dx, dy, 0.0])))
    }

    #[test]
    fn keypoints_pulled_onto_a_dense_surface_give_the_transform_to_centimetres() {
        let mut rng = Rng::new(5);
        let terrain = Terrain::new(&mut rng);
        for trial in 0..4 {
            // The query 1 m off and turned.
            let yaw = 0.7 + 0.5 * trial as f64;
            let (src, query, truth) = revisit(&terrain, &mut rng, -60.0 + 40.0 * trial as f64, (yaw, 0.6, -0.8));
            // Start 2° and 0.6 m off, as RANSAC on keypoints leaves it.
            let start =
                Rigid { t: [truth.t[0] + 0.4, truth.t[1] - 0.45, truth.t[2]], ..yaw_tilt(-yaw + 0.035, [0.0; 3]) };
            let grid = Grid::new(&query.surface, 1.0);
            let got = point_to_plane(&src, &grid, &query.normals, start, 1.0).expect("a fit");
            let dyaw = (got.r[3].atan2(got.r[0]) - truth.r[3].atan2(truth.r[0])).to_degrees();
            let dt = ((got.t[0] - truth.t[0]).powi(2) + (got.t[1] - truth.t[1]).powi(2)).sqrt();
            assert!(dyaw.abs() < 0.5 && dt < 0.15, "trial {trial}: yaw off {dyaw:.2}°, xy off {dt:.2} m");
        }
    }

    #[test]
    fn overlap_is_high_at_the_true_transform_and_low_elsewhere() {
        let mut rng = Rng::new(7);
        let terrain = Terrain::new(&mut rng);
        for trial in 0..3 {
            let yaw = 1.1 * trial as f64 - 0.9;
            let (src, query, truth) = revisit(&terrain, &mut rng, -50.0 + 45.0 * trial as f64, (yaw, 1.5, 2.0));
            let grid = Grid::new(&query.surface, 1.0);
            let at = |m: &Rigid, normals| overlap(&src, &grid, normals, m, 1.0);
            let right = at(&truth, Some(&query.normals));
            // 4 m and 20° off: the rocks and rims no longer meet.
            let wrong = Rigid { t: [truth.t[0] + 4.0, truth.t[1], truth.t[2]], ..yaw_tilt(-yaw + 0.35, [0.0; 3]) };
            let off = at(&wrong, Some(&query.normals));
            assert!(right > 0.6 && off < 0.75 * right, "trial {trial}: overlap {right:.2} true, {off:.2} off");
            // Without normals the test is the nearest point only: never stricter.
            assert!(at(&truth, None) >= right);
        }
        assert_eq!(overlap(&[], &Grid::new(&[[0.0; 3]], 1.0), None, &yaw_tilt(0.0, [0.0; 3]), 1.0), 0.0);
    }

    #[test]
    fn inverse_undoes_and_too_few_correspondences_give_none() {
        let m = Rigid { r: rotation([0.1, -0.2, 0.3]), t: [1.0, 2.0, 3.0] };
        let p = [0.5, -1.5, 2.0];
        let back = inverse(&m).apply(m.apply(p));
        assert!((0..3).all(|i| (back[i] - p[i]).abs() < 1e-12));
        let far = [[100.0, 0.0, 0.0]];
        let grid = Grid::new(&far, 1.0);
        assert!(point_to_plane(&[[0.0; 3]; 10], &grid, &[[0.0, 0.0, 1.0]], m, 1.0).is_none());
    }
}
