//! LiDAR encoders (the proto's `LidarEncoder`): weight-free, so declared in the schema
//! alone. A Scan Context channel stores the whole `rings × sectors` matrix as its global
//! descriptor, because the column-shift re-rank needs it; its index holds only the ring
//! key (each ring's mean), the rotation-invariant vector the paper's first phase
//! searches. `index_dim` / `index_key` are the one place that difference lives.

use placedb_verify::{fpfh::FpfhParams, scan_context::ScanContextParams};

/// Which descriptor a LiDAR encoder computes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum LidarEncoderKind {
    #[default]
    ScanContext,
}

/// A LiDAR encoder declaration; zero fields mean the defaults ([`LidarEncoder::with_defaults`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LidarEncoder {
    pub name: String,
    pub kind: LidarEncoderKind,
    pub rings: usize,
    pub sectors: usize,
    pub max_range_m: f64,
    /// FPFH at keypoints becomes the place's LiDAR local features.
    pub local_features: bool,
    pub sensor_height_m: f64,
    pub voxel_m: f64,
    pub keypoint_voxel_m: f64,
    pub normal_radius_m: f64,
    pub feature_radius_m: f64,
    pub max_keypoints: usize,
}

impl LidarEncoder {
    /// Zero fields replaced by the paper's Scan Context (20 × 60, 80 m, 2 m sensor
    /// height) and `FpfhParams::default()`, so a stored schema says what runs.
    pub fn with_defaults(mut self) -> Self {
        let (sc, f) = (ScanContextParams::default(), FpfhParams::default());
        let or = |v: f64, d: f64| if v == 0.0 { d } else { v };
        let or_n = |v: usize, d: usize| if v == 0 { d } else { v };
        self.rings = or_n(self.rings, sc.rings);
        self.sectors = or_n(self.sectors, sc.sectors);
        self.max_range_m = or(self.max_range_m, sc.max_range_m);
        self.sensor_height_m = or(self.sensor_height_m, sc.height_offset_m);
        self.voxel_m = or(self.voxel_m, f.voxel_m);
        self.keypoint_voxel_m = or(self.keypoint_voxel_m, f.keypoint_voxel_m);
        self.normal_radius_m = or(self.normal_radius_m, f.normal_radius_m);
        self.feature_radius_m = or(self.feature_radius_m, f.feature_radius_m);
        self.max_keypoints = or_n(self.max_keypoints, f.max_keypoints);
        self
    }

    pub fn scan_context(&self) -> ScanContextParams {
        ScanContextParams {
            rings: self.rings,
            sectors: self.sectors,
            max_range_m: self.max_range_m,
            height_offset_m: self.sensor_height_m,
        }
    }

    pub fn fpfh(&self) -> FpfhParams {
        FpfhParams {
            voxel_m: self.voxel_m,
            keypoint_voxel_m: self.keypoint_voxel_m,
            normal_radius_m: self.normal_radius_m,
            feature_radius_m: self.feature_radius_m,
            max_keypoints: self.max_keypoints,
        }
    }
}

/// A LiDAR scan in the sensor frame (the proto's `PointCloud`); never stored.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// x, y, z per point, row-major.
    pub points: Vec<f32>,
    /// One per point, or none.
    pub intensity: Vec<f32>,
}

/// A query scan's dense surface (FPFH's support points with their normals, sensor
/// frame): verified LiDAR transforms are refined against it (`verify::icp`).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LidarSurface {
    pub points: Vec<[f64; 3]>,
    pub normals: Vec<[f64; 3]>,
}

impl PointCloud {
    pub fn is_empty(&self) -> bool {
        self.points.is_empty() && self.intensity.is_empty()
    }
}
