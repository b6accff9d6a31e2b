//! Retention in the redb backend: idempotency keys and log entries past their count or
//! age are dropped, each in one durable transaction, after a read transaction has shown
//! there is something to drop (the periodic check usually finds nothing).

use super::tables::{be, corrupt, decode, Names, HEADERS};
use super::RedbStore;
use crate::store::records::{EventRecord, HeaderRecord};
use crate::store::{MapRef, Result};
use redb::{ReadableTable, ReadableTableMetadata};

impl RedbStore {
    pub(super) fn drop_batches(&self, at: MapRef<'_>, older_than_ns: i64, keep: usize) -> Result<usize> {
        let map = at.name;
        let gone = {
            let tx = self.read()?;
            match tx.open_table(Names::of(map).batches()) {
                Ok(t) if t.len().map_err(be)? as usize > keep => {}
                Ok(_) | Err(redb::TableError::TableDoesNotExist(_)) => return Ok(0),
                Err(e) => return Err(be(e)),
            }
            let keys = super::read::batches_of(&tx, map)?.into_iter().map(|b| (b.time_ns, b.key)).collect();
            crate::store::batch_keys_to_drop(keys, older_than_ns, keep)
        };
        if gone.is_empty() {
            return Ok(0);
        }
        let d = self.begin_durable()?;
        Self::check_uid(&d.tx, at)?;
        {
            let mut table = d.tx.open_table(Names::of(map).batches()).map_err(be)?;
            for k in &gone {
                table.remove(k.as_str()).map_err(be)?;
            }
        }
        d.commit()?;
        Ok(gone.len())
    }

    pub(super) fn drop_events(&self, at: MapRef<'_>, below_seq: u64, older_than_ns: i64) -> Result<u64> {
        let map = at.name;
        let drop_it = |seq: u64, time_ns: i64| seq < below_seq || (time_ns != 0 && time_ns < older_than_ns);
        {
            // The once-a-minute age check mostly finds nothing to drop: answer that from a
            // read transaction, without taking the writer slot and an fsync.
            let tx = self.read()?;
            let n = Names::of(map);
            let events = tx.open_table(n.events()).map_err(be)?;
            let oldest = events.first().map_err(be)?;
            match oldest {
                Some((k, v)) => {
                    let rec: EventRecord = decode(map, "event", v.value())?;
                    if !drop_it(k.value(), rec.time_ns) {
                        return Ok(k.value());
                    }
                }
                None => {
                    let headers = tx.open_table(HEADERS).map_err(be)?;
                    let h = headers.get(map).map_err(be)?;
                    let header: HeaderRecord = match h {
                        Some(v) => decode(map, "header", v.value())?,
                        None => return Err(corrupt(map, "header", "missing")),
                    };
                    return Ok(header.last_seq.saturating_add(1));
                }
            }
        }
        let d = self.begin_durable()?;
        let tx = &d.tx;
        Self::check_uid(tx, at)?;
        let mut header = Self::header(tx, map)?;
        let mut first = None;
        {
            let mut events = tx.open_table(Names::of(map).events()).map_err(be)?;
            let mut delta = 0i64;
            loop {
                let Some((seq, len, time_ns)) = events
                    .first()
                    .map_err(be)?
                    .map(|(k, v)| {
                        let rec: Result<EventRecord> = decode(map, "event", v.value());
                        rec.map(|r| (k.value(), v.value().len(), r.time_ns))
                    })
                    .transpose()?
                else {
                    break;
                };
                if drop_it(seq, time_ns) {
                    events.remove(seq).map_err(be)?;
                    delta -= 8 + len as i64;
                } else {
                    first = Some(seq);
                    break;
                }
            }
            header.bytes = header.bytes.saturating_add_signed(delta);
        }
        Self::put_header(tx, map, &header)?;
        d.commit()?;
        Ok(first.unwrap_or(header.last_seq.saturating_add(1)))
    }
}
