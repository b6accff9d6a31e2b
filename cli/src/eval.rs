//! `placedb-cli eval`: recall and precision–recall of a running server on a database
//! and a query set with ground-truth positions (files as written by `synth`).

use crate::recall::{decision, one_percent_n, precision_recall, recall_at, PrPoint, Ranked};
use crate::synth::read_stream;
use anyhow::{bail, Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use placedb_client::{pb, Client};
use serde_json::json;
use std::path::{Path, PathBuf};
use std::time::Instant;

#[derive(clap::Args)]
pub struct EvalArgs {
    /// Database places: a stream of length-delimited `Place` messages.
    #[arg(long)]
    database: PathBuf,
    /// Query places (with true poses), same format.
    #[arg(long)]
    queries: PathBuf,
    /// MapSchema JSON for the map [default: schema.json beside --database].
    #[arg(long)]
    schema: Option<PathBuf>,
    /// Map to load the database into (created; refused if it exists, unless --existing).
    #[arg(long, default_value = "eval")]
    map: String,
    /// Query an existing map that already holds the database instead of loading it.
    #[arg(long)]
    existing: bool,
    /// A database place within this many metres of the query's true position is a positive.
    #[arg(long, default_value_t = 25.0)]
    radius: f64,
    /// Configurations to run, as RERANK:MODALITY (rerank none|ransac|superfeatures,
    /// modality both|vision|lidar).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "none:both,ransac:vision,ransac:lidar,ransac:both,superfeatures:vision,superfeatures:lidar,superfeatures:both"
    )]
    configs: Vec<String>,
    /// Output directory for eval.json, eval.md, pr.csv and pr.png.
    #[arg(long, default_value = "eval-out")]
    out: PathBuf,
}

struct Config {
    name: String,
    rerank: pb::Rerank,
    modality: pb::Modality,
}

fn parse_config(s: &str) -> Result<Config> {
    let (r, m) = s.split_once(':').with_context(|| format!("--configs {s:?}: expected RERANK:MODALITY"))?;
    let rerank = match r {
        "none" => pb::Rerank::None,
        "ransac" => pb::Rerank::Ransac,
        "superfeatures" => pb::Rerank::Superfeatures,
        _ => bail!("--configs {s:?}: rerank must be none, ransac or superfeatures"),
    };
    let modality = match m {
        "both" => pb::Modality::Both,
        "vision" => pb::Modality::Vision,
        "lidar" => pb::Modality::Lidar,
        _ => bail!("--configs {s:?}: modality must be both, vision or lidar"),
    };
    let name = if rerank == pb::Rerank::None { "global only".to_string() } else { format!("{r} ({m})") };
    Ok(Config { name, rerank, modality })
}

fn position(p: &pb::Place) -> Option<[f64; 3]> {
    p.pose.as_ref().map(|q| [q.x, q.y, q.z])
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()
}

fn bar(len: usize, what: &str) -> ProgressBar {
    let b = ProgressBar::new(len as u64);
    b.set_style(
        ProgressStyle::with_template(&format!("{what} {{wide_bar}} {{pos}}/{{len}} ({{eta}})"))
            .expect("valid template"),
    );
    b
}

struct Outcome {
    name: String,
    recall: Vec<f64>,
    top1pct: f64,
    mean_ms: f64,
    pr: Vec<PrPoint>,
    /// (precision, recall) of `is_match` at the map's threshold.
    same_place: (f64, f64),
}

pub async fn run(client: &Client, a: EvalArgs) -> Result<()> {
    let configs: Vec<Config> = a.configs.iter().map(|c| parse_config(c)).collect::<Result<_>>()?;
    let db = read_stream(&a.database)?;
    let queries = read_stream(&a.queries)?;
    if !a.existing {
        let schema_path = a.schema.clone().unwrap_or_else(|| a.database.with_file_name("schema.json"));
        let schema: pb::MapSchema = serde_json::from_str(
            &std::fs::read_to_string(&schema_path).with_context(|| format!("cannot read {}", schema_path.display()))?,
        )
        .with_context(|| format!("{} is not a MapSchema in JSON", schema_path.display()))?;
        client
            .create_map(&a.map, schema)
            .await
            .with_context(|| format!("cannot create map {:?} (use --existing or another --map)", a.map))?;
        let b = bar(db.len(), "load");
        for chunk in db.chunks(32) {
            client.add_places(&a.map, chunk.to_vec()).await?;
            b.inc(chunk.len() as u64);
        }
        b.finish_and_clear();
    }
    let channel = client
        .get_map(&a.map)
        .await?
        .schema
        .unwrap_or_default()
        .channels
        .first()
        .map(|c| c.name.clone())
        .context("the map has no channel")?;

    let db_pos: Vec<[f64; 3]> = db.iter().filter_map(position).collect();
    let usable: Vec<&pb::Place> = queries
        .iter()
        .filter(|q| position(q).is_some_and(|p| db_pos.iter().any(|d| dist(*d, p) <= a.radius)))
        .collect();
    let skipped = queries.len() - usable.len();
    let n1 = one_percent_n(db.len());
    println!(
        "eval: {} database places, {} queries ({skipped} without a positive within {} m skipped), top-1 % = top {n1}",
        db.len(),
        usable.len(),
        a.radius
    );

    let mut outcomes = Vec::new();
    for cfg in &configs {
        let b = bar(usable.len(), &cfg.name);
        let mut ranked = Vec::with_capacity(usable.len());
        let mut total_ms = 0.0;
        for q in &usable {
            // A query that carries an image or a cloud is encoded by the server (the map's encoders).
            let encoded = !q.image.is_empty() || q.cloud.is_some();
            let req = pb::QueryRequest {
                map: a.map.clone(),
                channel: channel.clone(),
                global_descriptor: if encoded {
                    Vec::new()
                } else {
                    q.global_descriptors.get(&channel).map(|v| v.values.clone()).unwrap_or_default()
                },
                vision: if encoded { None } else { q.vision.clone() },
                // A cloud fills the LiDAR features itself.
                lidar: if q.cloud.is_some() { None } else { q.lidar.clone() },
                image: q.image.clone(),
                cloud: q.cloud.clone(),
                seed: Some(1),
                k: 25,
                candidates: 25,
                rerank: cfg.rerank as i32,
                modality: cfg.modality as i32,
                ..Default::default()
            };
            let t = Instant::now();
            let resp = client.query(req).await.with_context(|| format!("{}: query failed", cfg.name))?;
            total_ms += t.elapsed().as_secs_f64() * 1e3;
            let qp = position(q).expect("usable queries have poses");
            ranked.push(Ranked {
                positive: resp
                    .hits
                    .iter()
                    .map(|h| h.pose.as_ref().is_some_and(|p| dist([p.x, p.y, p.z], qp) <= a.radius))
                    .collect(),
                top_score: resp.hits.first().map(|h| h.score),
                top_match: resp.hits.first().is_some_and(|h| h.is_match),
            });
            b.inc(1);
        }
        b.finish_and_clear();
        let recall = recall_at(&ranked, 25);
        let top1pct = recall[n1.min(25) - 1];
        outcomes.push(Outcome {
            name: cfg.name.clone(),
            recall,
            top1pct,
            mean_ms: total_ms / usable.len().max(1) as f64,
            pr: precision_recall(&ranked),
            same_place: decision(&ranked),
        });
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    write_reports(&a.out, &outcomes, db.len(), usable.len(), skipped, n1)?;
    Ok(())
}

fn write_reports(out: &Path, outcomes: &[Outcome], db: usize, queries: usize, skipped: usize, n1: usize) -> Result<()> {
    let mut md = format!("Database {db} places, {queries} queries ({skipped} skipped: no positive), top-1 % = top {n1}.\n\n| method | R@1 | R@5 | top-1 % | same_place precision / recall | mean latency (ms) |\n|---|---|---|---|---|---|\n");
    for o in outcomes {
        md.push_str(&format!(
            "| {} | {:.1} | {:.1} | {:.1} | {:.3} / {:.3} | {:.1} |\n",
            o.name,
            100.0 * o.recall[0],
            100.0 * o.recall[4],
            100.0 * o.top1pct,
            o.same_place.0,
            o.same_place.1,
            o.mean_ms
        ));
    }
    print!("{md}");
    std::fs::write(out.join("eval.md"), &md)?;
    let js = json!({
        "database": db, "queries": queries, "skipped": skipped, "top1pct_n": n1,
        "configs": outcomes.iter().map(|o| json!({
            "name": o.name, "recall_at": o.recall, "recall_at_1": o.recall[0], "recall_at_5": o.recall[4],
            "top1pct_recall": o.top1pct, "mean_latency_ms": o.mean_ms,
            "same_place_precision": o.same_place.0, "same_place_recall": o.same_place.1,
        })).collect::<Vec<_>>(),
    });
    std::fs::write(out.join("eval.json"), serde_json::to_string_pretty(&js)?)?;
    let mut csv = String::from("config,threshold,precision,recall\n");
    for o in outcomes {
        for p in &o.pr {
            csv.push_str(&format!("{},{},{:.6},{:.6}\n", o.name, p.threshold, p.precision, p.recall));
        }
    }
    std::fs::write(out.join("pr.csv"), csv)?;
    match plot(&out.join("pr.png"), outcomes) {
        Ok(()) => println!("wrote eval.md, eval.json, pr.csv and pr.png to {}", out.display()),
        Err(e) => println!("wrote eval.md, eval.json and pr.csv to {} (no pr.png: {e})", out.display()),
    }
    Ok(())
}

/// A TrueType font for the plot's labels, from the usual system places.
fn font() -> Result<&'static [u8]> {
    const PATHS: [&str; 3] = [
        "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
        "/usr/share/fonts/TTF/DejaVuSans.ttf",
        "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    ];
    let path =
        PATHS.iter().find(|p| Path::new(p).exists()).context("no DejaVuSans.ttf found (install fonts-dejavu-core)")?;
    Ok(Box::leak(std::fs::read(path)?.into_boxed_slice()))
}

fn plot(path: &Path, outcomes: &[Outcome]) -> Result<()> {
    use plotters::prelude::*;
    plotters::style::register_font("sans-serif", FontStyle::Normal, font()?)
        .map_err(|_| anyhow::anyhow!("unreadable font"))?;
    let root = BitMapBackend::new(path, (900, 640)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption("precision-recall of the top-1 score over the threshold", ("sans-serif", 22))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..1f64, 0f64..1.02f64)?;
    chart.configure_mesh().x_desc("recall").y_desc("precision").draw()?;
    for (i, o) in outcomes.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(o.pr.iter().map(|p| (p.recall, p.precision)), color.stroke_width(2)))?
            .label(o.name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerLeft)
        .draw()?;
    root.present()?;
    Ok(())
}
