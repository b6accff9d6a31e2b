//! LiDAR clouds through the engine: encoded on the way in (never stored), retrieved by
//! ring key, re-ranked by the column-shift distance, verified by FPFH + the yaw-seeded
//! registration, with the transform checked against the scans' true poses.

use super::{Engine, EngineConfig, Error};
use crate::model::{
    Channel, Hit, LidarEncoder, LocalSchema, MapSchema, Metric, Place, PointCloud, Query, Rerank, Scoring,
};
use crate::store::MemStore;
use placedb_verify::sim::{relative, wrap, Rng, Terrain};
use std::sync::Arc;

fn schema() -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        channels: vec![Channel { encoder: "sc".into(), ..Channel::new("scan", 0, Metric::L2) }],
        vision: LocalSchema::default(),
        lidar: LocalSchema::default(),
        defaults: Default::default(),
        encoders: Vec::new(),
        lidar_encoders: vec![LidarEncoder { name: "sc".into(), local_features: true, ..LidarEncoder::default() }],
    }
}

fn engine() -> Engine {
    let engine =
        Engine::open(Arc::new(MemStore::new()), EngineConfig { query_threads: 1, ..EngineConfig::default() }).unwrap();
    engine.create_map("m", schema()).unwrap();
    engine
}

fn cloud(points: Vec<f32>) -> PointCloud {
    PointCloud { points, intensity: Vec::new() }
}

fn query(cloud: PointCloud, rerank: Rerank) -> Query {
    Query { cloud, k: 3, rerank, seed: 1, ..Query::default() }
}

#[test]
fn a_revisit_at_another_heading_finds_its_place_with_the_yaw_and_the_transform() {
    let mut rng = Rng::new(26);
    let terrain = Terrain::new(&mut rng);
    let engine = engine();
    let poses: Vec<[f64; 3]> = (0..8).map(|i| [-105.0 + 30.0 * i as f64, 0.0, 0.3 * i as f64]).collect();
    let places: Vec<Place> = poses
        .iter()
        .enumerate()
        .map(|(i, &at)| Place {
            id: i as u64 + 1,
            robot_id: "a".into(),
            cloud: cloud(terrain.scan(&mut rng, at, 12_000)),
            ..Place::default()
        })
        .collect();
    engine.add_places("m", places).unwrap();
    // Encoded and stored as a 20 x 60 matrix and FPFH features; the cloud is gone.
    let info = engine.get_map("m").unwrap();
    assert_eq!(info.schema.channels[0].dim, 1200);
    assert_eq!((info.schema.lidar.descriptor_dim, info.schema.lidar.keypoint_dim), (33, 3));
    let stored = engine.get_place("m", 3).unwrap();
    assert_eq!(stored.globals["scan"].len(), 1200);
    assert!(stored.lidar.keypoints.len() >= 3 * 50, "{} keypoints", stored.lidar.keypoints.len() / 3);
    assert!(stored.cloud.is_empty());

    for (trial, target) in [2usize, 5].into_iter().enumerate() {
        let p = poses[target];
        let q = [p[0] + rng.uniform(-1.5, 1.5), p[1] + rng.uniform(-1.5, 1.5), p[2] + rng.uniform(-3.0, 3.0)];
        let (turn, truth) = relative(p, q);
        let cloud = cloud(terrain.scan(&mut rng, q, 10_000));
        // The global stage alone: the right place first, the yaw to a sector.
        let hits = engine.query("m", query(cloud.clone(), Rerank::None)).unwrap().hits;
        assert_eq!(hits[0].place_id, target as u64 + 1, "trial {trial}: {hits:?}");
        let yaw = hits[0].yaw_rad.expect("a Scan Context hit carries its yaw");
        let sector = std::f64::consts::TAU / 60.0;
        assert!(wrap(yaw - turn).abs() <= sector, "trial {trial}: yaw {yaw:.3}, truth {turn:.3}");
        assert!(hits.windows(2).all(|w| w[0].global_distance <= w[1].global_distance), "sorted by shift distance");
        // Verified: the transform query -> place from the FPFH matches.
        let hits: Vec<Hit> = engine.query("m", query(cloud, Rerank::Ransac)).unwrap().hits;
        let top = &hits[0];
        assert_eq!(top.place_id, target as u64 + 1, "trial {trial}: {hits:?}");
        let m = top.rigid_transform.expect("a verified transform");
        let found_yaw = m[4].atan2(m[0]);
        assert!(wrap(found_yaw - turn).abs() < 2f64.to_radians(), "trial {trial}: yaw {found_yaw:.3}, truth {turn:.3}");
        let err = ((m[3] - truth[0]).powi(2) + (m[7] - truth[1]).powi(2)).sqrt();
        assert!(err < 0.25, "trial {trial}: translation off by {err:.2} m ({} inliers)", top.inliers_lidar);
    }
}

#[test]
fn clouds_that_cannot_be_encoded_or_that_clash_are_refused_naming_the_field() {
    let engine = engine();
    let cloud = |n: usize| cloud(vec![1.0; n]);
    let add = |p: Place| match engine.add_places("m", vec![p]) {
        Err(Error::Invalid(i)) => i.field,
        r => panic!("{r:?}"),
    };
    assert_eq!(add(Place { cloud: cloud(7), ..Place::default() }), "places[0].cloud.points");
    assert_eq!(
        add(Place { cloud: PointCloud { points: vec![1.0; 6], intensity: vec![1.0] }, ..Place::default() }),
        "places[0].cloud.intensity"
    );
    assert_eq!(add(Place { cloud: cloud(3 * 300_001), ..Place::default() }), "places[0].cloud.points");
    let mut both = Place { cloud: cloud(30), ..Place::default() };
    both.globals.insert("scan".into(), vec![0.0; 1200]);
    assert_eq!(add(both), "places[0].global_descriptors[\"scan\"]");
    let mut with_lidar = Place { cloud: cloud(30), ..Place::default() };
    with_lidar.lidar.keypoints = vec![0.0; 3];
    assert_eq!(add(with_lidar), "places[0].lidar");
    // Nothing usable in range (drivers' NaN for no return; coordinates not in the sensor frame).
    assert_eq!(add(Place { cloud: self::cloud(vec![f32::NAN; 30]), ..Place::default() }), "places[0].cloud.points");
    let far = Place { cloud: self::cloud([1.0e6, 2.0e6, 3.0].repeat(10)), ..Place::default() };
    let ok = Place { cloud: self::cloud([5.0, 1.0, -1.0].repeat(10)), ..Place::default() };
    match engine.add_places("m", vec![ok, far]) {
        Err(Error::Invalid(i)) => {
            assert!(i.field == "places[1].cloud.points" && i.reason.contains("sensor frame"), "{i:?}")
        }
        r => panic!("{r:?}"),
    }
    assert_eq!(engine.get_map("m").unwrap().place_count, 0, "nothing was added");
    let q = Query { vector: vec![0.0; 1200], ..query(cloud(30), Rerank::None) };
    assert!(matches!(engine.query("m", q), Err(Error::Invalid(i)) if i.field == "cloud"));
    // A map without LiDAR encoders says so.
    let plain = MapSchema { lidar_encoders: Vec::new(), channels: vec![Channel::new("g", 2, Metric::L2)], ..schema() };
    engine.create_map("plain", plain).unwrap();
    let e = engine.add_places("plain", vec![Place { cloud: cloud(30), ..Place::default() }]).unwrap_err();
    assert!(e.to_string().contains("schema.lidar_encoders"), "{e}");
}

#[test]
fn lidar_encoder_declarations_get_their_defaults_or_a_clear_refusal() {
    let engine = engine();
    let info = engine.get_map("m").unwrap();
    let e = &info.schema.lidar_encoders[0];
    assert_eq!((e.rings, e.sectors, e.max_range_m, e.voxel_m, e.max_keypoints), (20, 60, 80.0, 1.0, 512));
    assert_eq!(info.schema.defaults.inlier_threshold_lidar, Some(1.0));
    let refused = |f: &dyn Fn(&mut MapSchema)| {
        let mut s = schema();
        f(&mut s);
        match engine.create_map("x", s) {
            Err(Error::Invalid(i)) => i.field,
            r => panic!("{r:?}"),
        }
    };
    assert_eq!(refused(&|s| s.channels[0].dim = 100), "schema.channels[0].dim");
    assert_eq!(refused(&|s| s.channels[0].metric = Metric::Cosine), "schema.channels[0].metric");
    assert_eq!(refused(&|s| s.lidar_encoders[0].max_range_m = -1.0), "schema.lidar_encoders[0].max_range_m");
    assert_eq!(refused(&|s| s.lidar_encoders[0].voxel_m = 0.05), "schema.lidar_encoders[0].voxel_m");
    assert_eq!(refused(&|s| s.lidar_encoders[0].feature_radius_m = 6.0), "schema.lidar_encoders[0].feature_radius_m");
    assert_eq!(refused(&|s| s.lidar_encoders[0].rings = 100), "schema.lidar_encoders[0].sectors");
    assert_eq!(refused(&|s| s.lidar_encoders[0].max_keypoints = 20_000), "schema.lidar_encoders[0].max_keypoints");
    assert_eq!(refused(&|s| s.lidar.descriptor_dim = 8), "schema.lidar_encoders[0].local_features");
    let unknown = |s: &mut MapSchema| {
        s.channels[0].encoder = "nope".into();
        s.channels[0].dim = 4;
    };
    assert_eq!(refused(&unknown), "schema.channels[0].encoder");
}

/// Issue #34: on unstructured ground, the count of FPFH inliers re-ordered candidates worse
/// than the Scan Context distance it was given. Revisits 0–4 m off at any heading over a
/// database scanned every 6 m (on this seed counting took first place from 5 of the 13
/// revisits Scan Context ranked first): the default (geometric) score never does, and a
/// hit is a same-place match only where its transform is right.
#[test]
fn verification_never_ranks_a_revisit_below_where_scan_context_put_it() {
    let mut rng = Rng::new(37);
    let terrain = Terrain::new(&mut rng);
    let engine = engine();
    let poses: Vec<[f64; 3]> =
        (0..20).map(|i| [-114.0 + 6.0 * i as f64, rng.uniform(-3.0, 3.0), rng.uniform(-3.1, 3.1)]).collect();
    let places: Vec<Place> = poses
        .iter()
        .enumerate()
        .map(|(i, &at)| Place {
            id: i as u64 + 1,
            cloud: cloud(terrain.scan(&mut rng, at, 12_000)),
            ..Place::default()
        })
        .collect();
    engine.add_places("m", places).unwrap();
    let first = |hits: &[Hit], id: u64| hits.first().is_some_and(|h| h.place_id == id);
    let (mut sc, mut counted, mut geometric, mut matches) = (0, 0, 0, 0);
    for trial in 0..16 {
        let target = 1 + (trial * 7) % 18;
        let p = poses[target];
        let q = [p[0] + rng.uniform(-3.0, 3.0), p[1] + rng.uniform(-4.0, 4.0), rng.uniform(-3.1, 3.1)];
        let cloud = cloud(terrain.scan(&mut rng, q, 10_000));
        let ask = |rerank, scoring| {
            let mut q = Query { k: 25, candidates: 25, ..query(cloud.clone(), rerank) };
            q.params.scoring = scoring;
            engine.query("m", q).unwrap().hits
        };
        let none = ask(Rerank::None, None);
        let count = ask(Rerank::Ransac, Some(Scoring::Count));
        let default = ask(Rerank::Ransac, None);
        let id = target as u64 + 1;
        assert!(
            !first(&none, id) || first(&default, id),
            "trial {trial}: Scan Context ranked place {id} first, the geometric score {:?}",
            default.iter().take(3).map(|h| (h.place_id, h.score, h.overlap, h.inliers_lidar)).collect::<Vec<_>>()
        );
        sc += first(&none, id) as usize;
        counted += first(&count, id) as usize;
        geometric += first(&default, id) as usize;
        for h in default.iter().filter(|h| h.is_match) {
            let (_, truth) = relative(poses[h.place_id as usize - 1], q);
            let t = h.rigid_transform.expect("a match has a transform");
            let err = ((t[3] - truth[0]).powi(2) + (t[7] - truth[1]).powi(2)).sqrt();
            assert!(err < 1.5, "trial {trial}: place {} matched {err:.2} m off", h.place_id);
            matches += 1;
        }
    }
    eprintln!("R@1 of 16: Scan Context {sc}, inlier counting {counted}, geometric {geometric}; {matches} matches");
    assert!(geometric >= sc.max(counted), "geometric R@1 {geometric}/16, Scan Context {sc}, counting {counted}");
    assert!(matches >= sc / 2, "{matches} same-place matches where Scan Context found {sc}");
}

/// The geometric score is Scan Context's order until a fit with enough inliers lifts a
/// candidate, and more overlap lifts it further.
#[test]
fn the_geometric_score_only_lifts_and_needs_enough_inliers() {
    use super::rerank::{geometric, GEOMETRIC_MIN_INLIERS as MIN};
    let mut rng = Rng::new(3);
    for _ in 0..200 {
        let (d1, d2) = (rng.uniform(0.0, 1.2) as f32, rng.uniform(0.0, 1.2) as f32);
        let o = rng.uniform(0.0, 1.0) as f32;
        // Without a fit (or with too few inliers) the order is the distance's.
        let unfit = |d| geometric(d, None, 0);
        assert_eq!(unfit(d1) >= unfit(d2), d1 <= d2 || (d1 >= 1.0 && d2 >= 1.0));
        assert_eq!(geometric(d1, Some(o), MIN - 1), unfit(d1));
        // A fit never lowers a score, more overlap raises it, and it stays in [0, 1].
        let lifted = geometric(d1, Some(o), MIN);
        assert!(lifted >= unfit(d1) && (0.0..=1.0).contains(&lifted));
        assert!(geometric(d1, Some((o + 0.1).min(1.0)), MIN) >= lifted);
    }
}
