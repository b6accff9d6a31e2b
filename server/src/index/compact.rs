//! Reclaiming an HNSW index's dead rows. A graph's nodes are row numbers, so a removed
//! row stays (marked dead) and a replaced one is appended anew; a fleet that retires old
//! places would grow the index with every add. Once dead rows pass
//! [`COMPACT_DEAD_SHARE`] (and [`COMPACT_MIN_DEAD`]), the live rows are copied under the
//! map's read lock, a fresh index is built and fully linked from them off any lock, and
//! it replaces the old one under a brief write lock, with the changes made meanwhile
//! (logged by id) replayed onto it. Queries use the old index until then; memory for
//! the copy is the live rows and their graph, once, while it is built.

use super::{FlatIndex, DEAD};
use crate::model::{IndexSpec, Metric};
use crate::sync::Locked;

/// Dead rows' share of an HNSW index past which it is rebuilt from its live rows.
pub const COMPACT_DEAD_SHARE: f64 = 0.25;
/// ... and no rebuild for fewer dead rows than this.
pub const COMPACT_MIN_DEAD: usize = 4096;

/// The live rows of an index, cut for a rebuild.
pub struct CompactJob {
    dim: usize,
    metric: Metric,
    spec: IndexSpec,
    ids: Vec<u64>,
    /// Rows as stored (already normalised for cosine).
    data: Vec<f32>,
}

impl FlatIndex {
    /// Rows of a graph index that no place holds any more.
    pub fn dead_rows(&self) -> usize {
        if self.ann.is_some() {
            self.ids.len() - self.row_of.len()
        } else {
            0
        }
    }

    /// A rebuild of the live rows when the dead ones are past the threshold and none is
    /// in flight; taken under the map's read lock (writers wait while the rows are copied),
    /// from when on every change is logged for [`FlatIndex::install_compacted`].
    pub fn compact_job(&self) -> Option<CompactJob> {
        let ann = self.ann.as_ref()?;
        let dead = self.dead_rows();
        if dead < COMPACT_MIN_DEAD || (dead as f64) < COMPACT_DEAD_SHARE * self.ids.len() as f64 {
            return None;
        }
        let mut log = self.compacting.locked();
        if log.is_some() {
            return None;
        }
        *log = Some(Vec::new());
        let (mut ids, mut data) =
            (Vec::with_capacity(self.row_of.len()), Vec::with_capacity(self.row_of.len() * self.dim));
        for (r, &id) in self.ids.iter().enumerate() {
            if id != DEAD {
                ids.push(id);
                data.extend_from_slice(&self.data[r * self.dim..(r + 1) * self.dim]);
            }
        }
        Some(CompactJob { dim: self.dim, metric: self.metric, spec: ann.spec, ids, data })
    }

    /// Puts a rebuilt index in this one's place, replaying the changes logged since its
    /// job was cut; returns the old index, for the caller to free outside its lock.
    /// `None` (nothing changed) when no job is in flight.
    pub fn install_compacted(&mut self, mut built: FlatIndex) -> Option<FlatIndex> {
        let mut changed = self.compacting.get_mut().unwrap_or_else(|e| e.into_inner()).take()?;
        changed.sort_unstable();
        changed.dedup();
        for id in changed {
            match self.row_of.get(&id) {
                Some(&r) => {
                    let row = self.data[r * self.dim..(r + 1) * self.dim].to_vec();
                    built.append_stable(id, &row);
                }
                None => {
                    built.remove(id);
                }
            }
        }
        // A link job running on this index goes on with the new one.
        if let (Some(old), Some(new)) = (&self.ann, &built.ann) {
            new.take_claim_of(old);
        }
        Some(std::mem::replace(self, built))
    }

    /// Forgets a rebuild whose job could not run: the next write may cut another.
    pub fn abandon_compaction(&mut self) {
        *self.compacting.get_mut().unwrap_or_else(|e| e.into_inner()) = None;
    }

    /// Records a change for a rebuild in flight.
    pub(super) fn log_change(&mut self, id: u64) {
        if let Some(log) = self.compacting.get_mut().unwrap_or_else(|e| e.into_inner()) {
            log.push(id);
        }
    }
}

impl CompactJob {
    /// The live rows as a fresh index, every row linked (on the link pool, `threads` wide).
    pub fn build(self, threads: usize) -> FlatIndex {
        let mut ix = FlatIndex::with_index(self.dim, self.metric, &self.spec);
        for (id, row) in self.ids.iter().zip(self.data.chunks_exact(self.dim)) {
            ix.append_stable(*id, row);
        }
        while ix.ann_step(threads) > 0 {}
        ix
    }
}
