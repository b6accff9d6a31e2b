//! The bucket as the store sees it: blocking calls over Arrow's `object_store` client, on a
//! small runtime of its own (store calls come from blocking threads and pool workers),
//! with the errors turned into `StoreError`s that name the bucket, the byte counters of
//! `/metrics`, and a probe that keeps readiness honest while nothing is written.

use crate::store::{Result, StoreError};
use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::path::Path;
use object_store::{BackoffConfig, ClientOptions, ObjectStore, ObjectStoreExt, PutMode, PutOptions, RetryConfig};
use std::ops::Range;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, SystemTime};

/// Ranged GETs in flight at once for one call (one per candidate up to this).
const FETCH_CONCURRENCY: usize = 64;

/// One listed object: its full name, age by the bucket's clock against ours, and size.
pub struct Listed {
    pub name: String,
    pub age: Duration,
}

pub struct Bucket {
    /// `s3://BUCKET/PREFIX` as given: every error names it.
    pub url: String,
    pub prefix: String,
    client: Arc<dyn ObjectStore>,
    rt: Option<tokio::runtime::Runtime>,
    reachable: Arc<AtomicBool>,
    pub put_bytes: AtomicU64,
    pub got_bytes: AtomicU64,
}

/// `s3://BUCKET[/PREFIX]` → (bucket, prefix).
pub fn parse_url(url: &str) -> std::result::Result<(String, String), String> {
    let rest = url.strip_prefix("s3://").ok_or_else(|| format!("objects: {url:?} is not an s3://BUCKET/PREFIX URL"))?;
    let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err(format!("objects: {url:?} names no bucket (s3://BUCKET/PREFIX)"));
    }
    Ok((bucket.to_string(), prefix.trim_matches('/').to_string()))
}

impl Bucket {
    /// An S3 (or S3-compatible, at `endpoint`) bucket; credentials and region from the
    /// standard `AWS_*` variables. Nothing is sent until the first call.
    pub fn open(url: &str, endpoint: Option<&str>) -> Result<Bucket> {
        let (bucket, prefix) = parse_url(url).map_err(StoreError::Backend)?;
        // reqwest's TLS takes the process's provider: ring, as the rest of the server
        // (deprecated only for lacking post-quantum key exchange; see tls.rs).
        #[allow(deprecated)]
        let _ = tokio_rustls::rustls::crypto::ring::default_provider().install_default();
        let mut options =
            ClientOptions::new().with_timeout(Duration::from_secs(20)).with_connect_timeout(Duration::from_secs(3));
        let mut b = AmazonS3Builder::from_env().with_bucket_name(&bucket);
        if let Some(e) = endpoint {
            options = options.with_allow_http(e.starts_with("http://"));
            b = b.with_endpoint(e);
        }
        // A short retry: an outage must reach the client as UNAVAILABLE within seconds,
        // not hold its request (and a writer) for the default three minutes.
        let retry = RetryConfig {
            backoff: BackoffConfig {
                init_backoff: Duration::from_millis(50),
                max_backoff: Duration::from_secs(1),
                base: 2.0,
            },
            max_retries: 3,
            retry_timeout: Duration::from_secs(10),
        };
        let client = b
            .with_client_options(options)
            .with_retry(retry)
            .build()
            .map_err(|e| StoreError::Backend(format!("objects {url}: {e}")))?;
        Bucket::with_client(url, &prefix, Arc::new(client))
    }

    /// Any `object_store` client (tests: the in-memory one).
    pub fn with_client(url: &str, prefix: &str, client: Arc<dyn ObjectStore>) -> Result<Bucket> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("placedb-objects")
            .enable_all()
            .build()
            .map_err(|e| StoreError::Backend(format!("cannot start the object-storage threads: {e}")))?;
        let b = Bucket {
            url: url.to_string(),
            prefix: prefix.to_string(),
            client,
            rt: Some(rt),
            reachable: Arc::new(AtomicBool::new(true)),
            put_bytes: AtomicU64::new(0),
            got_bytes: AtomicU64::new(0),
        };
        b.spawn_probe();
        Ok(b)
    }

    /// Once a second, a HEAD of one name (absent is fine: the bucket answered), so that
    /// readiness follows the bucket even while no request touches it.
    fn spawn_probe(&self) {
        let (client, reachable) = (self.client.clone(), self.reachable.clone());
        let probe = Path::from(super::segment::map_folder(&self.prefix, 0) + "/probe");
        self.runtime().spawn(async move {
            let mut tick = tokio::time::interval(Duration::from_secs(1));
            loop {
                tick.tick().await;
                let ok = match client.head(&probe).await {
                    Ok(_) | Err(object_store::Error::NotFound { .. }) => true,
                    Err(_) => false,
                };
                reachable.store(ok, Ordering::SeqCst);
            }
        });
    }

    fn runtime(&self) -> &tokio::runtime::Runtime {
        self.rt.as_ref().expect("the runtime lives until drop")
    }

    /// Runs `fut` on the bucket's runtime and waits for it on this thread (never a tokio
    /// worker: store calls come from blocking threads and the query pools).
    fn run<T: Send + 'static>(&self, fut: impl std::future::Future<Output = T> + Send + 'static) -> Result<T> {
        let handle = self.runtime().spawn(fut);
        futures::executor::block_on(handle).map_err(|e| StoreError::Backend(format!("objects {}: {e}", self.url)))
    }

    pub fn reachable(&self) -> bool {
        self.reachable.load(Ordering::SeqCst)
    }

    /// What a failed call means for the client: the bucket unreachable (UNAVAILABLE),
    /// refusing us (RESOURCE_EXHAUSTED on a write), or an object that should be there and
    /// is not (a corrupt map: the candidate goes unscored).
    fn error(&self, op: &str, name: &str, e: object_store::Error) -> StoreError {
        use object_store::Error as E;
        match e {
            E::NotFound { .. } => StoreError::Corrupt {
                map: String::new(),
                key: name.to_string(),
                reason: format!("missing from the bucket {}", self.url),
            },
            E::PermissionDenied { .. } | E::Unauthenticated { .. } if op == "put" => {
                StoreError::Refused(format!("object storage {} refuses writes: {e}", self.url))
            }
            e => {
                self.reachable.store(false, Ordering::SeqCst);
                StoreError::Unavailable(format!("object storage {} ({op} {name}): {e}", self.url))
            }
        }
    }

    /// Puts a new object, confirmed by the bucket; refused if the name exists.
    pub fn put_new(&self, name: &str, body: Vec<u8>) -> Result<()> {
        let (client, path, len) = (self.client.clone(), Path::from(name), body.len() as u64);
        let opts = PutOptions { mode: PutMode::Create, ..Default::default() };
        let put = self.run(async move { client.put_opts(&path, body.into(), opts).await })?;
        put.map_err(|e| self.error("put", name, e))?;
        self.put_bytes.fetch_add(len, Ordering::Relaxed);
        self.reachable.store(true, Ordering::SeqCst);
        Ok(())
    }

    /// Byte ranges of objects, fetched concurrently; one result per request, in order.
    pub fn get_ranges(&self, requests: Vec<(String, Range<u64>)>) -> Result<Vec<Result<Bytes>>> {
        let client = self.client.clone();
        let names: Vec<String> = requests.iter().map(|(n, _)| n.clone()).collect();
        let got = self.run(async move {
            futures::stream::iter(requests)
                .map(|(name, range)| {
                    let client = client.clone();
                    async move { client.get_range(&Path::from(name), range).await }
                })
                .buffered(FETCH_CONCURRENCY)
                .collect::<Vec<_>>()
                .await
        })?;
        Ok(got
            .into_iter()
            .zip(names)
            .map(|(r, name)| {
                let bytes = r.map_err(|e| self.error("get", &name, e))?;
                self.got_bytes.fetch_add(bytes.len() as u64, Ordering::Relaxed);
                Ok(bytes)
            })
            .collect())
    }

    /// Every object under `folder` (a full name prefix).
    pub fn list(&self, folder: &str) -> Result<Vec<Listed>> {
        let (client, path) = (self.client.clone(), Path::from(folder));
        let listed = self.run(async move { client.list(Some(&path)).try_collect::<Vec<_>>().await })?;
        let now = SystemTime::now();
        Ok(listed
            .map_err(|e| self.error("list", folder, e))?
            .into_iter()
            .map(|m| {
                let modified =
                    SystemTime::UNIX_EPOCH + Duration::from_millis(m.last_modified.timestamp_millis().max(0) as u64);
                Listed { name: m.location.to_string(), age: now.duration_since(modified).unwrap_or_default() }
            })
            .collect())
    }

    pub fn delete(&self, name: &str) -> Result<()> {
        let (client, path) = (self.client.clone(), Path::from(name));
        match self.run(async move { client.delete(&path).await })? {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.error("delete", name, e)),
        }
    }
}

impl Drop for Bucket {
    /// A runtime may not be dropped (blocking) inside another's async context, where the
    /// server's last engine handle may go: let its threads go in the background.
    fn drop(&mut self) {
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn urls_name_a_bucket_and_an_optional_prefix() {
        assert_eq!(super::parse_url("s3://b/p/q/").unwrap(), ("b".into(), "p/q".into()));
        assert_eq!(super::parse_url("s3://b").unwrap(), ("b".into(), String::new()));
        assert!(super::parse_url("s3:///p").unwrap_err().contains("names no bucket"));
        assert!(super::parse_url("gs://b/p").unwrap_err().contains("not an s3://"));
    }
}
