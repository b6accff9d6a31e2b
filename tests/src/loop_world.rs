//! The simulated multi-robot world of `verify::loop_sim` as the wire sees it: its
//! keyframes as places with their odometry poses, its closures as `Closure` messages.

use placedb_client::pb;
use placedb_verify::loop_sim::World;

/// The world's keyframes as places `r0`, `r1`, … (session `s`), ids 1, 2, … in order,
/// poses in each robot's own frame, a 2-d channel `g`.
pub fn places(w: &World) -> Vec<pb::Place> {
    w.keyframes
        .iter()
        .enumerate()
        .map(|(i, k)| {
            let [qw, qx, qy, qz] = k.odom.quaternion();
            let [x, y, z] = k.odom.t;
            pb::Place {
                id: i as u64 + 1,
                robot_id: format!("r{}", k.traj),
                session_id: "s".into(),
                stamp_ns: 1 + k.stamp,
                pose: Some(pb::Pose { x, y, z, qw, qx, qy, qz, frame: String::new() }),
                global_descriptors: [("g".to_string(), pb::Vector { values: vec![i as f32, 0.0] })].into(),
                ..Default::default()
            }
        })
        .collect()
}

/// The world's closures between those places, each with whether it is true.
pub fn closures(w: &World) -> Vec<(pb::Closure, bool)> {
    w.closures
        .iter()
        .map(|&(i, j, z, truth)| {
            let c = pb::Closure {
                from_place: i as u64 + 1,
                to_place: j as u64 + 1,
                transform: z.matrix().to_vec(),
                inliers: 40,
                source: "test".into(),
                ..Default::default()
            };
            (c, truth)
        })
        .collect()
}
