//! An aliased map and a revisit of it with ground truth, shared by the re-ranking and
//! object-storage suites: a look-alike place (id 2) has the query's exact global
//! descriptor, the true place (id 1) is only fifth by global distance, and its local
//! features are the query's under a known homography (vision) and rigid motion (LiDAR).

use crate::random_vec;
use placedb_client::{channel, pb, Client};
use rand::{rngs::StdRng, Rng};

pub const VD: usize = 16; // vision descriptor dim
pub const LD: usize = 8; // LiDAR descriptor dim
pub const SF: usize = 12; // Super-features per modality
pub const SD: usize = 6; // Super-feature dim

pub fn map_schema() -> pb::MapSchema {
    pb::MapSchema {
        encoders: Vec::new(),
        channels: vec![channel("g", 8, pb::Metric::L2)],
        vision: Some(pb::LocalSchema {
            descriptor_dim: VD as u32,
            keypoint_dim: 2,
            superfeature_dim: SD as u32,
            superfeature_count: SF as u32,
        }),
        lidar: Some(pb::LocalSchema {
            descriptor_dim: LD as u32,
            keypoint_dim: 3,
            superfeature_dim: SD as u32,
            superfeature_count: SF as u32,
        }),
        defaults: Some(pb::RerankDefaults { threshold: Some(20.0), ..Default::default() }),
        lidar_encoders: Vec::new(),
        closures: None,
        budget: None,
    }
}

pub fn random_local(rng: &mut StdRng, nv: usize, nl: usize) -> (pb::LocalFeatures, pb::LocalFeatures) {
    let vision = pb::LocalFeatures {
        keypoints: (0..nv * 2).map(|_| rng.random_range(0.0..224.0)).collect(),
        descriptors: random_vec(rng, nv * VD),
        superfeatures: random_vec(rng, SF * SD),
        ..Default::default()
    };
    let lidar = pb::LocalFeatures {
        keypoints: (0..nl * 3).map(|_| rng.random_range(-30.0..30.0)).collect(),
        descriptors: random_vec(rng, nl * LD),
        superfeatures: random_vec(rng, SF * SD),
        ..Default::default()
    };
    (vision, lidar)
}

pub fn place(global: Vec<f32>, local: (pb::LocalFeatures, pb::LocalFeatures)) -> pb::Place {
    pb::Place {
        robot_id: "rover".into(),
        global_descriptors: [("g".to_string(), pb::Vector { values: global })].into(),
        vision: Some(local.0),
        lidar: Some(local.1),
        pose: Some(pb::Pose { qw: 1.0, ..Default::default() }),
        ..Default::default()
    }
}

// Ground truth of the revisit: candidate pixels = H · query pixels, candidate points = R q + t.
pub const H: [f64; 9] = [0.95, -0.12, 12.0, 0.10, 0.97, -8.0, 1e-4, -5e-5, 1.0];
pub const ANGLE: f64 = 0.4; // rad about z
pub const T: [f64; 3] = [1.5, -2.0, 0.3];

/// A query that revisits `truth` (70 % of its keypoints re-observed, the rest new).
pub fn revisit(rng: &mut StdRng, truth: &pb::Place, global: Vec<f32>) -> pb::QueryRequest {
    let tv = truth.vision.as_ref().unwrap();
    let tl = truth.lidar.as_ref().unwrap();
    let mut vision = pb::LocalFeatures::default();
    let hinv = invert3(&H);
    for i in 0..tv.keypoints.len() / 2 {
        let (u, v, d) = if i % 10 < 7 {
            let p = apply_h(&hinv, [tv.keypoints[2 * i] as f64, tv.keypoints[2 * i + 1] as f64]);
            let d: Vec<f32> =
                tv.descriptors[i * VD..(i + 1) * VD].iter().map(|x| x + rng.random_range(-0.02..0.02)).collect();
            (p[0] + rng.random_range(-0.5..0.5), p[1] + rng.random_range(-0.5..0.5), d)
        } else {
            (rng.random_range(0.0..224.0), rng.random_range(0.0..224.0), random_vec(rng, VD))
        };
        vision.keypoints.extend([u as f32, v as f32]);
        vision.descriptors.extend(d);
    }
    let (c, s) = (ANGLE.cos(), ANGLE.sin());
    let mut lidar = pb::LocalFeatures::default();
    for i in 0..tl.keypoints.len() / 3 {
        let p: [f64; 3] = std::array::from_fn(|k| tl.keypoints[3 * i + k] as f64);
        if i % 10 < 7 {
            // q = Rᵀ (p − t)
            let d = [p[0] - T[0], p[1] - T[1], p[2] - T[2]];
            let q = [c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]];
            lidar.keypoints.extend(q.iter().map(|x| (*x + rng.random_range(-0.02..0.02)) as f32));
            lidar
                .descriptors
                .extend(tl.descriptors[i * LD..(i + 1) * LD].iter().map(|x| x + rng.random_range(-0.02..0.02)));
        } else {
            lidar.keypoints.extend((0..3).map(|_| rng.random_range(-30.0f32..30.0)));
            lidar.descriptors.extend(random_vec(rng, LD));
        }
    }
    vision.superfeatures = tv.superfeatures.iter().map(|x| x + rng.random_range(-0.01..0.01)).collect();
    lidar.superfeatures = tl.superfeatures.iter().map(|x| x + rng.random_range(-0.01..0.01)).collect();
    pb::QueryRequest {
        map: "m".into(),
        global_descriptor: global,
        vision: Some(vision),
        lidar: Some(lidar),
        k: 3,
        ..Default::default()
    }
}

pub fn apply_h(h: &[f64; 9], x: [f64; 2]) -> [f64; 2] {
    let w = h[6] * x[0] + h[7] * x[1] + h[8];
    [(h[0] * x[0] + h[1] * x[1] + h[2]) / w, (h[3] * x[0] + h[4] * x[1] + h[5]) / w]
}

pub fn invert3(m: &[f64; 9]) -> [f64; 9] {
    let det =
        m[0] * (m[4] * m[8] - m[5] * m[7]) - m[1] * (m[3] * m[8] - m[5] * m[6]) + m[2] * (m[3] * m[7] - m[4] * m[6]);
    let adj = [
        m[4] * m[8] - m[5] * m[7],
        m[2] * m[7] - m[1] * m[8],
        m[1] * m[5] - m[2] * m[4],
        m[5] * m[6] - m[3] * m[8],
        m[0] * m[8] - m[2] * m[6],
        m[2] * m[3] - m[0] * m[5],
        m[3] * m[7] - m[4] * m[6],
        m[1] * m[6] - m[0] * m[7],
        m[0] * m[4] - m[1] * m[3],
    ];
    adj.map(|v| v / det)
}

/// A map where the look-alike (id 2) has the query's exact global descriptor and the
/// true place (id 1) is only fifth by global distance.
pub async fn aliased_map(c: &Client, rng: &mut StdRng) -> pb::QueryRequest {
    aliased_map_in(c, rng, map_schema()).await
}

pub async fn aliased_map_in(c: &Client, rng: &mut StdRng, schema: pb::MapSchema) -> pb::QueryRequest {
    c.create_map("m", schema).await.unwrap();
    let q_global = random_vec(rng, 8);
    let near =
        |rng: &mut StdRng, r: f32| -> Vec<f32> { q_global.iter().map(|x| x + rng.random_range(-r..r)).collect() };
    let truth = place(near(rng, 0.4), random_local(rng, 150, 120));
    let mut batch = vec![truth.clone(), place(q_global.clone(), random_local(rng, 150, 120))];
    batch.extend((0..3).map(|_| place(near(rng, 0.1), random_local(rng, 150, 120))));
    batch.extend((0..20).map(|_| place(random_vec(rng, 8), random_local(rng, 150, 120))));
    c.add_places("m", batch).await.unwrap();
    revisit(rng, &truth, q_global)
}
