//! Admission control: one process-wide bound on the requests served at once, gRPC and
//! REST together, so a burst cannot queue unbounded work (and request bodies) behind
//! the query threads. A request past the bound waits a short while for a turn, then
//! gets the documented overload answer: gRPC RESOURCE_EXHAUSTED, HTTP 429 with
//! `Retry-After`. The body of a waiting request is not read yet, so waiting costs no
//! memory. Health checks, reflection and `/metrics` are never refused: a load balancer
//! must be able to see an overloaded node.
//!
//! A permit is held until the handler has produced its response: all of a unary call
//! and an upload; for a stream (`Watch`, `Localize`, an export) its opening, and for
//! `Localize` each keyframe again (`api/grpc.rs`); open streams have caps of their own.

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The shared bound and its counters.
#[derive(Clone)]
pub struct Gate {
    permits: Arc<Semaphore>,
    max: usize,
    wait: Duration,
    refused: Arc<AtomicU64>,
}

impl Gate {
    pub fn new(max: usize, wait: Duration) -> Gate {
        Gate { permits: Arc::new(Semaphore::new(max)), max, wait, refused: Arc::new(AtomicU64::new(0)) }
    }

    /// Requests being served now.
    pub fn in_flight(&self) -> usize {
        self.max - self.permits.available_permits()
    }

    /// Requests refused with the overload answer since start.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }

    /// What the overload answer says, on both surfaces.
    pub fn message(&self) -> String {
        format!(
            "server overloaded: {} requests in flight (max_concurrent_requests) and none finished within {} ms (queue_wait_ms); retry with backoff",
            self.max,
            self.wait.as_millis()
        )
    }

    /// A permit, or `None` (counted as refused) once `wait` has passed without one.
    pub(crate) async fn admit(&self) -> Option<OwnedSemaphorePermit> {
        if let Ok(p) = self.permits.clone().try_acquire_owned() {
            return Some(p);
        }
        match tokio::time::timeout(self.wait, self.permits.clone().acquire_owned()).await {
            Ok(Ok(p)) => Some(p),
            _ => {
                self.refused.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }
}

/// Paths that bypass the gate.
fn exempt(path: &str) -> bool {
    path.starts_with("/grpc.health.v1.Health/")
        || path.starts_with("/grpc.reflection.")
        || path == "/healthz"
        || path == "/metrics"
}

/// The tower layer; `refuse` builds each surface's overload answer.
pub struct Layer<B> {
    pub gate: Gate,
    pub refuse: fn(&Gate) -> http::Response<B>,
}

impl<S, B> tower::Layer<S> for Layer<B> {
    type Service = Admission<S, B>;

    fn layer(&self, inner: S) -> Self::Service {
        Admission { inner, gate: self.gate.clone(), refuse: self.refuse }
    }
}

pub struct Admission<S, B> {
    inner: S,
    gate: Gate,
    refuse: fn(&Gate) -> http::Response<B>,
}

// By hand: a derive would ask for `B: Clone`, which response bodies are not.
impl<B> Clone for Layer<B> {
    fn clone(&self) -> Self {
        Layer { gate: self.gate.clone(), refuse: self.refuse }
    }
}

impl<S: Clone, B> Clone for Admission<S, B> {
    fn clone(&self) -> Self {
        Admission { inner: self.inner.clone(), gate: self.gate.clone(), refuse: self.refuse }
    }
}

type BoxFuture<T, E> = Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

impl<S, ReqB, ResB> tower::Service<http::Request<ReqB>> for Admission<S, ResB>
where
    S: tower::Service<http::Request<ReqB>, Response = http::Response<ResB>> + Clone + Send + 'static,
    S::Future: Send,
    ReqB: Send + 'static,
    ResB: 'static,
{
    type Response = http::Response<ResB>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: http::Request<ReqB>) -> Self::Future {
        // The clone is not ready; keep it for next time and use the one that is.
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        if exempt(req.uri().path()) {
            return Box::pin(inner.call(req));
        }
        let (gate, refuse) = (self.gate.clone(), self.refuse);
        Box::pin(async move {
            let Some(permit) = gate.admit().await else {
                return Ok(refuse(&gate));
            };
            let res = inner.call(req).await;
            drop(permit);
            res
        })
    }
}

/// gRPC's overload answer: a trailers-only RESOURCE_EXHAUSTED.
pub fn refuse_grpc(gate: &Gate) -> http::Response<tonic::body::Body> {
    tonic::Status::resource_exhausted(gate.message()).into_http()
}

/// REST's overload answer: 429, `Retry-After: 1`, the usual JSON error body.
pub fn refuse_http(gate: &Gate) -> http::Response<axum::body::Body> {
    use axum::response::IntoResponse;
    let body = serde_json::json!({"error": {"code": "RESOURCE_EXHAUSTED", "message": gate.message()}});
    (http::StatusCode::TOO_MANY_REQUESTS, [(http::header::RETRY_AFTER, "1")], axum::Json(body)).into_response()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tower::{Service, ServiceExt};

    /// A service that answers only when told to, so a permit can be held on purpose.
    fn held(
        release: Arc<tokio::sync::Notify>,
    ) -> impl tower::Service<
        http::Request<()>,
        Response = http::Response<String>,
        Error = std::convert::Infallible,
        Future = impl Send,
    > + Clone
           + Send
           + 'static {
        tower::service_fn(move |req: http::Request<()>| {
            let release = release.clone();
            async move {
                if req.uri().path() == "/slow" {
                    release.notified().await;
                }
                Ok::<_, std::convert::Infallible>(http::Response::new("ok".to_string()))
            }
        })
    }

    fn refuse_text(gate: &Gate) -> http::Response<String> {
        let mut r = http::Response::new(gate.message());
        *r.status_mut() = http::StatusCode::TOO_MANY_REQUESTS;
        r
    }

    fn get(path: &str) -> http::Request<()> {
        http::Request::get(path).body(()).unwrap()
    }

    #[tokio::test]
    async fn past_the_bound_a_request_is_refused_and_health_still_answers() {
        let release = Arc::new(tokio::sync::Notify::new());
        let gate = Gate::new(1, Duration::from_millis(20));
        let layer = Layer { gate: gate.clone(), refuse: refuse_text };
        let mut svc = tower::Layer::layer(&layer, held(release.clone()));
        let slow = tokio::spawn(svc.clone().oneshot(get("/slow")));
        // The slow call holds the only permit once it is in flight.
        while gate.in_flight() == 0 {
            tokio::task::yield_now().await;
        }
        let r = svc.ready().await.unwrap().call(get("/v1/maps")).await.unwrap();
        assert_eq!(r.status(), http::StatusCode::TOO_MANY_REQUESTS);
        assert!(r.body().contains("max_concurrent_requests"), "{}", r.body());
        assert_eq!(gate.refused(), 1);
        let r = svc.ready().await.unwrap().call(get("/grpc.health.v1.Health/Check")).await.unwrap();
        assert_eq!(r.status(), http::StatusCode::OK, "health is exempt");
        release.notify_one();
        assert_eq!(slow.await.unwrap().unwrap().status(), http::StatusCode::OK);
        assert_eq!(gate.in_flight(), 0);
        let r = svc.ready().await.unwrap().call(get("/v1/maps")).await.unwrap();
        assert_eq!(r.status(), http::StatusCode::OK, "the permit came back");
    }

    #[tokio::test]
    async fn a_request_that_waits_less_than_queue_wait_gets_its_turn() {
        let release = Arc::new(tokio::sync::Notify::new());
        let gate = Gate::new(1, Duration::from_secs(60));
        let layer = Layer { gate: gate.clone(), refuse: refuse_text };
        let svc = tower::Layer::layer(&layer, held(release.clone()));
        let slow = tokio::spawn(svc.clone().oneshot(get("/slow")));
        while gate.in_flight() == 0 {
            tokio::task::yield_now().await;
        }
        let queued = tokio::spawn(svc.clone().oneshot(get("/v1/maps")));
        release.notify_one();
        assert_eq!(slow.await.unwrap().unwrap().status(), http::StatusCode::OK);
        assert_eq!(queued.await.unwrap().unwrap().status(), http::StatusCode::OK);
        assert_eq!(gate.refused(), 0);
    }
}
