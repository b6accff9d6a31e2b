//! The change log as `Watch` sees it (live channel + replay from the store) and its
//! retention: a map keeps its newest `retain_events` events and none older than
//! `retain_s`; a resume from before what is kept is refused, never silently skipped.

use super::live::LiveMap;
use super::{now_ns, Engine, Error, Result};
use crate::model::{EventKind, Place};
use crate::store::{Event, MapRef};
use tokio::sync::broadcast;

/// A live-event receiver and the map's durable seq at the moment of subscribing: every
/// later change reaches the receiver once durable (or, if it lags, is in the log).
pub struct Subscription {
    pub events: broadcast::Receiver<Event>,
    pub durable_seq: u64,
    /// The incarnation subscribed to: the stream reads the log and places of this one only.
    pub uid: u64,
}

impl Engine {
    pub fn subscribe(&self, map: &str) -> Result<Subscription> {
        let live = self.map(map)?;
        let events = live.events.subscribe();
        let durable_seq = live.read().durable_seq;
        Ok(Subscription { events, durable_seq, uid: live.uid })
    }

    /// The highest seq of the map known to be on disk.
    pub fn durable_seq(&self, map: &str) -> Result<u64> {
        Ok(self.map(map)?.read().durable_seq)
    }

    /// Logged changes with `seq > after_seq`, oldest first, at most `limit`. Refused
    /// with OUT_OF_RANGE when `after_seq` is ahead of the map or behind its retained log.
    pub fn replay(&self, map: &str, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        self.resume(map, after_seq, 0, limit)
    }

    /// `replay`, and first, when `uid` is set, a check that `after_seq` belongs to this
    /// incarnation of the map (FAILED_PRECONDITION otherwise).
    pub fn resume(&self, map: &str, after_seq: u64, uid: u64, limit: usize) -> Result<Vec<Event>> {
        let live = self.map(map)?;
        if uid != 0 && uid != live.uid {
            return Err(Error::FailedPrecondition(format!(
                "uid: map {map:?} was deleted and created again (or imported) since: its uid is {}, not {uid}; seqs of the old map do not carry over, so re-list the places and resume from the new last_seq",
                live.uid
            )));
        }
        let (first, last) = {
            let st = live.read();
            (st.first_seq, st.last_seq)
        };
        if after_seq > last {
            return Err(Error::OutOfRange(format!(
                "after_seq: {after_seq} is beyond the last seq {last} of map {map:?} (was the map deleted and created again?)"
            )));
        }
        if after_seq + 1 < first {
            return Err(Error::OutOfRange(format!(
                "after_seq: events up to seq {} of map {map:?} were dropped by log retention; re-list the places (ListPlaces) or import a snapshot, then resume from its last seq",
                first - 1
            )));
        }
        Ok(self.store.events(live.at(), after_seq, limit)?)
    }

    /// The place an event is about: the stored place for an addition if it is still the
    /// place that this event added, otherwise just its id and robot. Looked up by id and
    /// checked by seq: an id deleted and added again holds a newer place (a later seq),
    /// which must not be passed off as the old event's — that one is "added, since
    /// deleted".
    pub fn event_place(&self, map: &str, uid: u64, e: &Event, with_local: bool) -> Result<Place> {
        if e.kind == EventKind::Added {
            if let Some(p) = self.store.get_place(MapRef { name: map, uid }, e.place_id, with_local)? {
                if p.seq == e.seq {
                    return Ok(p);
                }
            }
        }
        Ok(Place { id: e.place_id, robot_id: e.robot_id.clone(), ..Place::default() })
    }

    /// Applies the age limit to every map; run periodically by the server.
    pub fn trim_logs(&self) {
        for live in self.live_maps() {
            if let Err(e) = self.trim(&live) {
                tracing::warn!(map = live.name, error = %e, "event log retention failed; will retry");
            }
        }
    }

    /// Applies the count limit once the log is 1 % past it, so trimming is amortised.
    pub(super) fn trim_if_over(&self, live: &LiveMap) {
        let n = self.config.retention.events;
        let (first, last) = {
            let st = live.read();
            (st.first_seq, st.last_seq)
        };
        if n > 0 && last.saturating_sub(first) + 1 > n + n / 100 {
            if let Err(e) = self.trim(live) {
                tracing::warn!(map = live.name, error = %e, "event log retention failed; will retry");
            }
        }
    }

    fn trim(&self, live: &LiveMap) -> Result<()> {
        let r = &self.config.retention;
        let _writer = live.lock_writer();
        let last = live.read().last_seq;
        let keep_from_count = if r.events > 0 { (last + 1).saturating_sub(r.events) } else { 0 };
        // Saturating: a huge `--retain-days` must mean "keep all", not wrap into the future.
        let max_age_ns = i64::try_from(r.max_age_s).unwrap_or(i64::MAX).saturating_mul(1_000_000_000);
        let older_than = if r.max_age_s > 0 { now_ns().saturating_sub(max_age_ns) } else { 0 };
        let first = self.store.trim_events(live.at(), keep_from_count, older_than)?;
        live.write().first_seq = first;
        Ok(())
    }
}
