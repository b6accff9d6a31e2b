//! One node under a fleet's mixed load, all at once on the real server: exact scans
//! over more rows than one scan chunk (so they fan out on the query pool), `near`
//! queries, spatial rebuilds (every few batches), HNSW linking, deletes, `Watch`,
//! `Localize`, an export and `/metrics` scrapes. Every call carries a deadline; a
//! freeze (the pool deadlock of issue 22) shows as a call that never answers.
//!
//! Seeded, bounded in calls and in time. The figure is not a timing assertion: a call
//! that takes the whole `STUCK` bound is a hang, not a slow answer.

use placedb_client::{pb, Client};
use placedb_tests::{random_vec, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio_stream::StreamExt;

const DIM: usize = 32;
/// Rows preloaded: above the scan's 8 192-row chunk, so every exact scan splits.
const PRELOAD: usize = 20_000;
/// How long the mixed load runs.
const RUN: Duration = Duration::from_secs(20);
/// A call this slow is stuck: the server answers these in milliseconds.
const STUCK: Duration = Duration::from_secs(15);

fn place(rng: &mut StdRng, robot: &str, stamp_ns: i64) -> pb::Place {
    pb::Place {
        robot_id: robot.into(),
        stamp_ns,
        pose: Some(pb::Pose {
            x: rng.random_range(-300.0..300.0),
            y: rng.random_range(-300.0..300.0),
            qw: 1.0,
            ..Default::default()
        }),
        global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, DIM) })].into(),
        ..Default::default()
    }
}

fn flat_schema() -> pb::MapSchema {
    pb::MapSchema { channels: vec![placedb_client::channel("g", DIM as u32, pb::Metric::L2)], ..Default::default() }
}

fn hnsw_schema() -> pb::MapSchema {
    let mut s = flat_schema();
    s.channels[0].index = Some(pb::Index { kind: pb::IndexKind::IndexHnsw as i32, ..Default::default() });
    s
}

fn near(rng: &mut StdRng, radius_m: f64) -> pb::Filter {
    pb::Filter {
        near: Some(pb::Near {
            center: Some(pb::Pose {
                x: rng.random_range(-300.0..300.0),
                y: rng.random_range(-300.0..300.0),
                qw: 1.0,
                ..Default::default()
            }),
            radius_m,
        }),
        ..Default::default()
    }
}

/// Tallies of one run: calls made, and the slowest one with its name.
#[derive(Default)]
struct Tally {
    calls: AtomicU64,
    errors: AtomicU64,
    slowest_ms: AtomicU64,
    stuck: std::sync::Mutex<Vec<String>>,
}

impl Tally {
    /// Runs `call` under [`STUCK`]; a timeout is recorded as stuck, an error counted.
    async fn time<T, E: std::fmt::Display>(&self, what: &str, call: impl std::future::Future<Output = Result<T, E>>) {
        let started = Instant::now();
        let out = tokio::time::timeout(STUCK, call).await;
        let ms = started.elapsed().as_millis() as u64;
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.slowest_ms.fetch_max(ms, Ordering::Relaxed);
        match out {
            Err(_) => self.stuck.lock().unwrap().push(format!("{what}: no answer within {STUCK:?}")),
            Ok(Err(e)) => {
                self.errors.fetch_add(1, Ordering::Relaxed);
                eprintln!("{what}: {e}");
            }
            Ok(Ok(_)) => {}
        }
    }
    /// Whether the load goes on: until the end of the run, or the first stuck call (a
    /// frozen node answers nothing after it).
    fn go(&self, until: Instant) -> bool {
        Instant::now() < until && self.stuck.lock().unwrap().is_empty()
    }
}

async fn preload(c: &Client, map: &str, rng: &mut StdRng, robot: &str) {
    for b in 0..PRELOAD / 2000 {
        let batch = (0..2000).map(|i| place(rng, robot, 1 + (b * 2000 + i) as i64)).collect();
        c.add_places(map, batch).await.unwrap();
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mixed_fleet_load_never_freezes_the_node() {
    let s = Server::start_with(&["--query-threads", "2"]).await;
    let c = s.client().await;
    c.create_map("flat", flat_schema()).await.unwrap();
    c.create_map("graph", hnsw_schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(22);
    preload(&c, "flat", &mut rng, "pre").await;
    preload(&c, "graph", &mut rng, "pre").await;

    let tally = Arc::new(Tally::default());
    let until = Instant::now() + RUN;
    let mut tasks = tokio::task::JoinSet::new();

    // Writers: batches of 256 with poses (a spatial rebuild every 16 batches), and
    // deletes of the oldest added ids, on both maps (the graph map keeps linking).
    for (w, map) in ["flat", "graph", "flat"].into_iter().enumerate() {
        let (c, t) = (c.clone(), tally.clone());
        let mut rng = StdRng::seed_from_u64(100 + w as u64);
        tasks.spawn(async move {
            let mut added: std::collections::VecDeque<u64> = Default::default();
            let mut stamp = 1_000_000 + w as i64 * 1_000_000_000;
            while t.go(until) {
                let robot = format!("writer-{w}");
                let batch: Vec<_> = (0..256)
                    .map(|_| {
                        stamp += 1;
                        place(&mut rng, &robot, stamp)
                    })
                    .collect();
                let out = tokio::time::timeout(STUCK, c.add_places(map, batch)).await;
                t.calls.fetch_add(1, Ordering::Relaxed);
                match out {
                    Err(_) => t.stuck.lock().unwrap().push(format!("AddPlaces on {map}: no answer")),
                    Ok(Ok(r)) => added.extend(r.ids),
                    Ok(Err(e)) => panic!("AddPlaces on {map}: {e}"),
                }
                if added.len() > 2048 {
                    let ids: Vec<u64> = added.drain(..256).collect();
                    t.time("DeletePlaces", c.delete_places(map, ids)).await;
                }
            }
        });
    }
    // Queriers: exact scans and 30 m `near` queries, on the flat map and (ANN) the graph.
    for q in 0..6 {
        let (c, t) = (c.clone(), tally.clone());
        let mut rng = StdRng::seed_from_u64(200 + q);
        tasks.spawn(async move {
            while t.go(until) {
                let map = if q % 3 == 2 { "graph" } else { "flat" };
                let filter = (q % 2 == 1).then(|| near(&mut rng, 30.0));
                let req = pb::QueryRequest {
                    map: map.into(),
                    global_descriptor: random_vec(&mut rng, DIM),
                    k: 10,
                    filter,
                    exact: q == 0,
                    ..Default::default()
                };
                t.time("Query", c.query(req)).await;
            }
        });
    }
    // A Watch that follows the flat map from the start of the run.
    {
        let (c, t) = (c.clone(), tally.clone());
        tasks.spawn(async move {
            let mut events = c
                .watch(pb::WatchRequest { map: "flat".into(), omit_local_features: true, ..Default::default() })
                .await
                .unwrap();
            while t.go(until) {
                match tokio::time::timeout(STUCK, events.next()).await {
                    // Writers stop at the end of the run, and so do events.
                    Err(_) if Instant::now() >= until => break,
                    Err(_) => t.stuck.lock().unwrap().push("Watch: no event within the bound".into()),
                    Ok(Some(Ok(_))) => {}
                    Ok(other) => panic!("Watch ended: {other:?}"),
                }
            }
        });
    }
    // A robot localizing keyframe after keyframe (added), near its own position.
    {
        let (c, t) = (c.clone(), tally.clone());
        let mut rng = StdRng::seed_from_u64(300);
        tasks.spawn(async move {
            let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
            let mut answers = c.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await.unwrap();
            let mut stamp = 5_000_000_000_000i64;
            while t.go(until) {
                stamp += 100_000_000;
                let kf = place(&mut rng, "localizer", stamp);
                let query = pb::QueryRequest {
                    map: "flat".into(),
                    k: 5,
                    filter: Some(near(&mut rng, 30.0)),
                    ..Default::default()
                };
                tx.send(pb::LocalizeRequest {
                    keyframe: Some(kf),
                    query: Some(query),
                    add: true,
                    locals: vec![],
                    ..Default::default()
                })
                .await
                .unwrap();
                t.time("Localize keyframe", async {
                    answers.next().await.ok_or("stream ended")?.map_err(|e| e.to_string())
                })
                .await;
            }
        });
    }
    // Exports of the flat map, and /metrics scrapes.
    {
        let (c, t) = (c.clone(), tally.clone());
        tasks.spawn(async move {
            while t.go(until) {
                let mut sink = Vec::new();
                t.time("ExportMap", c.export_map_to("flat", &mut sink, |_| {})).await;
            }
        });
    }
    {
        let (http, t) = (s.http.clone(), tally.clone());
        tasks.spawn(async move {
            while t.go(until) {
                t.time("GET /metrics", async {
                    let (code, _) = placedb_tests::http_request(&http, "GET", "/metrics", None, None).await;
                    if code == 200 {
                        Ok(())
                    } else {
                        Err(format!("status {code}"))
                    }
                })
                .await;
            }
        });
    }
    while let Some(done) = tasks.join_next().await {
        done.unwrap();
    }
    let stuck = tally.stuck.lock().unwrap().clone();
    assert!(stuck.is_empty(), "the node froze under mixed load: {stuck:?}");
    let calls = tally.calls.load(Ordering::Relaxed);
    assert!(calls > 100, "the load ran ({calls} calls)");
    assert_eq!(tally.errors.load(Ordering::Relaxed), 0, "no call failed");
    eprintln!("{calls} calls, slowest {} ms", tally.slowest_ms.load(Ordering::Relaxed));
    // Every row written is there: the flat map holds what its writers left.
    let info = c.get_map("flat").await.unwrap();
    assert!(info.place_count as usize > PRELOAD, "{info:?}");
}
