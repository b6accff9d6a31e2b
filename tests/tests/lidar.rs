//! LiDAR clouds through the real server: a map declared with a Scan Context encoder over
//! gRPC and REST, places added as clouds, queries and a Localize session by cloud, the
//! verified transform checked against the scans' true poses, and the same answers after
//! `kill -9` and a restart (the ring-key index is rebuilt from the stored matrices).

use placedb_client::{pb, Client};
use placedb_tests::Server;
use placedb_verify::sim::{relative, wrap, Rng, Terrain};
use tonic::Code;

fn schema() -> pb::MapSchema {
    placedb_tests::scan_context_schema()
}

fn cloud(points: Vec<f32>) -> Option<pb::PointCloud> {
    Some(pb::PointCloud { points, intensity: Vec::new() })
}

/// Eight places 30 m apart along one robot's route, and the terrain they were scanned in.
async fn mapped(client: &Client, rng: &mut Rng) -> (Terrain, Vec<[f64; 3]>) {
    let terrain = Terrain::new(rng);
    let poses: Vec<[f64; 3]> = (0..8).map(|i| [-105.0 + 30.0 * i as f64, 0.0, -0.4 * i as f64]).collect();
    let places = poses
        .iter()
        .enumerate()
        .map(|(i, &at)| pb::Place {
            id: i as u64 + 1,
            robot_id: "a".into(),
            stamp_ns: 1 + i as i64,
            cloud: cloud(terrain.scan(rng, at, 12_000)),
            ..Default::default()
        })
        .collect();
    client.add_places("m", places).await.unwrap();
    (terrain, poses)
}

fn request(points: Vec<f32>, rerank: pb::Rerank) -> pb::QueryRequest {
    pb::QueryRequest { map: "m".into(), k: 3, rerank: rerank as i32, cloud: cloud(points), ..Default::default() }
}

/// The top hit is `want` with the yaw and translation of the truth `(yaw, [x, y])`.
fn assert_verified(resp: &pb::QueryResponse, want: u64, truth: (f64, [f64; 2])) {
    let top = &resp.hits[0];
    assert_eq!(top.place_id, want, "{:?}", resp.hits);
    assert!(top.is_match || top.inliers_lidar > 0, "{top:?}");
    let m = &top.rigid_transform;
    assert_eq!(m.len(), 16, "a verified transform: {top:?}");
    let yaw = m[4].atan2(m[0]);
    assert!(wrap(yaw - truth.0).abs() < 1f64.to_radians(), "yaw {yaw:.3}, truth {:.3}", truth.0);
    let err = ((m[3] - truth.1[0]).powi(2) + (m[7] - truth.1[1]).powi(2)).sqrt();
    assert!(err < 0.25, "translation off by {err:.2} m ({} inliers)", top.inliers_lidar);
}

#[tokio::test]
async fn clouds_in_give_loop_closures_with_their_transform_and_survive_a_kill() {
    let dir = tempfile::tempdir().unwrap();
    let server = Server::start_in(dir.path(), &[]).await;
    let client = server.client().await;
    let info = client.create_map("m", schema()).await.unwrap();
    let s = info.schema.unwrap();
    assert_eq!(s.channels[0].dim, 1200, "dim 0 is the encoder's 20 x 60");
    let e = &s.lidar_encoders[0];
    assert_eq!((e.rings, e.sectors, e.max_range_m, e.voxel_m, e.max_keypoints), (20, 60, 80.0, 1.0, 512));
    assert_eq!(s.lidar.unwrap().descriptor_dim, 33);
    let mut rng = Rng::new(7);
    let (terrain, poses) = mapped(&client, &mut rng).await;
    let stored = client.get_place("m", 4).await.unwrap();
    assert!(stored.cloud.is_none(), "the cloud is not stored");
    assert_eq!(stored.global_descriptors["scan"].values.len(), 1200);

    // A revisit of place 4, 1.2 m off and turned by 2 rad.
    let p = poses[3];
    let q = [p[0] + 0.8, p[1] - 0.9, p[2] + 2.0];
    let points = terrain.scan(&mut rng, q, 10_000);
    let global = client.query(request(points.clone(), pb::Rerank::None)).await.unwrap();
    assert_eq!(global.hits[0].place_id, 4, "{:?}", global.hits);
    let yaw = global.hits[0].yaw_rad.expect("a Scan Context hit carries its yaw");
    assert!(wrap(yaw - 2.0).abs() <= std::f64::consts::TAU / 60.0, "yaw {yaw}");
    assert!(global.timing.unwrap().encode_ms > 0.0);
    let verified = client.query(request(points.clone(), pb::Rerank::Ransac)).await.unwrap();
    assert_verified(&verified, 4, relative(p, q));

    // A Localize keyframe that is only a cloud: queried on the LiDAR channel, then added.
    let (tx, rx) = tokio::sync::mpsc::channel(4);
    let mut stream = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let q2 = [poses[6][0] - 1.0, poses[6][1] + 0.5, poses[6][2] - 1.0];
    tx.send(pb::LocalizeRequest {
        keyframe: Some(pb::Place {
            robot_id: "b".into(),
            stamp_ns: 100,
            cloud: cloud(terrain.scan(&mut rng, q2, 10_000)),
            ..Default::default()
        }),
        query: Some(pb::QueryRequest {
            map: "m".into(),
            k: 3,
            rerank: pb::Rerank::Ransac as i32,
            ..Default::default()
        }),
        add: true,
        locals: vec![],
        ..Default::default()
    })
    .await
    .unwrap();
    let resp = stream.message().await.unwrap().unwrap();
    assert_verified(&pb::QueryResponse { hits: resp.hits, ..Default::default() }, 7, relative(poses[6], q2));
    assert!(resp.place_id > 0);
    let added = client.get_place("m", resp.place_id).await.unwrap();
    assert_eq!(added.global_descriptors["scan"].values.len(), 1200);
    drop(tx);

    // kill -9 and restart: the ring-key index comes back from the stored matrices.
    server.kill9().await;
    let server = Server::start_in(dir.path(), &[]).await;
    let client = server.client().await;
    let again = client.query(request(points, pb::Rerank::Ransac)).await.unwrap();
    assert_verified(&again, 4, relative(p, q));
    assert_eq!(client.get_map("m").await.unwrap().place_count, 9);
}

#[tokio::test]
async fn bad_clouds_are_refused_naming_the_field_over_grpc_and_rest() {
    let server = Server::start().await;
    let client = server.client().await;
    client.create_map("m", schema()).await.unwrap();
    let add = |points: Vec<f32>| pb::Place { robot_id: "a".into(), cloud: cloud(points), ..Default::default() };
    let e = client.add_places("m", vec![add(vec![1.0; 7])]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("places[0].cloud.points") && e.to_string().contains("multiple of 3"), "{e}");
    let e = client.add_places("m", vec![add(vec![1.0; 3 * 300_001])]).await.unwrap_err();
    assert!(e.to_string().contains("max_cloud_points"), "{e}");
    let e = client
        .query(pb::QueryRequest { global_descriptor: vec![0.0; 1200], ..request(vec![1.0; 30], pb::Rerank::None) })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("cloud: and global_descriptor"), "{e}");
    let bad_kind = pb::MapSchema {
        lidar_encoders: vec![pb::LidarEncoder { name: "sc".into(), ..Default::default() }],
        ..schema()
    };
    let e = client.create_map("n", bad_kind).await.unwrap_err();
    assert!(e.to_string().contains("schema.lidar_encoders[0].kind"), "{e}");
    assert_eq!(client.get_map("m").await.unwrap().place_count, 0, "nothing was added");

    // REST takes the same JSON: a cloud place, then a query by cloud.
    let mut rng = Rng::new(3);
    let terrain = Terrain::new(&mut rng);
    let pts = terrain.scan(&mut rng, [0.0, 0.0, 0.0], 5_000);
    let body = serde_json::json!({ "places": [{ "robot_id": "r", "cloud": { "points": pts } }] });
    let (status, resp) = server.http_json("POST", "/v1/maps/m/places", Some(&body.to_string())).await;
    assert_eq!(status, 201, "{resp}");
    let q = serde_json::json!({ "cloud": { "points": terrain.scan(&mut rng, [0.5, 0.0, 1.0], 5_000) }, "k": 1 });
    let (status, resp) = server.http_json("POST", "/v1/maps/m/query", Some(&q.to_string())).await;
    assert_eq!(status, 200, "{resp}");
    assert!(resp["hits"][0]["yaw_rad"].as_f64().is_some(), "{resp}");
    let (status, resp) =
        server.http_json("POST", "/v1/maps/m/places", Some(r#"{"places":[{"cloud":{"points":[1,2]}}]}"#)).await;
    assert_eq!(status, 400, "{resp}");
    assert!(resp["error"]["message"].as_str().unwrap().contains("places[0].cloud.points"), "{resp}");
}

/// A map whose first channel is a camera's: a Localize keyframe that is only a cloud
/// queries the LiDAR channel it fills, not the first one.
#[tokio::test]
async fn a_cloud_keyframe_queries_the_lidar_channel_of_a_map_with_a_camera_first() {
    let server = Server::start().await;
    let client = server.client().await;
    let mut s = schema();
    s.channels.insert(0, placedb_client::channel("cam", 4, pb::Metric::L2));
    client.create_map("m", s).await.unwrap();
    let mut rng = Rng::new(11);
    let (terrain, poses) = mapped(&client, &mut rng).await;
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    let mut stream = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let q = [poses[2][0] + 0.5, poses[2][1], poses[2][2] + 1.0];
    let keyframe =
        pb::Place { robot_id: "b".into(), cloud: cloud(terrain.scan(&mut rng, q, 10_000)), ..Default::default() };
    let query = pb::QueryRequest { map: "m".into(), k: 1, ..Default::default() };
    tx.send(pb::LocalizeRequest {
        keyframe: Some(keyframe),
        query: Some(query),
        add: false,
        locals: vec![],
        ..Default::default()
    })
    .await
    .unwrap();
    let resp = stream.message().await.unwrap().unwrap();
    assert!(resp.refused.is_none(), "{resp:?}");
    assert_eq!(resp.hits[0].place_id, 3, "{resp:?}");
    assert!(resp.hits[0].yaw_rad.is_some(), "answered from the Scan Context channel: {resp:?}");
}

/// Issue #34's score through the real server: a verified revisit scores in [0, 1] with
/// its overlap and is a match at the built-in threshold; `SCORING_COUNT`, or a threshold
/// on the inlier-count scale, still counts inliers; a map's RANSAC default may be
/// geometric (echoed back); geometric scoring where it cannot score is refused naming
/// the field.
#[tokio::test]
async fn the_geometric_score_ranks_lidar_and_is_refused_where_it_cannot_score() {
    let server = Server::start().await;
    let client = server.client().await;
    client.create_map("m", schema()).await.unwrap();
    let mut rng = Rng::new(12);
    let (terrain, poses) = mapped(&client, &mut rng).await;
    let q = [poses[4][0] + 0.8, poses[4][1] - 0.6, poses[4][2] + 2.0];
    let pts = terrain.scan(&mut rng, q, 10_000);
    let ask = |scoring: pb::Scoring, threshold: Option<f32>| pb::QueryRequest {
        seed: Some(1),
        scoring: scoring as i32,
        threshold,
        ..request(pts.clone(), pb::Rerank::Ransac)
    };
    let resp = client.query(ask(pb::Scoring::Default, None)).await.unwrap();
    assert_verified(&resp, 5, relative(poses[4], q));
    let top = &resp.hits[0];
    let overlap = top.overlap.expect("a verified LiDAR hit carries its overlap");
    assert!(overlap > 0.5 && top.inliers_lidar >= 8, "{top:?}");
    assert!((top.score - ((1.0 - top.global_distance) + overlap) / 2.0).abs() < 1e-5, "{top:?}");
    assert!(top.is_match && resp.hits.iter().all(|h| (0.0..=1.0).contains(&h.score)), "{:?}", resp.hits);
    let counted = client.query(ask(pb::Scoring::Count, None)).await.unwrap();
    assert_eq!(counted.hits[0].score, counted.hits[0].inliers_lidar as f32);
    assert!(!counted.hits[0].is_match, "no threshold, no match when counting");
    // A threshold set on the count scale (as before #34) keeps counting...
    let by_count = client.query(ask(pb::Scoring::Default, Some(8.0))).await.unwrap();
    let top = &by_count.hits[0];
    assert_eq!((top.score, top.is_match), (top.inliers_lidar as f32, top.inliers_lidar > 8), "{top:?}");
    // ... and asked of the geometric score, it is refused.
    let e = client.query(ask(pb::Scoring::Geometric, Some(8.0))).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("threshold") && e.to_string().contains("[0, 1]"), "{e}");

    // A map may make it its RANSAC default; its camera channel has no Scan Context.
    let mut s = schema();
    s.channels.insert(0, placedb_client::channel("cam", 4, pb::Metric::L2));
    s.defaults = Some(pb::RerankDefaults { scoring_ransac: pb::Scoring::Geometric as i32, ..Default::default() });
    client.create_map("g", s.clone()).await.unwrap();
    let d = client.get_map("g").await.unwrap().schema.unwrap().defaults.unwrap();
    assert_eq!(d.scoring_ransac, pb::Scoring::Geometric as i32);
    let lidar = pb::LocalFeatures { keypoints: vec![0.0; 3], descriptors: vec![0.0; 33], ..Default::default() };
    let cam = pb::QueryRequest {
        map: "g".into(),
        channel: "cam".into(),
        global_descriptor: vec![0.0; 4],
        lidar: Some(lidar),
        modality: pb::Modality::Lidar as i32,
        rerank: pb::Rerank::Ransac as i32,
        scoring: pb::Scoring::Geometric as i32,
        ..Default::default()
    };
    // The query's own SCORING_GEOMETRIC there is refused...
    let e = client.query(cam.clone()).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("scoring") && e.to_string().contains("Scan Context"), "{e}");
    // ... and left to the map's geometric default, the same query is not (it counts).
    client.query(pb::QueryRequest { scoring: 0, ..cam }).await.unwrap();
    // Super-features cannot be scored geometrically, as a map default either.
    s.defaults =
        Some(pb::RerankDefaults { scoring_superfeatures: pb::Scoring::Geometric as i32, ..Default::default() });
    let e = client.create_map("n", s).await.unwrap_err();
    assert!(e.to_string().contains("schema.defaults.scoring_superfeatures"), "{e}");
}
