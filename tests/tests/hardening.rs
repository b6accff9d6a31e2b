//! The server under hostile or unlucky conditions, through the real binary: shutdown with
//! streams open, health and reflection for operators' tools, revocation reaching open
//! streams, Watch replay of re-added ids, and the cap on open Watch streams.
//!
//! The timeouts here are deadlock detectors (the old server never ended these streams),
//! not timing assertions: each is far above what the step needs.

use placedb_client::pb;
use placedb_tests::{random_vec, schema, Server};
use rand::{rngs::StdRng, SeedableRng};
use std::future::Future;
use std::time::Duration;
use tokio_stream::StreamExt;
use tonic::Code;

const ADMIN: &str = "admin-token-for-tests-0123456789";

/// Fails the test instead of hanging when `f` does not finish.
async fn within<T>(what: &str, f: impl Future<Output = T>) -> T {
    tokio::time::timeout(Duration::from_secs(20), f).await.unwrap_or_else(|_| panic!("{what}: nothing after 20 s"))
}

fn keyframe(rng: &mut StdRng, robot: &str, stamp: i64) -> pb::Place {
    pb::Place {
        robot_id: robot.into(),
        stamp_ns: stamp,
        global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, 16) })].into(),
        ..Default::default()
    }
}

fn localize(rng: &mut StdRng, map: &str, robot: &str, stamp: i64) -> pb::LocalizeRequest {
    pb::LocalizeRequest {
        keyframe: Some(keyframe(rng, robot, stamp)),
        query: Some(pb::QueryRequest { map: map.into(), k: 3, ..Default::default() }),
        add: true,
        locals: vec![],
        ..Default::default()
    }
}

#[tokio::test]
async fn sigterm_ends_open_watch_and_localize_streams_with_unavailable_and_exits_0() {
    let s = Server::start().await;
    let c = s.client().await;
    c.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(1);
    let mut watch = c.watch(pb::WatchRequest { map: "m".into(), ..Default::default() }).await.unwrap();
    let (frames, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    frames.send(localize(&mut rng, "m", "a", 1)).await.unwrap();
    let first = within("first Localize answer", answers.next()).await.unwrap().unwrap();
    assert!(first.place_id > 0);
    let ev = within("first Watch event", watch.next()).await.unwrap().unwrap();
    assert_eq!(ev.place.unwrap().id, first.place_id);

    // Both streams stay open from the client's side (`frames` is still held).
    let exit = tokio::spawn(s.terminate());
    let w = within("Watch after SIGTERM", watch.next()).await.expect("the stream ends with a status").unwrap_err();
    assert_eq!(w.code(), Code::Unavailable, "{w}");
    assert!(w.message().contains("shutting down"), "{w}");
    let l = within("Localize after SIGTERM", answers.next()).await.expect("the stream ends with a status").unwrap_err();
    assert_eq!(l.code(), Code::Unavailable, "{l}");
    assert!(l.message().contains("shutting down"), "{l}");
    assert_eq!(within("exit after SIGTERM", exit).await.unwrap(), Some(0));
    drop(frames);
}

#[tokio::test]
async fn health_says_serving_then_not_serving_and_reflection_lists_the_service() {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    let s = Server::start().await;
    let channel = s.channel().await;
    let mut health = HealthClient::new(channel.clone());
    for service in ["", "placedb.v1.PlaceDb"] {
        let r = health.check(HealthCheckRequest { service: service.into() }).await.unwrap().into_inner();
        assert_eq!(r.status(), ServingStatus::Serving, "service {service:?}");
    }
    let unknown = health.check(HealthCheckRequest { service: "no.Such".into() }).await.unwrap_err();
    assert_eq!(unknown.code(), Code::NotFound);

    // Reflection, both versions, as `grpcurl list` asks.
    {
        use tonic_reflection::pb::v1::{
            server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
            server_reflection_response::MessageResponse, ServerReflectionRequest,
        };
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut answers = ServerReflectionClient::new(channel.clone())
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let r = answers.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = r.message_response else { panic!("{r:?}") };
        let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
        assert!(names.contains(&"placedb.v1.PlaceDb"), "v1: {names:?}");
        assert!(names.contains(&"grpc.health.v1.Health"), "v1: {names:?}");
    }
    {
        use tonic_reflection::pb::v1alpha::{
            server_reflection_client::ServerReflectionClient, server_reflection_request::MessageRequest,
            server_reflection_response::MessageResponse, ServerReflectionRequest,
        };
        let req = ServerReflectionRequest {
            host: String::new(),
            message_request: Some(MessageRequest::ListServices(String::new())),
        };
        let mut answers = ServerReflectionClient::new(channel.clone())
            .server_reflection_info(tokio_stream::iter(vec![req]))
            .await
            .unwrap()
            .into_inner();
        let r = answers.next().await.unwrap().unwrap();
        let Some(MessageResponse::ListServicesResponse(list)) = r.message_response else { panic!("{r:?}") };
        assert!(list.service.iter().any(|s| s.name == "placedb.v1.PlaceDb"), "v1alpha: {list:?}");
    }

    // A health watcher sees NOT_SERVING once shutdown starts.
    let mut watch =
        health.watch(HealthCheckRequest { service: "placedb.v1.PlaceDb".into() }).await.unwrap().into_inner();
    let now = within("health watch", watch.next()).await.unwrap().unwrap();
    assert_eq!(now.status(), ServingStatus::Serving);
    let exit = tokio::spawn(s.terminate());
    let then = within("health watch after SIGTERM", watch.next()).await.unwrap().unwrap();
    assert_eq!(then.status(), ServingStatus::NotServing);
    drop(watch);
    assert_eq!(within("exit after SIGTERM", exit).await.unwrap(), Some(0));
}

#[tokio::test]
async fn a_revoked_robot_loses_its_open_watch_and_localize_streams() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let token = s.register_robot(ADMIN, "m", "rover").await;
    let robot = s.client().await.with_token(&token).unwrap();
    let mut rng = StdRng::seed_from_u64(2);

    let mut watch = robot.watch(pb::WatchRequest { map: "m".into(), ..Default::default() }).await.unwrap();
    let (frames, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = robot.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    frames.send(localize(&mut rng, "m", "rover", 1)).await.unwrap();
    assert!(within("Localize", answers.next()).await.unwrap().unwrap().place_id > 0);
    within("Watch", watch.next()).await.unwrap().unwrap();

    assert_eq!(s.http_as(ADMIN, "DELETE", "/v1/maps/m/robots/rover", None).await.0, 200);
    // The Watch ends at the revocation, with no further change to the map.
    let w = within("Watch after revocation", watch.next()).await.expect("the stream ends with a status").unwrap_err();
    assert_eq!(w.code(), Code::Unauthenticated, "{w}");
    assert!(w.message().contains("revoked") && w.message().contains("rover"), "{w}");
    // The Localize session ends at the revocation too, without waiting for a keyframe;
    // one sent after it (the stream may be gone already) is not added.
    let l = within("Localize after revocation", answers.next()).await.unwrap().unwrap_err();
    assert_eq!(l.code(), Code::Unauthenticated, "{l}");
    assert!(l.message().contains("revoked"), "{l}");
    let _ = frames.send(localize(&mut rng, "m", "rover", 2)).await;
    assert_eq!(admin.get_map("m").await.unwrap().place_count, 1);
}

#[tokio::test]
async fn a_localize_session_does_not_outlive_its_map_being_deleted_and_created_again() {
    let s = Server::start_with(&["--admin-token", ADMIN]).await;
    let admin = s.client().await.with_token(ADMIN).unwrap();
    admin.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let token = s.register_robot(ADMIN, "m", "rover").await;
    let robot = s.client().await.with_token(&token).unwrap();
    let mut rng = StdRng::seed_from_u64(3);
    let (frames, rx) = tokio::sync::mpsc::channel(4);
    let mut answers = robot.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
    frames.send(localize(&mut rng, "m", "rover", 1)).await.unwrap();
    assert!(within("Localize", answers.next()).await.unwrap().unwrap().place_id > 0);

    // Same name, new map, the robot registered again (so with a new token).
    admin.delete_map("m").await.unwrap();
    admin.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let _new_token = s.register_robot(ADMIN, "m", "rover").await;
    frames.send(localize(&mut rng, "m", "rover", 2)).await.unwrap();
    let l = within("Localize after DeleteMap + CreateMap", answers.next()).await.unwrap().unwrap_err();
    assert_eq!(l.code(), Code::Unauthenticated, "{l}");
    assert!(l.message().contains("revoked"), "{l}");
    assert_eq!(admin.get_map("m").await.unwrap().place_count, 0, "nothing reached the new map");
}

#[tokio::test]
async fn watch_replay_of_an_id_deleted_and_added_again_does_not_show_the_new_place_for_the_old_seq() {
    let s = Server::start().await;
    let c = s.client().await;
    c.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let mut rng = StdRng::seed_from_u64(4);
    let old = pb::Place { id: 42, ..keyframe(&mut rng, "a", 1) };
    let new = pb::Place { id: 42, ..keyframe(&mut rng, "b", 2) };
    assert_eq!(c.add_places("m", vec![old]).await.unwrap().last_seq, 1);
    assert_eq!(c.delete_places("m", vec![42]).await.unwrap(), 1);
    assert_eq!(c.add_places("m", vec![new.clone()]).await.unwrap().last_seq, 3);

    let mut watch = c.watch(pb::WatchRequest { map: "m".into(), ..Default::default() }).await.unwrap();
    let mut events = Vec::new();
    for _ in 0..3 {
        events.push(within("replay", watch.next()).await.unwrap().unwrap());
    }
    let kinds: Vec<i32> = events.iter().map(|e| e.kind).collect();
    let (added, deleted) = (pb::EventKind::EventAdded as i32, pb::EventKind::EventDeleted as i32);
    assert_eq!(kinds, [added, deleted, added]);
    // Seq 1 added a place that is gone: "added, since deleted" (id and robot only).
    let first = events[0].place.clone().unwrap();
    assert_eq!((events[0].seq, first.id, first.robot_id.as_str()), (1, 42, "a"));
    assert!(first.global_descriptors.is_empty() && first.seq != 3, "seq 1 shows the place of seq 3: {first:?}");
    // Seq 3 is the place as it is now.
    let third = events[2].place.clone().unwrap();
    assert_eq!((events[2].seq, third.id, third.seq, third.robot_id.as_str()), (3, 42, 3, "b"));
    assert_eq!(third.global_descriptors, new.global_descriptors);
}

#[tokio::test]
async fn open_watch_streams_are_capped_by_max_watch_streams() {
    let s = Server::start_with(&["--max-watch-streams", "2"]).await;
    let c = s.client().await;
    c.create_map("m", schema(16, pb::Metric::Cosine)).await.unwrap();
    let req = || pb::WatchRequest { map: "m".into(), ..Default::default() };
    let w1 = c.watch(req()).await.unwrap();
    let _w2 = c.watch(req()).await.unwrap();
    let e = c.watch(req()).await.unwrap_err();
    assert_eq!(e.code(), Some(Code::ResourceExhausted), "{e}");
    assert!(e.to_string().contains("max_watch_streams"), "{e}");

    // A closed stream frees its slot (once the server has noticed; retried until then).
    drop(w1);
    let mut again = within("a slot after closing a stream", async {
        loop {
            match c.watch(req()).await {
                Ok(w) => break w,
                Err(e) if e.code() == Some(Code::ResourceExhausted) => {
                    tokio::time::sleep(Duration::from_millis(50)).await
                }
                Err(e) => panic!("{e}"),
            }
        }
    })
    .await;
    let mut rng = StdRng::seed_from_u64(5);
    let id = c.add_places("m", vec![keyframe(&mut rng, "a", 1)]).await.unwrap().ids[0];
    assert_eq!(within("event", again.next()).await.unwrap().unwrap().place.unwrap().id, id);
}
