//! The engine's errors: what went wrong in the domain's terms where a caller acts on it
//! (`NoMap`, `NoPlace`, `OutcomeUnknown`, …), otherwise a kind and a message. `api/error.rs`
//! alone picks the gRPC code and the HTTP status; a store error becomes one here.

use crate::model::Invalid;
use crate::store::StoreError;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error(transparent)]
    Invalid(#[from] Invalid),
    /// No map of that name (never created, or deleted, maybe while the call waited).
    #[error("map {map:?} does not exist")]
    NoMap { map: String },
    /// No place of that id in the map.
    #[error("place {id} does not exist in map {map:?}")]
    NoPlace { map: String, id: u64 },
    #[error("{0}")]
    NotFound(String),
    #[error("{0}")]
    AlreadyExists(String),
    #[error("{0}")]
    FailedPrecondition(String),
    #[error("{0}")]
    PermissionDenied(String),
    #[error("{0}")]
    Unimplemented(String),
    #[error("{0}")]
    OutOfRange(String),
    #[error("{0}")]
    ResourceExhausted(String),
    #[error("{0}")]
    DeadlineExceeded(String),
    /// The client went away; nobody reads the answer.
    #[error("the client cancelled the request")]
    Cancelled,
    /// The store failed (an I/O error, a corrupt record); nothing of the request was
    /// applied. The text is for the operator's log, not the client.
    #[error("{0}")]
    Storage(String),
    /// The store cannot be reached now (a shared store restarting); retry later.
    #[error("{0}")]
    Unavailable(String),
    /// Another node kept writing the map first, however often this one caught up.
    #[error("{0}")]
    Aborted(String),
    /// A write that may or may not have been applied (its sync, or the commit's answer,
    /// was lost): a retry is safe with an idempotency key or explicit ids.
    #[error("{0}")]
    OutcomeUnknown(String),
    /// The server's own failure outside the store (the import spool, starting threads).
    #[error("{0}")]
    Internal(String),
}

impl From<StoreError> for Error {
    fn from(e: StoreError) -> Self {
        match e {
            StoreError::Unavailable(_) => Error::Unavailable(e.to_string()),
            StoreError::Conflict(_) => Error::Aborted(e.to_string()),
            StoreError::NoMap(map) => Error::NoMap { map },
            StoreError::Refused(_) => Error::ResourceExhausted(e.to_string()),
            StoreError::Backend(_) | StoreError::Corrupt { .. } => Error::Storage(e.to_string()),
        }
    }
}

impl Error {
    /// The failure of a write's step after which its outcome is unknown (its sync; a
    /// shared store's commit whose answer was lost).
    pub(crate) fn outcome_unknown(e: StoreError) -> Error {
        Error::OutcomeUnknown(format!(
            "{e}: the change may or may not have been applied; retry with the same idempotency_key or explicit ids"
        ))
    }
}

pub type Result<T> = std::result::Result<T, Error>;
