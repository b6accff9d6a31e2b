//! Re-ranking of the global stage's candidates by local features: RANSAC geometric
//! verification (vision homography, LiDAR rigid transform) or Super-feature matching.
//! On a Scan Context channel the candidates (found by ring key) are first re-ranked by
//! the column-shift distance, whose shift seeds the LiDAR registration with a yaw; a
//! query that came as a cloud has its LiDAR transforms refined on its dense surface, and
//! every LiDAR fit is checked by how much of the candidate lands on the query's surface
//! (`Hit.overlap`), which the geometric score combines with the shift distance.
//! The algorithms live in `verify`; this file picks the parts, fetches the candidates'
//! local features from the store, runs candidates in parallel on the engine's bounded
//! pool, scores, re-orders and decides.

use super::{Engine, Result};
use crate::model::{Hit, LocalFeatures, LocalModality, MapSchema, Place, Rerank, Resolved, Scoring};
use crate::store::{MapRef, StoreError};
use placedb_verify::matching::QuerySet;
use placedb_verify::{grid, homography, icp, ransac, rigid, scan_context, superfeatures, RansacParams};
use rayon::prelude::*;

/// Global-only decision: `score = −global_distance`, a match when `score > θ`.
pub(super) fn decide_global(mut hits: Vec<Hit>, q: &Resolved) -> Vec<Hit> {
    hits.iter_mut().for_each(|h| h.is_match = h.score > q.tuning.threshold);
    hits
}

/// A per-candidate seed: same query seed and place → same RANSAC samples, whatever the
/// order in which the pool runs candidates (splitmix64 finaliser).
fn seed_for(seed: u64, place_id: u64, m: LocalModality) -> u64 {
    ransac::mix64(seed ^ place_id.rotate_left(21) ^ (m as u64 + 1).wrapping_mul(0x9e37_79b9_7f4a_7c15))
}

fn points<const D: usize>(kp: &[f32], rows: impl Iterator<Item = usize>) -> Vec<[f64; D]> {
    rows.map(|r| std::array::from_fn(|k| kp[r * D + k] as f64)).collect()
}

fn add_note(h: &mut Hit, note: String) {
    if !h.note.is_empty() {
        h.note.push_str("; ");
    }
    h.note.push_str(&note);
}

/// The query scan's shape, gridded once per query: its dense surface with normals where
/// it came as a cloud (fits are refined on it), else its keypoints (overlap only).
struct Surface<'a> {
    grid: grid::Grid<'a>,
    normals: Option<&'a [[f64; 3]]>,
}

/// Refines a LiDAR fit (query → place) by pulling the candidate's keypoints onto the
/// query's surface; kept only if it stays within a gate of the fit (ICP that wanders
/// off is worse than no ICP).
fn refine(fit: rigid::Rigid, src: &[[f64; 3]], surface: &Surface<'_>, gate: f64) -> rigid::Rigid {
    let Some(normals) = surface.normals else { return fit };
    let Some(back) = icp::point_to_plane(src, &surface.grid, normals, icp::inverse(&fit), gate) else { return fit };
    let refined = icp::inverse(&back);
    let moved = (0..3).map(|i| (refined.t[i] - fit.t[i]).powi(2)).sum::<f64>().sqrt();
    let cos = ((0..9).map(|i| refined.r[i] * fit.r[i]).sum::<f64>() - 1.0) / 2.0;
    if moved <= 2.0 * gate && cos >= 5f64.to_radians().cos() {
        refined
    } else {
        fit
    }
}

/// Verifies one modality geometrically; returns (inliers, matches) and fills the model.
fn ransac_one(
    q: &Resolved,
    m: LocalModality,
    qs: &QuerySet,
    cand: &LocalFeatures,
    surface: Option<&Surface<'_>>,
    h: &mut Hit,
) -> (u32, usize) {
    if cand.descriptors.is_empty() {
        add_note(h, format!("candidate has no {} keypoints", m.name()));
        return (0, 0);
    }
    let qf = q.local(m);
    let matches = qs.matches(&cand.descriptors, q.tuning.ratio_test);
    let (min, threshold) = q.tuning.ransac(m);
    if matches.len() < min as usize {
        add_note(h, format!("{}: {} matches, fewer than the minimum {min}", m.name(), matches.len()));
        return (0, matches.len());
    }
    let params = RansacParams::new(threshold as f64, seed_for(q.seed, h.place_id, m));
    let inliers = match m {
        LocalModality::Vision => {
            let src = points::<2>(&qf.keypoints, matches.iter().map(|c| c.query));
            let dst = points::<2>(&cand.keypoints, matches.iter().map(|c| c.candidate));
            homography::ransac(&src, &dst, &params).map(|fit| {
                h.homography = Some(fit.model);
                fit.inliers.len()
            })
        }
        LocalModality::Lidar => {
            let src = points::<3>(&qf.keypoints, matches.iter().map(|c| c.query));
            let dst = points::<3>(&cand.keypoints, matches.iter().map(|c| c.candidate));
            // Scan Context's shift is the yaw to a sector, and an offset between the scans
            // can move it one more: search a sector either way.
            let hint = h.yaw_rad.zip(q.scan_context).map(|(y, p)| (y, std::f64::consts::TAU / p.sectors as f64));
            rigid::register(&src, &dst, hint, &params).map(|fit| {
                let mut model = fit.model;
                if let Some(s) = surface {
                    // The candidate's keypoints, moved onto the query's surface, refine the
                    // fit and then say how much of the two scans' geometry agrees.
                    let kp = points::<3>(&cand.keypoints, 0..cand.keypoints.len() / 3);
                    model = refine(model, &kp, s, threshold as f64);
                    h.overlap =
                        Some(icp::overlap(&kp, &s.grid, s.normals, &icp::inverse(&model), threshold as f64) as f32);
                }
                h.rigid_transform = Some(model.matrix());
                fit.inliers.len()
            })
        }
    };
    match inliers {
        Some(n) => (n as u32, matches.len()),
        None => {
            add_note(h, format!("{}: no geometric model with enough support", m.name()));
            (0, matches.len())
        }
    }
}

fn score_ransac(
    schema: &MapSchema,
    q: &Resolved,
    sets: &[(LocalModality, QuerySet)],
    surface: Option<&Surface<'_>>,
    place: &Place,
    h: &mut Hit,
) {
    let mut fused = -(h.global_distance as f64);
    for (m, qs) in sets {
        let m = *m;
        let (inliers, matches) = ransac_one(q, m, qs, place.local(m), surface, h);
        match m {
            LocalModality::Vision => {
                h.inliers_vision = inliers;
                let n = q.vision.keypoints.len() / schema.vision.keypoint_dim.max(1);
                fused += if n > 0 { inliers as f64 / n as f64 } else { 0.0 };
            }
            LocalModality::Lidar => {
                h.inliers_lidar = inliers;
                fused += if matches > 0 { inliers as f64 / matches as f64 } else { 0.0 };
            }
        }
    }
    h.score = match q.tuning.scoring {
        Scoring::Fused => fused as f32,
        Scoring::Geometric => geometric(h.global_distance, h.overlap, h.inliers_lidar),
        _ => (h.inliers_vision + h.inliers_lidar) as f32,
    };
}

/// Fewer keypoint inliers than this are no evidence for the geometric score: RANSAC
/// accepts 6, and on the evaluation scenes (docs/bench/lidar.md) three in four wrong
/// fits had 6 or 7 where the right ones had a median of 16.
pub const GEOMETRIC_MIN_INLIERS: u32 = 8;

/// The geometric score (#34), in [0, 1]: the mean of the Scan Context similarity
/// `1 − d` and the overlap after alignment (`None`: no transform), the latter counted
/// only on at least [`GEOMETRIC_MIN_INLIERS`] inliers. Candidates without a fit keep
/// Scan Context's order among themselves, and verification only lifts: the true place
/// loses the rank Scan Context gave it only to a candidate whose verified overlap beats
/// its own by more than their distances differ. Inlier counts alone re-ordered worse
/// than the distance on terrain, where most keypoints are ground (issue #34).
pub(super) fn geometric(d: f32, overlap: Option<f32>, inliers: u32) -> f32 {
    let s = (1.0 - d).clamp(0.0, 1.0);
    let v = overlap.filter(|_| inliers >= GEOMETRIC_MIN_INLIERS).unwrap_or(0.0).clamp(0.0, 1.0);
    0.5 * (s + v)
}

fn score_superfeatures(
    schema: &MapSchema,
    q: &Resolved,
    sets: &[(LocalModality, QuerySet)],
    place: &Place,
    h: &mut Hit,
) {
    let tau = q.tuning.superfeature_ratio;
    let normalized = q.tuning.scoring == Scoring::Normalized;
    let mut score = 0.0f64;
    for (m, qs) in sets {
        let cand = &place.local(*m).superfeatures;
        if cand.is_empty() {
            add_note(h, format!("candidate has no {} superfeatures", m.name()));
            continue;
        }
        let n = superfeatures::count_matches(qs, cand, tau);
        h.superfeature_matches += n as u32;
        score += if normalized { n as f64 / schema.local(*m).superfeature_count as f64 } else { n as f64 };
    }
    h.score = score as f32;
}

/// The Scan Context stage: the candidate's matrix against the query's over every
/// column shift; the distance replaces the ring key's, the shift gives the yaw.
fn shift_distance(schema: &MapSchema, q: &Resolved, p: &scan_context::ScanContextParams, place: &Place, h: &mut Hit) {
    let Some(v) = place.globals.get(&schema.channels[q.channel].name) else {
        add_note(h, "candidate has no Scan Context".into());
        return;
    };
    let (d, shift) = scan_context::distance(&q.vector, v, p);
    h.global_distance = d as f32;
    if d >= 1.0 {
        add_note(h, "no Scan Context column of the candidate pairs with the query's".into());
        return;
    }
    // `distance` finds the query as the candidate turned by the shift's yaw; the
    // transform from the query's frame to the place's turns back (0.0, not −0.0).
    h.yaw_rad = Some(-p.yaw_of_shift(shift) + 0.0);
}

/// Re-scores the candidates (Scan Context shift distance, then local features as the
/// query asks), re-orders them (score, then global distance, then id) and decides
/// `is_match = score > θ` where θ is set.
pub(super) fn rerank(
    engine: &Engine,
    at: MapRef<'_>,
    schema: &MapSchema,
    q: &Resolved,
    hits: Vec<Hit>,
    stop: &super::Stop,
) -> Result<Vec<Hit>> {
    // Each query descriptor set is prepared once and shared by all candidates.
    let sets: Vec<(LocalModality, QuerySet)> = q
        .modalities
        .iter()
        .map(|&m| {
            let (f, s) = (q.local(m), schema.local(m));
            let set = match q.rerank {
                Rerank::Superfeatures => QuerySet::new(&f.superfeatures, s.superfeature_dim),
                _ => QuerySet::new(&f.descriptors, s.descriptor_dim),
            };
            (m, set)
        })
        .collect();
    // Gridded once per query, shared by every candidate's refinement.
    // At least 5 cm: a query's tiny inlier threshold must not make a grid of 1e-30 m cells.
    let gate = (q.tuning.ransac(LocalModality::Lidar).1 as f64).max(0.05);
    let lidar_ransac = q.rerank == Rerank::Ransac && q.modalities.contains(&LocalModality::Lidar);
    // Only a LiDAR query that came without its cloud needs its keypoints as the surface.
    let query_keypoints = if lidar_ransac && q.lidar_surface.is_none() {
        points::<3>(&q.lidar.keypoints, 0..q.lidar.keypoints.len() / 3)
    } else {
        Vec::new()
    };
    let surface = lidar_ransac.then(|| match &q.lidar_surface {
        Some(s) => Surface { grid: grid::Grid::new(&s.points, gate), normals: Some(s.normals.as_slice()) },
        None => Surface { grid: grid::Grid::new(&query_keypoints, gate), normals: None },
    });
    let locals = q.rerank != Rerank::None;
    let scored: Vec<Result<Scored>> = engine.pools.rerank(|| {
        // All candidates at once: object storage fetches them concurrently.
        let ids: Vec<u64> = hits.iter().map(|h| h.place_id).collect();
        let places = engine.store.get_places(at, &ids, locals);
        hits.into_par_iter()
            .zip(places)
            .map(|(mut h, place)| {
                stop.check()?;
                let place = match place {
                    Ok(Some(place)) => place,
                    // A candidate deleted since the global stage simply drops out.
                    Ok(None) => return Ok(Scored::Gone),
                    // One unreadable record must not fail the query: it goes last, unscored.
                    Err(StoreError::Corrupt { key, reason, .. }) => {
                        tracing::error!(
                            map = at.name,
                            place = h.place_id,
                            key,
                            reason,
                            "corrupt local features skipped in re-ranking"
                        );
                        h.score = 0.0;
                        add_note(
                            &mut h,
                            format!("not re-ranked: its stored local features are unreadable ({key}: {reason})"),
                        );
                        return Ok(Scored::Unreadable(h));
                    }
                    Err(e) => return Err(e.into()),
                };
                if let Some(p) = &q.scan_context {
                    shift_distance(schema, q, p, &place, &mut h);
                }
                h.score = 0.0;
                match q.rerank {
                    Rerank::None => h.score = -h.global_distance,
                    Rerank::Superfeatures => score_superfeatures(schema, q, &sets, &place, &mut h),
                    Rerank::Ransac => score_ransac(schema, q, &sets, surface.as_ref(), &place, &mut h),
                }
                Ok(Scored::Hit(h))
            })
            .collect()
    });
    let (mut out, mut unreadable) = (Vec::with_capacity(scored.len()), Vec::new());
    for r in scored {
        match r? {
            Scored::Hit(h) => out.push(h),
            Scored::Unreadable(h) => unreadable.push(h),
            Scored::Gone => {}
        }
    }
    out.sort_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then(a.global_distance.total_cmp(&b.global_distance))
            .then(a.place_id.cmp(&b.place_id))
    });
    out.iter_mut().for_each(|h| h.is_match = h.score > q.tuning.threshold);
    out.extend(unreadable);
    Ok(out)
}

/// What re-ranking made of one candidate.
enum Scored {
    Hit(Hit),
    /// Its local features could not be read: kept, unscored, never a match.
    Unreadable(Hit),
    /// Deleted since the global stage.
    Gone,
}
