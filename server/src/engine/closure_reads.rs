//! The read side of loop closures: a page of closures by seq, and a trajectory's
//! alignment to the map frame (the graph rebuilt from the stored closures when this node
//! did not decide the latest change).

use super::closures::{pose_of, rebuild, Tracks};
use super::live::MapState;
use super::{Engine, Error, Result};
use crate::model::{Closure, ClosureConfig, ClosureState, Invalid};
use placedb_verify::alignment::{self, AlignState, Aligned};
use placedb_verify::decide;
use placedb_verify::pcm::Uncertain;
use placedb_verify::se3::Iso;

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
                    (Some(along), Some(pose)) => Some(alignment::Near { along, pose }),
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
            (false, Some(t), Some(a)) => Some(alignment::align(graph, decision, t, a, near)),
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
