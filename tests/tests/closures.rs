//! Loop closures through the real server: a simulated 3-robot world (`loop_sim`) added
//! as places with poses, its true closures mixed with random outliers sent with
//! AddClosures over gRPC, the states checked against the world's truth, every change
//! streamed once and in order by WatchClosures, the same answers over REST, the robot's
//! alignment against its true frame, and all of it the same after `kill -9` and a
//! restart and in a snapshot's copy; on PostgreSQL, a second node holds the same states and decides the next
//! closures as the first would have.

use placedb_client::{pb, Client};
use placedb_tests::loop_world::{closures, places};
use placedb_tests::Server;
use placedb_verify::loop_sim::{world, World};
use placedb_verify::se3::Iso;
use tokio_stream::StreamExt;

fn schema() -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![placedb_client::channel("g", 2, pb::Metric::L2)],
        closures: Some(pb::ClosureConfig::default()),
        ..Default::default()
    }
}

async fn all(client: &Client) -> Vec<pb::Closure> {
    let req = pb::ListClosuresRequest { map: "m".into(), ..Default::default() };
    client.raw().list_closures(req).await.unwrap().into_inner().closures
}

async fn alignment(client: &Client, robot: &str) -> pb::Alignment {
    let req = pb::GetAlignmentRequest { map: "m".into(), robot_id: robot.into(), ..Default::default() };
    client.raw().get_alignment(req).await.unwrap().into_inner()
}

fn the_world() -> World {
    let mut w = world(3, 80, 3);
    w.true_closures(45, 3);
    w.outliers(0.3, 4);
    w
}

/// Adds the world's closures ten at a time; returns the ids in the world's order.
async fn add_all(client: &Client, cs: &[(pb::Closure, bool)]) -> Vec<u64> {
    let mut ids = Vec::new();
    for chunk in cs.chunks(10) {
        let req = pb::AddClosuresRequest { map: "m".into(), closures: chunk.iter().map(|(c, _)| c.clone()).collect() };
        let r = client.raw().add_closures(req).await.unwrap().into_inner();
        assert_eq!((r.ids.len(), r.states.len()), (chunk.len(), chunk.len()));
        ids.extend(r.ids);
    }
    ids
}

fn check_states(list: &[pb::Closure], ids: &[u64], cs: &[(pb::Closure, bool)]) {
    let state: std::collections::HashMap<u64, i32> = list.iter().map(|c| (c.id, c.state)).collect();
    let accepted = pb::ClosureState::ClosureAccepted as i32;
    let wrong = ids.iter().zip(cs).filter(|(id, (_, t))| !t && state[id] == accepted).count();
    let right = ids.iter().zip(cs).filter(|(id, (_, t))| *t && state[id] == accepted).count();
    let trues = cs.iter().filter(|(_, t)| *t).count();
    assert_eq!(wrong, 0, "an outlier accepted");
    assert!(right as f64 >= 0.9 * trues as f64, "{right} of {trues} true closures accepted");
}

fn rotation_error_deg(w: &World, a: &pb::Alignment) -> f64 {
    let truth = w.frames[0].between(&w.frames[1]);
    let got = Iso::from_matrix(&a.transform).expect("a rigid transform");
    truth.between(&got).angle().to_degrees()
}

#[tokio::test]
async fn closures_are_checked_streamed_and_kept_across_kill_9() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_in(dir.path(), &[]).await;
    let client = server.client().await;
    client.create_map("m", schema()).await.unwrap();
    let w = the_world();
    client.add_places("m", places(&w)).await.unwrap();
    let head = client.get_map("m").await.unwrap().last_seq;
    let watch = pb::WatchClosuresRequest { map: "m".into(), after_seq: head };
    let mut stream = client.raw().watch_closures(watch).await.unwrap().into_inner();

    let cs = closures(&w);
    let ids = add_all(&client, &cs).await;
    let list = all(&client).await;
    assert_eq!(list.len(), cs.len());
    check_states(&list, &ids, &cs);
    assert!(list.windows(2).all(|p| p[0].seq < p[1].seq), "ordered by seq");

    // Every change once, in seq order, ending at each closure's current state.
    let last = list.iter().map(|c| c.seq).max().unwrap();
    let (mut seen, mut prev) = (std::collections::HashMap::new(), head);
    while prev < last {
        let ev = stream.next().await.expect("the stream stays open").unwrap();
        assert!(ev.seq > prev, "seq {} after {prev}", ev.seq);
        prev = ev.seq;
        let c = ev.closure.unwrap();
        assert_eq!(c.seq, ev.seq);
        seen.insert(c.id, c);
    }
    for c in &list {
        assert_eq!(seen.get(&c.id), Some(c), "the stream's last word on closure {} is the list's", c.id);
    }

    let a = alignment(&client, "r1").await;
    assert_eq!(a.state, pb::AlignmentState::AlignmentAligned as i32);
    assert_eq!((a.anchor_robot_id.as_str(), a.covariance.len()), ("r0", 36));
    assert!(rotation_error_deg(&w, &a) < 3.0, "{}°", rotation_error_deg(&w, &a));

    // REST: the same list and alignment; bad input named.
    let (code, body) = server.http_json("GET", "/v1/maps/m/closures?state=accepted", None).await;
    assert_eq!(code, 200, "{body}");
    let accepted = list.iter().filter(|c| c.state == pb::ClosureState::ClosureAccepted as i32).count();
    assert_eq!(body["closures"].as_array().unwrap().len(), accepted);
    let (code, body) = server.http_json("GET", "/v1/maps/m/alignment?robot=r1", None).await;
    assert_eq!((code, body["state"].as_str()), (200, Some("ALIGNMENT_ALIGNED")), "{body}");
    let bad = r#"{"closures": [{"from_place": 1, "to_place": 2, "transform": [1, 0, 0]}]}"#;
    let (code, body) = server.http_json("POST", "/v1/maps/m/closures", Some(bad)).await;
    assert_eq!(code, 400, "{body}");
    assert!(body["error"]["message"].as_str().unwrap().contains("closures[0].transform"), "{body}");
    let (code, _) = server.http_json("GET", "/v1/maps/m/closures?state=maybe", None).await;
    assert_eq!(code, 400);
    let gone =
        r#"{"closures": [{"from_place": 1, "to_place": 99999, "transform": [1,0,0,0, 0,1,0,0, 0,0,1,0, 0,0,0,1]}]}"#;
    assert_eq!(server.http_json("POST", "/v1/maps/m/closures", Some(gone)).await.0, 404);
    assert_eq!(all(&client).await, list, "refused calls wrote nothing");

    // kill -9, restart: the same states, the same alignment.
    server.kill9().await;
    let server = Server::start_in(dir.path(), &[]).await;
    let client = server.client().await;
    assert_eq!(all(&client).await, list);
    assert_eq!(alignment(&client, "r1").await, a);

    // A snapshot carries the closures: the imported map holds the same states.
    let mut file = Vec::new();
    client.export_map_to("m", &mut file, |_| {}).await.unwrap();
    client.import_map("copy", tokio_stream::iter(vec![file])).await.unwrap();
    let req = pb::ListClosuresRequest { map: "copy".into(), ..Default::default() };
    assert_eq!(client.raw().list_closures(req).await.unwrap().into_inner().closures, list);
    let req = pb::GetAlignmentRequest { map: "copy".into(), robot_id: "r1".into(), ..Default::default() };
    assert_eq!(client.raw().get_alignment(req).await.unwrap().into_inner().transform, a.transform);
}

#[tokio::test]
async fn a_second_node_holds_the_same_states_and_decides_as_the_first() {
    let Some(db) = placedb_tests::pg::Db::new() else { return };
    let a = Server::start_with(&["--store", &db.url]).await;
    let b = Server::start_with(&["--store", &db.url]).await;
    let (ca, cb) = (a.client().await, b.client().await);
    ca.create_map("m", schema()).await.unwrap();
    let w = the_world();
    ca.add_places("m", places(&w)).await.unwrap();
    let cs = closures(&w);
    let half = cs.len() / 2;
    let mut ids = add_all(&ca, &cs[..half]).await;
    let head = ca.get_map("m").await.unwrap().last_seq;
    placedb_tests::pg::applied(&cb, "m", head).await;
    assert_eq!(all(&cb).await, all(&ca).await, "B applied A's decisions");
    // B decides the rest (rebuilding its graph from the stored closures first).
    ids.extend(add_all(&cb, &cs[half..]).await);
    let head = cb.get_map("m").await.unwrap().last_seq;
    placedb_tests::pg::applied(&ca, "m", head).await;
    let (la, lb) = (all(&ca).await, all(&cb).await);
    assert_eq!(la, lb);
    check_states(&lb, &ids, &cs);
    // A single node given the same closures in the same order decides the same.
    let solo = Server::start().await;
    let cs_client = solo.client().await;
    cs_client.create_map("m", schema()).await.unwrap();
    cs_client.add_places("m", places(&w)).await.unwrap();
    add_all(&cs_client, &cs[..half]).await;
    add_all(&cs_client, &cs[half..]).await;
    let states = |l: &[pb::Closure]| l.iter().map(|c| (c.from_place, c.to_place, c.state)).collect::<Vec<_>>();
    assert_eq!(states(&all(&cs_client).await), states(&lb));
    assert_eq!(alignment(&ca, "r1").await, alignment(&cb, "r1").await);
}

/// A LiDAR robot's Localize session on a map whose schema sets `closures`: each verified
/// hit becomes a closure at once (PENDING: the temporal check waits for later keyframes),
/// and once enough later keyframes agree the earlier ones are ACCEPTED and the robot is
/// aligned to the map with its true frame offset.
#[tokio::test]
async fn localize_records_closures_that_later_keyframes_accept() {
    use placedb_verify::sim::{Rng, Terrain};
    let server = Server::start().await;
    let client = server.client().await;
    let schema = pb::MapSchema { closures: Some(pb::ClosureConfig::default()), ..placedb_tests::scan_context_schema() };
    client.create_map("m", schema).await.unwrap();
    let mut rng = Rng::new(11);
    let terrain = Terrain::new(&mut rng);
    let pose = |x: f64, y: f64, yaw: f64| pb::Pose {
        x,
        y,
        qw: (yaw / 2.0).cos(),
        qz: (yaw / 2.0).sin(),
        ..Default::default()
    };
    let stops: Vec<[f64; 3]> = (0..8).map(|i| [-105.0 + 30.0 * i as f64, 0.0, 0.0]).collect();
    let places = stops
        .iter()
        .enumerate()
        .map(|(i, &at)| pb::Place {
            robot_id: "a".into(),
            session_id: "s".into(),
            stamp_ns: 1 + i as i64,
            pose: Some(pose(at[0], at[1], at[2])),
            cloud: Some(pb::PointCloud { points: terrain.scan(&mut rng, at, 12_000), intensity: Vec::new() }),
            ..Default::default()
        })
        .collect();
    client.add_places("m", places).await.unwrap();

    // Robot b drives the same route 0.5 m aside; its own frame is the world shifted by
    // (−10, −5): its poses read 10 m and 5 m less.
    let (tx, rx) = tokio::sync::mpsc::channel(8);
    let mut stream = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let mut responses = Vec::new();
    for (k, at) in stops.iter().enumerate().skip(1) {
        let q = [at[0] + 0.4, at[1] + 0.5, 0.0];
        let keyframe = pb::Place {
            robot_id: "b".into(),
            session_id: "s".into(),
            stamp_ns: 100 + k as i64,
            pose: Some(pose(q[0] - 10.0, q[1] - 5.0, 0.0)),
            cloud: Some(pb::PointCloud { points: terrain.scan(&mut rng, q, 10_000), intensity: Vec::new() }),
            ..Default::default()
        };
        let query = pb::QueryRequest {
            map: "m".into(),
            k: 3,
            rerank: pb::Rerank::Ransac as i32,
            threshold: Some(8.0),
            ..Default::default()
        };
        tx.send(pb::LocalizeRequest {
            keyframe: Some(keyframe),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        })
        .await
        .unwrap();
        responses.push(stream.message().await.unwrap().unwrap());
    }
    drop(tx);
    let first = &responses[0].closures;
    assert!(!first.is_empty(), "the first keyframe's verified hit became a closure: {:?}", responses[0].hits);
    assert_eq!(first[0].state, pb::ClosureState::ClosurePending as i32, "{:?}", first[0]);
    assert_eq!(first[0].source, "localize");
    let list = all(&client).await;
    let by_id: std::collections::HashMap<u64, &pb::Closure> = list.iter().map(|c| (c.id, c)).collect();
    assert_eq!(by_id[&first[0].id].state, pb::ClosureState::ClosureAccepted as i32, "{:?}", by_id[&first[0].id]);
    let last = &responses.last().unwrap().closures;
    let newest = by_id[&last[0].id];
    assert_eq!(newest.state, pb::ClosureState::ClosurePending as i32, "no later keyframes yet");
    assert!(newest.reason.contains("later keyframes"), "{}", newest.reason);
    let a = alignment(&client, "b").await;
    assert_eq!(a.state, pb::AlignmentState::AlignmentAligned as i32, "{a:?}");
    let t = [a.transform[3], a.transform[7]];
    assert!((t[0] - 10.0).abs() < 0.5 && (t[1] - 5.0).abs() < 0.5, "b's frame offset {t:?}");
}
