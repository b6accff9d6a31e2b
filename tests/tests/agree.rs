//! Several nodes that agree (issue #23), on real processes over one PostgreSQL: a robot
//! revoked through one node loses its open `Watch` and `Localize` streams on the other
//! at once; a map deleted and created again through one node is a new incarnation on the
//! other, whose old Watch ends rather than streaming the new map's changes.
//! Runs when `PLACEDB_TEST_POSTGRES` is set (a fresh database per test); says SKIPPED
//! otherwise. Waits poll with a deadline (a bound on a hang, not a timing).

use placedb_client::pb;
use placedb_tests::pg::{applied, Db};
use placedb_tests::{random_place, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

const ADMIN: &str = "admin-token-for-tests-0123456789";

async fn node(db: &Db) -> Server {
    Server::start_with(&["--store", &db.url, "--admin-token", ADMIN]).await
}

/// The status a stream ends with, and how long after `since` it came; panics past `bound`.
async fn ends<T: std::fmt::Debug>(
    s: &mut tonic::Streaming<T>,
    since: Instant,
    bound: Duration,
) -> (tonic::Status, Duration) {
    loop {
        let left = bound.saturating_sub(since.elapsed());
        match tokio::time::timeout(left, s.next()).await {
            Err(_) => panic!("the stream was still open {bound:?} after the revocation"),
            Ok(Some(Ok(_))) => continue,
            Ok(Some(Err(status))) => return (status, since.elapsed()),
            Ok(None) => panic!("the stream ended without a status"),
        }
    }
}

#[tokio::test]
async fn a_robot_revoked_on_one_node_loses_its_streams_on_the_other_at_once() {
    let Some(db) = Db::new() else { return };
    let (a, b) = (node(&db).await, node(&db).await);
    let admin_a = a.client().await.with_token(ADMIN).unwrap();
    admin_a.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let admin_b = b.client().await.with_token(ADMIN).unwrap();
    let info = applied(&admin_b, "m", 0).await;
    let token = a.register_robot(ADMIN, "m", "rover").await;
    let robot_b = b.client().await.with_token(&token).unwrap();
    // The robot's Watch on B sees a change first (the stream is live), and an idle
    // Localize session on B has answered one keyframe.
    let mut watch =
        robot_b.watch(pb::WatchRequest { map: "m".into(), uid: info.uid, ..Default::default() }).await.unwrap();
    let mut rng = StdRng::seed_from_u64(23);
    let p = random_place(&mut rng, 8, "rover", 1);
    robot_b.add_places("m", vec![p.clone()]).await.unwrap();
    let first = tokio::time::timeout(Duration::from_secs(30), watch.next()).await.expect("watch live").unwrap();
    assert_eq!(first.unwrap().seq, 1);
    let (kf_tx, kf_rx) = tokio::sync::mpsc::channel(4);
    let mut session = robot_b.localize(tokio_stream::wrappers::ReceiverStream::new(kf_rx)).await.unwrap();
    let q = pb::QueryRequest { map: "m".into(), k: 1, ..Default::default() };
    kf_tx
        .send(pb::LocalizeRequest {
            keyframe: Some(p),
            query: Some(q),
            add: false,
            locals: vec![],
            ..Default::default()
        })
        .await
        .unwrap();
    let answer = tokio::time::timeout(Duration::from_secs(30), session.next()).await.expect("localize answers");
    assert!(answer.unwrap().is_ok());

    // Revoked through A: both of B's streams end, though neither sends nor receives.
    let revoked_at = Instant::now();
    assert_eq!(a.http_as(ADMIN, "DELETE", "/v1/maps/m/robots/rover", None).await.0, 200);
    // The issue asks for 1 s; the bound here leaves a loaded CI machine room, and the
    // figure is printed (the old code never ended them).
    let bound = Duration::from_secs(5);
    let (w, w_after) = ends(&mut watch, revoked_at, bound).await;
    let (l, l_after) = ends(&mut session, revoked_at, bound).await;
    eprintln!("streams on the other node ended {w_after:?} (Watch) and {l_after:?} (Localize) after the revocation");
    for s in [&w, &l] {
        assert_eq!(s.code(), tonic::Code::Unauthenticated, "{}", s.message());
        assert!(s.message().contains("no longer registered"), "{}", s.message());
    }
    drop(kf_tx);
}

#[tokio::test]
async fn a_map_created_again_on_one_node_is_a_new_incarnation_on_the_other() {
    let Some(db) = Db::new() else { return };
    let (a, b) = (node(&db).await, node(&db).await);
    let (ca, cb) = (a.client().await.with_token(ADMIN).unwrap(), b.client().await.with_token(ADMIN).unwrap());
    ca.create_map("m", schema(8, pb::Metric::L2)).await.unwrap();
    let old = applied(&cb, "m", 0).await;
    let mut rng = StdRng::seed_from_u64(5);
    ca.add_places("m", vec![random_place(&mut rng, 8, "r", 1)]).await.unwrap();
    let mut watch_b = cb.watch(pb::WatchRequest { map: "m".into(), uid: old.uid, ..Default::default() }).await.unwrap();
    assert_eq!(watch_b.next().await.unwrap().unwrap().seq, 1);
    // Deleted and created again (another schema) through A, then written to through B.
    ca.delete_map("m").await.unwrap();
    ca.create_map("m", schema(4, pb::Metric::L2)).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(30);
    let new = loop {
        if let Some(info) = cb.get_map("m").await.ok().filter(|i| i.uid != old.uid) {
            break info;
        }
        assert!(Instant::now() < deadline, "B did not see the new incarnation within 30 s");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    assert_eq!(new.schema.unwrap().channels[0].dim, 4, "B took the new schema");
    // The old incarnation's stream ends; it never shows the new map's seq 1.
    ca.add_places("m", vec![random_place(&mut rng, 4, "r", 2)]).await.unwrap();
    match tokio::time::timeout(Duration::from_secs(30), watch_b.next()).await.expect("old Watch ends") {
        Some(Err(s)) => assert_eq!(s.code(), tonic::Code::NotFound, "{}", s.message()),
        other => panic!("the old incarnation's Watch went on: {other:?}"),
    }
    // B writes into the new incarnation with the new schema, and refuses the old one's.
    cb.add_places("m", vec![random_place(&mut rng, 4, "r", 3)]).await.unwrap();
    match cb.add_places("m", vec![random_place(&mut rng, 8, "r", 4)]).await {
        Err(placedb_client::Error::Status(s)) => assert_eq!(s.code(), tonic::Code::InvalidArgument, "{}", s.message()),
        other => panic!("a place of the old schema was stored: {other:?}"),
    }
    let info = applied(&ca, "m", 2).await;
    assert_eq!((info.uid, info.place_count), (new.uid, 2));
}
