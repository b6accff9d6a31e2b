//! An in-memory store: the engine's unit tests run on it (alone or wrapped in
//! `faulty::FaultyStore`). It keeps nothing across processes; `placedb serve` never uses it.

use super::{BatchKey, Commit, Event, MapRef, MapView, Result, Store, StoreError, StoredMap, StoredRobot};
use crate::model::Place;
use crate::sync::Locked;
use std::collections::BTreeMap;
use std::sync::{Mutex, MutexGuard};

#[derive(Clone)]
struct MemMap {
    map: StoredMap,
    places: BTreeMap<u64, Place>,
    events: BTreeMap<u64, Event>,
    robots: BTreeMap<String, StoredRobot>,
    batches: BTreeMap<String, BatchKey>,
    closures: BTreeMap<u64, crate::model::Closure>,
}

#[derive(Default)]
pub struct MemStore {
    maps: Mutex<BTreeMap<String, MemMap>>,
}

fn missing(map: &str) -> StoreError {
    StoreError::NoMap(map.to_string())
}

fn without_local(p: &Place) -> Place {
    Place { vision: Default::default(), lidar: Default::default(), ..p.clone() }
}

impl MemStore {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, MemMap>> {
        self.maps.locked()
    }

    /// Runs `f` on that incarnation of the map; `NoMap` if it is gone.
    fn with<T>(&self, map: MapRef<'_>, f: impl FnOnce(&mut MemMap) -> T) -> Result<T> {
        self.lock().get_mut(map.name).filter(|m| m.map.uid == map.uid).map(f).ok_or_else(|| missing(map.name))
    }
}

impl Store for MemStore {
    fn maps(&self) -> Result<Vec<StoredMap>> {
        let mut maps = self.lock();
        maps.retain(|_, m| !m.map.importing);
        let first = |m: &MemMap| m.events.keys().next().copied().unwrap_or(m.map.last_seq.saturating_add(1));
        Ok(maps.values().map(|m| StoredMap { first_seq: first(m), ..m.map.clone() }).collect())
    }

    fn create_map(&self, map: &StoredMap) -> Result<bool> {
        let mut maps = self.lock();
        if maps.contains_key(&map.name) {
            return Ok(false);
        }
        let m = MemMap {
            map: map.clone(),
            places: BTreeMap::new(),
            events: BTreeMap::new(),
            robots: BTreeMap::new(),
            batches: BTreeMap::new(),
            closures: BTreeMap::new(),
        };
        maps.insert(map.name.clone(), m);
        Ok(true)
    }

    fn finish_import(&self, map: MapRef<'_>) -> Result<()> {
        self.with(map, |m| m.map.importing = false)
    }

    fn delete_map(&self, map: MapRef<'_>) -> Result<bool> {
        let mut maps = self.lock();
        if maps.get(map.name).is_some_and(|m| m.map.uid == map.uid) {
            maps.remove(map.name);
            return Ok(true);
        }
        Ok(false)
    }

    fn for_each_place(&self, map: MapRef<'_>, f: &mut dyn FnMut(u64, Result<Place>)) -> Result<()> {
        let places: Vec<Place> = self.with(map, |m| m.places.values().map(without_local).collect())?;
        places.into_iter().for_each(|p| f(p.id, Ok(p)));
        Ok(())
    }

    fn get_place(&self, map: MapRef<'_>, id: u64, with_local: bool) -> Result<Option<Place>> {
        self.with(map, |m| m.places.get(&id).map(|p| if with_local { p.clone() } else { without_local(p) }))
    }

    fn stage(&self, map: MapRef<'_>, c: &Commit<'_>) -> Result<()> {
        self.with(map, |m| {
            for p in c.adds {
                m.places.insert(p.id, p.clone());
            }
            for id in c.deletes {
                m.places.remove(id);
            }
            for e in c.events {
                m.events.insert(e.seq, e.clone());
            }
            for b in c.batches {
                m.batches.insert(b.key.clone(), b.clone());
            }
            for cl in c.closures {
                m.closures.insert(cl.id, cl.clone());
            }
            m.map.next_id = c.next_id;
            m.map.last_seq = c.last_seq;
        })
    }

    fn batch(&self, map: MapRef<'_>, key: &str) -> Result<Option<BatchKey>> {
        self.with(map, |m| m.batches.get(key).cloned())
    }

    fn closures(&self, map: MapRef<'_>) -> Result<Vec<crate::model::Closure>> {
        self.with(map, |m| m.closures.values().cloned().collect())
    }

    fn trim_batches(&self, map: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        self.with(map, |m| {
            let keys = m.batches.values().map(|b| (b.time_ns, b.key.clone())).collect();
            let gone = super::batch_keys_to_drop(keys, older_than_ns, keep);
            gone.iter().for_each(|k| drop(m.batches.remove(k)));
            gone.len()
        })
    }

    fn sync(&self) -> Result<()> {
        Ok(())
    }

    fn events(&self, map: MapRef<'_>, after_seq: u64, limit: usize) -> Result<Vec<Event>> {
        self.with(map, |m| m.events.range(after_seq.saturating_add(1)..).take(limit).map(|(_, e)| e.clone()).collect())
    }

    fn trim_events(&self, map: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        self.with(map, |m| {
            while let Some(e) = m.events.first_key_value().map(|(_, e)| e.clone()) {
                if e.seq < below_seq || (e.time_ns != 0 && e.time_ns < older_than_ns) {
                    m.events.remove(&e.seq);
                } else {
                    return e.seq;
                }
            }
            m.map.last_seq + 1
        })
    }

    fn bytes_on_disk(&self, map: MapRef<'_>) -> Result<u64> {
        self.with(map, |m| {
            m.places.values().map(|p| 64 + 4 * (p.vision.descriptors.len() + p.lidar.descriptors.len()) as u64).sum()
        })
    }

    fn view(&self, map: MapRef<'_>) -> Result<Option<Box<dyn MapView + '_>>> {
        let maps = self.lock();
        let m = maps.get(map.name).filter(|m| m.map.uid == map.uid);
        Ok(m.cloned().map(|m| Box::new(m) as Box<dyn MapView>))
    }

    fn consistent_views(&self) -> bool {
        true
    }

    fn put_robot(&self, map: MapRef<'_>, robot: &StoredRobot) -> Result<bool> {
        self.with(map, |m| {
            if m.robots.contains_key(&robot.robot_id) {
                return false;
            }
            m.robots.insert(robot.robot_id.clone(), robot.clone());
            m.map.robots_gen += 1;
            true
        })
    }

    fn get_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<Option<StoredRobot>> {
        self.with(map, |m| m.robots.get(robot_id).cloned())
    }

    fn robots(&self, map: MapRef<'_>) -> Result<Vec<StoredRobot>> {
        self.with(map, |m| m.robots.values().cloned().collect())
    }

    fn delete_robot(&self, map: MapRef<'_>, robot_id: &str) -> Result<bool> {
        self.with(map, |m| {
            let gone = m.robots.remove(robot_id).is_some();
            m.map.robots_gen += u64::from(gone);
            gone
        })
    }
}

impl MapView for MemMap {
    fn map(&self) -> &StoredMap {
        &self.map
    }
    fn robots(&self) -> Result<Vec<StoredRobot>> {
        Ok(self.robots.values().cloned().collect())
    }
    fn for_each_place(&self, with_local: bool, f: &mut dyn FnMut(Place) -> Result<()>) -> Result<()> {
        self.places.values().try_for_each(|p| f(if with_local { p.clone() } else { without_local(p) }))
    }
    fn get_place(&self, id: u64, with_local: bool) -> Result<Option<Place>> {
        Ok(self.places.get(&id).map(|p| if with_local { p.clone() } else { without_local(p) }))
    }
    fn batches(&self) -> Result<Vec<BatchKey>> {
        Ok(self.batches.values().cloned().collect())
    }
    fn closures(&self) -> Result<Vec<crate::model::Closure>> {
        Ok(self.closures.values().cloned().collect())
    }
}
