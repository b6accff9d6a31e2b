//! Unit tests of the engine's closure path: states decided, stored, kept over a restart, revoked by a delete; bad closures refused; a near-place alignment is the pose graph over the stored tracks.

use super::super::EngineConfig;
use crate::engine::Engine;
use crate::model::{Channel, Closure, ClosureConfig, ClosureState, MapSchema, Metric, Place, Pose};
use crate::store::{MemStore, Store};
use placedb_verify::loop_sim::{world, World};
use std::sync::Arc;

fn schema() -> MapSchema {
    MapSchema {
        budget: None,
        closures: Some(ClosureConfig::default()),
        encoders: Vec::new(),
        lidar_encoders: Vec::new(),
        channels: vec![Channel::new("g", 2, Metric::L2)],
        vision: Default::default(),
        lidar: Default::default(),
        defaults: Default::default(),
    }
}

fn open(store: Arc<dyn Store>) -> Engine {
    Engine::open(store, EngineConfig { query_threads: 1, ..EngineConfig::default() }).unwrap()
}

/// The world's keyframes as places (ids 1…, in order) with their odometry poses.
fn places(w: &World) -> Vec<Place> {
    w.keyframes
        .iter()
        .enumerate()
        .map(|(i, k)| {
            let m = k.odom.matrix();
            let [w4, x, y, z] = k.odom.quaternion();
            let mut p = Place {
                id: i as u64 + 1,
                robot_id: format!("r{}", k.traj),
                session_id: "s".into(),
                stamp_ns: 1 + k.stamp,
                pose: Some(Pose { x: m[3], y: m[7], z: m[11], qw: w4, qx: x, qy: y, qz: z, frame: String::new() }),
                ..Place::default()
            };
            p.globals.insert("g".into(), vec![i as f32, 0.0]);
            p
        })
        .collect()
}

fn closures(w: &World) -> Vec<(Closure, bool)> {
    w.closures
        .iter()
        .map(|&(i, j, z, truth)| {
            let c = Closure {
                from_place: i as u64 + 1,
                to_place: j as u64 + 1,
                transform: z.matrix().to_vec(),
                inliers: 40,
                source: "test".into(),
                ..Closure::default()
            };
            (c, truth)
        })
        .collect()
}

#[test]
fn closures_are_decided_stored_and_the_same_after_a_restart() {
    let mut w = world(3, 80, 3);
    w.true_closures(40, 3);
    w.outliers(0.3, 4);
    let store: Arc<dyn Store> = Arc::new(MemStore::new());
    let e = open(store.clone());
    e.create_map("m", schema()).unwrap();
    e.add_places("m", places(&w)).unwrap();
    let cs = closures(&w);
    let added = e.add_closures("m", cs.iter().map(|(c, _)| c.clone()).collect(), None).unwrap();
    assert_eq!(added.len(), cs.len());
    let all = e.list_closures("m", "", None, 0, 1000).unwrap();
    let by_id: std::collections::HashMap<u64, ClosureState> = all.iter().map(|c| (c.id, c.state)).collect();
    let accepted_true =
        added.iter().zip(&cs).filter(|(a, (_, t))| *t && by_id[&a.id] == ClosureState::Accepted).count();
    let accepted_false =
        added.iter().zip(&cs).filter(|(a, (_, t))| !*t && by_id[&a.id] == ClosureState::Accepted).count();
    let trues = cs.iter().filter(|(_, t)| *t).count();
    assert_eq!(accepted_false, 0, "no outlier accepted");
    assert!(accepted_true as f64 >= 0.9 * trues as f64, "{accepted_true} of {trues} true closures accepted");
    // Seqs increase along the list; every closure's latest change is in the log.
    assert!(all.windows(2).all(|p| p[0].seq < p[1].seq));
    let a = e.alignment("m", "r1", "", 0).unwrap();
    assert_eq!(a.state, crate::model::AlignmentState::Aligned);
    let truth = w.frames[0].between(&w.frames[1]);
    let got = placedb_verify::se3::Iso::from_matrix(&a.transform).unwrap();
    assert!(truth.between(&got).angle().to_degrees() < 3.0);
    drop(e);
    let again = open(store.clone());
    assert_eq!(again.list_closures("m", "", None, 0, 1000).unwrap(), all, "restart keeps every state");
    assert_eq!(again.alignment("m", "r1", "", 0).unwrap().transform.len(), 16);
    // Deleting a place revokes its closures, in the delete's own commit.
    let victim = added.iter().zip(&cs).find(|(a, (_, t))| *t && by_id[&a.id] == ClosureState::Accepted).unwrap().0;
    again.delete_places("m", &[victim.from_place], None).unwrap();
    let after = again.list_closures("m", "", Some(ClosureState::Revoked), 0, 1000).unwrap();
    assert!(after.iter().any(|c| c.id == victim.id && c.gone), "{after:?}");
}

#[test]
fn bad_closures_are_refused_naming_the_field_and_nothing_is_written() {
    let mut w = world(2, 20, 5);
    w.true_closures(5, 5);
    let e = open(Arc::new(MemStore::new()));
    e.create_map("m", schema()).unwrap();
    e.add_places("m", places(&w)).unwrap();
    let good = Closure {
        from_place: 1,
        to_place: 25,
        transform: placedb_verify::se3::Iso::IDENTITY.matrix().to_vec(),
        ..Closure::default()
    };
    let cases = [
        (Closure { transform: vec![1.0; 15], ..good.clone() }, "closures[1].transform"),
        (Closure { transform: vec![2.0; 16], ..good.clone() }, "closures[1].transform"),
        (Closure { covariance: vec![-1.0; 36], ..good.clone() }, "closures[1].covariance"),
        (Closure { to_place: 1, ..good.clone() }, "closures[1].to_place"),
        (Closure { to_place: 999, ..good.clone() }, "closures[1].to_place"),
    ];
    for (bad, field) in cases {
        let err = e.add_closures("m", vec![good.clone(), bad], None).unwrap_err().to_string();
        assert!(err.contains(field), "{err}");
    }
    assert!(e.list_closures("m", "", None, 0, 0).unwrap().is_empty());
    let err = e.add_closures("m", vec![good.clone()], Some("r1")).unwrap_err().to_string();
    assert!(err.contains("own places"), "{err}");
}

#[test]
fn a_near_place_alignment_is_the_pose_graph_over_the_stored_tracks() {
    use placedb_verify::alignment::{align, align_near, Near};
    use placedb_verify::se3::Iso;
    let mut w = world(3, 120, 5);
    w.true_closures(50, 5);
    let cfg = ClosureConfig::default().with_defaults();
    let drift = cfg.drift("r1");
    // Distance along each trajectory as the engine measures it: over the stored poses.
    let mut along = vec![0.0; w.keyframes.len()];
    for i in 1..w.keyframes.len() {
        let (a, b) = (&w.keyframes[i - 1], &w.keyframes[i]);
        if a.traj == b.traj {
            along[i] = along[i - 1] + a.odom.t.iter().zip(&b.odom.t).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt();
        }
    }
    let mut inputs = w.inputs(drift, 5);
    for i in &mut inputs {
        i.c.from.along = along[i.from_place as usize];
        i.c.to.along = along[i.to_place as usize];
    }
    let mut tracks = w.tracks(drift);
    for t in tracks.values_mut() {
        t.along = t.ids.iter().map(|&id| along[id as usize]).collect();
    }
    // The engine, given the same closures in the same order.
    let e = open(Arc::new(MemStore::new()));
    e.create_map("m", schema()).unwrap();
    e.add_places("m", places(&w)).unwrap();
    let cs: Vec<Closure> = inputs
        .iter()
        .map(|i| Closure {
            from_place: i.from_place + 1,
            to_place: i.to_place + 1,
            transform: i.c.z.t.matrix().to_vec(),
            inliers: 40,
            source: "test".into(),
            ..Closure::default()
        })
        .collect();
    e.add_closures("m", cs, None).unwrap();
    let mut g = placedb_verify::loops::Graph::new(cfg.graph());
    inputs.into_iter().for_each(|i| g.add(i));
    g.refresh();
    let d = placedb_verify::decide::decide(&g);
    let (idx, kf) = w.keyframes.iter().enumerate().filter(|(_, k)| k.traj == 1).nth(100).unwrap();
    let near = Near { along: along[idx], pose: kf.odom };
    let solved = align_near(&g, &d, 1, 0, near, idx as u64, &tracks).frames.t.compose(&kf.odom);
    let averaged = align(&g, &d, 1, 0, Some(near)).frames.t.compose(&kf.odom);
    let a = e.alignment("m", "r1", "", idx as u64 + 1).unwrap();
    let got = Iso::from_matrix(&a.transform).unwrap().compose(&kf.odom);
    let off = |x: &Iso, y: &Iso| x.t.iter().zip(&y.t).map(|(p, q)| (p - q).powi(2)).sum::<f64>().sqrt();
    assert!(off(&solved, &averaged) > 0.01, "the two answers must differ for this test to tell them apart");
    assert!(off(&got, &solved) < 1e-3, "the engine's answer is {:.4} m from the pose graph's", off(&got, &solved));
    assert!(got.between(&solved).angle() < 1e-4);
}
