//! Encoders in the server: a map's schema may declare ONNX models (`model::Encoder`) that
//! turn a place's or query's image into its global descriptors and vision features.
//! The pipeline is decode → resize → normalise (`image.rs`) → model (`runtime.rs`, the
//! only file that touches ONNX Runtime) → pooling and patch features (`pooling.rs`).
//! Images run on a pool of their own with a bounded queue, so a burst of image
//! requests is answered RESOURCE_EXHAUSTED instead of starving descriptor queries.
//! LiDAR clouds (`cloud.rs`, no model) share that pool and queue.

pub mod cloud;
pub mod image;
pub mod pooling;
pub mod runtime;

use crate::model::{model_path, Invalid, LocalFeatures, MapSchema};
use crate::sync::Locked;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;

/// How encoders run.
#[derive(Clone, Debug)]
pub struct EncodeConfig {
    /// Where `Encoder.model` files are looked up.
    pub model_dir: PathBuf,
    /// Threads that decode and encode images (each with a session of every model).
    pub threads: usize,
    /// ONNX Runtime threads inside one model run.
    pub intra_threads: usize,
    /// Images queued or running at once; past it a request is refused.
    pub max_queued: usize,
}

impl Default for EncodeConfig {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
        EncodeConfig { model_dir: PathBuf::from("models"), threads: cores, intra_threads: 1, max_queued: 4 * cores }
    }
}

/// Why an image could not be encoded.
#[derive(Debug, thiserror::Error)]
pub enum EncodeError {
    /// The request's fault: names the field.
    #[error(transparent)]
    Invalid(#[from] Invalid),
    /// The server's set-up (no runtime, a model file gone): FAILED_PRECONDITION.
    #[error("{0}")]
    Unavailable(String),
    /// Too many images in flight: RESOURCE_EXHAUSTED.
    #[error("{0}")]
    Busy(String),
}

/// What one image (or cloud) gave: a vector per encoded channel, and vision (LiDAR)
/// features if an encoder has `local_features`.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Encoded {
    pub globals: BTreeMap<String, Vec<f32>>,
    pub vision: Option<LocalFeatures>,
    pub lidar: Option<LocalFeatures>,
    /// A cloud's dense surface (with `lidar`), which a query keeps for refinement.
    pub surface: Option<crate::model::LidarSurface>,
}

/// The encoders of every map: opened models (shared by maps naming the same file), the
/// image pool and its counters.
pub struct Encoders {
    config: EncodeConfig,
    models: Mutex<HashMap<PathBuf, Arc<runtime::Model>>>,
    pool: rayon::ThreadPool,
    queued: AtomicUsize,
    /// Pixels (from the images' headers) of the requests being encoded now.
    pixels: AtomicU64,
    encoded: AtomicU64,
    encode_ns: AtomicU64,
    clouds: AtomicU64,
    cloud_ns: AtomicU64,
}

impl Encoders {
    pub fn new(config: EncodeConfig) -> Result<Self, String> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(config.threads.max(1))
            .thread_name(|i| format!("placedb-encode-{i}"))
            .build()
            .map_err(|e| format!("cannot start encoder threads: {e}"))?;
        Ok(Encoders {
            config,
            models: Mutex::new(HashMap::new()),
            pool,
            queued: AtomicUsize::new(0),
            pixels: AtomicU64::new(0),
            encoded: AtomicU64::new(0),
            encode_ns: AtomicU64::new(0),
            clouds: AtomicU64::new(0),
            cloud_ns: AtomicU64::new(0),
        })
    }

    pub fn config(&self) -> &EncodeConfig {
        &self.config
    }

    /// (images encoded, seconds spent on them) since start, for `/metrics`.
    pub fn stats(&self) -> (u64, f64) {
        (self.encoded.load(Ordering::Relaxed), self.encode_ns.load(Ordering::Relaxed) as f64 * 1e-9)
    }

    /// The opened model for `file`, opening it on first use.
    fn model(&self, field: &str, file: &str) -> Result<Arc<runtime::Model>, EncodeError> {
        let path = model_path(&self.config.model_dir, file).map_err(|r| Invalid::new(field, r))?;
        if let Some(m) = self.models.locked().get(&path) {
            return Ok(m.clone());
        }
        if !path.is_file() {
            return Err(EncodeError::Unavailable(format!(
                "{field}: model file {} does not exist (the model directory is {}; set it with --model-dir)",
                path.display(),
                self.config.model_dir.display()
            )));
        }
        // Symlinks may not lead out of the directory either.
        let (real, dir) = (path.canonicalize(), self.config.model_dir.canonicalize());
        if let (Ok(real), Ok(dir)) = (&real, &dir) {
            if !real.starts_with(dir) {
                return Err(Invalid::new(field, format!("{file:?} leads outside the model directory")).into());
            }
        }
        let model = runtime::Model::open(&path, self.config.threads, self.config.intra_threads)
            .map_err(EncodeError::Unavailable)?;
        let model = Arc::new(model);
        self.models.locked().insert(path, model.clone());
        Ok(model)
    }

    /// Checks a new map's encoders against their models: each file opens, names its
    /// input and output, and a run on a blank image gives what the channels and the
    /// vision schema expect. Errors name the field and say what the model has.
    pub fn check(&self, schema: &MapSchema) -> Result<(), EncodeError> {
        for (i, enc) in schema.encoders.iter().enumerate() {
            let field = |f: &str| format!("schema.encoders[{i}].{f}");
            let model = self.model(&field("model"), &enc.model)?;
            let list =
                |v: &[(String, Vec<i64>)]| v.iter().map(|(n, s)| format!("{n:?} {s:?}")).collect::<Vec<_>>().join(", ");
            let Some((_, shape)) = model.inputs.iter().find(|(n, _)| *n == enc.input) else {
                let msg = format!("the model has no input {:?}; its inputs: {}", enc.input, list(&model.inputs));
                return Err(Invalid::new(field("input"), msg).into());
            };
            let want = [1, 3, enc.height as i64, enc.width as i64];
            let fits = shape.len() == 4 && shape.iter().zip(want).all(|(have, w)| *have < 0 || *have == w);
            if !fits || model.inputs.len() != 1 {
                let msg = format!(
                    "the declaration feeds one float32 tensor {want:?} (3 x height x width) but the model's inputs are {}",
                    list(&model.inputs)
                );
                return Err(Invalid::new(field("input"), msg).into());
            }
            if !model.outputs.iter().any(|(n, _)| *n == enc.output) {
                let msg = format!("the model has no output {:?}; its outputs: {}", enc.output, list(&model.outputs));
                return Err(Invalid::new(field("output"), msg).into());
            }
            let blank = vec![0f32; 3 * enc.width * enc.height];
            let (shape, data) = model
                .run(0, &enc.input, [1, 3, enc.height, enc.width], &blank, &enc.output)
                .map_err(|e| Invalid::new(field("model"), e))?;
            let global = pooling::pool(enc.pooling, &shape, &data)
                .map_err(|e| Invalid::new(field("pooling"), format!("the model {e}")))?;
            for (j, c) in schema.channels.iter().enumerate().filter(|(_, c)| c.encoder == enc.name) {
                if c.dim != global.len() {
                    let msg = format!(
                        "is {} but encoder {:?} gives {} values (output shape {shape:?})",
                        c.dim,
                        enc.name,
                        global.len()
                    );
                    return Err(Invalid::new(format!("schema.channels[{j}].dim"), msg).into());
                }
            }
            if enc.local_features {
                let f = pooling::patch_features(&shape, &data, (enc.width, enc.height), (enc.width, enc.height), false)
                    .map_err(|e| Invalid::new(field("local_features"), format!("the model {e}")))?;
                let c = f.descriptors.len() / f.scores.len();
                if schema.vision.descriptor_dim != c {
                    let msg = format!(
                        "is {} but encoder {:?} gives {c}-d patch tokens",
                        schema.vision.descriptor_dim, enc.name
                    );
                    return Err(Invalid::new("schema.vision.descriptor_dim", msg).into());
                }
            }
        }
        Ok(())
    }

    /// Runs every encoder of `schema` that `wanted` accepts on each image of `jobs`
    /// (`(field, bytes)`, the field naming the image in errors, e.g. `places[3].image`),
    /// in parallel on the encoder pool. All or nothing: the first error is returned.
    pub fn encode(
        &self,
        schema: &MapSchema,
        jobs: &[(String, &[u8])],
        wanted: &(dyn Fn(&crate::model::Encoder) -> bool + Sync),
    ) -> Result<Vec<Encoded>, EncodeError> {
        use rayon::prelude::*;
        let pixels = request_pixels(jobs)?;
        let queued = self.queued.fetch_add(jobs.len(), Ordering::SeqCst);
        let _slots = Slots(&self.queued, jobs.len());
        let in_flight = self.pixels.fetch_add(pixels, Ordering::SeqCst);
        let _pixels = PixelSlots(&self.pixels, pixels);
        // A batch larger than the queue is taken when nothing else waits, else it could never run.
        if queued > 0 && queued + jobs.len() > self.config.max_queued {
            return Err(EncodeError::Busy(format!(
                "{queued} images are being encoded and this request brings {} (the queue holds {}); retry with backoff, or send descriptors",
                jobs.len(),
                self.config.max_queued
            )));
        }
        // Decoded pixels in total, whatever the core count: ~7 bytes each while decoding.
        if in_flight > 0 && in_flight + pixels > MAX_PIXELS_IN_FLIGHT {
            return Err(EncodeError::Busy(format!(
                "images of {} megapixels are being encoded and this request brings {} (the server takes {} at once); retry with backoff",
                in_flight / 1_000_000,
                pixels / 1_000_000,
                MAX_PIXELS_IN_FLIGHT / 1_000_000
            )));
        }
        self.pool
            .install(|| jobs.par_iter().map(|(field, bytes)| self.encode_one(schema, field, bytes, wanted)).collect())
    }

    fn encode_one(
        &self,
        schema: &MapSchema,
        field: &str,
        image: &[u8],
        wanted: &(dyn Fn(&crate::model::Encoder) -> bool + Sync),
    ) -> Result<Encoded, EncodeError> {
        let started = Instant::now();
        let img = image::decode(image).map_err(|r| Invalid::new(field, r))?;
        let slot = rayon::current_thread_index().unwrap_or(0);
        let mut out = Encoded::default();
        for enc in schema.encoders.iter().filter(|e| wanted(e)) {
            let model = self.model(field, &enc.model)?;
            let tensor = image::to_tensor(&img, enc.width, enc.height, &enc.mean, &enc.std);
            let (shape, data) = model
                .run(slot, &enc.input, [1, 3, enc.height, enc.width], &tensor, &enc.output)
                .map_err(|e| EncodeError::Unavailable(format!("{field}: encoder {:?}: {e}", enc.name)))?;
            let bad = |e: String| EncodeError::Unavailable(format!("{field}: encoder {:?}: the model {e}", enc.name));
            let mut global = pooling::pool(enc.pooling, &shape, &data).map_err(bad)?;
            if enc.normalize {
                pooling::l2_normalize(&mut global);
            }
            for c in schema.channels.iter().filter(|c| c.encoder == enc.name) {
                out.globals.insert(c.name.clone(), global.clone());
            }
            if enc.local_features {
                let size = ((enc.width, enc.height), (img.width, img.height));
                out.vision = Some(pooling::patch_features(&shape, &data, size.0, size.1, enc.normalize).map_err(bad)?);
            }
        }
        self.encoded.fetch_add(1, Ordering::Relaxed);
        self.encode_ns.fetch_add(started.elapsed().as_nanos() as u64, Ordering::Relaxed);
        Ok(out)
    }
}

/// Pixels one request's images may hold together (their headers' width × height):
/// two 8192 × 4096 images, or ~200 VGA frames.
pub const MAX_REQUEST_PIXELS: u64 = 64_000_000;
/// Pixels of all requests being encoded at once (one request past it alone still runs).
pub const MAX_PIXELS_IN_FLIGHT: u64 = 128_000_000;

/// The request's pixels from each image's header (nothing decoded); refused naming the
/// image that takes the request past [`MAX_REQUEST_PIXELS`].
fn request_pixels(jobs: &[(String, &[u8])]) -> Result<u64, EncodeError> {
    let mut total = 0u64;
    for (field, bytes) in jobs {
        let (w, h) = image::dimensions(bytes).map_err(|r| Invalid::new(field.as_str(), r))?;
        total += u64::from(w) * u64::from(h);
        if total > MAX_REQUEST_PIXELS {
            return Err(Invalid::new(
                field.as_str(),
                format!(
                    "brings the request's images to {:.1} megapixels; one request may hold {} (send fewer or smaller images per batch)",
                    total as f64 / 1e6,
                    MAX_REQUEST_PIXELS / 1_000_000
                ),
            )
            .into());
        }
    }
    Ok(total)
}

/// Gives reserved pixels back when the request is done, however it ends.
struct PixelSlots<'a>(&'a AtomicU64, u64);

impl Drop for PixelSlots<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(self.1, Ordering::SeqCst);
    }
}

/// Gives queue slots back when the request is done, however it ends.
struct Slots<'a>(&'a AtomicUsize, usize);

impl Drop for Slots<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(self.1, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A PNG that is only a header: `w × h` pixels by its IHDR, none of them there.
    fn png_header(w: u32, h: u32) -> Vec<u8> {
        fn crc32(bytes: &[u8]) -> u32 {
            let mut c = !0u32;
            for &b in bytes {
                c ^= u32::from(b);
                for _ in 0..8 {
                    c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
                }
            }
            !c
        }
        let mut ihdr = b"IHDR".to_vec();
        ihdr.extend_from_slice(&w.to_be_bytes());
        ihdr.extend_from_slice(&h.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]); // 8-bit RGB
        let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
        let mut chunk = |body: &[u8]| {
            png.extend_from_slice(&(body.len() as u32 - 4).to_be_bytes());
            png.extend_from_slice(body);
            png.extend_from_slice(&crc32(body).to_be_bytes());
        };
        chunk(&ihdr);
        // The decoder reads the header up to the first image data.
        chunk(b"IDAT");
        chunk(b"IEND");
        png
    }

    #[test]
    fn a_request_is_budgeted_by_its_images_headers() {
        let (a, b) = (png_header(8000, 4001), png_header(8000, 4001));
        let one = [("places[0].image".to_string(), a.as_slice())];
        assert_eq!(request_pixels(&one).unwrap(), 32_008_000);
        let two = [("places[0].image".to_string(), a.as_slice()), ("places[1].image".to_string(), b.as_slice())];
        match request_pixels(&two) {
            Err(EncodeError::Invalid(e)) => {
                let text = e.to_string();
                assert!(text.contains("places[1].image") && text.contains("64.0 megapixels"), "{text}")
            }
            r => panic!("two 32-megapixel images: {r:?}"),
        }
        let huge = png_header(9000, 10);
        let e = request_pixels(&[("places[0].image".to_string(), huge.as_slice())]).unwrap_err();
        assert!(e.to_string().contains("8192"), "{e}");
    }

    #[test]
    fn model_names_stay_inside_the_directory() {
        let dir = std::path::Path::new("/srv/models");
        assert_eq!(model_path(dir, "vit/a.onnx").unwrap(), dir.join("vit/a.onnx"));
        for bad in ["", "../x.onnx", "/etc/passwd", "a/../../b", "./a.onnx"] {
            assert!(model_path(dir, bad).is_err(), "{bad:?}");
        }
    }
}
