//! Map snapshots through the real server: export over gRPC and REST, import under a new
//! name, exports that race concurrent writers, damaged files, and the move to sled.

use placedb_client::{pb, Client};
use placedb_tests::{http_request, random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::collections::BTreeSet;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tonic::Code;

const ADMIN: &str = "admin-token-for-tests-0123456789";
const DIM: usize = 16;

async fn admin(s: &Server) -> Client {
    s.client().await.with_token(ADMIN).unwrap()
}

async fn register(s: &Server, map: &str, robot: &str) -> String {
    let body = format!("{{\"robot_id\":\"{robot}\"}}");
    let (status, v) = s.http_as(ADMIN, "POST", &format!("/v1/maps/{map}/robots"), Some(&body)).await;
    assert_eq!(status, 201, "{v}");
    v["token"].as_str().unwrap().to_string()
}

/// A map "m" with a registered robot "rover" that added `n` places (one deleted).
async fn populated(s: &Server, n: usize) -> (Client, String) {
    populated_dim(s, n, DIM).await
}

async fn populated_dim(s: &Server, n: usize, dim: usize) -> (Client, String) {
    let c = admin(s).await;
    c.create_map("m", schema(dim as u32, pb::Metric::Cosine)).await.unwrap();
    let token = register(s, "m", "rover").await;
    let robot = c.with_token(&token).unwrap();
    let mut rng = StdRng::seed_from_u64(7);
    for b in 0..n / 10 {
        let places = (0..10).map(|i| random_place(&mut rng, dim, "rover", (b * 10 + i) as i64)).collect();
        robot.add_places("m", places).await.unwrap();
    }
    c.delete_places("m", vec![3]).await.unwrap();
    (c, token)
}

async fn export_grpc(c: &Client, map: &str) -> Vec<u8> {
    let mut out = Vec::new();
    let n = c.export_map_to(map, &mut out, |_| {}).await.unwrap();
    assert_eq!(n, out.len() as u64);
    out
}

async fn import_grpc(c: &Client, map: &str, file: Vec<u8>) -> Result<pb::MapInfo, placedb_client::Error> {
    let chunks: Vec<Vec<u8>> = file.chunks(1000).map(<[u8]>::to_vec).collect();
    c.import_map(map, tokio_stream::iter(chunks)).await
}

/// Every place of a map, (id, seq) in seq order, via the REST listing.
async fn listing(s: &Server, map: &str) -> Vec<(u64, u64)> {
    let (status, v) = s.http_as(ADMIN, "GET", &format!("/v1/maps/{map}/places?limit=10000"), None).await;
    assert_eq!(status, 200, "{v}");
    v["places"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["id"].as_str().unwrap().parse().unwrap(), p["seq"].as_str().unwrap().parse().unwrap()))
        .collect()
}

async fn assert_same_places(a: &Client, am: &str, b: &Client, bm: &str, ids: &[(u64, u64)]) {
    for (id, _) in ids {
        assert_eq!(a.get_place(am, *id).await.unwrap(), b.get_place(bm, *id).await.unwrap(), "place {id}");
    }
}

/// `GET` a binary body over HTTP/1.1 (the export streams it chunked).
async fn http_get_bytes(addr: &str, path: &str) -> (u16, String, Vec<u8>) {
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    let head =
        format!("GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nAuthorization: Bearer {ADMIN}\r\n\r\n");
    s.write_all(head.as_bytes()).await.unwrap();
    let mut raw = Vec::new();
    s.read_to_end(&mut raw).await.unwrap();
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").expect("a response head");
    let head = String::from_utf8_lossy(&raw[..split]).to_ascii_lowercase();
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    let mut rest = &raw[split + 4..];
    if !head.contains("transfer-encoding: chunked") {
        return (status, head, rest.to_vec());
    }
    let mut body = Vec::new();
    loop {
        let eol = rest.windows(2).position(|w| w == b"\r\n").unwrap();
        let n = usize::from_str_radix(std::str::from_utf8(&rest[..eol]).unwrap().trim(), 16).unwrap();
        if n == 0 {
            return (status, head, body);
        }
        body.extend_from_slice(&rest[eol + 2..eol + 2 + n]);
        rest = &rest[eol + 2 + n + 2..];
    }
}

async fn post_snapshot(s: &Server, map: &str, file: &[u8]) -> (u16, serde_json::Value) {
    let (status, text) =
        http_request(&s.http, "POST", &format!("/v1/maps/{map}/snapshot"), Some(file), Some(ADMIN)).await;
    (status, serde_json::from_str(&text).unwrap_or_else(|e| panic!("not JSON ({e}): {text}")))
}

#[tokio::test]
async fn export_then_import_under_a_new_name_keeps_everything() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let (c, _) = populated(&s, 40).await;
    let file = export_grpc(&c, "m").await;
    let info = import_grpc(&c, "copy", file.clone()).await.unwrap();
    let orig = c.get_map("m").await.unwrap();
    assert_eq!((info.place_count, info.last_seq), (orig.place_count, orig.last_seq));
    assert_eq!((info.place_count, info.last_seq), (39, 41));
    assert_eq!(info.schema, orig.schema);
    let ids = listing(&s, "copy").await;
    assert_eq!(ids, listing(&s, "m").await, "same ids and seqs, in seq order");
    assert_same_places(&c, "m", &c, "copy", &ids).await;
    let (_, robots) = s.http_as(ADMIN, "GET", "/v1/maps/copy/robots", None).await;
    assert_eq!(robots["robots"][0]["robot_id"], "rover");

    // Counters carry over: the next place gets the next id and a seq above the old last.
    let mut rng = StdRng::seed_from_u64(99);
    let added = c.add_places("copy", vec![random_place(&mut rng, DIM, "rover", 1000)]).await.unwrap();
    assert_eq!((added.ids, added.last_seq), (vec![41], 42));
    // The imported map's log starts empty: a resume from before it is refused.
    let e = c.watch(pb::WatchRequest { map: "copy".into(), after_seq: 10, ..Default::default() }).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::OutOfRange), "{e}");
    assert_eq!(import_grpc(&c, "copy", file).await.unwrap_err().code(), Some(Code::AlreadyExists));
}

#[tokio::test]
async fn an_export_racing_writers_is_a_consistent_prefix() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    // About 8 MiB: more than the server's channel and the transport hold, so the server
    // is still reading its view while the client reads slowly and writers go on.
    const BIG: usize = 1024;
    let (c, token) = populated_dim(&s, 2000, BIG).await;
    let robot = c.with_token(&token).unwrap();
    let (stop, acked_during) = (Arc::new(AtomicBool::new(false)), Arc::new(AtomicU64::new(0)));
    let exporting = Arc::new(AtomicBool::new(false));
    let writer = {
        let (stop, acked, exporting) = (stop.clone(), acked_during.clone(), exporting.clone());
        tokio::spawn(async move {
            let mut rng = StdRng::seed_from_u64(3);
            while !stop.load(Ordering::SeqCst) {
                let places = (0..5).map(|i| random_place(&mut rng, BIG, "rover", i)).collect();
                robot.add_places("m", places).await.unwrap();
                if exporting.load(Ordering::SeqCst) {
                    acked.fetch_add(1, Ordering::SeqCst);
                }
            }
        })
    };
    tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    // Read the export slowly, so writers keep going while the server holds its view.
    let mut stream = c.export_map("m").await.unwrap();
    let mut file = Vec::new();
    let mut chunks = 0;
    while let Some(chunk) = stream.message().await.unwrap() {
        file.extend_from_slice(&chunk.data);
        chunks += 1;
        // Count writes acknowledged from the first chunk until half the file is in.
        exporting.store(chunks < 4, Ordering::SeqCst);
        tokio::time::sleep(std::time::Duration::from_millis(150)).await;
    }
    assert!(chunks >= 8, "the file came in {chunks} chunks");
    exporting.store(false, Ordering::SeqCst);
    stop.store(true, Ordering::SeqCst);
    writer.await.unwrap();
    assert!(acked_during.load(Ordering::SeqCst) > 0, "writes went on during the export");

    let info = import_grpc(&c, "snap", file).await.unwrap();
    let snap = listing(&s, "snap").await;
    let prefix: Vec<(u64, u64)> = listing(&s, "m").await.into_iter().filter(|(_, seq)| *seq <= info.last_seq).collect();
    assert_eq!(snap, prefix, "exactly the places up to the snapshot's last seq");
    assert!(c.get_map("m").await.unwrap().last_seq > info.last_seq, "the map moved on past the snapshot");
    assert_same_places(&c, "m", &c, "snap", &snap[snap.len() - 20..]).await;
}

#[tokio::test]
async fn damaged_files_are_refused_and_create_nothing() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let (c, _) = populated(&s, 20).await;
    let file = export_grpc(&c, "m").await;
    let mut flipped = file.clone();
    flipped[file.len() / 2] ^= 0x04;
    let cut = file.len() - 10;
    for (bad, expect) in [
        (&file[..cut], format!("snapshot truncated after {cut} bytes")),
        (&flipped[..], "checksum mismatch".to_string()),
        (&b"{\"name\": \"m\"}"[..], "not a placedb snapshot".to_string()),
        (&[][..], "truncated after 0 bytes".to_string()),
    ] {
        let (status, v) = post_snapshot(&s, "n", bad).await;
        assert_eq!(status, 400, "{v}");
        assert_eq!(v["error"]["code"], "INVALID_ARGUMENT");
        assert!(v["error"]["message"].as_str().unwrap().contains(&expect), "{v}");
        let (status, _) = s.http_as(ADMIN, "GET", "/v1/maps/n", None).await;
        assert_eq!(status, 404, "nothing was created");
    }
    let e = import_grpc(&c, "n", file[..cut].to_vec()).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::InvalidArgument));
    assert!(e.to_string().contains("truncated"), "{e}");
    let (status, v) = post_snapshot(&s, "m", &file).await;
    assert_eq!(status, 409, "{v}");
    let (status, v) = post_snapshot(&s, "bad%20name", &file).await;
    assert_eq!(status, 400, "{v}");
    let (status, maps) = s.http_as(ADMIN, "GET", "/v1/maps", None).await;
    assert_eq!((status, maps["maps"].as_array().unwrap().len()), (200, 1), "{maps}");
    let (status, v) = post_snapshot(&s, "n", &file).await;
    assert_eq!(status, 201, "the whole file still imports: {v}");
}

#[tokio::test]
async fn a_rest_export_moves_a_map_to_sled_with_its_robots() {
    let src = Server::start_with(&["--admin-token", ADMIN]).await;
    let (c, token) = populated(&src, 30).await;
    let (status, head, file) = http_get_bytes(&src.http, "/v1/maps/m/snapshot").await;
    assert_eq!(status, 200, "{head}");
    assert!(head.contains("content-type: application/octet-stream"), "{head}");
    let (status, _, _) = http_get_bytes(&src.http, "/v1/maps/nope/snapshot").await;
    assert_eq!(status, 404);

    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let dst = Server::start_in(&dir, &["--store", "sled", "--admin-token", ADMIN]).await;
    let (status, v) = post_snapshot(&dst, "m", &file).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["place_count"], "29");
    let d = admin(&dst).await;
    let ids = listing(&dst, "m").await;
    assert_eq!(ids, listing(&src, "m").await);
    assert_same_places(&c, "m", &d, "m", &ids).await;
    // The robot's token (it names map "m") works on the imported map.
    let robot = dst.client().await.with_token(&token).unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    let added = robot.add_places("m", vec![random_place(&mut rng, DIM, "rover", 9)]).await.unwrap();
    assert_eq!(added.last_seq, 32);
    // The imported map survives a restart of the sled server.
    drop(d);
    assert_eq!(dst.terminate().await, Some(0));
    let again = Server::start_in(&dir, &["--store", "sled", "--admin-token", ADMIN]).await;
    assert_eq!(admin(&again).await.get_map("m").await.unwrap().place_count, 30);
    let seen: BTreeSet<u64> = listing(&again, "m").await.into_iter().map(|(id, _)| id).collect();
    assert_eq!(seen.len(), 30);
}

#[tokio::test]
async fn a_rest_import_streams_past_the_request_limit_and_stops_at_max_snapshot_bytes() {
    // A snapshot several times the REST body limit: streamed to the spool, not buffered.
    let s = Server::start_with(&["--admin-token", ADMIN, "--max-request-bytes", "8192"]).await;
    let (c, _) = populated(&s, 60).await;
    let file = export_grpc(&c, "m").await;
    assert!(file.len() > 2 * 8192, "the file is larger than the body limit ({} bytes)", file.len());
    let (status, v) = post_snapshot(&s, "copy", &file).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["place_count"], "59", "proto3 JSON writes uint64 as a string");
    assert_eq!(listing(&s, "copy").await, listing(&s, "m").await);

    // With --max-snapshot-bytes the same file is refused on both faces, and nothing is made.
    let limit = (file.len() / 2).to_string();
    let s = Server::start_with(&["--admin-token", ADMIN, "--max-snapshot-bytes", &limit]).await;
    let c = admin(&s).await;
    let (status, v) = post_snapshot(&s, "copy", &file).await;
    assert_eq!(status, 413, "{v}");
    assert!(v.to_string().contains("max_snapshot_bytes"), "{v}");
    let e = import_grpc(&c, "copy", file.clone()).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::ResourceExhausted), "{e}");
    assert!(e.to_string().contains("max_snapshot_bytes"), "{e}");
    assert_eq!(c.get_map("copy").await.unwrap_err().code(), Some(Code::NotFound));
    let spool: Vec<_> = std::fs::read_dir(s.data_dir.join("import-spool")).unwrap().flatten().collect();
    assert!(spool.is_empty(), "the refused uploads left nothing in the spool: {spool:?}");
}
