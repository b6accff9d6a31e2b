//! A pose graph over the accepted closures and the odometry between them, solved for one
//! place's pose in the anchor's frame: what `near_place` alignment answers. An average of
//! the nearby closures cannot undo the anchor's own drift nor use the closures on the far
//! side of the place; the pose graph does both, as a back end's full solve would.
//!
//! Nodes are the places closures touch (plus the anchor's first place, held fixed, and the
//! place asked about). Between consecutive nodes of a trajectory the odometry is one
//! factor whose covariance is the drift model chained over every stored step in between,
//! so dropping the intermediate places loses nothing to first order (the solve matches a
//! graph with every keyframe: `tools/closures`). Gauss-Newton on right perturbations,
//! with faer's sparse Cholesky for the normal equations.

use crate::loops::{Graph, Traj};
use crate::pcm::{Drift, Uncertain};
use crate::se3::{self, Cov, Iso};
use faer::prelude::Solve;
use faer::sparse::linalg::solvers::{Llt, SymbolicLlt};
use faer::sparse::{SparseColMat, Triplet};
use faer::{Mat, Side};
use std::collections::{BTreeMap, BTreeSet, HashMap};

/// One trajectory's stored places in order along it: ids, poses in its own frame,
/// distance along it (metres), and its drift model.
#[derive(Clone, Debug, Default)]
pub struct Track {
    pub ids: Vec<u64>,
    pub poses: Vec<Iso>,
    pub along: Vec<f64>,
    pub drift: Option<Drift>,
}

/// A factor `X_a⁻¹ X_b = m · Exp(ε)`, ε ~ N(0, cov).
struct Between {
    a: usize,
    b: usize,
    m: Iso,
    info: Cov,
}

/// How many Gauss-Newton steps at most, and when a step is small enough to stop.
const MAX_STEPS: usize = 12;
const TOLERANCE: f64 = 1e-6;
/// The most nodes one solve takes (it runs under the map's closure lock): past that the
/// caller falls back to the weighted average.
pub const MAX_NODES: usize = 4000;

/// The pose of `place` (on trajectory `traj`) in the anchor's frame, with its covariance
/// (right perturbation), given each trajectory's alignment to start from (`init`: every
/// trajectory linked to the anchor, the anchor itself included) and the closures of every
/// settled pair among them (`pairs`: member ids per pair, as the decision accepted them).
/// `None` when the place or a closure end is not on its track, the system is singular, or
/// it has more than [`MAX_NODES`] nodes.
pub fn solve(
    graph: &Graph,
    pairs: &[((Traj, Traj), Vec<usize>)],
    tracks: &BTreeMap<Traj, Track>,
    init: &BTreeMap<Traj, Iso>,
    anchor: Traj,
    traj: Traj,
    place: u64,
) -> Option<Uncertain> {
    let index: BTreeMap<Traj, HashMap<u64, usize>> =
        tracks.iter().map(|(&t, tr)| (t, tr.ids.iter().enumerate().map(|(i, &id)| (id, i)).collect())).collect();
    let at = |t: Traj, id: u64| index.get(&t)?.get(&id).copied();
    // The nodes: (trajectory, index along its track).
    let mut nodes: BTreeSet<(Traj, usize)> = BTreeSet::new();
    let mut closures = Vec::new();
    for (key, members) in pairs {
        let g = graph.groups.get(key)?;
        for &v in members {
            let m = &g.members[v];
            let (from, to) = m.places();
            let (a, b) = ((key.1, at(key.1, to)?), (key.0, at(key.0, from)?));
            nodes.extend([a, b]);
            closures.push((a, b, m.c.z));
        }
    }
    let target = (traj, at(traj, place)?);
    nodes.insert(target);
    nodes.insert((anchor, 0));
    if nodes.len() > MAX_NODES {
        return None;
    }
    let fixed = (anchor, 0);
    // Variables: every node but the fixed one, numbered in order.
    let vars: BTreeMap<(Traj, usize), usize> =
        nodes.iter().filter(|&&n| n != fixed).enumerate().map(|(k, &n)| (n, k)).collect();
    const FIXED: usize = usize::MAX;
    let var = |n: &(Traj, usize)| vars.get(n).copied().unwrap_or(FIXED);
    let mut x: Vec<Iso> =
        vars.keys().map(|&(t, i)| Some(init.get(&t)?.compose(&tracks[&t].poses[i]))).collect::<Option<_>>()?;
    let anchor_pose = tracks.get(&anchor)?.poses.first().copied()?;

    let mut factors = Vec::new();
    let mut by_traj: BTreeMap<Traj, Vec<usize>> = BTreeMap::new();
    nodes.iter().for_each(|&(t, i)| by_traj.entry(t).or_default().push(i));
    for (t, idx) in &by_traj {
        let tr = &tracks[t];
        let drift = tr.drift?;
        for w in idx.windows(2) {
            let (i, j) = (w[0], w[1]);
            let cov = chained(tr, drift, i, j);
            let info = se3::inverse_spd(&cov)?;
            factors.push(Between { a: var(&(*t, i)), b: var(&(*t, j)), m: tr.poses[i].between(&tr.poses[j]), info });
        }
    }
    for (to, from, z) in closures {
        let (a, b) = (var(&to), var(&from));
        if a != b {
            factors.push(Between { a, b, m: z.t, info: se3::inverse_spd(&z.cov)? });
        }
    }

    let n = vars.len();
    let pose = |x: &[Iso], v: usize| if v == FIXED { anchor_pose } else { x[v] };
    let mut llt = None;
    // The pattern is the same at every step: its symbolic factorisation is made once.
    let mut symbolic: Option<SymbolicLlt<usize>> = None;
    for _ in 0..MAX_STEPS {
        let (h, g) = normal_equations(&factors, &x, &pose, n);
        let matrix = sparse(&h, n)?;
        if symbolic.is_none() {
            symbolic = Some(SymbolicLlt::try_new(matrix.symbolic(), Side::Lower).ok()?);
        }
        let chol = Llt::try_new_with_symbolic(symbolic.clone()?, matrix.as_ref(), Side::Lower).ok()?;
        let rhs = Mat::from_fn(6 * n, 1, |r, _| -g[r]);
        let step = chol.solve(&rhs);
        let mut largest: f64 = 0.0;
        for (v, xv) in x.iter_mut().enumerate() {
            let d: [f64; 6] = std::array::from_fn(|k| step[(6 * v + k, 0)]);
            largest = d.iter().fold(largest, |m, s| m.max(s.abs()));
            *xv = xv.compose(&se3::exp(&d));
        }
        if !largest.is_finite() {
            return None;
        }
        llt = Some(chol);
        if largest < TOLERANCE {
            break;
        }
    }
    let chol = llt?;
    let v = var(&target);
    if v == FIXED {
        return Some(Uncertain { t: Iso::IDENTITY, cov: [0.0; 36] });
    }
    let unit = Mat::from_fn(6 * n, 6, |r, c| if r == 6 * v + c { 1.0 } else { 0.0 });
    let inv = chol.solve(&unit);
    let marginal: Cov = std::array::from_fn(|k| inv[(6 * v + k / 6, k % 6)]);
    // X = T · P, so T = X · P⁻¹ and X · Exp(δ) · P⁻¹ = T · Exp(Ad(P) δ).
    let p = tracks[&traj].poses[target.1];
    Some(Uncertain { t: x[v].compose(&p.inverse()), cov: se3::sandwich(&p.adjoint(), &marginal) })
}

/// The drift model's covariance from place `i` to place `j` of a track, as a right
/// perturbation at `j`: each step's own drift plus the earlier steps' moved across it.
fn chained(tr: &Track, drift: Drift, i: usize, j: usize) -> Cov {
    let mut cov = [0.0; 36];
    for k in i + 1..=j {
        let step = tr.poses[k - 1].between(&tr.poses[k]);
        cov = se3::add(&se3::sandwich(&step.inverse().adjoint(), &cov), &drift.over(tr.along[k] - tr.along[k - 1]));
    }
    cov
}

/// `H` as 6×6 blocks (lower triangle, block row ≥ block column) and `g`, linearised at `x`.
fn normal_equations(
    factors: &[Between],
    x: &[Iso],
    pose: &dyn Fn(&[Iso], usize) -> Iso,
    n: usize,
) -> (BTreeMap<(usize, usize), Cov>, Vec<f64>) {
    let mut h: BTreeMap<(usize, usize), Cov> = (0..n).map(|v| ((v, v), [0.0; 36])).collect();
    let mut g = vec![0.0; 6 * n];
    for f in factors {
        let (xa, xb) = (pose(x, f.a), pose(x, f.b));
        let e = f.m.between(&xa.between(&xb));
        let r = se3::log(&e);
        // In this chart a right perturbation of `e` moves its translation through `e`'s rotation.
        let mut jb = [0.0; 36];
        for i in 0..3 {
            jb[i * 7] = 1.0;
            for k in 0..3 {
                jb[(i + 3) * 6 + k + 3] = e.r[i * 3 + k];
            }
        }
        let ja = se3::scale(&mul(&jb, &xb.between(&xa).adjoint()), -1.0);
        let terms = [(f.a, ja), (f.b, jb)];
        for &(u, ju) in &terms {
            if u == usize::MAX {
                continue;
            }
            let jt_info = mul(&transpose(&ju), &f.info);
            let gr = mulv6(&jt_info, &r);
            (0..6).for_each(|k| g[6 * u + k] += gr[k]);
            for &(w, jw) in &terms {
                if w == usize::MAX || w > u {
                    continue;
                }
                let block = mul(&jt_info, &jw);
                let slot = h.entry((u, w)).or_insert([0.0; 36]);
                *slot = se3::add(slot, &block);
            }
        }
    }
    (h, g)
}

fn sparse(h: &BTreeMap<(usize, usize), Cov>, n: usize) -> Option<SparseColMat<usize, f64>> {
    let mut entries = Vec::with_capacity(h.len() * 36);
    for (&(u, w), b) in h {
        for i in 0..6 {
            for j in 0..6 {
                let (row, col) = (6 * u + i, 6 * w + j);
                if row >= col {
                    entries.push(Triplet::new(row, col, b[i * 6 + j]));
                }
            }
        }
    }
    SparseColMat::try_new_from_triplets(6 * n, 6 * n, &entries).ok()
}

fn mul(a: &Cov, b: &Cov) -> Cov {
    std::array::from_fn(|k| (0..6).map(|m| a[(k / 6) * 6 + m] * b[m * 6 + k % 6]).sum())
}

fn transpose(a: &Cov) -> Cov {
    std::array::from_fn(|k| a[(k % 6) * 6 + k / 6])
}

fn mulv6(a: &Cov, v: &[f64; 6]) -> [f64; 6] {
    std::array::from_fn(|i| (0..6).map(|k| a[i * 6 + k] * v[k]).sum())
}

#[cfg(test)]
mod tests;
