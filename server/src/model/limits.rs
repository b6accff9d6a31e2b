//! The size caps a request is checked against (`[limits]` in the config file).

use super::Invalid;

/// Caps on sizes, so a typo or a hostile client cannot make the server allocate without bound.
#[derive(Clone, Debug)]
pub struct Limits {
    pub max_dim: usize,
    pub max_channels: usize,
    pub max_name_len: usize,
    pub max_k: usize,
    pub max_candidates: usize,
    pub max_local_rows: usize,
    pub max_superfeatures: usize,
    pub max_labels: usize,
    /// Robot and session ids, label keys and values, `Pose.frame`, filter entries.
    pub max_string_len: usize,
    /// Entries in each of a query filter's `robots`, `exclude_robots`, `sessions`.
    pub max_filter_values: usize,
    /// Re-ranking work a query may ask for: its local rows (keypoints or Super-features,
    /// all modalities) times its candidates. With `max_local_rows` on the stored side it
    /// bounds the matching a query can cause; `query_timeout_s` bounds the time.
    pub max_rerank_rows: usize,
    /// Places in one AddPlaces (or a REST add): what a single request may make the
    /// server decode, validate, stage and index at once.
    pub max_batch_places: usize,
    /// Ids in one DeletePlaces.
    pub max_delete_ids: usize,
    /// Points in one `PointCloud` (a 128-beam spinning LiDAR returns ~260 000 a sweep).
    pub max_cloud_points: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_dim: 4096,
            max_channels: 16,
            max_name_len: 128,
            max_k: 1000,
            max_candidates: 1000,
            max_local_rows: 16_384,
            max_superfeatures: 4096,
            max_labels: 64,
            max_string_len: 256,
            max_filter_values: 256,
            max_rerank_rows: 100_000,
            max_batch_places: 10_000,
            max_delete_ids: 100_000,
            max_cloud_points: 300_000,
        }
    }
}

impl Limits {
    /// Refuses a batch of `n` places past `max_batch_places`, before any work on it.
    pub fn check_batch(&self, field: &str, n: usize) -> Result<(), Invalid> {
        if n > self.max_batch_places {
            return Err(Invalid::new(
                field,
                format!(
                    "has {n} places, the limit is {} (limits.max_batch_places); split the batch",
                    self.max_batch_places
                ),
            ));
        }
        Ok(())
    }

    /// Refuses a cloud that is not whole points, has more than `max_cloud_points` or
    /// intensities that do not match its points. Non-finite points are allowed (drivers
    /// mark missing returns so); the encoders skip them.
    pub fn check_cloud(&self, field: &str, c: &super::PointCloud) -> Result<(), Invalid> {
        if !c.points.len().is_multiple_of(3) {
            let n = c.points.len();
            return Err(Invalid::new(
                format!("{field}.points"),
                format!("has {n} values, not a multiple of 3 (x, y, z)"),
            ));
        }
        let n = c.points.len() / 3;
        if n > self.max_cloud_points {
            return Err(Invalid::new(
                format!("{field}.points"),
                format!("has {n} points, the limit is {} (limits.max_cloud_points)", self.max_cloud_points),
            ));
        }
        if !c.intensity.is_empty() && c.intensity.len() != n {
            let m = c.intensity.len();
            return Err(Invalid::new(
                format!("{field}.intensity"),
                format!("has {m} values for {n} points (one each, or none)"),
            ));
        }
        Ok(())
    }

    /// Refuses a delete of `n` ids past `max_delete_ids`.
    pub fn check_delete(&self, field: &str, n: usize) -> Result<(), Invalid> {
        if n > self.max_delete_ids {
            return Err(Invalid::new(
                field,
                format!("has {n} ids, the limit is {} (limits.max_delete_ids); split the delete", self.max_delete_ids),
            ));
        }
        Ok(())
    }
}
