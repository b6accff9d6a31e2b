//! The checks of a schema's encoder declarations that need no model file (the engine
//! runs the models at CreateMap, `encode::Encoders::check`), and the LiDAR encoders'.

use super::{check_name, check_string};
use crate::model::{Invalid, Limits, MapSchema, Metric};

/// The default `min_matches_lidar` of a map whose LiDAR features are FPFH (at most 512
/// keypoints a scan, of which a revisit matches a few dozen).
pub const FPFH_MIN_MATCHES: u32 = 12;

impl MapSchema {
    /// The encoder declarations on their own (the models are checked by the engine).
    pub(super) fn validate_encoders(&self, limits: &Limits) -> Result<(), Invalid> {
        const MAX_ENCODERS: usize = 8;
        const MAX_SIDE: usize = 4096;
        if self.encoders.len() > MAX_ENCODERS {
            return Err(Invalid::new(
                "schema.encoders",
                format!("has {}, the limit is {MAX_ENCODERS}", self.encoders.len()),
            ));
        }
        for (i, e) in self.encoders.iter().enumerate() {
            let f = |name: &str| format!("schema.encoders[{i}].{name}");
            check_name(&f("name"), &e.name, limits.max_name_len)?;
            if self.encoders[..i].iter().any(|o| o.name == e.name) {
                return Err(Invalid::new(f("name"), format!("encoder {:?} is declared twice", e.name)));
            }
            model_path(std::path::Path::new(""), &e.model).map_err(|r| Invalid::new(f("model"), r))?;
            // ONNX tensor names as exporters write them ("/backbone/layernorm/Add_1_output_0").
            for (name, v) in [("input", &e.input), ("output", &e.output)] {
                check_string(&f(name), v, limits)?;
                if v.is_empty() || v.chars().any(char::is_control) {
                    return Err(Invalid::new(
                        f(name),
                        "must be the model's tensor name (not empty, no control characters)",
                    ));
                }
            }
            for (name, side) in [("width", e.width), ("height", e.height)] {
                if side == 0 || side > MAX_SIDE {
                    return Err(Invalid::new(f(name), format!("is {side}; must be in 1..={MAX_SIDE}")));
                }
            }
            for (name, v) in [("mean", &e.mean), ("std", &e.std)] {
                if !(v.is_empty() || v.len() == 3) || v.iter().any(|x| !x.is_finite()) {
                    return Err(Invalid::new(f(name), "must be empty or 3 finite values (R, G, B)"));
                }
            }
            if e.std.contains(&0.0) {
                return Err(Invalid::new(f("std"), "must not contain 0"));
            }
            if !self.channels.iter().any(|c| c.encoder == e.name) && !e.local_features {
                return Err(Invalid::new(
                    f("name"),
                    format!("encoder {:?} fills no channel and no local features", e.name),
                ));
            }
        }
        if let Some((i, _)) = self.encoders.iter().enumerate().filter(|(_, e)| e.local_features).nth(1) {
            return Err(Invalid::new(
                format!("schema.encoders[{i}].local_features"),
                "only one encoder may fill the vision features",
            ));
        }
        if let Some((i, _)) = self.encoders.iter().enumerate().find(|(_, e)| e.local_features) {
            if self.vision.descriptor_dim == 0 || self.vision.keypoint_dim != 2 {
                return Err(Invalid::new(
                    format!("schema.encoders[{i}].local_features"),
                    "needs a vision schema with descriptor_dim = the model's token width and keypoint_dim 2",
                ));
            }
        }
        for (j, c) in self.channels.iter().enumerate() {
            if !c.encoder.is_empty() && self.encoder(&c.encoder).is_none() && self.lidar_encoder(&c.encoder).is_none() {
                return Err(Invalid::new(
                    format!("schema.channels[{j}].encoder"),
                    format!("names {:?}, which neither schema.encoders nor schema.lidar_encoders declares", c.encoder),
                ));
            }
        }
        self.validate_lidar_encoders(limits)
    }

    /// Zero fields of the LiDAR encoders get their defaults, their channels' dim 0 the
    /// matrix's size, and with `local_features` an unset LiDAR schema FPFH's 33 / 3.
    /// Refuses a matrix past `limits.max_dim` here, naming the encoder, before its channel's
    /// dim is derived from it.
    pub(super) fn fill_lidar_defaults(&mut self, limits: &Limits) -> Result<(), Invalid> {
        self.lidar_encoders = std::mem::take(&mut self.lidar_encoders).into_iter().map(|e| e.with_defaults()).collect();
        for (i, e) in self.lidar_encoders.iter().enumerate() {
            let (r, s) = (e.rings, e.sectors);
            if r.saturating_mul(s) > limits.max_dim {
                let msg = format!(
                    "{r} rings x {s} sectors = {} values, past limits.max_dim {}",
                    r.saturating_mul(s),
                    limits.max_dim
                );
                return Err(Invalid::new(format!("schema.lidar_encoders[{i}].sectors"), msg));
            }
        }
        for i in 0..self.channels.len() {
            if let Some(p) = self.scan_context(i) {
                let c = &mut self.channels[i];
                if c.dim == 0 {
                    c.dim = p.len();
                }
            }
        }
        if let Some(e) = self.lidar_encoders.iter().find(|e| e.local_features) {
            if self.lidar.descriptor_dim == 0 && self.lidar.keypoint_dim == 0 {
                self.lidar.descriptor_dim = placedb_verify::fpfh::DIM;
                self.lidar.keypoint_dim = 3;
            }
            // Keypoints one per 2 m cell of a 1 m support land up to about a voxel from
            // where the other scan's did: the built-in 0.3 m would count few inliers.
            let d = &mut self.defaults;
            d.inlier_threshold_lidar = d.inlier_threshold_lidar.or(Some(e.voxel_m as f32));
            d.min_matches_lidar = d.min_matches_lidar.or(Some(FPFH_MIN_MATCHES));
        }
        Ok(())
    }

    fn validate_lidar_encoders(&self, limits: &Limits) -> Result<(), Invalid> {
        const MAX_ENCODERS: usize = 8;
        if self.lidar_encoders.len() > MAX_ENCODERS {
            let n = self.lidar_encoders.len();
            return Err(Invalid::new("schema.lidar_encoders", format!("has {n}, the limit is {MAX_ENCODERS}")));
        }
        for (i, e) in self.lidar_encoders.iter().enumerate() {
            let f = |name: &str| format!("schema.lidar_encoders[{i}].{name}");
            check_name(&f("name"), &e.name, limits.max_name_len)?;
            if self.lidar_encoders[..i].iter().any(|o| o.name == e.name) || self.encoder(&e.name).is_some() {
                return Err(Invalid::new(f("name"), format!("encoder {:?} is declared twice", e.name)));
            }
            let rows = limits.max_local_rows;
            for (name, v, max) in
                [("rings", e.rings, 128), ("sectors", e.sectors, 360), ("max_keypoints", e.max_keypoints, rows)]
            {
                if v > max {
                    return Err(Invalid::new(f(name), format!("is {v}; must be in 1..={max} (0: the default)")));
                }
            }

            for (name, v) in [
                ("max_range_m", e.max_range_m),
                ("sensor_height_m", e.sensor_height_m),
                ("voxel_m", e.voxel_m),
                ("keypoint_voxel_m", e.keypoint_voxel_m),
                ("normal_radius_m", e.normal_radius_m),
                ("feature_radius_m", e.feature_radius_m),
            ] {
                if !(v.is_finite() && v > 0.0 && v <= 1000.0) {
                    return Err(Invalid::new(f(name), format!("is {v}; must be in (0, 1000] metres (0: the default)")));
                }
            }
            if e.voxel_m < 0.1 {
                return Err(Invalid::new(f("voxel_m"), "must be at least 0.1 m (finer supports cost without bound)"));
            }
            // Bounds the work one cloud can cause: neighbourhoods of at most 5 voxels' radius.
            for (name, v) in [("normal_radius_m", e.normal_radius_m), ("feature_radius_m", e.feature_radius_m)] {
                if v > 5.0 * e.voxel_m {
                    return Err(Invalid::new(f(name), format!("is {v} m; at most 5 voxels ({} m)", 5.0 * e.voxel_m)));
                }
            }
            if !self.channels.iter().any(|c| c.encoder == e.name) && !e.local_features {
                return Err(Invalid::new(
                    f("name"),
                    format!("encoder {:?} fills no channel and no local features", e.name),
                ));
            }
        }
        if let Some((i, _)) = self.lidar_encoders.iter().enumerate().filter(|(_, e)| e.local_features).nth(1) {
            return Err(Invalid::new(
                format!("schema.lidar_encoders[{i}].local_features"),
                "only one encoder may fill the LiDAR features",
            ));
        }
        if let Some((i, _)) = self.lidar_encoders.iter().enumerate().find(|(_, e)| e.local_features) {
            if self.lidar.descriptor_dim != placedb_verify::fpfh::DIM || self.lidar.keypoint_dim != 3 {
                return Err(Invalid::new(
                    format!("schema.lidar_encoders[{i}].local_features"),
                    format!(
                        "fills FPFH features: needs schema.lidar descriptor_dim 33 and keypoint_dim 3 (or both 0), not {} and {}",
                        self.lidar.descriptor_dim, self.lidar.keypoint_dim
                    ),
                ));
            }
        }
        for (j, c) in self.channels.iter().enumerate() {
            let Some(p) = self.scan_context(j) else { continue };
            if c.dim != p.len() {
                return Err(Invalid::new(
                    format!("schema.channels[{j}].dim"),
                    format!(
                        "is {}; Scan Context {:?} is {} x {} = {} (or 0 for that)",
                        c.dim,
                        c.encoder,
                        p.rings,
                        p.sectors,
                        p.len()
                    ),
                ));
            }
            if c.metric != Metric::L2 {
                return Err(Invalid::new(
                    format!("schema.channels[{j}].metric"),
                    "must be METRIC_L2: a Scan Context channel's index searches the ring key by L2, then re-ranks by the column-shift distance",
                ));
            }
        }
        Ok(())
    }
}

/// `model` as a path inside `dir`; `Err` when it would leave it.
pub fn model_path(dir: &std::path::Path, model: &str) -> Result<std::path::PathBuf, String> {
    let rel = std::path::Path::new(model);
    if model.is_empty() || !rel.components().all(|c| matches!(c, std::path::Component::Normal(_))) {
        return Err(format!("{model:?} must be a file name inside the model directory (no '..', no absolute path)"));
    }
    Ok(dir.join(rel))
}
