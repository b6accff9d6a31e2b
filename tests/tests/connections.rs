//! Connections that say nothing cannot hold the server hostage: a silent connection and a
//! request head trickled part-way are closed after `--request-head-timeout-s`, on both
//! listeners, and with `--max-connections` reached by silent clients a real client is
//! served as soon as they are cut off.

use placedb_tests::Server;
use std::time::Duration;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// Reads until the server closes the connection; `None` if it is still open after
/// `bound` (a bound on a hung test, far above the 1 s timeout under test).
async fn closed_within(s: &mut TcpStream, bound: Duration) -> Option<Vec<u8>> {
    let mut got = Vec::new();
    tokio::time::timeout(bound, async {
        let mut buf = [0u8; 4096];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    })
    .await
    .ok()
    .map(|_| got)
}

#[tokio::test]
async fn silent_and_trickling_connections_are_closed_on_both_listeners() {
    let server = Server::start_with(&["--request-head-timeout-s", "1"]).await;
    let bound = Duration::from_secs(30);

    let mut silent_grpc = TcpStream::connect(&server.grpc).await.unwrap();
    let mut silent_http = TcpStream::connect(&server.http).await.unwrap();
    let mut trickle = TcpStream::connect(&server.http).await.unwrap();
    trickle.write_all(b"GET /v1/maps HTTP/1.1\r\nHost: x\r\n").await.unwrap();

    assert!(closed_within(&mut silent_grpc, bound).await.is_some(), "silent gRPC connection left open");
    assert!(closed_within(&mut silent_http, bound).await.is_some(), "silent REST connection left open");
    let answer = closed_within(&mut trickle, bound).await.expect("half a request head left open");
    let text = String::from_utf8_lossy(&answer);
    assert!(!text.contains("\"maps\""), "a request that never finished its head was served: {text}");

    // Real clients are unaffected.
    let (code, _) = server.http("GET", "/v1/maps", None).await;
    assert_eq!(code, 200);
    assert!(server.client().await.list_maps().await.unwrap().is_empty());
}

#[tokio::test]
async fn silent_clients_at_max_connections_cannot_lock_out_a_real_one() {
    let server = Server::start_with(&["--request-head-timeout-s", "1", "--max-connections", "4"]).await;
    let mut silent = Vec::new();
    for _ in 0..4 {
        silent.push(TcpStream::connect(&server.http).await.unwrap());
    }
    // The fifth waits in the backlog until the silent ones are cut off, then is served.
    let (code, body) = tokio::time::timeout(Duration::from_secs(30), server.http("GET", "/v1/maps", None))
        .await
        .expect("a real client was locked out by silent connections");
    assert_eq!(code, 200, "{body}");
    for mut s in silent {
        assert!(closed_within(&mut s, Duration::from_secs(30)).await.is_some());
    }
}
