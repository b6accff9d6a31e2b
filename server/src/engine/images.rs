//! Places and queries that carry an image: the map's encoders fill the descriptors they
//! own before the usual checks run, so everything after sees an ordinary place or
//! query. A descriptor sent beside an image for the same channel is refused, not merged.

use super::{Engine, Error, Result};
use crate::encode::{EncodeError, Encoded};
use crate::model::{Invalid, MapSchema, Place, Query};

impl From<EncodeError> for Error {
    fn from(e: EncodeError) -> Self {
        match e {
            EncodeError::Invalid(i) => Error::Invalid(i),
            EncodeError::Unavailable(m) => Error::FailedPrecondition(m),
            EncodeError::Busy(m) => Error::ResourceExhausted(m),
        }
    }
}

/// Refuses a place whose image would fill something it also carries.
fn check_no_overlap(schema: &MapSchema, field: &str, p: &Place) -> std::result::Result<(), Invalid> {
    if schema.encoders.is_empty() {
        return Err(Invalid::new(
            format!("{field}.image"),
            "this map has no encoders (schema.encoders); send global_descriptors instead",
        ));
    }
    for c in schema.channels.iter().filter(|c| schema.encoder(&c.encoder).is_some()) {
        if p.globals.contains_key(&c.name) {
            return Err(Invalid::new(
                format!("{field}.global_descriptors[{:?}]", c.name),
                format!("is filled by encoder {:?} from {field}.image; send one or the other", c.encoder),
            ));
        }
    }
    if schema.encoders.iter().any(|e| e.local_features) && !p.vision.is_empty() {
        return Err(Invalid::new(
            format!("{field}.vision"),
            format!("is filled by the encoder with local_features from {field}.image; send one or the other"),
        ));
    }
    Ok(())
}

fn fill(p: &mut Place, e: Encoded) {
    p.globals.extend(e.globals);
    if let Some(v) = e.vision {
        p.vision = v;
    }
    p.image = Vec::new();
}

impl Engine {
    /// (images encoded, seconds spent encoding them) since start, for `/metrics`.
    pub fn encoder_stats(&self) -> (u64, f64) {
        self.encoders.stats()
    }

    /// Checks a new map's encoders against their model files (CreateMap).
    pub(super) fn check_encoders(&self, schema: &MapSchema) -> Result<()> {
        if schema.encoders.is_empty() {
            return Ok(());
        }
        Ok(self.encoders.check(schema)?)
    }

    /// Encodes the places that carry an image or a cloud; `field` names the list
    /// (`places`, or `keyframe` for a single place).
    pub(super) fn encode_places(&self, schema: &MapSchema, field: &str, places: &mut [Place]) -> Result<()> {
        self.encode_place_images(schema, field, places)?;
        self.encode_place_clouds(schema, field, places).map(drop)
    }

    fn encode_place_images(&self, schema: &MapSchema, field: &str, places: &mut [Place]) -> Result<()> {
        let name = |i: usize| if field == "keyframe" { field.to_string() } else { format!("{field}[{i}]") };
        let mut jobs = Vec::new();
        for (i, p) in places.iter().enumerate().filter(|(_, p)| !p.image.is_empty()) {
            check_no_overlap(schema, &name(i), p)?;
            jobs.push((i, format!("{}.image", name(i))));
        }
        if jobs.is_empty() {
            return Ok(());
        }
        let work: Vec<(String, &[u8])> = jobs.iter().map(|(i, f)| (f.clone(), places[*i].image.as_slice())).collect();
        let encoded = self.encoders.encode(schema, &work, &|_| true)?;
        for ((i, _), e) in jobs.into_iter().zip(encoded) {
            fill(&mut places[i], e);
        }
        Ok(())
    }

    /// A `Localize` keyframe with an image or a cloud, encoded once for both its query and
    /// its add; a cloud's surface is returned for the query (`Query::lidar_surface`).
    pub fn encode_keyframe(
        &self,
        map: &str,
        keyframe: &mut Place,
    ) -> Result<Option<std::sync::Arc<crate::model::LidarSurface>>> {
        let live = self.map(map)?;
        let one = std::slice::from_mut(keyframe);
        self.encode_place_images(&live.schema, "keyframe", one)?;
        Ok(self.encode_place_clouds(&live.schema, "keyframe", one)?.map(std::sync::Arc::new))
    }

    /// Fills a query's vector (and local features) from its image or cloud; the
    /// milliseconds it took.
    pub(super) fn encode_query(&self, schema: &MapSchema, q: &mut Query) -> Result<f64> {
        if !q.cloud.is_empty() {
            return self.encode_query_cloud(schema, q);
        }
        if q.image.is_empty() {
            return Ok(0.0);
        }
        let started = std::time::Instant::now();
        if !q.vector.is_empty() {
            return Err(Invalid::new("image", "and global_descriptor are both set; send one or the other").into());
        }
        let channel = if q.channel.is_empty() {
            schema.channels.iter().find(|c| schema.encoder(&c.encoder).is_some()).ok_or_else(|| {
                Invalid::new("image", "this map has no channel with an encoder; send global_descriptor instead")
            })?
        } else {
            let (_, c) = schema
                .channel(&q.channel)
                .ok_or_else(|| Invalid::new("channel", format!("the map has no channel {:?}", q.channel)))?;
            if schema.encoder(&c.encoder).is_none() {
                return Err(Invalid::new(
                    "image",
                    format!("channel {:?} has no encoder; send global_descriptor", c.name),
                )
                .into());
            }
            c
        };
        let local = schema.encoders.iter().any(|e| e.local_features);
        if local && !q.vision.is_empty() {
            return Err(Invalid::new(
                "vision",
                "is filled by the encoder with local_features from image; send one or the other",
            )
            .into());
        }
        let wanted = |e: &crate::model::Encoder| e.name == channel.encoder || e.local_features;
        let e = self.encoders.encode(schema, &[("image".to_string(), q.image.as_slice())], &wanted)?.remove(0);
        q.vector = e.globals.get(&channel.name).cloned().unwrap_or_default();
        q.channel = channel.name.clone();
        if let Some(v) = e.vision {
            q.vision = v;
        }
        q.image = Vec::new();
        Ok(started.elapsed().as_secs_f64() * 1e3)
    }
}
