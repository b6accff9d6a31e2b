//! Re-ranking of the global stage's candidates by local features.

use super::{Engine, Error, Result};
use crate::model::{Hit, MapSchema, Query};

/// Global-only decision: `score = −global_distance`, a match when `score > θ`.
pub(super) fn decide_global(mut hits: Vec<Hit>, q: &Query) -> Vec<Hit> {
    if let Some(t) = q.params.threshold {
        hits.iter_mut().for_each(|h| h.is_match = h.score > t);
    }
    hits
}

pub(super) fn rerank(
    _engine: &Engine,
    _map: &str,
    _schema: &MapSchema,
    q: &Query,
    _hits: Vec<Hit>,
) -> Result<Vec<Hit>> {
    Err(Error::Unimplemented(format!("rerank {:?} is not implemented yet", q.rerank)))
}
