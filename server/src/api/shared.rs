//! What both faces share: the engine, auth and admission, metrics, and the one way a
//! request runs an engine call off the async workers (`Shared::call`).

use super::error::{ApiError, Code};
use crate::auth::{self, Identity};
use crate::engine::{self, Engine};
use crate::metrics::Metrics;
use std::sync::Arc;
use std::time::Instant;

/// What both adapters share.
#[derive(Clone)]
pub struct Shared {
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    /// SHA-256 of the admin token; `None` means auth is off.
    pub admin_hash: Option<[u8; 32]>,
    /// Turns `true` once shutdown has started: open streams then end with UNAVAILABLE
    /// (tonic's graceful shutdown waits for every open stream).
    pub shutdown: tokio::sync::watch::Receiver<bool>,
    /// One permit per open `Watch` stream (`max_watch_streams`).
    pub watch_streams: Arc<tokio::sync::Semaphore>,
    pub max_watch_streams: usize,
    /// The bound on requests served at once (`max_concurrent_requests`).
    pub gate: super::admission::Gate,
    /// One permit per open `Localize` stream (`max_watch_streams` of them too).
    pub localize_streams: Arc<tokio::sync::Semaphore>,
    /// One permit per export in progress ([`MAX_EXPORTS`]), gRPC and REST together.
    pub export_streams: Arc<tokio::sync::Semaphore>,
}

/// Exports running at once: each reads a whole map from the store.
pub const MAX_EXPORTS: usize = 4;

/// HTTP/2 streams one gRPC connection may have open at once.
pub const MAX_STREAMS_PER_CONNECTION: u32 = 1024;

impl Shared {
    /// A stream slot from `slots`, or RESOURCE_EXHAUSTED naming the limit.
    pub fn stream_slot(
        slots: &Arc<tokio::sync::Semaphore>,
        what: &str,
        limit: &str,
        n: usize,
    ) -> Result<tokio::sync::OwnedSemaphorePermit, ApiError> {
        slots.clone().try_acquire_owned().map_err(|_| {
            ApiError::new(
                Code::ResourceExhausted,
                format!("{limit}: {n} {what} are open, the most this server allows; close one or retry later"),
            )
        })
    }
}

/// What authenticated a stream, kept so that every later step can check that it still
/// stands: a robot revoked (or revoked and registered again, or its map deleted and
/// created again) while its stream is open loses the stream too.
#[derive(Clone, Debug)]
pub struct StreamAuth {
    pub who: Identity,
    /// For a robot: the stored hash its token matched when the stream opened.
    pub secret_hash: Option<[u8; 32]>,
}

impl StreamAuth {
    /// `Ok` while the robot is still registered on its map with the same token hash
    /// (always for the admin and with auth off). Blocking: one store read.
    pub fn recheck(&self, e: &Engine) -> Result<(), ApiError> {
        let (Identity::Robot { map, robot_id }, Some(hash)) = (&self.who, &self.secret_hash) else {
            return Ok(());
        };
        let revoked = |why: String| {
            ApiError::new(
                Code::Unauthenticated,
                format!("token revoked: {why}; this stream ends (reconnect with a valid token)"),
            )
        };
        match e.robot_secret_hash(map, robot_id) {
            Ok(Some(now)) if auth::constant_time_eq(&now, hash) => Ok(()),
            Ok(Some(_)) => Err(revoked(format!(
                "robot {robot_id:?} was revoked and registered again on map {map:?} with a new token"
            ))),
            Ok(None) => Err(revoked(format!("robot {robot_id:?} is no longer registered on map {map:?}"))),
            Err(engine::Error::NoMap { .. }) => Err(revoked(format!("map {map:?} was deleted"))),
            Err(e) => Err(e.into()),
        }
    }
}

impl Shared {
    /// Runs `f` on the blocking pool and records the outcome under `surface`/`method`.
    pub async fn call<T, F>(&self, surface: &'static str, method: &str, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&Engine) -> Result<T, ApiError> + Send + 'static,
    {
        let started = Instant::now();
        let engine = self.engine.clone();
        let result = match tokio::task::spawn_blocking(move || f(&engine)).await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, method, "request handler panicked");
                Err(ApiError::new(Code::Internal, "the request failed inside the server; see its log"))
            }
        };
        let code = result.as_ref().map_or_else(|e| e.code, |_| Code::Ok);
        self.metrics.observe(surface, method, code.name(), started.elapsed());
        result
    }

    /// Resolves once shutdown has started (at once if it already has).
    pub async fn shutting_down(&self) {
        let mut rx = self.shutdown.clone();
        // An error means the sender is gone, which only happens as the server stops.
        let _ = rx.wait_for(|stopping| *stopping).await;
    }

    /// Who holds this `authorization` header value. Robot tokens are checked against the
    /// stored hash of their secret (a store read, so it runs on the blocking pool).
    pub async fn identify(&self, header: Option<&str>) -> Result<Identity, ApiError> {
        Ok(self.authenticate(header).await?.who)
    }

    /// [`Shared::identify`], keeping the robot's stored hash for later re-checks.
    pub async fn authenticate(&self, header: Option<&str>) -> Result<StreamAuth, ApiError> {
        let Some(admin) = self.admin_hash else { return Ok(StreamAuth { who: Identity::Open, secret_hash: None }) };
        let token = auth::bearer(header)?;
        if auth::constant_time_eq(&auth::hash(token.as_bytes()), &admin) {
            return Ok(StreamAuth { who: Identity::Admin, secret_hash: None });
        }
        let bad = || ApiError::new(Code::Unauthenticated, "unknown or revoked token");
        let (map, robot_id, secret) = auth::parse_robot_token(token).ok_or_else(bad)?;
        let engine = self.engine.clone();
        let (m, r) = (map.clone(), robot_id.clone());
        let stored = tokio::task::spawn_blocking(move || engine.robot_secret_hash(&m, &r))
            .await
            .map_err(|_| ApiError::new(Code::Internal, "token check failed"))?;
        match stored {
            Ok(Some(h)) if auth::constant_time_eq(&auth::hash(&secret), &h) => {
                Ok(StreamAuth { who: Identity::Robot { map, robot_id }, secret_hash: Some(h) })
            }
            Ok(_) | Err(engine::Error::NoMap { .. }) => Err(bad()),
            Err(e) => Err(e.into()),
        }
    }

    /// Gauges appended to `/metrics`.
    pub fn render_metrics(&self) -> String {
        let mem = self.engine.memory_summary();
        let (images, encode_s) = self.engine.encoder_stats();
        let (clouds, cloud_s) = self.engine.cloud_stats();
        let rebuilds = self.engine.graph_rebuilds();
        let plans: Vec<(String, f64)> = self
            .engine
            .plan_counts()
            .into_iter()
            .map(|(name, n)| (format!("placedb_query_plan_{name}"), n as f64))
            .collect();
        let mut gauges: Vec<(&str, &str, f64)> = plans
            .iter()
            .map(|(name, n)| (name.as_str(), "Queries answered by this plan (QueryResponse.plan) since start.", *n))
            .collect();
        gauges.extend_from_slice(&[
            ("placedb_places", "Places held across all maps.", mem.places as f64),
            ("placedb_vector_bytes", "Bytes of global descriptors held in memory.", mem.vector_bytes as f64),
            (
                "placedb_quarantined_places",
                "Place records set aside at start-up because they did not decode (--quarantine-corrupt).",
                mem.quarantined as f64,
            ),
            ("placedb_images_encoded", "Images run through map encoders since start.", images as f64),
            ("placedb_image_encode_seconds", "Seconds spent decoding and encoding those images, summed.", encode_s),
            ("placedb_clouds_encoded", "LiDAR clouds run through map LiDAR encoders since start.", clouds as f64),
            ("placedb_cloud_encode_seconds", "Seconds spent encoding those clouds (Scan Context, FPFH), summed.", cloud_s),
            ("placedb_process_resident_bytes", "Resident memory of the server process.", resident_bytes()),
            ("placedb_requests_in_flight", "Requests being served now (max_concurrent_requests; a Localize keyframe counts while it runs).", self.gate.in_flight() as f64),
            ("placedb_watch_streams_open", "Watch and event streams open (max_watch_streams).", (self.max_watch_streams - self.watch_streams.available_permits()) as f64),
            ("placedb_localize_streams_open", "Localize streams open (max_watch_streams).", (self.max_watch_streams - self.localize_streams.available_permits()) as f64),
            (
                "placedb_graph_rebuilds_running",
                "HNSW indices being rebuilt from their live rows (dead rows past 25 %).",
                (rebuilds.0 - rebuilds.1) as f64,
            ),
            ("placedb_graph_rebuilds_total", "HNSW rebuilds from live rows finished since start.", rebuilds.1 as f64),
            ("placedb_exports_running", "Snapshot exports in progress, gRPC and REST.", (MAX_EXPORTS - self.export_streams.available_permits()) as f64),
            (
                "placedb_requests_refused_overload",
                "Requests refused with RESOURCE_EXHAUSTED / 429 because max_concurrent_requests were in flight, since start.",
                self.gate.refused() as f64,
            ),
        ]);
        let objects = self.engine.object_stats();
        if let Some(o) = &objects {
            gauges.extend_from_slice(&[
                (
                    "placedb_objects_put_bytes_total",
                    "Bytes of local features put to object storage since start (--objects).",
                    o.put_bytes as f64,
                ),
                (
                    "placedb_objects_get_bytes_total",
                    "Bytes of local features fetched from object storage since start.",
                    o.got_bytes as f64,
                ),
                (
                    "placedb_feature_cache_bytes",
                    "Bytes of fetched local features held in the node-local cache (--feature-cache-bytes).",
                    o.cache_bytes as f64,
                ),
                (
                    "placedb_feature_cache_hits_total",
                    "Candidates whose local features the cache held, since start.",
                    o.cache_hits as f64,
                ),
                (
                    "placedb_feature_cache_misses_total",
                    "Candidates whose local features were fetched from the bucket, since start.",
                    o.cache_misses as f64,
                ),
            ]);
        }
        let mut text = self.metrics.render(&gauges);
        budget_metrics(&self.engine, &mut text);
        text
    }
}

/// Bytes per robot on Localize streams, and each budget's requests and verifications.
fn budget_metrics(e: &Engine, out: &mut String) {
    use std::fmt::Write;
    // Label values are escaped as the exposition format wants (robot ids are free text).
    let esc = |v: &str| v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n");
    let rows = e.all_robot_bytes();
    out.push_str("# HELP placedb_robot_bytes_received_total Bytes a robot sent on Localize streams, by part (global descriptors, local features, other).\n");
    out.push_str("# TYPE placedb_robot_bytes_received_total counter\n");
    for (map, robot, b) in &rows {
        let (m, r) = (esc(map), esc(robot));
        for (part, n) in [("global", b.received_global), ("local", b.received_local), ("other", b.received_other)] {
            let _ =
                writeln!(out, "placedb_robot_bytes_received_total{{map=\"{m}\",robot=\"{r}\",part=\"{part}\"}} {n}");
        }
    }
    out.push_str("# HELP placedb_robot_bytes_sent_total Bytes of Localize answers and pushes sent to a robot.\n");
    out.push_str("# TYPE placedb_robot_bytes_sent_total counter\n");
    for (map, robot, b) in &rows {
        let _ =
            writeln!(out, "placedb_robot_bytes_sent_total{{map=\"{}\",robot=\"{}\"}} {}", esc(map), esc(robot), b.sent);
    }
    let counts = e.budget_counts();
    for (name, help, pick) in [
        (
            "placedb_budget_verified_total",
            "Candidate pairs the bandwidth budget verified.",
            (|c: &engine::budget::BudgetCounts| c.verified) as fn(&engine::budget::BudgetCounts) -> u64,
        ),
        ("placedb_budget_succeeded_total", "Of those, verified as the same place.", |c| c.succeeded),
        ("placedb_locals_requests_total", "Requests for deferred local features sent to robots.", |c| c.asked),
        (
            "placedb_locals_requests_dropped_total",
            "Requests for local features not answered in time (3 periods, at least 5 s), dropped with their pairs.",
            |c| c.dropped,
        ),
    ] {
        let _ = writeln!(out, "# HELP {name} {help}\n# TYPE {name} counter");
        for (map, c) in &counts {
            let _ = writeln!(out, "{name}{{map=\"{}\"}} {}", esc(map), pick(c));
        }
    }
}

/// Resident set size from /proc (Linux); 0 where unavailable.
fn resident_bytes() -> f64 {
    let pages = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()));
    pages.map_or(0.0, |p| p * 4096.0)
}

/// A query's stop conditions as the adapters see them: the client's deadline, and a flag
/// that this guard sets when it is dropped — which happens when the transport drops the
/// handler of a client that went away, so its re-ranking stops instead of running on.
pub struct CancelOnDrop(std::sync::Arc<std::sync::atomic::AtomicBool>);

impl CancelOnDrop {
    pub fn stop(deadline: Option<std::time::Instant>) -> (engine::Stop, CancelOnDrop) {
        let flag = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        (engine::Stop { deadline, cancelled: Some(flag.clone()) }, CancelOnDrop(flag))
    }
}

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, std::sync::atomic::Ordering::Relaxed);
    }
}
