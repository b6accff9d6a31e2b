//! The gRPC face (`placedb.v1.PlaceDb`), for SLAM frontends and fleet tools.

mod closures;
mod localize;
mod localize_stream;

use super::snapshots::{export_chunks, spool_chunk};
use super::watch::{Budgeted, Watcher, WATCH_BUFFER_BYTES, WATCH_BUFFER_EVENTS};
use super::{convert, ApiError, Code, Shared, StreamAuth};
use crate::auth::Identity;
use placedb_proto::v1 as pb;
use placedb_proto::v1::place_db_server::{PlaceDb, PlaceDbServer};
use std::pin::Pin;
use std::sync::Arc;
use tokio::sync::Semaphore;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

pub struct GrpcApi {
    shared: Shared,
}

/// The tonic service type (its name, `placedb.v1.PlaceDb`, is what health reports on).
pub type Server = PlaceDbServer<GrpcApi>;

/// The tonic service, with the request size limit applied.
pub fn service(shared: Shared, max_request_bytes: usize) -> PlaceDbServer<GrpcApi> {
    PlaceDbServer::new(GrpcApi { shared })
        .max_decoding_message_size(max_request_bytes)
        .max_encoding_message_size(usize::MAX)
}

impl From<ApiError> for Status {
    fn from(e: ApiError) -> Self {
        let code = match e.code {
            Code::Ok => tonic::Code::Ok,
            Code::InvalidArgument => tonic::Code::InvalidArgument,
            Code::NotFound => tonic::Code::NotFound,
            Code::AlreadyExists => tonic::Code::AlreadyExists,
            Code::FailedPrecondition => tonic::Code::FailedPrecondition,
            Code::PermissionDenied => tonic::Code::PermissionDenied,
            Code::Unauthenticated => tonic::Code::Unauthenticated,
            Code::ResourceExhausted => tonic::Code::ResourceExhausted,
            Code::Unimplemented => tonic::Code::Unimplemented,
            Code::OutOfRange => tonic::Code::OutOfRange,
            Code::DeadlineExceeded => tonic::Code::DeadlineExceeded,
            Code::Cancelled => tonic::Code::Cancelled,
            Code::Internal => tonic::Code::Internal,
            Code::Unavailable => tonic::Code::Unavailable,
            Code::Aborted => tonic::Code::Aborted,
        };
        Status::new(code, e.message)
    }
}

/// The client's deadline from the `grpc-timeout` header (digits and a unit: H M S m u n).
fn client_deadline(md: &tonic::metadata::MetadataMap) -> Option<std::time::Instant> {
    use std::time::Duration;
    let v = md.get("grpc-timeout")?.to_str().ok()?;
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    let n: u64 = digits.parse().ok()?;
    let d = match unit {
        "H" => Duration::from_secs(n.saturating_mul(3600)),
        "M" => Duration::from_secs(n.saturating_mul(60)),
        "S" => Duration::from_secs(n),
        "m" => Duration::from_millis(n),
        "u" => Duration::from_micros(n),
        "n" => Duration::from_nanos(n),
        _ => return None,
    };
    std::time::Instant::now().checked_add(d)
}

/// tonic answers an over-long message with `OutOfRange`; CONTRACT.md promises
/// `ResourceExhausted` for "request too large", so rewrite exactly that status.
pub fn oversize_to_resource_exhausted<B>(mut res: http::Response<B>) -> http::Response<B> {
    let out_of_range = res.headers().get("grpc-status").is_some_and(|v| v == "11");
    let too_large = res
        .headers()
        .get("grpc-message")
        .and_then(|v| v.to_str().ok())
        .is_some_and(|m| m.contains("message%20length%20too%20large") || m.contains("message length too large"));
    if out_of_range && too_large {
        res.headers_mut().insert("grpc-status", http::HeaderValue::from_static("8"));
    }
    res
}

pub(super) type ClosureStream = Pin<Box<dyn Stream<Item = Result<pb::ClosureEvent, Status>> + Send>>;

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::MapEvent, Status>> + Send>>;
type LocalizeStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeResponse, Status>> + Send>>;
type SnapshotStream = Pin<Box<dyn Stream<Item = Result<pb::SnapshotChunk, Status>> + Send>>;

impl GrpcApi {
    /// The caller's identity from the `authorization` metadata.
    async fn who<T>(&self, req: &Request<T>) -> Result<Identity, Status> {
        Ok(self.auth(req).await?.who)
    }

    /// The caller's identity and what it authenticated with, for streams that re-check it.
    async fn auth<T>(&self, req: &Request<T>) -> Result<StreamAuth, Status> {
        let header = req.metadata().get("authorization").and_then(|v| v.to_str().ok());
        Ok(self.shared.authenticate(header).await?)
    }

    async fn call<T, F>(&self, method: &str, f: F) -> Result<Response<T>, Status>
    where
        T: Send + 'static,
        F: FnOnce(&crate::engine::Engine) -> Result<T, ApiError> + Send + 'static,
    {
        Ok(Response::new(self.shared.call("grpc", method, f).await?))
    }
}

#[tonic::async_trait]
impl PlaceDb for GrpcApi {
    async fn add_closures(
        &self,
        req: Request<pb::AddClosuresRequest>,
    ) -> Result<Response<pb::AddClosuresResponse>, Status> {
        self.add_closures_rpc(req).await
    }

    async fn list_closures(
        &self,
        req: Request<pb::ListClosuresRequest>,
    ) -> Result<Response<pb::ListClosuresResponse>, Status> {
        self.list_closures_rpc(req).await
    }

    type WatchClosuresStream = ClosureStream;

    async fn watch_closures(
        &self,
        req: Request<pb::WatchClosuresRequest>,
    ) -> Result<Response<Self::WatchClosuresStream>, Status> {
        self.watch_closures_rpc(req).await
    }

    async fn get_alignment(&self, req: Request<pb::GetAlignmentRequest>) -> Result<Response<pb::Alignment>, Status> {
        self.get_alignment_rpc(req).await
    }

    async fn create_map(&self, req: Request<pb::CreateMapRequest>) -> Result<Response<pb::MapInfo>, Status> {
        self.who(&req).await?.require_admin().map_err(ApiError::from)?;
        let req = req.into_inner();
        self.call("CreateMap", move |e| {
            let schema = convert::schema(req.schema)?;
            Ok(convert::map_info_out(e.create_map(&req.name, schema)?))
        })
        .await
    }

    async fn get_map(&self, req: Request<pb::GetMapRequest>) -> Result<Response<pb::MapInfo>, Status> {
        let who = self.who(&req).await?;
        let name = req.into_inner().name;
        who.require_map(&name).map_err(ApiError::from)?;
        self.call("GetMap", move |e| Ok(convert::map_info_out(e.get_map(&name)?))).await
    }

    async fn list_maps(&self, req: Request<pb::ListMapsRequest>) -> Result<Response<pb::ListMapsResponse>, Status> {
        self.who(&req).await?.require_admin().map_err(ApiError::from)?;
        self.call("ListMaps", move |e| {
            Ok(pb::ListMapsResponse { maps: e.list_maps().into_iter().map(convert::map_info_out).collect() })
        })
        .await
    }

    async fn delete_map(&self, req: Request<pb::DeleteMapRequest>) -> Result<Response<pb::DeleteMapResponse>, Status> {
        self.who(&req).await?.require_admin().map_err(ApiError::from)?;
        let name = req.into_inner().name;
        self.call("DeleteMap", move |e| {
            e.delete_map(&name)?;
            Ok(pb::DeleteMapResponse { deleted: true })
        })
        .await
    }

    async fn add_places(&self, req: Request<pb::AddPlacesRequest>) -> Result<Response<pb::AddPlacesResponse>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        for (i, p) in req.places.iter().enumerate() {
            who.require_writer(&req.map, &p.robot_id, &format!("places[{i}].robot_id")).map_err(ApiError::from)?;
        }
        self.call("AddPlaces", move |e| {
            let places = req.places.into_iter().map(convert::place).collect();
            let added = e.add_places_keyed(&req.map, places, &req.idempotency_key)?;
            Ok(pb::AddPlacesResponse { ids: added.ids, last_seq: added.last_seq })
        })
        .await
    }

    async fn get_place(&self, req: Request<pb::GetPlaceRequest>) -> Result<Response<pb::Place>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        self.call("GetPlace", move |e| Ok(convert::place_out(e.get_place(&req.map, req.id)?))).await
    }

    async fn delete_places(
        &self,
        req: Request<pb::DeletePlacesRequest>,
    ) -> Result<Response<pb::DeletePlacesResponse>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        self.call("DeletePlaces", move |e| {
            let d = e.delete_places(&req.map, &req.ids, who.owner())?;
            Ok(pb::DeletePlacesResponse { deleted: d.deleted, last_seq: d.last_seq })
        })
        .await
    }

    async fn query(&self, req: Request<pb::QueryRequest>) -> Result<Response<pb::QueryResponse>, Status> {
        let who = self.who(&req).await?;
        let (stop, _cancel_on_drop) = super::CancelOnDrop::stop(client_deadline(req.metadata()));
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        self.call("Query", move |e| {
            let map = req.map.clone();
            Ok(convert::query_result_out(e.query_recording(&map, convert::query(req)?, stop, who.owner())?))
        })
        .await
    }

    type WatchStream = EventStream;

    async fn watch(&self, req: Request<pb::WatchRequest>) -> Result<Response<Self::WatchStream>, Status> {
        // Subscribed before the token is checked, so no revocation falls in between.
        let revocations = self.shared.engine.revocations();
        let auth = self.auth(&req).await?;
        let req = req.into_inner();
        auth.who.require_map(&req.map).map_err(ApiError::from)?;
        let n = self.shared.max_watch_streams;
        let slot = self.shared.watch_streams.clone().try_acquire_owned().map_err(|_| {
            Status::resource_exhausted(format!(
                "max_watch_streams: {n} Watch streams are open, the most this server allows; close one or raise max_watch_streams"
            ))
        })?;
        let map = req.map.clone();
        let (after_seq, uid) = (req.after_seq, req.uid);
        let sub = self
            .shared
            .call("grpc", "Watch", move |e| {
                let sub = e.subscribe(&map)?;
                // Refuses a resume from beyond the map or from before its retained log.
                e.resume(&map, after_seq, uid, 0)?;
                Ok(sub)
            })
            .await?;
        let (tx, out) = tokio::sync::mpsc::channel(WATCH_BUFFER_EVENTS);
        let out = Budgeted::<pb::MapEvent>::new(out);
        let req = pb::WatchRequest { uid: sub.uid, ..req };
        let budget = Arc::new(Semaphore::new(WATCH_BUFFER_BYTES));
        let w = Watcher { shared: self.shared.clone(), req, tx, budget, closures: false };
        tokio::spawn(async move {
            let _slot = slot;
            w.run(sub.events, sub.durable_seq, auth, revocations).await;
        });
        Ok(Response::new(Box::pin(out)))
    }

    type LocalizeStream = LocalizeStream;

    async fn localize(
        &self,
        req: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStream>, Status> {
        // Subscribed before the token is checked, as `Watch` does.
        let revocations = self.shared.engine.revocations();
        let auth = self.auth(&req).await?;
        let n = self.shared.max_watch_streams;
        let slot = Shared::stream_slot(&self.shared.localize_streams, "Localize streams", "max_watch_streams", n)?;
        let input = req.into_inner();
        let (tx, out) = tokio::sync::mpsc::channel(16);
        let shared = self.shared.clone();
        tokio::spawn(async move {
            let _slot = slot;
            localize_stream::run(shared, auth, input, tx, revocations).await;
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(out))))
    }

    type ExportMapStream = SnapshotStream;

    async fn export_map(&self, req: Request<pb::ExportMapRequest>) -> Result<Response<Self::ExportMapStream>, Status> {
        use tokio_stream::StreamExt;
        self.who(&req).await?.require_admin().map_err(ApiError::from)?;
        let chunks = export_chunks(&self.shared, "grpc", "ExportMap", req.into_inner().map).await?;
        Ok(Response::new(Box::pin(chunks.map(|c| c.map(|data| pb::SnapshotChunk { data }).map_err(Status::from)))))
    }

    async fn import_map(&self, req: Request<Streaming<pb::ImportMapRequest>>) -> Result<Response<pb::MapInfo>, Status> {
        self.who(&req).await?.require_admin().map_err(ApiError::from)?;
        let mut input = req.into_inner();
        let first = input
            .message()
            .await?
            .ok_or_else(|| Status::invalid_argument("map: the first message names the map to import into"))?;
        let name = first.map;
        // Refuse a bad or taken name before receiving the file; spool it to disk chunk by
        // chunk, then import from the spooled file (nothing is created unless it is whole).
        let mut spool = spool_chunk(&self.shared, None, &name, first.data).await?;
        while let Some(m) = input.message().await? {
            spool = spool_chunk(&self.shared, Some(spool), &name, m.data).await?;
        }
        self.call("ImportMap", move |e| {
            let path = spool.finish()?;
            Ok(convert::map_info_out(e.import_map(&name, path)?))
        })
        .await
    }
}
