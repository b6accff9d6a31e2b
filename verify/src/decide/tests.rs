//! Decisions on simulated worlds: pending reasons, the temporal rule, a near-place alignment.

use super::*;
use crate::loop_sim::{true_drift, world};
use crate::loops::{Config, Graph};

#[test]
fn a_lone_pair_below_min_group_stays_pending_with_a_reason() {
    let mut w = world(2, 60, 5);
    w.true_closures(2, 5);
    let mut g = Graph::new(Config::default());
    w.inputs(true_drift(), 5).into_iter().for_each(|i| g.add(i));
    g.refresh();
    let d = decide(&g);
    assert!(!d.states.is_empty());
    for (state, why) in d.states.values() {
        assert_eq!(*state, State::Pending);
        assert!(why.contains("are needed"), "{why}");
    }
}

#[test]
fn temporal_closures_wait_for_later_keyframes() {
    let mut w = world(2, 160, 6);
    w.true_closures(40, 6);
    let mut g = Graph::new(Config::default());
    for mut i in w.inputs(true_drift(), 6) {
        i.temporal = true;
        g.add(i);
    }
    g.refresh();
    let d = decide(&g);
    let pending = d.states.values().filter(|s| s.0 == State::Pending).count();
    let accepted = d.states.values().filter(|s| s.0 == State::Accepted).count();
    // The last keyframes of each encounter have no 3 later ones yet.
    assert!(pending >= 3 && accepted > pending, "{accepted} accepted, {pending} pending");
    assert!(d.states.values().any(|s| s.1.contains("later keyframes")));
}

#[test]
fn the_alignment_of_a_near_place_carries_the_drift_to_it() {
    let mut w = world(2, 200, 8);
    w.true_closures(60, 8);
    let mut g = Graph::new(Config::default());
    w.inputs(true_drift(), 8).into_iter().for_each(|i| g.add(i));
    g.refresh();
    let d = decide(&g);
    let global = crate::alignment::align(&g, &d, 1, 0, None);
    let kf = w.keyframes.iter().filter(|k| k.traj == 1).nth(100).unwrap();
    let near = crate::alignment::Near { along: kf.along, pose: kf.odom };
    let local = crate::alignment::align(&g, &d, 1, 0, Some(near));
    assert_eq!(local.state, crate::alignment::AlignState::Aligned);
    // Truth at that place: robot 0's frame from the world, times the place's world pose
    // over its odometry pose.
    let truth = w.frames[0].inverse().compose(&kf.truth).compose(&kf.odom.inverse());
    let err_local = truth.between(&local.frames.t);
    let err_global = truth.between(&global.frames.t);
    assert!(err_local.t.iter().map(|x| x * x).sum::<f64>().sqrt() < 1.0, "{err_local:?}");
    assert!(local.frames.cov[35] > 0.0 && global.closures.len() == local.closures.len());
    let _ = err_global;
}
