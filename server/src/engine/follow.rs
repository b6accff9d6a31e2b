//! Several nodes on one shared store (PostgreSQL): each keeps its own indices and follows
//! the others' changes from the maps' event logs, woken by the store's notifications and
//! reading by seq, so a lost notification only delays a change (the next wake-up, at most
//! a second later, reads it). Maps created, deleted or created again elsewhere are picked
//! up from the catalog, and robots registered or revoked elsewhere from each map's robot
//! generation. Applied changes are published like local ones, so `Watch` on any node
//! streams every node's changes in seq order.
//!
//! A backlog is applied a page at a time, the page's places read in one query, and the
//! map's writer lock is taken per page only: a local writer waits for at most one page
//! (its own stage then meets `Conflict` until this node has caught up, and it helps
//! apply the rest page by page, as the follower does).

use super::catalog::{check_stored, load_map};
use super::live::LiveMap;
use super::{Engine, Error, Result};
use crate::model::Place;
use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Events read per round trip while catching up (and per hold of the writer lock).
const PAGE: usize = 1024;
/// How long a `min_seq` read waits for this node to apply a write made on another,
/// when the request names no deadline of its own.
pub(super) const MIN_SEQ_WAIT: Duration = Duration::from_secs(5);

impl Engine {
    /// Whether other nodes may write the same store (see [`Engine::follow`]).
    pub fn store_is_shared(&self) -> bool {
        self.store.shared().is_some()
    }

    /// Brings this node up to the store: maps new elsewhere loaded, maps gone elsewhere
    /// dropped, robot changes made elsewhere announced to open streams, and every other
    /// node's changes applied in seq order. Returns how many changes it applied.
    pub fn catch_up(&self) -> Result<u64> {
        let Some(shared) = self.store.shared() else { return Ok(0) };
        let heads: HashMap<String, crate::store::StoredMap> =
            shared.heads()?.into_iter().map(|m| (m.name.clone(), m)).collect();
        for live in self.live_maps() {
            match heads.get(&live.name) {
                Some(h) if h.uid == live.uid => {}
                // Deleted (or deleted and created again) by another node, or created here
                // after `heads` was read: only an incarnation the store no longer holds
                // is dropped (checked now, after the catalog entry was made).
                _ => {
                    if shared.last_seq(live.at())?.is_some() {
                        continue;
                    }
                    self.forget_map(&live);
                }
            }
        }
        let mut applied = 0;
        for (name, head) in heads {
            let known = self.catalog().get(&name).cloned();
            match known {
                Some(live) if live.uid == head.uid => {
                    if live.robots_gen.swap(head.robots_gen, Ordering::SeqCst) != head.robots_gen {
                        // A robot registered or revoked on another node: open robot
                        // streams re-read their robot now.
                        super::robots::announce_revocation();
                    }
                    if head.last_seq > live.read().last_seq {
                        applied += self.apply_remote(&live, head.next_id)?;
                    }
                }
                // Another incarnation: the old one is dropped above once the store confirms.
                Some(_) => {}
                None => {
                    let live = Arc::new(load_map(&*self.store, &self.config, head)?);
                    tracing::info!(map = name, places = live.read().places.len(), "map created by another node");
                    self.catalog_mut().entry(name).or_insert(live);
                }
            }
        }
        Ok(applied)
    }

    /// Returns once `live` has applied `seq`: at once if it has; if the store holds it
    /// (an acknowledged write on another node), once this node's follower has applied
    /// it, waiting at most until `deadline` (default [`MIN_SEQ_WAIT`]) and never for a
    /// writer lock, so a read-only client cannot hold writers up.
    pub(super) fn wait_applied(&self, live: &Arc<LiveMap>, seq: u64, deadline: Option<Instant>) -> Result<()> {
        let have = live.read().durable_seq;
        if have >= seq {
            return Ok(());
        }
        let beyond = || {
            Error::OutOfRange(format!(
                "min_seq: map {:?} has no seq {seq} yet (its last durable seq is {have})",
                live.name
            ))
        };
        let Some(shared) = self.store.shared() else { return Err(beyond()) };
        match shared.last_seq(live.at())? {
            Some(stored) if stored >= seq => {}
            Some(_) => return Err(beyond()),
            None => return Err(Error::NoMap { map: live.name.clone() }),
        }
        let deadline = deadline.unwrap_or_else(|| Instant::now() + MIN_SEQ_WAIT);
        if live.wait_durable(seq, deadline) {
            return Ok(());
        }
        Err(Error::Unavailable(format!(
            "min_seq: seq {seq} of map {:?} is stored but this node has not applied it before the deadline (it is at {}); retry, or ask another node",
            live.name,
            live.read().durable_seq
        )))
    }

    /// Catches one map up (a writer whose stage met `Conflict` calls this, then retries).
    /// Called with no engine lock held.
    pub(super) fn catch_up_map(&self, live: &Arc<LiveMap>) -> Result<()> {
        // The log names every id added, so it alone raises `next_id` past them.
        self.apply_remote(live, 0)?;
        Ok(())
    }

    /// Applies the log after this node's last seq, a page at a time, each page under
    /// the writer lock (so no local write interleaves within it) and released between
    /// pages. Called with no engine lock held.
    fn apply_remote(&self, live: &Arc<LiveMap>, next_id: u64) -> Result<u64> {
        let mut applied = 0u64;
        loop {
            let n = self.apply_page(live)?;
            if n == 0 {
                break;
            }
            applied += n;
        }
        let mut st = live.write();
        st.next_id = st.next_id.max(next_id);
        drop(st);
        live.upkeep(self.pools.threads());
        Ok(applied)
    }

    /// One page of the log: its events, and the places they added in one read.
    fn apply_page(&self, live: &Arc<LiveMap>) -> Result<u64> {
        let _writer = live.lock_writer();
        if live.read().deleted {
            return Ok(0);
        }
        let after = live.read().last_seq;
        let events = self.store.events(live.at(), after, PAGE)?;
        if events.is_empty() {
            return Ok(0);
        }
        let upto = events.last().map_or(after, |e| e.seq);
        // By seq: one id may be added, deleted and added again within a page.
        let mut places: HashMap<u64, Place> =
            self.store.places_between(live.at(), after, upto)?.into_iter().map(|p| (p.seq, p)).collect();
        {
            // Closures as the writing node decided them (lock order: closures, then state).
            let mut book = super::closures::closure_book(live);
            events.iter().filter_map(|e| e.closure.as_deref()).for_each(|c| book.apply(c.clone()));
        }
        {
            let mut st = live.write();
            for e in &events {
                if e.kind == crate::model::EventKind::Closure {
                    st.last_seq = e.seq;
                    st.applied_seq = e.seq;
                    st.raise_durable(e.seq);
                    continue;
                }
                st.unindex_place(e.place_id);
                // A local writer that staged this id and has not indexed it yet must not
                // index it after this delete (or a later add) of another node.
                st.reserved.remove(&e.place_id);
                // A place deleted again later is gone from the store: nothing to index.
                if let Some(p) = places.remove(&e.seq).filter(|p| p.id == e.place_id) {
                    // Checked like a record read at start-up: a row the schema does not
                    // fit would misalign the index, so it is quarantined instead.
                    match check_stored(&live.schema, &p) {
                        Ok(()) => st.index_place(&live.schema, &p),
                        Err(reason) => {
                            tracing::error!(map = live.name, place = p.id, reason, "followed place quarantined");
                            st.quarantined.insert(p.id);
                        }
                    }
                }
                st.next_id = st.next_id.max(e.place_id + 1);
                st.last_seq = e.seq;
                st.applied_seq = e.seq;
                st.raise_durable(e.seq);
            }
        }
        live.note_applied();
        let n = events.len() as u64;
        events.into_iter().for_each(|e| drop(live.events.send(e)));
        Ok(n)
    }

    /// Follows the other nodes until the process ends: waits for a notification (at most
    /// `poll`), then catches up. Errors are logged and retried; they never stop it.
    pub fn follow(self: Arc<Self>, poll: Duration) {
        let mut first = true;
        loop {
            // The first round runs at once: what other nodes wrote while this one loaded.
            if !std::mem::take(&mut first) {
                match self.store.shared() {
                    Some(shared) => shared.wait_for_change(poll),
                    None => std::thread::sleep(poll),
                }
            }
            match self.catch_up() {
                Ok(n) => {
                    if !self.store_ok.swap(true, Ordering::SeqCst) {
                        tracing::info!(changes = n, "the shared store is back; caught up");
                    } else if n > 0 {
                        tracing::debug!(changes = n, "applied other nodes' changes");
                    }
                }
                Err(e) => {
                    self.store_ok.store(false, Ordering::SeqCst);
                    tracing::warn!(error = %e, "catching up with other nodes failed; retrying");
                }
            }
        }
    }

    /// Whether the last catch-up reached the store (always, for an embedded one), and
    /// the bucket answers (with `--objects`).
    pub fn store_reachable(&self) -> bool {
        self.store_ok.load(Ordering::SeqCst) && self.store.reachable()
    }
}
