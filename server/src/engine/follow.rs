//! Several nodes on one shared store (PostgreSQL): each keeps its own indices and follows
//! the others' changes from the maps' event logs, woken by the store's notifications and
//! reading by seq, so a lost notification only delays a change (the next wake-up, at most
//! a second later, reads it). Maps created, deleted or created again elsewhere are picked
//! up from the catalog. Applied changes are published like local ones, so `Watch` on any
//! node streams every node's changes in seq order.

use super::live::LiveMap;
use super::{load_map, Engine, Result};
use crate::model::EventKind;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

/// Events read per round trip while catching up.
const PAGE: usize = 1024;

impl Engine {
    /// Whether other nodes may write the same store (see [`Engine::follow`]).
    pub fn store_is_shared(&self) -> bool {
        self.store.shared()
    }

    /// Brings this node up to the store: maps new elsewhere loaded, maps gone elsewhere
    /// dropped, and every other node's changes applied in seq order. Returns how many
    /// changes it applied.
    pub fn catch_up(&self) -> Result<u64> {
        let heads: HashMap<String, crate::store::StoredMap> =
            self.store.heads()?.into_iter().map(|m| (m.name.clone(), m)).collect();
        for live in self.live_maps() {
            match heads.get(&live.name) {
                Some(h) if h.uid == live.uid => {}
                // Deleted (or deleted and created again) by another node.
                _ => {
                    live.write().deleted = true;
                    let mut maps = self.catalog_mut();
                    if maps.get(&live.name).is_some_and(|m| Arc::ptr_eq(m, &live)) {
                        maps.remove(&live.name);
                    }
                }
            }
        }
        let mut applied = 0;
        for (name, head) in heads {
            let known = self.catalog().get(&name).cloned();
            match known {
                Some(live) if head.last_seq > live.read().last_seq => {
                    let _writer = live.lock_writer();
                    applied += self.apply_remote(&live, head.next_id)?;
                }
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

    /// Returns once `live` has applied `seq`: at once if it has, after a catch-up from
    /// the shared store otherwise (an acknowledged write on any node is there).
    pub(super) fn wait_applied(&self, live: &Arc<LiveMap>, seq: u64) -> Result<()> {
        if live.read().durable_seq >= seq {
            return Ok(());
        }
        if self.store.shared() {
            self.catch_up_map(live)?;
        }
        let have = live.read().durable_seq;
        if have >= seq {
            return Ok(());
        }
        Err(super::Error::OutOfRange(format!(
            "min_seq: map {:?} has no seq {seq} yet (its last durable seq is {have})",
            live.name
        )))
    }

    /// Catches one map up (a writer whose stage met `Conflict` calls this, then retries).
    pub(super) fn catch_up_map(&self, live: &Arc<LiveMap>) -> Result<()> {
        let _writer = live.lock_writer();
        // The log names every id added, so it alone raises `next_id` past them.
        self.apply_remote(live, 0)?;
        Ok(())
    }

    /// Applies the log after this node's last seq; the caller holds the writer lock, so
    /// no local write interleaves.
    fn apply_remote(&self, live: &Arc<LiveMap>, next_id: u64) -> Result<u64> {
        let mut applied = 0u64;
        loop {
            let after = live.read().last_seq;
            let events = self.store.events(&live.name, after, PAGE)?;
            if events.is_empty() {
                break;
            }
            for e in events {
                let place = match e.kind {
                    EventKind::Added => self.store.get_place(&live.name, e.place_id, false)?,
                    EventKind::Deleted => None,
                };
                {
                    let mut st = live.write();
                    st.unindex_place(e.place_id);
                    // A place deleted again later is gone from the store: nothing to index.
                    if let Some(p) = place.filter(|p| p.seq == e.seq) {
                        st.index_place(&live.schema, &p);
                    }
                    st.next_id = st.next_id.max(e.place_id + 1);
                    st.last_seq = e.seq;
                    st.durable_seq = e.seq;
                }
                drop(live.events.send(e));
                applied += 1;
            }
        }
        let mut st = live.write();
        st.next_id = st.next_id.max(next_id);
        drop(st);
        live.upkeep(self.pools.threads());
        Ok(applied)
    }

    /// Follows the other nodes until the process ends: waits for a notification (at most
    /// `poll`), then catches up. Errors are logged and retried; they never stop it.
    pub fn follow(self: Arc<Self>, poll: Duration) {
        use std::sync::atomic::Ordering;
        let mut first = true;
        loop {
            // The first round runs at once: what other nodes wrote while this one loaded.
            if !std::mem::take(&mut first) {
                self.store.wait_for_change(poll);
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

    /// Whether the last catch-up reached the store (always, for an embedded one).
    pub fn store_reachable(&self) -> bool {
        self.store_ok.load(std::sync::atomic::Ordering::SeqCst)
    }
}
