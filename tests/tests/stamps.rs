//! Robots without stamps: an unstamped place and an unstamped query take the server's
//! receive time, so the recent-window exclusion (`Localize`'s default) treats them by
//! their real age. Before, an unstamped robot never closed a loop with its own places,
//! and places stored unstamped came back to a stamped query the moment they were added.

use placedb_client::{pb, Client};
use placedb_tests::Server;
use std::time::{SystemTime, UNIX_EPOCH};
use tokio_stream::StreamExt;

const WINDOW_S: i64 = 30;

fn now_ns() -> i64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as i64
}

fn schema() -> pb::MapSchema {
    pb::MapSchema { channels: vec![placedb_client::channel("g", 4, pb::Metric::L2)], ..Default::default() }
}

fn place(robot: &str, stamp_ns: i64, v: [f32; 4]) -> pb::Place {
    pb::Place {
        robot_id: robot.into(),
        stamp_ns,
        global_descriptors: [("g".to_string(), pb::Vector { values: v.to_vec() })].into(),
        ..Default::default()
    }
}

/// One `Localize` keyframe (not added); the ids of the hits.
async fn localize(c: &Client, kf: pb::Place) -> Vec<u64> {
    let req = pb::LocalizeRequest {
        keyframe: Some(kf),
        query: Some(pb::QueryRequest { map: "m".into(), k: 10, ..Default::default() }),
        add: false,
        locals: vec![],
        ..Default::default()
    };
    let mut answers = c.localize(tokio_stream::iter([req])).await.unwrap();
    let resp = answers.next().await.unwrap().unwrap();
    resp.hits.iter().map(|h| h.place_id).collect()
}

#[tokio::test]
async fn unstamped_places_and_queries_take_the_receive_time() {
    let s = Server::start_with(&["--exclude-recent-s", &WINDOW_S.to_string()]).await;
    let c = s.client().await;
    c.create_map("m", schema()).await.unwrap();
    let before = now_ns();
    let fresh = c.add_places("m", vec![place("r", 0, [1.0, 0.0, 0.0, 0.0])]).await.unwrap().ids[0];
    let after = now_ns();
    let stamp = c.get_place("m", fresh).await.unwrap().stamp_ns;
    assert!(
        (before..=after).contains(&stamp),
        "an unstamped place is stamped on receipt: {stamp} not in {before}..={after}"
    );

    // A place of this robot from well before the window, and one of another robot.
    let old_stamp = now_ns() - 4 * WINDOW_S * 1_000_000_000;
    let old = c.add_places("m", vec![place("r", old_stamp, [0.0, 1.0, 0.0, 0.0])]).await.unwrap().ids[0];
    let other = c.add_places("m", vec![place("q", 0, [0.0, 0.0, 1.0, 0.0])]).await.unwrap().ids[0];

    // An unstamped keyframe: its own place of a moment ago is recent, the old one is not.
    let hits = localize(&c, place("r", 0, [1.0, 0.0, 0.0, 0.0])).await;
    assert!(!hits.contains(&fresh), "the robot's place of a moment ago is excluded: {hits:?}");
    assert!(hits.contains(&old), "the robot's place from before the window is found: {hits:?}");
    assert!(hits.contains(&other), "another robot's places are never excluded: {hits:?}");

    // A stamped keyframe (now): the place stored unstamped a moment ago is recent too,
    // so a stationary robot does not match itself.
    let hits = localize(&c, place("r", now_ns(), [1.0, 0.0, 0.0, 0.0])).await;
    assert!(!hits.contains(&fresh), "a place stored unstamped a moment ago is recent for a stamped query: {hits:?}");
    assert!(hits.contains(&old), "{hits:?}");
}
