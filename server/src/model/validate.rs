//! Shape and value checks. Every error names the offending field the way a client wrote
//! it (`places[3].vision.descriptors`), so a person can find it in their own payload.

use super::invalid::Invalid;
use super::limits::Limits;
use super::place::*;
use super::query::*;
use super::resolved::Resolved;
use super::schema::*;

pub const DEFAULT_K: usize = 5;
pub const DEFAULT_CANDIDATES: usize = 25;

fn check_name(field: &str, name: &str, max_len: usize) -> Result<(), Invalid> {
    if name.is_empty() {
        return Err(Invalid::new(field, "must not be empty"));
    }
    if name.len() > max_len {
        return Err(Invalid::new(field, format!("is {} bytes long, the limit is {max_len}", name.len())));
    }
    if let Some(c) = name.chars().find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-'))) {
        return Err(Invalid::new(field, format!("contains {c:?}; only A-Z a-z 0-9 _ . - are allowed")));
    }
    Ok(())
}

fn check_string(field: &str, value: &str, limits: &Limits) -> Result<(), Invalid> {
    if value.len() > limits.max_string_len {
        return Err(Invalid::new(
            field,
            format!("is {} bytes long, the limit is {}", value.len(), limits.max_string_len),
        ));
    }
    Ok(())
}

pub fn validate_map_name(name: &str, limits: &Limits) -> Result<(), Invalid> {
    check_name("name", name, limits.max_name_len)
}

fn check_finite(field: &str, values: &[f32]) -> Result<(), Invalid> {
    // A branch-free pass first (it vectorises); the position only once one is bad.
    if values.iter().fold(true, |ok, v| ok & v.is_finite()) {
        return Ok(());
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(Invalid::new(format!("{field}[{i}]"), format!("is {}; values must be finite", values[i]))),
        None => Ok(()),
    }
}

fn check_dim(field: &str, dim: usize, limits: &Limits) -> Result<(), Invalid> {
    if dim > limits.max_dim {
        return Err(Invalid::new(field, format!("is {dim}, the limit is {}", limits.max_dim)));
    }
    Ok(())
}

impl MapSchema {
    /// Checks the schema and fills what has one sensible value: a modality with local
    /// descriptors but `keypoint_dim` 0 gets its natural keypoint dim (2 vision, 3 LiDAR).
    pub fn validate(&mut self, limits: &Limits) -> Result<(), Invalid> {
        self.fill_lidar_defaults(limits)?;
        if self.channels.is_empty() {
            return Err(Invalid::new("schema.channels", "a map needs at least one global-descriptor channel"));
        }
        if self.channels.len() > limits.max_channels {
            return Err(Invalid::new(
                "schema.channels",
                format!("has {} channels, the limit is {}", self.channels.len(), limits.max_channels),
            ));
        }
        for (i, c) in self.channels.iter().enumerate() {
            let f = format!("schema.channels[{i}]");
            check_name(&format!("{f}.name"), &c.name, limits.max_name_len)?;
            if c.dim == 0 {
                return Err(Invalid::new(format!("{f}.dim"), "must be at least 1"));
            }
            check_dim(&format!("{f}.dim"), c.dim, limits)?;
            if self.channels[..i].iter().any(|o| o.name == c.name) {
                return Err(Invalid::new(format!("{f}.name"), format!("channel {:?} is declared twice", c.name)));
            }
        }
        for (i, c) in self.channels.iter_mut().enumerate() {
            c.index = index_spec(&format!("schema.channels[{i}].index"), c.index)?;
        }
        for (m, natural) in [(LocalModality::Vision, 2), (LocalModality::Lidar, 3)] {
            let f = format!("schema.{}", m.name());
            let s = match m {
                LocalModality::Vision => &mut self.vision,
                LocalModality::Lidar => &mut self.lidar,
            };
            check_dim(&format!("{f}.descriptor_dim"), s.descriptor_dim, limits)?;
            check_dim(&format!("{f}.superfeature_dim"), s.superfeature_dim, limits)?;
            if s.descriptor_dim > 0 && s.keypoint_dim == 0 {
                s.keypoint_dim = natural;
            }
            if s.keypoint_dim != 0 && s.keypoint_dim != natural {
                return Err(Invalid::new(
                    format!("{f}.keypoint_dim"),
                    format!("is {}; {} keypoints are {natural}-D (or 0 for none)", s.keypoint_dim, m.name()),
                ));
            }
            if s.keypoint_dim != 0 && s.descriptor_dim == 0 {
                return Err(Invalid::new(
                    format!("{f}.descriptor_dim"),
                    "must be set when keypoint_dim is (keypoints need descriptors to be matched)",
                ));
            }
            if (s.superfeature_dim == 0) != (s.superfeature_count == 0) {
                return Err(Invalid::new(
                    format!("{f}.superfeature_count"),
                    "superfeature_count and superfeature_dim must both be set or both be 0",
                ));
            }
            if s.superfeature_count > limits.max_superfeatures {
                return Err(Invalid::new(
                    format!("{f}.superfeature_count"),
                    format!("is {}, the limit is {}", s.superfeature_count, limits.max_superfeatures),
                ));
            }
        }
        self.validate_encoders(limits)?;
        self.defaults.validate("schema.defaults")
    }

    /// Checks one place against the schema; `field` is the place's path in the request.
    pub fn validate_place(&self, field: &str, p: &Place, limits: &Limits) -> Result<(), Invalid> {
        for (name, value) in [("robot_id", &p.robot_id), ("session_id", &p.session_id)] {
            if value.len() > limits.max_string_len {
                return Err(Invalid::new(
                    format!("{field}.{name}"),
                    format!("is {} bytes long, the limit is {}", value.len(), limits.max_string_len),
                ));
            }
        }
        if p.globals.is_empty() {
            return Err(Invalid::new(
                format!("{field}.global_descriptors"),
                format!("a place needs at least one global descriptor (channels: {})", self.channel_names()),
            ));
        }
        for (name, v) in &p.globals {
            let f = format!("{field}.global_descriptors[{name:?}]");
            let Some((_, c)) = self.channel(name) else {
                return Err(Invalid::new(
                    f,
                    format!("the map has no such channel (channels: {})", self.channel_names()),
                ));
            };
            check_vector(&f, v, c)?;
        }
        if let Some(pose) = &p.pose {
            if pose.frame.len() > limits.max_string_len {
                return Err(Invalid::new(
                    format!("{field}.pose.frame"),
                    format!("is {} bytes long, the limit is {}", pose.frame.len(), limits.max_string_len),
                ));
            }
            let vals = [pose.x, pose.y, pose.z, pose.qw, pose.qx, pose.qy, pose.qz];
            if vals.iter().any(|v| !v.is_finite()) {
                return Err(Invalid::new(format!("{field}.pose"), "values must be finite"));
            }
        }
        if p.labels.len() > limits.max_labels {
            return Err(Invalid::new(
                format!("{field}.labels"),
                format!("has {} labels, the limit is {}", p.labels.len(), limits.max_labels),
            ));
        }
        for (k, v) in &p.labels {
            if k.is_empty() || k.len() > limits.max_string_len || v.len() > limits.max_string_len {
                return Err(Invalid::new(
                    format!("{field}.labels[{k:?}]"),
                    format!("keys must be 1 to {0} bytes and values at most {0} bytes", limits.max_string_len),
                ));
            }
        }
        for m in LocalModality::ALL {
            self.validate_local(&format!("{field}.{}", m.name()), m, p.local(m), limits)?;
        }
        Ok(())
    }

    /// Checks one modality's local features against the schema. Every part is optional
    /// (an empty list means absent), but a present part must have the declared shape.
    pub fn validate_local(
        &self,
        field: &str,
        m: LocalModality,
        f: &LocalFeatures,
        limits: &Limits,
    ) -> Result<(), Invalid> {
        let s = self.local(m);
        let has_rows = !(f.keypoints.is_empty() && f.descriptors.is_empty() && f.scores.is_empty());
        if !s.has_keypoints() && has_rows {
            return Err(Invalid::new(
                field,
                format!("the map keeps no {} keypoints (schema.{0}.descriptor_dim is 0)", m.name()),
            ));
        }
        if s.has_keypoints() {
            if !f.keypoints.len().is_multiple_of(s.keypoint_dim) {
                return Err(Invalid::new(
                    format!("{field}.keypoints"),
                    format!("has {} values, not a multiple of keypoint_dim {}", f.keypoints.len(), s.keypoint_dim),
                ));
            }
            let n = f.keypoints.len() / s.keypoint_dim;
            if n > limits.max_local_rows {
                return Err(Invalid::new(
                    format!("{field}.keypoints"),
                    format!("has {n} keypoints, the limit is {}", limits.max_local_rows),
                ));
            }
            if f.descriptors.len() != n * s.descriptor_dim {
                return Err(Invalid::new(
                    format!("{field}.descriptors"),
                    format!(
                        "has {} values; {n} keypoints × descriptor_dim {} needs {}",
                        f.descriptors.len(),
                        s.descriptor_dim,
                        n * s.descriptor_dim
                    ),
                ));
            }
            if !f.scores.is_empty() && f.scores.len() != n {
                return Err(Invalid::new(
                    format!("{field}.scores"),
                    format!("has {} values; expected one per keypoint ({n}) or none", f.scores.len()),
                ));
            }
        }
        if !f.superfeatures.is_empty() {
            let want = s.superfeature_count * s.superfeature_dim;
            if want == 0 {
                return Err(Invalid::new(
                    format!("{field}.superfeatures"),
                    format!("the map keeps no {} Super-features", m.name()),
                ));
            }
            if f.superfeatures.len() != want {
                return Err(Invalid::new(
                    format!("{field}.superfeatures"),
                    format!(
                        "has {} values; superfeature_count {} × superfeature_dim {} needs {want}",
                        f.superfeatures.len(),
                        s.superfeature_count,
                        s.superfeature_dim
                    ),
                ));
            }
        }
        check_finite(&format!("{field}.keypoints"), &f.keypoints)?;
        check_finite(&format!("{field}.descriptors"), &f.descriptors)?;
        check_finite(&format!("{field}.scores"), &f.scores)?;
        check_finite(&format!("{field}.superfeatures"), &f.superfeatures)
    }

    fn channel_names(&self) -> String {
        self.channels.iter().map(|c| c.name.as_str()).collect::<Vec<_>>().join(", ")
    }
}

fn check_vector(field: &str, v: &[f32], c: &Channel) -> Result<(), Invalid> {
    if v.len() != c.dim {
        return Err(Invalid::new(field, format!("has {} values, channel {:?} has dim {}", v.len(), c.name, c.dim)));
    }
    check_finite(field, v)?;
    if c.metric == Metric::Cosine && v.iter().all(|x| *x == 0.0) {
        return Err(Invalid::new(field, "is the zero vector, which has no direction on a COSINE channel"));
    }
    Ok(())
}

impl RerankParams {
    fn validate(&self, field: &str) -> Result<(), Invalid> {
        let positive = [
            ("inlier_threshold_vision", self.inlier_threshold_vision),
            ("inlier_threshold_lidar", self.inlier_threshold_lidar),
        ];
        for (name, v) in positive {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0) {
                    return Err(Invalid::new(format!("{field}.{name}"), format!("is {v}; must be > 0")));
                }
            }
        }
        for (name, v) in [("ratio_test", self.ratio_test), ("superfeature_ratio", self.superfeature_ratio)] {
            if let Some(v) = v {
                if !(v.is_finite() && v > 0.0 && v <= 1.0) {
                    return Err(Invalid::new(format!("{field}.{name}"), format!("is {v}; must be in (0, 1]")));
                }
            }
        }
        if let Some(t) = self.threshold {
            if !t.is_finite() {
                return Err(Invalid::new(format!("{field}.threshold"), "must be finite"));
            }
        }
        Ok(())
    }
}

impl Query {
    /// A query that asks to record closures names the place they start from; checked
    /// before anything runs (the map need not even exist).
    pub fn check_recording(&self) -> Result<(), Invalid> {
        if self.record_closures && self.from_place == 0 {
            return Err(Invalid::new(
                "from_place",
                "record_closures needs from_place: the stored place this query describes",
            ));
        }
        Ok(())
    }

    /// Applies defaults (`k` 0 → 5, `candidates` 0 → 25, empty `channel` → the map's first,
    /// re-ranking parameters from the map) and checks the query against the schema.
    /// Checks the query against the map and the limits and makes it ready to run.
    pub fn resolve(mut self, schema: &MapSchema, limits: &Limits) -> Result<Resolved, Invalid> {
        if self.ef_search > MAX_EF {
            return Err(Invalid::new("ef_search", format!("is {}, the limit is {MAX_EF}", self.ef_search)));
        }
        if self.channel.is_empty() {
            self.channel = schema.channels[0].name.clone();
        }
        let Some((channel, c)) = schema.channel(&self.channel) else {
            return Err(Invalid::new(
                "channel",
                format!("the map has no channel {:?} (channels: {})", self.channel, schema.channel_names()),
            ));
        };
        check_vector("global_descriptor", &self.vector, c)?;
        if self.k == 0 {
            self.k = DEFAULT_K;
        }
        if self.k > limits.max_k {
            return Err(Invalid::new("k", format!("is {}, the limit is {}", self.k, limits.max_k)));
        }
        if self.candidates == 0 {
            self.candidates = DEFAULT_CANDIDATES;
        }
        if self.candidates > limits.max_candidates {
            return Err(Invalid::new(
                "candidates",
                format!("is {}, the limit is {}", self.candidates, limits.max_candidates),
            ));
        }
        for m in LocalModality::ALL {
            schema.validate_local(m.name(), m, self.local(m), limits)?;
        }
        if let Some(near) = &self.filter.near {
            if !(near.radius_m.is_finite() && near.radius_m >= 0.0) || near.center.iter().any(|v| !v.is_finite()) {
                return Err(Invalid::new("filter.near", "center must be finite and radius_m finite and ≥ 0"));
            }
        }
        if let Some(ex) = &self.filter.exclude_recent {
            if ex.window_ns < 0 {
                return Err(Invalid::new("filter.exclude_recent.window_ns", "must be ≥ 0"));
            }
            check_string("filter.exclude_recent.robot_id", &ex.robot_id, limits)?;
        }
        let f = &self.filter;
        for (name, values) in [("robots", &f.robots), ("exclude_robots", &f.exclude_robots), ("sessions", &f.sessions)]
        {
            if values.len() > limits.max_filter_values {
                return Err(Invalid::new(
                    format!("filter.{name}"),
                    format!(
                        "has {} entries, the limit is {} (limits.max_filter_values)",
                        values.len(),
                        limits.max_filter_values
                    ),
                ));
            }
            for (i, v) in values.iter().enumerate() {
                check_string(&format!("filter.{name}[{i}]"), v, limits)?;
            }
        }
        if self.rerank != Rerank::None {
            let rows: usize = LocalModality::ALL
                .iter()
                .map(|&m| {
                    let (f, s) = (self.local(m), schema.local(m));
                    let (values, dim) = match self.rerank {
                        Rerank::Superfeatures => (f.superfeatures.len(), s.superfeature_dim),
                        _ => (f.descriptors.len(), s.descriptor_dim),
                    };
                    values.checked_div(dim).unwrap_or(0)
                })
                .sum();
            let work = rows.saturating_mul(self.candidates.max(self.k));
            if work > limits.max_rerank_rows {
                return Err(Invalid::new(
                    "candidates",
                    format!(
                        "re-ranking {} candidates with {rows} local rows (keypoints or superfeatures, all modalities) is {work} row-candidates, the limit is {} (limits.max_rerank_rows); send fewer keypoints or ask for fewer candidates",
                        self.candidates.max(self.k),
                        limits.max_rerank_rows
                    ),
                ));
            }
        }
        self.params.validate("query")?;
        self.params = schema.defaults.overridden_by(&self.params);
        super::resolved::finish(self, schema, channel)
    }
}

pub(super) mod encoders;

#[cfg(test)]
mod tests;

/// The widest HNSW search a schema or a query may ask for.
pub const MAX_EF: usize = 4096;

/// An index declaration with HNSW's zeros filled in; out-of-range values are refused,
/// and so are HNSW parameters on an exact channel (they would silently do nothing).
fn index_spec(field: &str, mut ix: IndexSpec) -> Result<IndexSpec, Invalid> {
    let params = [
        ("m", ix.m, 16, 2, 64),
        ("ef_construction", ix.ef_construction, 100, 1, 2048),
        ("ef_search", ix.ef_search, 128, 1, MAX_EF as u32),
    ];
    if ix.kind == IndexKind::Exact {
        if let Some((name, ..)) = params.iter().find(|p| p.1 != 0) {
            return Err(Invalid::new(
                format!("{field}.{name}"),
                "is set, but the index kind is INDEX_EXACT; set kind INDEX_HNSW or leave it 0",
            ));
        }
        return Ok(ix);
    }
    let mut out = [0u32; 3];
    for (slot, (name, v, default, lo, hi)) in out.iter_mut().zip(params) {
        let v = if v == 0 { default } else { v };
        if !(lo..=hi).contains(&v) {
            return Err(Invalid::new(format!("{field}.{name}"), format!("is {v}; must be in {lo}..={hi}")));
        }
        *slot = v;
    }
    [ix.m, ix.ef_construction, ix.ef_search] = out;
    Ok(ix)
}
