//! `placedb-cli synth`: a seeded synthetic multi-robot dataset with *aliasing*.
//!
//! The world is a square of 3-D landmarks, each of one of a few look-alike types. A
//! landmark's descriptor (vision 128-d, LiDAR 32-d) is `aliasing · prototype[type] +
//! (1 − aliasing) · own`, normalised, so landmarks of a type look alike and only their
//! small own part tells them apart. Per keyframe (pose x, y, yaw):
//! - **global** (256-d): a fixed random projection of the visible landmarks' type
//!   histogram (distance-weighted), plus noise — a noisy function of what is visible,
//!   hence ambiguous between places that see a similar mix of types;
//! - **vision**: pinhole projections (224×224, 120° field of view, camera 1.5 m high)
//!   of the landmarks within 40 m ahead, with 0.5 px noise, and their descriptors plus noise;
//! - **LiDAR**: the landmarks within 30 m, in the sensor frame, with 3 cm noise;
//! - **Super-features** (16 per modality): slot k is the mean descriptor of the visible
//!   landmarks whose id ≡ k (mod 16), plus noise — ordered, so the row index is the ID;
//! - the true pose.
//!
//! Robots: `rover-a` drives a 320 m square loop and `rover-b` a cross through it (the
//! database); `rover-c` re-drives the loop 1.5 m to the side and `rover-d` the cross
//! 1 m to the side, later (the queries). Keyframes every `--step` metres.
//!
//! Files (all language-neutral): `database.pb` and `queries.pb` are streams of
//! length-delimited `placedb.v1.Place` messages (varint length, then the message — what
//! protobuf's `writeDelimitedTo` / Python's `_VarintBytes(len) + msg` write);
//! `schema.json` is the `MapSchema` in proto3 JSON.

use anyhow::{Context, Result};
use placedb_client::pb;
use prost::Message;
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::io::Write;
use std::path::{Path, PathBuf};

pub const GLOBAL_DIM: usize = 256;
pub const VISION_DIM: usize = 128;
pub const LIDAR_DIM: usize = 32;
pub const SUPERFEATURES: usize = 16;

#[derive(clap::Args, Clone)]
pub struct SynthArgs {
    /// Output directory (created).
    #[arg(long, default_value = "synth")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Landmarks in the world.
    #[arg(long, default_value_t = 6000)]
    pub landmarks: usize,
    /// Look-alike landmark types (fewer types: more aliasing).
    #[arg(long, default_value_t = 6)]
    pub types: usize,
    /// Weight of the type prototype in a landmark's descriptor, 0..1 (higher: more aliasing).
    #[arg(long, default_value_t = 0.8)]
    pub aliasing: f32,
    /// Multiplier of the local noise levels (descriptors, keypoints, Super-features).
    #[arg(long, default_value_t = 1.0)]
    pub noise: f32,
    /// Standard deviation of the per-dimension noise on the (256-d, then normalised)
    /// global descriptor: appearance change between sessions, the encoder's own error.
    #[arg(long, default_value_t = 0.1)]
    pub global_noise: f32,
    /// Side of the square world, metres.
    #[arg(long, default_value_t = 400.0)]
    pub world: f64,
    /// Metres between keyframes.
    #[arg(long, default_value_t = 5.0)]
    pub step: f64,
}

struct Landmark {
    pos: [f64; 3],
    ty: usize,
    vision: Vec<f32>,
    lidar: Vec<f32>,
}

fn gaussian(rng: &mut StdRng) -> f32 {
    // Box–Muller; enough for synthetic noise.
    let (u1, u2): (f32, f32) = (rng.random_range(1e-7..1.0), rng.random_range(0.0..1.0));
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn unit(rng: &mut StdRng, n: usize) -> Vec<f32> {
    let mut v: Vec<f32> = (0..n).map(|_| gaussian(rng)).collect();
    normalise(&mut v);
    v
}

fn normalise(v: &mut [f32]) {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if n > 0.0 {
        v.iter_mut().for_each(|x| *x /= n);
    }
}

fn mix(a: &[f32], b: &[f32], w: f32) -> Vec<f32> {
    let mut v: Vec<f32> = a.iter().zip(b).map(|(x, y)| w * x + (1.0 - w) * y).collect();
    normalise(&mut v);
    v
}

pub struct World {
    landmarks: Vec<Landmark>,
    projection: Vec<f32>, // GLOBAL_DIM × types
    types: usize,
    noise: f32,
    global_noise: f32,
}

impl World {
    pub fn new(a: &SynthArgs) -> World {
        let mut rng = StdRng::seed_from_u64(a.seed);
        let proto_v: Vec<Vec<f32>> = (0..a.types).map(|_| unit(&mut rng, VISION_DIM)).collect();
        let proto_l: Vec<Vec<f32>> = (0..a.types).map(|_| unit(&mut rng, LIDAR_DIM)).collect();
        let landmarks = (0..a.landmarks)
            .map(|_| {
                let ty = rng.random_range(0..a.types);
                let pos = [rng.random_range(0.0..a.world), rng.random_range(0.0..a.world), rng.random_range(0.0..3.0)];
                let (ov, ol) = (unit(&mut rng, VISION_DIM), unit(&mut rng, LIDAR_DIM));
                Landmark {
                    pos,
                    ty,
                    vision: mix(&proto_v[ty], &ov, a.aliasing),
                    lidar: mix(&proto_l[ty], &ol, a.aliasing),
                }
            })
            .collect();
        let projection = (0..GLOBAL_DIM * a.types).map(|_| gaussian(&mut rng)).collect();
        World { landmarks, projection, types: a.types, noise: a.noise, global_noise: a.global_noise }
    }

    /// The keyframe a robot records at (x, y, yaw).
    pub fn keyframe(&self, rng: &mut StdRng, robot: &str, stamp_ns: i64, x: f64, y: f64, yaw: f64) -> pb::Place {
        let (c, s) = (yaw.cos(), yaw.sin());
        let f = 112.0 / (60f64.to_radians()).tan();
        let mut hist = vec![0.0f32; self.types];
        let mut vision = pb::LocalFeatures::default();
        let mut lidar = pb::LocalFeatures::default();
        let mut sv = vec![vec![0.0f32; VISION_DIM]; SUPERFEATURES];
        let mut sl = vec![vec![0.0f32; LIDAR_DIM]; SUPERFEATURES];
        let n = self.noise;
        for (id, l) in self.landmarks.iter().enumerate() {
            let (dx, dy) = (l.pos[0] - x, l.pos[1] - y);
            let d = (dx * dx + dy * dy).sqrt();
            if d > 40.0 {
                continue;
            }
            // Sensor frame: forward, left, up.
            let (fw, left) = (c * dx + s * dy, -s * dx + c * dy);
            let mut seen = false;
            if d <= 30.0 {
                lidar
                    .keypoints
                    .extend([fw, left, l.pos[2]].map(|v| (v + 0.03 * n as f64 * gaussian(rng) as f64) as f32));
                lidar.descriptors.extend(l.lidar.iter().map(|v| v + 0.01 * n * gaussian(rng)));
                sl[id % SUPERFEATURES].iter_mut().zip(&l.lidar).for_each(|(a, b)| *a += b);
                seen = true;
            }
            if fw > 1.0 {
                let u = 112.0 - f * left / fw;
                let v = 112.0 - f * (l.pos[2] - 1.5) / fw;
                if (0.0..224.0).contains(&u) && (0.0..224.0).contains(&v) {
                    vision.keypoints.extend([u, v].map(|p| (p + 0.5 * n as f64 * gaussian(rng) as f64) as f32));
                    vision.descriptors.extend(l.vision.iter().map(|v| v + 0.01 * n * gaussian(rng)));
                    sv[id % SUPERFEATURES].iter_mut().zip(&l.vision).for_each(|(a, b)| *a += b);
                    seen = true;
                }
            }
            if seen {
                hist[l.ty] += (1.0 - d / 45.0) as f32;
            }
        }
        let total: f32 = hist.iter().sum::<f32>().max(1e-6);
        let mut global: Vec<f32> = (0..GLOBAL_DIM)
            .map(|i| {
                (0..self.types).map(|t| self.projection[i * self.types + t] * hist[t] / total).sum::<f32>()
                    + self.global_noise * gaussian(rng)
            })
            .collect();
        normalise(&mut global);
        let mut flat = |slots: Vec<Vec<f32>>, dim: usize| -> Vec<f32> {
            slots
                .into_iter()
                .flat_map(|mut v| {
                    normalise(&mut v);
                    v.iter_mut().for_each(|x| *x += 0.02 * n * gaussian(rng));
                    debug_assert_eq!(v.len(), dim);
                    v
                })
                .collect()
        };
        vision.superfeatures = flat(sv, VISION_DIM);
        lidar.superfeatures = flat(sl, LIDAR_DIM);
        pb::Place {
            robot_id: robot.into(),
            session_id: format!("{robot}-1"),
            stamp_ns,
            pose: Some(pb::Pose {
                x,
                y,
                qw: (yaw / 2.0).cos(),
                qz: (yaw / 2.0).sin(),
                frame: "world".into(),
                ..Default::default()
            }),
            global_descriptors: [("umf".to_string(), pb::Vector { values: global })].into(),
            vision: Some(vision),
            lidar: Some(lidar),
            ..Default::default()
        }
    }
}

/// The map schema the files are made for.
pub fn schema() -> pb::MapSchema {
    pb::MapSchema {
        encoders: Vec::new(),
        channels: vec![placedb_client::channel("umf", GLOBAL_DIM as u32, pb::Metric::Cosine)],
        vision: Some(pb::LocalSchema {
            descriptor_dim: VISION_DIM as u32,
            keypoint_dim: 2,
            superfeature_dim: VISION_DIM as u32,
            superfeature_count: SUPERFEATURES as u32,
        }),
        lidar: Some(pb::LocalSchema {
            descriptor_dim: LIDAR_DIM as u32,
            keypoint_dim: 3,
            superfeature_dim: LIDAR_DIM as u32,
            superfeature_count: SUPERFEATURES as u32,
        }),
        defaults: None,
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    }
}

/// Poses (x, y, yaw) every `step` metres along a polyline, offset `side` metres to the left.
fn drive(points: &[(f64, f64)], step: f64, side: f64) -> Vec<(f64, f64, f64)> {
    let mut out = Vec::new();
    for w in points.windows(2) {
        let ((x0, y0), (x1, y1)) = (w[0], w[1]);
        let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
        let yaw = (y1 - y0).atan2(x1 - x0);
        let (nx, ny) = (-yaw.sin(), yaw.cos());
        let mut t = 0.0;
        while t < len {
            let (x, y) = (x0 + (x1 - x0) * t / len, y0 + (y1 - y0) * t / len);
            out.push((x + side * nx, y + side * ny, yaw));
            t += step;
        }
    }
    out
}

fn write_stream(path: &Path, places: &[pb::Place]) -> Result<()> {
    let mut f = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    for p in places {
        f.write_all(&p.encode_length_delimited_to_vec())?;
    }
    f.flush()?;
    Ok(())
}

/// Reads a stream of length-delimited `Place` messages.
pub fn read_stream(path: &Path) -> Result<Vec<pb::Place>> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut buf = bytes.as_slice();
    let mut out = Vec::new();
    while !buf.is_empty() {
        out.push(pb::Place::decode_length_delimited(&mut buf).with_context(|| {
            format!("{}: place {} is not a valid length-delimited Place", path.display(), out.len())
        })?);
    }
    Ok(out)
}

/// (database, queries) of the default scenario.
pub fn generate(a: &SynthArgs) -> (Vec<pb::Place>, Vec<pb::Place>) {
    let world = World::new(a);
    let (lo, hi, mid) = (0.1 * a.world, 0.9 * a.world, 0.5 * a.world);
    let square = [(lo, lo), (hi, lo), (hi, hi), (lo, hi), (lo, lo)];
    let cross_h = [(lo, mid), (hi, mid)];
    let cross_v = [(mid, lo), (mid, hi)];
    let mut rng = StdRng::seed_from_u64(a.seed ^ 0x5eed);
    let mut record = |robot: &str, poses: Vec<(f64, f64, f64)>, t0: i64| -> Vec<pb::Place> {
        poses
            .into_iter()
            .enumerate()
            .map(|(k, (x, y, yaw))| world.keyframe(&mut rng, robot, t0 + k as i64 * 1_000_000_000, x, y, yaw))
            .collect()
    };
    let mut db = record("rover-a", drive(&square, a.step, 0.0), 0);
    let mut cross = drive(&cross_h, a.step, 0.0);
    cross.extend(drive(&cross_v, a.step, 0.0));
    db.extend(record("rover-b", cross, 0));
    let mut queries = record("rover-c", drive(&square, a.step, 1.5), 10_000_000_000_000);
    let mut cross = drive(&cross_h, a.step, 1.0);
    cross.extend(drive(&cross_v, a.step, 1.0));
    queries.extend(record("rover-d", cross, 10_000_000_000_000));
    (db, queries)
}

pub fn run(a: SynthArgs) -> Result<()> {
    std::fs::create_dir_all(&a.out).with_context(|| format!("cannot create {}", a.out.display()))?;
    let (db, queries) = generate(&a);
    write_stream(&a.out.join("database.pb"), &db)?;
    write_stream(&a.out.join("queries.pb"), &queries)?;
    std::fs::write(a.out.join("schema.json"), serde_json::to_string_pretty(&schema())?)?;
    let mean =
        |ps: &[pb::Place], f: fn(&pb::Place) -> usize| ps.iter().map(f).sum::<usize>() as f64 / ps.len().max(1) as f64;
    println!(
        "wrote {} database and {} query places to {} (mean {:.0} vision and {:.0} LiDAR keypoints per place)",
        db.len(),
        queries.len(),
        a.out.display(),
        mean(&db, |p| p.vision.as_ref().map_or(0, |v| v.keypoints.len() / 2)),
        mean(&db, |p| p.lidar.as_ref().map_or(0, |v| v.keypoints.len() / 3)),
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args() -> SynthArgs {
        SynthArgs {
            out: PathBuf::new(),
            seed: 3,
            landmarks: 3000,
            types: 4,
            aliasing: 0.8,
            noise: 1.0,
            global_noise: 0.1,
            world: 200.0,
            step: 10.0,
        }
    }

    #[test]
    fn same_seed_same_dataset_and_shapes_fit_the_schema() {
        let (db, q) = generate(&args());
        let (db2, q2) = generate(&args());
        assert_eq!(db, db2);
        assert_eq!(q, q2);
        for p in db.iter().chain(&q) {
            let (v, l) = (p.vision.as_ref().unwrap(), p.lidar.as_ref().unwrap());
            assert_eq!(v.descriptors.len(), v.keypoints.len() / 2 * VISION_DIM);
            assert_eq!(l.descriptors.len(), l.keypoints.len() / 3 * LIDAR_DIM);
            assert!(v.keypoints.iter().all(|x| (-5.0..229.0).contains(x)), "pixels stay on the 224 grid");
            assert_eq!(v.superfeatures.len(), SUPERFEATURES * VISION_DIM);
            assert_eq!(p.global_descriptors["umf"].values.len(), GLOBAL_DIM);
        }
    }

    #[test]
    fn streams_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let (db, _) = generate(&args());
        let path = dir.path().join("db.pb");
        write_stream(&path, &db).unwrap();
        assert_eq!(read_stream(&path).unwrap(), db);
        std::fs::write(&path, [0x05, 0x01]).unwrap();
        assert!(read_stream(&path).is_err(), "a truncated stream is an error, not a short read");
    }
}
