//! `placedb-cli query`: a QueryRequest from flags (or a JSON file they override), by
//! global descriptor or by LiDAR cloud file.

use crate::json::{print_json, read_json};
use crate::lidar;
use anyhow::{bail, Result};
use clap::ValueEnum;
use placedb_client::{pb, Client};
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
enum RerankArg {
    None,
    Ransac,
    Superfeatures,
}

#[derive(Clone, Copy, ValueEnum)]
enum ModalityArg {
    Both,
    Vision,
    Lidar,
}

#[derive(clap::Args)]
pub struct QueryArgs {
    map: String,
    /// A QueryRequest as JSON (flags below override its fields).
    #[arg(long)]
    file: Option<PathBuf>,
    /// The global descriptor as comma-separated numbers.
    #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
    vector: Option<Vec<f32>>,
    /// A LiDAR cloud file (.npy, .pcd, .ply, .las) instead of --vector, for a map with a
    /// LiDAR encoder: hits carry yaw_rad, and with --rerank ransac a rigid_transform.
    #[arg(long, conflicts_with = "vector")]
    cloud: Option<PathBuf>,
    /// Channel to search (default: the map's first).
    #[arg(long)]
    channel: Option<String>,
    /// Results to return [server default: 5].
    #[arg(long)]
    k: Option<u32>,
    /// Global-stage candidates to re-rank [server default: 25].
    #[arg(long)]
    candidates: Option<u32>,
    #[arg(long, value_enum)]
    rerank: Option<RerankArg>,
    #[arg(long, value_enum)]
    modality: Option<ModalityArg>,
    /// Same-place threshold θ (overrides the map's).
    #[arg(long, allow_hyphen_values = true)]
    threshold: Option<f32>,
    /// Only places of these robots (repeatable).
    #[arg(long = "robot")]
    robots: Vec<String>,
}

pub async fn run(client: &Client, a: QueryArgs) -> Result<()> {
    let mut req: pb::QueryRequest = match &a.file {
        Some(path) => read_json(path)?,
        None => pb::QueryRequest::default(),
    };
    req.map = a.map;
    if let Some(v) = a.vector {
        req.global_descriptor = v;
    }
    if let Some(path) = &a.cloud {
        req.cloud = Some(lidar::read(path)?);
    }
    if req.global_descriptor.is_empty() && req.cloud.is_none() && req.image.is_empty() {
        bail!("give the global descriptor with --vector 0.1,0.2,... (or a --cloud FILE, or either in --file)");
    }
    if let Some(c) = a.channel {
        req.channel = c;
    }
    if let Some(k) = a.k {
        req.k = k;
    }
    if let Some(c) = a.candidates {
        req.candidates = c;
    }
    if let Some(r) = a.rerank {
        req.rerank = match r {
            RerankArg::None => pb::Rerank::None,
            RerankArg::Ransac => pb::Rerank::Ransac,
            RerankArg::Superfeatures => pb::Rerank::Superfeatures,
        } as i32;
    }
    if let Some(m) = a.modality {
        req.modality = match m {
            ModalityArg::Both => pb::Modality::Both,
            ModalityArg::Vision => pb::Modality::Vision,
            ModalityArg::Lidar => pb::Modality::Lidar,
        } as i32;
    }
    if a.threshold.is_some() {
        req.threshold = a.threshold;
    }
    if !a.robots.is_empty() {
        req.filter.get_or_insert_with(Default::default).robots = a.robots;
    }
    print_json(&client.query(req).await?)
}
