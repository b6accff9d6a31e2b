//! The kill -9 loop every backend's durability test runs (tests/tests/durability.rs for the
//! embedded stores, tests/tests/postgres.rs for PostgreSQL).

use crate::{as_stored, random_place, schema, Server};
use placedb_client::pb;
use rand::{rngs::StdRng, SeedableRng};
use tokio::sync::mpsc;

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

/// `cycles` rounds of: start the server with `args` on one data directory, check that
/// every acknowledged place is there byte for byte and searchable and the batch in
/// flight at the last kill landed whole or not at all, then write until `kill -9`.
pub async fn kill9_torture(args: &[&str], cycles: u64) {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let mut acked: Vec<pb::Place> = Vec::new();
    let mut in_doubt: Vec<Vec<pb::Place>> = Vec::new();

    for cycle in 0..cycles {
        let server = Server::start_in(&dir, args).await;
        let client = server.client().await;
        if cycle == 0 {
            client.create_map("m", schema(16, pb::Metric::L2)).await.unwrap();
        }

        // Everything acknowledged so far is there, byte for byte, and found by its own vector.
        let info = client.get_map("m").await.unwrap();
        let doubtful_present: u64 = {
            let mut n = 0;
            for b in in_doubt.drain(..) {
                let present = client.get_place("m", b[0].id).await.is_ok();
                for p in &b {
                    assert_eq!(
                        client.get_place("m", p.id).await.is_ok(),
                        present,
                        "cycle {cycle}: a batch was half-written"
                    );
                }
                if present {
                    n += b.len() as u64;
                    acked.extend(b);
                }
            }
            n
        };
        assert_eq!(info.place_count, acked.len() as u64, "cycle {cycle} ({doubtful_present} in-flight places landed)");
        for p in &acked {
            let got = client.get_place("m", p.id).await.unwrap();
            assert_eq!(as_stored(p.clone(), p.id, got.seq), got, "cycle {cycle}: place {}", p.id);
            let hits = client
                .query(pb::QueryRequest {
                    map: "m".into(),
                    global_descriptor: p.global_descriptors["g"].values.clone(),
                    k: 1,
                    ..Default::default()
                })
                .await
                .unwrap()
                .hits;
            assert_eq!(
                (hits[0].place_id, hits[0].global_distance),
                (p.id, 0.0),
                "cycle {cycle}: place {} not searchable",
                p.id
            );
        }

        // Write batches back to back; kill -9 once a cycle-dependent number is acknowledged.
        let (tx, mut rx) = mpsc::unbounded_channel::<Vec<pb::Place>>();
        let writer = tokio::spawn(async move {
            let mut sent = None;
            for n in 0.. {
                let b = batch(cycle, n);
                sent = Some(b.clone());
                if client.add_places("m", b.clone()).await.is_err() {
                    break;
                }
                if tx.send(b).is_err() {
                    break;
                }
            }
            sent
        });
        let kill_after = 2 + cycle % 5;
        for _ in 0..kill_after {
            acked.extend(rx.recv().await.expect("writer acknowledged a batch"));
        }
        server.kill9().await;
        let last_sent = writer.await.unwrap();
        while let Ok(b) = rx.try_recv() {
            acked.extend(b);
        }
        // The batch the writer was sending when the server died may or may not have landed.
        if let Some(b) = last_sent {
            if !acked.iter().any(|p| p.id == b[0].id) {
                in_doubt.push(b);
            }
        }
    }
}
