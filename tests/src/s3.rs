//! A local S3 server for the object-storage tests: moto's (`python -m moto.server`) on a
//! free port of its own, from the venv `scripts/install-moto` makes
//! (`$PLACEDB_TEST_S3_PYTHON`, else `target/moto-venv/bin/python`), with one bucket, behind
//! a TCP proxy a test can cut and restore (an outage as the server sees it: connections
//! refused and dropped). Plain HTTP requests manage the bucket; moto checks no signature.

use crate::http_request;
use std::path::PathBuf;
use std::process::Stdio;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use tokio::net::{TcpListener, TcpStream};
use tokio::process::{Child, Command};

pub struct S3 {
    _moto: Child,
    /// moto itself.
    pub direct: String,
    /// The proxy in front of it: what placedb is given.
    pub proxy: String,
    pub bucket: String,
    up: Arc<AtomicBool>,
    /// Bumped on every cut: every open connection through the proxy is dropped.
    cuts: Arc<tokio::sync::watch::Sender<u64>>,
}

fn python() -> PathBuf {
    if let Some(p) = std::env::var_os("PLACEDB_TEST_S3_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/moto-venv/bin/python");
    assert!(
        venv.exists(),
        "no moto server: run scripts/install-moto (scripts/test does) or set PLACEDB_TEST_S3_PYTHON to a python with moto[server]"
    );
    venv
}

impl S3 {
    /// moto on a free port with the bucket `placedb-test`, and the proxy before it.
    pub async fn start() -> S3 {
        S3::start_env(&[]).await
    }

    /// A moto that checks credentials once the bucket exists: it knows no user, so every
    /// later request is refused with 403 (a bucket that refuses writes, as placedb sees it).
    pub async fn start_refusing() -> S3 {
        S3::start_env(&[("INITIAL_NO_AUTH_ACTION_COUNT", "1")]).await
    }

    async fn start_env(env: &[(&str, &str)]) -> S3 {
        // A free port: bound, read, released; moto binds it right after.
        let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
        let moto = Command::new(python())
            .args(["-m", "moto.server", "-H", "127.0.0.1", "-p", &port.to_string()])
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .kill_on_drop(true)
            .spawn()
            .expect("start moto.server");
        let direct = format!("127.0.0.1:{port}");
        // A bound on a hung start, not a timing: poll until it answers.
        let deadline = tokio::time::Instant::now() + Duration::from_secs(60);
        while TcpStream::connect(&direct).await.is_err() {
            assert!(tokio::time::Instant::now() < deadline, "moto did not listen on {direct} within 60 s");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
        let bucket = "placedb-test".to_string();
        let (code, body) = http_request(&direct, "PUT", &format!("/{bucket}"), None, None).await;
        assert_eq!(code, 200, "create bucket: {body}");
        let (up, cuts) = (Arc::new(AtomicBool::new(true)), Arc::new(tokio::sync::watch::Sender::new(0)));
        let proxy = spawn_proxy(direct.clone(), up.clone(), cuts.clone()).await;
        S3 { _moto: moto, direct, proxy, bucket, up, cuts }
    }

    /// The endpoint URL placedb gets (through the proxy).
    pub fn endpoint(&self) -> String {
        format!("http://{}", self.proxy)
    }

    /// `--objects` and `--objects-endpoint` for a prefix of the bucket.
    pub fn args(&self, prefix: &str) -> Vec<String> {
        vec!["--objects".into(), format!("s3://{}/{prefix}", self.bucket), "--objects-endpoint".into(), self.endpoint()]
    }

    /// The standard AWS variables moto accepts.
    pub fn env() -> [(&'static str, &'static str); 3] {
        [("AWS_ACCESS_KEY_ID", "testing"), ("AWS_SECRET_ACCESS_KEY", "testing"), ("AWS_REGION", "us-east-1")]
    }

    /// Cuts every connection through the proxy and refuses new ones until [`S3::restore`].
    pub fn cut(&self) {
        self.up.store(false, Ordering::SeqCst);
        self.cuts.send_modify(|n| *n += 1);
    }

    pub fn restore(&self) {
        self.up.store(true, Ordering::SeqCst);
    }

    /// Every object under `prefix` with its size (moto's ListObjectsV2, up to 1000).
    pub async fn list(&self, prefix: &str) -> Vec<(String, u64)> {
        let path = format!("/{}?list-type=2&max-keys=1000&prefix={prefix}", self.bucket);
        let (code, xml) = http_request(&self.direct, "GET", &path, None, None).await;
        assert_eq!(code, 200, "list: {xml}");
        let tag = |s: &str, t: &str| -> Option<String> {
            let open = format!("<{t}>");
            let start = s.find(&open)? + open.len();
            Some(s[start..start + s[start..].find(&format!("</{t}>"))?].to_string())
        };
        xml.split("<Contents>")
            .skip(1)
            .map(|c| (tag(c, "Key").expect("Key"), tag(c, "Size").expect("Size").parse().expect("a size")))
            .collect()
    }

    pub async fn put(&self, key: &str, body: &[u8]) {
        let (code, text) =
            http_request(&self.direct, "PUT", &format!("/{}/{key}", self.bucket), Some(body), None).await;
        assert_eq!(code, 200, "put {key}: {text}");
    }
}

/// Forwards 127.0.0.1:0 to `target` while `up`; returns the proxy's address.
async fn spawn_proxy(target: String, up: Arc<AtomicBool>, cuts: Arc<tokio::sync::watch::Sender<u64>>) -> String {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    tokio::spawn(async move {
        while let Ok((mut client, _)) = listener.accept().await {
            if !up.load(Ordering::SeqCst) {
                continue; // dropped: the connection is reset
            }
            let (target, mut cut) = (target.clone(), cuts.subscribe());
            tokio::spawn(async move {
                let Ok(mut server) = TcpStream::connect(&target).await else { return };
                let copy = tokio::io::copy_bidirectional(&mut client, &mut server);
                tokio::select! { _ = copy => {}, _ = cut.changed() => {} }
            });
        }
    });
    addr
}
