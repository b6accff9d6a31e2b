//! A store wrapper that fails calls on demand, so the engine's unit tests reach the
//! paths no end-to-end test can: a sync that fails after the batch was staged, a
//! CreateMap or DeleteMap that fails half-way, a sync that blocks mid-write.

use super::{Commit, Event, MapRef, MapView, Result, SharedStore, Store, StoreError, StoredMap, StoredRobot};
use crate::model::Place;
use crate::sync::Locked;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, Sender};
use std::sync::{Arc, Mutex};

/// Which calls fail. Counters fail that many next calls; flags fail every call.
#[derive(Default)]
pub struct Faults {
    /// `sync` fails (what was staged stays staged, as on a real disk error).
    pub sync: AtomicUsize,
    /// `stage` fails and changes nothing.
    pub stage: AtomicUsize,
    /// `create_map` applies the creation, then reports an error.
    pub create_after_apply: AtomicBool,
    /// `delete_map` applies the deletion, then reports an error.
    pub delete_after_apply: AtomicBool,
    /// `delete_map` fails and changes nothing.
    pub delete_before_apply: AtomicBool,
    /// Reading this place's local features reports a corrupt record (0: none).
    pub corrupt_local: std::sync::atomic::AtomicU64,
    /// `heads` answers this list, as read before some change (a follower's stale view).
    pub frozen_heads: Mutex<Option<Vec<StoredMap>>>,
}

/// The next call of `op` ("sync", "create_map" or "delete_map") says so on `entered`,
/// then waits for a message on `release`.
pub struct Gate {
    pub op: &'static str,
    pub entered: Sender<()>,
    pub release: Receiver<()>,
}

pub struct FaultyStore {
    pub inner: Arc<dyn Store>,
    pub faults: Faults,
    pub gate: Mutex<Option<Gate>>,
}

fn injected(what: &str) -> StoreError {
    StoreError::Backend(format!("injected fault: {what}"))
}

fn take(n: &AtomicUsize) -> bool {
    n.fetch_update(Ordering::SeqCst, Ordering::SeqCst, |v| v.checked_sub(1)).is_ok()
}

impl FaultyStore {
    pub fn new(inner: Arc<dyn Store>) -> Self {
        FaultyStore { inner, faults: Faults::default(), gate: Mutex::new(None) }
    }

    /// Waits at the gate if it is set for `op`.
    fn pass(&self, op: &str) {
        let gate = {
            let mut g = self.gate.locked();
            if g.as_ref().is_some_and(|g| g.op == op) {
                g.take()
            } else {
                None
            }
        };
        if let Some(g) = gate {
            let _ = g.entered.send(());
            let _ = g.release.recv();
        }
    }
}

impl Store for FaultyStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        self.inner.maps()
    }
    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        self.pass("create_map");
        let created = self.inner.create_map(map)?;
        if self.faults.create_after_apply.load(Ordering::SeqCst) {
            return Err(injected("create_map after applying"));
        }
        Ok(created)
    }
    fn finish_import(&self, name: MapRef<'_>) -> Result<()> {
        self.inner.finish_import(name)
    }
    fn delete_map(&self, name: MapRef<'_>) -> Result<bool> {
        self.pass("delete_map");
        if self.faults.delete_before_apply.load(Ordering::SeqCst) {
            return Err(injected("delete_map before applying"));
        }
        let deleted = self.inner.delete_map(name)?;
        if self.faults.delete_after_apply.load(Ordering::SeqCst) {
            return Err(injected("delete_map after applying"));
        }
        Ok(deleted)
    }
    fn for_each_place(&self, map: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        self.inner.for_each_place(map, f)
    }
    fn get_place(&self, map: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        if with_local && id != 0 && self.faults.corrupt_local.load(Ordering::SeqCst) == id {
            let (map, key) = (map.name.to_string(), format!("local {id}"));
            return Err(StoreError::Corrupt { map, key, reason: "injected: invalid wire type".into() });
        }
        self.inner.get_place(map, id, with_local)
    }
    fn stage(&self, map: MapRef<'_>, commit: &Commit<'_>) -> Result<()> {
        if take(&self.faults.stage) {
            return Err(injected("stage"));
        }
        self.inner.stage(map, commit)
    }
    fn sync(&self) -> Result<()> {
        self.pass("sync");
        if take(&self.faults.sync) {
            return Err(injected("sync"));
        }
        self.inner.sync()
    }
    fn events(&self, map: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        self.inner.events(map, after_seq, limit)
    }
    fn trim_events(&self, map: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        self.inner.trim_events(map, below_seq, older_than_ns)
    }
    fn batch(&self, map: MapRef<'_>, key: &str) -> Result<Option<super::BatchKey>> {
        self.inner.batch(map, key)
    }
    fn closures(&self, map: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        self.inner.closures(map)
    }
    fn trim_batches(&self, map: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        self.inner.trim_batches(map, older_than_ns, keep)
    }
    fn bytes_on_disk(&self, map: MapRef<'_>) -> Result<u64> {
        self.inner.bytes_on_disk(map)
    }
    fn view(&self, map: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        self.inner.view(map)
    }
    fn consistent_views(&self) -> bool {
        self.inner.consistent_views()
    }
    fn put_robot(&self, map: MapRef<'_>, robot: &StoredRobot) -> Result<bool> {
        self.inner.put_robot(map, robot)
    }
    fn get_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        self.inner.get_robot(map, robot_id)
    }
    fn robots(&self, map: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        self.inner.robots(map)
    }
    fn delete_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<bool> {
        self.inner.delete_robot(map, robot_id)
    }
    fn places_between(&self, map: MapRef<'_>, after_seq: u64, upto_seq: u64) -> Result<Vec<Place>> {
        self.inner.places_between(map, after_seq, upto_seq)
    }
    /// Shared when the inner store is, or while `frozen_heads` is set (a follower's test
    /// over an embedded store): the heads are then the inner store's (its `heads` when
    /// shared, else its maps) unless frozen.
    fn shared(&self) -> Option<&dyn SharedStore> {
        let shared = self.inner.shared().is_some() || self.faults.frozen_heads.locked().is_some();
        shared.then_some(self as &dyn SharedStore)
    }
}

impl SharedStore for FaultyStore {
    fn heads(&self) -> Result<Vec<StoredMap>> {
        match self.faults.frozen_heads.locked().clone() {
            Some(heads) => Ok(heads),
            None => match self.inner.shared() {
                Some(s) => s.heads(),
                None => self.inner.maps(),
            },
        }
    }
    fn last_seq(&self, map: MapRef<'_>) -> Result<Option<u64>> {
        match self.inner.shared() {
            Some(s) => s.last_seq(map),
            None => Ok(self.inner.maps()?.into_iter().find(|m| m.at() == map).map(|m| m.last_seq)),
        }
    }
    fn wait_for_change(&self, timeout: std::time::Duration) {
        match self.inner.shared() {
            Some(s) => s.wait_for_change(timeout),
            None => std::thread::sleep(timeout),
        }
    }
}
