//! Conformance: every per-map call names an incarnation ([`MapRef`]); a map deleted and
//! created again under its name is another one, which the old handle cannot write. And
//! what only the shared store (PostgreSQL) has: nodes that start beside each other.

use super::fixtures::{ev, place, r, stored, with_database, Fixture, Postgres};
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
    let c =
        Commit { adds: &[place(1, 2)], deletes: &[], events: &e, next_id: 2, last_seq: 1, batches: &[], closures: &[] };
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

#[test]
fn another_nodes_import_in_progress_survives_a_node_starting() {
    let Some(f) = Postgres::new() else { return };
    let s = f.open();
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as i64;
    assert!(s.create_map(&StoredMap { importing: true, created_ns: now, ..stored("imp") }).unwrap());
    drop(s);
    // A second node starts (lists the maps) while the first is still filling its import.
    let other = f.open();
    assert!(other.maps().unwrap().is_empty(), "an import in progress is not listed");
    assert!(!other.create_map(&stored("imp")).unwrap(), "nor dropped: its name is still taken");
    other.finish_import(r("imp")).unwrap();
    assert_eq!(other.maps().unwrap().len(), 1);
}

#[test]
fn postgres_urls_get_a_database_of_their_own() {
    assert_eq!(with_database("postgres://root@127.0.0.1:5432/test", "x"), "postgres://root@127.0.0.1:5432/x");
    assert_eq!(with_database("postgresql://u:p@h/test?sslmode=disable", "x"), "postgresql://u:p@h/x?sslmode=disable");
    assert_eq!(with_database("postgres://u@h:1", "x"), "postgres://u@h:1/x");
}
