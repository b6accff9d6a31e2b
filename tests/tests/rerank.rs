//! Re-ranking through the real server: a look-alike place wins the global stage, and
//! RANSAC or Super-feature matching puts the true revisit on top.

use placedb_client::pb;
use placedb_tests::revisit::*;
use placedb_tests::Server;
use rand::{rngs::StdRng, SeedableRng};
use tonic::Code;

#[tokio::test]
async fn ransac_puts_the_true_place_first_with_its_transform() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(21);
    let q = aliased_map(&c, &mut rng).await;

    let global = c.query(q.clone()).await.unwrap();
    assert_eq!(global.hits[0].place_id, 2, "the look-alike wins globally");
    assert!(global.hits.iter().all(|h| h.place_id != 1), "the true place is outside the global top-3");

    let resp = c.query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, ..q.clone() }).await.unwrap();
    let top = &resp.hits[0];
    assert_eq!(top.place_id, 1, "{:?}", resp.hits);
    assert!(top.is_match && !resp.hits[1].is_match, "map default θ = 20 separates them");
    assert!(top.inliers_vision >= 95 && top.inliers_lidar >= 75, "{top:?}");
    assert_eq!(top.score, (top.inliers_vision + top.inliers_lidar) as f32);
    for x in [[0.0, 0.0], [224.0, 224.0], [100.0, 50.0]] {
        let (a, b) = (apply_h(&H, x), apply_h(top.homography.as_slice().try_into().unwrap(), x));
        assert!(((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() < 2.0, "homography at {x:?}");
    }
    let t = &top.rigid_transform;
    assert_eq!(t.len(), 16);
    assert!((t[0] - ANGLE.cos()).abs() < 0.01 && (t[4] - ANGLE.sin()).abs() < 0.01, "{t:?}");
    assert!((t[3] - T[0]).abs() < 0.05 && (t[7] - T[1]).abs() < 0.05 && (t[11] - T[2]).abs() < 0.05, "{t:?}");
    assert!(resp.timing.unwrap().rerank_ms > 0.0);

    // Reproducible: same inputs and seed, same answer.
    let again = c.query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, ..q.clone() }).await.unwrap();
    assert_eq!(again.hits, resp.hits);

    // One modality at a time, and the fused score of the reference code.
    let lidar = c
        .query(pb::QueryRequest {
            rerank: pb::Rerank::Ransac as i32,
            modality: pb::Modality::Lidar as i32,
            ..q.clone()
        })
        .await
        .unwrap();
    assert_eq!((lidar.hits[0].place_id, lidar.hits[0].inliers_vision), (1, 0));
    let fused = c
        .query(pb::QueryRequest {
            rerank: pb::Rerank::Ransac as i32,
            scoring: pb::Scoring::Fused as i32,
            threshold: Some(0.5),
            ..q.clone()
        })
        .await
        .unwrap();
    assert_eq!(fused.hits[0].place_id, 1);
    assert!(fused.hits[0].score > 0.5 && fused.hits[0].score < 2.0, "{:?}", fused.hits[0]);

    // A gate above what any candidate reaches scores everything 0, with a reason.
    let gated = c
        .query(pb::QueryRequest {
            rerank: pb::Rerank::Ransac as i32,
            min_matches_vision: Some(500),
            min_matches_lidar: Some(500),
            ..q.clone()
        })
        .await
        .unwrap();
    assert!(gated.hits.iter().all(|h| h.score == 0.0 && h.note.contains("fewer than the minimum")));
}

#[tokio::test]
async fn superfeatures_put_the_true_place_first() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(22);
    let q = aliased_map(&c, &mut rng).await;
    let resp = c.query(pb::QueryRequest { rerank: pb::Rerank::Superfeatures as i32, ..q.clone() }).await.unwrap();
    assert_eq!(resp.hits[0].place_id, 1);
    assert_eq!(resp.hits[0].superfeature_matches, 2 * SF as u32, "every Super-feature of both modalities pairs up");
    assert!(resp.hits[1].superfeature_matches < SF as u32 / 2, "{:?}", resp.hits[1]);
    let norm = c
        .query(pb::QueryRequest {
            rerank: pb::Rerank::Superfeatures as i32,
            scoring: pb::Scoring::Normalized as i32,
            ..q.clone()
        })
        .await
        .unwrap();
    assert_eq!(norm.hits[0].score, 2.0, "1.0 per modality");
    // Over REST too, enums by name.
    let mut body = serde_json::to_value(pb::QueryRequest { rerank: pb::Rerank::Superfeatures as i32, ..q }).unwrap();
    body["rerank"] = "RERANK_SUPERFEATURES".into();
    let (status, v) = s.http_json("POST", "/v1/maps/m/query", Some(&body.to_string())).await;
    assert_eq!(status, 200, "{v}");
    assert_eq!(v["hits"][0]["place_id"], "1");
}

#[tokio::test]
async fn scoring_defaults_are_per_re_rank_kind_and_a_query_can_ask_for_counts() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(24);
    // The one-for-both default FUSED: RANSAC queries get it, Super-feature queries count
    // (before, every Super-feature query on such a map was refused).
    let mut schema = map_schema();
    let d = schema.defaults.get_or_insert_with(Default::default);
    d.scoring = pb::Scoring::Fused as i32;
    let q = aliased_map_in(&c, &mut rng, schema).await;
    let sf = c.query(pb::QueryRequest { rerank: pb::Rerank::Superfeatures as i32, ..q.clone() }).await.unwrap();
    assert_eq!(sf.hits[0].place_id, 1);
    assert_eq!(sf.hits[0].score, sf.hits[0].superfeature_matches as f32, "counted");
    let fused = c.query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, ..q.clone() }).await.unwrap();
    let top = &fused.hits[0];
    assert!(top.score > 0.5 && top.score < 2.0, "the map's FUSED: {top:?}");
    // SCORING_COUNT overrides a map's FUSED for one query.
    let counted = c
        .query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, scoring: pb::Scoring::Count as i32, ..q.clone() })
        .await
        .unwrap();
    assert_eq!(counted.hits[0].score, (counted.hits[0].inliers_vision + counted.hits[0].inliers_lidar) as f32);
    // A query's own wrong choice is still refused, naming the field.
    let e = c
        .query(pb::QueryRequest {
            rerank: pb::Rerank::Superfeatures as i32,
            scoring: pb::Scoring::Fused as i32,
            ..q.clone()
        })
        .await
        .unwrap_err();
    assert!(e.to_string().contains("scoring"), "{e}");
    let info = c.get_map("m").await.unwrap();
    let d = info.schema.unwrap().defaults.unwrap();
    assert_eq!((d.scoring_ransac, d.scoring_superfeatures), (pb::Scoring::Fused as i32, pb::Scoring::Default as i32));

    // Both kinds at once, each its own mode.
    c.delete_map("m").await.unwrap();
    let mut schema = map_schema();
    let d = schema.defaults.get_or_insert_with(Default::default);
    d.scoring_ransac = pb::Scoring::Fused as i32;
    d.scoring_superfeatures = pb::Scoring::Normalized as i32;
    let q = aliased_map_in(&c, &mut rng, schema).await;
    let sf = c.query(pb::QueryRequest { rerank: pb::Rerank::Superfeatures as i32, ..q.clone() }).await.unwrap();
    assert_eq!(sf.hits[0].score, 2.0, "normalised: 1.0 per modality");
    let r = c.query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, ..q.clone() }).await.unwrap();
    assert!(r.hits[0].score < 2.0, "fused: {:?}", r.hits[0]);

    // A per-kind default of the other kind's mode is refused at CreateMap, naming it.
    let mut schema = map_schema();
    schema.defaults.get_or_insert_with(Default::default).scoring_ransac = pb::Scoring::Normalized as i32;
    let e = c.create_map("bad", schema).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("schema.defaults.scoring_ransac"), "{e}");
}

#[tokio::test]
async fn missing_local_parts_are_explained() {
    let s = Server::start().await;
    let c = s.client().await;
    let mut rng = StdRng::seed_from_u64(23);
    let q = aliased_map(&c, &mut rng).await;
    let no_lidar = pb::QueryRequest { lidar: None, rerank: pb::Rerank::Ransac as i32, ..q.clone() };
    let e = c.query(no_lidar.clone()).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("lidar.descriptors"), "{e}");
    // Choosing the modality the query has is fine.
    let ok = c.query(pb::QueryRequest { modality: pb::Modality::Vision as i32, ..no_lidar }).await.unwrap();
    assert_eq!(ok.hits[0].place_id, 1);

    // A candidate without LiDAR features scores 0 for it and says so.
    let (vision, _) = random_local(&mut rng, 10, 0);
    let bare = pb::Place { lidar: None, ..place(q.global_descriptor.clone(), (vision, pb::LocalFeatures::default())) };
    let id = c.add_places("m", vec![bare]).await.unwrap().ids[0];
    let resp = c.query(pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, k: 10, ..q }).await.unwrap();
    let hit = resp.hits.iter().find(|h| h.place_id == id).unwrap();
    assert_eq!(hit.inliers_lidar, 0);
    assert!(hit.note.contains("candidate has no lidar keypoints"), "{}", hit.note);
}
