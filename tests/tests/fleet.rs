//! Several robots on one map: tokens and permissions, the live map stream, and SLAM
//! sessions finding inter-robot loop closures, all through the real server.

use placedb_client::{pb, Client};
use placedb_tests::{random_vec, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::collections::{BTreeMap, HashMap};
use tokio_stream::StreamExt;
use tonic::Code;

const ADMIN: &str = "admin-token-for-tests-0123456789";

async fn register(s: &Server, map: &str, robot: &str) -> String {
    let (status, v) = s
        .http_as(ADMIN, "POST", &format!("/v1/maps/{map}/robots"), Some(&format!("{{\"robot_id\":\"{robot}\"}}")))
        .await;
    assert_eq!(status, 201, "{v}");
    v["token"].as_str().unwrap().to_string()
}

fn keyframe(rng: &mut StdRng, robot: &str, stamp: i64) -> pb::Place {
    pb::Place {
        robot_id: robot.into(),
        stamp_ns: stamp,
        global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, 16) })].into(),
        ..Default::default()
    }
}

#[tokio::test]
async fn tokens_and_permissions() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let anon = s.client().await;
    assert_eq!(anon.list_maps().await.unwrap_err().code(), Some(Code::Unauthenticated));
    let admin = anon.with_token(ADMIN).unwrap();
    admin.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    admin.create_map("other", schema(16, pb::Metric::Cosine)).await.unwrap();

    let ta = register(&s, "m", "rover-a").await;
    let tb = register(&s, "m", "rover-b").await;
    let (status, _) = s.http_as(ADMIN, "POST", "/v1/maps/m/robots", Some("{\"robot_id\":\"rover-a\"}")).await;
    assert_eq!(status, 409, "a robot is registered once");
    let (_, v) = s.http_as(ADMIN, "GET", "/v1/maps/m/robots", None).await;
    assert_eq!(v["robots"].as_array().unwrap().len(), 2);
    assert!(!v.to_string().contains(&ta[ta.len() - 10..]), "tokens are never listed");

    let a = anon.with_token(&ta).unwrap();
    let b = anon.with_token(&tb).unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let ids = a.add_places("m", vec![keyframe(&mut rng, "rover-a", 1)]).await.unwrap().ids;
    let e =
        a.add_places("m", vec![keyframe(&mut rng, "rover-a", 2), keyframe(&mut rng, "rover-b", 3)]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::PermissionDenied));
    assert!(e.to_string().contains("places[1].robot_id"), "{e}");
    assert_eq!(b.delete_places("m", ids.clone()).await.unwrap_err().code(), Some(Code::PermissionDenied));
    assert_eq!(b.get_place("m", ids[0]).await.unwrap().robot_id, "rover-a", "robots read the whole map");
    assert_eq!(a.get_map("other").await.unwrap_err().code(), Some(Code::PermissionDenied));
    assert_eq!(a.create_map("x", schema(4, pb::Metric::L2)).await.unwrap_err().code(), Some(Code::PermissionDenied));
    assert_eq!(
        anon.with_token("pdb1_6d_00_00").unwrap().get_map("m").await.unwrap_err().code(),
        Some(Code::Unauthenticated)
    );

    // REST is admin-only.
    assert_eq!(s.http("GET", "/v1/maps", None).await.0, 401);
    assert_eq!(s.http_as(&ta, "GET", "/v1/maps", None).await.0, 403);
    assert_eq!(s.http("GET", "/healthz", None).await.0, 200);

    // Revocation takes effect at once; only the map's own state changed.
    assert_eq!(s.http_as(ADMIN, "DELETE", "/v1/maps/m/robots/rover-a", None).await.0, 200);
    assert_eq!(a.get_map("m").await.unwrap_err().code(), Some(Code::Unauthenticated));
    assert_eq!(a.delete_places("m", ids).await.unwrap_err().code(), Some(Code::Unauthenticated));
    assert_eq!(admin.get_map("m").await.unwrap().place_count, 1);
}

/// Reads events until `n` have arrived.
async fn take(stream: &mut tonic::Streaming<pb::MapEvent>, n: usize) -> Vec<pb::MapEvent> {
    let mut out = Vec::new();
    while out.len() < n {
        out.push(stream.next().await.expect("stream open").expect("event"));
    }
    out
}

#[tokio::test]
async fn watch_replays_then_streams_every_change_once_across_reconnects() {
    let s = Server::start().await;
    let c = s.client().await;
    c.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(2);
    let first =
        c.add_places("m", (0..30).map(|i| keyframe(&mut rng, ["a", "b"][i % 2], i as i64)).collect()).await.unwrap();
    c.delete_places("m", vec![first.ids[0]]).await.unwrap();

    let mut all = c.watch(pb::WatchRequest { map: "m".into(), ..Default::default() }).await.unwrap();
    let mut only_b = c
        .watch(pb::WatchRequest {
            map: "m".into(),
            robots: vec!["b".into()],
            omit_local_features: true,
            ..Default::default()
        })
        .await
        .unwrap();
    // Concurrent writers while the subscribers replay.
    let writers: Vec<_> = (0..3)
        .map(|w| {
            let c = c.clone();
            tokio::spawn(async move {
                let mut rng = StdRng::seed_from_u64(100 + w);
                for k in 0..10 {
                    c.add_places("m", vec![keyframe(&mut rng, ["a", "b"][(k % 2) as usize], 1000 + k)]).await.unwrap();
                }
            })
        })
        .collect();
    let head = take(&mut all, 20).await;
    drop(all); // disconnect mid-stream, resume from the last seq seen
    let resume = head.last().unwrap().seq;
    let mut again =
        c.watch(pb::WatchRequest { map: "m".into(), after_seq: resume, ..Default::default() }).await.unwrap();
    for w in writers {
        w.await.unwrap();
    }
    let total = 30 + 1 + 30;
    let tail = take(&mut again, total - 20).await;
    let seqs: Vec<u64> = head.iter().chain(&tail).map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=total as u64).collect::<Vec<_>>(), "every seq once, in order");
    let deleted: Vec<&pb::MapEvent> =
        head.iter().chain(&tail).filter(|e| e.kind == pb::EventKind::EventDeleted as i32).collect();
    assert_eq!(deleted.len(), 1);
    assert_eq!(deleted[0].place.as_ref().unwrap().id, first.ids[0]);
    let added = head.iter().chain(&tail).filter(|e| e.kind == pb::EventKind::EventAdded as i32).count();
    assert_eq!(added, 60);

    let b_events = take(&mut only_b, 30).await;
    assert!(b_events.iter().all(|e| e.place.as_ref().unwrap().robot_id == "b"));
    assert!(b_events.windows(2).all(|w| w[0].seq < w[1].seq));
    assert!(b_events.iter().all(|e| e.place.as_ref().unwrap().vision.is_none()), "local features omitted");
}

/// A smooth field of 16-d descriptors over the plane: nearby positions look alike,
/// positions a few cells apart do not.
struct Field(HashMap<(i64, i64), Vec<f32>>, StdRng);

impl Field {
    const CELL: f64 = 10.0;
    fn corner(&mut self, i: i64, j: i64) -> Vec<f32> {
        let Field(corners, rng) = self;
        corners.entry((i, j)).or_insert_with(|| random_vec(rng, 16)).clone()
    }
    fn at(&mut self, x: f64, y: f64) -> Vec<f32> {
        let (fx, fy) = (x / Self::CELL, y / Self::CELL);
        let (i, j) = (fx.floor() as i64, fy.floor() as i64);
        let (tx, ty) = ((fx - i as f64) as f32, (fy - j as f64) as f32);
        let (c00, c10, c01, c11) =
            (self.corner(i, j), self.corner(i + 1, j), self.corner(i, j + 1), self.corner(i + 1, j + 1));
        (0..16)
            .map(|k| {
                (1.0 - tx) * (1.0 - ty) * c00[k]
                    + tx * (1.0 - ty) * c10[k]
                    + (1.0 - tx) * ty * c01[k]
                    + tx * ty * c11[k]
            })
            .collect()
    }
}

#[tokio::test]
async fn four_robots_find_each_other_only_where_their_paths_overlap() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("fleet", schema(16, pb::Metric::Cosine)).await.unwrap();
    let mut watch = admin
        .watch(pb::WatchRequest { map: "fleet".into(), omit_local_features: true, ..Default::default() })
        .await
        .unwrap();

    // a and b drive the same 100 m road in opposite directions; c and d are far away.
    let mut field = Field(HashMap::new(), StdRng::seed_from_u64(3));
    let steps = 50;
    let path = |robot: &str, k: usize| -> (f64, f64) {
        match robot {
            "a" => (2.0 * k as f64, 0.0),
            "b" => (100.0 - 2.0 * k as f64 - 0.5, 0.0),
            "c" => (2.0 * k as f64, 500.0),
            _ => (2.0 * k as f64, 1000.0),
        }
    };
    let mut sessions = Vec::new();
    for robot in ["a", "b", "c", "d"] {
        let token = register(&s, "fleet", robot).await;
        let client = s.client().await.with_token(&token).unwrap();
        let frames: Vec<pb::LocalizeRequest> = (0..steps)
            .map(|k| {
                let (x, y) = path(robot, k);
                pb::LocalizeRequest {
                    keyframe: Some(pb::Place {
                        robot_id: robot.into(),
                        session_id: format!("{robot}-1"),
                        stamp_ns: k as i64 * 1_000_000_000,
                        pose: Some(pb::Pose { x, y, qw: 1.0, ..Default::default() }),
                        global_descriptors: [("g".to_string(), pb::Vector { values: field.at(x, y) })].into(),
                        ..Default::default()
                    }),
                    query: Some(pb::QueryRequest {
                        map: "fleet".into(),
                        k: 3,
                        threshold: Some(-0.03),
                        ..Default::default()
                    }),
                    add: true,
                    locals: vec![],
                    ..Default::default()
                }
            })
            .collect();
        sessions.push(tokio::spawn(run_session(client, robot.to_string(), frames)));
    }
    let mut closures: BTreeMap<String, Vec<(String, f64)>> = BTreeMap::new();
    for s in sessions {
        let (robot, found) = s.await.unwrap();
        closures.insert(robot, found);
    }
    for robot in ["a", "b"] {
        let other = if robot == "a" { "b" } else { "a" };
        let found = &closures[robot];
        assert!(found.iter().any(|(r, _)| r == other), "{robot} found no closure with {other}: {found:?}");
        assert!(found.iter().all(|(r, y)| r == other && *y == 0.0), "{robot}: {found:?}");
    }
    for robot in ["c", "d"] {
        assert!(closures[robot].is_empty(), "{robot} has no partner, yet: {:?}", closures[robot]);
    }

    // Nobody writes as someone else, even inside a session.
    let token_c = register(&s, "fleet", "e").await;
    let e = s.client().await.with_token(&token_c).unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    let spoof = pb::LocalizeRequest {
        keyframe: Some(keyframe(&mut rng, "a", 10)),
        query: Some(pb::QueryRequest { map: "fleet".into(), ..Default::default() }),
        add: true,
        locals: vec![],
        ..Default::default()
    };
    let mut answers = e.localize(tokio_stream::iter(vec![spoof])).await.unwrap();
    let err = answers.next().await.unwrap().unwrap_err();
    assert_eq!(err.code(), Code::PermissionDenied, "{err}");

    // The stream saw every add exactly once.
    let events = take(&mut watch, 4 * steps).await;
    let mut ids: Vec<u64> = events.iter().map(|e| e.place.as_ref().unwrap().id).collect();
    ids.sort_unstable();
    ids.dedup();
    assert_eq!(ids.len(), 4 * steps);
    assert_eq!(admin.get_map("fleet").await.unwrap().place_count, 4 * steps as u64);
}

/// Runs one robot's session; returns the (robot, y) of every matched place of another robot.
async fn run_session(client: Client, robot: String, frames: Vec<pb::LocalizeRequest>) -> (String, Vec<(String, f64)>) {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    let mut answers = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let mut found = Vec::new();
    for f in frames {
        tx.send(f).await.unwrap();
        let resp = answers.next().await.unwrap().unwrap();
        assert!(resp.place_id > 0, "the keyframe was added");
        for h in resp.hits {
            assert!(!(h.robot_id == robot && h.is_match), "own recent places are excluded: {h:?}");
            if h.is_match && h.robot_id != robot {
                found.push((h.robot_id.clone(), h.pose.as_ref().unwrap().y));
            }
        }
    }
    (robot, found)
}
