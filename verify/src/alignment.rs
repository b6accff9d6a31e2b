//! Each trajectory's alignment to the map frame: a path of settled trajectory pairs
//! from the anchor (a spanning tree that prefers confirmed, larger pairs), their frames
//! composed with their covariances. Never a confident wrong answer: a trajectory only
//! an ambiguous pair reaches is AMBIGUOUS, not aligned.

use crate::decide::{Decision, PairState};
use crate::loops::average;
use crate::loops::{Graph, Traj};
use crate::pcm::{self, Uncertain};
use crate::posegraph::{self, Track};
use crate::se3::{self, Iso};
use std::collections::{BTreeMap, VecDeque};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AlignState {
    Unaligned,
    Aligned,
    Ambiguous,
}

#[derive(Clone, Debug)]
pub struct Aligned {
    pub state: AlignState,
    /// Trajectory frame → anchor frame.
    pub frames: Uncertain,
    /// The closures it rests on (every accepted closure of the pairs on its path).
    pub closures: Vec<u64>,
}

/// Where a `near` alignment is asked for: how far along the trajectory the place is
/// and its pose in the trajectory's frame.
#[derive(Clone, Copy, Debug)]
pub struct Near {
    pub along: f64,
    pub pose: Iso,
}

pub fn align(graph: &Graph, decision: &Decision, traj: Traj, anchor: Traj, near: Option<Near>) -> Aligned {
    let none = |state| Aligned { state, frames: Uncertain { t: Iso::IDENTITY, cov: [0.0; 36] }, closures: Vec::new() };
    if traj == anchor {
        return Aligned { state: AlignState::Aligned, ..none(AlignState::Aligned) };
    }
    let parent = tree(decision, anchor);
    if !parent.contains_key(&traj) {
        let ambiguous = decision
            .pairs
            .iter()
            .any(|(&(a, b), p)| (a == traj || b == traj) && a != b && p.state == PairState::Ambiguous);
        return none(if ambiguous { AlignState::Ambiguous } else { AlignState::Unaligned });
    }
    // Edges from the trajectory up to the anchor, then composed anchor-first.
    let mut edges = Vec::new();
    let mut at = traj;
    while at != anchor {
        let up = parent[&at];
        edges.push((at, up));
        at = up;
    }
    let mut factors = Vec::new();
    let mut closures = Vec::new();
    for (i, &(x, y)) in edges.iter().enumerate().rev() {
        let key = (x.min(y), x.max(y));
        let pair = &decision.pairs[&key];
        let h = pair.accepted().expect("tree edges are settled pairs");
        let g = &graph.groups[&key];
        closures.extend(h.members.iter().map(|&v| g.members[v].input.id));
        let frames = match (i, near) {
            // The edge that touches the trajectory, weighted towards the place asked about.
            (0, Some(n)) => {
                let local = average(g, &h.members, Some((x == key.1, n.along)));
                with_drift(local, g, &h.members, x == key.1, n, false)
            }
            // The trajectory's frame is where it starts (0 m along, the identity): the
            // drift from there to its closures is part of what is not known of it.
            (0, None) => {
                with_drift(h.frames, g, &h.members, x == key.1, Near { along: 0.0, pose: Iso::IDENTITY }, true)
            }
            _ => h.frames,
        };
        // `frames` maps the lower trajectory's frame to the higher's; the edge maps x → y.
        factors.push(if x == key.0 { frames } else { frames.inverse() });
    }
    closures.sort_unstable();
    Aligned { state: AlignState::Aligned, frames: pcm::chain(&factors), closures }
}

/// [`align`] near a place, by the pose graph of every settled pair linked to the anchor
/// ([`posegraph::solve`]) where every trajectory's track is given: it uses the closures on
/// both sides of the place and those that undo the anchor's own drift, which the weighted
/// average of [`align`] cannot. Falls back to that average where the solve cannot run.
pub fn align_near(
    graph: &Graph,
    decision: &Decision,
    traj: Traj,
    anchor: Traj,
    near: Near,
    place: u64,
    tracks: &BTreeMap<Traj, Track>,
) -> Aligned {
    let trajs: std::collections::BTreeSet<Traj> = graph.groups.keys().flat_map(|&(a, b)| [a, b]).collect();
    let init: BTreeMap<Traj, Iso> = trajs
        .iter()
        .filter_map(|&t| {
            let a = align(graph, decision, t, anchor, None);
            (a.state == AlignState::Aligned).then_some((t, a.frames.t))
        })
        .collect();
    if traj == anchor || !init.contains_key(&traj) {
        return align(graph, decision, traj, anchor, Some(near));
    }
    let pairs: Vec<((Traj, Traj), Vec<usize>)> = decision
        .pairs
        .iter()
        .filter(|(k, p)| {
            matches!(p.state, PairState::Settled { .. }) && init.contains_key(&k.0) && init.contains_key(&k.1)
        })
        .filter_map(|(&k, p)| p.accepted().map(|h| (k, h.members.clone())))
        .collect();
    match posegraph::solve(graph, &pairs, tracks, &init, anchor, traj, place) {
        Some(frames) => {
            let mut closures: Vec<u64> =
                pairs.iter().flat_map(|(k, set)| set.iter().map(|&v| graph.groups[k].members[v].input.id)).collect();
            closures.sort_unstable();
            Aligned { state: AlignState::Aligned, frames, closures }
        }
        None => align(graph, decision, traj, anchor, Some(near)),
    }
}

/// Adds the drift between the place asked about and the closures on its side (the
/// nearest one, or with `mean` their mean distance), moved into the alignment's tangent
/// through the place's pose.
fn with_drift(local: Uncertain, g: &crate::loops::Group, set: &[usize], hi: bool, n: Near, mean: bool) -> Uncertain {
    let (mut gap, mut total, mut drift) = (f64::INFINITY, 0.0, None);
    for &v in set {
        let e = if hi { g.members[v].c.to } else { g.members[v].c.from };
        total += (e.along - n.along).abs();
        if (e.along - n.along).abs() < gap {
            gap = (e.along - n.along).abs();
            drift = Some(e.drift);
        }
    }
    let Some(d) = drift else { return local };
    if mean {
        gap = total / set.len() as f64;
    }
    let moved = se3::sandwich(&n.pose.adjoint(), &d.over(gap));
    Uncertain { t: local.t, cov: se3::add(&local.cov, &moved) }
}

/// Parent pointers of a spanning tree of the settled pairs, rooted at the anchor:
/// Kruskal over pairs ordered confirmed first, then by size, then by key.
fn tree(decision: &Decision, anchor: Traj) -> BTreeMap<Traj, Traj> {
    let mut edges: Vec<((Traj, Traj), bool, usize)> = decision
        .pairs
        .iter()
        .filter(|(k, _)| k.0 != k.1)
        .filter_map(|(&k, p)| match (&p.state, p.accepted()) {
            (PairState::Settled { confirmed }, Some(h)) => Some((k, *confirmed, h.members.len())),
            _ => None,
        })
        .collect();
    edges.sort_by_key(|&(k, confirmed, n)| (std::cmp::Reverse(confirmed), std::cmp::Reverse(n), k));
    let mut root: BTreeMap<Traj, Traj> = BTreeMap::new();
    fn find(root: &mut BTreeMap<Traj, Traj>, x: Traj) -> Traj {
        let p = *root.entry(x).or_insert(x);
        if p == x {
            return x;
        }
        let r = find(root, p);
        root.insert(x, r);
        r
    }
    let mut adj: BTreeMap<Traj, Vec<Traj>> = BTreeMap::new();
    for ((a, b), _, _) in edges {
        let (ra, rb) = (find(&mut root, a), find(&mut root, b));
        if ra != rb {
            root.insert(ra, rb);
            adj.entry(a).or_default().push(b);
            adj.entry(b).or_default().push(a);
        }
    }
    let mut parent = BTreeMap::new();
    let mut queue = VecDeque::from([anchor]);
    parent.insert(anchor, anchor);
    while let Some(x) = queue.pop_front() {
        for &y in adj.get(&x).into_iter().flatten() {
            if let std::collections::btree_map::Entry::Vacant(e) = parent.entry(y) {
                e.insert(x);
                queue.push_back(y);
            }
        }
    }
    parent
}
