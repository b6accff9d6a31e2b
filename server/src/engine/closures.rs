//! Loop closures in the engine: each map's closures with their states (`ClosureBook`,
//! in the map's feature slots), the write path that adds closures and re-decides every
//! state under the map's writer lock, and the reads (a page of closures by seq, and a
//! trajectory's alignment to the map frame, the graph rebuilt from the stored closures
//! when this node did not decide the latest change).
//!
//! **Who decides:** the node that writes. It holds the writer lock, so on a shared store
//! its stage meets `Conflict` unless it has applied the whole log (then it catches up
//! and decides again); the states it decides are stored with the closures and carried
//! by their log entries, and every other node applies them as they are. The graph a
//! node decides with is rebuilt from the stored closures in id order whenever it did
//! not decide the latest change itself, and the graph is a function of that order, so
//! any node deciding next decides the same.

use super::live::{LiveMap, MapState};
use super::txn::{Changes, WriteTxn};
use super::{Engine, Error, Result, Stop};
use crate::model::{
    Closure, ClosureConfig, ClosureState, EventKind, Invalid, Query, QueryResult, MAX_CLOSURES_PER_CALL,
};
use crate::store::Event;
use placedb_verify::alignment::{self, AlignState, Aligned};
use placedb_verify::decide::{self, Decision};
use placedb_verify::loops::Traj;
use placedb_verify::pcm::Uncertain;
use placedb_verify::posegraph::Track;
use placedb_verify::se3::Iso;
use std::collections::BTreeSet;
use std::sync::Arc;

mod book;
pub(super) use book::*;

impl Engine {
    /// Adds closures and returns them with their states. `owner`: a robot's token, which
    /// may add closures only from its own places.
    pub fn add_closures(&self, map: &str, closures: Vec<Closure>, owner: Option<&str>) -> Result<Vec<Closure>> {
        if closures.len() > MAX_CLOSURES_PER_CALL {
            return Err(Invalid::new(
                "closures",
                format!("at most {MAX_CLOSURES_PER_CALL} per call (got {})", closures.len()),
            )
            .into());
        }
        for (i, c) in closures.iter().enumerate() {
            c.validate(&format!("closures[{i}]"))?;
        }
        let live = self.map(map)?;
        self.retrying(&live, || self.add_closures_once(&live, &closures, owner))
    }

    fn add_closures_once(&self, live: &Arc<LiveMap>, new: &[Closure], owner: Option<&str>) -> Result<Vec<Closure>> {
        let mut txn = WriteTxn::begin(live)?;
        let cfg = live.schema.closure_config();
        let mut book = closure_book(live);
        let st = live.read();
        for (i, c) in new.iter().enumerate() {
            for (field, id) in [("from_place", c.from_place), ("to_place", c.to_place)] {
                let Some(m) = st.places.get(&id) else {
                    return Err(Error::NotFound(format!(
                        "closures[{i}].{field}: place {id} is not in map {:?}",
                        live.name
                    )));
                };
                if m.pose.is_none() {
                    return Err(Invalid::new(
                        format!("closures[{i}].{field}"),
                        format!("place {id} has no pose; a closure needs both places' poses"),
                    )
                    .into());
                }
                if field == "from_place" && owner.is_some_and(|o| *m.robot_id != *o) {
                    return Err(Error::PermissionDenied(format!(
                        "closures[{i}].from_place: place {id} belongs to robot {:?}; a robot adds closures from its own places only",
                        m.robot_id
                    )));
                }
            }
        }
        let (mut graph, _, mut trajs) = match book.current.take() {
            Some(c) => c,
            None => {
                let (g, t) = rebuild(&st, &cfg, &book, &BTreeSet::new());
                (g, Decision::default(), t)
            }
        };
        let mut tracks = Tracks::default();
        let mut added = Vec::with_capacity(new.len());
        for c in new {
            let seq = txn.next_seq();
            let c =
                Closure { id: seq, seq, state: ClosureState::Pending, reason: String::new(), gone: false, ..c.clone() };
            if let Some(i) = input(&st, &cfg, &mut trajs, &mut tracks, &c) {
                graph.add(i);
            }
            added.push(c);
        }
        graph.refresh();
        let decision = decide::decide(&graph);
        let mut changed: Vec<Closure> = Vec::new();
        for c in book.closures.values().filter(|c| !c.gone) {
            let (s, why) = next_state(c, &decision);
            if s != c.state || why != c.reason {
                changed.push(Closure { state: s, reason: why, seq: txn.next_seq(), ..c.clone() });
            }
        }
        for c in added.iter_mut() {
            let (s, why) = next_state(c, &decision);
            (c.state, c.reason) = (s, why);
        }
        let robot_of = |id: u64| st.places.get(&id).map_or(String::new(), |m| m.robot_id.to_string());
        let all: Vec<Closure> = added.iter().chain(&changed).cloned().collect();
        txn.events = closure_events(&all, &robot_of, txn.time_ns);
        drop(st);
        // Not held across the store call: the writer lock keeps every other change of
        // the book out (writers and the follower take it first), so readers only wait
        // for the check, not for the stage.
        drop(book);
        txn.stage(self, Changes { closures: &all, ..Default::default() })?;
        let mut book = closure_book(live);
        // `apply` marks the graph stale; it is current again at once, with these in it.
        all.iter().for_each(|c| book.apply(c.clone()));
        book.current = Some((graph, decision, trajs));
        drop(book);
        live.write().last_seq = txn.seq;
        let (events, seq) = txn.release();
        self.finish_write(live, seq, events)?;
        Ok(added)
    }

    /// Durable, visible, published: the tail closure writes and deletes share.
    pub(super) fn finish_write(&self, live: &Arc<LiveMap>, seq: u64, events: Vec<Event>) -> Result<()> {
        self.store.sync().map_err(Error::outcome_unknown)?;
        {
            let mut st = live.write();
            let upto = seq.max(st.applied_seq);
            st.raise_durable(upto);
        }
        live.note_applied();
        events.into_iter().for_each(|e| drop(live.events.send(e)));
        self.trim_if_over(live);
        Ok(())
    }

    /// The closures that deleting `ids` revokes, and every state that changes with them,
    /// as events after `seq` (called under the writer lock, before the delete is staged).
    pub(super) fn revoke_for(&self, txn: &mut WriteTxn<'_>, ids: &[u64]) -> Vec<Closure> {
        let live = txn.live;
        let mut book = closure_book(live);
        let gone: BTreeSet<u64> = ids.iter().copied().collect();
        let hit: BTreeSet<u64> = book
            .closures
            .values()
            .filter(|c| !c.gone && (gone.contains(&c.from_place) || gone.contains(&c.to_place)))
            .map(|c| c.id)
            .collect();
        if hit.is_empty() {
            return Vec::new();
        }
        let cfg = live.schema.closure_config();
        let st = live.read();
        let robot_of = |id: u64| st.places.get(&id).map_or(String::new(), |m| m.robot_id.to_string());
        let mut out = Vec::new();
        for id in &hit {
            let seq = txn.next_seq();
            let c = &book.closures[id];
            out.push(Closure {
                state: ClosureState::Revoked,
                reason: "revoked: one of its places was deleted".into(),
                gone: true,
                seq,
                ..c.clone()
            });
        }
        // The others, decided again without them (from a graph rebuilt on what remains).
        let (mut graph, _) = rebuild(&st, &cfg, &book, &hit);
        graph.refresh();
        let decision = decide::decide(&graph);
        for c in book.closures.values().filter(|c| !c.gone && !hit.contains(&c.id)) {
            let (s, why) = next_state(c, &decision);
            if s != c.state || why != c.reason {
                out.push(Closure { state: s, reason: why, seq: txn.next_seq(), ..c.clone() });
            }
        }
        txn.events.extend(closure_events(&out, &robot_of, txn.time_ns));
        drop(st);
        // Stale: the places go only once the delete is staged; the next write rebuilds.
        book.current = None;
        out
    }

    /// Applies the closures [`Engine::revoke_for`] staged.
    pub(super) fn revoked(&self, live: &LiveMap, closures: &[Closure]) {
        let mut book = closure_book(live);
        closures.iter().for_each(|c| book.apply(c.clone()));
    }
}

impl Engine {
    /// Whether Localize records closures on this map by default (its schema sets them).
    pub fn map_records_closures(&self, map: &str) -> bool {
        self.map(map).is_ok_and(|live| live.schema.closures.is_some())
    }

    /// A Query as both faces serve it. One that asks to record closures without naming
    /// its place is refused before anything runs; with `record_closures`, its verified
    /// hits become closures from `from_place` (a robot's token: only from its own places).
    pub fn query_recording(&self, map: &str, q: Query, stop: Stop, owner: Option<&str>) -> Result<QueryResult> {
        q.check_recording()?;
        let (record, from) = (q.record_closures, q.from_place);
        let result = self.query_until(map, q, stop)?;
        if record {
            self.record_hits(map, from, &result.hits, "query", owner)?;
        }
        Ok(result)
    }

    /// Verified hits with a rigid transform become closures from `from_place` (the
    /// place the query describes); `source` "localize" makes them wait for later keyframes.
    pub fn record_hits(
        &self,
        map: &str,
        from_place: u64,
        hits: &[crate::model::Hit],
        source: &str,
        owner: Option<&str>,
    ) -> Result<Vec<Closure>> {
        let closures: Vec<Closure> = hits
            .iter()
            .filter(|h| h.is_match && h.place_id != from_place)
            .filter_map(|h| {
                let t = h.rigid_transform?;
                Some(Closure {
                    from_place,
                    to_place: h.place_id,
                    transform: t.to_vec(),
                    inliers: h.inliers_lidar,
                    source: source.into(),
                    ..Closure::default()
                })
            })
            .collect();
        if closures.is_empty() {
            return Ok(Vec::new());
        }
        self.add_closures(map, closures, owner)
    }
}

fn closure_events(cs: &[Closure], robot_of: &dyn Fn(u64) -> String, time_ns: i64) -> Vec<Event> {
    cs.iter()
        .map(|c| Event {
            seq: c.seq,
            kind: EventKind::Closure,
            place_id: c.id,
            robot_id: robot_of(c.from_place),
            time_ns,
            closure: Some(Box::new(c.clone())),
        })
        .collect()
}

// ---- reads ----

impl Engine {
    /// One page of closures by seq, filtered.
    pub fn list_closures(
        &self,
        map: &str,
        robot: &str,
        state: Option<ClosureState>,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<Closure>> {
        let live = self.map(map)?;
        let limit = if limit == 0 { 1000 } else { limit.min(1000) };
        let book = super::closures::closure_book(&live);
        let st = live.read();
        let robot_ok = |c: &Closure| {
            robot.is_empty()
                || [c.from_place, c.to_place].iter().any(|p| st.places.get(p).is_some_and(|m| &*m.robot_id == robot))
        };
        Ok(book
            .by_seq
            .range(after_seq.saturating_add(1)..)
            .map(|(_, id)| &book.closures[id])
            .filter(|c| state.is_none_or(|s| c.state == s) && robot_ok(c))
            .take(limit)
            .cloned()
            .collect())
    }

    /// A trajectory's alignment to the map frame.
    pub fn alignment(&self, map: &str, robot: &str, session: &str, near_place: u64) -> Result<crate::model::Alignment> {
        let live = self.map(map)?;
        let cfg = live.schema.closure_config();
        let mut book = super::closures::closure_book(&live);
        let st = live.read();
        let session = match session {
            "" => first_session(&st, robot)
                .ok_or_else(|| Error::NotFound(format!("robot {robot:?} has no places in map {map:?}")))?,
            s => s.to_string(),
        };
        let (anchor_robot, anchor_session) = anchor(&st, &cfg).unwrap_or_default();
        if book.current.is_none() {
            let (mut graph, trajs) = rebuild(&st, &cfg, &book, &Default::default());
            graph.refresh();
            let decision = decide::decide(&graph);
            book.current = Some((graph, decision, trajs));
        }
        let (graph, decision, trajs) = book.current.as_ref().expect("just built");
        let near = match near_place {
            0 => None,
            id => {
                let m = st
                    .places
                    .get(&id)
                    .ok_or_else(|| Error::NotFound(format!("near_place: place {id} is not in map {map:?}")))?;
                if *m.robot_id != *robot || *m.session_id != *session {
                    return Err(Invalid::new(
                        "near_place",
                        format!("place {id} is not on robot {robot:?}'s session {session:?}"),
                    )
                    .into());
                }
                let mut tracks = Tracks::default();
                let along = tracks.along(&st, id);
                match (along, pose_of(&st, id)) {
                    (Some(along), Some(pose)) => Some((id, alignment::Near { along, pose })),
                    _ => return Err(Invalid::new("near_place", format!("place {id} has no pose")).into()),
                }
            }
        };
        let same = robot == anchor_robot && session == anchor_session;
        let found = match (same, trajs.find(robot, &session), trajs.find(&anchor_robot, &anchor_session)) {
            (true, _, _) => Some(Aligned {
                state: AlignState::Aligned,
                frames: Uncertain { t: Iso::IDENTITY, cov: [0.0; 36] },
                closures: Vec::new(),
            }),
            (false, Some(t), Some(a)) => Some(match near {
                None => alignment::align(graph, decision, t, a, None),
                Some((id, n)) => {
                    // Every trajectory's track, for the pose graph around the place.
                    let tracks = (trajs.names.iter().enumerate())
                        .map(|(k, (robot, session))| {
                            let track = Track { drift: Some(cfg.drift(robot)), ..track(&st, robot, session) };
                            (k as Traj, track)
                        })
                        .collect();
                    alignment::align_near(graph, decision, t, a, n, id, &tracks)
                }
            }),
            _ => None,
        };
        let seq = found
            .as_ref()
            .map_or(0, |f| f.closures.iter().filter_map(|id| book.closures.get(id)).map(|c| c.seq).max().unwrap_or(0));
        Ok(crate::model::Alignment::from_aligned(robot, &session, &anchor_robot, &anchor_session, found, seq))
    }
}

/// The robot's session of its earliest place.
fn first_session(st: &MapState, robot: &str) -> Option<String> {
    st.by_robot
        .get(robot)?
        .iter()
        .filter_map(|id| st.places.get(id).map(|m| (m.seq, m.session_id.to_string())))
        .min()
        .map(|(_, s)| s)
}

/// The map frame's trajectory: the configured anchor, or that of the map's first place.
fn anchor(st: &MapState, cfg: &ClosureConfig) -> Option<(String, String)> {
    if !cfg.anchor_robot_id.is_empty() {
        let session = match cfg.anchor_session_id.as_str() {
            "" => first_session(st, &cfg.anchor_robot_id).unwrap_or_default(),
            s => s.to_string(),
        };
        return Some((cfg.anchor_robot_id.clone(), session));
    }
    let (_, id) = st.by_seq.first_key_value()?;
    let m = st.places.get(id)?;
    Some((m.robot_id.to_string(), m.session_id.to_string()))
}

#[cfg(test)]
mod tests;
