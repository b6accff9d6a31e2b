//! `placedb-cli soak`: many clients at once for a long time, mixing gRPC adds (under
//! idempotency keys), RANSAC queries, `near` queries, deletes and `Watch` streams with
//! REST queries, listings and deletes, and `Localize` sessions adding to and querying an
//! HNSW map that is churned (its oldest keyframes deleted), against one running server. It prints throughput, latency percentiles per operation, every
//! error that is not the documented overload answer, and the server's resident memory
//! over the run. It asserts nothing; the figures are the result.

use crate::bench::{percentile, server_gauge};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use placedb_client::{pb, Client};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::BTreeMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[derive(clap::Args, Clone)]
pub struct SoakArgs {
    /// REST address of the same server (REST operations and /metrics).
    #[arg(long)]
    http: String,
    /// Concurrent clients; client i plays role i mod 8: gRPC writer (keyed adds, deletes),
    /// gRPC RANSAC querier, REST operator (query, stats, listing, delete), Watch reader,
    /// `near` querier (30 m), Localize session on the HNSW map (adds, deletes its oldest),
    /// HNSW querier (ANN, half with `near`), plain gRPC writer.
    #[arg(long, default_value_t = 16)]
    clients: usize,
    #[arg(long, default_value_t = 600.0)]
    duration_s: f64,
    /// Places added before the clients start (queries re-observe some of them).
    #[arg(long, default_value_t = 2000)]
    preload: usize,
    /// Map to create for the run (refused if it exists).
    #[arg(long, default_value = "soak")]
    map: String,
    #[arg(long, default_value_t = 1)]
    seed: u64,
}

/// What happened to one operation.
#[derive(Default)]
struct Tally {
    latencies: Vec<Duration>,
    overload: u64,
    /// Code and message of each failure that is not the overload answer.
    errors: Vec<String>,
    /// Watch only: events received.
    events: u64,
}

type Tallies = Arc<Mutex<BTreeMap<&'static str, Tally>>>;

fn record(t: &Tallies, op: &'static str, started: Instant, outcome: Result<(), String>) {
    let mut all = t.lock().unwrap_or_else(|e| e.into_inner());
    let e = all.entry(op).or_default();
    match outcome {
        Ok(()) => e.latencies.push(started.elapsed()),
        Err(m) if m.starts_with("RESOURCE_EXHAUSTED") || m.starts_with("429") => e.overload += 1,
        Err(m) => e.errors.push(m),
    }
}

fn grpc_outcome<T>(r: Result<T, placedb_client::Error>) -> Result<T, String> {
    r.map_err(|e| match e {
        placedb_client::Error::Status(s) if s.code() == tonic::Code::ResourceExhausted => {
            format!("RESOURCE_EXHAUSTED {}", s.message())
        }
        other => other.to_string(),
    })
}

fn schema() -> pb::MapSchema {
    pb::MapSchema {
        encoders: Vec::new(),
        channels: vec![placedb_client::channel("umf", 256, pb::Metric::Cosine)],
        vision: Some(pb::LocalSchema { descriptor_dim: 128, keypoint_dim: 2, ..Default::default() }),
        lidar: Some(pb::LocalSchema { descriptor_dim: 32, keypoint_dim: 3, ..Default::default() }),
        defaults: Some(pb::RerankDefaults { threshold: Some(20.0), ..Default::default() }),
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    }
}

fn values(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// A keyframe of the default size (200 × 128 vision, 100 × 32 LiDAR).
fn place(rng: &mut StdRng, robot: &str, stamp_ns: i64) -> pb::Place {
    let vision = pb::LocalFeatures {
        keypoints: (0..400).map(|_| rng.random_range(0.0f32..224.0)).collect(),
        descriptors: values(rng, 200 * 128),
        ..Default::default()
    };
    let lidar = pb::LocalFeatures {
        keypoints: (0..300).map(|_| rng.random_range(-30.0f32..30.0)).collect(),
        descriptors: values(rng, 100 * 32),
        ..Default::default()
    };
    pb::Place {
        robot_id: robot.to_string(),
        session_id: "soak".into(),
        stamp_ns,
        pose: Some(pose(rng)),
        global_descriptors: [("umf".to_string(), pb::Vector { values: values(rng, 256) })].into(),
        vision: Some(vision),
        lidar: Some(lidar),
        ..Default::default()
    }
}

/// One HTTP/1.1 exchange on a fresh connection: (status, body).
async fn http(addr: &str, method: &str, path: &str, body: &str) -> Result<(u16, String), String> {
    let mut s = tokio::net::TcpStream::connect(addr).await.map_err(|e| format!("connect: {e}"))?;
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).await.map_err(|e| e.to_string())?;
    s.write_all(body.as_bytes()).await.map_err(|e| e.to_string())?;
    let mut raw = String::new();
    s.read_to_string(&mut raw).await.map_err(|e| e.to_string())?;
    let status = raw.split_whitespace().nth(1).and_then(|c| c.parse().ok()).ok_or("no status line")?;
    let body = raw.split_once("\r\n\r\n").map(|(_, b)| b.to_string()).unwrap_or_default();
    Ok((status, body))
}

/// A REST answer as an outcome: 2xx is fine, 429 is the overload answer.
fn rest_outcome(r: Result<(u16, String), String>) -> Result<(), String> {
    match r? {
        (200..=299, _) => Ok(()),
        (code, body) => Err(format!("{code} {}", body.chars().take(200).collect::<String>())),
    }
}

/// The same place seen again, jittered.
fn reobserve(p: &pb::Place, rng: &mut StdRng, map: &str) -> pb::QueryRequest {
    let mut jitter = |v: &[f32], e: f32| v.iter().map(|x| x + rng.random_range(-e..e)).collect::<Vec<_>>();
    let local = |f: &Option<pb::LocalFeatures>, kp: f32, jitter: &mut dyn FnMut(&[f32], f32) -> Vec<f32>| {
        let f = f.clone().unwrap_or_default();
        pb::LocalFeatures { keypoints: jitter(&f.keypoints, kp), descriptors: jitter(&f.descriptors, 0.05), ..f }
    };
    let vision = local(&p.vision, 0.5, &mut jitter);
    let lidar = local(&p.lidar, 0.03, &mut jitter);
    pb::QueryRequest {
        map: map.to_string(),
        global_descriptor: jitter(&p.global_descriptors["umf"].values, 0.05),
        vision: Some(vision),
        lidar: Some(lidar),
        k: 5,
        candidates: 25,
        rerank: pb::Rerank::Ransac as i32,
        modality: pb::Modality::Both as i32,
        ..Default::default()
    }
}

pub async fn run(client: Client, a: SoakArgs) -> Result<()> {
    client.create_map(&a.map, schema()).await.with_context(|| format!("create map {}", a.map))?;
    let mut rng = StdRng::seed_from_u64(a.seed);
    let bar = ProgressBar::new(a.preload as u64).with_style(
        ProgressStyle::with_template("preload {bar:40} {pos}/{len} places ({per_sec})").expect("valid template"),
    );
    let mut revisit = Vec::new();
    for start in (0..a.preload).step_by(64) {
        let batch: Vec<pb::Place> =
            (start..(start + 64).min(a.preload)).map(|i| place(&mut rng, "preload", i as i64)).collect();
        let ids = client.add_places(&a.map, batch.clone()).await?.ids;
        // Keep a sample to re-observe (all of them would hold ~120 KB each here).
        for (p, id) in batch.into_iter().zip(ids).step_by(10) {
            revisit.push(pb::Place { id, ..p });
        }
        bar.inc(64.min((a.preload - start) as u64));
    }
    bar.finish();
    let revisit = Arc::new(revisit);
    let graph = format!("{}-graph", a.map);
    client.create_map(&graph, graph_schema()).await.with_context(|| format!("create map {graph}"))?;
    for start in (0..GRAPH_PRELOAD).step_by(1000) {
        let batch = (start..start + 1000).map(|i| graph_place(&mut rng, "preload", i as i64)).collect();
        client.add_places(&graph, batch).await?;
    }
    let rss_start = server_gauge(&a.http, "placedb_process_resident_bytes").await?;
    println!(
        "soak: {} clients for {} s on {} preloaded places; server RSS {:.0} MiB",
        a.clients,
        a.duration_s,
        a.preload,
        rss_start / 1048576.0
    );

    let tallies: Tallies = Arc::default();
    let until = Instant::now() + Duration::from_secs_f64(a.duration_s);
    let mut tasks = Vec::new();
    for i in 0..a.clients {
        let (client, a, tallies, revisit) = (client.clone(), a.clone(), tallies.clone(), revisit.clone());
        let graph = graph.clone();
        tasks.push(tokio::spawn(async move {
            let mut rng = StdRng::seed_from_u64(a.seed.wrapping_mul(1000).wrapping_add(i as u64));
            let robot = format!("soak-{i}");
            let mut own: std::collections::VecDeque<u64> = Default::default();
            let mut stamp = 0i64;
            while Instant::now() < until {
                let t = Instant::now();
                match i % 8 {
                    0 | 7 => {
                        // As many deletes as adds on average: the map churns at a steady size.
                        if own.len() >= 64 && rng.random_bool(0.5) {
                            let ids: Vec<u64> = own.drain(..8).collect();
                            let r = grpc_outcome(client.delete_places(&a.map, ids).await).map(|_| ());
                            record(&tallies, "grpc delete 8", t, r);
                        } else {
                            let batch = (0..8)
                                .map(|_| {
                                    stamp += 1;
                                    place(&mut rng, &robot, stamp)
                                })
                                .collect();
                            let r = if i % 8 == 0 {
                                grpc_outcome(client.add_places_idempotent(&a.map, batch).await)
                            } else {
                                grpc_outcome(client.add_places(&a.map, batch).await)
                            };
                            if let Ok(resp) = &r {
                                own.extend(&resp.ids);
                            }
                            record(
                                &tallies,
                                if i % 8 == 0 { "grpc add 8 (keyed)" } else { "grpc add 8" },
                                t,
                                r.map(|_| ()),
                            );
                        }
                    }
                    1 => {
                        let p = &revisit[rng.random_range(0..revisit.len())];
                        let r = grpc_outcome(client.query(reobserve(p, &mut rng, &a.map)).await);
                        record(&tallies, "grpc query RANSAC", t, r.map(|_| ()));
                    }
                    2 => {
                        let m = &a.map;
                        match rng.random_range(0..4) {
                            0 => {
                                let v: Vec<f32> = values(&mut rng, 256);
                                let body = serde_json::json!({"global_descriptor": v, "k": 10}).to_string();
                                let r =
                                    rest_outcome(http(&a.http, "POST", &format!("/v1/maps/{m}/query"), &body).await);
                                record(&tallies, "rest query", t, r);
                            }
                            1 => {
                                let r = rest_outcome(http(&a.http, "GET", &format!("/v1/maps/{m}/stats"), "").await);
                                record(&tallies, "rest stats", t, r);
                            }
                            2 => {
                                let path = format!("/v1/maps/{m}/places?robot=preload&limit=20");
                                let r = rest_outcome(http(&a.http, "GET", &path, "").await);
                                record(&tallies, "rest list 20", t, r);
                            }
                            _ => {
                                // Add one over gRPC, delete it over REST.
                                stamp += 1;
                                let added =
                                    grpc_outcome(client.add_places(m, vec![place(&mut rng, &robot, stamp)]).await);
                                let r = match added {
                                    Ok(resp) => {
                                        let path = format!("/v1/maps/{m}/places/{}", resp.ids[0]);
                                        rest_outcome(http(&a.http, "DELETE", &path, "").await)
                                    }
                                    Err(e) => Err(e),
                                };
                                record(&tallies, "grpc add 1 + rest delete", t, r);
                            }
                        }
                    }
                    3 => {
                        let r = watch_once(&client, &a.map, until, &tallies).await;
                        record(&tallies, "watch 200 events", t, r);
                    }
                    4 => {
                        let req = pb::QueryRequest {
                            map: a.map.clone(),
                            global_descriptor: values(&mut rng, 256),
                            k: 10,
                            filter: Some(near(&mut rng, 30.0)),
                            ..Default::default()
                        };
                        let r = grpc_outcome(client.query(req).await);
                        record(&tallies, "grpc query near 30 m", t, r.map(|_| ()));
                    }
                    5 => {
                        let r =
                            localize_session(&client, &graph, &robot, &mut rng, &mut stamp, &mut own, until, &tallies)
                                .await;
                        // Each keyframe is timed on its own; the session counts only if it fails.
                        if r.is_err() {
                            record(&tallies, "localize session", t, r);
                        }
                    }
                    _ => {
                        let filter = rng.random_bool(0.5).then(|| near(&mut rng, 100.0));
                        let req = pb::QueryRequest {
                            map: graph.clone(),
                            global_descriptor: values(&mut rng, GRAPH_DIM),
                            k: 10,
                            filter,
                            ..Default::default()
                        };
                        let r = grpc_outcome(client.query(req).await);
                        record(&tallies, "grpc query hnsw", t, r.map(|_| ()));
                    }
                }
            }
        }));
    }
    let bar = ProgressBar::new(a.duration_s as u64)
        .with_style(ProgressStyle::with_template("soak {bar:40} {pos}/{len} s  {msg}").expect("valid template"));
    let mut rss = vec![rss_start];
    let started = Instant::now();
    while Instant::now() < until {
        tokio::time::sleep(Duration::from_secs(1).min(until.saturating_duration_since(Instant::now()))).await;
        let s = started.elapsed().as_secs();
        bar.set_position(s);
        if s / 60 >= rss.len() as u64 {
            if let Ok(r) = server_gauge(&a.http, "placedb_process_resident_bytes").await {
                rss.push(r);
                bar.set_message(format!("server RSS {:.0} MiB", r / 1048576.0));
            }
        }
    }
    for t in tasks {
        t.await?;
    }
    bar.finish();
    let rss_end = server_gauge(&a.http, "placedb_process_resident_bytes").await?;
    let places = server_gauge(&a.http, "placedb_places").await.unwrap_or(f64::NAN);
    report(&tallies, started.elapsed(), &rss, rss_end, places);
    Ok(())
}

/// Places preloaded into the HNSW map, and its dimension.
const GRAPH_PRELOAD: usize = 20_000;
const GRAPH_DIM: usize = 64;
/// Keyframes a Localize robot keeps in the HNSW map; older ones are deleted (churn).
const GRAPH_KEEP: usize = 512;

fn graph_schema() -> pb::MapSchema {
    let mut ch = placedb_client::channel("g", GRAPH_DIM as u32, pb::Metric::L2);
    ch.index = Some(pb::Index { kind: pb::IndexKind::IndexHnsw as i32, ..Default::default() });
    pb::MapSchema { channels: vec![ch], ..Default::default() }
}

fn graph_place(rng: &mut StdRng, robot: &str, stamp_ns: i64) -> pb::Place {
    pb::Place {
        robot_id: robot.to_string(),
        stamp_ns,
        pose: Some(pose(rng)),
        global_descriptors: [("g".to_string(), pb::Vector { values: values(rng, GRAPH_DIM) })].into(),
        ..Default::default()
    }
}

/// A position in the 1 km square every soak place and `near` ball lies in.
fn pose(rng: &mut StdRng) -> pb::Pose {
    pb::Pose { x: rng.random_range(-500.0..500.0), y: rng.random_range(-500.0..500.0), qw: 1.0, ..Default::default() }
}

fn near(rng: &mut StdRng, radius_m: f64) -> pb::Filter {
    pb::Filter { near: Some(pb::Near { center: Some(pose(rng)), radius_m }), ..Default::default() }
}

/// One `Localize` session of 100 keyframes (each queried, then added), then a delete of
/// the robot's keyframes past the newest [`GRAPH_KEEP`]. A keyframe refused for overload
/// counts as an overload answer; the session goes on.
#[allow(clippy::too_many_arguments)]
async fn localize_session(
    client: &Client,
    map: &str,
    robot: &str,
    rng: &mut StdRng,
    stamp: &mut i64,
    own: &mut std::collections::VecDeque<u64>,
    until: Instant,
    tallies: &Tallies,
) -> Result<(), String> {
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::LocalizeRequest>(1);
    let mut answers = grpc_outcome(client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await)?;
    for _ in 0..100 {
        if Instant::now() >= until {
            break;
        }
        *stamp += 100_000_000;
        let query = pb::QueryRequest { map: map.to_string(), k: 5, ..Default::default() };
        let kf = pb::LocalizeRequest {
            keyframe: Some(graph_place(rng, robot, *stamp)),
            query: Some(query),
            add: true,
            locals: vec![],
            ..Default::default()
        };
        let t = Instant::now();
        tx.send(kf).await.map_err(|_| "the Localize stream closed".to_string())?;
        let resp = answers.message().await.map_err(|s| format!("{:?}: {}", s.code(), s.message()))?;
        let resp = resp.ok_or("the Localize stream ended")?;
        match resp.refused {
            Some(r) => record(tallies, "localize keyframe", t, Err(format!("RESOURCE_EXHAUSTED {}", r.message))),
            None => {
                own.push_back(resp.place_id);
                record(tallies, "localize keyframe", t, Ok(()));
            }
        }
    }
    drop(tx);
    if own.len() > GRAPH_KEEP {
        let ids: Vec<u64> = own.drain(..own.len() - GRAPH_KEEP).collect();
        let t = Instant::now();
        let r = grpc_outcome(client.delete_places(map, ids).await).map(|_| ());
        record(tallies, "grpc delete (hnsw churn)", t, r);
    }
    Ok(())
}

/// Opens a Watch 50 events back from the map's last seq and reads 200 events (or until
/// the run ends), checking they arrive in seq order without gaps.
async fn watch_once(client: &Client, map: &str, until: Instant, tallies: &Tallies) -> Result<(), String> {
    let info = grpc_outcome(client.get_map(map).await)?;
    let after = info.last_seq.saturating_sub(50);
    let req = pb::WatchRequest { map: map.to_string(), after_seq: after, uid: info.uid, ..Default::default() };
    let mut stream = grpc_outcome(client.watch(req).await)?;
    let (mut last, mut n) = (after, 0u64);
    while n < 200 {
        let left = until.saturating_duration_since(Instant::now());
        let next = match tokio::time::timeout(left, stream.message()).await {
            Err(_) => break,
            Ok(m) => m.map_err(|s| format!("{:?}: {}", s.code(), s.message()))?,
        };
        let Some(ev) = next else { return Err("stream ended early".into()) };
        if ev.seq != last + 1 {
            return Err(format!("watch gap: seq {} after {last}", ev.seq));
        }
        last = ev.seq;
        n += 1;
    }
    tallies.lock().unwrap_or_else(|e| e.into_inner()).entry("watch 200 events").or_default().events += n;
    Ok(())
}

fn report(tallies: &Tallies, elapsed: Duration, rss: &[f64], rss_end: f64, places: f64) {
    let all = tallies.lock().unwrap_or_else(|e| e.into_inner());
    let secs = elapsed.as_secs_f64();
    println!(
        "\n{:<26} {:>8} {:>8} {:>10} {:>10} {:>10} {:>5} {:>9} {:>7}",
        "operation", "ok", "ops/s", "p50 ms", "p99 ms", "max ms", ">5 s", "overload", "errors"
    );
    let (mut ok, mut overload, mut errors) = (0usize, 0u64, 0usize);
    for (op, t) in all.iter() {
        let mut l = t.latencies.clone();
        l.sort();
        println!(
            "{op:<26} {:>8} {:>8.1} {:>10.2} {:>10.2} {:>10.2} {:>5} {:>9} {:>7}",
            l.len(),
            l.len() as f64 / secs,
            percentile(&l, 0.5),
            percentile(&l, 0.99),
            l.last().map_or(0.0, |d| d.as_secs_f64() * 1e3),
            l.iter().filter(|d| d.as_secs() >= 5).count(),
            t.overload,
            t.errors.len()
        );
        ok += l.len();
        overload += t.overload;
        errors += t.errors.len();
        if t.events > 0 {
            println!("{:<26} {} events streamed, {:.1}/s", "", t.events, t.events as f64 / secs);
        }
    }
    println!(
        "total: {ok} ok ({:.1}/s), {overload} overload answers (RESOURCE_EXHAUSTED / 429), {errors} other errors",
        ok as f64 / secs
    );
    let mut seen = BTreeMap::new();
    for (op, t) in all.iter() {
        for e in &t.errors {
            *seen.entry((op, e.chars().take(160).collect::<String>())).or_insert(0) += 1;
        }
    }
    for ((op, e), n) in seen.iter().take(10) {
        println!("  error ×{n} in {op}: {e}");
    }
    let mib = |b: f64| b / 1048576.0;
    let samples: Vec<String> = rss.iter().map(|r| format!("{:.0}", mib(*r))).collect();
    println!(
        "server RSS: {:.0} MiB at the start, {:.0} MiB at the end ({} places now); each minute: {} MiB",
        mib(rss[0]),
        mib(rss_end),
        places,
        samples.join(", ")
    );
}
