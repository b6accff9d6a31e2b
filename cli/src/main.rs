//! `placedb-cli`: manage maps, add and query places, and benchmark a running server.

mod bag;
mod bench;
mod bucket;
mod closures;
mod eval;
mod json;
mod lidar;
mod localize;
mod query;
mod recall;
mod soak;
mod synth;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use json::{print_json, read_json};
use placedb_client::{pb, Client};
use std::io::BufRead;
use std::path::PathBuf;

/// Command-line client for placedb.
///
/// Talks gRPC to a running `placedb serve`. JSON in and out follows proto3's JSON
/// mapping with the proto field names (see README.md for worked examples).
#[derive(Parser)]
#[command(name = "placedb-cli", version)]
struct Cli {
    /// gRPC address of the server.
    #[arg(long, global = true, env = "PLACEDB_SERVER", default_value = "127.0.0.1:50051")]
    server: String,
    /// Token (admin or robot) when the server has auth on.
    #[arg(long, global = true, env = "PLACEDB_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM certificate (the server's or its CA's) to trust: connects over TLS.
    #[arg(long, global = true, env = "PLACEDB_TLS_CA")]
    tls_ca: Option<std::path::PathBuf>,
    /// Name the server's certificate carries, if not the host of --server.
    #[arg(long, global = true, env = "PLACEDB_TLS_DOMAIN")]
    tls_domain: Option<String>,
    /// This client's PEM certificate, for a server that verifies clients (with --tls-key).
    #[arg(long, global = true, env = "PLACEDB_CLIENT_TLS_CERT")]
    tls_cert: Option<std::path::PathBuf>,
    /// PEM key of --tls-cert.
    #[arg(long, global = true, env = "PLACEDB_CLIENT_TLS_KEY")]
    tls_key: Option<std::path::PathBuf>,
    #[command(subcommand)]
    command: Command,
}

/// The TLS options the flags ask for, or `None` for plain TCP.
fn tls_options(cli: &Cli) -> Result<Option<placedb_client::TlsOptions>> {
    let read = |p: &std::path::Path, flag: &str| {
        std::fs::read(p).with_context(|| format!("{flag} {}: cannot read the file", p.display()))
    };
    let identity = match (&cli.tls_cert, &cli.tls_key) {
        (Some(c), Some(k)) => Some((read(c, "--tls-cert")?, read(k, "--tls-key")?)),
        (None, None) => None,
        _ => anyhow::bail!("--tls-cert and --tls-key go together"),
    };
    if cli.tls_ca.is_none() && identity.is_none() && cli.tls_domain.is_none() {
        return Ok(None);
    }
    let ca_pem = cli.tls_ca.as_deref().map(|p| read(p, "--tls-ca")).transpose()?;
    Ok(Some(placedb_client::TlsOptions { ca_pem, domain: cli.tls_domain.clone(), identity }))
}

#[derive(Subcommand)]
enum Command {
    /// Create, list, show and delete maps.
    #[command(subcommand)]
    Map(MapCmd),
    /// Add, fetch and delete places.
    #[command(subcommand)]
    Place(PlaceCmd),
    /// Query a map with a global descriptor (and local features for re-ranking).
    Query(query::QueryArgs),
    /// Loop closures: list, add, watch, and a robot's alignment to the map.
    #[command(subcommand)]
    Closures(closures::ClosuresCmd),
    /// A robot's keyframes (JSON Lines of Place) through one Localize session; with
    /// --defer, local features go only when the server's bandwidth budget asks.
    ///
    /// Example: placedb-cli localize etna rover-b.jsonl --defer --k 5
    Localize(localize::LocalizeArgs),
    /// ROS 2 bags: list a bag's topics; import a robot's recording as places and closures.
    #[command(subcommand)]
    Bag(bag::BagCmd),
    /// Measure ingest and query speed against a running server with synthetic places.
    Bench(bench::BenchArgs),
    /// Many clients for a long time (gRPC adds, RANSAC queries, deletes, Watch; REST
    /// queries, listings, deletes): throughput, latency, errors and server memory.
    Soak(soak::SoakArgs),
    /// Write a seeded synthetic multi-robot dataset with aliasing (no server needed).
    Synth(synth::SynthArgs),
    /// Recall@N, top-1 % recall and precision-recall of the server on a dataset.
    Eval(eval::EvalArgs),
}

#[derive(Subcommand)]
enum MapCmd {
    /// Create a map. Give its schema as flags, or as a JSON file with --schema.
    ///
    /// Example: placedb-cli map create etna --channel umf:256:cosine
    ///            --vision-dim 128 --lidar-dim 32 --vision-superfeatures 64x128
    Create {
        name: String,
        /// A global-descriptor channel as NAME:DIM:METRIC (metric: l2, cosine, ip). Repeatable.
        #[arg(long = "channel", value_name = "NAME:DIM:METRIC")]
        channels: Vec<String>,
        /// Vision local descriptor dim (2-D keypoints); 0 for none.
        #[arg(long, default_value_t = 0)]
        vision_dim: u32,
        /// LiDAR local descriptor dim (3-D keypoints); 0 for none.
        #[arg(long, default_value_t = 0)]
        lidar_dim: u32,
        /// Vision Super-features as COUNTxDIM, e.g. 64x128.
        #[arg(long, value_name = "COUNTxDIM")]
        vision_superfeatures: Option<String>,
        /// LiDAR Super-features as COUNTxDIM, e.g. 128x32.
        #[arg(long, value_name = "COUNTxDIM")]
        lidar_superfeatures: Option<String>,
        /// Default same-place threshold θ for this map's queries.
        #[arg(long)]
        threshold: Option<f32>,
        /// A channel NAME that the server fills from LiDAR clouds (Scan Context, 20 x 60,
        /// 80 m), with FPFH as the LiDAR features; leave --lidar-dim at 0.
        #[arg(long, value_name = "NAME")]
        scan_context: Option<String>,
        /// Check loop closures with the default ClosureConfig (docs/closures.md), and let
        /// Localize record its verified LiDAR hits as closures.
        #[arg(long)]
        closures: bool,
        /// A bandwidth budget for robots on thin links, as PAIRS/PERIOD_S[/BYTES_PER_S]:
        /// Localize verifies PAIRS candidate pairs per robot each period and asks for
        /// deferred local features only for those (docs/budget.md). Example: 5/1.0/200000.
        #[arg(long, value_name = "PAIRS/PERIOD_S[/BYTES_PER_S]")]
        budget: Option<String>,
        /// A MapSchema as JSON (replaces all the schema flags).
        #[arg(long, conflicts_with_all = ["channels", "vision_dim", "lidar_dim", "scan_context"])]
        schema: Option<PathBuf>,
    },
    /// List maps with their place counts.
    List,
    /// Show one map's schema and counters as JSON.
    Show { name: String },
    /// Delete a map and everything in it.
    Delete { name: String },
    /// Write a consistent snapshot of a map to FILE while it keeps serving writes
    /// (schema, robots with their token hashes, every place; see docs/snapshots.md).
    /// FILE may be s3://BUCKET/KEY: streamed into the bucket (credentials from AWS_*),
    /// the object appearing only once whole.
    Export {
        name: String,
        file: PathBuf,
        /// S3-compatible endpoint for an s3:// FILE (MinIO, moto, …); default AWS.
        #[arg(long, env = "PLACEDB_OBJECTS_ENDPOINT")]
        endpoint: Option<String>,
    },
    /// Create map NAME from a snapshot FILE (refused if NAME exists; nothing is created
    /// if the file is truncated or corrupt). Also moves a map between backends. FILE may
    /// be s3://BUCKET/KEY: streamed from the bucket.
    Import {
        name: String,
        file: PathBuf,
        /// S3-compatible endpoint for an s3:// FILE (MinIO, moto, …); default AWS.
        #[arg(long, env = "PLACEDB_OBJECTS_ENDPOINT")]
        endpoint: Option<String>,
    },
}

#[derive(Subcommand)]
enum PlaceCmd {
    /// Add places from a JSON Lines file (one Place per line; "-" reads stdin).
    ///
    /// Each batch is all-or-nothing and durable when acknowledged; on an error the
    /// command stops and says which line (and field) the server refused.
    Add {
        map: String,
        file: PathBuf,
        /// Places per AddPlaces request.
        #[arg(long, default_value_t = 64)]
        batch: usize,
    },
    /// Add one place per LiDAR cloud file (.npy, .pcd, .ply or .las), for a map with a
    /// LiDAR encoder (map create --scan-context); prints each file's place id.
    ///
    /// Example: placedb-cli place add-cloud moon scans/*.pcd --robot rover1
    AddCloud {
        map: String,
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[arg(long)]
        robot: String,
        #[arg(long, default_value = "")]
        session: String,
        /// Clouds per AddPlaces request.
        #[arg(long, default_value_t = 8)]
        batch: usize,
    },
    /// Print one place (with its descriptors) as JSON.
    Get { map: String, id: u64 },
    /// Delete places by id.
    Delete {
        map: String,
        #[arg(required = true)]
        ids: Vec<u64>,
    },
}

fn parse_channel(s: &str) -> Result<pb::DescriptorChannel> {
    let parts: Vec<&str> = s.split(':').collect();
    let [name, dim, metric] = parts[..] else {
        bail!("--channel {s:?}: expected NAME:DIM:METRIC, e.g. umf:256:cosine")
    };
    let dim: u32 = dim.parse().with_context(|| format!("--channel {s:?}: DIM must be a positive integer"))?;
    let metric = match metric.to_ascii_lowercase().as_str() {
        "l2" => pb::Metric::L2,
        "cosine" | "cos" => pb::Metric::Cosine,
        "ip" | "inner_product" | "dot" => pb::Metric::InnerProduct,
        other => bail!("--channel {s:?}: unknown metric {other:?} (use l2, cosine or ip)"),
    };
    Ok(placedb_client::channel(name, dim, metric))
}

fn parse_superfeatures(flag: &str, s: &Option<String>) -> Result<(u32, u32)> {
    let Some(s) = s else { return Ok((0, 0)) };
    let (c, d) = s.split_once('x').with_context(|| format!("{flag} {s:?}: expected COUNTxDIM, e.g. 64x128"))?;
    Ok((
        c.parse().with_context(|| format!("{flag}: bad COUNT"))?,
        d.parse().with_context(|| format!("{flag}: bad DIM"))?,
    ))
}

#[tokio::main]
async fn main() -> Result<()> {
    let cli = Cli::parse();
    if let Command::Synth(args) = cli.command {
        return synth::run(args);
    }
    if let Command::Bag(bag::BagCmd::Info { bag, json }) = &cli.command {
        return bag::info(bag, *json);
    }
    let mut client = match tls_options(&cli)? {
        Some(tls) => Client::connect_tls(&cli.server, &tls).await?,
        None => Client::connect(&cli.server).await?,
    };
    if let Some(t) = &cli.token {
        client = client.with_token(t)?;
    }
    if let Command::Bench(args) = cli.command {
        return bench::run(client, args).await;
    }
    if let Command::Soak(args) = cli.command {
        return soak::run(client, args).await;
    }
    match cli.command {
        Command::Map(cmd) => map_cmd(&client, cmd).await,
        Command::Place(cmd) => place_cmd(&client, cmd).await,
        Command::Query(args) => query::run(&client, args).await,
        Command::Closures(cmd) => closures::run(&client, cmd).await,
        Command::Localize(args) => localize::run(&client, args).await,
        Command::Eval(args) => eval::run(&client, args).await,
        Command::Bag(bag::BagCmd::Import(args)) => bag::import(&client, args).await,
        Command::Bag(bag::BagCmd::Info { .. }) => unreachable!("handled above"),
        Command::Bench(_) | Command::Soak(_) | Command::Synth(_) => unreachable!("handled above"),
    }
}

async fn map_cmd(client: &Client, cmd: MapCmd) -> Result<()> {
    match cmd {
        MapCmd::Create {
            name,
            channels,
            vision_dim,
            lidar_dim,
            vision_superfeatures,
            lidar_superfeatures,
            threshold,
            scan_context,
            closures,
            budget,
            schema,
        } => {
            let schema = match schema {
                Some(path) => read_json::<pb::MapSchema>(&path)?,
                None => {
                    if channels.is_empty() && scan_context.is_none() {
                        bail!("give at least one --channel NAME:DIM:METRIC or --scan-context NAME (or --schema FILE)");
                    }
                    let (vc, vd) = parse_superfeatures("--vision-superfeatures", &vision_superfeatures)?;
                    let (lc, ld) = parse_superfeatures("--lidar-superfeatures", &lidar_superfeatures)?;
                    let mut s = pb::MapSchema {
                        encoders: Vec::new(),
                        channels: channels.iter().map(|c| parse_channel(c)).collect::<Result<_>>()?,
                        vision: Some(pb::LocalSchema {
                            descriptor_dim: vision_dim,
                            keypoint_dim: 0,
                            superfeature_dim: vd,
                            superfeature_count: vc,
                        }),
                        lidar: Some(pb::LocalSchema {
                            descriptor_dim: lidar_dim,
                            keypoint_dim: 0,
                            superfeature_dim: ld,
                            superfeature_count: lc,
                        }),
                        defaults: Some(pb::RerankDefaults { threshold, ..Default::default() }),
                        lidar_encoders: Vec::new(),
                        closures: closures.then(Default::default),
                        budget: budget.as_deref().map(parse_budget).transpose()?,
                    };
                    if let Some(name) = &scan_context {
                        lidar::scan_context(&mut s, name);
                    }
                    s
                }
            };
            print_json(&client.create_map(&name, schema).await?)
        }
        MapCmd::List => {
            let maps = client.list_maps().await?;
            if maps.is_empty() {
                println!("no maps (create one with: placedb-cli map create NAME --channel umf:256:cosine)");
            }
            for m in maps {
                let channels: Vec<String> =
                    m.schema.unwrap_or_default().channels.iter().map(|c| format!("{}:{}", c.name, c.dim)).collect();
                println!(
                    "{}\t{} places\tlast_seq {}\tchannels {}",
                    m.name,
                    m.place_count,
                    m.last_seq,
                    channels.join(",")
                );
            }
            Ok(())
        }
        MapCmd::Show { name } => print_json(&client.get_map(&name).await?),
        MapCmd::Delete { name } => {
            client.delete_map(&name).await?;
            println!("deleted map {name}");
            Ok(())
        }
        MapCmd::Export { name, file, endpoint } => match bucket::parse(&file) {
            Some(target) => {
                let bar = byte_bar(None);
                let bytes = bucket::export(client, &name, target?, endpoint.as_deref(), &bar).await;
                bar.finish_and_clear();
                println!("exported map {name} to {} ({} bytes)", file.display(), bytes?);
                Ok(())
            }
            None => export_map(client, &name, &file).await,
        },
        MapCmd::Import { name, file, endpoint } => match bucket::parse(&file) {
            Some(source) => {
                let bar = byte_bar(Some(0));
                let info = bucket::import(client, &name, source?, endpoint.as_deref(), &bar).await;
                bar.finish_and_clear();
                let info = info?;
                println!("imported map {name}: {} places, last_seq {}", info.place_count, info.last_seq);
                Ok(())
            }
            None => import_map(client, &name, &file).await,
        },
    }
}

fn byte_bar(total: Option<u64>) -> ProgressBar {
    let (bar, template) = match total {
        Some(n) => (
            ProgressBar::new(n),
            "{spinner} [{elapsed_precise}] {wide_bar} {bytes}/{total_bytes} ({bytes_per_sec}, eta {eta})",
        ),
        None => (ProgressBar::new_spinner(), "{spinner} [{elapsed_precise}] {bytes} ({bytes_per_sec})"),
    };
    bar.set_style(ProgressStyle::with_template(template).expect("valid template"));
    bar
}

/// Streams the snapshot into FILE.partial and renames it once whole, so a failed
/// export never leaves a file that looks finished.
async fn export_map(client: &Client, name: &str, file: &std::path::Path) -> Result<()> {
    let mut partial = file.as_os_str().to_owned();
    partial.push(".partial");
    let partial = PathBuf::from(partial);
    let mut out = tokio::io::BufWriter::new(
        tokio::fs::File::create(&partial).await.with_context(|| format!("cannot create {}", partial.display()))?,
    );
    let bar = byte_bar(None);
    let written = client.export_map_to(name, &mut out, |n| bar.set_position(n)).await;
    bar.finish_and_clear();
    let bytes = match written {
        Ok(n) => n,
        Err(e) => {
            let _ = tokio::fs::remove_file(&partial).await;
            return Err(e).with_context(|| format!("exporting map {name}"));
        }
    };
    drop(out);
    tokio::fs::rename(&partial, file).await.with_context(|| format!("cannot write {}", file.display()))?;
    println!("exported map {name} to {} ({bytes} bytes)", file.display());
    Ok(())
}

async fn import_map(client: &Client, name: &str, file: &std::path::Path) -> Result<()> {
    let total = std::fs::metadata(file).with_context(|| format!("cannot read {}", file.display()))?.len();
    let bar = byte_bar(Some(total));
    let progress = {
        let bar = bar.clone();
        move |n| bar.set_position(n)
    };
    let info = client.import_map_from(name, file, progress).await;
    bar.finish_and_clear();
    let info = info.with_context(|| format!("importing {} as map {name}", file.display()))?;
    println!("imported map {name}: {} places, last_seq {}", info.place_count, info.last_seq);
    Ok(())
}

async fn place_cmd(client: &Client, cmd: PlaceCmd) -> Result<()> {
    match cmd {
        PlaceCmd::Add { map, file, batch } => add_file(client, &map, &file, batch.max(1)).await,
        PlaceCmd::AddCloud { map, files, robot, session, batch } => {
            lidar::add(client, &map, &files, &robot, &session, batch).await
        }
        PlaceCmd::Get { map, id } => print_json(&client.get_place(&map, id).await?),
        PlaceCmd::Delete { map, ids } => {
            let n = client.delete_places(&map, ids).await?;
            println!("deleted {n} places");
            Ok(())
        }
    }
}

async fn add_file(client: &Client, map: &str, file: &PathBuf, batch: usize) -> Result<()> {
    let reader: Box<dyn BufRead> = if file.as_os_str() == "-" {
        Box::new(std::io::stdin().lock())
    } else {
        let f = std::fs::File::open(file).with_context(|| format!("cannot open {}", file.display()))?;
        Box::new(std::io::BufReader::new(f))
    };
    // Progress in bytes of the input, so the file is read once (no line count up front).
    let total = if file.as_os_str() == "-" { 0 } else { std::fs::metadata(file).map_or(0, |m| m.len()) };
    let bar = if total > 0 { ProgressBar::new(total) } else { ProgressBar::new_spinner() };
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {wide_bar} {bytes}/{total_bytes} ({bytes_per_sec}, eta {eta})",
        )
        .expect("valid template"),
    );
    let mut pending: Vec<pb::Place> = Vec::with_capacity(batch);
    let (mut first_line, mut pending_bytes, mut added) = (1usize, 0u64, 0usize);
    for (i, line) in reader.lines().enumerate() {
        let line = line.context("cannot read input")?;
        pending_bytes += line.len() as u64 + 1;
        if line.trim().is_empty() {
            continue;
        }
        if pending.is_empty() {
            first_line = i + 1;
        }
        let place: pb::Place =
            serde_json::from_str(&line).with_context(|| format!("line {}: not a Place in JSON", i + 1))?;
        pending.push(place);
        if pending.len() == batch {
            added += send_batch(client, map, &mut pending, first_line).await?;
            bar.inc(std::mem::take(&mut pending_bytes));
        }
    }
    if !pending.is_empty() {
        added += send_batch(client, map, &mut pending, first_line).await?;
    }
    bar.finish_and_clear();
    println!("added {added} places to {map}");
    Ok(())
}

async fn send_batch(client: &Client, map: &str, pending: &mut Vec<pb::Place>, first_line: usize) -> Result<usize> {
    let n = pending.len();
    client.add_places(map, std::mem::take(pending)).await.with_context(|| {
        format!("the batch starting at line {first_line} was refused (places[i] counts from that line); nothing of it was stored")
    })?;
    Ok(n)
}

/// `--budget PAIRS/PERIOD_S[/BYTES_PER_S]`.
fn parse_budget(s: &str) -> Result<pb::BandwidthBudget> {
    let parts: Vec<&str> = s.split('/').collect();
    let bad = || anyhow::anyhow!("--budget {s:?}: expected PAIRS/PERIOD_S[/BYTES_PER_S], e.g. 5/1.0/200000");
    if !(2..=3).contains(&parts.len()) {
        return Err(bad());
    }
    Ok(pb::BandwidthBudget {
        verifications_per_period: parts[0].parse().map_err(|_| bad())?,
        period_s: parts[1].parse().map_err(|_| bad())?,
        uplink_bytes_per_s: parts.get(2).map_or(Ok(0), |b| b.parse()).map_err(|_| bad())?,
    })
}
