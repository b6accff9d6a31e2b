//! Snapshots straight to and from an S3-compatible bucket (`map export NAME s3://B/KEY`,
//! `map import NAME s3://B/KEY`): the snapshot streams between the server and the
//! bucket through this process's memory, never a disk, so a map moves between clusters
//! that share no file system. Arrow's `object_store`, as the server's `--objects`:
//! credentials and region from the standard `AWS_*` variables.

use anyhow::{bail, Context, Result};
use object_store::aws::AmazonS3Builder;
use object_store::{path::Path as ObjectPath, ObjectStore, ObjectStoreExt};
use placedb_client::{pb, Client, SNAPSHOT_CHUNK_BYTES};
use std::sync::Arc;
use tokio::io::AsyncWriteExt;

/// `s3://BUCKET/KEY` split, or `None` for anything else (a local path).
pub fn parse(target: &std::path::Path) -> Option<Result<(String, String)>> {
    let rest = target.to_str()?.strip_prefix("s3://")?;
    Some(match rest.split_once('/') {
        Some((b, k)) if !b.is_empty() && !k.trim_matches('/').is_empty() => {
            Ok((b.to_string(), k.trim_matches('/').to_string()))
        }
        _ => Err(anyhow::anyhow!("{}: expected s3://BUCKET/KEY", target.display())),
    })
}

fn open(bucket: &str, endpoint: Option<&str>) -> Result<Arc<dyn ObjectStore>> {
    // object_store's HTTP client takes the process's rustls provider: ring, as tonic's
    // (deprecated only for lacking post-quantum key exchange, as in the server's tls.rs).
    #[allow(deprecated)]
    let _ = rustls::crypto::ring::default_provider().install_default();
    let mut b = AmazonS3Builder::from_env().with_bucket_name(bucket);
    if let Some(e) = endpoint {
        b = b.with_endpoint(e).with_allow_http(e.starts_with("http://"));
    }
    Ok(Arc::new(b.build().with_context(|| format!("s3://{bucket}: cannot set up the client"))?))
}

/// Streams the snapshot into the object with a multipart upload that completes only
/// once the stream has ended whole: a failed export leaves no object at KEY.
pub async fn export(
    client: &Client,
    map: &str,
    (bucket, key): (String, String),
    endpoint: Option<&str>,
    bar: &indicatif::ProgressBar,
) -> Result<u64> {
    let store = open(&bucket, endpoint)?;
    let mut out = object_store::buffered::BufWriter::new(store, ObjectPath::from(key.as_str()));
    match client.export_map_to(map, &mut out, |n| bar.set_position(n)).await {
        Ok(n) => {
            out.shutdown().await.with_context(|| format!("s3://{bucket}/{key}: completing the upload"))?;
            Ok(n)
        }
        Err(e) => {
            let _ = out.abort().await;
            Err(e).with_context(|| format!("exporting map {map} to s3://{bucket}/{key}"))
        }
    }
}

/// Creates map `map` from the snapshot object, fetched as a stream.
pub async fn import(
    client: &Client,
    map: &str,
    (bucket, key): (String, String),
    endpoint: Option<&str>,
    bar: &indicatif::ProgressBar,
) -> Result<pb::MapInfo> {
    use futures::StreamExt;
    let store = open(&bucket, endpoint)?;
    let url = format!("s3://{bucket}/{key}");
    let got = store.get(&ObjectPath::from(key.as_str())).await.with_context(|| format!("cannot read {url}"))?;
    bar.set_length(got.meta.size);
    let mut body = got.into_stream();
    let (tx, rx) = tokio::sync::mpsc::channel::<Vec<u8>>(4);
    let reader = {
        let bar = bar.clone();
        tokio::spawn(async move {
            let (mut sent, mut buf) = (0u64, Vec::with_capacity(SNAPSHOT_CHUNK_BYTES));
            while let Some(part) = body.next().await {
                buf.extend_from_slice(&part?);
                if buf.len() >= SNAPSHOT_CHUNK_BYTES {
                    sent += buf.len() as u64;
                    if tx.send(std::mem::take(&mut buf)).await.is_err() {
                        return Ok(());
                    }
                    bar.set_position(sent);
                }
            }
            if !buf.is_empty() {
                let _ = tx.send(buf).await;
            }
            Ok::<(), object_store::Error>(())
        })
    };
    let imported = client.import_map(map, tokio_stream::wrappers::ReceiverStream::new(rx)).await;
    // A read error cuts the upload short: report it rather than the server's "truncated".
    if let Ok(Err(e)) = reader.await {
        bail!("reading {url}: {e}");
    }
    imported.with_context(|| format!("importing {url} as map {map}"))
}
