//! Server configuration: built-in defaults, overridden by a TOML file (`--config`), then
//! by `PLACEDB_*` environment variables, then by command-line flags.

use crate::model::Limits;
use serde::Deserialize;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

mod file;
mod secret;
pub use file::{FileAuth, FileConfig, FileLimits, FileObjects, FileTls};
pub use secret::Secret;

/// Settings of one `placedb serve` process. `Debug` prints the admin token as `"***"`.
#[derive(Clone, Debug)]
pub struct Config {
    pub data_dir: PathBuf,
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// Largest accepted request, gRPC message or HTTP body.
    pub max_request_bytes: usize,
    /// Threads of each query pool (scans; re-ranking) and of graph linking.
    pub query_threads: usize,
    /// Which backend holds the data: redb (default) or sled.
    pub store: crate::store::Backend,
    /// Page cache of the embedded store, MiB.
    pub store_cache_mb: u64,
    /// Newest events kept in each map's log (0: no count limit).
    pub retain_events: u64,
    /// Days of events kept in each map's log (0: no age limit).
    pub retain_days: f64,
    /// `Localize` skips the robot's own places this many seconds old or newer by default.
    pub exclude_recent_s: f64,
    /// Longest a query may run, seconds (the client's gRPC deadline can only shorten it).
    pub query_timeout_s: f64,
    /// Open `Watch` streams allowed at once; the next is refused with RESOURCE_EXHAUSTED.
    pub max_watch_streams: usize,
    /// With a token set, every request must authenticate (see README, "Access").
    pub admin_token: Option<Secret>,
    /// Serve a non-loopback address with auth off anyway.
    pub allow_unauthenticated: bool,
    /// Start despite undecodable place records, setting them aside (see `EngineConfig`).
    pub quarantine_corrupt: bool,
    /// TLS on both listeners; `None` serves plain TCP.
    pub tls: Option<TlsFiles>,
    /// Requests (unary RPCs, REST calls, uploads) served at once. Past it a request waits
    /// up to `queue_wait_ms` for a turn, then gets RESOURCE_EXHAUSTED / HTTP 429.
    pub max_concurrent_requests: usize,
    pub queue_wait_ms: u64,
    /// Open connections per listener; past it the listener stops accepting.
    pub max_connections: usize,
    /// Largest snapshot an import may upload; `None`: no limit but the spool's disk.
    pub max_snapshot_bytes: Option<u64>,
    /// A new connection must send its first bytes (TLS handshake included), and an
    /// HTTP/1 request its whole head, within this many seconds.
    pub request_head_timeout_s: f64,
    /// Where encoder models (`Encoder.model`) are looked up; `None`: `<data_dir>/models`.
    pub model_dir: Option<PathBuf>,
    /// Threads that decode and encode images, apart from the query threads.
    pub encode_threads: usize,
    /// ONNX Runtime threads inside one model run.
    pub encode_intra_threads: usize,
    /// Images queued or being encoded at once; a request past it gets RESOURCE_EXHAUSTED.
    pub encode_queue: usize,
    /// Local features in S3-compatible object storage; `None`: in the store, as ever.
    pub objects: Option<crate::store::objects::ObjectsConfig>,
    pub limits: Limits,
}

/// PEM files of the server's TLS identity, and of the CA its clients' certificates must
/// chain to (mutual TLS) when set. TOML `[tls] cert`, `key`, `client_ca`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    pub client_ca: Option<PathBuf>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            data_dir: PathBuf::from("./placedb-data"),
            grpc_addr: "127.0.0.1:50051".parse().expect("valid literal"),
            http_addr: "127.0.0.1:8080".parse().expect("valid literal"),
            max_request_bytes: 64 * 1024 * 1024,
            query_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            store: crate::store::Backend::Redb,
            store_cache_mb: 256,
            retain_events: 1_000_000,
            retain_days: 30.0,
            exclude_recent_s: 30.0,
            query_timeout_s: 30.0,
            max_watch_streams: 256,
            admin_token: None,
            allow_unauthenticated: false,
            quarantine_corrupt: false,
            tls: None,
            max_concurrent_requests: 64,
            queue_wait_ms: 250,
            max_connections: 8192,
            max_snapshot_bytes: None,
            request_head_timeout_s: 10.0,
            model_dir: None,
            encode_threads: std::thread::available_parallelism().map_or(2, |n| n.get()),
            encode_intra_threads: 1,
            encode_queue: 16,
            objects: None,
            limits: Limits::default(),
        }
    }
}

/// Flag and environment overrides (clap fills these; `None` = not given). `Debug` prints
/// the admin token as `"***"`.
#[derive(Default, Clone, Debug, clap::Args)]
pub struct Overrides {
    /// Directory of the embedded database (created if missing).
    #[arg(long, env = "PLACEDB_DATA_DIR")]
    pub data_dir: Option<PathBuf>,
    /// gRPC listen address; port 0 picks a free port (the bound address is printed).
    #[arg(long, env = "PLACEDB_GRPC_ADDR")]
    pub grpc_addr: Option<SocketAddr>,
    /// REST admin listen address; port 0 picks a free port (the bound address is printed).
    #[arg(long, env = "PLACEDB_HTTP_ADDR")]
    pub http_addr: Option<SocketAddr>,
    /// Largest accepted request in bytes (gRPC message or HTTP body) [default: 67108864].
    #[arg(long, env = "PLACEDB_MAX_REQUEST_BYTES")]
    pub max_request_bytes: Option<usize>,
    /// Threads of each query pool, one for exact scans and one for re-ranking, and of the
    /// graph-linking pool [default: CPU count].
    #[arg(long, env = "PLACEDB_QUERY_THREADS")]
    pub query_threads: Option<usize>,
    /// Storage backend: `redb` (default; bounded memory), `sled` (for data directories
    /// written by earlier versions; its memory grows with what is written, see README), or
    /// a `postgres://USER@HOST:PORT/DB` URL (one node per database for now).
    /// Move maps between backends with `placedb-cli map export` / `map import`.
    #[arg(long, env = "PLACEDB_STORE")]
    pub store: Option<String>,
    /// Newest events kept in each map's change log (Watch resumes from within it) [default: 1000000; 0: no limit].
    #[arg(long, env = "PLACEDB_RETAIN_EVENTS")]
    pub retain_events: Option<u64>,
    /// Days of events kept in each map's change log [default: 30; 0: no limit].
    #[arg(long, env = "PLACEDB_RETAIN_DAYS")]
    pub retain_days: Option<f64>,
    /// Page cache of the embedded store in MiB (memory vs. re-ranking reads) [default: 256].
    #[arg(long, env = "PLACEDB_STORE_CACHE_MB")]
    pub store_cache_mb: Option<u64>,
    /// Seconds of a robot's own recent places that Localize skips by default [default: 30].
    #[arg(long, env = "PLACEDB_EXCLUDE_RECENT_S")]
    pub exclude_recent_s: Option<f64>,
    /// Longest a query may run in seconds; re-ranking stops then with DEADLINE_EXCEEDED.
    /// A client's gRPC deadline can only shorten it [default: 30].
    #[arg(long, env = "PLACEDB_QUERY_TIMEOUT_S")]
    pub query_timeout_s: Option<f64>,
    /// Open `Watch` streams allowed at once, and as many `Localize` streams (the next is
    /// refused with RESOURCE_EXHAUSTED) [default: 256].
    #[arg(long, env = "PLACEDB_MAX_WATCH_STREAMS")]
    pub max_watch_streams: Option<usize>,
    /// Admin token; when set, every request must carry `authorization: Bearer <token>`
    /// (admin or a robot token). Prefer the env var over the flag (flags show in `ps`).
    #[arg(long, env = "PLACEDB_ADMIN_TOKEN", hide_env_values = true)]
    pub admin_token: Option<Secret>,
    /// Serve a non-loopback address with auth off (every map open to whoever reaches the
    /// port). Without it such a start is refused with what to set.
    #[arg(long, env = "PLACEDB_ALLOW_UNAUTHENTICATED")]
    pub allow_unauthenticated: bool,
    /// Start even if some place records do not decode: log each bad key, leave those
    /// places out of every index (`placedb_quarantined_places` counts them) and serve the
    /// rest; DeletePlaces of such an id removes the record. Without it start-up refuses,
    /// naming the first bad key.
    #[arg(long, env = "PLACEDB_QUARANTINE_CORRUPT")]
    pub quarantine_corrupt: bool,
    /// PEM certificate chain for TLS on both listeners (with --tls-key). Clients then
    /// connect with https:// and trust this certificate or its CA.
    #[arg(long, env = "PLACEDB_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key (PKCS#8, PKCS#1 or SEC1) of --tls-cert.
    #[arg(long, env = "PLACEDB_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificates: with it, every client must present a certificate signed by
    /// one of them (mutual TLS), on both listeners.
    #[arg(long, env = "PLACEDB_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Requests served at once, gRPC and REST together; health checks and /metrics do not
    /// count. Past it a request waits --queue-wait-ms for a turn, then is refused with
    /// RESOURCE_EXHAUSTED (HTTP 429, Retry-After: 1) [default: 64].
    #[arg(long, env = "PLACEDB_MAX_CONCURRENT_REQUESTS")]
    pub max_concurrent_requests: Option<usize>,
    /// How long a request may wait for a turn before the overload answer [default: 250].
    #[arg(long, env = "PLACEDB_QUEUE_WAIT_MS")]
    pub queue_wait_ms: Option<u64>,
    /// Open connections per listener; past it the listener stops accepting until one
    /// closes (keep it below the process's open-file limit) [default: 8192].
    #[arg(long, env = "PLACEDB_MAX_CONNECTIONS")]
    pub max_connections: Option<usize>,
    /// Largest snapshot file `ImportMap` or `POST /v1/maps/{map}/snapshot` accepts, in
    /// bytes; past it RESOURCE_EXHAUSTED [default: no limit but the spool's free space].
    #[arg(long, env = "PLACEDB_MAX_SNAPSHOT_BYTES")]
    pub max_snapshot_bytes: Option<u64>,
    /// Seconds a new connection has to send its first bytes (TLS handshake included), and
    /// an HTTP/1 request its whole head; slower ones are closed [default: 10].
    #[arg(long, env = "PLACEDB_REQUEST_HEAD_TIMEOUT_S")]
    pub request_head_timeout_s: Option<f64>,
    /// Directory of the ONNX models that map encoders name (`Encoder.model` is a file
    /// inside it) [default: <data-dir>/models]. ONNX Runtime itself is loaded from
    /// ORT_DYLIB_PATH or libonnxruntime.so beside the binary (scripts/install-onnxruntime).
    #[arg(long, env = "PLACEDB_MODEL_DIR")]
    pub model_dir: Option<PathBuf>,
    /// Threads that decode and encode images, a pool apart from the query threads
    /// [default: CPU count].
    #[arg(long, env = "PLACEDB_ENCODE_THREADS")]
    pub encode_threads: Option<usize>,
    /// ONNX Runtime threads inside one model run (raise for lower latency per image,
    /// keep 1 for throughput) [default: 1].
    #[arg(long, env = "PLACEDB_ENCODE_INTRA_THREADS")]
    pub encode_intra_threads: Option<usize>,
    /// Images queued or being encoded at once; a request past it gets RESOURCE_EXHAUSTED
    /// / 429 at once, so image bursts cannot hold descriptor queries up [default: 16].
    #[arg(long, env = "PLACEDB_ENCODE_QUEUE")]
    pub encode_queue: Option<usize>,
    /// Keep local features (~98 % of a place's bytes) in an S3-compatible bucket,
    /// `s3://BUCKET/PREFIX`, and only the catalog in --store (docs/scale.md). Credentials
    /// and region from the standard AWS_* variables (AWS_ACCESS_KEY_ID,
    /// AWS_SECRET_ACCESS_KEY, AWS_SESSION_TOKEN, AWS_REGION) [default: off].
    #[arg(long, env = "PLACEDB_OBJECTS")]
    pub objects: Option<String>,
    /// Endpoint of an S3-compatible server (MinIO, Ceph, R2, moto), e.g.
    /// http://127.0.0.1:9000 [default: AWS S3 of AWS_REGION].
    #[arg(long, env = "PLACEDB_OBJECTS_ENDPOINT")]
    pub objects_endpoint: Option<String>,
    /// Bytes of fetched local features this node keeps in memory for re-ranking, least
    /// recently used out first. Size it to the places your queries revisit (~185 KB each
    /// for 300 × 128 vision + 200 × 32 LiDAR); a rising placedb_feature_cache_misses_total
    /// says it is too small [default: 536870912 (512 MiB)].
    #[arg(long, env = "PLACEDB_FEATURE_CACHE_BYTES")]
    pub feature_cache_bytes: Option<u64>,
    /// Seconds an unreferenced segment (a batch that never committed, deleted places)
    /// stays in the bucket before housekeeping deletes it; a batch must commit within
    /// half of it. Keep it well above clock skew between nodes and the bucket [default: 3600].
    #[arg(long, env = "PLACEDB_OBJECTS_GRACE_S")]
    pub objects_grace_s: Option<f64>,
}

/// `--objects` and its companions over `[objects]` of the file.
fn objects(over: &Overrides, f: FileObjects) -> Result<Option<crate::store::objects::ObjectsConfig>, ConfigError> {
    let Some(url) = over.objects.clone().or(f.url).filter(|u| !u.is_empty()) else {
        return Ok(None);
    };
    crate::store::objects::parse_url(&url).map_err(ConfigError::Invalid)?;
    let grace_s = over.objects_grace_s.or(f.grace_s).unwrap_or(3600.0);
    if !(grace_s.is_finite() && grace_s >= 0.0) {
        return Err(ConfigError::Invalid("objects grace_s must be a number of seconds ≥ 0".into()));
    }
    Ok(Some(crate::store::objects::ObjectsConfig {
        url,
        endpoint: over.objects_endpoint.clone().or(f.endpoint).filter(|e| !e.is_empty()),
        cache_bytes: over.feature_cache_bytes.or(f.feature_cache_bytes).unwrap_or(512 << 20),
        grace: std::time::Duration::from_secs_f64(grace_s),
    }))
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config file {path}: {source}")]
    Parse { path: PathBuf, source: toml::de::Error },
    #[error("{0}")]
    Invalid(String),
}

impl Config {
    /// Defaults ← file (if any) ← overrides.
    pub fn load(file: Option<&Path>, over: &Overrides) -> Result<Config, ConfigError> {
        let fc = match file {
            Some(path) => {
                let text =
                    std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
                toml::from_str::<FileConfig>(&text)
                    .map_err(|source| ConfigError::Parse { path: path.into(), source })?
            }
            None => FileConfig::default(),
        };
        let d = Config::default();
        let fl = fc.limits.unwrap_or_default();
        let dl = Limits::default();
        let c = Config {
            data_dir: over.data_dir.clone().or(fc.data_dir).unwrap_or(d.data_dir),
            grpc_addr: over.grpc_addr.or(fc.grpc_addr).unwrap_or(d.grpc_addr),
            http_addr: over.http_addr.or(fc.http_addr).unwrap_or(d.http_addr),
            max_request_bytes: over.max_request_bytes.or(fc.max_request_bytes).unwrap_or(d.max_request_bytes),
            query_threads: over.query_threads.or(fc.query_threads).unwrap_or(d.query_threads),
            store: match over.store.clone().or(fc.store) {
                Some(s) => s.parse().map_err(ConfigError::Invalid)?,
                None => d.store,
            },
            store_cache_mb: over.store_cache_mb.or(fc.store_cache_mb).unwrap_or(d.store_cache_mb),
            retain_events: over.retain_events.or(fc.retain_events).unwrap_or(d.retain_events),
            retain_days: over.retain_days.or(fc.retain_days).unwrap_or(d.retain_days),
            exclude_recent_s: over.exclude_recent_s.or(fc.exclude_recent_s).unwrap_or(d.exclude_recent_s),
            query_timeout_s: over.query_timeout_s.or(fc.query_timeout_s).unwrap_or(d.query_timeout_s),
            max_watch_streams: over.max_watch_streams.or(fc.max_watch_streams).unwrap_or(d.max_watch_streams),
            admin_token: over
                .admin_token
                .clone()
                .or(fc.auth.and_then(|a| a.admin_token))
                .filter(|t| !t.expose().is_empty()),
            allow_unauthenticated: over.allow_unauthenticated || fc.allow_unauthenticated.unwrap_or(false),
            quarantine_corrupt: over.quarantine_corrupt || fc.quarantine_corrupt.unwrap_or(false),
            tls: tls_files(over, fc.tls.unwrap_or_default())?,
            max_concurrent_requests: over
                .max_concurrent_requests
                .or(fc.max_concurrent_requests)
                .unwrap_or(d.max_concurrent_requests),
            queue_wait_ms: over.queue_wait_ms.or(fc.queue_wait_ms).unwrap_or(d.queue_wait_ms),
            max_connections: over.max_connections.or(fc.max_connections).unwrap_or(d.max_connections),
            max_snapshot_bytes: over.max_snapshot_bytes.or(fc.max_snapshot_bytes).or(d.max_snapshot_bytes),
            request_head_timeout_s: over
                .request_head_timeout_s
                .or(fc.request_head_timeout_s)
                .unwrap_or(d.request_head_timeout_s),
            model_dir: over.model_dir.clone().or(fc.model_dir),
            encode_threads: over.encode_threads.or(fc.encode_threads).unwrap_or(d.encode_threads),
            encode_intra_threads: over
                .encode_intra_threads
                .or(fc.encode_intra_threads)
                .unwrap_or(d.encode_intra_threads),
            encode_queue: over.encode_queue.or(fc.encode_queue).unwrap_or(d.encode_queue),
            objects: objects(over, fc.objects.unwrap_or_default())?,
            limits: Limits {
                max_dim: fl.max_dim.unwrap_or(dl.max_dim),
                max_k: fl.max_k.unwrap_or(dl.max_k),
                max_candidates: fl.max_candidates.unwrap_or(dl.max_candidates),
                max_local_rows: fl.max_local_rows.unwrap_or(dl.max_local_rows),
                max_rerank_rows: fl.max_rerank_rows.unwrap_or(dl.max_rerank_rows),
                max_filter_values: fl.max_filter_values.unwrap_or(dl.max_filter_values),
                max_batch_places: fl.max_batch_places.unwrap_or(dl.max_batch_places).max(1),
                max_delete_ids: fl.max_delete_ids.unwrap_or(dl.max_delete_ids).max(1),
                max_cloud_points: fl.max_cloud_points.unwrap_or(dl.max_cloud_points),
                ..dl
            },
        };
        if c.max_request_bytes < 1024 {
            return Err(ConfigError::Invalid(format!(
                "max_request_bytes is {}; it must be at least 1024",
                c.max_request_bytes
            )));
        }
        if !(c.query_timeout_s.is_finite() && c.query_timeout_s > 0.0) {
            return Err(ConfigError::Invalid("query_timeout_s must be a number of seconds > 0".into()));
        }
        if !(c.exclude_recent_s.is_finite() && c.exclude_recent_s >= 0.0) {
            return Err(ConfigError::Invalid("exclude_recent_s must be a number of seconds ≥ 0".into()));
        }
        let exposed = [c.grpc_addr, c.http_addr].into_iter().find(|a| !a.ip().is_loopback());
        if let (None, Some(addr), false) = (&c.admin_token, exposed, c.allow_unauthenticated) {
            return Err(ConfigError::Invalid(format!(
                "{addr} is not a loopback address and auth is off, so every map would be open to anyone who can reach it: set an admin token (PLACEDB_ADMIN_TOKEN, or auth.admin_token in the config file; README \"Access\"), or pass --allow-unauthenticated (PLACEDB_ALLOW_UNAUTHENTICATED=true) if that is really meant"
            )));
        }
        if c.admin_token.as_ref().is_some_and(|t| t.expose().len() < 16) {
            return Err(ConfigError::Invalid("auth.admin_token must be at least 16 characters".into()));
        }
        if !(c.retain_days.is_finite() && c.retain_days >= 0.0) {
            return Err(ConfigError::Invalid("retain_days must be a number of days ≥ 0".into()));
        }
        if c.max_watch_streams == 0 || c.max_watch_streams > tokio::sync::Semaphore::MAX_PERMITS {
            return Err(ConfigError::Invalid("max_watch_streams must be at least 1".into()));
        }
        if c.max_concurrent_requests == 0 || c.max_concurrent_requests > tokio::sync::Semaphore::MAX_PERMITS {
            return Err(ConfigError::Invalid("max_concurrent_requests must be at least 1".into()));
        }
        if c.max_connections == 0 || c.max_connections > tokio::sync::Semaphore::MAX_PERMITS {
            return Err(ConfigError::Invalid("max_connections must be at least 1".into()));
        }
        if !(c.request_head_timeout_s.is_finite() && c.request_head_timeout_s > 0.0) {
            return Err(ConfigError::Invalid("request_head_timeout_s must be a number of seconds > 0".into()));
        }
        if c.encode_threads == 0 || c.encode_intra_threads == 0 || c.encode_queue == 0 {
            return Err(ConfigError::Invalid(
                "encode_threads, encode_intra_threads and encode_queue must be at least 1".into(),
            ));
        }
        if c.query_threads == 0 {
            return Err(ConfigError::Invalid("query_threads must be at least 1".into()));
        }
        Ok(c)
    }
}

/// The TLS files from flags over the file's `[tls]`: a certificate and its key together or
/// neither, and a client CA only with them.
fn tls_files(over: &Overrides, file: FileTls) -> Result<Option<TlsFiles>, ConfigError> {
    let cert = over.tls_cert.clone().or(file.cert);
    let key = over.tls_key.clone().or(file.key);
    let client_ca = over.tls_client_ca.clone().or(file.client_ca);
    match (cert, key) {
        (Some(cert), Some(key)) => Ok(Some(TlsFiles { cert, key, client_ca })),
        (None, None) if client_ca.is_none() => Ok(None),
        (None, None) => Err(ConfigError::Invalid(
            "tls client_ca (--tls-client-ca) needs the server's own certificate too: set --tls-cert and --tls-key"
                .into(),
        )),
        (Some(_), None) => Err(ConfigError::Invalid(
            "--tls-cert (tls.cert) is set but --tls-key (tls.key) is not: TLS needs both".into(),
        )),
        (None, Some(_)) => Err(ConfigError::Invalid(
            "--tls-key (tls.key) is set but --tls-cert (tls.cert) is not: TLS needs both".into(),
        )),
    }
}

#[cfg(test)]
mod tests;
