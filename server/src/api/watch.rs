//! The server side of a `Watch` stream: the log replayed up to the durable seq, then live
//! events, gaps filled from the log, each event queued against a small event and byte
//! budget, until the client goes, the map is deleted, the token is revoked or shutdown
//! starts.

use super::{convert, Shared, StreamAuth};
use placedb_proto::v1 as pb;
use std::pin::Pin;
use std::sync::Arc;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_stream::Stream;
use tonic::Status;

/// How every open stream ends once shutdown has started.
pub fn shutting_down() -> Status {
    Status::unavailable(
        "server shutting down; reconnect to another instance or once it is back (Watch: resume from the last seq seen)",
    )
}

/// Events a `Watch` stream may have queued for a slow client: at most this many, and at
/// most [`WATCH_BUFFER_BYTES`] of them (an event with local features can be megabytes; a
/// single larger one still goes, alone).
pub const WATCH_BUFFER_EVENTS: usize = 8;
pub const WATCH_BUFFER_BYTES: usize = 8 << 20;

/// What a stream of the log sends: place changes (`Watch`) or closure changes
/// (`WatchClosures`), one kind per stream.
pub(super) enum Out {
    Place(Box<pb::MapEvent>),
    Closure(pb::ClosureEvent),
}

/// An event on its way to a client with its share of the stream's byte budget.
pub(super) type Queued = (Result<Out, Status>, Option<OwnedSemaphorePermit>);

/// The message type of one kind of stream.
pub(super) trait Pick: Sized {
    fn pick(o: Out) -> Option<Self>;
}

impl Pick for pb::MapEvent {
    fn pick(o: Out) -> Option<Self> {
        if let Out::Place(e) = o {
            Some(*e)
        } else {
            None
        }
    }
}

impl Pick for pb::ClosureEvent {
    fn pick(o: Out) -> Option<Self> {
        if let Out::Closure(e) = o {
            Some(e)
        } else {
            None
        }
    }
}

/// The client's end of a stream: hands the events to tonic, releasing each one's share
/// of the byte budget as it goes.
pub(super) struct Budgeted<T> {
    pub(super) rx: tokio::sync::mpsc::Receiver<Queued>,
    pub(super) kind: std::marker::PhantomData<T>,
}

impl<T: Pick> Budgeted<T> {
    pub(super) fn new(rx: tokio::sync::mpsc::Receiver<Queued>) -> Self {
        Budgeted { rx, kind: std::marker::PhantomData }
    }
}

impl<T: Pick + Unpin> Stream for Budgeted<T> {
    type Item = Result<T, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut std::task::Context<'_>) -> std::task::Poll<Option<Self::Item>> {
        self.rx.poll_recv(cx).map(|q| {
            q.map(|(item, _share)| {
                item.and_then(|o| T::pick(o).ok_or_else(|| Status::internal("an event of the other stream kind")))
            })
        })
    }
}

/// The server's end of one `Watch` stream.
pub(super) struct Watcher {
    pub(super) shared: Shared,
    pub(super) req: pb::WatchRequest,
    pub(super) tx: tokio::sync::mpsc::Sender<Queued>,
    /// [`WATCH_BUFFER_BYTES`] permits, one per queued byte.
    pub(super) budget: Arc<Semaphore>,
    /// A `WatchClosures` stream: closure events only (a `Watch` skips them).
    pub(super) closures: bool,
}

impl Watcher {
    /// Streams until the client goes, the map is deleted, the caller's token is revoked
    /// (noticed at the revocation, not at the next event) or shutdown starts; the last
    /// three end the stream with a status saying so.
    pub(super) async fn run(
        self,
        rx: tokio::sync::broadcast::Receiver<crate::engine::Event>,
        head: u64,
        auth: StreamAuth,
        revocations: tokio::sync::watch::Receiver<u64>,
    ) {
        let end = tokio::select! {
            biased;
            _ = self.shared.shutting_down() => Some(shutting_down()),
            _ = self.tx.closed() => None,
            status = revoked(&self.shared, &auth, revocations) => Some(status),
            status = self.events(rx, head) => status,
        };
        if let Some(status) = end {
            // Bounded: a client that has stopped reading must not hold up a shutdown.
            let _ = tokio::time::timeout(std::time::Duration::from_secs(5), self.tx.send((Err(status), None))).await;
        }
    }

    /// Events after `req.after_seq`: the log up to `head` (durable at subscription)
    /// first, then live ones; any gap in the live stream (a lagging subscriber, or
    /// writers whose syncs finished out of order) is filled from the log up to the
    /// durable seq, so the client sees every durable seq once, in order, and never a
    /// change that could still be lost. Returns the status to end with, `None` when the
    /// client has gone.
    async fn events(
        &self,
        mut rx: tokio::sync::broadcast::Receiver<crate::engine::Event>,
        head: u64,
    ) -> Option<Status> {
        use tokio::sync::broadcast::error::RecvError;
        let (shared, req) = (&self.shared, &self.req);
        let mut next = req.after_seq;
        let mut target = head;
        loop {
            // Catch up from the log to `target`.
            while next < target {
                let (map, uid) = (req.map.clone(), req.uid);
                // Of the subscribed incarnation only (a map created again refuses it).
                let replay = move |e: &crate::engine::Engine| Ok(e.resume(&map, next, uid, 256)?);
                let batch = match shared.call("grpc", "Watch.replay", replay).await {
                    Ok(b) => b,
                    Err(err) => return Some(err.into()),
                };
                if batch.first().is_none_or(|ev| ev.seq > target) {
                    break;
                }
                for ev in batch {
                    // Logged but not yet durable: it will come live once its writer has synced.
                    if ev.seq > target {
                        break;
                    }
                    next = ev.seq;
                    if let Err(end) = self.send_event(ev).await {
                        return end;
                    }
                }
            }
            match rx.recv().await {
                Ok(ev) if ev.seq <= next => {}
                Ok(ev) if ev.seq == next + 1 => {
                    next = ev.seq;
                    if let Err(end) = self.send_event(ev).await {
                        return end;
                    }
                }
                Ok(ev) => target = ev.seq,
                Err(RecvError::Lagged(_)) => {
                    let map = req.map.clone();
                    match shared.call("grpc", "Watch.head", move |e| Ok(e.durable_seq(&map)?)).await {
                        Ok(seq) => target = seq,
                        Err(err) => return Some(err.into()),
                    }
                }
                Err(RecvError::Closed) => return Some(Status::not_found(format!("map {:?} was deleted", req.map))),
            }
        }
    }

    /// Queues one event if it passes the robot filter, once the byte budget has room
    /// for it. `Err(None)` when the client has gone, `Err(status)` to end the stream.
    async fn send_event(&self, ev: crate::engine::Event) -> Result<(), Option<Status>> {
        let req = &self.req;
        if self.closures || ev.kind == crate::model::EventKind::Closure {
            return self.send_closure(ev).await;
        }
        if !req.robots.is_empty() && !req.robots.contains(&ev.robot_id) {
            return Ok(());
        }
        let (map, uid, with_local) = (req.map.clone(), req.uid, !req.omit_local_features);
        let seq = ev.seq;
        let kind = match ev.kind {
            crate::model::EventKind::Added => pb::EventKind::EventAdded,
            crate::model::EventKind::Deleted => pb::EventKind::EventDeleted,
            crate::model::EventKind::Closure => return Ok(()),
        };
        let place = self
            .shared
            .call("grpc", "Watch.event", move |e| Ok(e.event_place(&map, uid, &ev, with_local)?))
            .await
            .map_err(|e| Some(e.into()))?;
        let msg = pb::MapEvent { seq, kind: kind as i32, place: Some(convert::place_out(place)) };
        let bytes = prost::Message::encoded_len(&msg).clamp(1, WATCH_BUFFER_BYTES) as u32;
        let share = self.budget.clone().acquire_many_owned(bytes).await.map_err(|_| None)?;
        self.tx.send((Ok(Out::Place(Box::new(msg))), Some(share))).await.map_err(|_| None)
    }

    /// A closure event on a `WatchClosures` stream (a `Watch` skips them).
    async fn send_closure(&self, ev: crate::engine::Event) -> Result<(), Option<Status>> {
        let (true, Some(c)) = (self.closures, ev.closure) else { return Ok(()) };
        let msg = pb::ClosureEvent { seq: ev.seq, closure: Some(super::convert_closures::closure_out(*c)) };
        self.tx.send((Ok(Out::Closure(msg)), None)).await.map_err(|_| None)
    }
}

/// Resolves with the status to end a stream with once the caller's token no longer
/// stands; never for the admin or with auth off.
pub(super) async fn revoked(
    shared: &Shared,
    auth: &StreamAuth,
    mut revocations: tokio::sync::watch::Receiver<u64>,
) -> Status {
    if auth.secret_hash.is_none() {
        return std::future::pending().await;
    }
    loop {
        if revocations.changed().await.is_err() {
            return std::future::pending().await;
        }
        let a = auth.clone();
        if let Err(e) = shared.call("grpc", "Watch.auth", move |e| a.recheck(e)).await {
            return e.into();
        }
    }
}
