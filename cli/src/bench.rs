//! `placedb-cli bench`: ingest and global-query figures against a running server, with
//! seeded synthetic places of realistic size. It prints figures; it asserts nothing.

use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use placedb_client::{pb, Client};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::time::{Duration, Instant};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

#[derive(clap::Args, Clone)]
pub struct BenchArgs {
    /// Map to create for the run (refused if it exists, unless --reuse).
    #[arg(long, default_value = "bench")]
    map: String,
    /// Add to an existing map of the same schema instead of creating it.
    #[arg(long)]
    reuse: bool,
    /// Place counts at which to stop ingesting and measure queries, ascending.
    #[arg(long, value_delimiter = ',', default_value = "10000")]
    checkpoints: Vec<usize>,
    /// Queries per checkpoint.
    #[arg(long, default_value_t = 500)]
    queries: usize,
    /// Places per AddPlaces request.
    #[arg(long, default_value_t = 64)]
    batch: usize,
    /// AddPlaces requests in flight at once during ingest, as several robots would
    /// send (the server shares one fsync among concurrent writers).
    #[arg(long, default_value_t = 1)]
    writers: usize,
    #[arg(long, default_value_t = 256)]
    global_dim: usize,
    #[arg(long, default_value_t = 200)]
    vision_keypoints: usize,
    #[arg(long, default_value_t = 128)]
    vision_dim: usize,
    #[arg(long, default_value_t = 100)]
    lidar_keypoints: usize,
    #[arg(long, default_value_t = 32)]
    lidar_dim: usize,
    #[arg(long, default_value_t = 5)]
    k: u32,
    /// Seed of the synthetic data.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// REST address of the same server, to read its resident memory from /metrics.
    #[arg(long)]
    http: Option<String>,
    /// After ingesting, run this many concurrent robots, each a Localize session that
    /// queries and adds one keyframe per tick (0: skip this phase).
    #[arg(long, default_value_t = 0)]
    localize_robots: usize,
    /// Keyframes per second per robot in the Localize phase.
    #[arg(long, default_value_t = 10.0)]
    rate_hz: f64,
    /// Length of the Localize phase, seconds.
    #[arg(long, default_value_t = 60.0)]
    duration_s: f64,
    /// RANSAC re-ranked queries per checkpoint (modality BOTH, 25 candidates): each is
    /// a noisy re-observation of one stored place, so one candidate is true and the
    /// rest are unrelated (0: skip).
    #[arg(long, default_value_t = 0)]
    rerank_queries: usize,
    /// Times the same re-ranked queries run, one after the other (2: the second pass
    /// finds every candidate a feature cache kept from the first, as `--objects` does).
    #[arg(long, default_value_t = 1)]
    rerank_passes: usize,
    /// Directory on the server's disk where the yardstick writes: batches of --batch
    /// records of one place's size, each batch fsync'd, as a plain program would.
    #[arg(long, default_value = ".")]
    fsync_dir: std::path::PathBuf,
    /// Batches the fsync yardstick writes (0: skip it).
    #[arg(long, default_value_t = 50)]
    fsync_batches: usize,
    /// Spread the places uniformly over a square of this side (metres) at z = 0, as a
    /// ground fleet's map; 0 puts them on a line, 0.5 m apart.
    #[arg(long, default_value_t = 0.0)]
    area_m: f64,
    /// Per checkpoint, --queries `near` queries for each of these radii (metres), centred
    /// on stored positions, e.g. 20,100000 (a radius covering the map measures the full scan).
    #[arg(long, value_delimiter = ',')]
    near_radii: Vec<f64>,
}

/// The disk's own durable write rate: `batches` × (`batch` records of `bytes` each, then
/// fsync), appended to a scratch file that is removed afterwards. Records per second.
fn fsync_rate(dir: &std::path::Path, batch: usize, bytes: usize, batches: usize) -> Result<f64> {
    use std::io::Write;
    let path = dir.join(format!(".placedb-fsync-yardstick-{}", std::process::id()));
    let mut f = std::fs::File::create(&path).with_context(|| format!("cannot write {}", path.display()))?;
    let record: Vec<u8> = (0..bytes).map(|i| (i * 31 % 251) as u8).collect();
    let started = Instant::now();
    for _ in 0..batches {
        for _ in 0..batch {
            f.write_all(&record)?;
        }
        f.sync_data()?;
    }
    let secs = started.elapsed().as_secs_f64();
    drop(f);
    std::fs::remove_file(&path)?;
    Ok((batches * batch) as f64 / secs)
}

fn values(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn place(a: &BenchArgs, rng: &mut StdRng, i: usize) -> pb::Place {
    let mut vision = pb::LocalFeatures::default();
    if a.vision_dim > 0 {
        vision.keypoints = (0..a.vision_keypoints * 2).map(|_| rng.random_range(0.0f32..224.0)).collect();
        vision.descriptors = values(rng, a.vision_keypoints * a.vision_dim);
    }
    let mut lidar = pb::LocalFeatures::default();
    if a.lidar_dim > 0 {
        lidar.keypoints = (0..a.lidar_keypoints * 3).map(|_| rng.random_range(-30.0f32..30.0)).collect();
        lidar.descriptors = values(rng, a.lidar_keypoints * a.lidar_dim);
    }
    pb::Place {
        robot_id: format!("rover-{}", i % 4),
        session_id: format!("s{}", i / 5000),
        stamp_ns: i as i64 * 100_000_000,
        pose: Some(if a.area_m > 0.0 {
            pb::Pose {
                x: rng.random_range(0.0..a.area_m),
                y: rng.random_range(0.0..a.area_m),
                qw: 1.0,
                ..Default::default()
            }
        } else {
            pb::Pose { x: i as f64 * 0.5, qw: 1.0, ..Default::default() }
        }),
        global_descriptors: [("umf".to_string(), pb::Vector { values: values(rng, a.global_dim) })].into(),
        vision: Some(vision),
        lidar: Some(lidar),
        ..Default::default()
    }
}

pub(crate) fn percentile(sorted: &[Duration], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() as f64 - 1.0) * p).round() as usize;
    sorted[i].as_secs_f64() * 1e3
}

/// "p50 … ms, p99 … ms" of a set of latencies (sorted here).
fn p50_p99(v: &mut [Duration]) -> String {
    v.sort();
    format!("p50 {:.2} ms, p99 {:.2} ms", percentile(v, 0.5), percentile(v, 0.99))
}

/// Reads `placedb_process_resident_bytes` from the server's /metrics.
async fn server_rss(http: &str) -> Result<f64> {
    server_gauge(http, "placedb_process_resident_bytes").await
}

/// One gauge of the server's `/metrics`.
pub(crate) async fn server_gauge(http: &str, name: &str) -> Result<f64> {
    let mut s = tokio::net::TcpStream::connect(http).await.with_context(|| format!("cannot reach {http}"))?;
    s.write_all(format!("GET /metrics HTTP/1.1\r\nHost: {http}\r\nConnection: close\r\n\r\n").as_bytes()).await?;
    let mut text = String::new();
    s.read_to_string(&mut text).await?;
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')))
        .and_then(|v| v.trim().parse().ok())
        .with_context(|| format!("the server's /metrics has no {name}"))
}

pub async fn run(client: Client, a: BenchArgs) -> Result<()> {
    if a.checkpoints.is_empty() || a.checkpoints.windows(2).any(|w| w[0] >= w[1]) {
        bail!("--checkpoints must be ascending place counts, e.g. 10000,100000");
    }
    let schema = pb::MapSchema {
        encoders: Vec::new(),
        channels: vec![placedb_client::channel("umf", a.global_dim as u32, pb::Metric::Cosine)],
        vision: Some(pb::LocalSchema { descriptor_dim: a.vision_dim as u32, ..Default::default() }),
        lidar: Some(pb::LocalSchema { descriptor_dim: a.lidar_dim as u32, ..Default::default() }),
        defaults: None,
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    };
    let mut have = 0usize;
    if a.reuse {
        have = client.get_map(&a.map).await?.place_count as usize;
    } else {
        client
            .create_map(&a.map, schema)
            .await
            .with_context(|| format!("cannot create map {:?} (use --reuse or another --map)", a.map))?;
    }
    println!(
        "bench: map {:?}, {}-d COSINE global, vision {}×{}, lidar {}×{}, batches of {}",
        a.map, a.global_dim, a.vision_keypoints, a.vision_dim, a.lidar_keypoints, a.lidar_dim, a.batch
    );
    let mut rng = StdRng::seed_from_u64(a.seed);
    let mut query_rng = StdRng::seed_from_u64(a.seed ^ 0x9e37_79b9_7f4a_7c15);
    // Queries are noisy copies of stored globals, so they resemble real revisits.
    let mut sample: Vec<Vec<f32>> = Vec::new();
    // Positions of stored places, as centres of `near` queries.
    let mut centres: Vec<pb::Pose> = Vec::new();
    // Whole places for the re-ranked queries (their local features too).
    let mut revisit: Vec<pb::Place> = Vec::new();
    for &target in &a.checkpoints {
        if target > have {
            let bar = ProgressBar::new((target - have) as u64);
            bar.set_style(
                ProgressStyle::with_template("ingest {wide_bar} {pos}/{len} ({per_sec}, eta {eta})")
                    .expect("valid template"),
            );
            let started = Instant::now();
            let n = target - have;
            let mut inflight = tokio::task::JoinSet::new();
            while have < target {
                let m = a.batch.min(target - have);
                let batch: Vec<pb::Place> = (have..have + m).map(|i| place(&a, &mut rng, i)).collect();
                if sample.len() < 4096 {
                    sample.extend(batch.iter().map(|p| p.global_descriptors["umf"].values.clone()));
                    centres.extend(batch.iter().filter_map(|p| p.pose.clone()));
                }
                let keep: Vec<pb::Place> =
                    if revisit.len() < 256 && a.rerank_queries > 0 { batch[..m.min(4)].to_vec() } else { Vec::new() };
                let (client, map) = (client.clone(), a.map.clone());
                inflight.spawn(async move { anyhow::Ok((keep, client.add_places(&map, batch).await?.ids)) });
                have += m;
                while inflight.len() >= a.writers.max(1) || (have >= target && !inflight.is_empty()) {
                    let (keep, ids) = inflight.join_next().await.expect("a batch in flight")??;
                    bar.inc(ids.len() as u64);
                    revisit.extend(keep.into_iter().zip(ids).map(|(p, id)| pb::Place { id, ..p }));
                }
            }
            bar.finish_and_clear();
            let secs = started.elapsed().as_secs_f64();
            println!(
                "ingest: {n} places in {secs:.1} s = {:.0} places/s (durable, {} writer(s), data generation included)",
                n as f64 / secs,
                a.writers.max(1)
            );
            if a.fsync_batches > 0 {
                let bytes = prost::Message::encoded_len(&place(&a, &mut StdRng::seed_from_u64(0), 0));
                let rate = fsync_rate(&a.fsync_dir, a.batch, bytes, a.fsync_batches)?;
                println!(
                    "disk yardstick: {rate:.0} places/s (write + fsync of {} × {} KB per batch, {} batches, in {})",
                    a.batch,
                    bytes / 1000,
                    a.fsync_batches,
                    a.fsync_dir.display()
                );
            }
        }
        if sample.is_empty() && a.area_m > 0.0 {
            // --reuse of a map with nothing added now (e.g. the same map under a server
            // started another way): random queries, centres anywhere in the area.
            sample = (0..256).map(|_| values(&mut query_rng, a.global_dim)).collect();
            centres = (0..4096)
                .map(|_| pb::Pose {
                    x: query_rng.random_range(0.0..a.area_m),
                    y: query_rng.random_range(0.0..a.area_m),
                    ..Default::default()
                })
                .collect();
        }
        if sample.is_empty() {
            bail!("the map holds no places from this run to query with; drop --reuse or raise --checkpoints (or give --area-m)");
        }
        let mut wall = Vec::with_capacity(a.queries);
        let mut server = Vec::with_capacity(a.queries);
        for _ in 0..a.queries {
            let base = &sample[query_rng.random_range(0..sample.len())];
            let v: Vec<f32> = base.iter().map(|x| x + query_rng.random_range(-0.05f32..0.05)).collect();
            let req = pb::QueryRequest { map: a.map.clone(), global_descriptor: v, k: a.k, ..Default::default() };
            let t = Instant::now();
            let resp = client.query(req).await?;
            wall.push(t.elapsed());
            server.push(Duration::from_secs_f64(resp.timing.map_or(0.0, |t| t.total_ms) / 1e3));
        }
        println!(
            "query @ {have} places (global only, k={}): {} end to end; server {} ({} queries)",
            a.k,
            p50_p99(&mut wall),
            p50_p99(&mut server),
            a.queries
        );
        for &radius_m in &a.near_radii {
            near_phase(&client, &a, &sample, &centres, radius_m, &mut query_rng, have).await?;
        }
        if a.rerank_queries > 0 {
            rerank_phase(&client, &a, &revisit, &mut query_rng, have).await?;
        }
        if let Some(http) = &a.http {
            println!("server RSS @ {have} places: {:.0} MiB", server_rss(http).await? / (1024.0 * 1024.0));
        }
    }
    if a.localize_robots > 0 {
        localize_phase(&client, &a, have).await?;
    }
    Ok(())
}

/// `localize_robots` sessions at `rate_hz` for `duration_s`: each tick sends a keyframe
/// (query + add) and waits for its answer. Reports latency percentiles and errors.
/// The same place seen again: every number jittered a little (keypoints by under a
/// pixel / 3 cm, descriptors and the global by a few per cent).
fn reobserve(p: &pb::Place, rng: &mut StdRng) -> (Vec<f32>, pb::LocalFeatures, pb::LocalFeatures) {
    fn jitter(rng: &mut StdRng, v: &[f32], e: f32) -> Vec<f32> {
        v.iter().map(|x| x + rng.random_range(-e..e)).collect()
    }
    let mut local = |f: &Option<pb::LocalFeatures>, kp: f32| {
        let f = f.clone().unwrap_or_default();
        pb::LocalFeatures {
            keypoints: jitter(rng, &f.keypoints, kp),
            descriptors: jitter(rng, &f.descriptors, 0.05),
            ..f
        }
    };
    let (vision, lidar) = (local(&p.vision, 0.5), local(&p.lidar, 0.03));
    (jitter(rng, &p.global_descriptors["umf"].values, 0.05), vision, lidar)
}

/// `--queries` global queries filtered by `near` (`radius_m` around a stored position).
async fn near_phase(
    client: &Client,
    a: &BenchArgs,
    sample: &[Vec<f32>],
    centres: &[pb::Pose],
    radius_m: f64,
    rng: &mut StdRng,
    have: usize,
) -> Result<()> {
    let (mut wall, mut server, mut hits) = (Vec::with_capacity(a.queries), Vec::with_capacity(a.queries), 0);
    for _ in 0..a.queries {
        let centre = centres[rng.random_range(0..centres.len())].clone();
        let v = sample[rng.random_range(0..sample.len())].clone();
        let filter = pb::Filter { near: Some(pb::Near { center: Some(centre), radius_m }), ..Default::default() };
        let req = pb::QueryRequest {
            map: a.map.clone(),
            global_descriptor: v,
            k: a.k,
            filter: Some(filter),
            ..Default::default()
        };
        let t = Instant::now();
        let resp = client.query(req).await?;
        wall.push(t.elapsed());
        server.push(Duration::from_secs_f64(resp.timing.map_or(0.0, |t| t.total_ms) / 1e3));
        hits += resp.hits.len();
    }
    println!(
        "query @ {have} places (near {radius_m} m, k={}): {} end to end; server {} ({} queries, {:.1} hits each)",
        a.k,
        p50_p99(&mut wall),
        p50_p99(&mut server),
        a.queries,
        hits as f64 / a.queries.max(1) as f64
    );
    Ok(())
}

async fn rerank_phase(
    client: &Client,
    a: &BenchArgs,
    revisit: &[pb::Place],
    rng: &mut StdRng,
    have: usize,
) -> Result<()> {
    if revisit.is_empty() {
        bail!("the map holds no places from this run to re-observe; drop --reuse or raise --checkpoints");
    }
    let queries: Vec<(u64, pb::QueryRequest)> = (0..a.rerank_queries)
        .map(|_| {
            let p = &revisit[rng.random_range(0..revisit.len())];
            let (global, vision, lidar) = reobserve(p, rng);
            let req = pb::QueryRequest {
                map: a.map.clone(),
                global_descriptor: global,
                vision: Some(vision),
                lidar: Some(lidar),
                k: a.k,
                candidates: 25,
                rerank: pb::Rerank::Ransac as i32,
                modality: pb::Modality::Both as i32,
                ..Default::default()
            };
            (p.id, req)
        })
        .collect();
    for pass in 1..=a.rerank_passes.max(1) {
        let (mut wall, mut rerank) = (Vec::with_capacity(queries.len()), Vec::with_capacity(queries.len()));
        let mut found = 0;
        for (id, req) in &queries {
            let t = Instant::now();
            let resp = client.query(req.clone()).await?;
            wall.push(t.elapsed());
            rerank.push(Duration::from_secs_f64(resp.timing.map_or(0.0, |t| t.rerank_ms) / 1e3));
            found += usize::from(resp.hits.first().is_some_and(|h| h.place_id == *id));
        }
        let pass = if a.rerank_passes > 1 { format!(", pass {pass}") } else { String::new() };
        println!(
            "query @ {have} places (RANSAC both, 25 candidates, k={}{pass}): {} end to end; re-ranking {} on the server; re-observed place first in {found}/{}",
            a.k,
            p50_p99(&mut wall),
            p50_p99(&mut rerank),
            queries.len()
        );
    }
    Ok(())
}

async fn localize_phase(client: &Client, a: &BenchArgs, base: usize) -> Result<()> {
    let period = Duration::from_secs_f64(1.0 / a.rate_hz);
    let ticks = (a.duration_s * a.rate_hz).round() as usize;
    let mut tasks = Vec::new();
    for r in 0..a.localize_robots {
        let client = client.clone();
        let map = a.map.clone();
        let mut rng = StdRng::seed_from_u64(a.seed.wrapping_add(1000 + r as u64));
        let args = a.clone();
        tasks.push(tokio::spawn(async move {
            // Made one per tick: a 10-minute run would not fit in memory made up front.
            let frames = (0..ticks).map(move |k| {
                let mut p = place(&args, &mut rng, base + k);
                p.robot_id = format!("fleet-{r}");
                p.stamp_ns = (k as i64) * period.as_nanos() as i64;
                p
            });
            let (tx, rx) = tokio::sync::mpsc::channel(4);
            let mut answers = client.localize(tokio_stream::wrappers::ReceiverStream::new(rx)).await?;
            let mut lat = Vec::with_capacity(ticks);
            let mut errors = 0usize;
            let mut tick = tokio::time::interval(period);
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            for f in frames {
                tick.tick().await;
                let req = pb::LocalizeRequest {
                    keyframe: Some(f),
                    query: Some(pb::QueryRequest { map: map.clone(), k: 5, ..Default::default() }),
                    add: true,
                    locals: vec![],
                    ..Default::default()
                };
                let t = Instant::now();
                if tx.send(req).await.is_err() {
                    errors += 1;
                    break;
                }
                match tokio_stream::StreamExt::next(&mut answers).await {
                    Some(Ok(_)) => lat.push(t.elapsed()),
                    _ => {
                        errors += 1;
                        break;
                    }
                }
            }
            anyhow::Ok((lat, errors))
        }));
    }
    let started = Instant::now();
    // Server memory every 30 s while the fleet runs, to show whether it stays flat.
    let sampler = a.http.clone().map(|http| {
        tokio::spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(30));
            loop {
                tick.tick().await;
                if let (Ok(rss), Ok(places), Ok(vectors)) = (
                    server_rss(&http).await,
                    server_gauge(&http, "placedb_places").await,
                    server_gauge(&http, "placedb_vector_bytes").await,
                ) {
                    let mib = |b: f64| b / (1024.0 * 1024.0);
                    println!(
                        "localize: server RSS at {:>4.0} s: {:.0} MiB ({places:.0} places, {:.0} MiB of them global vectors)",
                        started.elapsed().as_secs_f64(),
                        mib(rss),
                        mib(vectors)
                    );
                }
            }
        })
    });
    let (mut lat, mut errors) = (Vec::new(), 0);
    for t in tasks {
        let (l, e) = t.await??;
        lat.extend(l);
        errors += e;
    }
    if let Some(s) = sampler {
        s.abort();
    }
    let secs = started.elapsed().as_secs_f64();
    println!(
        "localize: {} robots × {} Hz for {secs:.0} s on a {base}-place map: {} keyframes (query + durable add), {}, max {:.2} ms, {errors} errors, {:.1} keyframes/s",
        a.localize_robots,
        a.rate_hz,
        lat.len(),
        p50_p99(&mut lat),
        lat.last().map_or(f64::NAN, |d| d.as_secs_f64() * 1e3),
        lat.len() as f64 / secs
    );
    Ok(())
}
