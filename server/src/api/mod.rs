//! The two faces of one engine: gRPC for SLAM frontends, REST for operators. Only this
//! module knows tonic, axum or JSON; it converts, maps errors to status codes, records
//! metrics, and moves every engine call off the async workers.

pub mod admission;
pub mod convert;
pub mod convert_closures;
mod error;
pub mod grpc;
pub mod http;
pub mod openapi;
mod page;
mod shared;
mod snapshots;
mod watch;

pub use error::{status, ApiError, Code};
pub use shared::{CancelOnDrop, Shared, StreamAuth, MAX_EXPORTS, MAX_STREAMS_PER_CONNECTION};
