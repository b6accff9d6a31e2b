//! Harness for the end-to-end tests: starts the real `placedb` binary on 127.0.0.1 with
//! port 0 and a temporary data directory, reads the bound addresses from its stdout, and
//! offers the real client plus a minimal HTTP/1.1 client for the REST routes.

pub mod history;
pub mod loop_world;
pub mod pg;
pub mod revisit;
pub mod s3;
pub mod torture;

use placedb_client::{pb, Client};
use rand::{rngs::StdRng, Rng};
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;
use tokio::io::{AsyncBufReadExt, AsyncReadExt, AsyncWriteExt, BufReader};
use tokio::process::{Child, Command};

/// The server binary: `$PLACEDB_BIN`, else `placedb` in the target directory of the
/// running test (cargo builds it because `placedb-server` has integration tests).
pub fn binary() -> PathBuf {
    if let Some(p) = std::env::var_os("PLACEDB_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("test executable path");
    let dir = exe.parent().and_then(Path::parent).expect("target/<profile>/deps");
    let bin = dir.join(format!("placedb{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} is missing: run `cargo build -p placedb-server` (or set PLACEDB_BIN)", bin.display());
    bin
}

/// The `placedb-cli` binary: `$PLACEDB_CLI`, else beside [`binary`] (a whole-workspace
/// `cargo test` builds it: the CLI crate has integration tests).
pub fn cli_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("PLACEDB_CLI") {
        return PathBuf::from(p);
    }
    let bin = binary().with_file_name(format!("placedb-cli{}", std::env::consts::EXE_SUFFIX));
    assert!(bin.exists(), "{} is missing: run `cargo build -p placedb-cli` (or set PLACEDB_CLI)", bin.display());
    bin
}

pub struct Server {
    child: Child,
    pub grpc: String,
    pub http: String,
    pub data_dir: PathBuf,
    /// Holds the temp dir alive for servers that own it.
    _tmp: Option<tempfile::TempDir>,
}

impl Server {
    /// A fresh server on a new temporary data directory.
    pub async fn start() -> Server {
        Server::start_with(&[]).await
    }

    pub async fn start_with(args: &[&str]) -> Server {
        let tmp = tempfile::tempdir().expect("temp dir");
        let mut s = Server::start_in(&tmp.path().join("data"), args).await;
        s._tmp = Some(tmp);
        s
    }

    /// A server on `data_dir` (which may hold a previous run's data).
    pub async fn start_in(data_dir: &Path, args: &[&str]) -> Server {
        Server::start_in_env(data_dir, args, &[]).await
    }

    /// `start_in` with extra environment variables for the server process.
    pub async fn start_in_env(data_dir: &Path, args: &[&str], env: &[(&str, &str)]) -> Server {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(data_dir.with_extension("log"))
            .expect("server log file");
        let mut child = Command::new(binary())
            .arg("serve")
            .arg("--data-dir")
            .arg(data_dir)
            .args(["--grpc-addr", "127.0.0.1:0", "--http-addr", "127.0.0.1:0"])
            .args(args)
            .env_remove("PLACEDB_CONFIG")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .stderr(log)
            .kill_on_drop(true)
            .spawn()
            .expect("start placedb");
        let stdout = child.stdout.take().expect("piped stdout");
        let mut lines = BufReader::new(stdout).lines();
        let (mut grpc, mut http) = (None, None);
        let read = async {
            while grpc.is_none() || http.is_none() {
                let Some(line) = lines.next_line().await.expect("read server stdout") else {
                    panic!("placedb exited before listening; see {}", data_dir.with_extension("log").display())
                };
                if let Some(a) = line.strip_prefix("grpc listening on ") {
                    grpc = Some(a.to_string());
                } else if let Some(a) = line.strip_prefix("http listening on ") {
                    http = Some(a.to_string());
                }
            }
        };
        // A bound on a hung start, not a timing assertion.
        tokio::time::timeout(Duration::from_secs(60), read).await.expect("placedb did not start within 60 s");
        // Keep draining stdout so the server never blocks on a full pipe.
        tokio::spawn(async move { while let Ok(Some(_)) = lines.next_line().await {} });
        Server { child, grpc: grpc.unwrap(), http: http.unwrap(), data_dir: data_dir.to_path_buf(), _tmp: None }
    }

    pub async fn client(&self) -> Client {
        Client::connect(&self.grpc).await.expect("connect to placedb")
    }

    /// A plain gRPC channel to the server, for services the client does not wrap
    /// (health, reflection).
    pub async fn channel(&self) -> tonic::transport::Channel {
        tonic::transport::Endpoint::from_shared(format!("http://{}", self.grpc))
            .expect("gRPC address")
            .connect()
            .await
            .expect("connect to placedb")
    }

    /// Registers `robot` on `map` through the REST face (as `admin`); returns its token.
    pub async fn register_robot(&self, admin: &str, map: &str, robot: &str) -> String {
        let body = serde_json::json!({ "robot_id": robot }).to_string();
        let (status, v) = self.http_as(admin, "POST", &format!("/v1/maps/{map}/robots"), Some(&body)).await;
        assert_eq!(status, 201, "register {robot} on {map}: {v}");
        v["token"].as_str().expect("token in the answer").to_string()
    }

    /// The server's process id (for SIGSTOP / SIGCONT).
    pub fn pid(&self) -> u32 {
        self.child.id().expect("running server has a pid")
    }

    /// Sends a signal (`-STOP`, `-CONT`, …) to the server process.
    pub fn signal(&self, sig: &str) {
        let ok = std::process::Command::new("kill").arg(sig).arg(self.pid().to_string()).status().expect("run kill");
        assert!(ok.success(), "kill {sig}");
    }

    /// `kill -9`: no chance to flush or clean up.
    pub async fn kill9(mut self) {
        self.child.kill().await.expect("SIGKILL placedb");
    }

    /// SIGTERM, then the exit code once it has stopped.
    pub async fn terminate(mut self) -> Option<i32> {
        let pid = self.child.id().expect("running server has a pid");
        let ok = std::process::Command::new("kill").arg("-TERM").arg(pid.to_string()).status().expect("run kill");
        assert!(ok.success());
        let status = tokio::time::timeout(Duration::from_secs(60), self.child.wait())
            .await
            .expect("placedb did not stop within 60 s of SIGTERM")
            .expect("wait for placedb");
        status.code()
    }

    /// One HTTP request to the REST face: (status, body).
    pub async fn http(&self, method: &str, path: &str, body: Option<&str>) -> (u16, String) {
        http_request(&self.http, method, path, body.map(str::as_bytes), None).await
    }

    /// Like [`Server::http_json`], with `authorization: Bearer <token>`.
    pub async fn http_as(&self, token: &str, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
        let (status, text) = http_request(&self.http, method, path, body.map(str::as_bytes), Some(token)).await;
        (status, serde_json::from_str(&text).unwrap_or_else(|e| panic!("{method} {path}: not JSON ({e}): {text}")))
    }

    /// Like [`Server::http`], parsing the body as JSON.
    pub async fn http_json(&self, method: &str, path: &str, body: Option<&str>) -> (u16, serde_json::Value) {
        let (status, text) = self.http(method, path, body).await;
        let v =
            serde_json::from_str(&text).unwrap_or_else(|e| panic!("{method} {path}: body is not JSON ({e}): {text}"));
        (status, v)
    }
}

/// A minimal HTTP/1.1 client (one request per connection), enough for the admin API.
pub async fn http_request(
    addr: &str,
    method: &str,
    path: &str,
    body: Option<&[u8]>,
    token: Option<&str>,
) -> (u16, String) {
    let mut s = tokio::net::TcpStream::connect(addr).await.expect("connect http");
    let body = body.unwrap_or(b"");
    let auth = token.map(|t| format!("Authorization: Bearer {t}\r\n")).unwrap_or_default();
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n{auth}Content-Type: application/json\r\nContent-Length: {}\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).await.expect("send head");
    // A server may answer (413) before reading all of a large body; a failed write then is fine.
    let _ = s.write_all(body).await;
    let mut raw = Vec::new();
    let _ = s.read_to_end(&mut raw).await;
    let text = String::from_utf8_lossy(&raw).into_owned();
    let (head, rest) = text.split_once("\r\n\r\n").unwrap_or_else(|| panic!("malformed HTTP response: {text:?}"));
    let status: u16 = head.split_whitespace().nth(1).and_then(|c| c.parse().ok()).expect("status code");
    let body =
        if head.to_ascii_lowercase().contains("transfer-encoding: chunked") { dechunk(rest) } else { rest.to_string() };
    (status, body)
}

fn dechunk(mut s: &str) -> String {
    let mut out = String::new();
    while let Some((size, rest)) = s.split_once("\r\n") {
        let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
        if n == 0 {
            break;
        }
        out.push_str(&rest[..n]);
        s = &rest[n + 2..];
    }
    out
}

/// A schema used across tests: one channel plus vision and LiDAR local parts.
pub fn schema(dim: u32, metric: pb::Metric) -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![placedb_client::channel("g", dim, metric)],
        vision: Some(pb::LocalSchema {
            descriptor_dim: 8,
            keypoint_dim: 2,
            superfeature_dim: 4,
            superfeature_count: 3,
        }),
        lidar: Some(pb::LocalSchema { descriptor_dim: 4, keypoint_dim: 3, ..Default::default() }),
        defaults: None,
        encoders: Vec::new(),
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    }
}

/// One channel filled by the server's Scan Context encoder (`scan`), with FPFH features.
pub fn scan_context_schema() -> pb::MapSchema {
    pb::MapSchema {
        channels: vec![pb::DescriptorChannel {
            encoder: "sc".into(),
            ..placedb_client::channel("scan", 0, pb::Metric::L2)
        }],
        lidar_encoders: vec![pb::LidarEncoder {
            name: "sc".into(),
            kind: pb::LidarEncoderKind::LidarScanContext as i32,
            local_features: true,
            ..Default::default()
        }],
        ..Default::default()
    }
}

pub fn random_vec(rng: &mut StdRng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

/// A random place that fits [`schema`]`(dim, _)`, stamped `stamp_ns` — at least 1, since
/// the server stamps an unstamped (0) place with its receive time.
pub fn random_place(rng: &mut StdRng, dim: usize, robot: &str, stamp_ns: i64) -> pb::Place {
    let stamp_ns = stamp_ns.max(1);
    let nv = rng.random_range(0..6usize);
    let nl = rng.random_range(0..4usize);
    pb::Place {
        robot_id: robot.to_string(),
        session_id: format!("{robot}-s1"),
        stamp_ns,
        pose: Some(pb::Pose {
            x: rng.random_range(-50.0..50.0),
            y: rng.random_range(-50.0..50.0),
            qw: 1.0,
            ..Default::default()
        }),
        global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, dim) })].into(),
        vision: Some(pb::LocalFeatures {
            keypoints: random_vec(rng, nv * 2),
            descriptors: random_vec(rng, nv * 8),
            scores: random_vec(rng, nv),
            superfeatures: random_vec(rng, 12),
        }),
        lidar: Some(pb::LocalFeatures {
            keypoints: random_vec(rng, nl * 3),
            descriptors: random_vec(rng, nl * 4),
            ..Default::default()
        }),
        labels: [("terrain".to_string(), "lava".to_string())].into(),
        ..Default::default()
    }
}

/// A place as the server returns it: what was sent plus the assigned id and seq, with
/// empty local parts normalised away.
pub fn as_stored(mut p: pb::Place, id: u64, seq: u64) -> pb::Place {
    p.id = id;
    p.seq = seq;
    let empty = |f: &Option<pb::LocalFeatures>| f.as_ref().is_none_or(|f| *f == pb::LocalFeatures::default());
    if empty(&p.vision) {
        p.vision = None;
    }
    if empty(&p.lidar) {
        p.lidar = None;
    }
    p
}
