//! The pose graph against the simulated world's ground truth: its estimate of a place is
//! within its own covariance, and closer to the truth than the weighted average it
//! replaces, over many seeds.

use super::*;
use crate::alignment::{align, align_near, AlignState, Near};
use crate::decide::decide;
use crate::loop_sim::{true_drift, world};
use crate::loops::Config;

fn error(est: &Iso, truth: &Iso) -> (f64, f64) {
    let e = truth.between(est);
    (e.angle().to_degrees(), e.t.iter().map(|x| x * x).sum::<f64>().sqrt())
}

#[test]
fn a_place_is_found_within_its_covariance_and_closer_than_by_averaging() {
    let (mut nees_ok, mut runs) = (0, 0);
    let (mut sum_graph, mut sum_avg) = (0.0, 0.0);
    for seed in 1..=12u64 {
        let mut w = world(3, 160, seed);
        w.true_closures(60, seed);
        let mut g = Graph::new(Config::default());
        w.inputs(true_drift(), seed).into_iter().for_each(|i| g.add(i));
        g.refresh();
        let d = decide(&g);
        let tracks = w.tracks(true_drift());
        for traj in [1, 2] {
            for nth in [80, 159] {
                let (idx, kf) = w.keyframes.iter().enumerate().filter(|(_, k)| k.traj == traj).nth(nth).unwrap();
                let near = Near { along: kf.along, pose: kf.odom };
                let avg = align(&g, &d, traj, 0, Some(near));
                let solved = align_near(&g, &d, traj, 0, near, idx as u64, &tracks);
                if solved.state != AlignState::Aligned {
                    continue;
                }
                // Truth: the place's pose in robot 0's frame, over its odometry pose.
                let truth_pose = w.frames[0].inverse().compose(&kf.truth);
                let est = solved.frames.t.compose(&kf.odom);
                let (r, t) = error(&est, &truth_pose);
                sum_graph += t + r;
                let (ra, ta) = error(&avg.frames.t.compose(&kf.odom), &truth_pose);
                sum_avg += ta + ra;
                // NEES of the place's pose: the alignment's covariance moved back through the pose.
                let cov = se3::sandwich(&kf.odom.inverse().adjoint(), &solved.frames.cov);
                let xi = se3::log(&truth_pose.between(&est));
                let nees = se3::mahalanobis2(&xi, &cov).unwrap();
                nees_ok += usize::from(nees < crate::pcm::chi2_6(0.999));
                runs += 1;
                assert!(!solved.closures.is_empty());
            }
        }
    }
    assert!(runs >= 40, "{runs} alignments");
    assert!(nees_ok * 10 >= runs * 9, "NEES within χ²₆(0.999) in {nees_ok} of {runs}");
    assert!(sum_graph < 0.8 * sum_avg, "pose graph {sum_graph:.2} against averaging {sum_avg:.2} (° + m, summed)");
}

#[test]
fn a_place_off_its_track_or_a_track_missing_gives_nothing() {
    let mut w = world(2, 120, 3);
    w.true_closures(40, 3);
    let mut g = Graph::new(Config::default());
    w.inputs(true_drift(), 3).into_iter().for_each(|i| g.add(i));
    g.refresh();
    let d = decide(&g);
    let tracks = w.tracks(true_drift());
    let pairs: Vec<_> = d.pairs.iter().filter_map(|(&k, p)| p.accepted().map(|h| (k, h.members.clone()))).collect();
    let init: BTreeMap<Traj, Iso> = [(0, Iso::IDENTITY), (1, align(&g, &d, 1, 0, None).frames.t)].into();
    assert!(solve(&g, &pairs, &tracks, &init, 0, 1, 10_000).is_none());
    let mut short = tracks.clone();
    short.remove(&0);
    assert!(solve(&g, &pairs, &short, &init, 0, 1, 130).is_none());
    assert!(solve(&g, &pairs, &tracks, &init, 0, 1, 130).is_some());
}
