//! Retrying a batch safely: [`Client::add_places_idempotent`] sends the batch with a
//! fresh idempotency key and retries it, with the same key, while the outcome is
//! unknown. The server then stores it once however many tries reach it.

use crate::{pb, Client, Error};
use std::hash::{BuildHasher, Hasher};
use std::time::Duration;

/// Tries in all, and the first pause between them (doubled each time).
pub const ATTEMPTS: usize = 6;
pub const FIRST_BACKOFF: Duration = Duration::from_millis(100);

/// A key no other batch will have: 128 random bits (std's per-process random hash keys,
/// mixed with the time and a counter), as 32 hex digits.
pub fn fresh_key() -> String {
    static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
    let word = |salt: u64| {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_u64(salt);
        h.write_u64(n);
        h.write_u128(nanos);
        h.finish()
    };
    format!("{:016x}{:016x}", word(1), word(2))
}

/// Whether a failed call may have been applied: the server or the link failed after the
/// request left (CONTRACT.md, "What a failed write means"). Overload is retried too: it
/// is refused before any work, so retrying it is always safe.
pub fn outcome_unknown_or_busy(e: &Error) -> bool {
    use tonic::Code::*;
    match e {
        Error::Status(s) => matches!(s.code(), Unavailable | DeadlineExceeded | Internal | Unknown | ResourceExhausted),
        Error::Io(_) => true,
        _ => false,
    }
}

impl Client {
    /// `AddPlaces` with `idempotency_key` set.
    pub async fn add_places_keyed(
        &self,
        map: &str,
        places: Vec<pb::Place>,
        key: &str,
    ) -> Result<pb::AddPlacesResponse, Error> {
        let req = pb::AddPlacesRequest { map: map.to_string(), places, idempotency_key: key.to_string() };
        Ok(self.raw().add_places(self.request(req)).await?.into_inner())
    }

    /// Adds a batch under a fresh idempotency key, retrying with the same key (up to
    /// [`ATTEMPTS`] tries, backing off from [`FIRST_BACKOFF`]) while the outcome is
    /// unknown or the server is busy: the batch is stored once, and the answer is the
    /// one its first successful try got. Other errors come back at once.
    pub async fn add_places_idempotent(
        &self,
        map: &str,
        places: Vec<pb::Place>,
    ) -> Result<pb::AddPlacesResponse, Error> {
        let key = fresh_key();
        let mut pause = FIRST_BACKOFF;
        for _ in 1..ATTEMPTS {
            match self.add_places_keyed(map, places.clone(), &key).await {
                Err(e) if outcome_unknown_or_busy(&e) => {
                    tokio::time::sleep(pause).await;
                    pause *= 2;
                }
                done => return done,
            }
        }
        self.add_places_keyed(map, places, &key).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_fresh_and_fit_the_limit() {
        let keys: std::collections::HashSet<String> = (0..1000).map(|_| fresh_key()).collect();
        assert_eq!(keys.len(), 1000);
        assert!(keys.iter().all(|k| k.len() == 32));
    }

    #[test]
    fn only_unknown_outcomes_and_overload_are_retried() {
        let status = |c| Error::Status(tonic::Status::new(c, "x"));
        assert!(outcome_unknown_or_busy(&status(tonic::Code::Unavailable)));
        assert!(outcome_unknown_or_busy(&status(tonic::Code::Internal)));
        assert!(!outcome_unknown_or_busy(&status(tonic::Code::InvalidArgument)));
        assert!(!outcome_unknown_or_busy(&status(tonic::Code::FailedPrecondition)));
    }
}
