//! proto ↔ model for the LiDAR parts: encoders and point clouds.

use super::{m, pb, Invalid};

pub fn lidar_encoders(v: Vec<pb::LidarEncoder>) -> Result<Vec<m::LidarEncoder>, Invalid> {
    v.into_iter()
        .enumerate()
        .map(|(i, e)| {
            let kind = match pb::LidarEncoderKind::try_from(e.kind) {
                Ok(pb::LidarEncoderKind::LidarScanContext) => m::LidarEncoderKind::ScanContext,
                Ok(pb::LidarEncoderKind::Unspecified) => {
                    return Err(Invalid::new(
                        format!("schema.lidar_encoders[{i}].kind"),
                        "is required (LIDAR_SCAN_CONTEXT)",
                    ))
                }
                Err(_) => {
                    return Err(Invalid::new(
                        format!("schema.lidar_encoders[{i}].kind"),
                        format!("unknown value {}", e.kind),
                    ))
                }
            };
            Ok(m::LidarEncoder {
                name: e.name,
                kind,
                rings: e.rings as usize,
                sectors: e.sectors as usize,
                max_range_m: e.max_range_m,
                local_features: e.local_features,
                sensor_height_m: e.sensor_height_m,
                voxel_m: e.voxel_m,
                keypoint_voxel_m: e.keypoint_voxel_m,
                normal_radius_m: e.normal_radius_m,
                feature_radius_m: e.feature_radius_m,
                max_keypoints: e.max_keypoints as usize,
            })
        })
        .collect()
}

pub fn lidar_encoders_out(v: &[m::LidarEncoder]) -> Vec<pb::LidarEncoder> {
    v.iter()
        .map(|e| pb::LidarEncoder {
            name: e.name.clone(),
            kind: match e.kind {
                m::LidarEncoderKind::ScanContext => pb::LidarEncoderKind::LidarScanContext as i32,
            },
            rings: e.rings as u32,
            sectors: e.sectors as u32,
            max_range_m: e.max_range_m,
            local_features: e.local_features,
            sensor_height_m: e.sensor_height_m,
            voxel_m: e.voxel_m,
            keypoint_voxel_m: e.keypoint_voxel_m,
            normal_radius_m: e.normal_radius_m,
            feature_radius_m: e.feature_radius_m,
            max_keypoints: e.max_keypoints as u32,
        })
        .collect()
}

pub fn cloud(c: Option<pb::PointCloud>) -> m::PointCloud {
    c.map(|c| m::PointCloud { points: c.points, intensity: c.intensity }).unwrap_or_default()
}
