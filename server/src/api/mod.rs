//! The two faces of one engine: gRPC for SLAM frontends, REST for operators. Only this
//! module knows tonic, axum or JSON; it converts, maps errors to status codes, records
//! metrics, and moves every engine call off the async workers.

pub mod convert;
pub mod grpc;
pub mod http;

use crate::auth::{self, AuthError, Identity};
use crate::engine::{self, Engine};
use crate::metrics::Metrics;
use std::sync::Arc;
use std::time::Instant;

/// What both adapters share.
#[derive(Clone)]
pub struct Shared {
    pub engine: Arc<Engine>,
    pub metrics: Arc<Metrics>,
    /// SHA-256 of the admin token; `None` means auth is off.
    pub admin_hash: Option<[u8; 32]>,
}

/// A status code the two surfaces agree on (gRPC names; HTTP numbers follow CONTRACT.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Code {
    Ok,
    InvalidArgument,
    NotFound,
    AlreadyExists,
    FailedPrecondition,
    PermissionDenied,
    Unauthenticated,
    ResourceExhausted,
    Unimplemented,
    OutOfRange,
    Internal,
}

impl Code {
    pub fn name(self) -> &'static str {
        match self {
            Code::Ok => "OK",
            Code::InvalidArgument => "INVALID_ARGUMENT",
            Code::NotFound => "NOT_FOUND",
            Code::AlreadyExists => "ALREADY_EXISTS",
            Code::FailedPrecondition => "FAILED_PRECONDITION",
            Code::PermissionDenied => "PERMISSION_DENIED",
            Code::Unauthenticated => "UNAUTHENTICATED",
            Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
            Code::Unimplemented => "UNIMPLEMENTED",
            Code::OutOfRange => "OUT_OF_RANGE",
            Code::Internal => "INTERNAL",
        }
    }
}

/// An error ready for either surface.
#[derive(Debug)]
pub struct ApiError {
    pub code: Code,
    pub message: String,
}

impl ApiError {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        ApiError { code, message: message.into() }
    }
}

impl From<engine::Error> for ApiError {
    fn from(e: engine::Error) -> Self {
        use engine::Error as E;
        let code = match &e {
            E::Invalid(_) => Code::InvalidArgument,
            E::NotFound(_) => Code::NotFound,
            E::AlreadyExists(_) => Code::AlreadyExists,
            E::FailedPrecondition(_) => Code::FailedPrecondition,
            E::PermissionDenied(_) => Code::PermissionDenied,
            E::Unimplemented(_) => Code::Unimplemented,
            E::OutOfRange(_) => Code::OutOfRange,
            E::Store(_) => Code::Internal,
        };
        if code == Code::Internal {
            tracing::error!(error = %e, "internal error");
        }
        ApiError::new(code, e.to_string())
    }
}

impl From<AuthError> for ApiError {
    fn from(e: AuthError) -> Self {
        match e {
            AuthError::Unauthenticated(m) => ApiError::new(Code::Unauthenticated, m),
            AuthError::PermissionDenied(m) => ApiError::new(Code::PermissionDenied, m),
        }
    }
}

impl From<crate::model::Invalid> for ApiError {
    fn from(e: crate::model::Invalid) -> Self {
        ApiError::new(Code::InvalidArgument, e.to_string())
    }
}

impl Shared {
    /// Runs `f` on the blocking pool and records the outcome under `surface`/`method`.
    pub async fn call<T, F>(&self, surface: &'static str, method: &str, f: F) -> Result<T, ApiError>
    where
        T: Send + 'static,
        F: FnOnce(&Engine) -> Result<T, ApiError> + Send + 'static,
    {
        let started = Instant::now();
        let engine = self.engine.clone();
        let result = match tokio::task::spawn_blocking(move || f(&engine)).await {
            Ok(r) => r,
            Err(e) => {
                tracing::error!(error = %e, method, "request handler panicked");
                Err(ApiError::new(Code::Internal, "the request failed inside the server; see its log"))
            }
        };
        let code = result.as_ref().map_or_else(|e| e.code, |_| Code::Ok);
        self.metrics.observe(surface, method, code.name(), started.elapsed());
        result
    }

    /// Who holds this `authorization` header value. Robot tokens are checked against the
    /// stored hash of their secret (a store read, so it runs on the blocking pool).
    pub async fn identify(&self, header: Option<&str>) -> Result<Identity, ApiError> {
        let Some(admin) = self.admin_hash else { return Ok(Identity::Open) };
        let token = auth::bearer(header)?;
        if auth::constant_time_eq(&auth::hash(token.as_bytes()), &admin) {
            return Ok(Identity::Admin);
        }
        let bad = || ApiError::new(Code::Unauthenticated, "unknown or revoked token");
        let (map, robot_id, secret) = auth::parse_robot_token(token).ok_or_else(bad)?;
        let engine = self.engine.clone();
        let (m, r) = (map.clone(), robot_id.clone());
        let stored = tokio::task::spawn_blocking(move || engine.robot_secret_hash(&m, &r))
            .await
            .map_err(|_| ApiError::new(Code::Internal, "token check failed"))?;
        match stored {
            Ok(Some(h)) if auth::constant_time_eq(&auth::hash(&secret), &h) => Ok(Identity::Robot { map, robot_id }),
            Ok(_) | Err(engine::Error::NotFound(_)) => Err(bad()),
            Err(e) => Err(e.into()),
        }
    }

    /// Gauges appended to `/metrics`.
    pub fn render_metrics(&self) -> String {
        let mem = self.engine.memory_summary();
        self.metrics.render(&[
            ("placedb_places", "Places held across all maps.", mem.places as f64),
            ("placedb_vector_bytes", "Bytes of global descriptors held in memory.", mem.vector_bytes as f64),
            ("placedb_process_resident_bytes", "Resident memory of the server process.", resident_bytes()),
        ])
    }
}

/// Resident set size from /proc (Linux); 0 where unavailable.
fn resident_bytes() -> f64 {
    let pages = std::fs::read_to_string("/proc/self/statm")
        .ok()
        .and_then(|s| s.split_whitespace().nth(1).and_then(|v| v.parse::<f64>().ok()));
    pages.map_or(0.0, |p| p * 4096.0)
}
