//! `near` through the real server, served by the spatial index: on a plane of thousands
//! of places (z = 0, many on the same spot, some without a pose), queries at several radii
//! return exactly the brute-force filtered top-k — while only the delta is there, after
//! enough adds to cut a rebuild, after deletes, and after a restart (rebuilt at start-up).

use placedb_client::{pb, Client};
use placedb_tests::{random_vec, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::BTreeMap;

const DIM: usize = 8;
const MAP: &str = "plane";

/// A place on a 200 m × 200 m plane at z = 0; by `i`, one in four on one of 40 shared
/// spots and one in twenty with no pose at all.
fn place(rng: &mut StdRng, spots: &[(f64, f64)], i: usize) -> pb::Place {
    let pose = match i % 20 {
        0 => None,
        _ if i % 4 == 1 => {
            let (x, y) = spots[rng.random_range(0..spots.len())];
            Some(pb::Pose { x, y, qw: 1.0, ..Default::default() })
        }
        _ => Some(pb::Pose {
            x: rng.random_range(0.0..200.0),
            y: rng.random_range(0.0..200.0),
            qw: 1.0,
            ..Default::default()
        }),
    };
    pb::Place {
        robot_id: ["r1", "r2"][i % 2].into(),
        session_id: "s".into(),
        stamp_ns: i as i64,
        pose,
        global_descriptors: [("g".to_string(), pb::Vector { values: random_vec(rng, DIM) })].into(),
        ..Default::default()
    }
}

async fn add(c: &Client, rng: &mut StdRng, spots: &[(f64, f64)], all: &mut BTreeMap<u64, pb::Place>, n: usize) {
    for _ in 0..n / 500 {
        let batch: Vec<pb::Place> = (0..500)
            .map(|_| {
                let i = rng.random_range(0..1_000_000);
                place(rng, spots, i)
            })
            .collect();
        let ids = c.add_places(MAP, batch.clone()).await.unwrap().ids;
        all.extend(ids.into_iter().zip(batch));
    }
}

/// The server's squared L2 for 8-d rows (one f32 lane per dimension, then summed in
/// order), so the oracle ranks exactly as the server does and no near-tie can flake.
fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    let acc: Vec<f32> = a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).collect();
    acc.iter().sum()
}

/// The filtered top-k computed here from what was added, ties by id; a place without a
/// pose never passes `near` (the server's rule, kept by the spatial index).
fn oracle(
    all: &BTreeMap<u64, pb::Place>,
    q: &[f32],
    k: usize,
    near: Option<([f64; 3], f64)>,
    robot: Option<&str>,
) -> Vec<u64> {
    let mut v: Vec<(f32, u64)> = all
        .iter()
        .filter(|(_, p)| robot.is_none_or(|r| p.robot_id == r))
        .filter(|(_, p)| {
            near.is_none_or(|(c, r)| {
                p.pose.as_ref().is_some_and(|s| {
                    [s.x, s.y, s.z].iter().zip(c.iter()).map(|(a, b)| (a - b) * (a - b)).sum::<f64>() <= r * r
                })
            })
        })
        .map(|(id, p)| (squared_l2(q, &p.global_descriptors["g"].values), *id))
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    v.into_iter().take(k).map(|(_, id)| id).collect()
}

async fn check(c: &Client, rng: &mut StdRng, spots: &[(f64, f64)], all: &BTreeMap<u64, pb::Place>, stage: &str) {
    let posed: Vec<&pb::Pose> = all.values().filter_map(|p| p.pose.as_ref()).collect();
    let mut plans = std::collections::BTreeSet::new();
    for i in 0..12 {
        let center = match i % 3 {
            0 => {
                let (x, y) = spots[i % spots.len()];
                [x, y, 0.0]
            }
            1 => {
                let p = posed[rng.random_range(0..posed.len())];
                [p.x, p.y, p.z]
            }
            _ => [rng.random_range(0.0..200.0), rng.random_range(0.0..200.0), 0.0],
        };
        let q = random_vec(rng, DIM);
        // 0 m: only the spot itself; 5 and 20 m: a few per cent (spatial); 60 m: ~30 % and
        // 1 km: everything (the full scan).
        for radius in [0.0, 5.0, 20.0, 60.0, 1000.0] {
            for robot in [None, Some("r2")] {
                let filter = pb::Filter {
                    robots: robot.map(|r| vec![r.to_string()]).unwrap_or_default(),
                    near: Some(pb::Near {
                        center: Some(pb::Pose { x: center[0], y: center[1], z: center[2], ..Default::default() }),
                        radius_m: radius,
                    }),
                    ..Default::default()
                };
                let resp = c
                    .query(pb::QueryRequest {
                        map: MAP.into(),
                        global_descriptor: q.clone(),
                        k: 25,
                        filter: Some(filter),
                        ..Default::default()
                    })
                    .await
                    .unwrap();
                let got: Vec<u64> = resp.hits.iter().map(|h| h.place_id).collect();
                let want = oracle(all, &q, 25, Some((center, radius)), robot);
                assert_eq!(got, want, "{stage}: center {center:?} radius {radius} robot {robot:?} ({})", resp.plan);
                let kind = resp.plan.split(':').next().unwrap_or_default().to_string();
                if radius == 1000.0 {
                    assert_eq!(kind, "filtered scan", "{stage}: a radius holding the whole map: {}", resp.plan);
                }
                plans.insert(kind);
            }
        }
    }
    // Both plans answered (and equalled the oracle) at every stage.
    assert!(plans.contains("spatial") && plans.contains("filtered scan"), "{stage}: plans used {plans:?}");
    // Without `near`, places with no pose are found like any other.
    let unposed: Vec<u64> = all.iter().filter(|(_, p)| p.pose.is_none()).map(|(id, _)| *id).collect();
    let id = unposed[rng.random_range(0..unposed.len())];
    let q = all[&id].global_descriptors["g"].values.clone();
    let resp = c
        .query(pb::QueryRequest { map: MAP.into(), global_descriptor: q.clone(), k: 5, ..Default::default() })
        .await
        .unwrap();
    assert_eq!(resp.hits.iter().map(|h| h.place_id).collect::<Vec<_>>(), oracle(all, &q, 5, None, None), "{stage}");
    assert_eq!(resp.hits[0].place_id, id, "{stage}: a place without a pose is found without `near`");
    assert!(resp.plan.starts_with("scan: all"), "{stage}: {}", resp.plan);
}

#[tokio::test]
async fn near_queries_equal_the_brute_force_filtered_top_k_through_rebuilds_deletes_and_restarts() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let s = Server::start_in(&data, &[]).await;
    let c = s.client().await;
    c.create_map(
        MAP,
        pb::MapSchema {
            channels: vec![placedb_client::channel("g", DIM as u32, pb::Metric::L2)],
            ..Default::default()
        },
    )
    .await
    .unwrap();
    let mut rng = StdRng::seed_from_u64(2024);
    let spots: Vec<(f64, f64)> =
        (0..40).map(|_| (rng.random_range(0.0..200.0), rng.random_range(0.0..200.0))).collect();
    let mut all = BTreeMap::new();

    // 3 000 places: below the rebuild threshold (4 096 changes), all in the delta.
    add(&c, &mut rng, &spots, &mut all, 3000).await;
    check(&c, &mut rng, &spots, &all, "delta only").await;

    // 3 000 more crosses it: a rebuild is cut and built in the background while we query.
    add(&c, &mut rng, &spots, &mut all, 3000).await;
    check(&c, &mut rng, &spots, &all, "after the first rebuild threshold").await;

    // Deletes: a fifth of the places, some of them on shared spots.
    let doomed: Vec<u64> = all.keys().copied().filter(|id| id % 5 == 0).collect();
    c.delete_places(MAP, doomed.clone()).await.unwrap();
    doomed.iter().for_each(|id| drop(all.remove(id)));
    check(&c, &mut rng, &spots, &all, "after deletes").await;

    // Enough further adds for another rebuild.
    add(&c, &mut rng, &spots, &mut all, 5000).await;
    check(&c, &mut rng, &spots, &all, "after a second rebuild threshold").await;

    // A restart rebuilds the tree from storage.
    s.terminate().await;
    let s = Server::start_in(&data, &[]).await;
    let c = s.client().await;
    check(&c, &mut rng, &spots, &all, "after a restart").await;
}
