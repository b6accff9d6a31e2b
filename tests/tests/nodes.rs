//! Several `placedb` processes on one PostgreSQL (`--store postgres://…`): a place added
//! on one node is found on the other, `Watch` on either streams both nodes' changes in
//! seq order and resumes on the other node, the same explicit id added on two nodes at
//! once is taken once, and killing a node mid-write (kill -9) loses nothing it
//! acknowledged while the other keeps serving (`PLACEDB_NODES_CYCLES` rounds, default 3);
//! robots, tokens (and their revocation) and map deletion hold on every node.
//! Runs when `PLACEDB_TEST_POSTGRES` is set (a fresh database per test); says SKIPPED
//! otherwise.
//!
//! Waiting for the other node polls its state with a deadline (a bound on a hang, not a
//! timing assertion): how fresh a follower is depends on the machine.

use placedb_client::{pb, Client};
use placedb_tests::{random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

use placedb_tests::pg::{applied, Db};

async fn two_nodes(db: &Db) -> (Server, Server) {
    let a = Server::start_with(&["--store", &db.url]).await;
    let b = Server::start_with(&["--store", &db.url]).await;
    (a, b)
}

#[tokio::test]
async fn a_place_added_on_one_node_is_found_and_watched_on_the_other() {
    let Some(db) = Db::new() else { return };
    let (a, b) = two_nodes(&db).await;
    let (ca, cb) = (a.client().await, b.client().await);
    ca.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let info = applied(&cb, "m", 0).await;
    let mut watch_b =
        cb.watch(pb::WatchRequest { map: "m".into(), uid: info.uid, ..Default::default() }).await.unwrap();

    let mut rng = StdRng::seed_from_u64(3);
    let mut added = Vec::new();
    let mut last = 0;
    for i in 0..10 {
        let (node, robot) = if i % 2 == 0 { (&ca, "on-a") } else { (&cb, "on-b") };
        let p = random_place(&mut rng, 8, robot, i);
        let r = node.add_places("m", vec![p.clone()]).await.unwrap();
        assert!(r.last_seq > last, "seqs grow across nodes: {} after {last}", r.last_seq);
        last = r.last_seq;
        added.push((r.ids[0], p));
    }
    // Read-your-writes on the other node: a write acknowledged on A, then at once a query
    // on B that names A's seq (no waiting on the client side).
    let p = random_place(&mut rng, 8, "on-a", 99);
    let r = ca.add_places("m", vec![p.clone()]).await.unwrap();
    let q = pb::QueryRequest {
        map: "m".into(),
        global_descriptor: p.global_descriptors["g"].values.clone(),
        k: 1,
        min_seq: Some(r.last_seq),
        ..Default::default()
    };
    assert_eq!(cb.query(q.clone()).await.unwrap().hits[0].place_id, r.ids[0], "B answers after applying A's write");
    let too_far = pb::QueryRequest { min_seq: Some(r.last_seq + 5), ..q };
    match cb.query(too_far).await {
        Err(placedb_client::Error::Status(s)) => assert_eq!(s.code(), tonic::Code::OutOfRange, "{}", s.message()),
        other => panic!("a seq the map does not have: {other:?}"),
    }
    assert_eq!(cb.delete_places("m", vec![r.ids[0]]).await.unwrap(), 1);
    let last = last + 2;
    // B finds what A added, by its descriptor.
    applied(&cb, "m", last).await;
    for (id, p) in added.iter().filter(|(_, p)| p.robot_id == "on-a") {
        let q = pb::QueryRequest {
            map: "m".into(),
            global_descriptor: p.global_descriptors["g"].values.clone(),
            k: 1,
            ..Default::default()
        };
        let hit = &cb.query(q).await.unwrap().hits[0];
        assert_eq!((hit.place_id, hit.global_distance), (*id, 0.0));
    }
    assert_eq!(cb.get_map("m").await.unwrap().place_count, 10);

    // Watch on B: both nodes' adds, seq 1..=10, gapless, in order (then the extra add and delete).
    let mut seen = Vec::new();
    while seen.len() < 10 {
        let e = tokio::time::timeout(Duration::from_secs(30), watch_b.next())
            .await
            .expect("watch stalled")
            .unwrap()
            .unwrap();
        seen.push((e.seq, e.place.unwrap().id));
    }
    let want: Vec<(u64, u64)> = (1..=10).zip(added.iter().map(|(id, _)| *id)).collect();
    assert_eq!(seen, want);
    // And a resume on A from where B's stream was at seq 6.
    let mut watch_a = ca
        .watch(pb::WatchRequest { map: "m".into(), after_seq: 6, uid: info.uid, ..Default::default() })
        .await
        .unwrap();
    let mut rest = Vec::new();
    while rest.len() < 4 {
        let e = tokio::time::timeout(Duration::from_secs(30), watch_a.next())
            .await
            .expect("watch stalled")
            .unwrap()
            .unwrap();
        rest.push((e.seq, e.place.unwrap().id));
    }
    assert_eq!(rest, want[6..].to_vec());
    // A delete on B reaches A.
    assert_eq!(cb.delete_places("m", vec![added[0].0]).await.unwrap(), 1);
    assert_eq!(applied(&ca, "m", last + 1).await.place_count, 9);
}

#[tokio::test]
async fn the_same_explicit_id_added_on_two_nodes_at_once_is_taken_once() {
    let Some(db) = Db::new() else { return };
    let (a, b) = two_nodes(&db).await;
    let (ca, cb) = (a.client().await, b.client().await);
    ca.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    applied(&cb, "m", 0).await;
    let mut rng = StdRng::seed_from_u64(9);
    let rounds = 40u64;
    for round in 0..rounds {
        let id = 1000 + round;
        let pa = pb::Place { id, ..random_place(&mut rng, 8, "a", round as i64) };
        let pb_ = pb::Place { id, ..random_place(&mut rng, 8, "b", round as i64) };
        let (ra, rb) = tokio::join!(ca.add_places("m", vec![pa.clone()]), cb.add_places("m", vec![pb_.clone()]));
        let oks = [ra.is_ok(), rb.is_ok()];
        assert_eq!(oks.iter().filter(|ok| **ok).count(), 1, "round {round}: {ra:?} / {rb:?}");
        for r in [&ra, &rb] {
            if let Err(placedb_client::Error::Status(s)) = r {
                assert_eq!(s.code(), tonic::Code::AlreadyExists, "round {round}: {}", s.message());
            }
        }
        // Both nodes agree on whose place it is.
        let winner = if ra.is_ok() { "a" } else { "b" };
        let seq = ra.as_ref().or(rb.as_ref()).unwrap().last_seq;
        applied(&ca, "m", seq).await;
        applied(&cb, "m", seq).await;
        assert_eq!(ca.get_place("m", id).await.unwrap().robot_id, winner);
        assert_eq!(cb.get_place("m", id).await.unwrap().robot_id, winner);
    }
    assert_eq!(ca.get_map("m").await.unwrap().place_count, rounds);
    assert_eq!(cb.get_map("m").await.unwrap().place_count, rounds);
}

/// Polls `node` until map `m` holds at least `n` places.
async fn holds(node: &Client, n: u64) -> u64 {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let have = node.get_map("m").await.map_or(0, |i| i.place_count);
        if have >= n {
            return have;
        }
        assert!(Instant::now() < deadline, "the surviving node holds {have} places, not {n}, after 30 s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

#[tokio::test]
async fn killing_a_node_mid_write_loses_nothing_acknowledged_and_the_other_keeps_serving() {
    let Some(db) = Db::new() else { return };
    let cycles: u64 = std::env::var("PLACEDB_NODES_CYCLES").ok().and_then(|v| v.parse().ok()).unwrap_or(3);
    let survivor = Server::start_with(&["--store", &db.url]).await;
    let cs = survivor.client().await;
    cs.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let mut acked: Vec<pb::Place> = Vec::new();
    for cycle in 0..cycles {
        let victim = Server::start_with(&["--store", &db.url]).await;
        let cv = victim.client().await;
        applied(&cv, "m", 0).await;
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Vec<pb::Place>>();
        let writer = tokio::spawn(async move {
            let mut rng = StdRng::seed_from_u64(cycle);
            let mut last = None;
            for n in 0u64.. {
                let batch: Vec<pb::Place> = (0..8)
                    .map(|j| pb::Place {
                        id: cycle * 1_000_000 + n * 8 + j + 1,
                        ..random_place(&mut rng, 8, "v", n as i64)
                    })
                    .collect();
                last = Some(batch.clone());
                if cv.add_places("m", batch.clone()).await.is_err() || tx.send(batch).is_err() {
                    break;
                }
            }
            last
        });
        for _ in 0..(2 + cycle % 4) {
            acked.extend(rx.recv().await.expect("the victim acknowledged a batch"));
        }
        victim.kill9().await;
        let in_flight = writer.await.unwrap();
        while let Ok(b) = rx.try_recv() {
            acked.extend(b);
        }
        // Every acknowledged place reaches the survivor.
        holds(&cs, acked.len() as u64).await;
        // The survivor keeps serving writes of its own; its commit catches up first, so
        // after it the survivor has applied everything the victim committed.
        let mut rng = StdRng::seed_from_u64(1000 + cycle);
        let own = random_place(&mut rng, 8, "s", 0);
        let id = cs.add_places("m", vec![own.clone()]).await.unwrap().ids[0];
        acked.push(pb::Place { id, ..own });
        // The batch in flight at the kill landed whole or not at all.
        if let Some(b) = in_flight.filter(|b| !acked.iter().any(|p| p.id == b[0].id)) {
            let present: Vec<bool> = presence(&cs, &b).await;
            assert!(present.iter().all(|p| *p == present[0]), "cycle {cycle}: a batch was half-written: {present:?}");
            if present[0] {
                acked.extend(b);
            }
        }
        assert_eq!(cs.get_map("m").await.unwrap().place_count, acked.len() as u64, "cycle {cycle}");
        for p in &acked {
            let got = cs.get_place("m", p.id).await.unwrap_or_else(|e| panic!("cycle {cycle}: place {}: {e}", p.id));
            assert_eq!(got.robot_id, p.robot_id);
            assert_eq!(got.global_descriptors["g"], p.global_descriptors["g"], "cycle {cycle}: place {}", p.id);
        }
    }
}

async fn presence(c: &Client, batch: &[pb::Place]) -> Vec<bool> {
    let mut v = Vec::new();
    for p in batch {
        v.push(c.get_place("m", p.id).await.is_ok());
    }
    v
}

#[tokio::test]
async fn robots_tokens_and_maps_are_the_same_on_every_node() {
    let Some(db) = Db::new() else { return };
    const ADMIN: &str = "admin-token-for-tests-0123456789";
    let a = Server::start_with(&["--store", &db.url, "--admin-token", ADMIN]).await;
    let b = Server::start_with(&["--store", &db.url, "--admin-token", ADMIN]).await;
    let (admin_a, admin_b) = (a.client().await.with_token(ADMIN).unwrap(), b.client().await.with_token(ADMIN).unwrap());
    admin_a.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    applied(&admin_b, "m", 0).await;
    // Both nodes are SERVING once their followers caught up (NOT_SERVING before, and while
    // the database is unreachable: tools/nodes/pg_restart.py).
    for node in [&a, &b] {
        use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
        let mut health = HealthClient::new(node.channel().await);
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let r = health.check(HealthCheckRequest { service: "placedb.v1.PlaceDb".into() }).await.unwrap();
            if r.into_inner().status == ServingStatus::Serving as i32 {
                break;
            }
            assert!(Instant::now() < deadline, "a node is not SERVING 30 s after start");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // A robot registered on A writes through B with its token.
    let token = a.register_robot(ADMIN, "m", "rover").await;
    let robot_b = b.client().await.with_token(&token).unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    robot_b.add_places("m", vec![random_place(&mut rng, 8, "rover", 1)]).await.unwrap();
    // Revoked on B, refused on A.
    assert_eq!(b.http_as(ADMIN, "DELETE", "/v1/maps/m/robots/rover", None).await.0, 200);
    let robot_a = a.client().await.with_token(&token).unwrap();
    match robot_a.add_places("m", vec![random_place(&mut rng, 8, "rover", 2)]).await {
        Err(placedb_client::Error::Status(s)) => assert_eq!(s.code(), tonic::Code::Unauthenticated, "{}", s.message()),
        other => panic!("a token revoked on the other node still wrote: {other:?}"),
    }
    // Deleted on A, gone on B; created again on B, a new incarnation on A.
    let old = admin_b.get_map("m").await.unwrap().uid;
    admin_a.delete_map("m").await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    while admin_b.get_map("m").await.is_ok() {
        assert!(Instant::now() < deadline, "B still has the map A deleted after 30 s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    admin_b.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let info = applied(&admin_a, "m", 0).await;
    assert_ne!(info.uid, old);
    assert_eq!(info.place_count, 0);
}
