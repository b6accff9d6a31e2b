//! LiDAR encoders: a point cloud becomes the Scan Context matrix of every channel its
//! encoder fills and, with `local_features`, FPFH keypoints and descriptors. The maths
//! is `verify::scan_context` and `verify::fpfh`; this file runs it on the encoder pool,
//! where clouds and images share one bounded queue.

use super::{EncodeError, Encoded, Encoders, Slots};
use crate::model::{Invalid, LidarEncoder, LidarSurface, LocalFeatures, MapSchema, PointCloud};
use crate::verify::{fpfh, scan_context};
use std::sync::atomic::Ordering;
use std::time::Instant;

/// What one cloud (`field` in errors) gives for `schema`'s LiDAR encoders that `wanted`
/// accepts. A cloud with no finite point in an encoder's range is refused: its matrix
/// would be all zeros, at distance 1 from everything, and match nothing.
pub fn encode_cloud(
    schema: &MapSchema,
    field: &str,
    cloud: &PointCloud,
    wanted: &dyn Fn(&LidarEncoder) -> bool,
) -> Result<Encoded, EncodeError> {
    let mut out = Encoded::default();
    for enc in schema.lidar_encoders.iter().filter(|e| wanted(e)) {
        let sc = scan_context::descriptor(&cloud.points, &enc.scan_context());
        if sc.iter().all(|v| *v == 0.0) {
            return Err(Invalid::new(
                format!("{field}.points"),
                format!(
                    "has no finite point within {} m of the sensor (encoder {:?}'s max_range_m); a cloud is in the sensor frame, in metres",
                    enc.max_range_m, enc.name
                ),
            )
            .into());
        }
        for c in schema.channels.iter().filter(|c| c.encoder == enc.name) {
            out.globals.insert(c.name.clone(), sc.clone());
        }
        if enc.local_features {
            let d = fpfh::describe(&cloud.points, &enc.fpfh());
            out.lidar =
                Some(LocalFeatures { keypoints: d.keypoints, descriptors: d.descriptors, ..LocalFeatures::default() });
            out.surface = Some(LidarSurface { points: d.surface, normals: d.normals });
        }
    }
    Ok(out)
}

impl Encoders {
    /// [`encode_cloud`] on each of `jobs` (`(field, cloud)`), in parallel on the encoder
    /// pool; refused (RESOURCE_EXHAUSTED) when the queue is full, as images are.
    pub fn encode_clouds(
        &self,
        schema: &MapSchema,
        jobs: &[(String, &PointCloud)],
        wanted: &(dyn Fn(&LidarEncoder) -> bool + Sync),
    ) -> Result<Vec<Encoded>, EncodeError> {
        use rayon::prelude::*;
        let queued = self.queued.fetch_add(jobs.len(), Ordering::SeqCst);
        let _slots = Slots(&self.queued, jobs.len());
        if queued > 0 && queued + jobs.len() > self.config.max_queued {
            return Err(EncodeError::Busy(format!(
                "{queued} images or clouds are being encoded and this request brings {} clouds (the queue holds {}); retry with backoff, or send descriptors",
                jobs.len(),
                self.config.max_queued
            )));
        }
        self.pool.install(|| {
            jobs.par_iter()
                .map(|(field, cloud)| {
                    let started = Instant::now();
                    let out = encode_cloud(schema, field, cloud, wanted);
                    self.clouds.fetch_add(1, Ordering::Relaxed);
                    self.cloud_ns.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
                    out
                })
                .collect()
        })
    }

    /// (clouds encoded, seconds spent on them) since start, for `/metrics`.
    pub fn cloud_stats(&self) -> (u64, f64) {
        (self.clouds.load(Ordering::Relaxed), self.cloud_ns.load(Ordering::Relaxed) as f64 * 1e-9)
    }
}
