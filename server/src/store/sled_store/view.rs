//! The sled store's `MapView`: sled has no read snapshots, so it reads the live trees.

use super::{backend, corrupt, decode, key, SledStore, LOCAL, PLACE};
use crate::model::Place;
use crate::store::records::{LocalRecord, PlaceRecord};
use crate::store::{BatchKey, MapView, Result, Store, StoredMap, StoredRobot};

/// sled has no read snapshots: a view reads the live trees, so the engine keeps the
/// map's writers off while one is in use.
pub(super) struct SledView<'a> {
    pub(super) store: &'a SledStore,
    pub(super) map: StoredMap,
}

impl MapView for SledView<'_> {
    fn map(&self) -> &StoredMap {
        &self.map
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        self.store.batches_of(&self.map.name)
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        self.store.closures_of(&self.map.name)
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        self.store.robots(self.map.at())
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        let name = &self.map.name;
        let Some(tree) = self.store.tree_if_exists(name)? else { return Ok(()) };
        for kv in tree.scan_prefix([PLACE]) {
            let (k, v) = kv.map_err(backend)?;
            let mut place = decode::<PlaceRecord>(name, &k, &v)?.into_place();
            if with_local {
                let lk = key(LOCAL, place.id);
                if let Some(l) = tree.get(lk).map_err(backend)? {
                    decode::<LocalRecord>(name, &lk, &l)?.fill(&mut place).map_err(|r| corrupt(name, &lk, r))?;
                }
            }
            f(place)?;
        }
        Ok(())
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        self.store.get_place(self.map.at(), id, with_local)
    }
}
