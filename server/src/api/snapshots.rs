//! Snapshot chunks as both faces stream them: an export run on the blocking pool behind
//! a bounded channel, and an upload spooled chunk by chunk before its import.

use super::{ApiError, Code, Shared};
use crate::engine::snapshot::{ChunkWriter, Spool};
use std::pin::Pin;
use tokio_stream::Stream;

/// A snapshot file as it is produced, chunk by chunk (shared with the REST face).
pub type Chunks = Pin<Box<dyn Stream<Item = Result<Vec<u8>, ApiError>> + Send>>;

/// Appends `data` to the spool on the blocking pool. Without a spool, first refuses
/// the name `map` if it cannot be imported into, then opens one.
pub async fn spool_chunk(shared: &Shared, spool: Option<Spool>, map: &str, data: Vec<u8>) -> Result<Spool, ApiError> {
    let (engine, map) = (shared.engine.clone(), map.to_string());
    tokio::task::spawn_blocking(move || -> Result<Spool, ApiError> {
        let mut spool = match spool {
            Some(s) => s,
            None => {
                engine.check_import_name(&map)?;
                engine.spool()?
            }
        };
        spool.write(&data)?;
        Ok(spool)
    })
    .await
    .map_err(|_| ApiError::new(Code::Internal, "spooling the snapshot failed; see the server log"))?
}

/// Runs an export on the blocking pool, its chunks passed through a bounded channel
/// (never the whole file in memory). Resolves once the first chunk, or the error that
/// came before any, is there, so a refused export is an ordinary error answer.
pub async fn export_chunks(
    shared: &Shared,
    surface: &'static str,
    method: &'static str,
    map: String,
) -> Result<Chunks, ApiError> {
    let slot = Shared::stream_slot(&shared.export_streams, "exports", "exports at once", super::MAX_EXPORTS)?;
    let (tx, mut rx) = tokio::sync::mpsc::channel::<Result<Vec<u8>, ApiError>>(4);
    let s = shared.clone();
    tokio::spawn(async move {
        let _slot = slot;
        let errors = tx.clone();
        let done = s
            .call(surface, method, move |e| {
                let mut out = ChunkWriter::new(|chunk| tx.blocking_send(Ok(chunk)).is_ok());
                e.export_map(&map, &mut out)?;
                Ok(())
            })
            .await;
        if let Err(e) = done {
            let _ = errors.send(Err(e)).await;
        }
    });
    match rx.recv().await {
        Some(Ok(first)) => {
            let rest = tokio_stream::wrappers::ReceiverStream::new(rx);
            Ok(Box::pin(tokio_stream::StreamExt::chain(tokio_stream::once(Ok(first)), rest)))
        }
        Some(Err(e)) => Err(e),
        None => Err(ApiError::new(Code::Internal, "the export ended without data; see the server log")),
    }
}
