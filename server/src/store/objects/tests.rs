//! The object-storage store over the in-memory store and `object_store`'s in-memory
//! bucket: what lands where, what housekeeping keeps, and what an unreadable object does.

use super::*;
use crate::store::tests::fixtures::{place, r, stored};
use crate::store::MemStore;
use object_store::memory::InMemory;
use object_store::{ObjectStore, ObjectStoreExt};

fn config(cache_bytes: u64, grace_s: u64) -> ObjectsConfig {
    ObjectsConfig { url: "s3://b/fleet".into(), endpoint: None, cache_bytes, grace: Duration::from_secs(grace_s) }
}

fn open(cache_bytes: u64, grace_s: u64) -> (ObjectsStore, Arc<InMemory>) {
    let bucket = Arc::new(InMemory::new());
    (over_client(Box::new(MemStore::new()), bucket.clone(), &config(cache_bytes, grace_s)), bucket)
}

fn objects(b: &InMemory) -> Vec<(String, u64)> {
    use futures::TryStreamExt;
    let list = futures::executor::block_on(b.list(None).try_collect::<Vec<_>>()).unwrap();
    list.into_iter().map(|m| (m.location.to_string(), m.size)).collect()
}

fn commit(s: &dyn Store, map: &str, adds: &[Place], deletes: &[u64], last_seq: u64) {
    let c = Commit { adds, deletes, events: &[], next_id: 100, last_seq, batches: &[], closures: &[] };
    s.stage(r(map), &c).unwrap();
    s.sync().unwrap();
}

#[test]
fn features_go_to_one_segment_per_batch_and_come_back_whole() {
    let (s, bucket) = open(1 << 30, 3600);
    s.create_map(&stored("m")).unwrap();
    let batch = [place(1, 300), place(2, 5), Place { id: 3, seq: 3, ..Place::default() }];
    let mut offloaded = batch.to_vec();
    s.offload(r("m"), &mut offloaded).unwrap();
    assert!(offloaded.iter().all(|p| p.vision.is_empty() && p.lidar.is_empty()), "nothing inline is left");
    assert!(offloaded[2].local_at.is_none(), "a place without features needs no range");
    commit(&s, "m", &offloaded, &[], 3);
    let listed = objects(&bucket);
    assert_eq!(listed.len(), 1, "one segment for the batch: {listed:?}");
    assert!(listed[0].0.starts_with(&format!("fleet/maps/{:016x}/", stored("m").uid)));
    let local_bytes: u64 = batch.iter().filter_map(LocalRecord::from_place).map(|r| r.encoded_len() as u64).sum();
    assert_eq!(listed[0].1, local_bytes, "the segment is the records, back to back");
    for p in &batch {
        assert_eq!(s.get_place(r("m"), p.id, true).unwrap().as_ref(), Some(p), "every float comes back");
    }
    let got = s.get_places(r("m"), &[2, 9, 1], true);
    assert_eq!(got[0].as_ref().unwrap().as_ref(), Some(&batch[1]));
    assert!(got[1].as_ref().unwrap().is_none(), "an unknown id is None");
    assert_eq!(got[2].as_ref().unwrap().as_ref(), Some(&batch[0]));
    let bare = s.get_place(r("m"), 1, false).unwrap().unwrap();
    assert!(bare.local_at.is_none() && bare.vision.is_empty(), "the reference never leaves the store");
    let stats = s.object_stats().unwrap();
    assert_eq!(stats.put_bytes, local_bytes);
    assert_eq!((stats.cache_hits, stats.cache_misses), (2, 2), "the second read of 1 and 2 came from the cache");
}

#[test]
fn a_cache_smaller_than_one_place_still_answers() {
    let (s, _bucket) = open(10, 3600);
    s.create_map(&stored("m")).unwrap();
    let batch = [place(1, 300), place(2, 300)];
    commit(&s, "m", &batch, &[], 2);
    for _ in 0..2 {
        let got = s.get_places(r("m"), &[1, 2], true);
        assert_eq!(got.into_iter().map(|p| p.unwrap().unwrap()).collect::<Vec<_>>(), batch.to_vec());
    }
    let stats = s.object_stats().unwrap();
    assert_eq!((stats.cache_bytes, stats.cache_hits, stats.cache_misses), (0, 0, 4));
}

#[test]
fn housekeeping_deletes_orphans_and_dead_maps_and_keeps_what_is_referenced() {
    let (s, bucket) = open(1 << 20, 0);
    s.create_map(&stored("m")).unwrap();
    s.create_map(&stored("gone")).unwrap();
    commit(&s, "m", &[place(1, 3), place(2, 3)], &[], 2);
    commit(&s, "m", &[place(3, 3)], &[], 3);
    commit(&s, "gone", &[place(1, 3)], &[], 1);
    // A batch whose commit never came (a crash between put and commit).
    let mut orphan = [place(4, 3)];
    s.offload(r("m"), &mut orphan).unwrap();
    // A batch put and about to commit: pending, so kept even at a grace of 0.
    let mut about = [place(5, 3)];
    s.offload(r("m"), &mut about).unwrap();
    let foreign = object_store::path::Path::from("fleet/maps/notes.txt");
    futures::executor::block_on(bucket.put(&foreign, vec![1u8].into())).unwrap();
    assert_eq!(objects(&bucket).len(), 6);
    s.delete_map(r("gone")).unwrap();
    // Place 3 deleted: its segment has no reference left.
    commit(&s, "m", &[], &[3], 4);
    s.pending.locked().remove(&orphan[0].local_at.as_ref().unwrap().segment);
    assert_eq!(s.collect_garbage().unwrap(), 3, "the orphan, the deleted place's segment, the deleted map's");
    let left: Vec<String> = objects(&bucket).into_iter().map(|o| o.0).collect();
    assert_eq!(left.len(), 3, "{left:?}");
    assert!(left.contains(&foreign.to_string()), "an object placedb did not write is left alone");
    assert!(left.iter().any(|n| n.ends_with(&about[0].local_at.as_ref().unwrap().segment)));
    assert_eq!(s.get_place(r("m"), 2, true).unwrap().unwrap(), place(2, 3), "referenced features are kept");
    commit(&s, "m", &about, &[], 5);
    assert_eq!(s.get_place(r("m"), 5, true).unwrap().unwrap(), place(5, 3), "the pending batch commits");
}

#[test]
fn a_segment_older_than_half_the_grace_is_never_committed() {
    let (s, _bucket) = open(1 << 20, 3600);
    s.create_map(&stored("m")).unwrap();
    let mut late = [place(1, 3)];
    s.offload(r("m"), &mut late).unwrap();
    let seg = late[0].local_at.clone().unwrap().segment;
    *s.pending.locked().get_mut(&seg).unwrap() -= Duration::from_secs(1801);
    let c = Commit { adds: &late, deletes: &[], events: &[], next_id: 2, last_seq: 1, batches: &[], closures: &[] };
    let err = s.stage(r("m"), &c).unwrap_err();
    assert!(matches!(err, StoreError::Unavailable(ref m) if m.contains("too long ago")), "{err}");
    assert!(s.get_place(r("m"), 1, false).unwrap().is_none(), "nothing of the batch was written");
}

#[test]
fn a_missing_segment_is_a_corrupt_place_not_a_failed_read() {
    let (s, bucket) = open(1 << 20, 3600);
    s.create_map(&stored("m")).unwrap();
    commit(&s, "m", &[place(1, 3)], &[], 1);
    commit(&s, "m", &[place(2, 3)], &[], 2);
    let (name, _) = objects(&bucket).into_iter().next().unwrap();
    futures::executor::block_on(bucket.delete(&object_store::path::Path::from(name.as_str()))).unwrap();
    let got = s.get_places(r("m"), &[1, 2], true);
    let bad = got.iter().filter(|p| matches!(p, Err(StoreError::Corrupt { map, .. }) if map == "m")).count();
    assert_eq!(bad, 1, "{got:?}");
    assert_eq!(got.iter().filter(|p| matches!(p, Ok(Some(_)))).count(), 1, "the other place still reads");
}
