//! The bandwidth budget through the real server (docs/budget.md): robots on their own
//! Localize streams send deferred keyframes (globals and pose only); the server asks
//! each robot, on its own stream, for the features of the chosen pairs' places only,
//! verifies a true revisit once both are in, drops and counts a request nobody answers,
//! refuses a robot's token uploading another robot's features, and keeps everything
//! acknowledged across `kill -9`.

use placedb_client::{channel, pb, Client};
use placedb_tests::{random_vec, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::time::Duration;
use tokio::sync::mpsc;
use tonic::Code;

const LD: usize = 8;
const ADMIN: &str = "admin-token-for-tests-0123456789";
/// A bound on a hung exchange, not a timing assertion.
const WAIT: Duration = Duration::from_secs(30);

fn schema() -> pb::MapSchema {
    schema_at(0)
}

/// The map with `uplink_bytes_per_s` per robot (0: no limit).
fn schema_at(uplink_bytes_per_s: u64) -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![channel("g", 8, pb::Metric::L2)],
        lidar: Some(pb::LocalSchema { descriptor_dim: LD as u32, keypoint_dim: 3, ..Default::default() }),
        defaults: Some(pb::RerankDefaults { threshold: Some(20.0), ..Default::default() }),
        budget: Some(pb::BandwidthBudget { verifications_per_period: 1, period_s: 0.1, uplink_bytes_per_s }),
        ..Default::default()
    }
}

/// Random LiDAR features: 60 keypoints within ±30 m.
fn features(rng: &mut StdRng) -> pb::LocalFeatures {
    pb::LocalFeatures {
        keypoints: (0..60 * 3).map(|_| rng.random_range(-30.0..30.0)).collect(),
        descriptors: random_vec(rng, 60 * LD),
        ..Default::default()
    }
}

const YAW: f64 = 0.5;
const T: [f64; 3] = [2.0, -1.0, 0.2];

/// The same landmarks seen from a pose moved by (YAW, T): q = Rᵀ (p − t).
fn revisit(rng: &mut StdRng, f: &pb::LocalFeatures) -> pb::LocalFeatures {
    let (c, s) = (YAW.cos(), YAW.sin());
    let mut out = pb::LocalFeatures::default();
    for i in 0..f.keypoints.len() / 3 {
        let d: [f64; 3] = std::array::from_fn(|k| f.keypoints[3 * i + k] as f64 - T[k]);
        let q = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
        out.keypoints.extend(q.iter().map(|x| (*x + rng.random_range(-0.02..0.02)) as f32));
        out.descriptors.extend(f.descriptors[i * LD..(i + 1) * LD].iter().map(|x| x + rng.random_range(-0.01..0.01)));
    }
    out
}

fn keyframe(robot: &str, global: Vec<f32>, stamp: i64) -> pb::Place {
    pb::Place {
        robot_id: robot.into(),
        stamp_ns: stamp,
        global_descriptors: [("g".to_string(), pb::Vector { values: global })].into(),
        pose: Some(pb::Pose { qw: 1.0, ..Default::default() }),
        locals_deferred: true,
        ..Default::default()
    }
}

/// One robot's Localize stream, its answers split from the budget's pushes.
struct Robot {
    tx: mpsc::Sender<pb::LocalizeRequest>,
    answers: mpsc::UnboundedReceiver<Result<pb::LocalizeResponse, tonic::Status>>,
    pushes: mpsc::UnboundedReceiver<pb::LocalizeResponse>,
}

impl Robot {
    async fn open(client: &Client) -> Robot {
        let (tx, rx) = mpsc::channel(16);
        let mut stream = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
        let (atx, answers) = mpsc::unbounded_channel();
        let (ptx, pushes) = mpsc::unbounded_channel();
        tokio::spawn(async move {
            loop {
                match stream.message().await {
                    Ok(Some(r)) if !r.wanted.is_empty() || (r.for_place != 0 && r.place_id == 0) => {
                        let _ = ptx.send(r);
                    }
                    Ok(Some(r)) => drop(atx.send(Ok(r))),
                    Ok(None) => break,
                    Err(s) => {
                        let _ = atx.send(Err(s));
                        break;
                    }
                }
            }
        });
        Robot { tx, answers, pushes }
    }

    async fn send(&mut self, req: pb::LocalizeRequest) -> Result<pb::LocalizeResponse, tonic::Status> {
        self.tx.send(req).await.unwrap();
        tokio::time::timeout(WAIT, self.answers.recv()).await.expect("an answer").expect("stream open")
    }

    async fn add(&mut self, place: pb::Place, k: u32) -> pb::LocalizeResponse {
        let query = pb::QueryRequest { map: "m".into(), k, ..Default::default() };
        self.send(pb::LocalizeRequest {
            keyframe: Some(place),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        })
        .await
        .unwrap()
    }

    async fn upload(
        &mut self,
        place_id: u64,
        lidar: &pb::LocalFeatures,
    ) -> Result<pb::LocalizeResponse, tonic::Status> {
        let locals = vec![pb::PlaceLocals { place_id, vision: None, lidar: Some(lidar.clone()) }];
        let query = pb::QueryRequest { map: "m".into(), ..Default::default() };
        self.send(pb::LocalizeRequest { keyframe: None, query: Some(query), add: false, locals, ..Default::default() })
            .await
    }

    async fn push(&mut self) -> pb::LocalizeResponse {
        tokio::time::timeout(WAIT, self.pushes.recv()).await.expect("a push from the budget").expect("stream open")
    }
}

async fn metric(s: &Server, line: &str) -> Option<f64> {
    let (_, text) = s.http("GET", "/metrics", None).await;
    text.lines().find_map(|l| l.strip_prefix(line)).and_then(|v| v.trim().parse().ok())
}

/// Robot a's three deferred places, one of which robot b revisits (its keyframe's
/// global is near a1's; k 1 makes (b1, a1) the only candidate pair).
struct Scene {
    a: Vec<(u64, pb::LocalFeatures)>,
    b1: u64,
    b1_lidar: pb::LocalFeatures,
}

#[tokio::test]
async fn a_deferred_place_gets_its_features_only_when_asked_and_the_revisit_is_verified() {
    let s = Server::start().await;
    let client = s.client().await;
    client.create_map("m", schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(25);
    let (mut ra, mut rb) = (Robot::open(&client).await, Robot::open(&client).await);
    let sc = scene_with(&client, &mut ra, &mut rb, &mut rng).await;
    let stored = client.get_place("m", sc.a[0].0).await.unwrap();
    assert!(stored.locals_deferred && stored.lidar.is_none(), "stored without features: {stored:?}");

    // Each robot is asked, on its own stream, for its own place of the chosen pair.
    let wa = ra.push().await;
    assert_eq!(wa.wanted.iter().map(|w| w.place_id).collect::<Vec<_>>(), vec![sc.a[0].0]);
    let wb = rb.push().await;
    assert_eq!(wb.wanted.iter().map(|w| w.place_id).collect::<Vec<_>>(), vec![sc.b1]);
    let ack = ra.upload(sc.a[0].0, &sc.a[0].1).await.unwrap();
    assert!(ack.wanted.is_empty() && ack.for_place == 0 && ack.hits.is_empty(), "an upload's ack: {ack:?}");
    rb.upload(sc.b1, &sc.b1_lidar).await.unwrap();

    let verified = rb.push().await;
    assert_eq!(verified.for_place, sc.b1);
    let hit = &verified.hits[0];
    assert_eq!(hit.place_id, sc.a[0].0);
    assert!(hit.is_match && hit.inliers_lidar >= 40, "{hit:?}");
    // The transform b1 -> a1 is the revisit's (YAW, T).
    let m = &hit.rigid_transform;
    assert!((m[3] - T[0]).abs() < 0.1 && (m[7] - T[1]).abs() < 0.1, "{m:?}");
    assert!((m[4].atan2(m[0]) - YAW).abs() < 0.01, "{m:?}");

    // Stored with the place; the places nobody's pair needed were never asked for.
    let a1 = client.get_place("m", sc.a[0].0).await.unwrap();
    assert!(!a1.locals_deferred);
    assert_eq!(a1.lidar.unwrap().descriptors, sc.a[0].1.descriptors);
    for (id, _) in &sc.a[1..] {
        assert!(client.get_place("m", *id).await.unwrap().locals_deferred, "place {id} was never asked for");
    }
    assert_eq!(metric(&s, "placedb_locals_requests_total{map=\"m\"}").await, Some(2.0));
    assert_eq!(metric(&s, "placedb_budget_succeeded_total{map=\"m\"}").await, Some(1.0));
    // Bytes by robot and part: a's uploads are local bytes, its keyframes global ones.
    let local = metric(&s, "placedb_robot_bytes_received_total{map=\"m\",robot=\"a\",part=\"local\"}").await.unwrap();
    let global = metric(&s, "placedb_robot_bytes_received_total{map=\"m\",robot=\"a\",part=\"global\"}").await.unwrap();
    assert!(local >= (60 * (3 + LD) * 4) as f64, "one upload of 60 keypoints: {local}");
    assert!(global >= (3 * 8 * 4) as f64 && global < local, "three keyframes' globals: {global}");
    assert!(metric(&s, "placedb_robot_bytes_sent_total{map=\"m\",robot=\"b\"}").await.unwrap() > 0.0);
    let (_, stats) = s.http_json("GET", "/v1/maps/m/stats", None).await;
    assert_eq!(stats["robot_bytes"]["a"]["received_local"].as_f64(), Some(local), "{stats}");
}

async fn scene_with(_client: &Client, ra: &mut Robot, rb: &mut Robot, rng: &mut StdRng) -> Scene {
    let mut a = Vec::new();
    let mut first = Vec::new();
    for i in 0..3 {
        let f = features(rng);
        let g = random_vec(rng, 8);
        if i == 0 {
            first = g.clone();
        }
        let r = ra.add(keyframe("a", g, 1_000 + i), 3).await;
        assert_eq!(r.for_place, r.place_id, "a keyframe's answer is about the keyframe");
        a.push((r.place_id, f));
    }
    let near: Vec<f32> = first.iter().map(|x| x + 0.01).collect();
    let b1_lidar = revisit(rng, &a[0].1);
    let r = rb.add(keyframe("b", near, 5_000), 1).await;
    assert_eq!(r.hits.len(), 1);
    assert_eq!(r.hits[0].place_id, a[0].0, "the global stage finds a1");
    assert!(r.closures.is_empty() && r.hits[0].rigid_transform.is_empty(), "not verified yet: {:?}", r.hits[0]);
    Scene { a, b1: r.place_id, b1_lidar }
}

#[tokio::test]
async fn an_unanswered_request_is_dropped_and_counted() {
    let s = Server::start().await;
    let client = s.client().await;
    client.create_map("m", schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(26);
    let (mut ra, mut rb) = (Robot::open(&client).await, Robot::open(&client).await);
    let sc = scene_with(&client, &mut ra, &mut rb, &mut rng).await;
    assert_eq!(ra.push().await.wanted[0].place_id, sc.a[0].0);
    assert_eq!(rb.push().await.wanted[0].place_id, sc.b1);
    // Neither robot answers: after 3 periods (at least 5 s) both requests are dropped.
    let dropped = "placedb_locals_requests_dropped_total{map=\"m\"}";
    let deadline = tokio::time::Instant::now() + WAIT;
    while metric(&s, dropped).await != Some(2.0) {
        assert!(tokio::time::Instant::now() < deadline, "dropped: {:?}", metric(&s, dropped).await);
        // A poll interval, not a timing assumption: the streams' own timers run the periods.
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // The pair went with them: a late upload is stored, and nothing is verified.
    rb.upload(sc.b1, &sc.b1_lidar).await.unwrap();
    assert!(!client.get_place("m", sc.b1).await.unwrap().locals_deferred);
    assert_eq!(metric(&s, "placedb_budget_verified_total{map=\"m\"}").await, Some(0.0));
}

#[tokio::test]
async fn a_robot_token_uploads_only_its_own_places_features_and_bad_uploads_are_refused() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("m", schema()).await.unwrap();
    let (ta, tb) = (s.register_robot(ADMIN, "m", "a").await, s.register_robot(ADMIN, "m", "b").await);
    let (ca, cb) = (s.client().await.with_token(&ta).unwrap(), s.client().await.with_token(&tb).unwrap());
    let mut rng = StdRng::seed_from_u64(27);
    let (mut ra, mut rb) = (Robot::open(&ca).await, Robot::open(&cb).await);
    let sc = scene_with(&admin, &mut ra, &mut rb, &mut rng).await;

    let err = ra.upload(sc.b1, &sc.b1_lidar).await.unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied, "{err:?}");
    assert!(err.message().contains("locals[0].place_id"), "{}", err.message());
    assert!(admin.get_place("m", sc.b1).await.unwrap().locals_deferred, "nothing stored");

    // Other refusals, each on a fresh stream (a failed message ends its stream).
    let mut ra = Robot::open(&ca).await;
    let mut bad = sc.a[0].1.clone();
    bad.descriptors.pop();
    let err = ra.upload(sc.a[0].0, &bad).await.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument, "{err:?}");
    assert!(err.message().contains("locals[0]"), "{}", err.message());
    // A place that is not (or no longer) in the map: acknowledged, nothing stored.
    let mut ra = Robot::open(&ca).await;
    let ack = ra.upload(999, &sc.a[0].1).await.unwrap();
    assert!(ack.wanted.is_empty() && ack.for_place == 0, "{ack:?}");
    assert!(admin.get_place("m", 999).await.is_err());
    let mut ra = Robot::open(&ca).await;
    let mut both = keyframe("a", random_vec(&mut rng, 8), 7);
    both.lidar = Some(sc.a[0].1.clone());
    let query = pb::QueryRequest { map: "m".into(), ..Default::default() };
    let err = ra
        .send(pb::LocalizeRequest {
            keyframe: Some(both),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        })
        .await;
    let err = err.unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("keyframe.locals_deferred"), "{}", err.message());
    assert!(admin.get_place("m", sc.a[0].0).await.unwrap().locals_deferred, "nothing stored");
}

#[tokio::test]
async fn a_restart_in_the_middle_of_an_exchange_loses_nothing_acknowledged() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let s = Server::start_in(&dir, &[]).await;
    let client = s.client().await;
    client.create_map("m", schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(28);
    let (mut ra, mut rb) = (Robot::open(&client).await, Robot::open(&client).await);
    let sc = scene_with(&client, &mut ra, &mut rb, &mut rng).await;
    assert_eq!(ra.push().await.wanted[0].place_id, sc.a[0].0);
    ra.upload(sc.a[0].0, &sc.a[0].1).await.unwrap();
    // a's upload is acknowledged; b's request is still open when the server dies.
    s.kill9().await;

    let s = Server::start_in(&dir, &[]).await;
    let client = s.client().await;
    let a1 = client.get_place("m", sc.a[0].0).await.unwrap();
    assert!(!a1.locals_deferred && a1.lidar.unwrap().descriptors == sc.a[0].1.descriptors);
    let b1 = client.get_place("m", sc.b1).await.unwrap();
    assert!(b1.locals_deferred, "b1 is there, still waiting for its features");
    // The exchange goes on: b's next keyframe pairs with a1, whose features are in.
    let mut rb = Robot::open(&client).await;
    let near: Vec<f32> = b1.global_descriptors["g"].values.clone();
    let r = rb.add(keyframe("b", near, 6_000), 1).await;
    assert_eq!(r.hits[0].place_id, sc.a[0].0);
    let w = rb.push().await;
    assert_eq!(w.wanted.iter().map(|w| w.place_id).collect::<Vec<_>>(), vec![r.place_id], "a1 is not asked again");
    rb.upload(r.place_id, &sc.b1_lidar).await.unwrap();
    let v = rb.push().await;
    assert_eq!((v.for_place, v.hits[0].place_id, v.hits[0].is_match), (r.place_id, sc.a[0].0, true));
}

#[tokio::test]
async fn a_link_slower_than_a_keyframe_per_period_is_still_asked_once_its_bytes_add_up() {
    // 200 KB/s at 0.1 s periods: 20 KB a period, less than the 64 KB a keyframe is taken
    // to be before the first upload. The bucket fills over a few periods, then asks.
    let s = Server::start().await;
    let client = s.client().await;
    client.create_map("m", schema_at(200_000)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(29);
    let (mut ra, mut rb) = (Robot::open(&client).await, Robot::open(&client).await);
    let sc = scene_with(&client, &mut ra, &mut rb, &mut rng).await;
    assert_eq!(ra.push().await.wanted[0].place_id, sc.a[0].0);
    assert_eq!(rb.push().await.wanted[0].place_id, sc.b1);
}

#[tokio::test]
async fn a_robot_that_reconnects_is_asked_again_and_a_deleted_place_is_acknowledged() {
    let s = Server::start().await;
    let client = s.client().await;
    client.create_map("m", schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(30);
    let (mut ra, mut rb) = (Robot::open(&client).await, Robot::open(&client).await);
    let sc = scene_with(&client, &mut ra, &mut rb, &mut rng).await;
    assert_eq!(ra.push().await.wanted[0].place_id, sc.a[0].0);
    assert_eq!(rb.push().await.wanted[0].place_id, sc.b1);
    rb.upload(sc.b1, &sc.b1_lidar).await.unwrap();
    // a's link drops before it answers; its next stream's first message gets the request again.
    drop(ra);
    let mut ra = Robot::open(&client).await;
    ra.add(keyframe("a", random_vec(&mut rng, 8), 2_000), 1).await;
    let again = ra.push().await;
    assert!(again.wanted.iter().any(|w| w.place_id == sc.a[0].0), "{again:?}");
    ra.upload(sc.a[0].0, &sc.a[0].1).await.unwrap();
    let v = rb.push().await;
    assert_eq!((v.for_place, v.hits[0].is_match), (sc.b1, true));
    // A place deleted while its robot holds a request: the upload is acknowledged and
    // the stream goes on.
    client.delete_places("m", vec![sc.a[1].0]).await.unwrap();
    let ack = ra.upload(sc.a[1].0, &sc.a[1].1).await.unwrap();
    assert!(ack.wanted.is_empty() && ack.for_place == 0, "{ack:?}");
    ra.add(keyframe("a", random_vec(&mut rng, 8), 3_000), 1).await;
}
