//! Places and queries that carry an image or a LiDAR point cloud: the map's encoders fill
//! the channels they own (and the local features, with `local_features`) before the
//! usual checks run, so everything after sees an ordinary place or query. A descriptor
//! sent beside an image or a cloud for something the encoder fills is refused, not
//! merged. Images and clouds differ only in what `Sensor` says.

use super::{Engine, Error, Result};
use crate::encode::{EncodeError, Encoded};
use crate::model::{Channel, Invalid, LidarSurface, LocalFeatures, MapSchema, Place, Query};

impl From<EncodeError> for Error {
    fn from(e: EncodeError) -> Self {
        match e {
            EncodeError::Invalid(i) => Error::Invalid(i),
            EncodeError::Unavailable(m) => Error::FailedPrecondition(m),
            EncodeError::Busy(m) => Error::ResourceExhausted(m),
        }
    }
}

/// The two inputs the map's encoders turn into descriptors.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Sensor {
    Camera,
    Lidar,
}

impl Sensor {
    /// The field that carries the input.
    fn input(self) -> &'static str {
        match self {
            Sensor::Camera => "image",
            Sensor::Lidar => "cloud",
        }
    }

    /// The local features its encoder may fill.
    fn features(self) -> &'static str {
        match self {
            Sensor::Camera => "vision",
            Sensor::Lidar => "lidar",
        }
    }

    fn encoder(self) -> &'static str {
        match self {
            Sensor::Camera => "encoder",
            Sensor::Lidar => "LiDAR encoder",
        }
    }

    /// "an encoder" / "a LiDAR encoder".
    fn an_encoder(self) -> &'static str {
        match self {
            Sensor::Camera => "an encoder",
            Sensor::Lidar => "a LiDAR encoder",
        }
    }

    fn has_encoders(self, s: &MapSchema) -> bool {
        match self {
            Sensor::Camera => !s.encoders.is_empty(),
            Sensor::Lidar => !s.lidar_encoders.is_empty(),
        }
    }

    /// Whether one of its encoders fills channel `c`.
    fn fills(self, s: &MapSchema, c: &Channel) -> bool {
        match self {
            Sensor::Camera => s.encoder(&c.encoder).is_some(),
            Sensor::Lidar => s.lidar_encoder(&c.encoder).is_some(),
        }
    }

    fn fills_locals(self, s: &MapSchema) -> bool {
        match self {
            Sensor::Camera => s.encoders.iter().any(|e| e.local_features),
            Sensor::Lidar => s.lidar_fills_locals(),
        }
    }

    fn locals(self, p: &Place) -> &LocalFeatures {
        match self {
            Sensor::Camera => &p.vision,
            Sensor::Lidar => &p.lidar,
        }
    }
}

/// Refuses a place whose image or cloud would fill something it also carries.
fn check_no_overlap(schema: &MapSchema, field: &str, p: &Place, sensor: Sensor) -> std::result::Result<(), Invalid> {
    let input = sensor.input();
    if !sensor.has_encoders(schema) {
        let why = match sensor {
            Sensor::Camera => "this map has no encoders (schema.encoders); send global_descriptors instead",
            Sensor::Lidar => "this map has no LiDAR encoders (schema.lidar_encoders); send global_descriptors and lidar features instead",
        };
        return Err(Invalid::new(format!("{field}.{input}"), why));
    }
    for c in schema.channels.iter().filter(|c| sensor.fills(schema, c)) {
        if p.globals.contains_key(&c.name) {
            return Err(Invalid::new(
                format!("{field}.global_descriptors[{:?}]", c.name),
                format!(
                    "is filled by {} {:?} from {field}.{input}; send one or the other",
                    sensor.encoder(),
                    c.encoder
                ),
            ));
        }
    }
    if sensor.fills_locals(schema) && !sensor.locals(p).is_empty() {
        return Err(Invalid::new(
            format!("{field}.{}", sensor.features()),
            format!(
                "is filled by the {} with local_features from {field}.{input}; send one or the other",
                sensor.encoder()
            ),
        ));
    }
    Ok(())
}

/// The place's channels and features from `e`, its input consumed; a cloud's surface.
fn fill(p: &mut Place, e: Encoded, sensor: Sensor) -> Option<LidarSurface> {
    p.globals.extend(e.globals);
    if let Some(v) = e.vision {
        p.vision = v;
    }
    if let Some(l) = e.lidar {
        p.lidar = l;
    }
    match sensor {
        Sensor::Camera => p.image = Vec::new(),
        Sensor::Lidar => p.cloud = Default::default(),
    }
    e.surface
}

/// The channel a query's image or cloud fills: the one it names (which the sensor's
/// encoder must fill), or the first the sensor fills.
fn query_channel<'s>(schema: &'s MapSchema, q: &Query, sensor: Sensor) -> std::result::Result<&'s Channel, Invalid> {
    let input = sensor.input();
    if q.channel.is_empty() {
        return schema.channels.iter().find(|c| sensor.fills(schema, c)).ok_or_else(|| {
            Invalid::new(
                input,
                format!("this map has no channel with {}; send global_descriptor instead", sensor.an_encoder()),
            )
        });
    }
    let (_, c) = schema
        .channel(&q.channel)
        .ok_or_else(|| Invalid::new("channel", format!("the map has no channel {:?}", q.channel)))?;
    if !sensor.fills(schema, c) {
        return Err(Invalid::new(
            input,
            format!("channel {:?} has no {}; send global_descriptor", c.name, sensor.encoder()),
        ));
    }
    Ok(c)
}

impl Engine {
    /// (images encoded, seconds spent encoding them) since start, for `/metrics`.
    pub fn encoder_stats(&self) -> (u64, f64) {
        self.encoders.stats()
    }

    /// (clouds encoded, seconds spent encoding them) since start, for `/metrics`.
    pub fn cloud_stats(&self) -> (u64, f64) {
        self.encoders.cloud_stats()
    }

    /// Checks a new map's encoders against their model files (CreateMap).
    pub(super) fn check_encoders(&self, schema: &MapSchema) -> Result<()> {
        if schema.encoders.is_empty() {
            return Ok(());
        }
        Ok(self.encoders.check(schema)?)
    }

    /// Encodes the places that carry an image or a cloud; `field` names the list
    /// (`places`, or `keyframe` for a single place). The first cloud's surface is
    /// returned (a `Localize` keyframe's query keeps it).
    fn encode_inputs(&self, schema: &MapSchema, field: &str, places: &mut [Place]) -> Result<Option<LidarSurface>> {
        let name = |i: usize| if field == "keyframe" { field.to_string() } else { format!("{field}[{i}]") };
        let mut first = None;
        for sensor in [Sensor::Camera, Sensor::Lidar] {
            let mut jobs = Vec::new();
            for (i, p) in places.iter().enumerate() {
                let carries = match sensor {
                    Sensor::Camera => !p.image.is_empty(),
                    Sensor::Lidar => !p.cloud.is_empty(),
                };
                if !carries {
                    continue;
                }
                let f = format!("{}.{}", name(i), sensor.input());
                if sensor == Sensor::Lidar {
                    self.config.limits.check_cloud(&f, &p.cloud)?;
                }
                check_no_overlap(schema, &name(i), p, sensor)?;
                jobs.push((i, f));
            }
            if jobs.is_empty() {
                continue;
            }
            let encoded = match sensor {
                Sensor::Camera => {
                    let work: Vec<(String, &[u8])> =
                        jobs.iter().map(|(i, f)| (f.clone(), places[*i].image.as_slice())).collect();
                    self.encoders.encode(schema, &work, &|_| true)?
                }
                Sensor::Lidar => {
                    let work: Vec<(String, &crate::model::PointCloud)> =
                        jobs.iter().map(|(i, f)| (f.clone(), &places[*i].cloud)).collect();
                    self.encoders.encode_clouds(schema, &work, true, &|_| true)?
                }
            };
            for ((i, _), e) in jobs.into_iter().zip(encoded) {
                let surface = fill(&mut places[i], e, sensor);
                first = first.or(surface);
            }
        }
        Ok(first)
    }

    /// Encodes the places of an AddPlaces that carry an image or a cloud.
    pub(super) fn encode_places(&self, schema: &MapSchema, field: &str, places: &mut [Place]) -> Result<()> {
        self.encode_inputs(schema, field, places).map(drop)
    }

    /// A `Localize` keyframe with an image or a cloud, encoded once for both its query and
    /// its add; a cloud's surface is returned for the query (`Query::lidar_surface`).
    pub fn encode_keyframe(&self, map: &str, keyframe: &mut Place) -> Result<Option<std::sync::Arc<LidarSurface>>> {
        let live = self.map(map)?;
        Ok(self.encode_inputs(&live.schema, "keyframe", std::slice::from_mut(keyframe))?.map(std::sync::Arc::new))
    }

    /// Fills a query's vector (and local features) from its image or cloud; the
    /// milliseconds it took.
    pub(super) fn encode_query(&self, schema: &MapSchema, q: &mut Query) -> Result<f64> {
        let sensor = match (q.image.is_empty(), q.cloud.is_empty()) {
            (true, true) => return Ok(0.0),
            (_, false) => Sensor::Lidar,
            (false, true) => Sensor::Camera,
        };
        let started = std::time::Instant::now();
        let input = sensor.input();
        if sensor == Sensor::Lidar {
            self.config.limits.check_cloud("cloud", &q.cloud)?;
        }
        if !q.vector.is_empty() {
            return Err(Invalid::new(input, "and global_descriptor are both set; send one or the other").into());
        }
        if sensor == Sensor::Lidar && !q.image.is_empty() {
            return Err(Invalid::new("cloud", "and image are both set; a query searches one channel, send one").into());
        }
        let channel = query_channel(schema, q, sensor)?;
        let own = match sensor {
            Sensor::Camera => &q.vision,
            Sensor::Lidar => &q.lidar,
        };
        if sensor.fills_locals(schema) && !own.is_empty() {
            let why = format!(
                "is filled by the {} with local_features from {input}; send one or the other",
                sensor.encoder()
            );
            return Err(Invalid::new(sensor.features(), why).into());
        }
        let e = match sensor {
            Sensor::Camera => {
                let wanted = |e: &crate::model::Encoder| e.name == channel.encoder || e.local_features;
                self.encoders.encode(schema, &[("image".to_string(), q.image.as_slice())], &wanted)?.remove(0)
            }
            Sensor::Lidar => {
                // FPFH only where the query will re-rank with it.
                let locals = q.rerank != crate::model::Rerank::None;
                let wanted = |e: &crate::model::LidarEncoder| e.name == channel.encoder || (locals && e.local_features);
                self.encoders.encode_clouds(schema, &[("cloud".to_string(), &q.cloud)], locals, &wanted)?.remove(0)
            }
        };
        q.vector = e.globals.get(&channel.name).cloned().unwrap_or_default();
        q.channel = channel.name.clone();
        if let Some(v) = e.vision {
            q.vision = v;
        }
        if let Some(l) = e.lidar {
            q.lidar = l;
        }
        if sensor == Sensor::Lidar {
            q.lidar_surface = e.surface.map(std::sync::Arc::new);
        }
        match sensor {
            Sensor::Camera => q.image = Vec::new(),
            Sensor::Lidar => q.cloud = Default::default(),
        }
        Ok(started.elapsed().as_secs_f64() * 1e3)
    }
}
