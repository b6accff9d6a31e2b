//! The admin page tests' loop-closure map: the closures test's simulated world
//! (`tests/tests/closures.rs`, helpers copied) stored with AddClosures, and the check of the
//! page's closures card against the server's ListClosures and GetAlignment.

use super::*;
use placedb_verify::loop_sim::{world, World};

/// The closures test's world (`tests/tests/closures.rs`): three robots driving laps of a shared
/// loop, each in its own frame, its true closures mixed with random outliers.
pub(super) fn loop_world() -> World {
    let mut w = world(3, 80, 3);
    w.true_closures(45, 3);
    w.outliers(0.3, 4);
    w
}

pub(super) fn closure_schema() -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![placedb_client::channel("g", 2, pb::Metric::L2)],
        closures: Some(pb::ClosureConfig::default()),
        ..Default::default()
    }
}

/// The world's keyframes as places `r0`, `r1`, `r2` (session `s`), ids 1, 2, … in order,
/// poses in each robot's own frame; then `r9`, which no closure links: an S-curve of 24
/// places in its own frame, ids from 1001.
pub(super) fn world_places(w: &World) -> Vec<pb::Place> {
    let mut out = placedb_tests::loop_world::places(w);
    out.extend((0..24).map(|i| {
        let t = i as f64 / 23.0;
        pb::Place {
            id: 1001 + i as u64,
            robot_id: "r9".into(),
            session_id: "s".into(),
            stamp_ns: 1 + i as i64,
            pose: Some(pb::Pose {
                x: -18.0 + 36.0 * t,
                y: 40.0 + 8.0 * (t * std::f64::consts::TAU).sin(),
                qw: 1.0,
                ..Default::default()
            }),
            global_descriptors: [("g".to_string(), pb::Vector { values: vec![-1.0 - i as f32, 0.0] })].into(),
            ..Default::default()
        }
    }));
    out
}

pub(super) fn world_closures(w: &World) -> Vec<pb::Closure> {
    placedb_tests::loop_world::closures(w).into_iter().map(|(c, _)| c).collect()
}

/// AddClosures over gRPC, ten at a time.
pub(super) async fn add_closures(c: &Client, map: &str, cs: &[pb::Closure]) {
    for chunk in cs.chunks(10) {
        let req = pb::AddClosuresRequest { map: map.into(), closures: chunk.to_vec() };
        c.raw().add_closures(c.request(req)).await.unwrap();
    }
}

/// A map `loop` holding the world's places and the first `n` of its closures; returns all
/// of its closures.
pub(super) async fn closure_map(c: &Client, n: usize) -> Vec<pb::Closure> {
    c.create_map("loop", closure_schema()).await.unwrap();
    let w = loop_world();
    c.add_places("loop", world_places(&w)).await.unwrap();
    let cs = world_closures(&w);
    add_closures(c, "loop", &cs[..n]).await;
    cs
}

/// What the server says: closures per state (the page's names), the latest closure seq,
/// and each trajectory's alignment state.
pub(super) async fn closure_truth(c: &Client) -> (Value, String, Vec<(String, String)>) {
    let req = pb::ListClosuresRequest { map: "loop".into(), ..Default::default() };
    let list = c.raw().list_closures(c.request(req)).await.unwrap().into_inner().closures;
    assert!(list.len() < 1000, "one page");
    let count = |s: pb::ClosureState| list.iter().filter(|c| c.state == s as i32).count();
    let counts = json!({
        "accepted": count(pb::ClosureState::ClosureAccepted),
        "rejected": count(pb::ClosureState::ClosureRejected),
        "pending": count(pb::ClosureState::ClosurePending),
        "revoked": count(pb::ClosureState::ClosureRevoked),
    });
    let mut aligns = Vec::new();
    for robot in ["r0", "r1", "r2", "r9"] {
        let req = pb::GetAlignmentRequest {
            map: "loop".into(),
            robot_id: robot.into(),
            session_id: "s".into(),
            ..Default::default()
        };
        let a = c.raw().get_alignment(c.request(req)).await.unwrap().into_inner();
        let state = match pb::AlignmentState::try_from(a.state).unwrap() {
            pb::AlignmentState::AlignmentAligned => "aligned",
            pb::AlignmentState::AlignmentAmbiguous => "ambiguous",
            _ => "unaligned",
        };
        aligns.push((robot.to_string(), state.to_string()));
    }
    (counts, list.last().map_or("0".into(), |c| c.seq.to_string()), aligns)
}

pub(super) const CLOSURE_SEQ: &str = "document.getElementById('closure-plot').dataset.seq";

/// The page's closures view against the server's answers, once it shows their latest
/// seq; returns the counts per state.
pub(super) async fn check_closures(b: &mut Browser, c: &Client) -> Value {
    let (counts, seq, aligns) = closure_truth(c).await;
    b.wait_for("the latest closures", &format!("{CLOSURE_SEQ} === '{seq}'")).await;
    let legend = b
        .eval("Object.fromEntries([...document.querySelectorAll('#closure-legend .item')].map(i => [i.dataset.state, +i.dataset.count]))")
        .await;
    assert_eq!(legend, counts, "the legend's counts per state are the server's");
    let drawn = b
        .eval("Object.fromEntries(['accepted', 'rejected', 'pending', 'revoked'].map(s => [s, document.querySelectorAll(`#closure-lines line[data-state=${s}]`).length]))")
        .await;
    let mut shown = counts.clone();
    shown["revoked"] = json!(0);
    assert_eq!(drawn, shown, "one line per closure, revoked ones hidden");
    // One polyline per trajectory through all its places, marked with its alignment.
    let paths = b
        .eval("[...document.querySelectorAll('#closure-traj polyline')].map(p => [p.dataset.robot, p.dataset.alignment, +p.dataset.points, p.getAttribute('points').split(' ').length, p.classList.contains('own-frame')]).sort()")
        .await;
    let want: Vec<Value> = aligns
        .iter()
        .map(|(r, a)| {
            let n = if r == "r9" { 24 } else { 80 };
            json!([r, a, n, n, a != "aligned"])
        })
        .collect();
    assert_eq!(paths, json!(want), "each trajectory drawn, in its alignment's frame");
    let rows = b.eval("[...document.querySelectorAll('#closure-trajs tbody tr')].map(tr => tr.dataset.robot + ' ' + tr.dataset.alignment)").await;
    assert_eq!(rows, json!(aligns.iter().map(|(r, a)| format!("{r} {a}")).collect::<Vec<_>>()));
    let own: Vec<&str> = aligns.iter().filter(|(_, a)| a != "aligned").map(|(r, _)| r.as_str()).collect();
    let note = b.text("#closure-note").await;
    for r in &own {
        assert!(note.contains(&format!("{r} / s")), "the note names {r}: {note}");
    }
    assert_eq!(b.text("#closure-frame").await, "map frame: r0 / s");
    // In the map frame an accepted closure joins two places at the same spot (true
    // closures are within 1.5 m); drawn in the robots' own frames they would be metres
    // to tens of metres apart.
    let lengths = b
        .eval("(() => { const s = +document.getElementById('closure-plot').dataset.scale; \
               return [...document.querySelectorAll('#closure-lines line[data-state=accepted]')] \
               .map(l => Math.hypot(l.x2.baseVal.value - l.x1.baseVal.value, l.y2.baseVal.value - l.y1.baseVal.value) / s); })()")
        .await;
    let lengths: Vec<f64> = lengths.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let longest = lengths.iter().cloned().fold(0.0, f64::max);
    eprintln!("accepted closures drawn: {} m longest of {}", longest, lengths.len());
    assert!(longest < 3.0, "an accepted closure drawn {longest:.1} m long: not in the map frame");
    counts
}
