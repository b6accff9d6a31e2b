//! The real server on PostgreSQL (`--store postgres://…`): everything written is there
//! byte for byte after a restart, and an acknowledged `AddPlaces` survives `kill -9`.
//! Each test runs on a fresh database of the server `PLACEDB_TEST_POSTGRES` names
//! (e.g. `postgres://root@127.0.0.1:5432/test`), dropped afterwards; without the
//! variable the tests say so on stderr and pass.

use placedb_client::pb;
use placedb_tests::{as_stored, random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use tokio::sync::mpsc;

/// A database of its own on the test server, dropped with this value.
struct Db {
    admin: String,
    name: String,
    url: String,
}

impl Db {
    fn new() -> Option<Db> {
        let Ok(admin) = std::env::var("PLACEDB_TEST_POSTGRES") else {
            eprintln!(
                "SKIPPED: set PLACEDB_TEST_POSTGRES=postgres://USER@HOST:PORT/DB to run the PostgreSQL end-to-end tests"
            );
            return None;
        };
        let name = format!("placedb_e2e_{:016x}", rand::random::<u64>());
        sql(&admin, format!("CREATE DATABASE {name}"));
        let base = admin.split('?').next().unwrap();
        let url = format!("{}/{name}", &base[..base.rfind('/').expect("a URL ending in /DB")]);
        Some(Db { admin, name, url })
    }
}

impl Drop for Db {
    fn drop(&mut self) {
        sql(&self.admin, format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name));
    }
}

/// One statement on its own thread (the sync client must not block a tokio worker).
fn sql(url: &str, stmt: String) {
    let url = url.to_string();
    std::thread::spawn(move || {
        let mut c = postgres::Client::connect(&url, postgres::NoTls).expect("connect to PLACEDB_TEST_POSTGRES");
        c.batch_execute(&stmt).unwrap_or_else(|e| panic!("{stmt}: {e}"));
    })
    .join()
    .unwrap();
}

async fn check(client: &placedb_client::Client, acked: &[pb::Place], what: &str) {
    let info = client.get_map("m").await.unwrap();
    assert_eq!(info.place_count, acked.len() as u64, "{what}");
    for p in acked {
        let got = client.get_place("m", p.id).await.unwrap();
        assert_eq!(as_stored(p.clone(), p.id, got.seq), got, "{what}: place {}", p.id);
        let req = pb::QueryRequest {
            map: "m".into(),
            global_descriptor: p.global_descriptors["g"].values.clone(),
            k: 1,
            ..Default::default()
        };
        let hits = client.query(req).await.unwrap().hits;
        assert_eq!((hits[0].place_id, hits[0].global_distance), (p.id, 0.0), "{what}: place {}", p.id);
    }
}

#[tokio::test]
async fn everything_survives_a_restart_on_postgres() {
    let Some(db) = Db::new() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let args = ["--store", db.url.as_str()];
    let mut rng = StdRng::seed_from_u64(15);
    let places: Vec<pb::Place> = (0..40).map(|i| random_place(&mut rng, 16, "rover", i)).collect();

    let server = Server::start_in(&dir, &args).await;
    let client = server.client().await;
    let info = client.create_map("m", schema(16, pb::Metric::L2)).await.unwrap();
    let mut stored = Vec::new();
    for chunk in places.chunks(10) {
        let r = client.add_places("m", chunk.to_vec()).await.unwrap();
        for (p, id) in chunk.iter().zip(r.ids) {
            stored.push(pb::Place { id, ..p.clone() });
        }
    }
    let gone = stored.remove(3);
    assert_eq!(client.delete_places("m", vec![gone.id]).await.unwrap(), 1);
    check(&client, &stored, "before the restart").await;
    let before: Vec<pb::Place> = {
        let mut v = Vec::new();
        for p in &stored {
            v.push(client.get_place("m", p.id).await.unwrap());
        }
        v
    };
    assert_eq!(server.terminate().await, Some(0));

    let server = Server::start_in(&dir, &args).await;
    let client = server.client().await;
    let again = client.get_map("m").await.unwrap();
    assert_eq!((again.uid, again.created_ns), (info.uid, info.created_ns), "the same incarnation");
    assert_eq!(again.last_seq, 41, "40 adds and a delete");
    for p in &before {
        assert_eq!(&client.get_place("m", p.id).await.unwrap(), p, "byte for byte after the restart");
    }
    assert!(client.get_place("m", gone.id).await.is_err(), "the deleted place stays deleted");
    check(&client, &stored, "after the restart").await;
}

const BATCH: u64 = 8;

fn batch(cycle: u64, n: u64) -> Vec<pb::Place> {
    let mut rng = StdRng::seed_from_u64(cycle * 1_000_003 + n);
    (0..BATCH)
        .map(|j| {
            let mut p = random_place(&mut rng, 16, "rover", (n * BATCH + j) as i64);
            p.id = cycle * 1_000_000 + n * BATCH + j + 1;
            p
        })
        .collect()
}

/// Start, verify every acknowledged place, write until killed; five times and more.
#[tokio::test]
async fn acknowledged_writes_survive_kill_9_on_postgres() {
    let Some(db) = Db::new() else { return };
    let cycles: u64 = std::env::var("PLACEDB_DURABILITY_CYCLES").ok().and_then(|v| v.parse().ok()).unwrap_or(5).max(5);
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let args = ["--store", db.url.as_str()];
    let mut acked: Vec<pb::Place> = Vec::new();
    let mut in_doubt: Option<Vec<pb::Place>> = None;

    for cycle in 0..cycles {
        let server = Server::start_in(&dir, &args).await;
        let client = server.client().await;
        if cycle == 0 {
            client.create_map("m", schema(16, pb::Metric::L2)).await.unwrap();
        }
        // The batch in flight at the kill landed whole or not at all.
        if let Some(b) = in_doubt.take() {
            let present = client.get_place("m", b[0].id).await.is_ok();
            for p in &b {
                assert_eq!(
                    client.get_place("m", p.id).await.is_ok(),
                    present,
                    "cycle {cycle}: a batch was half-written"
                );
            }
            if present {
                acked.extend(b);
            }
        }
        check(&client, &acked, &format!("cycle {cycle}")).await;

        let (tx, mut rx) = mpsc::unbounded_channel::<Vec<pb::Place>>();
        let writer = tokio::spawn(async move {
            let mut sent = None;
            for n in 0.. {
                let b = batch(cycle, n);
                sent = Some(b.clone());
                if client.add_places("m", b.clone()).await.is_err() || tx.send(b).is_err() {
                    break;
                }
            }
            sent
        });
        for _ in 0..2 + cycle % 4 {
            acked.extend(rx.recv().await.expect("writer acknowledged a batch"));
        }
        server.kill9().await;
        let last_sent = writer.await.unwrap();
        while let Ok(b) = rx.try_recv() {
            acked.extend(b);
        }
        in_doubt = last_sent.filter(|b| !acked.iter().any(|p| p.id == b[0].id));
    }
}
