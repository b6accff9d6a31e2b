//! sled-only behaviour (the conformance suite in `tests.rs` covers the rest).

use super::*;
use crate::model::{Channel, MapSchema, Metric};

fn map_trees(store: &SledStore) -> Vec<String> {
    let names = store.db.tree_names().into_iter().map(|n| String::from_utf8_lossy(&n).into_owned());
    names.filter(|n| n.starts_with("map/")).collect()
}

#[test]
fn reads_through_a_deleted_map_name_create_no_tree() {
    let dir = tempfile::tempdir().unwrap();
    let store = SledStore::open(dir.path(), 1 << 20).unwrap();
    let schema = MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        channels: vec![Channel::new("g", 2, Metric::L2)],
        vision: Default::default(),
        lidar: Default::default(),
        defaults: Default::default(),
        lidar_encoders: Vec::new(),
    };
    let gone = StoredMap::new("gone", schema, 1);
    let at = gone.at();
    assert!(store.create_map(&gone).unwrap());
    assert_eq!(map_trees(&store), ["map/gone"]);
    assert!(store.delete_map(gone.at()).unwrap());
    assert!(map_trees(&store).is_empty());

    assert_eq!(store.get_place(at, 1, true).unwrap(), None);
    assert!(store.events(at, 0, 10).unwrap().is_empty());
    assert!(store.robots(at).unwrap().is_empty());
    assert_eq!(store.get_robot(at, "r").unwrap(), None);
    assert!(!store.delete_robot(at, "r").unwrap());
    let mut n = 0;
    store.for_each_place(at, &mut |_, _| n += 1).unwrap();
    assert_eq!((n, store.bytes_on_disk(at).unwrap()), (0, 0));
    assert!(store.view(at).unwrap().is_none());
    assert!(map_trees(&store).is_empty(), "{:?}", map_trees(&store));
}
