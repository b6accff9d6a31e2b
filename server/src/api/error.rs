//! The one error both faces answer with: a code (gRPC's names; the HTTP status each
//! maps to, `status`) and a message a person can act on. Engine and auth errors become
//! one here; a storage failure reaches the client as a generic message with an id.

use crate::auth::AuthError;
use crate::engine;
use axum::http::StatusCode;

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
    DeadlineExceeded,
    Cancelled,
    Internal,
    /// The shared database is unreachable for now: retry (HTTP 503).
    Unavailable,
    /// Another node kept changing the map faster than this write could catch up: retry.
    Aborted,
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
            Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
            Code::Cancelled => "CANCELLED",
            Code::Internal => "INTERNAL",
            Code::Unavailable => "UNAVAILABLE",
            Code::Aborted => "ABORTED",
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
            E::NotFound(_) | E::NoMap { .. } | E::NoPlace { .. } => Code::NotFound,
            E::AlreadyExists(_) => Code::AlreadyExists,
            E::FailedPrecondition(_) => Code::FailedPrecondition,
            E::PermissionDenied(_) => Code::PermissionDenied,
            E::Unimplemented(_) => Code::Unimplemented,
            E::OutOfRange(_) => Code::OutOfRange,
            E::ResourceExhausted(_) => Code::ResourceExhausted,
            E::DeadlineExceeded(_) => Code::DeadlineExceeded,
            E::Cancelled => Code::Cancelled,
            E::Unavailable(_) | E::OutcomeUnknown(_) => Code::Unavailable,
            E::Aborted(_) => Code::Aborted,
            E::Storage(_) | E::Internal(_) => Code::Internal,
        };
        if let E::Unavailable(_) | E::Aborted(_) | E::OutcomeUnknown(_) = &e {
            tracing::warn!(error = %e, "storage not available for this request");
            return ApiError::new(code, format!("{e}; retry with backoff"));
        }
        if let E::Storage(_) | E::Internal(_) = &e {
            // Backend text (paths, SQL, record keys) is for the operator, not the client:
            // the client gets an id to quote, the log has the full error under that id.
            let id = next_error_id();
            let what = if matches!(e, E::Storage(_)) { "internal storage error" } else { "internal error" };
            tracing::error!(error_id = id, error = %e, "{what}");
            return ApiError::new(code, format!("{what}; see the server log, error id {id}"));
        }
        if code == Code::Internal {
            tracing::error!(error = %e, "internal error");
        }
        ApiError::new(code, e.to_string())
    }
}

/// Ids that tie an answer's generic message to the log line with the full error.
fn next_error_id() -> u64 {
    static NEXT: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
    NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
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

/// The HTTP status each code is answered with (CONTRACT.md).
pub fn status(code: Code) -> StatusCode {
    match code {
        Code::Ok => StatusCode::OK,
        Code::InvalidArgument => StatusCode::BAD_REQUEST,
        Code::NotFound => StatusCode::NOT_FOUND,
        Code::AlreadyExists => StatusCode::CONFLICT,
        Code::FailedPrecondition => StatusCode::BAD_REQUEST,
        Code::PermissionDenied => StatusCode::FORBIDDEN,
        Code::Unauthenticated => StatusCode::UNAUTHORIZED,
        Code::ResourceExhausted => StatusCode::PAYLOAD_TOO_LARGE,
        Code::Unimplemented => StatusCode::NOT_IMPLEMENTED,
        Code::OutOfRange => StatusCode::BAD_REQUEST,
        Code::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
        // Nobody is left to read it; 408 is the nearest standard status.
        Code::Cancelled => StatusCode::REQUEST_TIMEOUT,
        Code::Internal => StatusCode::INTERNAL_SERVER_ERROR,
        Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        Code::Aborted => StatusCode::CONFLICT,
    }
}

#[cfg(test)]
mod store_error_tests {
    use super::*;
    use crate::store::StoreError;

    #[test]
    fn an_unreachable_shared_store_is_unavailable_and_retryable() {
        let e = ApiError::from(engine::Error::from(StoreError::Unavailable("postgres: connection closed".into())));
        assert_eq!((e.code, status(e.code).as_u16()), (Code::Unavailable, 503));
        assert!(e.message.contains("retry"), "{}", e.message);
        let c = ApiError::from(engine::Error::from(StoreError::Conflict("m".into())));
        assert_eq!(c.code, Code::Aborted);
    }

    #[test]
    fn store_errors_reach_clients_as_a_generic_message_with_an_id() {
        let secret = "/srv/placedb/data.redb: Input/output error (os error 5) at page 4711";
        let a = ApiError::from(engine::Error::from(StoreError::Backend(secret.into())));
        let b = ApiError::from(engine::Error::from(StoreError::Corrupt {
            map: "etna".into(),
            key: "place/7".into(),
            reason: secret.into(),
        }));
        for e in [&a, &b] {
            assert_eq!(e.code, Code::Internal);
            assert!(!e.message.contains("os error") && !e.message.contains("/srv"), "{}", e.message);
            assert!(!e.message.contains("place/7") && !e.message.contains("etna"), "{}", e.message);
            assert!(e.message.starts_with("internal storage error; see the server log, error id "), "{}", e.message);
        }
        let id = |e: &ApiError| e.message.rsplit(' ').next().unwrap().parse::<u64>().unwrap();
        assert_ne!(id(&a), id(&b), "each error gets its own id");
        // Other errors keep their text: it is about the request, not the server.
        let nf = ApiError::from(engine::Error::NotFound("map \"etna\" not found".into()));
        assert_eq!((nf.code, nf.message.as_str()), (Code::NotFound, "map \"etna\" not found"));
    }
}
