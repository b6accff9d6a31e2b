//! Places and queries that carry a LiDAR point cloud: the map's LiDAR encoders fill the
//! channels they own (and the LiDAR part, with `local_features`) before the usual checks
//! run, as `images.rs` does for images. A descriptor sent beside a cloud for the same
//! channel is refused, not merged.

use super::{Engine, Result};
use crate::encode::Encoded;
use crate::model::{Invalid, LidarSurface, MapSchema, Place, Query};

/// Refuses a place whose cloud would fill something it also carries.
fn check_no_overlap(schema: &MapSchema, field: &str, p: &Place) -> std::result::Result<(), Invalid> {
    if schema.lidar_encoders.is_empty() {
        return Err(Invalid::new(
            format!("{field}.cloud"),
            "this map has no LiDAR encoders (schema.lidar_encoders); send global_descriptors and lidar features instead",
        ));
    }
    for c in schema.channels.iter().filter(|c| schema.lidar_encoder(&c.encoder).is_some()) {
        if p.globals.contains_key(&c.name) {
            return Err(Invalid::new(
                format!("{field}.global_descriptors[{:?}]", c.name),
                format!("is filled by LiDAR encoder {:?} from {field}.cloud; send one or the other", c.encoder),
            ));
        }
    }
    if schema.lidar_fills_locals() && !p.lidar.is_empty() {
        return Err(Invalid::new(
            format!("{field}.lidar"),
            format!("is filled by the LiDAR encoder with local_features from {field}.cloud; send one or the other"),
        ));
    }
    Ok(())
}

/// The place's channels and features from `e`; its surface, for a keyframe's query.
fn fill(p: &mut Place, e: Encoded) -> Option<LidarSurface> {
    p.globals.extend(e.globals);
    if let Some(l) = e.lidar {
        p.lidar = l;
    }
    p.cloud = Default::default();
    e.surface
}

impl Engine {
    /// (clouds encoded, seconds spent encoding them) since start, for `/metrics`.
    pub fn cloud_stats(&self) -> (u64, f64) {
        self.encoders.cloud_stats()
    }

    /// Encodes the places that carry a cloud; `field` names the list as in `encode_places`.
    /// The first cloud's surface is returned (a `Localize` keyframe's query keeps it).
    pub(super) fn encode_place_clouds(
        &self,
        schema: &MapSchema,
        field: &str,
        places: &mut [Place],
    ) -> Result<Option<LidarSurface>> {
        let name = |i: usize| if field == "keyframe" { field.to_string() } else { format!("{field}[{i}]") };
        let mut jobs = Vec::new();
        for (i, p) in places.iter().enumerate().filter(|(_, p)| !p.cloud.is_empty()) {
            let f = format!("{}.cloud", name(i));
            self.config.limits.check_cloud(&f, &p.cloud)?;
            check_no_overlap(schema, &name(i), p)?;
            jobs.push((i, f));
        }
        if jobs.is_empty() {
            return Ok(None);
        }
        let work: Vec<(String, &crate::model::PointCloud)> =
            jobs.iter().map(|(i, f)| (f.clone(), &places[*i].cloud)).collect();
        let encoded = self.encoders.encode_clouds(schema, &work, true, &|_| true)?;
        let mut first = None;
        for ((i, _), e) in jobs.into_iter().zip(encoded) {
            let surface = fill(&mut places[i], e);
            first = first.or(surface);
        }
        Ok(first)
    }

    /// Fills a query's vector (and LiDAR features) from its cloud; the milliseconds it took.
    pub(super) fn encode_query_cloud(&self, schema: &MapSchema, q: &mut Query) -> Result<f64> {
        if q.cloud.is_empty() {
            return Ok(0.0);
        }
        let started = std::time::Instant::now();
        self.config.limits.check_cloud("cloud", &q.cloud)?;
        if !q.vector.is_empty() {
            return Err(Invalid::new("cloud", "and global_descriptor are both set; send one or the other").into());
        }
        if !q.image.is_empty() {
            return Err(Invalid::new("cloud", "and image are both set; a query searches one channel, send one").into());
        }
        let channel = if q.channel.is_empty() {
            schema.channels.iter().find(|c| schema.lidar_encoder(&c.encoder).is_some()).ok_or_else(|| {
                Invalid::new("cloud", "this map has no channel with a LiDAR encoder; send global_descriptor instead")
            })?
        } else {
            let (_, c) = schema
                .channel(&q.channel)
                .ok_or_else(|| Invalid::new("channel", format!("the map has no channel {:?}", q.channel)))?;
            if schema.lidar_encoder(&c.encoder).is_none() {
                let msg = format!("channel {:?} has no LiDAR encoder; send global_descriptor", c.name);
                return Err(Invalid::new("cloud", msg).into());
            }
            c
        };
        if schema.lidar_fills_locals() && !q.lidar.is_empty() {
            return Err(Invalid::new(
                "lidar",
                "is filled by the LiDAR encoder with local_features from cloud; send one or the other",
            )
            .into());
        }
        // FPFH only where the query will re-rank with it.
        let locals = q.rerank != crate::model::Rerank::None;
        let wanted = |e: &crate::model::LidarEncoder| e.name == channel.encoder || (locals && e.local_features);
        let job = [("cloud".to_string(), &q.cloud)];
        let e = self.encoders.encode_clouds(schema, &job, locals, &wanted)?.remove(0);
        q.vector = e.globals.get(&channel.name).cloned().unwrap_or_default();
        q.channel = channel.name.clone();
        if let Some(l) = e.lidar {
            q.lidar = l;
        }
        q.lidar_surface = e.surface.map(std::sync::Arc::new);
        q.cloud = Default::default();
        Ok(started.elapsed().as_secs_f64() * 1e3)
    }
}
