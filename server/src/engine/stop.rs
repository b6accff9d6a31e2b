//! When a query must give up, checked between candidates.

use super::error::{Error, Result};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

/// When a query must give up: the client's deadline (gRPC `grpc-timeout`), and a flag the
/// adapter sets when the client goes away. The engine adds its own `query_timeout`.
#[derive(Clone, Debug, Default)]
pub struct Stop {
    pub deadline: Option<Instant>,
    pub cancelled: Option<Arc<AtomicBool>>,
}

impl Stop {
    /// Err once the query should stop; checked between candidates, so the work done
    /// past it is at most one candidate per pool thread.
    pub(super) fn check(&self) -> Result<()> {
        if self.cancelled.as_ref().is_some_and(|c| c.load(Ordering::Relaxed)) {
            return Err(Error::Cancelled);
        }
        if self.deadline.is_some_and(|d| Instant::now() >= d) {
            return Err(Error::DeadlineExceeded(
                "the query ran past its deadline (the client's, or the server's query_timeout_s) and was stopped; ask for fewer candidates or keypoints".into(),
            ));
        }
        Ok(())
    }
}
