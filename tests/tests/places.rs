//! Adding, reading and deleting places; bad input is refused whole and loses nothing.

use placedb_client::{pb, Client};
use placedb_tests::{as_stored, random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use tonic::Code;

async fn map_with(c: &Client, name: &str) {
    c.create_map(name, schema(8, pb::Metric::Cosine)).await.unwrap();
}

#[tokio::test]
async fn added_places_come_back_byte_for_byte() {
    let s = Server::start().await;
    let c = s.client().await;
    map_with(&c, "m").await;
    let mut rng = StdRng::seed_from_u64(1);
    let batch: Vec<pb::Place> = (0..10).map(|i| random_place(&mut rng, 8, "r1", i)).collect();
    let resp = c.add_places("m", batch.clone()).await.unwrap();
    assert_eq!(resp.ids, (1..=10).collect::<Vec<u64>>());
    assert_eq!(resp.last_seq, 10);
    for (i, (p, id)) in batch.into_iter().zip(resp.ids).enumerate() {
        let got = c.get_place("m", id).await.unwrap();
        assert_eq!(got, as_stored(p, id, i as u64 + 1));
    }
    let info = c.get_map("m").await.unwrap();
    assert_eq!((info.place_count, info.last_seq), (10, 10));
}

#[tokio::test]
async fn client_ids_are_kept_and_duplicates_refused() {
    let s = Server::start().await;
    let c = s.client().await;
    map_with(&c, "m").await;
    let mut rng = StdRng::seed_from_u64(2);
    let mut a = random_place(&mut rng, 8, "r1", 1);
    a.id = 100;
    let b = random_place(&mut rng, 8, "r1", 2);
    let ids = c.add_places("m", vec![a.clone(), b]).await.unwrap().ids;
    assert_eq!(ids, [100, 101], "server ids start above the batch's own ids");

    let e = c.add_places("m", vec![a.clone()]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::AlreadyExists));
    assert!(e.to_string().contains("places[0].id"), "{e}");

    let mut c1 = random_place(&mut rng, 8, "r1", 3);
    c1.id = 500;
    let e = c.add_places("m", vec![c1.clone(), c1]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("places[1].id"), "{e}");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 2);
}

#[tokio::test]
async fn one_bad_place_refuses_the_whole_batch_and_names_it() {
    let s = Server::start().await;
    let c = s.client().await;
    map_with(&c, "m").await;
    let mut rng = StdRng::seed_from_u64(3);
    c.add_places("m", vec![random_place(&mut rng, 8, "r1", 0)]).await.unwrap();
    let before = c.get_map("m").await.unwrap();

    type Spoil = fn(&mut pb::Place);
    let cases: Vec<(Spoil, &str)> = vec![
        (|p| p.global_descriptors.get_mut("g").unwrap().values.push(1.0), "places[2].global_descriptors[\"g\"]"),
        (|p| p.global_descriptors.get_mut("g").unwrap().values[3] = f32::NAN, "places[2].global_descriptors[\"g\"][3]"),
        (|p| p.global_descriptors.get_mut("g").unwrap().values[0] = f32::INFINITY, "[0]: is inf"),
        (|p| p.global_descriptors.get_mut("g").unwrap().values.iter_mut().for_each(|v| *v = 0.0), "zero vector"),
        (|p| drop(p.global_descriptors.insert("nope".into(), pb::Vector { values: vec![1.0] })), "no such channel"),
        (|p| p.global_descriptors.clear(), "places[2].global_descriptors"),
        (|p| p.vision.as_mut().unwrap().descriptors.push(0.5), "places[2].vision.descriptors"),
        (|p| p.vision.as_mut().unwrap().keypoints.push(0.5), "places[2].vision.keypoints"),
        (|p| p.vision.as_mut().unwrap().superfeatures.pop().map_or((), drop), "places[2].vision.superfeatures"),
        (|p| p.lidar.as_mut().unwrap().descriptors.push(f32::NEG_INFINITY), "places[2].lidar.descriptors"),
        (|p| p.pose.as_mut().unwrap().x = f64::NAN, "places[2].pose"),
    ];
    for (spoil, needle) in cases {
        let mut batch: Vec<pb::Place> = (0..4).map(|i| random_place(&mut rng, 8, "r1", i)).collect();
        spoil(&mut batch[2]);
        let e = c.add_places("m", batch).await.unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{needle}: {e}");
        assert!(e.to_string().contains(needle), "expected {needle:?} in {e}");
    }
    let e = c.add_places("m", vec![]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    let e = c.add_places("nope", vec![random_place(&mut rng, 8, "r1", 0)]).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::NotFound));

    let after = c.get_map("m").await.unwrap();
    assert_eq!((after.place_count, after.last_seq), (before.place_count, before.last_seq), "nothing was written");
    assert_eq!(c.get_place("m", 2).await.unwrap_err().code(), Some(Code::NotFound));
}

#[tokio::test]
async fn oversized_requests_are_resource_exhausted_and_413() {
    let s = Server::start_with(&["--max-request-bytes", "65536"]).await;
    let c = s.client().await;
    c.create_map("m", schema(4096, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    let big: Vec<pb::Place> = (0..8).map(|i| random_place(&mut rng, 4096, "r1", i)).collect();
    let e = c.add_places("m", big).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::ResourceExhausted), "{e}");

    let body = format!("{{\"global_descriptor\": [{}]}}", vec!["0.5"; 40_000].join(","));
    let (status, v) = s.http_json("POST", "/v1/maps/m/query", Some(&body)).await;
    assert_eq!(status, 413, "{v}");
    assert_eq!(v["error"]["code"], "RESOURCE_EXHAUSTED");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 0);
}

#[tokio::test]
async fn deletes_over_grpc_and_rest() {
    let s = Server::start().await;
    let c = s.client().await;
    map_with(&c, "m").await;
    let mut rng = StdRng::seed_from_u64(5);
    let mut batch: Vec<pb::Place> = (0..6).map(|i| random_place(&mut rng, 8, "r1", i)).collect();
    batch.extend((0..4).map(|i| random_place(&mut rng, 8, "r2", 100 + i)));
    c.add_places("m", batch).await.unwrap();

    assert_eq!(c.delete_places("m", vec![1, 2, 2, 999]).await.unwrap(), 2, "unknown and repeated ids are not counted");
    assert_eq!(c.get_place("m", 1).await.unwrap_err().code(), Some(Code::NotFound));

    let (status, v) = s.http_json("DELETE", "/v1/maps/m/places/3", None).await;
    assert_eq!((status, v["deleted"].as_u64()), (200, Some(1)));
    assert_eq!(s.http("DELETE", "/v1/maps/m/places/3", None).await.0, 404);
    assert_eq!(s.http("GET", "/v1/maps/m/places/abc", None).await.0, 400);

    let (status, v) = s.http_json("GET", "/v1/maps/m/stats", None).await;
    assert_eq!(status, 200);
    assert_eq!(v["per_robot"]["r1"], 3);
    assert_eq!(v["per_robot"]["r2"], 4);
    assert_eq!(v["last_seq"], 13);
    assert!(v["bytes_on_disk"].as_u64().unwrap() > 0);

    // Paged listing in seq order, without descriptors.
    let (_, v) = s.http_json("GET", "/v1/maps/m/places?limit=2", None).await;
    let page: Vec<u64> =
        v["places"].as_array().unwrap().iter().map(|p| p["id"].as_str().unwrap().parse().unwrap()).collect();
    assert_eq!(page, [4, 5]);
    assert!(v["places"][0].get("global_descriptors").is_none());
    let next = v["next_after_seq"].as_u64().unwrap();
    let (_, v) = s.http_json("GET", &format!("/v1/maps/m/places?robot=r2&after_seq={next}&limit=100"), None).await;
    assert_eq!(v["places"].as_array().unwrap().len(), 4);

    let (status, _) = s.http_json("DELETE", "/v1/maps/m/places", None).await;
    assert_eq!(status, 400, "a bulk delete without a condition is refused");
    let (status, v) = s.http_json("DELETE", "/v1/maps/m/places?robot=r2&stamp_min_ns=102", None).await;
    assert_eq!((status, v["deleted"].as_u64()), (200, Some(2)));
    assert_eq!(c.get_map("m").await.unwrap().place_count, 5);

    let got = s.http_json("GET", "/v1/maps/m/places/4", None).await.1;
    assert_eq!(got["robot_id"], "r1");
    assert_eq!(got["global_descriptors"]["g"]["values"].as_array().unwrap().len(), 8);
}
