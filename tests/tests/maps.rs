//! Map management over gRPC and REST, against the real server.

use placedb_client::{channel, pb};
use placedb_tests::{schema, Server};
use tonic::Code;

#[tokio::test]
async fn create_get_list_delete_over_grpc() {
    let s = Server::start().await;
    let c = s.client().await;
    let info = c.create_map("etna", schema(16, pb::Metric::Cosine)).await.unwrap();
    assert_eq!(info.name, "etna");
    assert_eq!((info.place_count, info.last_seq), (0, 0));
    let got = c.get_map("etna").await.unwrap();
    assert_eq!(got.schema, info.schema);
    assert_eq!(got.schema.unwrap().vision.unwrap().keypoint_dim, 2);

    let e = c.create_map("etna", schema(16, pb::Metric::Cosine)).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::AlreadyExists));

    c.create_map("atacama", schema(8, pb::Metric::L2)).await.unwrap();
    let names: Vec<String> = c.list_maps().await.unwrap().into_iter().map(|m| m.name).collect();
    assert_eq!(names, ["atacama", "etna"]);

    c.delete_map("etna").await.unwrap();
    assert_eq!(c.get_map("etna").await.unwrap_err().code(), Some(Code::NotFound));
    assert_eq!(c.delete_map("etna").await.unwrap_err().code(), Some(Code::NotFound));
}

#[tokio::test]
async fn bad_names_and_schemas_are_refused_naming_the_field() {
    let s = Server::start().await;
    let c = s.client().await;
    for (name, field) in [("", "name"), ("a/b", "name"), (&"x".repeat(200)[..], "name")] {
        let e = c.create_map(name, schema(4, pb::Metric::L2)).await.unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{name:?}");
        assert!(e.to_string().contains(field), "{e}");
    }
    let cases: Vec<(pb::MapSchema, &str)> = vec![
        (pb::MapSchema::default(), "schema.channels"),
        (
            pb::MapSchema { channels: vec![channel("g", 0, pb::Metric::L2)], ..Default::default() },
            "schema.channels[0].dim",
        ),
        (
            pb::MapSchema { channels: vec![channel("g", 100_000, pb::Metric::L2)], ..Default::default() },
            "schema.channels[0].dim",
        ),
        (
            pb::MapSchema { channels: vec![channel("g", 4, pb::Metric::Unspecified)], ..Default::default() },
            "schema.channels[0].metric",
        ),
        (
            pb::MapSchema {
                channels: vec![channel("g", 4, pb::Metric::L2)],
                lidar: Some(pb::LocalSchema { descriptor_dim: 32, keypoint_dim: 2, ..Default::default() }),
                ..Default::default()
            },
            "schema.lidar.keypoint_dim",
        ),
    ];
    for (sch, field) in cases {
        let e = c.create_map("m", sch).await.unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument));
        assert!(e.to_string().contains(field), "expected {field} in {e}");
    }
    assert!(c.list_maps().await.unwrap().is_empty(), "a refused create leaves nothing behind");
}

#[tokio::test]
async fn rest_admin_routes_and_errors() {
    let s = Server::start().await;
    assert_eq!(s.http("GET", "/healthz", None).await.0, 200);

    let body = r#"{"name":"etna","schema":{"channels":[{"name":"umf","dim":4,"metric":"METRIC_COSINE"}],
                   "vision":{"descriptor_dim":8}}}"#;
    let (status, v) = s.http_json("POST", "/v1/maps", Some(body)).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["name"], "etna");
    assert_eq!(v["schema"]["channels"][0]["metric"], "METRIC_COSINE");

    let (status, v) = s.http_json("POST", "/v1/maps", Some(body)).await;
    assert_eq!(status, 409);
    assert_eq!(v["error"]["code"], "ALREADY_EXISTS");

    let (status, v) = s.http_json("POST", "/v1/maps", Some("{\"name\": \"x\", ")).await;
    assert_eq!(status, 400);
    assert_eq!(v["error"]["code"], "INVALID_ARGUMENT");
    assert!(v["error"]["message"].as_str().unwrap().contains("malformed JSON"), "{v}");

    let (status, v) =
        s.http_json("POST", "/v1/maps", Some(r#"{"name":"y","schema":{"channels":[{"name":"g","dim":4}]}}"#)).await;
    assert_eq!(status, 400);
    assert!(v["error"]["message"].as_str().unwrap().contains("schema.channels[0].metric"), "{v}");

    let (status, v) = s.http_json("GET", "/v1/maps", None).await;
    assert_eq!(status, 200);
    assert_eq!(v["maps"].as_array().unwrap().len(), 1);

    let (status, v) = s.http_json("GET", "/v1/maps/nope", None).await;
    assert_eq!(status, 404);
    assert_eq!(v["error"]["code"], "NOT_FOUND");

    let (status, v) = s.http_json("GET", "/v1/maps/etna/stats", None).await;
    assert_eq!(status, 200);
    assert_eq!(v["place_count"], 0);

    let (status, _) = s.http_json("DELETE", "/v1/maps/etna", None).await;
    assert_eq!(status, 200);
    assert_eq!(s.http("GET", "/v1/maps/etna", None).await.0, 404);

    let (status, text) = s.http("GET", "/metrics", None).await;
    assert_eq!(status, 200);
    assert!(
        text.contains("placedb_requests_total{surface=\"http\",method=\"POST /v1/maps\",code=\"ALREADY_EXISTS\"} 1"),
        "{text}"
    );
    assert!(
        text.contains("placedb_request_duration_seconds_count{surface=\"http\",method=\"POST /v1/maps\"} 4"),
        "{text}"
    );
}

#[tokio::test]
async fn sigterm_stops_cleanly_and_maps_persist() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let s = Server::start_in(&dir, &[]).await;
    s.client().await.create_map("keep", schema(4, pb::Metric::L2)).await.unwrap();
    assert_eq!(s.terminate().await, Some(0), "SIGTERM exits 0");
    let s2 = Server::start_in(&dir, &[]).await;
    assert_eq!(s2.client().await.get_map("keep").await.unwrap().name, "keep");
}
