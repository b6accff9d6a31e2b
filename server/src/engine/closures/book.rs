//! A map's closures in memory: every closure by id, the trajectories and tracks the
//! consistency check reads, and the last decision, rebuilt from the map's state.

use super::super::live::{LiveMap, MapState};
use crate::model::{Closure, ClosureConfig, ClosureState};
use crate::sync::Locked;
use placedb_verify::decide::{Decision, State};
use placedb_verify::loops::{Graph, Input, Traj};
use placedb_verify::pcm::{End, Oriented, Uncertain};
use placedb_verify::posegraph::Track;
use placedb_verify::se3::Iso;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::sync::Arc;

/// `live`'s closures. Lock order: after the map's writer lock, before its state.
pub(crate) fn closure_book(live: &LiveMap) -> std::sync::MutexGuard<'_, ClosureBook> {
    super::super::pool::assert_off_pool("a map's closures lock");
    live.feature::<ClosureBook>().locked()
}

/// A map's closures and, when current, the graph and decision they were decided with.
#[derive(Default)]
pub(crate) struct ClosureBook {
    pub closures: BTreeMap<u64, Closure>,
    /// Closure ids by the seq of their latest change.
    pub by_seq: BTreeMap<u64, u64>,
    /// `None`: stale (after a restart, a followed change or a failed stage).
    pub(crate) current: Option<(Graph, Decision, Trajs)>,
}

/// Trajectories numbered in the order closures first name them (so a rebuild numbers
/// them as the live graph did).
#[derive(Default, Clone)]
pub(crate) struct Trajs {
    pub(crate) ids: HashMap<(Arc<str>, Arc<str>), Traj>,
    pub(crate) names: Vec<(Arc<str>, Arc<str>)>,
}

impl Trajs {
    fn of(&mut self, robot: &Arc<str>, session: &Arc<str>) -> Traj {
        let key = (robot.clone(), session.clone());
        if let Some(&t) = self.ids.get(&key) {
            return t;
        }
        let t = self.names.len() as Traj;
        self.names.push(key.clone());
        self.ids.insert(key, t);
        t
    }
    pub(crate) fn find(&self, robot: &str, session: &str) -> Option<Traj> {
        self.ids.get(&(Arc::from(robot), Arc::from(session))).copied()
    }
}

impl ClosureBook {
    pub fn load(closures: Vec<Closure>) -> ClosureBook {
        let by_seq = closures.iter().map(|c| (c.seq, c.id)).collect();
        ClosureBook { closures: closures.into_iter().map(|c| (c.id, c)).collect(), by_seq, current: None }
    }

    /// Takes a closure as another node stored it.
    pub fn apply(&mut self, c: Closure) {
        if let Some(old) = self.closures.get(&c.id) {
            self.by_seq.remove(&old.seq);
        }
        self.by_seq.insert(c.seq, c.id);
        self.closures.insert(c.id, c);
        self.current = None;
    }
}

/// How far along its trajectory each place is (metres over its stored poses, by stamp).
#[derive(Default)]
pub(crate) struct Tracks(HashMap<(Arc<str>, Arc<str>), HashMap<u64, f64>>);

impl Tracks {
    pub(crate) fn along(&mut self, st: &MapState, id: u64) -> Option<f64> {
        let m = st.places.get(&id)?;
        let key = (m.robot_id.clone(), m.session_id.clone());
        let track = self.0.entry(key).or_insert_with(|| {
            let t = track(st, &m.robot_id, &m.session_id);
            t.ids.into_iter().zip(t.along).collect()
        });
        track.get(&id).copied()
    }
}

/// A trajectory's places with a pose, ordered by stamp (then id), and the distance along
/// it at each: what the closure check measures drift over.
pub(crate) fn track(st: &MapState, robot: &str, session: &str) -> Track {
    let mut ps: Vec<(i64, u64, Iso)> = st
        .by_robot
        .get(robot)
        .into_iter()
        .flatten()
        .filter_map(|pid| st.places.get(pid).map(|p| (pid, p)))
        .filter(|(_, p)| &*p.session_id == session)
        .filter_map(|(pid, p)| p.pose.as_ref().map(|pose| (p.stamp_ns, *pid, iso(pose))))
        .collect();
    ps.sort_by_key(|&(stamp, pid, _)| (stamp, pid));
    let mut t = Track::default();
    let mut along = 0.0;
    for (i, (_, pid, pose)) in ps.iter().enumerate() {
        if i > 0 {
            let prev = ps[i - 1].2.t;
            along += (0..3).map(|k| (pose.t[k] - prev[k]).powi(2)).sum::<f64>().sqrt();
        }
        t.ids.push(*pid);
        t.poses.push(*pose);
        t.along.push(along);
    }
    t
}

pub(crate) fn pose_of(st: &MapState, id: u64) -> Option<Iso> {
    st.places.get(&id)?.pose.as_ref().map(iso)
}

fn iso(p: &crate::model::Pose) -> Iso {
    Iso::from_pose([p.x, p.y, p.z], [p.qw, p.qx, p.qy, p.qz])
}

/// The graph's view of a closure, or why it cannot be checked.
pub(crate) fn input(
    st: &MapState,
    cfg: &ClosureConfig,
    trajs: &mut Trajs,
    tracks: &mut Tracks,
    c: &Closure,
) -> Option<Input> {
    let (f, t) = (st.places.get(&c.from_place)?, st.places.get(&c.to_place)?);
    let end = |tracks: &mut Tracks, id: u64, robot: &str| -> Option<End> {
        Some(End { pose: pose_of(st, id)?, along: tracks.along(st, id)?, drift: cfg.drift(robot) })
    };
    let (from, to) = (end(tracks, c.from_place, &f.robot_id)?, end(tracks, c.to_place, &t.robot_id)?);
    let z = Uncertain { t: Iso::from_matrix(&c.transform)?, cov: cfg.covariance(c) };
    Some(Input {
        id: c.id,
        from_traj: trajs.of(&f.robot_id, &f.session_id),
        to_traj: trajs.of(&t.robot_id, &t.session_id),
        from_place: c.from_place,
        to_place: c.to_place,
        from_stamp: f.stamp_ns,
        to_stamp: t.stamp_ns,
        c: Oriented { from, to, z },
        temporal: c.source == "localize",
    })
}

/// The graph of every live closure but those in `skip`, replayed in id order.
pub(crate) fn rebuild(st: &MapState, cfg: &ClosureConfig, book: &ClosureBook, skip: &BTreeSet<u64>) -> (Graph, Trajs) {
    let mut graph = Graph::new(cfg.graph());
    let (mut trajs, mut tracks) = (Trajs::default(), Tracks::default());
    for c in book.closures.values().filter(|c| !c.gone && !skip.contains(&c.id)) {
        if let Some(i) = input(st, cfg, &mut trajs, &mut tracks, c) {
            graph.add(i);
        }
    }
    (graph, trajs)
}

pub(crate) fn state_of(s: State) -> ClosureState {
    match s {
        State::Pending => ClosureState::Pending,
        State::Accepted => ClosureState::Accepted,
        State::Rejected => ClosureState::Rejected,
    }
}

/// A closure's new state and reason: what the decision says, except that one accepted
/// before and not now is REVOKED (until it is accepted again).
pub(crate) fn next_state(old: &Closure, d: &Decision) -> (ClosureState, String) {
    let Some((s, why)) = d.states.get(&old.id) else {
        return (old.state, old.reason.clone());
    };
    let s = state_of(*s);
    let was = matches!(old.state, ClosureState::Accepted | ClosureState::Revoked);
    if was && s != ClosureState::Accepted && old.state != ClosureState::Pending {
        let why = if old.state == ClosureState::Revoked { old.reason.clone() } else { format!("revoked: {why}") };
        return (ClosureState::Revoked, why);
    }
    (s, why.clone())
}
