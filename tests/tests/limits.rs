//! Work a query may cause is bounded: re-ranking asked of too many keypoints × candidates
//! is refused up front naming the field, and a query that runs past the server's
//! `query_timeout_s` is stopped with DEADLINE_EXCEEDED (gRPC) / 504 (REST), after which
//! the server answers the next request normally.

use placedb_client::{channel, pb};
use placedb_tests::{random_vec, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};

const VD: usize = 32;

fn schema() -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![channel("g", 8, pb::Metric::L2)],
        vision: Some(pb::LocalSchema { descriptor_dim: VD as u32, keypoint_dim: 2, ..Default::default() }),
        ..Default::default()
    }
}

fn vision(rng: &mut StdRng, rows: usize) -> pb::LocalFeatures {
    pb::LocalFeatures {
        keypoints: (0..rows * 2).map(|_| rng.random_range(0.0..224.0)).collect(),
        descriptors: random_vec(rng, rows * VD),
        ..Default::default()
    }
}

async fn fill(server: &Server, rng: &mut StdRng) {
    let c = server.client().await;
    c.create_map("m", schema()).await.unwrap();
    let places = (0..30)
        .map(|_| pb::Place {
            robot_id: "rover".into(),
            global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, 8) })].into(),
            vision: Some(vision(rng, 300)),
            ..Default::default()
        })
        .collect();
    c.add_places("m", places).await.unwrap();
}

fn ransac(rng: &mut StdRng, rows: usize, candidates: u32) -> pb::QueryRequest {
    pb::QueryRequest {
        map: "m".into(),
        global_descriptor: random_vec(rng, 8),
        k: 5,
        candidates,
        rerank: pb::Rerank::Ransac as i32,
        modality: pb::Modality::Vision as i32,
        vision: Some(vision(rng, rows)),
        ..Default::default()
    }
}

#[tokio::test]
async fn too_much_re_ranking_is_refused_up_front_naming_the_field() {
    let server = Server::start().await;
    let mut rng = StdRng::seed_from_u64(3);
    fill(&server, &mut rng).await;
    let c = server.client().await;
    // 5 000 keypoints × 25 candidates = 125 000 > the default 100 000.
    let err = c.query(ransac(&mut rng, 5000, 25)).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
    assert!(err.to_string().contains("candidates") && err.to_string().contains("max_rerank_rows"), "{err}");
    // The same keypoints with fewer candidates are within the budget.
    c.query(ransac(&mut rng, 5000, 10)).await.unwrap();
}

#[tokio::test]
async fn a_query_past_the_server_timeout_is_stopped_and_the_server_goes_on() {
    let server = Server::start_with(&["--query-timeout-s", "0.000001"]).await;
    let mut rng = StdRng::seed_from_u64(4);
    fill(&server, &mut rng).await;
    let c = server.client().await;
    let err = c.query(ransac(&mut rng, 300, 25)).await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::DeadlineExceeded), "{err}");
    assert!(err.to_string().contains("query_timeout_s"), "says which limit: {err}");

    let body = serde_json::json!({
        "global_descriptor": random_vec(&mut rng, 8),
        "rerank": "RERANK_RANSAC",
        "modality": "MODALITY_VISION",
        "vision": {"keypoints": (0..600).map(|i| i as f32 % 224.0).collect::<Vec<_>>(),
                   "descriptors": random_vec(&mut rng, 300 * VD)},
    });
    let (status, json) = server.http_json("POST", "/v1/maps/m/query", Some(&body.to_string())).await;
    assert_eq!(status, 504, "{json}");
    assert_eq!(json["error"]["code"], "DEADLINE_EXCEEDED");

    // Global-only queries do no re-ranking and still answer, as does everything else.
    let global =
        pb::QueryRequest { map: "m".into(), global_descriptor: random_vec(&mut rng, 8), k: 3, ..Default::default() };
    assert_eq!(c.query(global).await.unwrap().hits.len(), 3);
}
