//! An HNSW channel through the real server: the schema keeps its filled-in parameters, the
//! planner answers from the graph once it is linked (and says so), `exact` and narrow
//! filters go to the exact scan and equal it, a broad filter returns only eligible places,
//! deleted places never come back, and after a restart the graph is linked again in the
//! background while queries keep being answered.

use placedb_client::{pb, Client};
use placedb_tests::Server;
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::HashSet;
use std::time::{Duration, Instant};
use tonic::Code;

const DIM: usize = 32;
const MAP: &str = "fleet";
const ROBOTS: [&str; 5] = ["scout", "r1", "r2", "r3", "r4"];

fn normalised(mut v: Vec<f32>) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter_mut().for_each(|x| *x /= n);
    v
}

/// Descriptors around 150 centres, as an encoder's cluster by place.
struct Clusters(Vec<Vec<f32>>);
impl Clusters {
    fn new(rng: &mut StdRng) -> Self {
        Clusters((0..150).map(|_| normalised((0..DIM).map(|_| rng.random_range(-1.0..1.0)).collect())).collect())
    }
    fn draw(&self, rng: &mut StdRng) -> Vec<f32> {
        let c = &self.0[rng.random_range(0..self.0.len())];
        normalised(c.iter().map(|x| x + rng.random_range(-0.12..0.12)).collect())
    }
}

fn hnsw_schema(index: pb::Index) -> pb::MapSchema {
    let mut ch = placedb_client::channel("g", DIM as u32, pb::Metric::Cosine);
    ch.index = Some(index);
    pb::MapSchema { channels: vec![ch], ..Default::default() }
}

/// 1 % of the places are the scout's, the rest spread over four robots.
fn robot_of(i: usize) -> &'static str {
    if i.is_multiple_of(100) {
        ROBOTS[0]
    } else {
        ROBOTS[1 + i % 4]
    }
}

fn robots(r: &[&str]) -> Option<pb::Filter> {
    Some(pb::Filter { robots: r.iter().map(|r| r.to_string()).collect(), ..Default::default() })
}

fn sessions(r: &[&str]) -> Option<pb::Filter> {
    Some(pb::Filter { sessions: r.iter().map(|r| r.to_string()).collect(), ..Default::default() })
}

async fn query(c: &Client, v: &[f32], exact: bool, filter: Option<pb::Filter>) -> pb::QueryResponse {
    c.query(pb::QueryRequest {
        map: MAP.into(),
        global_descriptor: v.to_vec(),
        k: 25,
        exact,
        filter,
        ..Default::default()
    })
    .await
    .unwrap()
}

/// Polls until the plan says the graph links every row (the background job caught up).
async fn wait_linked(c: &Client, v: &[f32]) {
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        let plan = query(c, v, false, None).await.plan;
        if plan.starts_with("ann:") && plan.contains("+ 0 unlinked") {
            return;
        }
        assert!(Instant::now() < deadline, "the graph never caught up: {plan}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn ids(r: &pb::QueryResponse) -> Vec<u64> {
    r.hits.iter().map(|h| h.place_id).collect()
}

/// Recall@25 of the default (graph) answers against `exact: true`, and the checks every
/// stage shares: the right plans, only eligible robots, nothing deleted.
async fn check(c: &Client, queries: &[Vec<f32>], gone: &HashSet<u64>, stage: &str) -> f64 {
    let (mut hit, mut total) = (0usize, 0usize);
    for q in queries {
        let exact = query(c, q, true, None).await;
        assert!(exact.plan.starts_with("scan:") && exact.plan.contains("exact requested"), "{stage}: {}", exact.plan);
        let ann = query(c, q, false, None).await;
        assert!(ann.plan.starts_with("ann:"), "{stage}: {}", ann.plan);
        let want: HashSet<u64> = ids(&exact).into_iter().collect();
        hit += ids(&ann).iter().filter(|id| want.contains(id)).count();
        total += want.len();
        for r in [&exact, &ann] {
            assert!(r.hits.iter().all(|h| !gone.contains(&h.place_id)), "{stage}: a deleted place came back");
            assert!(r.hits.windows(2).all(|w| w[0].global_distance <= w[1].global_distance), "{stage}: order");
        }
        // 1 % of the map by robot: only that robot's places are scored (exact).
        let narrow = query(c, q, false, robots(&["scout"])).await;
        assert!(narrow.plan.starts_with("robots:"), "{}", narrow.plan);
        assert_eq!(ids(&narrow), ids(&query(c, q, true, robots(&["scout"])).await), "{stage}: the 1 % robot filter");
        assert!(narrow.hits.iter().all(|h| h.robot_id == "scout"));
        // A robot named twice is the same filter: no place comes back twice.
        let twice = query(c, q, false, robots(&["scout", "scout"])).await;
        assert_eq!(ids(&twice), ids(&narrow), "{stage}: a robot named twice");
        // 1 % by session: the sample says too few pass for the graph, so the exact
        // filtered scan answers, and equals `exact`.
        let narrow = query(c, q, false, sessions(&["s-scout"])).await;
        assert!(
            narrow.plan.starts_with("filtered scan:") && narrow.plan.contains("pass the filter"),
            "{}",
            narrow.plan
        );
        assert_eq!(
            ids(&narrow),
            ids(&query(c, q, true, sessions(&["s-scout"])).await),
            "{stage}: the 1 % session filter"
        );
        // Half the map: answered by the graph, and only by eligible places.
        let broad = query(c, q, false, robots(&["r1", "r2"])).await;
        assert!(broad.plan.starts_with("ann:") && broad.plan.contains("pass the filter"), "{}", broad.plan);
        assert_eq!(broad.hits.len(), 25);
        assert!(broad.hits.iter().all(|h| h.robot_id == "r1" || h.robot_id == "r2"), "{stage}: an ineligible hit");
    }
    hit as f64 / total as f64
}

#[tokio::test]
async fn an_hnsw_channel_answers_from_its_graph_and_keeps_filters_deletes_and_restarts_right() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let s = Server::start_in(&data, &[]).await;
    let c = s.client().await;
    let info = c
        .create_map(MAP, hnsw_schema(pb::Index { kind: pb::IndexKind::IndexHnsw as i32, ..Default::default() }))
        .await
        .unwrap();
    let ix = info.schema.unwrap().channels[0].index.unwrap();
    assert_eq!((ix.m, ix.ef_construction, ix.ef_search), (16, 100, 128), "HNSW defaults are filled in and shown");

    let mut rng = StdRng::seed_from_u64(77);
    let clusters = Clusters::new(&mut rng);
    let mut all = Vec::new();
    for b in 0..24 {
        let batch: Vec<pb::Place> = (0..500)
            .map(|j| pb::Place {
                robot_id: robot_of(b * 500 + j).into(),
                session_id: format!("s-{}", robot_of(b * 500 + j)),
                // Poses, so spatial rebuilds (whose install takes the write lock) run
                // while the graph is linked: the two once deadlocked on the query pool.
                pose: Some(pb::Pose {
                    x: rng.random_range(0.0..500.0),
                    y: rng.random_range(0.0..500.0),
                    qw: 1.0,
                    ..Default::default()
                }),
                global_descriptors: [("g".to_string(), pb::Vector { values: clusters.draw(&mut rng) })].into(),
                ..Default::default()
            })
            .collect();
        all.extend(c.add_places(MAP, batch).await.unwrap().ids);
    }
    let queries: Vec<Vec<f32>> = (0..20).map(|_| clusters.draw(&mut rng)).collect();
    wait_linked(&c, &queries[0]).await;
    let r = check(&c, &queries, &HashSet::new(), "linked").await;
    assert!(r >= 0.95, "recall@25 {r}");

    // Bad parameters name their field.
    for (ef, needle) in [(Some(0), "ef_search"), (Some(5000), "ef_search")] {
        let e = c
            .query(pb::QueryRequest {
                map: MAP.into(),
                global_descriptor: queries[0].clone(),
                ef_search: ef,
                ..Default::default()
            })
            .await
            .unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{e}");
        assert!(e.to_string().contains(needle), "{e}");
    }
    // A query's own ef_search replaces the channel's (the plan names the width used).
    let wide = c
        .query(pb::QueryRequest {
            map: MAP.into(),
            global_descriptor: queries[1].clone(),
            k: 25,
            ef_search: Some(1000),
            ..Default::default()
        })
        .await
        .unwrap();
    assert!(wide.plan.contains("ef_search 1000"), "{}", wide.plan);

    // Delete every place among the top hits of the queries, and a fifth of the rest.
    let mut gone: HashSet<u64> = HashSet::new();
    for q in &queries {
        gone.extend(ids(&query(&c, q, true, None).await).into_iter().take(10));
    }
    gone.extend(all.iter().copied().filter(|id| id.is_multiple_of(5)));
    c.delete_places(MAP, gone.iter().copied().collect()).await.unwrap();
    let r = check(&c, &queries, &gone, "after deletes").await;
    assert!(r >= 0.95, "recall@25 after deletes {r}");

    // A restart links the graph again from storage; queries are answered all along.
    s.terminate().await;
    let s = Server::start_in(&data, &[]).await;
    let c = s.client().await;
    let first = query(&c, &queries[0], false, None).await;
    assert_eq!(first.hits.len(), 25, "answered while the graph is linked: {}", first.plan);
    wait_linked(&c, &queries[0]).await;
    let r = check(&c, &queries, &gone, "after a restart").await;
    assert!(r >= 0.95, "recall@25 after a restart {r}");
    let (_, metrics) = s.http("GET", "/metrics", None).await;
    let ann_line = metrics.lines().find(|l| l.starts_with("placedb_query_plan_ann ")).expect("an ann plan counter");
    assert!(ann_line.split(' ').nth(1).unwrap().parse::<f64>().unwrap() > 0.0, "{ann_line}");
}

#[tokio::test]
async fn index_declarations_out_of_range_are_refused_with_the_field() {
    let s = Server::start().await;
    let c = s.client().await;
    let hnsw = pb::IndexKind::IndexHnsw as i32;
    let cases = [
        (pb::Index { m: 8, ..Default::default() }, "schema.channels[0].index.m"),
        (pb::Index { kind: hnsw, m: 65, ..Default::default() }, "schema.channels[0].index.m"),
        (pb::Index { kind: hnsw, ef_search: 5000, ..Default::default() }, "schema.channels[0].index.ef_search"),
        (pb::Index { kind: 7, ..Default::default() }, "schema.channels[0].index.kind"),
    ];
    for (ix, field) in cases {
        let e = c.create_map("bad", hnsw_schema(ix)).await.unwrap_err();
        assert_eq!(e.code(), Some(Code::InvalidArgument), "{e}");
        assert!(e.to_string().contains(field), "expected {field} in {e}");
    }
    assert!(c.list_maps().await.unwrap().is_empty(), "nothing was created");
}
