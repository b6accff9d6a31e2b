//! The gRPC face (`placedb.v1.PlaceDb`), for SLAM frontends and fleet tools.

use super::{convert, ApiError, Code, Shared};
use placedb_proto::v1 as pb;
use placedb_proto::v1::place_db_server::{PlaceDb, PlaceDbServer};
use std::pin::Pin;
use tokio_stream::Stream;
use tonic::{Request, Response, Status, Streaming};

pub struct GrpcApi {
    shared: Shared,
}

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
            Code::ResourceExhausted => tonic::Code::ResourceExhausted,
            Code::Unimplemented => tonic::Code::Unimplemented,
            Code::Internal => tonic::Code::Internal,
        };
        Status::new(code, e.message)
    }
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

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::MapEvent, Status>> + Send>>;
type LocalizeStream = Pin<Box<dyn Stream<Item = Result<pb::LocalizeResponse, Status>> + Send>>;

impl GrpcApi {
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
    async fn create_map(&self, req: Request<pb::CreateMapRequest>) -> Result<Response<pb::MapInfo>, Status> {
        let req = req.into_inner();
        self.call("CreateMap", move |e| {
            let schema = convert::schema(req.schema)?;
            Ok(convert::map_info_out(e.create_map(&req.name, schema)?))
        })
        .await
    }

    async fn get_map(&self, req: Request<pb::GetMapRequest>) -> Result<Response<pb::MapInfo>, Status> {
        let name = req.into_inner().name;
        self.call("GetMap", move |e| Ok(convert::map_info_out(e.get_map(&name)?))).await
    }

    async fn list_maps(&self, _req: Request<pb::ListMapsRequest>) -> Result<Response<pb::ListMapsResponse>, Status> {
        self.call("ListMaps", move |e| {
            Ok(pb::ListMapsResponse { maps: e.list_maps().into_iter().map(convert::map_info_out).collect() })
        })
        .await
    }

    async fn delete_map(&self, req: Request<pb::DeleteMapRequest>) -> Result<Response<pb::DeleteMapResponse>, Status> {
        let name = req.into_inner().name;
        self.call("DeleteMap", move |e| {
            e.delete_map(&name)?;
            Ok(pb::DeleteMapResponse { deleted: true })
        })
        .await
    }

    async fn add_places(&self, req: Request<pb::AddPlacesRequest>) -> Result<Response<pb::AddPlacesResponse>, Status> {
        let req = req.into_inner();
        self.call("AddPlaces", move |e| {
            let places = req.places.into_iter().map(convert::place).collect();
            let (ids, last_seq) = e.add_places(&req.map, places)?;
            Ok(pb::AddPlacesResponse { ids, last_seq })
        })
        .await
    }

    async fn get_place(&self, req: Request<pb::GetPlaceRequest>) -> Result<Response<pb::Place>, Status> {
        let req = req.into_inner();
        self.call("GetPlace", move |e| Ok(convert::place_out(e.get_place(&req.map, req.id)?))).await
    }

    async fn delete_places(
        &self,
        req: Request<pb::DeletePlacesRequest>,
    ) -> Result<Response<pb::DeletePlacesResponse>, Status> {
        let req = req.into_inner();
        self.call("DeletePlaces", move |e| {
            let (deleted, last_seq) = e.delete_places(&req.map, &req.ids)?;
            Ok(pb::DeletePlacesResponse { deleted, last_seq })
        })
        .await
    }

    async fn query(&self, req: Request<pb::QueryRequest>) -> Result<Response<pb::QueryResponse>, Status> {
        let req = req.into_inner();
        self.call("Query", move |e| {
            let map = req.map.clone();
            let q = convert::query(req)?;
            Ok(convert::query_result_out(e.query(&map, q)?))
        })
        .await
    }

    type WatchStream = EventStream;

    async fn watch(&self, _req: Request<pb::WatchRequest>) -> Result<Response<Self::WatchStream>, Status> {
        Err(Status::unimplemented("Watch is not implemented yet"))
    }

    type LocalizeStream = LocalizeStream;

    async fn localize(
        &self,
        _req: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStream>, Status> {
        Err(Status::unimplemented("Localize is not implemented yet"))
    }
}
