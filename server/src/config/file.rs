//! The TOML file's shape (`--config`): every key optional, unknown keys refused. The
//! values are merged over the defaults in `config.rs`.

use serde::Deserialize;
use std::net::SocketAddr;
use std::path::PathBuf;

/// The TOML file's shape; every key is optional. See `deploy/placedb.toml`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileConfig {
    pub data_dir: Option<PathBuf>,
    pub grpc_addr: Option<SocketAddr>,
    pub http_addr: Option<SocketAddr>,
    pub max_request_bytes: Option<usize>,
    pub query_threads: Option<usize>,
    pub store: Option<String>,
    pub store_cache_mb: Option<u64>,
    pub retain_events: Option<u64>,
    pub retain_days: Option<f64>,
    pub exclude_recent_s: Option<f64>,
    pub query_timeout_s: Option<f64>,
    pub max_watch_streams: Option<usize>,
    pub auth: Option<FileAuth>,
    pub limits: Option<FileLimits>,
    pub allow_unauthenticated: Option<bool>,
    pub quarantine_corrupt: Option<bool>,
    pub tls: Option<FileTls>,
    pub max_concurrent_requests: Option<usize>,
    pub queue_wait_ms: Option<u64>,
    pub max_connections: Option<usize>,
    pub max_snapshot_bytes: Option<u64>,
    pub request_head_timeout_s: Option<f64>,
    pub model_dir: Option<PathBuf>,
    pub encode_threads: Option<usize>,
    pub encode_intra_threads: Option<usize>,
    pub encode_queue: Option<usize>,
    pub objects: Option<FileObjects>,
}

/// `[objects]`: local features in an S3-compatible bucket (`--objects` and companions).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileObjects {
    pub url: Option<String>,
    pub endpoint: Option<String>,
    pub feature_cache_bytes: Option<u64>,
    pub grace_s: Option<f64>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileTls {
    pub cert: Option<PathBuf>,
    pub key: Option<PathBuf>,
    pub client_ca: Option<PathBuf>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileAuth {
    pub admin_token: Option<super::Secret>,
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileLimits {
    pub max_dim: Option<usize>,
    pub max_k: Option<usize>,
    pub max_candidates: Option<usize>,
    pub max_local_rows: Option<usize>,
    pub max_rerank_rows: Option<usize>,
    pub max_filter_values: Option<usize>,
    pub max_batch_places: Option<usize>,
    pub max_delete_ids: Option<usize>,
    pub max_cloud_points: Option<usize>,
}
