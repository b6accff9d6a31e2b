//! One write to a map, the one way every write path takes it: the map's writer lock, the
//! map checked live, its changes numbered from the map's last seq, one `Commit` staged;
//! then, with the writer lock released, the sync and the publish (`Engine::publish_staged`
//! for places, `Engine::finish_write` for deletes and closures). Adds, deletes, features
//! stored again and closures all go through it.

use super::clock::now_ns;
use super::live::LiveMap;
use super::{Engine, Error, Result};
use crate::model::{Closure, EventKind, Place};
use crate::store::{BatchKey, Commit, Event};
use std::sync::{Arc, MutexGuard};

pub(super) struct WriteTxn<'a> {
    pub live: &'a Arc<LiveMap>,
    writer: MutexGuard<'a, ()>,
    /// The map's id counter as the write found it (a write that assigns ids raises it).
    pub next_id: u64,
    /// The last seq numbered so far: the map's, then each change's.
    pub seq: u64,
    /// The write's one timestamp, on every event.
    pub time_ns: i64,
    pub events: Vec<Event>,
}

/// What a commit changes besides its events.
#[derive(Default)]
pub(super) struct Changes<'c> {
    pub adds: &'c [Place],
    pub deletes: &'c [u64],
    pub batches: &'c [BatchKey],
    pub closures: &'c [Closure],
}

impl<'a> WriteTxn<'a> {
    /// Takes the map's writer lock; `NoMap` when the map was deleted meanwhile.
    pub fn begin(live: &'a Arc<LiveMap>) -> Result<Self> {
        let writer = live.lock_writer();
        Self::under(live, writer)
    }

    /// Begins under a writer lock the caller has taken already (it chose what to change
    /// under it).
    pub fn under(live: &'a Arc<LiveMap>, writer: MutexGuard<'a, ()>) -> Result<Self> {
        let (next_id, seq) = {
            let st = live.read();
            if st.deleted {
                return Err(Error::NoMap { map: live.name.clone() });
            }
            (st.next_id, st.last_seq)
        };
        Ok(WriteTxn { live, writer, next_id, seq, time_ns: now_ns(), events: Vec::new() })
    }

    /// The next seq, for a change that is not an event of its own (a closure's state).
    pub fn next_seq(&mut self) -> u64 {
        self.seq += 1;
        self.seq
    }

    /// Numbers the next change and logs it; its seq.
    pub fn event(&mut self, kind: EventKind, place_id: u64, robot_id: String) -> u64 {
        let seq = self.next_seq();
        self.events.push(Event { seq, kind, place_id, robot_id, time_ns: self.time_ns, closure: None });
        seq
    }

    /// Stages the write's events and `changes` as one atomic commit. A failure leaves
    /// the store and the map as they were.
    pub fn stage(&self, engine: &Engine, changes: Changes<'_>) -> Result<()> {
        let commit = Commit {
            adds: changes.adds,
            deletes: changes.deletes,
            events: &self.events,
            next_id: self.next_id,
            last_seq: self.seq,
            batches: changes.batches,
            closures: changes.closures,
        };
        engine.store.stage(self.live.at(), &commit).map_err(|e| engine.stage_failed(e))
    }

    /// Releases the writer lock once the staged write is in memory: what follows (sync,
    /// index, publish) runs without it, so concurrent writers share a sync. The events
    /// and the last seq, for the publish.
    pub fn release(self) -> (Vec<Event>, u64) {
        drop(self.writer);
        (self.events, self.seq)
    }
}
