//! What the fuzz targets share: a tiny container format for inputs made of several
//! parts (delimited, not length-prefixed), the maps and places every target starts from, a fresh engine over a
//! `MemStore` per input (so a crash replays from its input alone), and in-process calls
//! into the real gRPC service and REST router (tower `oneshot`, no sockets).

pub mod store;

use bytes::Bytes;
use http_body_util::{BodyExt, Full};
use placedb_proto::v1 as pb;
use placedb_server::api::{self, Shared};
use placedb_server::engine::{Engine, EngineConfig};
use placedb_server::model::{Channel, Limits, LocalSchema, MapSchema, Metric};
use placedb_server::store::{MemStore, Store};
use prost::Message;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use tower::ServiceExt;

/// The model types, as `store/records.rs` (included by path in [`store`]) expects them
/// at `crate::model`.
pub mod model {
    pub use placedb_server::model::*;
}

/// What separates the parts of an input.
pub const DELIMITER: &[u8] = b"\xfePDB";

/// Splits `data` into parts at each [`DELIMITER`]: a part is `tag u8 | body`. Without
/// lengths to keep right, libFuzzer's inserts and erases inside a part change only that
/// part. Easy for `seeds` to write too.
pub fn parts(data: &[u8]) -> Vec<(u8, &[u8])> {
    let mut out = Vec::new();
    let mut rest = data;
    while out.len() < 64 {
        let (part, next) = match rest.windows(DELIMITER.len()).position(|w| w == DELIMITER) {
            Some(i) => (&rest[..i], Some(&rest[i + DELIMITER.len()..])),
            None => (rest, None),
        };
        if let Some((&tag, body)) = part.split_first() {
            out.push((tag, body));
        }
        match next {
            Some(n) => rest = n,
            None => break,
        }
    }
    out
}

/// The inverse of [`parts`], for writing seeds.
pub fn join(parts: &[(u8, Vec<u8>)]) -> Vec<u8> {
    let mut out = Vec::new();
    for (i, (tag, body)) in parts.iter().enumerate() {
        if i > 0 {
            out.extend_from_slice(DELIMITER);
        }
        out.push(*tag);
        out.extend_from_slice(body);
    }
    out
}

/// A per-process scratch directory (tmpfs where there is one): redb files, spools.
pub fn scratch() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let base = if Path::new("/dev/shm").is_dir() { PathBuf::from("/dev/shm") } else { std::env::temp_dir() };
        let dir = base.join(format!("placedb-fuzz-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("scratch directory");
        dir
    })
}

/// The server's default limits: what the fuzzers check against.
pub fn limits() -> Limits {
    Limits::default()
}

pub fn engine_config() -> EngineConfig {
    EngineConfig {
        limits: limits(),
        query_threads: 1,
        spool_dir: Some(scratch().join("spool")),
        ..EngineConfig::default()
    }
}

/// An engine over `store` with the fuzzing configuration.
pub fn engine_over(store: Arc<dyn Store>) -> placedb_server::engine::Result<Engine> {
    Engine::open(store, engine_config())
}

/// Map `m`'s schema: three channels (one per metric), vision with keypoints and
/// Super-features, LiDAR with keypoints. `rich == false`: one L2 channel, no local parts.
pub fn schema(rich: bool) -> MapSchema {
    if !rich {
        return MapSchema {
            encoders: Vec::new(),
            channels: vec![Channel::new("g", 2, Metric::L2)],
            vision: LocalSchema::default(),
            lidar: LocalSchema::default(),
            defaults: Default::default(),
            lidar_encoders: Vec::new(),
            closures: None,
            budget: None,
        };
    }
    MapSchema {
        encoders: Vec::new(),
        channels: vec![
            Channel::new("g", 4, Metric::L2),
            Channel::new("c", 3, Metric::Cosine),
            Channel::new("ip", 2, Metric::InnerProduct),
        ],
        vision: LocalSchema { descriptor_dim: 8, keypoint_dim: 2, superfeature_dim: 4, superfeature_count: 3 },
        lidar: LocalSchema { descriptor_dim: 4, keypoint_dim: 3, superfeature_dim: 0, superfeature_count: 0 },
        defaults: Default::default(),
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    }
}

fn wave(seed: u64, n: usize) -> Vec<f32> {
    (0..n).map(|i| (((seed * 31 + i as u64 * 7) % 97) as f32 / 48.0) - 1.0 + 0.01).collect()
}

/// Ids of the places [`engine_with_map`] adds.
pub const SEEDED_IDS: [u64; 4] = [1, 2, 3, 4];

/// A valid place for [`schema`]`(rich)`.
pub fn seed_place(rich: bool, id: u64) -> pb::Place {
    let v = |name: &str, n| (name.to_string(), pb::Vector { values: wave(id + n as u64, n) });
    let mut p = pb::Place {
        id,
        robot_id: format!("r{}", id % 2),
        session_id: "s1".into(),
        stamp_ns: id as i64 * 1_000_000_000,
        pose: Some(pb::Pose { x: id as f64, y: 2.0, qw: 1.0, frame: "map".into(), ..Default::default() }),
        labels: [("terrain".to_string(), "lava".to_string())].into(),
        ..Default::default()
    };
    if rich {
        p.global_descriptors = [v("g", 4), v("c", 3), v("ip", 2)].into();
        let rows = 6;
        p.vision = Some(pb::LocalFeatures {
            keypoints: (0..rows * 2).map(|i| (i * 13 % 200) as f32).collect(),
            descriptors: wave(id, rows * 8),
            scores: wave(id + 1, rows),
            superfeatures: wave(id + 2, 12),
        });
        p.lidar = Some(pb::LocalFeatures {
            keypoints: wave(id + 3, 4 * 3),
            descriptors: wave(id + 4, 4 * 4),
            ..Default::default()
        });
    } else {
        p.global_descriptors = [v("g", 2)].into();
    }
    p
}

/// An engine on a `MemStore` with no maps: one per process and `slot`, emptied on every
/// call (starting an engine per input spent most of the time starting and stopping its
/// threads), so each input still meets the same state.
pub fn blank_engine(slot: usize) -> Arc<Engine> {
    static ENGINES: OnceLock<Vec<Arc<Engine>>> = OnceLock::new();
    let engines = ENGINES.get_or_init(|| {
        (0..3).map(|_| Arc::new(engine_over(Arc::new(MemStore::new())).expect("engine over a MemStore"))).collect()
    });
    let engine = engines[slot].clone();
    for info in engine.list_maps() {
        engine.delete_map(&info.name).expect("empty the engine");
    }
    engine
}

/// An engine holding only map `m` ([`schema`]`(rich)`), new, with the places [`SEEDED_IDS`].
pub fn engine_with_map(rich: bool) -> Arc<Engine> {
    let engine = blank_engine(rich as usize);
    engine.create_map("m", schema(rich)).expect("create map m");
    let places = SEEDED_IDS.iter().map(|&id| api::convert::place(seed_place(rich, id))).collect();
    engine.add_places("m", places).expect("seed places");
    engine
}

/// Runs `f` to completion on the process's runtime (one, so its blocking threads are
/// reused; what an input leaves running is ended by its shutdown signal).
pub fn block_on<F: std::future::Future>(f: F) -> F::Output {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| tokio::runtime::Builder::new_current_thread().enable_all().build().expect("tokio runtime"))
        .block_on(f)
}

/// What the adapters share, over `engine`, auth off; the sender starts a shutdown.
pub fn shared(engine: Arc<Engine>) -> (Shared, tokio::sync::watch::Sender<bool>) {
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    let shared = Shared {
        engine,
        metrics: Arc::new(placedb_server::metrics::Metrics::default()),
        admin_hash: None,
        shutdown: stop_rx,
        watch_streams: Arc::new(tokio::sync::Semaphore::new(4)),
        localize_streams: Arc::new(tokio::sync::Semaphore::new(4)),
        export_streams: Arc::new(tokio::sync::Semaphore::new(api::MAX_EXPORTS)),
        max_watch_streams: 4,
        gate: api::admission::Gate::new(64, std::time::Duration::from_millis(100)),
    };
    (shared, stop_tx)
}

/// The server's request limit (`max_request_bytes` default).
pub const MAX_REQUEST_BYTES: usize = 64 << 20;

/// One gRPC call's outcome, seen as a client would.
#[derive(Debug)]
pub struct GrpcReply {
    pub code: tonic::Code,
    pub message: String,
    /// Response messages, undecoded.
    pub messages: Vec<Bytes>,
}

fn grpc_frames(msgs: &[Vec<u8>]) -> Bytes {
    let mut body = Vec::new();
    for m in msgs {
        body.push(0);
        body.extend_from_slice(&(m.len() as u32).to_be_bytes());
        body.extend_from_slice(m);
    }
    body.into()
}

fn split_frames(mut b: &[u8]) -> Vec<Bytes> {
    let mut out = Vec::new();
    while b.len() >= 5 {
        let n = u32::from_be_bytes([b[1], b[2], b[3], b[4]]) as usize;
        if b.len() < 5 + n {
            break;
        }
        out.push(Bytes::copy_from_slice(&b[5..5 + n]));
        b = &b[5 + n..];
    }
    out
}

fn status_of(h: &http::HeaderMap) -> Option<(tonic::Code, String)> {
    let code = h.get("grpc-status")?.to_str().ok()?.parse::<i32>().ok()?;
    let msg = h.get("grpc-message").and_then(|v| v.to_str().ok()).map(|m| m.replace("%20", " ")).unwrap_or_default();
    Some((tonic::Code::from_i32(code), msg))
}

/// Calls `/placedb.v1.PlaceDb/{method}` on the real tonic service with `msgs` as the
/// request stream. For a server stream that stays open (Watch), `stop` is sent once the
/// response has started, which ends it with UNAVAILABLE.
pub async fn grpc(
    shared: &Shared,
    stop: &tokio::sync::watch::Sender<bool>,
    method: &str,
    msgs: &[Vec<u8>],
) -> GrpcReply {
    let svc = api::grpc::service(shared.clone(), MAX_REQUEST_BYTES);
    let req = http::Request::builder()
        .method("POST")
        .uri(format!("http://localhost/placedb.v1.PlaceDb/{method}"))
        .header("content-type", "application/grpc")
        .header("te", "trailers")
        .body(Full::new(grpc_frames(msgs)))
        .expect("gRPC request");
    let res = svc.oneshot(req).await.expect("the tonic service is infallible");
    if let Some((code, message)) = status_of(res.headers()) {
        return GrpcReply { code, message, messages: Vec::new() };
    }
    if method == "Watch" {
        let _ = stop.send(true);
    }
    let collected = res.into_body().collect().await.expect("response body");
    let (code, message) = collected
        .trailers()
        .and_then(status_of)
        .unwrap_or((tonic::Code::Unknown, "no grpc-status in the trailers".into()));
    let messages = split_frames(&collected.to_bytes());
    GrpcReply { code, message, messages }
}

/// [`grpc`] with one request message.
pub async fn grpc_unary(
    shared: &Shared,
    stop: &tokio::sync::watch::Sender<bool>,
    method: &str,
    msg: &impl Message,
) -> GrpcReply {
    grpc(shared, stop, method, &[msg.encode_to_vec()]).await
}

/// Codes no client input may cause: a server fault, or a handler that panicked.
pub fn is_server_fault(code: tonic::Code) -> bool {
    matches!(code, tonic::Code::Internal | tonic::Code::Unknown | tonic::Code::DataLoss)
}

/// One REST call on the real axum router: (status, body).
pub async fn rest(shared: &Shared, method: &str, uri: &str, body: Vec<u8>) -> Option<(http::StatusCode, Bytes)> {
    let router = api::http::router(shared.clone(), MAX_REQUEST_BYTES);
    let req = http::Request::builder()
        .method(method)
        .uri(uri)
        .header("content-type", "application/json")
        .body(Full::new(Bytes::from(body)))
        .ok()?;
    let res = router.oneshot(req).await.expect("the router is infallible");
    let status = res.status();
    let body = res.into_body().collect().await.expect("response body").to_bytes();
    Some((status, body))
}

/// A snapshot file from frame bodies, framed and checksummed the way the writer does:
/// `frames` are (kind, body).
pub fn snapshot_file(frames: &[(u8, &[u8])]) -> Vec<u8> {
    use placedb_server::engine::snapshot::format::{MAGIC, VERSION};
    use sha2::{Digest, Sha256};
    let mut out = Vec::new();
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    for (kind, body) in frames {
        out.push(*kind);
        out.extend_from_slice(&(body.len() as u32).to_le_bytes());
        out.extend_from_slice(body);
    }
    out.push(0xFF);
    let digest = Sha256::digest(&out);
    out.extend_from_slice(&digest);
    out
}
