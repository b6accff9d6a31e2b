//! The real server on PostgreSQL (`--store postgres://…`): everything written is there
//! byte for byte after a restart, and an acknowledged `AddPlaces` survives `kill -9`.
//! Each test runs on a fresh database of the server `PLACEDB_TEST_POSTGRES` names
//! (e.g. `postgres://root@127.0.0.1:5432/test`), dropped afterwards; without the
//! variable the tests say so on stderr and pass.

use placedb_client::pb;
use placedb_tests::{as_stored, random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};

use placedb_tests::pg::Db;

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

/// The shared kill -9 loop, on PostgreSQL, five cycles and more.
#[tokio::test]
async fn acknowledged_writes_survive_kill_9_on_postgres() {
    let Some(db) = Db::new() else { return };
    let cycles: u64 = std::env::var("PLACEDB_DURABILITY_CYCLES").ok().and_then(|v| v.parse().ok()).unwrap_or(5).max(5);
    placedb_tests::torture::kill9_torture(&["--store", db.url.as_str()], cycles).await;
}

/// Whether every connection `placedb` holds to database `db` is encrypted (and there is one).
fn all_tls(admin: &str, db: &str) -> bool {
    let (admin, db) = (admin.to_string(), db.to_string());
    std::thread::spawn(move || {
        let mut c = postgres::Client::connect(&admin, postgres::NoTls).unwrap();
        let q =
            "SELECT count(*), count(*) FILTER (WHERE s.ssl) FROM pg_stat_activity a JOIN pg_stat_ssl s USING (pid) \
                 WHERE a.datname = $1 AND a.application_name = 'placedb'";
        let row = c.query_one(q, &[&db]).unwrap();
        let (all, tls): (i64, i64) = (row.get(0), row.get(1));
        all > 0 && all == tls
    })
    .join()
    .unwrap()
}

#[tokio::test]
async fn the_store_url_asks_for_tls_and_a_foreign_ca_is_refused() {
    let Some(db) = Db::new() else { return };
    let tls_url = format!("{}?sslmode=require", db.url);
    let server = Server::start_with(&["--store", &tls_url]).await;
    let client = server.client().await;
    client.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    client.add_places("m", vec![random_place(&mut rng, 8, "r", 1)]).await.unwrap();
    assert!(all_tls(&db.admin, &db.name), "every placedb connection to the database is TLS");
    drop(server);

    // A CA that did not sign the server's certificate: start-up stops, saying why.
    let tmp = tempfile::tempdir().unwrap();
    let ca = rcgen::generate_simple_self_signed(vec!["not-the-db".into()]).unwrap();
    let ca_file = tmp.path().join("ca.pem");
    std::fs::write(&ca_file, ca.cert.pem()).unwrap();
    let url = format!("{}?ssl_ca={}", db.url, ca_file.display());
    let out = tokio::process::Command::new(placedb_tests::binary())
        .args(["serve", "--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0", "--store", &url, "--data-dir"])
        .arg(tmp.path().join("d"))
        .output()
        .await
        .unwrap();
    assert!(!out.status.success(), "started although the server's certificate is not from ssl_ca");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.to_lowercase().contains("certificate"), "{err}");
}
