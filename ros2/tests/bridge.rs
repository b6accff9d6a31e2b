//! The live bridge end to end on this machine: the real server, the real
//! `placedb-ros2` binary, and a robot played by this test over real DDS (RustDDS on
//! loopback, a domain id of this test's own). Robot a's scans are in the map; robot b's
//! scans of the same route and its odometry, in a frame shifted by (−10, −5), go out on
//! ROS 2 topics; the test receives the closures the bridge publishes (PENDING, then
//! ACCEPTED) and the map → b/odom TF with b's true offset.

use placedb_client::pb;
use placedb_ros::msgs::{self, Stamped};
use placedb_ros::placedb_msgs::{LoopClosure, LOOP_CLOSURE};
use placedb_ros::poses::Iso;
use placedb_ros2::dds::{self, Node, Raw};
use placedb_tests::Server;
use placedb_verify::sim::{Rng, Terrain};
use std::io::BufRead;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

fn yaw_iso(x: f64, y: f64, yaw: f64) -> Iso {
    Iso::new([x, y, 0.0], [(yaw / 2.0).cos(), 0.0, 0.0, (yaw / 2.0).sin()])
}

/// Bounds on a hung run, not timings: each wait ends as soon as its event happens.
const WAIT: Duration = Duration::from_secs(90);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_robot_on_ros2_gets_its_closures_and_its_alignment_as_messages() {
    let server = Server::start().await;
    let client = server.client().await;
    let schema = pb::MapSchema {
        closures: Some(pb::ClosureConfig::default()),
        defaults: Some(pb::RerankDefaults { threshold: Some(8.0), ..Default::default() }),
        ..placedb_tests::scan_context_schema()
    };
    client.create_map("m", schema).await.unwrap();
    let mut rng = Rng::new(11);
    let terrain = Terrain::new(&mut rng);
    let stops: Vec<[f64; 3]> = (0..8).map(|i| [-105.0 + 30.0 * i as f64, 0.0, 0.0]).collect();
    let places = stops
        .iter()
        .enumerate()
        .map(|(i, &at)| {
            let p = yaw_iso(at[0], at[1], at[2]);
            pb::Place {
                robot_id: "a".into(),
                session_id: "s".into(),
                stamp_ns: 1 + i as i64,
                pose: Some(pb::Pose { x: p.t[0], y: p.t[1], qw: p.q[0], qz: p.q[3], ..Default::default() }),
                cloud: Some(pb::PointCloud { points: terrain.scan(&mut rng, at, 12_000), intensity: Vec::new() }),
                ..Default::default()
            }
        })
        .collect();
    client.add_places("m", places).await.unwrap();

    let domain = 1 + (std::process::id() % 200) as u16;
    let mut bridge = Command::new(env!("CARGO_BIN_EXE_placedb-ros2"))
        .args(["--server", server.grpc.as_str(), "--map", "m", "--robot", "b", "--session", "s"])
        .args(["--domain-id", &domain.to_string(), "--cloud-topic", "/b/points", "--odom-topic", "/b/odom"])
        .args(["--odom-frame", "b/odom", "--k", "3", "--tf-period-s", "0.2"])
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start placedb-ros2");
    let mut ready = String::new();
    std::io::BufReader::new(bridge.stdout.take().unwrap()).read_line(&mut ready).unwrap();
    assert!(ready.contains("placedb-ros2 ready"), "{ready:?}");

    let node = Node::new(domain).unwrap();
    let points = node.writer("/b/points", msgs::POINT_CLOUD2, dds::sensor_qos()).unwrap();
    let odom = node.writer("/b/odom", msgs::ODOMETRY, dds::sensor_qos()).unwrap();
    let closures = node.reader("/placedb/closures", LOOP_CLOSURE, dds::latched_qos(1000)).unwrap();
    let tf = node.reader("/tf", msgs::TF_MESSAGE, dds::tf_qos()).unwrap();

    // Robot b drives the same route 0.5 m aside; its odometry frame is the world shifted
    // by (−10, −5). Each scan goes out with odometry around its stamp, again until the
    // server has it (best effort may drop a message; the same message again is the
    // same keyframe, so nothing is stored twice).
    let t0 = 1_800_000_000_000_000_000i64;
    for (k, at) in stops.iter().enumerate().skip(1) {
        let q = [at[0] + 0.4, at[1] + 0.5, 0.0];
        let stamp = t0 + k as i64 * 5_000_000_000;
        let cloud = msgs::point_cloud2_cdr(stamp, "base_link", &terrain.scan(&mut rng, q, 10_000));
        let until = Instant::now() + WAIT;
        loop {
            for dt in [-500_000_000i64, 0, 500_000_000] {
                let pose = yaw_iso(q[0] - 10.0, q[1] - 5.0, 0.0);
                let s = Stamped { stamp_ns: stamp + dt, parent: "b/odom".into(), child: "base_link".into(), pose };
                odom.async_write(Raw(msgs::odometry_cdr(&s)), None).await.unwrap();
            }
            points.async_write(Raw(cloud.clone()), None).await.unwrap();
            let stored = client.get_map("m").await.unwrap().place_count;
            if stored >= 8 + k as u64 {
                break;
            }
            assert!(Instant::now() < until, "keyframe {k} never reached the server");
            tokio::time::sleep(Duration::from_millis(200)).await;
        }
    }
    assert_eq!(client.get_map("m").await.unwrap().place_count, 15, "one place per scan");

    // The closures, as a back end reads them: both endpoints, a transform, states.
    let mut seen: std::collections::HashMap<u64, Vec<LoopClosure>> = Default::default();
    let mut stream = closures.async_sample_stream();
    let deadline = tokio::time::Instant::now() + WAIT;
    while !seen.values().any(|v| v.iter().any(|c| c.state == 2)) {
        let s = tokio::time::timeout_at(deadline, stream.next()).await.expect("an ACCEPTED closure").unwrap().unwrap();
        let c = LoopClosure::from_cdr(&s.into_value().0).unwrap();
        seen.entry(c.id).or_default().push(c);
    }
    let accepted = seen.values().flatten().find(|c| c.state == 2).unwrap();
    assert_eq!((accepted.from.robot.as_str(), accepted.to.robot.as_str()), ("b", "a"), "{accepted:?}");
    assert!(accepted.from.stamp_ns > t0 && accepted.to.stamp_ns < 10, "the keyframes' own stamps: {accepted:?}");
    assert!(accepted.inliers > 0 && accepted.covariance[0] > 0.0, "{accepted:?}");
    // b's scan is 0.4 m ahead and 0.5 m to the left of a's place.
    let t = accepted.measurement.t;
    assert!((t[0] - 0.4).abs() < 0.3 && (t[1] - 0.5).abs() < 0.3, "{t:?}");

    // The alignment: map → b/odom with b's frame offset.
    let mut stream = tf.async_sample_stream();
    let tf_msg = loop {
        let s = tokio::time::timeout_at(deadline, stream.next()).await.expect("the alignment's TF").unwrap().unwrap();
        let v = msgs::tf_message(&s.into_value().0).unwrap();
        if let Some(t) = v.into_iter().find(|t| t.child == "b/odom") {
            break t;
        }
    };
    assert_eq!(tf_msg.parent, "map");
    let off = tf_msg.pose.t;
    assert!((off[0] - 10.0).abs() < 0.5 && (off[1] - 5.0).abs() < 0.5, "b's frame offset {off:?}");
    bridge.kill().ok();
    bridge.wait().ok();
}
