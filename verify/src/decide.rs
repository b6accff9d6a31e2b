//! From the closure graph to decisions: each trajectory pair's candidate sets (its
//! largest consistent set and the largest disjoint one), what each says of the pair's
//! frames, the cycle check across trajectory triples (the frames must compose to the
//! identity around every triangle), and each closure's state with its reason.

use crate::loops::{average, Graph, Group, Member, Traj};
use crate::pcm::{self, Uncertain};
use crate::se3::{self, Iso};
use std::collections::BTreeMap;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum State {
    Pending,
    Accepted,
    Rejected,
}

/// A candidate set of one pair and the frames it implies (lower trajectory's frame →
/// higher's), with a covariance that reflects the members' spread.
#[derive(Clone, Debug)]
pub struct Hypothesis {
    pub members: Vec<usize>,
    pub frames: Uncertain,
}

#[derive(Clone, Debug, PartialEq)]
pub enum PairState {
    /// `chosen` holds; confirmed by a triangle or unopposed.
    Settled { confirmed: bool },
    /// Two disjoint consistent sets and nothing to choose between them.
    Ambiguous,
    /// Too few consistent closures, or every candidate contradicted by the other robots.
    Open(String),
}

#[derive(Clone, Debug)]
pub struct Pair {
    pub state: PairState,
    pub hypotheses: Vec<Hypothesis>,
    /// Index into `hypotheses` when settled.
    pub chosen: Option<usize>,
}

impl Pair {
    pub fn accepted(&self) -> Option<&Hypothesis> {
        self.chosen.map(|i| &self.hypotheses[i])
    }
}

/// Every pair's outcome and every closure's state.
#[derive(Clone, Debug, Default)]
pub struct Decision {
    pub pairs: BTreeMap<(Traj, Traj), Pair>,
    pub states: BTreeMap<u64, (State, String)>,
}

/// The triangle test's quantile: looser than the pairwise one, since a pair's frames
/// are an average over a trajectory that bends with its drift.
const CYCLE_CONFIDENCE: f64 = 0.999;

pub fn decide(graph: &Graph) -> Decision {
    let cfg = &graph.cfg;
    let mut pairs = BTreeMap::new();
    for (&key, g) in &graph.groups {
        let mut hyps = Vec::new();
        for (k, set) in [&g.best, &g.second].into_iter().enumerate() {
            if set.len() >= cfg.min_group.max(1) && key.0 != key.1 {
                let frames = g.frames[k].unwrap_or_else(|| average(g, set, None));
                hyps.push(Hypothesis { members: set.clone(), frames });
            } else if set.len() >= cfg.min_group.max(1) && hyps.is_empty() {
                // A trajectory with itself has no frames to agree on: its largest set alone.
                hyps.push(Hypothesis { members: set.clone(), frames: Uncertain { t: Iso::IDENTITY, cov: [0.0; 36] } });
            }
        }
        pairs.insert(key, Pair { state: PairState::Open(String::new()), hypotheses: hyps, chosen: None });
    }
    let support = triangle_support(&pairs, graph.scale);
    for (key, pair) in pairs.iter_mut() {
        let g = &graph.groups[key];
        let (sup, contradicted) = support.get(key).cloned().unwrap_or_default();
        settle(pair, g, &sup, &contradicted, cfg.ambiguity_ratio, key.0 == key.1, cfg.min_group);
    }
    let mut states = BTreeMap::new();
    for (key, g) in &graph.groups {
        states_of(g, &pairs[key], cfg.temporal_k, &mut states);
    }
    Decision { pairs, states }
}

/// Per pair: each hypothesis' triangle support (the closures of the third pairs that
/// agree with it), and the triangles in which it agrees with nothing.
type Support = BTreeMap<(Traj, Traj), (Vec<usize>, Vec<Vec<Traj>>)>;

fn triangle_support(pairs: &BTreeMap<(Traj, Traj), Pair>, scale: f64) -> Support {
    let trajs: std::collections::BTreeSet<Traj> = pairs.keys().flat_map(|&(a, b)| [a, b]).collect();
    let threshold = pcm::chi2_6(CYCLE_CONFIDENCE) * scale.max(1.0);
    let mut out: Support = BTreeMap::new();
    for (&(a, b), pair) in pairs.iter().filter(|(k, _)| k.0 != k.1) {
        let mut sup = vec![0; pair.hypotheses.len()];
        let mut against = vec![Vec::new(); pair.hypotheses.len()];
        for &c in trajs.iter().filter(|&&c| c != a && c != b) {
            let (Some(ac), Some(bc)) = (pairs.get(&(a.min(c), a.max(c))), pairs.get(&(b.min(c), b.max(c)))) else {
                continue;
            };
            if ac.hypotheses.is_empty() || bc.hypotheses.is_empty() {
                continue;
            }
            for (i, h) in pair.hypotheses.iter().enumerate() {
                let mut best = None;
                for h1 in &ac.hypotheses {
                    for h2 in &bc.hypotheses {
                        // a → b → c → a.
                        let (ab, bc_f, ca) = (h.frames, oriented(h2, b, c), oriented(h1, c, a));
                        let e = pcm::chain(&[ca, bc_f, ab]);
                        let d = se3::mahalanobis2(&se3::log(&e.t), &e.cov).unwrap_or(f64::INFINITY);
                        if d < threshold {
                            let s = h1.members.len().min(h2.members.len());
                            best = Some(best.map_or(s, |b: usize| b.max(s)));
                        }
                    }
                }
                match best {
                    Some(s) => sup[i] += s,
                    None => against[i].push(c),
                }
            }
        }
        out.insert((a, b), (sup, against));
    }
    out
}

/// A hypothesis' frames from trajectory `x` to `y`, whichever way its pair is keyed.
fn oriented(h: &Hypothesis, x: Traj, y: Traj) -> Uncertain {
    if x < y {
        h.frames
    } else {
        h.frames.inverse()
    }
}

fn settle(pair: &mut Pair, g: &Group, sup: &[usize], against: &[Vec<Traj>], ratio: f64, own: bool, min_group: usize) {
    let hyps = &pair.hypotheses;
    if hyps.is_empty() {
        pair.state = PairState::Open(format!(
            "{} mutually consistent closure(s) between these trajectories; {min_group} are needed",
            g.best.len()
        ));
        return;
    }
    if own {
        pair.chosen = Some(0);
        pair.state = PairState::Settled { confirmed: false };
        return;
    }
    // A candidate other robots confirm wins, the best-confirmed first, then the larger.
    let confirmed = (0..hyps.len()).filter(|&i| sup.get(i).is_some_and(|&s| s > 0));
    if let Some(i) = confirmed.max_by_key(|&i| (sup[i], hyps[i].members.len(), std::cmp::Reverse(i))) {
        pair.chosen = Some(i);
        pair.state = PairState::Settled { confirmed: true };
        return;
    }
    let opposed = |i: usize| against.get(i).is_some_and(|a| !a.is_empty());
    if hyps.len() > 1 && hyps[1].members.len() as f64 >= ratio * hyps[0].members.len() as f64 {
        pair.state = PairState::Ambiguous;
        return;
    }
    if opposed(0) {
        pair.state = PairState::Open(format!(
            "the consistent set of {} disagrees with the other robots' alignments (cycle through trajectory {})",
            hyps[0].members.len(),
            against[0][0]
        ));
        return;
    }
    pair.chosen = Some(0);
    pair.state = PairState::Settled { confirmed: false };
}

fn states_of(g: &Group, pair: &Pair, temporal_k: usize, out: &mut BTreeMap<u64, (State, String)>) {
    let chosen = pair.accepted().map(|h| h.members.as_slice()).unwrap_or(&[]);
    let mut is_chosen = crate::clique::Bits::with_len(g.members.len());
    chosen.iter().for_each(|&v| is_chosen.set(v));
    for v in g.alive.iter() {
        let m = &g.members[v];
        let state = if is_chosen.has(v) {
            let later = if m.input.temporal { later_support(g, chosen, m) } else { temporal_k };
            if later < temporal_k {
                (
                    State::Pending,
                    format!("waiting for {temporal_k} later keyframes with consistent closures (has {later})"),
                )
            } else {
                (State::Accepted, format!("consistent with {} closures of this trajectory pair", chosen.len() - 1))
            }
        } else {
            match &pair.state {
                PairState::Settled { .. } => {
                    (State::Rejected, format!("inconsistent with the {} accepted closures of this trajectory pair", chosen.len()))
                }
                PairState::Ambiguous => (
                    State::Pending,
                    format!(
                        "ambiguous: two disjoint consistent sets ({} and {} closures) and no third robot to tell them apart",
                        pair.hypotheses[0].members.len(),
                        pair.hypotheses[1].members.len()
                    ),
                ),
                PairState::Open(why) => (State::Pending, why.clone()),
            }
        };
        out.insert(m.input.id, state);
    }
}

/// Distinct later keyframes of the same trajectory among the chosen set.
fn later_support(g: &Group, chosen: &[usize], m: &Member) -> usize {
    let (place, stamp) = m.keyframe();
    let mut seen: Vec<u64> = chosen
        .iter()
        .map(|&u| &g.members[u])
        .filter(|o| o.input.from_traj == m.input.from_traj && o.keyframe().1 > stamp && o.keyframe().0 != place)
        .map(|o| o.keyframe().0)
        .collect();
    seen.sort_unstable();
    seen.dedup();
    seen.len()
}

#[cfg(test)]
mod tests;
