//! LiDAR encoders: a point cloud becomes the Scan Context matrix of every channel its
//! encoder fills and, with `local_features`, FPFH keypoints and descriptors. The maths
//! is `verify::scan_context` and `verify::fpfh`; this file runs it on the encoder pool,
//! where clouds and images share one bounded queue.

use super::{EncodeError, Encoded, Encoders, Slots};
use crate::model::{Invalid, LidarEncoder, LidarSurface, LocalFeatures, MapSchema, PointCloud};
use placedb_verify::{fpfh, scan_context};
use std::sync::atomic::Ordering;
use std::time::Instant;

/// Voxels a cloud's FPFH support may have: the normals and histograms cost grows with
/// it (a 32-beam scan at the default 1 m voxel has ~6 000; at 0.25 m ~25 000).
pub const MAX_SUPPORT: usize = 60_000;

/// What one cloud (`field` in errors) gives for `schema`'s LiDAR encoders that `wanted`
/// accepts; FPFH (a `local_features` encoder's) only when `locals`. A cloud with no point
/// binned by an encoder is refused: its matrix would be all zeros, at distance 1 from
/// everything, and match nothing.
pub fn encode_cloud(
    schema: &MapSchema,
    field: &str,
    cloud: &PointCloud,
    locals: bool,
    wanted: &dyn Fn(&LidarEncoder) -> bool,
) -> Result<Encoded, EncodeError> {
    let mut out = Encoded::default();
    for enc in schema.lidar_encoders.iter().filter(|e| wanted(e)) {
        let sc = scan_context::descriptor(&cloud.points, &enc.scan_context());
        if sc.iter().all(|v| *v == 0.0) {
            let msg = format!(
                "has no finite point within {} m of the sensor and above {} m below it (encoder {:?}'s max_range_m, sensor_height_m); a cloud is in the sensor frame, in metres",
                enc.max_range_m, enc.sensor_height_m, enc.name
            );
            return Err(Invalid::new(format!("{field}.points"), msg).into());
        }
        for c in schema.channels.iter().filter(|c| c.encoder == enc.name) {
            out.globals.insert(c.name.clone(), sc.clone());
        }
        if enc.local_features && locals {
            // Within the encoder's range only: far or stray points would only grow the grids.
            let r2 = (enc.max_range_m * enc.max_range_m) as f32;
            let near: Vec<f32> = (cloud.points.chunks_exact(3))
                .filter(|p| p.iter().all(|c| c.is_finite()) && p[0] * p[0] + p[1] * p[1] + p[2] * p[2] <= r2)
                .flatten()
                .copied()
                .collect();
            let support = fpfh::voxel_downsample(&near, enc.voxel_m);
            if support.len() > MAX_SUPPORT {
                let msg = format!(
                    "has {} voxels of {} m within range, more than the {MAX_SUPPORT} FPFH takes; raise encoder {:?}'s voxel_m",
                    support.len(),
                    enc.voxel_m,
                    enc.name
                );
                return Err(Invalid::new(format!("{field}.points"), msg).into());
            }
            let d = fpfh::describe_support(support, &enc.fpfh());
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
        locals: bool,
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
                    let out = encode_cloud(schema, field, cloud, locals, wanted);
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
