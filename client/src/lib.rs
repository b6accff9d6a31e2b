//! Async Rust client for placedb.
//!
//! ```no_run
//! # async fn demo() -> Result<(), placedb_client::Error> {
//! use placedb_client::{pb, Client};
//! let client = Client::connect("127.0.0.1:50051").await?;
//! let schema = pb::MapSchema {
//!     channels: vec![placedb_client::channel("umf", 256, pb::Metric::Cosine)],
//!     ..Default::default()
//! };
//! client.create_map("etna", schema).await?;
//! # Ok(()) }
//! ```
//!
//! Every method maps one RPC; errors are the server's `tonic::Status` (code + message
//! naming the offending field), so callers can branch on `status.code()`.

pub mod clouds;
pub mod retry;

use pb::place_db_client::PlaceDbClient;
pub use placedb_proto::v1 as pb;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};

/// Largest message the client accepts from the server (a place with many local
/// features can exceed tonic's 4 MiB default).
pub const MAX_MESSAGE_BYTES: usize = 256 * 1024 * 1024;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("cannot connect to placedb at {addr}: {source}")]
    Connect { addr: String, source: tonic::transport::Error },
    #[error("invalid server address {0:?}; expected HOST:PORT or http://HOST:PORT")]
    Address(String),
    #[error("a token must be printable ASCII")]
    Token,
    #[error("{}: {}", .0.code(), .0.message())]
    Status(#[from] tonic::Status),
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("TLS settings: {0}")]
    Tls(String),
}

/// How to reach a server that serves TLS (`placedb serve --tls-cert …`).
#[derive(Clone, Debug, Default)]
pub struct TlsOptions {
    /// PEM certificates to trust: the server's own or its CA. `None`: the system roots
    /// are not consulted, so this is needed for a private CA.
    pub ca_pem: Option<Vec<u8>>,
    /// The name the server's certificate must carry, when it differs from the host in
    /// the address (connecting by IP to a certificate for `placedb.local`, say).
    pub domain: Option<String>,
    /// This client's certificate chain and key (PEM), for a server with `--tls-client-ca`.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

/// Bytes per `ImportMap` message when importing from a file.
pub const SNAPSHOT_CHUNK_BYTES: usize = 1 << 20;

/// A cheap-to-clone handle on one server connection.
#[derive(Clone)]
pub struct Client {
    inner: PlaceDbClient<Channel>,
    /// `authorization` metadata sent with every call, when auth is on.
    auth: Option<tonic::metadata::MetadataValue<tonic::metadata::Ascii>>,
}

/// A descriptor channel for a schema.
pub fn channel(name: &str, dim: u32, metric: pb::Metric) -> pb::DescriptorChannel {
    pb::DescriptorChannel { name: name.to_string(), dim, metric: metric as i32, ..Default::default() }
}

impl Client {
    /// Connects to `addr` (`HOST:PORT` or `http://HOST:PORT`).
    pub async fn connect(addr: &str) -> Result<Client, Error> {
        let url = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
        let endpoint = Endpoint::from_shared(url).map_err(|_| Error::Address(addr.to_string()))?;
        let channel = endpoint.connect().await.map_err(|source| Error::Connect { addr: addr.to_string(), source })?;
        Ok(Client::from_channel(channel))
    }

    /// Connects over TLS to `addr` (`HOST:PORT` or `https://HOST:PORT`).
    pub async fn connect_tls(addr: &str, tls: &TlsOptions) -> Result<Client, Error> {
        let url =
            if addr.contains("://") { addr.replacen("http://", "https://", 1) } else { format!("https://{addr}") };
        let mut config = ClientTlsConfig::new();
        if let Some(ca) = &tls.ca_pem {
            config = config.ca_certificate(Certificate::from_pem(ca));
        }
        if let Some(d) = &tls.domain {
            config = config.domain_name(d.clone());
        }
        if let Some((cert, key)) = &tls.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        let endpoint = Endpoint::from_shared(url)
            .map_err(|_| Error::Address(addr.to_string()))?
            .tls_config(config)
            .map_err(|e| Error::Tls(e.to_string()))?;
        let channel = endpoint.connect().await.map_err(|source| Error::Connect { addr: addr.to_string(), source })?;
        Ok(Client::from_channel(channel))
    }

    /// Wraps an existing channel (for custom TLS, timeouts or interceptors).
    pub fn from_channel(channel: Channel) -> Client {
        Client {
            inner: PlaceDbClient::new(channel)
                .max_decoding_message_size(MAX_MESSAGE_BYTES)
                .max_encoding_message_size(MAX_MESSAGE_BYTES),
            auth: None,
        }
    }

    /// The same connection, authenticating every call with `token` (admin or robot).
    pub fn with_token(&self, token: &str) -> Result<Client, Error> {
        let value = format!("Bearer {token}").parse().map_err(|_| Error::Token)?;
        Ok(Client { inner: self.inner.clone(), auth: Some(value) })
    }

    /// A request carrying this client's credentials.
    pub fn request<T>(&self, msg: T) -> tonic::Request<T> {
        let mut req = tonic::Request::new(msg);
        if let Some(v) = &self.auth {
            req.metadata_mut().insert("authorization", v.clone());
        }
        req
    }

    /// Every change after `after_seq`, then live changes (see `WatchRequest`).
    pub async fn watch(&self, req: pb::WatchRequest) -> Result<tonic::Streaming<pb::MapEvent>, Error> {
        Ok(self.raw().watch(self.request(req)).await?.into_inner())
    }

    /// Opens a `Localize` session: send keyframes on `requests`, read answers in order.
    pub async fn localize<S>(&self, requests: S) -> Result<tonic::Streaming<pb::LocalizeResponse>, Error>
    where
        S: tokio_stream::Stream<Item = pb::LocalizeRequest> + Send + 'static,
    {
        Ok(self.raw().localize(self.request(requests)).await?.into_inner())
    }

    /// The generated stub, for RPCs this wrapper does not cover (streams).
    pub fn raw(&self) -> PlaceDbClient<Channel> {
        self.inner.clone()
    }

    pub async fn create_map(&self, name: &str, schema: pb::MapSchema) -> Result<pb::MapInfo, Error> {
        let req = pb::CreateMapRequest { name: name.to_string(), schema: Some(schema) };
        Ok(self.raw().create_map(self.request(req)).await?.into_inner())
    }

    pub async fn get_map(&self, name: &str) -> Result<pb::MapInfo, Error> {
        Ok(self.raw().get_map(self.request(pb::GetMapRequest { name: name.to_string() })).await?.into_inner())
    }

    pub async fn list_maps(&self) -> Result<Vec<pb::MapInfo>, Error> {
        Ok(self.raw().list_maps(self.request(pb::ListMapsRequest {})).await?.into_inner().maps)
    }

    pub async fn delete_map(&self, name: &str) -> Result<(), Error> {
        self.raw().delete_map(self.request(pb::DeleteMapRequest { name: name.to_string() })).await?;
        Ok(())
    }

    /// Adds a batch atomically; returns the assigned ids in request order.
    pub async fn add_places(&self, map: &str, places: Vec<pb::Place>) -> Result<pb::AddPlacesResponse, Error> {
        let req = pb::AddPlacesRequest { map: map.to_string(), places, ..Default::default() };
        Ok(self.raw().add_places(self.request(req)).await?.into_inner())
    }

    pub async fn get_place(&self, map: &str, id: u64) -> Result<pb::Place, Error> {
        Ok(self.raw().get_place(self.request(pb::GetPlaceRequest { map: map.to_string(), id })).await?.into_inner())
    }

    /// Deletes the given ids (unknown ids are ignored); returns how many were deleted.
    pub async fn delete_places(&self, map: &str, ids: Vec<u64>) -> Result<u64, Error> {
        let req = pb::DeletePlacesRequest { map: map.to_string(), ids };
        Ok(self.raw().delete_places(self.request(req)).await?.into_inner().deleted)
    }

    pub async fn query(&self, req: pb::QueryRequest) -> Result<pb::QueryResponse, Error> {
        Ok(self.raw().query(self.request(req)).await?.into_inner())
    }

    /// A consistent snapshot of `map` as a stream of chunks; concatenated, they are the file.
    pub async fn export_map(&self, map: &str) -> Result<tonic::Streaming<pb::SnapshotChunk>, Error> {
        let req = pb::ExportMapRequest { map: map.to_string() };
        Ok(self.raw().export_map(self.request(req)).await?.into_inner())
    }

    /// Writes a snapshot of `map` to `out`, calling `progress` with the bytes written so
    /// far after each chunk; returns the total. A stream that fails midway is an error
    /// (what was written then is a truncated file, which an import refuses).
    pub async fn export_map_to<W>(&self, map: &str, out: &mut W, mut progress: impl FnMut(u64)) -> Result<u64, Error>
    where
        W: tokio::io::AsyncWrite + Unpin,
    {
        use tokio::io::AsyncWriteExt;
        let mut stream = self.export_map(map).await?;
        let mut total = 0u64;
        while let Some(chunk) = stream.message().await? {
            out.write_all(&chunk.data).await?;
            total += chunk.data.len() as u64;
            progress(total);
        }
        out.flush().await?;
        Ok(total)
    }

    /// Creates map `map` from a snapshot file given as a stream of byte chunks.
    pub async fn import_map<S>(&self, map: &str, chunks: S) -> Result<pb::MapInfo, Error>
    where
        S: tokio_stream::Stream<Item = Vec<u8>> + Send + 'static,
    {
        use tokio_stream::StreamExt;
        // The first message names the map; the file follows.
        let first = pb::ImportMapRequest { map: map.to_string(), data: Vec::new() };
        let rest = chunks.map(|data| pb::ImportMapRequest { map: String::new(), data });
        let requests = tokio_stream::once(first).chain(rest);
        Ok(self.raw().import_map(self.request(requests)).await?.into_inner())
    }

    /// Creates map `map` from the snapshot file at `path`, calling `progress` with the
    /// bytes sent so far.
    pub async fn import_map_from(
        &self,
        map: &str,
        path: &std::path::Path,
        progress: impl Fn(u64) + Send + 'static,
    ) -> Result<pb::MapInfo, Error> {
        use tokio::io::AsyncReadExt;
        let mut file = tokio::fs::File::open(path).await?;
        let (tx, rx) = tokio::sync::mpsc::channel::<Vec<u8>>(4);
        let reader = tokio::spawn(async move {
            let mut sent = 0u64;
            loop {
                let mut buf = Vec::with_capacity(SNAPSHOT_CHUNK_BYTES);
                let n = (&mut file).take(SNAPSHOT_CHUNK_BYTES as u64).read_to_end(&mut buf).await?;
                if n == 0 || tx.send(buf).await.is_err() {
                    return Ok::<(), std::io::Error>(());
                }
                sent += n as u64;
                progress(sent);
            }
        });
        let imported = self.import_map(map, tokio_stream::wrappers::ReceiverStream::new(rx)).await;
        // A read error cuts the upload short: report it rather than the server's "truncated".
        match reader.await {
            Ok(Err(e)) => Err(Error::Io(e)),
            _ => imported,
        }
    }
}

impl Error {
    /// The gRPC status code, when the server answered.
    pub fn code(&self) -> Option<tonic::Code> {
        match self {
            Error::Status(s) => Some(s.code()),
            _ => None,
        }
    }
}
