//! A fleet's retries and big requests, through the real server: a batch sent again under
//! its idempotency key is stored once (across a restart, and across two nodes on
//! PostgreSQL); a key reused for another batch is refused naming it; batches and deletes
//! past `[limits]` are refused before any work, naming the field; an overloaded server
//! skips a `Localize` keyframe in-band and keeps the stream.

use placedb_client::{pb, Client};
use placedb_tests::{random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;
use tonic::Code;

fn batch(rng: &mut StdRng, n: usize) -> Vec<pb::Place> {
    (0..n).map(|i| random_place(rng, 8, "rover", 1 + i as i64)).collect()
}

fn code<T: std::fmt::Debug>(r: Result<T, placedb_client::Error>) -> (Code, String) {
    match r.unwrap_err() {
        placedb_client::Error::Status(s) => (s.code(), s.message().to_string()),
        e => panic!("not a status: {e}"),
    }
}

#[tokio::test]
async fn a_keyed_batch_is_stored_once_even_across_a_restart() {
    let dir = tempfile::tempdir().unwrap();
    let s = Server::start_in(&dir.path().join("data"), &[]).await;
    let c = s.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(2);
    let places = batch(&mut rng, 5);
    let first = c.add_places_keyed("m", places.clone(), "rover-batch-1").await.unwrap();
    let again = c.add_places_keyed("m", places.clone(), "rover-batch-1").await.unwrap();
    assert_eq!(again, first, "a retry gets the first answer");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 5, "and adds nothing");

    let (code_, msg) = code(c.add_places_keyed("m", batch(&mut rng, 1), "rover-batch-1").await);
    assert_eq!(code_, Code::FailedPrecondition, "{msg}");
    assert!(msg.contains("rover-batch-1"), "names the key: {msg}");
    let (code_, msg) = code(c.add_places_keyed("m", places.clone(), &"k".repeat(129)).await);
    assert_eq!(code_, Code::InvalidArgument);
    assert!(msg.contains("idempotency_key"), "{msg}");

    // The helper sets a fresh key per batch: a second batch is a second batch.
    let helped = c.add_places_idempotent("m", places.clone()).await.unwrap();
    assert!(helped.ids.iter().all(|id| !first.ids.contains(id)));

    s.kill9().await;
    let s = Server::start_in(&dir.path().join("data"), &[]).await;
    let c = s.client().await;
    assert_eq!(c.add_places_keyed("m", places, "rover-batch-1").await.unwrap(), first, "keys survive kill -9");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 10);
}

#[tokio::test]
async fn batches_and_deletes_past_the_limits_are_refused_naming_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("placedb.toml");
    std::fs::write(&config, "[limits]\nmax_batch_places = 10\nmax_delete_ids = 20\n").unwrap();
    let s = Server::start_with(&["--config", config.to_str().unwrap()]).await;
    let c = s.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let (code_, msg) = code(c.add_places("m", batch(&mut rng, 11)).await);
    assert_eq!(code_, Code::InvalidArgument);
    assert!(msg.contains("places") && msg.contains("max_batch_places"), "{msg}");
    c.add_places("m", batch(&mut rng, 10)).await.unwrap();
    let (code_, msg) = code(c.delete_places("m", (1..=21).collect()).await);
    assert_eq!(code_, Code::InvalidArgument);
    assert!(msg.contains("ids") && msg.contains("max_delete_ids"), "{msg}");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 10, "nothing was added or deleted by the refused calls");
    // REST too.
    let places: Vec<serde_json::Value> = (0..11)
        .map(|_| serde_json::json!({"robot_id": "r", "global_descriptors": {"g": {"values": vec![0.0f32; 8]}}}))
        .collect();
    let body = serde_json::json!({ "places": places }).to_string();
    let (status, v) = s.http_json("POST", "/v1/maps/m/places", Some(&body)).await;
    assert_eq!(status, 400, "{v}");
    assert!(v.to_string().contains("max_batch_places"), "{v}");
}

#[tokio::test]
async fn an_overloaded_server_skips_a_localize_keyframe_and_keeps_the_stream() {
    // One request at a time, and no waiting for a turn.
    let s = Server::start_with(&["--max-concurrent-requests", "1", "--queue-wait-ms", "1"]).await;
    let c = s.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    c.add_places("m", batch(&mut rng, 3)).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(4);
    let mut answers = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let keyframe = |rng: &mut StdRng| pb::LocalizeRequest {
        keyframe: Some(random_place(rng, 8, "scout", 1_000)),
        query: Some(pb::QueryRequest { map: "m".into(), k: 2, ..Default::default() }),
        add: false,
        locals: vec![],
        ..Default::default()
    };
    tx.send(keyframe(&mut rng)).await.unwrap();
    let ok = answers.next().await.unwrap().unwrap();
    assert!(ok.refused.is_none() && !ok.hits.is_empty(), "{ok:?}");

    // Hold the only permit: a REST upload whose body has not finished keeps it while the
    // body is read.
    let mut hold = tokio::net::TcpStream::connect(&s.http).await.unwrap();
    let head = format!(
        "POST /v1/maps/m/places HTTP/1.1\r\nHost: {}\r\nContent-Type: application/json\r\nContent-Length: 1000000\r\n\r\n{{",
        s.http
    );
    tokio::io::AsyncWriteExt::write_all(&mut hold, head.as_bytes()).await.unwrap();
    // Keyframes start once the upload holds the permit (a keyframe running as its head
    // arrived would get it refused instead); /metrics never needs a permit.
    let deadline = Instant::now() + Duration::from_secs(20);
    while !s.http("GET", "/metrics", None).await.1.lines().any(|l| l == "placedb_requests_in_flight 1") {
        assert!(Instant::now() < deadline, "the upload never took the permit");
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    let refused = loop {
        tx.send(keyframe(&mut rng)).await.unwrap();
        let r = answers.next().await.unwrap().expect("the stream goes on");
        if let Some(refused) = r.refused {
            break refused;
        }
        assert!(Instant::now() < deadline, "the held permit never made a keyframe wait");
    };
    assert_eq!(refused.code, Code::ResourceExhausted as i32);
    assert!(refused.message.contains("max_concurrent_requests"), "{}", refused.message);
    drop(hold);
    // The stream is still open: once the permit is back, keyframes are answered again.
    let answered = loop {
        tx.send(keyframe(&mut rng)).await.unwrap();
        let r = answers.next().await.unwrap().unwrap();
        if r.refused.is_none() {
            break r;
        }
        assert!(Instant::now() < deadline, "keyframes stayed refused after the permit came back");
    };
    assert!(!answered.hits.is_empty());
}

#[tokio::test]
async fn a_keyed_batch_retried_on_the_other_node_is_stored_once() {
    let Some(db) = placedb_tests::pg::Db::new() else { return };
    let a = Server::start_with(&["--store", &db.url]).await;
    let b = Server::start_with(&["--store", &db.url]).await;
    let (ca, cb): (Client, Client) = (a.client().await, b.client().await);
    ca.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while cb.get_map("m").await.is_err() {
        assert!(Instant::now() < deadline, "node b never saw the map");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mut rng = StdRng::seed_from_u64(5);
    let places = batch(&mut rng, 4);
    let first = ca.add_places_keyed("m", places.clone(), "k-1").await.unwrap();
    // A robot whose link to node a broke retries on node b, which may not have caught up.
    assert_eq!(cb.add_places_keyed("m", places.clone(), "k-1").await.unwrap(), first);
    let (code_, _) = code(cb.add_places_keyed("m", batch(&mut rng, 1), "k-1").await);
    assert_eq!(code_, Code::FailedPrecondition);
    // Both at once, under a fresh key: stored once.
    let (ra, rb) =
        tokio::join!(ca.add_places_keyed("m", places.clone(), "k-2"), cb.add_places_keyed("m", places, "k-2"));
    assert_eq!(ra.unwrap(), rb.unwrap());
    let info = ca.get_map("m").await.unwrap();
    assert_eq!(info.place_count, 8, "{info:?}");
}

#[tokio::test]
async fn open_localize_streams_are_capped_like_watch() {
    let s = Server::start_with(&["--max-watch-streams", "1"]).await;
    let c = s.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let open = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    let (_tx2, rx2) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let e = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx2)).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::ResourceExhausted), "{e}");
    assert!(e.to_string().contains("max_watch_streams"), "{e}");
    let (_, metrics) = s.http("GET", "/metrics", None).await;
    assert!(metrics.lines().any(|l| l == "placedb_localize_streams_open 1"), "{metrics}");
    // The robot ends its session: no more keyframes, answers no longer read.
    drop((tx, open));
    // The slot comes back when the stream closes (a bound on a hang, not a timing).
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let (_tx3, rx3) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
        match c.localize(tokio_stream::wrappers::ReceiverStream::new(rx3)).await {
            Ok(_) => break,
            Err(e) if e.code() == Some(Code::ResourceExhausted) && Instant::now() < deadline => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Err(e) => panic!("{e}"),
        }
    }
}
