//! Conformance: every per-map call names an incarnation ([`MapRef`]); a map deleted and
//! created again under its name is another one, which the old handle cannot write.

use super::{ev, place, stored, Fixture};
use crate::model::EventKind;
use crate::store::{Commit, MapRef, StoreError, StoredMap, StoredRobot};

pub fn a_stale_incarnation_cannot_write_the_new_one(f: &dyn Fixture) {
    let s = f.open();
    let old = stored("m");
    s.create_map(&old).unwrap();
    assert!(s.delete_map(old.at()).unwrap());
    // Created again, as another node would: same name, new uid, counters from zero.
    let new = StoredMap { uid: old.uid ^ 2, ..stored("m") };
    s.create_map(&new).unwrap();
    let stale = MapRef { name: "m", uid: old.uid };
    let e = [ev(1, EventKind::Added, 1, 1)];
    let c = Commit { adds: &[place(1, 2)], deletes: &[], events: &e, next_id: 2, last_seq: 1, batches: &[] };
    assert!(matches!(s.stage(stale, &c), Err(StoreError::NoMap(m)) if m == "m"), "the old handle's commit is refused");
    let robot = StoredRobot { robot_id: "r".into(), secret_hash: [1; 32], created_ns: 1 };
    assert!(matches!(s.put_robot(stale, &robot), Err(StoreError::NoMap(_))));
    assert!(!s.delete_map(stale).unwrap(), "nor can it delete the new map");
    assert!(s.view(stale).unwrap().is_none());
    let maps = s.maps().unwrap();
    assert_eq!((maps.len(), maps[0].uid, maps[0].last_seq), (1, new.uid, 0), "the new map is untouched");
    assert!(s.get_place(new.at(), 1, false).unwrap().is_none());
    // The new handle writes as usual.
    s.commit(new.at(), &c).unwrap();
    assert!(s.get_place(new.at(), 1, false).unwrap().is_some());
    assert!(s.put_robot(new.at(), &robot).unwrap());
}
