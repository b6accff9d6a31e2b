//! The global stage through the real server: exact top-k for every metric, filters
//! inside the scan, defaults and caps, and the REST face answering the same.

use placedb_client::{pb, Client};
use placedb_tests::{random_place, random_vec, schema, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use tonic::Code;

fn distance(metric: pb::Metric, q: &[f32], v: &[f32]) -> f64 {
    let dot: f64 = q.iter().zip(v).map(|(a, b)| *a as f64 * *b as f64).sum();
    let norm = |x: &[f32]| x.iter().map(|a| (*a as f64).powi(2)).sum::<f64>().sqrt();
    match metric {
        pb::Metric::L2 => q.iter().zip(v).map(|(a, b)| (*a as f64 - *b as f64).powi(2)).sum::<f64>().sqrt(),
        pb::Metric::Cosine => 1.0 - dot / (norm(q) * norm(v)),
        _ => -dot,
    }
}

/// Places added to a fresh map, with their ids.
async fn fill(c: &Client, map: &str, metric: pb::Metric, n: usize, rng: &mut StdRng) -> Vec<(u64, pb::Place)> {
    c.create_map(map, schema(16, metric)).await.unwrap();
    let mut out = Vec::new();
    for chunk in 0..n / 50 {
        let batch: Vec<pb::Place> =
            (0..50).map(|i| random_place(rng, 16, ["r1", "r2", "r3"][i % 3], (chunk * 50 + i) as i64 * 1000)).collect();
        let ids = c.add_places(map, batch.clone()).await.unwrap().ids;
        out.extend(ids.into_iter().zip(batch));
    }
    out
}

fn oracle(
    places: &[(u64, pb::Place)],
    metric: pb::Metric,
    q: &[f32],
    k: usize,
    keep: impl Fn(&pb::Place) -> bool,
) -> Vec<u64> {
    let mut all: Vec<(f64, u64)> = places
        .iter()
        .filter(|(_, p)| keep(p))
        .map(|(id, p)| (distance(metric, q, &p.global_descriptors["g"].values), *id))
        .collect();
    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    all.into_iter().take(k).map(|(_, id)| id).collect()
}

#[tokio::test]
async fn exact_top_k_matches_brute_force_for_every_metric() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(11);
    for (name, metric) in [("l2", pb::Metric::L2), ("cos", pb::Metric::Cosine), ("ip", pb::Metric::InnerProduct)] {
        let places = fill(&c, name, metric, 500, &mut rng).await;
        for _ in 0..5 {
            let q = random_vec(&mut rng, 16);
            let resp = c
                .query(pb::QueryRequest { map: name.into(), global_descriptor: q.clone(), k: 10, ..Default::default() })
                .await
                .unwrap();
            let got: Vec<u64> = resp.hits.iter().map(|h| h.place_id).collect();
            assert_eq!(got, oracle(&places, metric, &q, 10, |_| true), "{name}");
            let d0 = distance(
                metric,
                &q,
                &places.iter().find(|(id, _)| *id == got[0]).unwrap().1.global_descriptors["g"].values,
            );
            assert!((resp.hits[0].global_distance as f64 - d0).abs() < 1e-4, "{name}: reported distance");
            assert!(resp.timing.unwrap().total_ms > 0.0);
        }
    }
}

#[tokio::test]
async fn defaults_caps_and_bad_queries() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(12);
    fill(&c, "m", pb::Metric::Cosine, 100, &mut rng).await;
    let q = pb::QueryRequest { map: "m".into(), global_descriptor: random_vec(&mut rng, 16), ..Default::default() };
    assert_eq!(c.query(q.clone()).await.unwrap().hits.len(), 5, "k 0 means 5");

    let bad: Vec<(pb::QueryRequest, Code, &str)> = vec![
        (pb::QueryRequest { k: 5000, ..q.clone() }, Code::InvalidArgument, "k:"),
        (pb::QueryRequest { candidates: 5000, ..q.clone() }, Code::InvalidArgument, "candidates:"),
        (pb::QueryRequest { global_descriptor: vec![1.0; 3], ..q.clone() }, Code::InvalidArgument, "global_descriptor"),
        (
            pb::QueryRequest { global_descriptor: vec![f32::NAN; 16], ..q.clone() },
            Code::InvalidArgument,
            "global_descriptor[0]",
        ),
        (pb::QueryRequest { channel: "nope".into(), ..q.clone() }, Code::InvalidArgument, "channel"),
        (pb::QueryRequest { map: "nope".into(), ..q.clone() }, Code::NotFound, "nope"),
        (pb::QueryRequest { rerank: 9, ..q.clone() }, Code::InvalidArgument, "rerank"),
        (
            pb::QueryRequest {
                vision: Some(pb::LocalFeatures { keypoints: vec![1.0; 3], ..Default::default() }),
                ..q.clone()
            },
            Code::InvalidArgument,
            "vision.keypoints",
        ),
    ];
    for (req, code, needle) in bad {
        let e = c.query(req).await.unwrap_err();
        assert_eq!(e.code(), Some(code), "{needle}: {e}");
        assert!(e.to_string().contains(needle), "expected {needle:?} in {e}");
    }
}

#[tokio::test]
async fn filters_apply_inside_the_scan() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(13);
    let places = fill(&c, "m", pb::Metric::L2, 600, &mut rng).await;
    for round in 0..20 {
        let q = random_vec(&mut rng, 16);
        let stamp = rng.random_range(0..600_000i64);
        let radius = rng.random_range(10.0..60.0);
        let (cx, cy) = (rng.random_range(-50.0..50.0), rng.random_range(-50.0..50.0));
        let filter = pb::Filter {
            robots: if round % 2 == 0 { vec!["r1".into(), "r2".into()] } else { vec![] },
            exclude_robots: if round % 3 == 0 { vec!["r2".into()] } else { vec![] },
            stamp_max_ns: if round % 4 == 0 { 400_000 } else { 0 },
            exclude_recent: Some(pb::ExcludeRecent { robot_id: "r1".into(), window_ns: 50_000 }),
            near: (round % 5 != 0)
                .then(|| pb::Near { center: Some(pb::Pose { x: cx, y: cy, ..Default::default() }), radius_m: radius }),
            ..Default::default()
        };
        let keep = |p: &pb::Place| {
            let pose = p.pose.as_ref().unwrap();
            (filter.robots.is_empty() || filter.robots.contains(&p.robot_id))
                && !filter.exclude_robots.contains(&p.robot_id)
                && (filter.stamp_max_ns == 0 || p.stamp_ns <= filter.stamp_max_ns)
                && !(p.robot_id == "r1" && p.stamp_ns > stamp - 50_000)
                && filter
                    .near
                    .as_ref()
                    .is_none_or(|n| ((pose.x - cx).powi(2) + (pose.y - cy).powi(2)).sqrt() <= n.radius_m)
        };
        let want = oracle(&places, pb::Metric::L2, &q, 25, keep);
        let resp = c
            .query(pb::QueryRequest {
                map: "m".into(),
                global_descriptor: q,
                k: 25,
                filter: Some(filter.clone()),
                stamp_ns: stamp,
                ..Default::default()
            })
            .await
            .unwrap();
        let got: Vec<u64> = resp.hits.iter().map(|h| h.place_id).collect();
        assert_eq!(got, want, "round {round}");
    }
}

#[tokio::test]
async fn rest_query_answers_like_grpc() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(14);
    fill(&c, "m", pb::Metric::Cosine, 100, &mut rng).await;
    let q = random_vec(&mut rng, 16);
    let grpc: Vec<u64> = c
        .query(pb::QueryRequest { map: "m".into(), global_descriptor: q.clone(), k: 7, ..Default::default() })
        .await
        .unwrap()
        .hits
        .iter()
        .map(|h| h.place_id)
        .collect();
    let body = serde_json::json!({ "global_descriptor": q, "k": 7, "rerank": "RERANK_NONE" }).to_string();
    let (status, v) = s.http_json("POST", "/v1/maps/m/query", Some(&body)).await;
    assert_eq!(status, 200, "{v}");
    let rest: Vec<u64> =
        v["hits"].as_array().unwrap().iter().map(|h| h["place_id"].as_str().unwrap().parse().unwrap()).collect();
    assert_eq!(rest, grpc);

    let (status, v) = s.http_json("POST", "/v1/maps/m/query", Some("[1,2")).await;
    assert_eq!((status, v["error"]["code"].as_str()), (400, Some("INVALID_ARGUMENT")));
    let (status, _) = s.http_json("POST", "/v1/maps/m/query", Some("")).await;
    assert_eq!(status, 400);
}
