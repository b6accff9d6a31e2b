//! The overload answer, end to end: with `--max-concurrent-requests 1`, an upload that
//! holds the one turn makes the next gRPC call RESOURCE_EXHAUSTED and the next REST call
//! 429 with `Retry-After`, while health and /metrics keep answering; once the upload
//! ends, requests are served again.

use placedb_client::pb;
use placedb_tests::{schema, Server};
use std::time::Duration;

/// The `placedb_requests_in_flight` gauge from /metrics.
async fn in_flight(server: &Server) -> f64 {
    let (_, text) = server.http("GET", "/metrics", None).await;
    text.lines()
        .find_map(|l| l.strip_prefix("placedb_requests_in_flight "))
        .and_then(|v| v.parse().ok())
        .expect("placedb_requests_in_flight in /metrics")
}

#[tokio::test]
async fn past_max_concurrent_requests_both_surfaces_answer_overload_and_health_still_answers() {
    let server = Server::start_with(&["--max-concurrent-requests", "1", "--queue-wait-ms", "20"]).await;
    let client = server.client().await;
    client.create_map("m", schema(8, pb::Metric::Cosine)).await.unwrap();

    // An import whose upload never ends holds the only turn.
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::ImportMapRequest>(4);
    tx.send(pb::ImportMapRequest { map: "incoming".into(), data: b"PLACEDB".to_vec() }).await.unwrap();
    let upload = {
        let raw = client.raw();
        let req = client.request(tokio_stream::wrappers::ReceiverStream::new(rx));
        tokio::spawn(async move { raw.clone().import_map(req).await })
    };
    // /metrics is exempt, so it can watch the upload take its turn (a bound, not a timing).
    let mut polls = 0;
    while in_flight(&server).await < 1.0 {
        polls += 1;
        assert!(polls < 2000, "the upload never took its turn");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }

    let err = client.list_maps().await.expect_err("no turn left");
    let status = match err {
        placedb_client::Error::Status(s) => s,
        other => panic!("expected a status, got {other}"),
    };
    assert_eq!(status.code(), tonic::Code::ResourceExhausted, "{status:?}");
    assert!(status.message().contains("max_concurrent_requests"), "{}", status.message());

    let (code, body) = server.http("GET", "/v1/maps", None).await;
    assert_eq!(code, 429, "{body}");
    assert!(body.contains("RESOURCE_EXHAUSTED") && body.contains("queue_wait_ms"), "{body}");
    let raw = raw_head(&server.http, "/v1/maps").await;
    assert!(raw.to_ascii_lowercase().contains("retry-after: 1"), "{raw}");

    // Health is exempt: an overloaded node is still visibly alive.
    let mut health = tonic_health::pb::health_client::HealthClient::new(server.channel().await);
    let h = health.check(tonic_health::pb::HealthCheckRequest { service: String::new() }).await.unwrap();
    assert_eq!(h.into_inner().status, tonic_health::pb::health_check_response::ServingStatus::Serving as i32);
    let (code, _) = server.http("GET", "/healthz", None).await;
    assert_eq!(code, 200);

    // The refusals are counted.
    let (_, metrics) = server.http("GET", "/metrics", None).await;
    let refused: f64 = metrics
        .lines()
        .find_map(|l| l.strip_prefix("placedb_requests_refused_overload "))
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(refused >= 3.0, "{metrics}");

    // The upload ends (badly: it is not a snapshot); its turn comes back.
    drop(tx);
    let imported = upload.await.unwrap();
    assert_eq!(imported.unwrap_err().code(), tonic::Code::InvalidArgument);
    let maps = client.list_maps().await.expect("served again");
    assert_eq!(maps.len(), 1);
    let (code, _) = server.http("GET", "/v1/maps", None).await;
    assert_eq!(code, 200);
}

/// The raw response head of a GET, to read headers the harness does not return.
async fn raw_head(addr: &str, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let text = String::from_utf8_lossy(&raw).into_owned();
    text.split("\r\n\r\n").next().unwrap_or_default().to_string()
}
