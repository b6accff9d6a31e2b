//! The loop-closure RPCs: AddClosures, ListClosures, WatchClosures (the map's log as
//! `Watch` streams it, closure changes only) and GetAlignment.

use super::super::convert_closures as cc;
use super::super::watch::{Budgeted, Watcher, WATCH_BUFFER_BYTES, WATCH_BUFFER_EVENTS};
use super::super::{ApiError, Shared};
use super::{ClosureStream, GrpcApi};
use placedb_proto::v1 as pb;
use std::sync::Arc;
use tokio::sync::Semaphore;
use tonic::{Request, Response, Status};

impl GrpcApi {
    pub(super) async fn add_closures_rpc(
        &self,
        req: Request<pb::AddClosuresRequest>,
    ) -> Result<Response<pb::AddClosuresResponse>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        self.call("AddClosures", move |e| {
            let closures = req.closures.into_iter().map(cc::closure).collect();
            let added = e.add_closures(&req.map, closures, who.owner())?;
            Ok(pb::AddClosuresResponse {
                ids: added.iter().map(|c| c.id).collect(),
                states: added.iter().map(|c| cc::state_out(c.state) as i32).collect(),
            })
        })
        .await
    }

    pub(super) async fn list_closures_rpc(
        &self,
        req: Request<pb::ListClosuresRequest>,
    ) -> Result<Response<pb::ListClosuresResponse>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        self.call("ListClosures", move |e| {
            let state = cc::state(req.state, "state")?;
            let list = e.list_closures(&req.map, &req.robot_id, state, req.after_seq, req.limit as usize)?;
            Ok(pb::ListClosuresResponse { closures: list.into_iter().map(cc::closure_out).collect() })
        })
        .await
    }

    pub(super) async fn get_alignment_rpc(
        &self,
        req: Request<pb::GetAlignmentRequest>,
    ) -> Result<Response<pb::Alignment>, Status> {
        let who = self.who(&req).await?;
        let req = req.into_inner();
        who.require_map(&req.map).map_err(ApiError::from)?;
        if req.robot_id.is_empty() {
            return Err(Status::invalid_argument("robot_id: names the robot whose alignment is asked for"));
        }
        self.call("GetAlignment", move |e| {
            Ok(cc::alignment_out(e.alignment(&req.map, &req.robot_id, &req.session_id, req.near_place)?))
        })
        .await
    }

    pub(super) async fn watch_closures_rpc(
        &self,
        req: Request<pb::WatchClosuresRequest>,
    ) -> Result<Response<ClosureStream>, Status> {
        let revocations = self.shared.engine.revocations();
        let auth = self.auth(&req).await?;
        let req = req.into_inner();
        auth.who.require_map(&req.map).map_err(ApiError::from)?;
        let n = self.shared.max_watch_streams;
        let slot = Shared::stream_slot(&self.shared.watch_streams, "Watch streams", "max_watch_streams", n)?;
        let (map, after_seq) = (req.map.clone(), req.after_seq);
        let sub = self
            .shared
            .call("grpc", "WatchClosures", move |e| {
                let sub = e.subscribe(&map)?;
                e.resume(&map, after_seq, 0, 0)?;
                Ok(sub)
            })
            .await?;
        let (tx, out) = tokio::sync::mpsc::channel(WATCH_BUFFER_EVENTS);
        let watch = pb::WatchRequest { map: req.map, after_seq: req.after_seq, uid: sub.uid, ..Default::default() };
        let budget = Arc::new(Semaphore::new(WATCH_BUFFER_BYTES));
        let w = Watcher { shared: self.shared.clone(), req: watch, tx, budget, closures: true };
        tokio::spawn(async move {
            let _slot = slot;
            w.run(sub.events, sub.durable_seq, auth, revocations).await;
        });
        Ok(Response::new(Box::pin(Budgeted::<pb::ClosureEvent>::new(out))))
    }
}
