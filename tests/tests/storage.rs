//! The storage backends from outside: `--store` picks redb (default) or sled, a data
//! directory of the other backend is refused with what to do, and the event log's
//! retention answers a resume from before it with OUT_OF_RANGE, and a place record
//! broken on disk stops start-up naming it, or is quarantined with `--quarantine-corrupt`.

use placedb_client::pb;
use placedb_tests::{binary, random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use redb::ReadableTable;
use tokio_stream::StreamExt;

async fn fill(server: &Server, n: u64) -> Vec<pb::Place> {
    let c = server.client().await;
    c.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(7);
    let mut out = Vec::new();
    for i in 0..n {
        let p = random_place(&mut rng, 8, "rover", i as i64);
        let id = c.add_places("m", vec![p.clone()]).await.unwrap().ids[0];
        out.push(c.get_place("m", id).await.unwrap());
    }
    out
}

/// Runs `placedb serve` on `dir` expecting it to refuse to start; returns its stderr.
async fn refused(dir: &std::path::Path, args: &[&str]) -> String {
    let out = tokio::process::Command::new(binary())
        .arg("serve")
        .arg("--data-dir")
        .arg(dir)
        .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
        .args(args)
        .output()
        .await
        .unwrap();
    assert!(!out.status.success(), "the server started on the other backend's data");
    String::from_utf8_lossy(&out.stderr).into_owned()
}

#[tokio::test]
async fn each_backend_keeps_its_data_and_refuses_the_others_directory() {
    let tmp = tempfile::tempdir().unwrap();
    for (store, other) in [("sled", "redb"), ("redb", "sled")] {
        let dir = tmp.path().join(store);
        let server = Server::start_in(&dir, &["--store", store]).await;
        let places = fill(&server, 3).await;
        assert_eq!(server.terminate().await, Some(0));

        let err = refused(&dir, &["--store", other]).await;
        assert!(err.contains(&format!("--store {store}")), "{other} on a {store} directory: {err}");

        let again = Server::start_in(&dir, &["--store", store]).await;
        let c = again.client().await;
        for p in &places {
            assert_eq!(&c.get_place("m", p.id).await.unwrap(), p, "{store}: place {} after restart", p.id);
        }
    }
    let err = refused(&tmp.path().join("x"), &["--store", "mongodb"]).await;
    assert!(err.contains("expected redb (default), sled or a postgres://"), "{err}");
}

#[tokio::test]
async fn watch_from_before_the_retained_log_is_out_of_range() {
    let server = Server::start_with(&["--retain-events", "5"]).await;
    fill(&server, 20).await;
    let c = server.client().await;
    let watch = |after_seq| c.watch(pb::WatchRequest { map: "m".into(), after_seq, ..Default::default() });

    let status = match watch(0).await {
        Err(placedb_client::Error::Status(s)) => s,
        Err(e) => panic!("{e}"),
        Ok(mut s) => s.next().await.expect("an answer").expect_err("events that retention dropped"),
    };
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");
    assert!(status.message().contains("snapshot"), "says what to do: {}", status.message());

    let status = match watch(21).await {
        Err(placedb_client::Error::Status(s)) => s,
        Err(e) => panic!("{e}"),
        Ok(mut s) => s.next().await.expect("an answer").expect_err("a seq the map never had"),
    };
    assert_eq!(status.code(), tonic::Code::OutOfRange, "{status:?}");

    // From within what is kept, every later event arrives in order.
    let mut s = watch(17).await.unwrap();
    for seq in 18..=20 {
        assert_eq!(s.next().await.unwrap().unwrap().seq, seq);
    }
}

/// Overwrites place `id`'s record in map `map` of a stopped server's redb file.
fn break_record(dir: &std::path::Path, map: &str, id: u64) {
    let db = redb::Database::open(dir.join("placedb.redb")).unwrap();
    let name = format!("places/{map}");
    let table: redb::TableDefinition<u64, &[u8]> = redb::TableDefinition::new(&name);
    let tx = db.begin_write().unwrap();
    {
        let mut t = tx.open_table(table).unwrap();
        assert!(t.get(id).unwrap().is_some(), "place {id} is stored");
        t.insert(id, [0xffu8, 0xff, 0xff, 0x07].as_slice()).unwrap();
    }
    tx.commit().unwrap();
}

#[tokio::test]
async fn a_corrupt_place_record_stops_start_up_by_name_or_is_quarantined_on_request() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let server = Server::start_in(&dir, &[]).await;
    let places = fill(&server, 3).await;
    assert_eq!(server.terminate().await, Some(0));
    break_record(&dir, "m", places[1].id);

    let err = refused(&dir, &[]).await;
    let key = format!("place {}", places[1].id);
    assert!(err.contains(&key) && err.contains("--quarantine-corrupt"), "start-up on a broken record: {err}");

    let server = Server::start_in(&dir, &["--quarantine-corrupt"]).await;
    let c = server.client().await;
    let (_, metrics) = server.http("GET", "/metrics", None).await;
    assert!(metrics.contains("placedb_quarantined_places 1"), "{metrics}");
    assert_eq!(c.get_place("m", places[0].id).await.unwrap(), places[0], "the rest of the map is served");
    let q = pb::QueryRequest {
        map: "m".into(),
        global_descriptor: places[1].global_descriptors["g"].values.clone(),
        k: 10,
        ..Default::default()
    };
    let hits: Vec<u64> = c.query(q).await.unwrap().hits.iter().map(|h| h.place_id).collect();
    assert_eq!(hits.len(), 2, "only the good places are indexed: {hits:?}");
    assert!(!hits.contains(&places[1].id));
    // Its id stays taken: a new place gets a fresh id, never the quarantined one.
    let mut rng = StdRng::seed_from_u64(8);
    let new_id = c.add_places("m", vec![random_place(&mut rng, 8, "rover", 9)]).await.unwrap().ids[0];
    assert!(new_id > places[2].id, "{new_id}");
    // An admin removes the record; then the server starts again without the flag.
    assert_eq!(c.delete_places("m", vec![places[1].id]).await.unwrap(), 1);
    assert_eq!(server.terminate().await, Some(0));
    let server = Server::start_in(&dir, &[]).await;
    let listed = server.client().await.get_map("m").await.unwrap();
    assert_eq!(listed.place_count, 3, "{listed:?}");
}
