//! Local features in S3-compatible object storage (`--objects`), through the real server
//! against a real S3 server (moto on a free port, behind a proxy a test can cut): the
//! bulk lands in the bucket and not on the node's disk or in PostgreSQL; re-ranking
//! verifies revisits from the bucket with any cache size, on a node that starts on an
//! empty data directory; acknowledged batches survive `kill -9`; an outage leaves no
//! half-written batch, readiness reports it and writes heal; unreferenced segments
//! (a crash between put and commit, a deleted map) are collected after the grace; under
//! mixed load (writers, deletes, RANSAC through a churning cache, exports) nothing
//! freezes, and housekeeping afterwards keeps exactly the segments places still use;
//! a bucket that refuses writes is named; maps move between clusters through a bucket.
//!
//! Waits poll with a deadline (a bound on a hang, not a timing assertion).

use placedb_client::{pb, Client};
use placedb_tests::pg::{applied, Db};
use placedb_tests::revisit::{aliased_map, map_schema, place, random_local};
use placedb_tests::s3::S3;
use placedb_tests::{random_vec, Server};
use rand::{rngs::StdRng, Rng, SeedableRng};
use std::collections::HashSet;
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tonic::Code;

/// A server on `dir` with `args` plus `--objects` under `prefix` of the bucket.
async fn with_objects(s3: &S3, dir: &Path, prefix: &str, args: &[&str]) -> Server {
    let mut all: Vec<String> = s3.args(prefix);
    all.extend(args.iter().map(|a| a.to_string()));
    let all: Vec<&str> = all.iter().map(String::as_str).collect();
    Server::start_in_env(dir, &all, &S3::env()).await
}

fn ransac(q: &pb::QueryRequest) -> pb::QueryRequest {
    pb::QueryRequest { rerank: pb::Rerank::Ransac as i32, k: 5, ..q.clone() }
}

/// Bytes of a place's local features as f32s on the wire.
fn local_bytes(p: &pb::Place) -> u64 {
    [&p.vision, &p.lidar]
        .into_iter()
        .flatten()
        .map(|f| 4 * (f.keypoints.len() + f.descriptors.len() + f.scores.len() + f.superfeatures.len()) as u64)
        .sum()
}

/// `n` places of a random global and 40 vision + 30 LiDAR random local features.
fn small_batch(rng: &mut StdRng, n: usize) -> Vec<pb::Place> {
    (0..n).map(|_| place(random_vec(rng, 8), random_local(rng, 40, 30))).collect()
}

async fn metric(s: &Server, name: &str) -> f64 {
    let (code, text) = s.http("GET", "/metrics", None).await;
    assert_eq!(code, 200);
    let line = text
        .lines()
        .find(|l| l.split_whitespace().next() == Some(name))
        .unwrap_or_else(|| panic!("no {name} in /metrics"));
    line.split_whitespace().nth(1).unwrap().parse().unwrap()
}

async fn until(what: &str, mut ok: impl AsyncFnMut() -> bool) {
    let deadline = Instant::now() + Duration::from_secs(60);
    while !ok().await {
        assert!(Instant::now() < deadline, "{what}: not within 60 s");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn serving(s: &Server) -> bool {
    use tonic_health::pb::{health_check_response::ServingStatus, health_client::HealthClient, HealthCheckRequest};
    let mut health = HealthClient::new(s.channel().await);
    let r = health.check(HealthCheckRequest { service: "placedb.v1.PlaceDb".into() }).await.unwrap().into_inner();
    r.status == ServingStatus::Serving as i32
}

fn bucket_bytes(objects: &[(String, u64)]) -> u64 {
    objects.iter().filter(|(k, _)| k.ends_with(".seg")).map(|(_, n)| n).sum()
}

#[tokio::test]
async fn ransac_from_the_bucket_answers_as_from_redb_with_any_cache() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let plain = Server::start_in(&tmp.path().join("plain"), &[]).await;
    let big = with_objects(&s3, &tmp.path().join("big"), "big", &[]).await;
    // One byte: smaller than any candidate's features, so every query fetches them all.
    let tiny = with_objects(&s3, &tmp.path().join("tiny"), "tiny", &["--feature-cache-bytes", "1"]).await;
    let mut answers = Vec::new();
    for s in [&plain, &big, &tiny] {
        let c = s.client().await;
        let q = aliased_map(&c, &mut StdRng::seed_from_u64(35)).await;
        let global = c.query(q.clone()).await.unwrap();
        assert_eq!(global.hits[0].place_id, 2, "the look-alike wins globally");
        let mut r = Vec::new();
        for _ in 0..2 {
            let hits = c.query(ransac(&q)).await.unwrap().hits;
            assert_eq!(hits[0].place_id, 1, "RANSAC puts the revisit first: {hits:?}");
            assert!(hits[0].is_match && !hits[1].is_match, "{hits:?}");
            assert!(hits[0].inliers_vision >= 95 && hits[0].inliers_lidar >= 75, "{:?}", hits[0]);
            r.push(hits);
        }
        assert_eq!(r[0], r[1], "the second (cached) answer is the first");
        // Places are stamped on receipt: each server stamps its own.
        answers.push(r.remove(0).into_iter().map(|h| pb::Hit { stamp_ns: 0, ..h }).collect::<Vec<_>>());
    }
    assert_eq!(answers[0], answers[1], "objects with a cache answer as redb does");
    assert_eq!(answers[0], answers[2], "objects with a 1-byte cache answer as redb does");

    // Metrics: the warm node hits its cache; the 1-byte one misses every time and holds
    // nothing; both put and got bytes.
    assert!(metric(&big, "placedb_feature_cache_hits_total").await >= 5.0);
    assert!(metric(&big, "placedb_feature_cache_bytes").await > 0.0);
    assert_eq!(metric(&tiny, "placedb_feature_cache_hits_total").await, 0.0);
    assert!(metric(&tiny, "placedb_feature_cache_misses_total").await >= 10.0);
    assert!(metric(&tiny, "placedb_feature_cache_bytes").await <= 1.0);
    for s in [&big, &tiny] {
        assert!(metric(s, "placedb_objects_put_bytes_total").await > 0.0);
        assert!(metric(s, "placedb_objects_get_bytes_total").await > 0.0);
    }
    // get_place returns the features from the bucket, whole.
    let (cp, ct) = (plain.client().await, tiny.client().await);
    for id in [1, 2, 25] {
        let (t, p) = (ct.get_place("m", id).await.unwrap(), cp.get_place("m", id).await.unwrap());
        assert!(t.vision.is_some() && t.lidar.is_some());
        assert_eq!(pb::Place { stamp_ns: 0, ..t }, pb::Place { stamp_ns: 0, ..p }, "place {id}");
    }
}

/// Map "m" with 300 places of ~16 KB local features each, in batches of 30.
async fn fill(c: &Client, rng: &mut StdRng) -> (Vec<u64>, u64) {
    c.create_map("m", map_schema()).await.unwrap();
    fill_more(c, rng).await
}

#[tokio::test]
async fn local_feature_bytes_land_in_the_bucket_not_on_the_node() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let (plain_dir, obj_dir) = (tmp.path().join("plain"), tmp.path().join("obj"));
    let plain = Server::start_in(&plain_dir, &[]).await;
    let obj = with_objects(&s3, &obj_dir, "fleet/a", &[]).await;
    let (_, local) = fill(&plain.client().await, &mut StdRng::seed_from_u64(1)).await;
    fill(&obj.client().await, &mut StdRng::seed_from_u64(1)).await;
    plain.terminate().await;
    obj.terminate().await;
    let size = |d: &Path| std::fs::metadata(d.join("placedb.redb")).unwrap().len();
    let (with, without) = (size(&obj_dir), size(&plain_dir));
    eprintln!("local features {local} B; redb {without} B without objects, {with} B with");
    assert!(
        without.saturating_sub(with) as f64 >= 0.9 * local as f64,
        "≥ 90 % of {local} B of local features off the node's disk: redb {without} → {with} B"
    );
    let listed = s3.list("fleet/a/").await;
    assert!(listed.iter().all(|(k, _)| k.starts_with("fleet/a/maps/")), "{listed:?}");
    assert_eq!(listed.iter().filter(|(k, _)| k.ends_with(".seg")).count(), 10, "one segment per batch: {listed:?}");
    assert!(bucket_bytes(&listed) as f64 >= 0.9 * local as f64, "{} B in the bucket", bucket_bytes(&listed));
}

#[tokio::test]
async fn a_node_on_an_empty_data_directory_verifies_from_the_bucket_and_postgres_holds_no_features() {
    let Some(db) = Db::new() else { return };
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let a = with_objects(&s3, &tmp.path().join("a"), "pg", &["--store", &db.url]).await;
    let ca = a.client().await;
    let q = aliased_map(&ca, &mut StdRng::seed_from_u64(35)).await;
    let (_, local) = fill_more(&ca, &mut StdRng::seed_from_u64(2)).await;
    let last = ca.get_map("m").await.unwrap().last_seq;

    // B joins with nothing of its own: an empty data directory, the same database and bucket.
    let b = with_objects(&s3, &tmp.path().join("b-empty"), "pg", &["--store", &db.url]).await;
    let cb = b.client().await;
    applied(&cb, "m", last).await;
    let hits = cb.query(ransac(&q)).await.unwrap().hits;
    assert_eq!(hits[0].place_id, 1, "{hits:?}");
    assert!(hits[0].is_match && hits[0].inliers_vision >= 95 && hits[0].inliers_lidar >= 75, "{:?}", hits[0]);
    assert_eq!(hits, ca.query(ransac(&q)).await.unwrap().hits, "both nodes answer alike");
    assert!(metric(&b, "placedb_objects_get_bytes_total").await > 0.0, "B read the features from the bucket");
    assert_eq!(metric(&b, "placedb_objects_put_bytes_total").await, 0.0);

    // PostgreSQL holds the catalog, not the features.
    let url = db.url.clone();
    let pg_bytes: i64 = std::thread::spawn(move || {
        let mut c = postgres::Client::connect(&url, postgres::NoTls).unwrap();
        // Table data (TOAST included) without indexes: what the rows take.
        let rows = c
            .query(
                "SELECT tablename::text, pg_table_size(quote_ident(tablename)::regclass) \
                 FROM pg_tables WHERE schemaname = 'public'",
                &[],
            )
            .unwrap();
        let mut total = 0;
        for r in rows {
            let (t, n): (String, i64) = (r.get(0), r.get(1));
            eprintln!("{t}: {n} B");
            total += n;
        }
        total
    })
    .join()
    .unwrap();
    eprintln!("local features {local} B; PostgreSQL tables {pg_bytes} B");
    assert!(
        (pg_bytes as f64) < 0.1 * local as f64,
        "PostgreSQL holds {pg_bytes} B, more than 10 % of {local} B of local features"
    );
    assert!(bucket_bytes(&s3.list("pg/").await) as f64 >= 0.9 * local as f64);
}

/// 300 places of ~16 KB local features each into the existing map "m", in batches of 30;
/// their ids and local-feature bytes.
async fn fill_more(c: &Client, rng: &mut StdRng) -> (Vec<u64>, u64) {
    let (mut ids, mut bytes) = (Vec::new(), 0);
    for _ in 0..10 {
        let batch: Vec<pb::Place> = (0..30).map(|_| place(random_vec(rng, 8), random_local(rng, 150, 120))).collect();
        bytes += batch.iter().map(local_bytes).sum::<u64>();
        ids.extend(c.add_places("m", batch).await.unwrap().ids);
    }
    (ids, bytes)
}

#[tokio::test]
async fn acknowledged_batches_survive_kill_9() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    let s = with_objects(&s3, &dir, "k9", &[]).await;
    let c = s.client().await;
    c.create_map("m", map_schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(9);
    let mut acked = Vec::new();
    for _ in 0..8 {
        let batch: Vec<pb::Place> = small_batch(&mut rng, 5);
        let ids = c.add_places("m", batch.clone()).await.unwrap().ids;
        acked.extend(ids.into_iter().zip(batch));
    }
    let segments = s3.list("k9/").await;
    assert_eq!(segments.iter().filter(|(k, _)| k.ends_with(".seg")).count(), 8, "features in the bucket: {segments:?}");
    s.kill9().await;
    let s = with_objects(&s3, &dir, "k9", &[]).await;
    let c = s.client().await;
    assert_eq!(c.get_map("m").await.unwrap().place_count, acked.len() as u64);
    for (id, sent) in &acked {
        let got = c.get_place("m", *id).await.unwrap();
        assert_eq!(
            (got.vision.as_ref(), got.lidar.as_ref()),
            (sent.vision.as_ref(), sent.lidar.as_ref()),
            "place {id}"
        );
    }
}

#[tokio::test]
async fn an_outage_leaves_no_half_written_batch_is_reported_and_heals() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let s = with_objects(&s3, &tmp.path().join("data"), "out", &[]).await;
    let c = s.client().await;
    c.create_map("m", map_schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(5);
    let first = small_batch(&mut rng, 4);
    c.add_places("m", first.clone()).await.unwrap();
    assert!(serving(&s).await);
    // A revisit of a place whose features no query has fetched yet (none are cached).
    let q = pb::QueryRequest {
        map: "m".into(),
        global_descriptor: first[0].global_descriptors["g"].values.clone(),
        vision: first[0].vision.clone(),
        lidar: first[0].lidar.clone(),
        k: 2,
        ..Default::default()
    };

    // A writer that keeps writing across a cut and a restore (until it has seen a batch
    // refused and then three acknowledged): every batch it sends is either acknowledged
    // and whole, or refused and absent.
    let writer = {
        let (c, mut rng) = (c.clone(), StdRng::seed_from_u64(6));
        tokio::spawn(async move {
            let (mut out, mut healed) = (Vec::new(), 0);
            for i in 0..5000 {
                let b: Vec<pb::Place> = small_batch(&mut rng, 3);
                let r = c.add_places_keyed("m", b.clone(), &format!("w{i}")).await;
                let seen_refusal = out.iter().any(|(_, r): &(_, Result<_, _>)| r.is_err());
                healed += usize::from(seen_refusal && r.is_ok());
                out.push((b, r.map(|r| r.ids).map_err(|e| e.to_string())));
                if healed == 3 {
                    break;
                }
            }
            out
        })
    };
    s3.cut();
    until("health NOT_SERVING during the outage", async || !serving(&s).await).await;
    let before = c.get_map("m").await.unwrap().place_count;
    let during = small_batch(&mut rng, 3);
    let err = c.add_places_keyed("m", during.clone(), "during").await.unwrap_err();
    let placedb_client::Error::Status(st) = &err else { panic!("{err}") };
    assert_eq!(st.code(), Code::Unavailable, "{st:?}");
    assert!(st.message().contains("placedb-test"), "the message names the bucket: {}", st.message());
    assert_eq!(c.get_map("m").await.unwrap().place_count, before, "nothing of the refused batch was stored");
    // What the catalog answers keeps answering: a global query, the map's counts.
    assert_eq!(c.query(q.clone()).await.unwrap().hits[0].place_id, 1);
    // A re-ranked one needs the bucket: UNAVAILABLE naming it, not an internal error.
    let st = match c.query(ransac(&q)).await.unwrap_err() {
        placedb_client::Error::Status(st) => st,
        e => panic!("{e}"),
    };
    assert_eq!(st.code(), Code::Unavailable, "{st:?}");
    assert!(st.message().contains("placedb-test"), "{}", st.message());

    s3.restore();
    until("health SERVING once the bucket is back", async || serving(&s).await).await;
    let retried = c.add_places_keyed("m", during.clone(), "during").await.unwrap();
    assert_eq!(retried.ids.len(), 3, "the same batch under the same key succeeds once the bucket is back");
    let got = c.get_place("m", retried.ids[0]).await.unwrap();
    assert_eq!(got.vision, during[0].vision, "stored whole");
    // A retry of an answered batch replays the answer without putting its features again.
    let segments = s3.list("out/").await.len();
    let replayed = c.add_places_keyed("m", during.clone(), "during").await.unwrap();
    assert_eq!(replayed.ids, retried.ids);
    assert_eq!(s3.list("out/").await.len(), segments, "no second segment for a replayed batch");
    let hits = c.query(ransac(&q)).await.unwrap().hits;
    assert_eq!((hits[0].place_id, hits[0].is_match), (1, true), "{hits:?}");

    let results = writer.await.unwrap();
    let mut expected = 4 + 3;
    let mut refused = 0;
    for (sent, r) in &results {
        match r {
            Ok(ids) => {
                expected += ids.len() as u64;
                for (id, p) in ids.iter().zip(sent) {
                    let got = c.get_place("m", *id).await.unwrap();
                    assert_eq!((got.vision.as_ref(), got.lidar.as_ref()), (p.vision.as_ref(), p.lidar.as_ref()));
                }
            }
            Err(e) => {
                refused += 1;
                assert!(e.contains("placedb-test") || e.contains("navailable"), "{e}");
            }
        }
    }
    eprintln!("writer: {} batches acknowledged, {refused} refused during the cut", results.len() - refused);
    assert!(refused > 0 && results.last().unwrap().1.is_ok(), "the writer saw the outage and the heal");
    assert_eq!(c.get_map("m").await.unwrap().place_count, expected, "acknowledged batches whole, refused ones absent");
}

#[tokio::test]
async fn unreferenced_segments_are_collected_and_referenced_ones_stay() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    // A grace of 0: this node is the bucket's only writer, nothing else may commit.
    let grace = ["--objects-grace-s", "0"];
    let s = with_objects(&s3, &dir, "gc", &grace).await;
    let c = s.client().await;
    let q = aliased_map(&c, &mut StdRng::seed_from_u64(35)).await;
    let uid = c.get_map("m").await.unwrap().uid;
    c.create_map("gone", map_schema()).await.unwrap();
    let gone_uid = c.get_map("gone").await.unwrap().uid;
    let mut rng = StdRng::seed_from_u64(3);
    for _ in 0..2 {
        let b = small_batch(&mut rng, 3);
        c.add_places("gone", b).await.unwrap();
    }
    let kept: Vec<String> = s3.list(&format!("gc/maps/{uid:016x}/")).await.into_iter().map(|(k, _)| k).collect();
    assert_eq!(kept.len(), 1, "{kept:?}");
    assert_eq!(s3.list(&format!("gc/maps/{gone_uid:016x}/")).await.len(), 2);
    c.delete_map("gone").await.unwrap();
    // What a crash between put and commit leaves behind, and an object not ours.
    let orphan = format!("gc/maps/{uid:016x}/{:032x}.seg", 0xdead_beefu128);
    s3.put(&orphan, b"never committed").await;
    let foreign = format!("gc/maps/{uid:016x}/notes.txt");
    s3.put(&foreign, b"left alone").await;
    s.terminate().await;

    // Housekeeping runs at start.
    let s = with_objects(&s3, &dir, "gc", &grace).await;
    until("the orphan and the deleted map's segments collected", async || {
        let all: Vec<String> = s3.list("gc/maps/").await.into_iter().map(|(k, _)| k).collect();
        !all.contains(&orphan) && !all.iter().any(|k| k.contains(&format!("{gone_uid:016x}/")) && k.ends_with(".seg"))
    })
    .await;
    let left: Vec<String> = s3.list(&format!("gc/maps/{uid:016x}/")).await.into_iter().map(|(k, _)| k).collect();
    assert!(kept.iter().all(|k| left.contains(k)), "referenced segments stay: {left:?}");
    assert!(left.contains(&foreign), "objects that are not segments are left alone: {left:?}");
    let hits = s.client().await.query(ransac(&q)).await.unwrap().hits;
    assert_eq!(hits[0].place_id, 1);
    assert!(hits[0].is_match, "{:?}", hits[0]);
}

/// `placedb-cli map …` against `s`, with the bucket's endpoint and credentials (run
/// without blocking: the proxy before the bucket lives on this test's runtime).
async fn cli(s3: &S3, s: &Server, args: &[&str]) -> std::process::Output {
    tokio::process::Command::new(placedb_tests::cli_binary())
        .args(["--server", &s.grpc, "map"])
        .args(args)
        .args(["--endpoint", &format!("http://{}", s3.direct)])
        .envs(S3::env())
        .output()
        .await
        .expect("run placedb-cli")
}

#[tokio::test]
async fn a_map_moves_between_clusters_through_the_bucket() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    // From a node with features in the bucket to a plain one: the snapshot carries them whole.
    let a = with_objects(&s3, &tmp.path().join("a"), "a", &[]).await;
    let ca = a.client().await;
    let q = aliased_map(&ca, &mut StdRng::seed_from_u64(35)).await;
    let target = format!("s3://{}/snapshots/m.snap", s3.bucket);
    let out = cli(&s3, &a, &["export", "m", &target]).await;
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let listed = s3.list("snapshots/").await;
    assert_eq!(listed.len(), 1, "{listed:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains(&format!("({} bytes)", listed[0].1)));

    let b = Server::start_in(&tmp.path().join("b"), &[]).await;
    let out = cli(&s3, &b, &["import", "copy", &target]).await;
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cb = b.client().await;
    assert_eq!(cb.get_map("copy").await.unwrap().place_count, 25);
    let hits = cb.query(pb::QueryRequest { map: "copy".into(), ..ransac(&q) }).await.unwrap().hits;
    assert_eq!(hits[0].place_id, 1);
    assert!(hits[0].is_match, "{:?}", hits[0]);

    // A failed export leaves no object; a missing one is an error naming it.
    let out = cli(&s3, &a, &["export", "no-such-map", &format!("s3://{}/snapshots/none.snap", s3.bucket)]).await;
    assert!(!out.status.success());
    assert_eq!(s3.list("snapshots/").await.len(), 1, "nothing written by the failed export");
    let out = cli(&s3, &b, &["import", "x", &format!("s3://{}/snapshots/absent.snap", s3.bucket)]).await;
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("snapshots/absent.snap"), "{err}");
    assert!(cb.get_map("x").await.is_err(), "nothing created");
}

#[tokio::test]
async fn a_bucket_that_refuses_writes_is_named_and_nothing_is_stored() {
    let s3 = S3::start_refusing().await;
    let tmp = tempfile::tempdir().unwrap();
    let s = with_objects(&s3, &tmp.path().join("data"), "refused", &[]).await;
    let c = s.client().await;
    c.create_map("m", map_schema()).await.unwrap();
    let mut rng = StdRng::seed_from_u64(7);
    let batch: Vec<pb::Place> = small_batch(&mut rng, 3);
    let err = c.add_places("m", batch).await.unwrap_err();
    let placedb_client::Error::Status(st) = &err else { panic!("{err}") };
    assert_eq!(st.code(), Code::ResourceExhausted, "{st:?}");
    assert!(st.message().contains("s3://placedb-test/refused"), "the message names the bucket: {}", st.message());
    assert_eq!(c.get_map("m").await.unwrap().place_count, 0, "nothing stored");
    until("health NOT_SERVING while the bucket refuses", async || !serving(&s).await).await;
}

/// A call this slow is stuck (every call here answers in well under a second).
const STUCK: Duration = Duration::from_secs(30);

async fn bounded<T>(what: &str, call: impl std::future::Future<Output = T>) -> T {
    tokio::time::timeout(STUCK, call).await.unwrap_or_else(|_| panic!("{what} did not answer within {STUCK:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn mixed_load_with_a_churning_cache_then_housekeeping_keeps_exactly_what_is_referenced() {
    let s3 = S3::start().await;
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("data");
    // About two small places' features: every query evicts what the last one fetched.
    let args = ["--feature-cache-bytes", "40000", "--objects-grace-s", "0"];
    let s = with_objects(&s3, &dir, "mix", &args).await;
    let c = s.client().await;
    let q = aliased_map(&c, &mut StdRng::seed_from_u64(35)).await;

    // Writers (features put per batch), a deleter of writers' places, RANSAC queriers,
    // snapshot exports and metrics scrapes, all at once.
    // (id, place as sent, its batch)
    let acked = Arc::new(std::sync::Mutex::new(Vec::<(u64, pb::Place, u64)>::new()));
    let mut tasks = tokio::task::JoinSet::new();
    for w in 0..2u64 {
        let (c, acked) = (c.clone(), acked.clone());
        tasks.spawn(async move {
            let mut rng = StdRng::seed_from_u64(100 + w);
            for i in 0..25 {
                let b = small_batch(&mut rng, 4);
                let ids = bounded("add_places", c.add_places("m", b.clone())).await.unwrap().ids;
                acked.lock().unwrap().extend(ids.into_iter().zip(b).map(|(id, p)| (id, p, w * 1000 + i)));
            }
        });
    }
    let deleted = Arc::new(std::sync::Mutex::new(HashSet::<u64>::new()));
    {
        let (c, acked, deleted) = (c.clone(), acked.clone(), deleted.clone());
        tasks.spawn(async move {
            let mut rng = StdRng::seed_from_u64(7);
            let deadline = Instant::now() + STUCK;
            let mut i = 0;
            while i < 40 {
                assert!(Instant::now() < deadline, "the writers stored too little to delete from");
                let ids: Vec<u64> = {
                    let a = acked.lock().unwrap();
                    let picked: HashSet<u64> = match a.get(rng.random_range(0..a.len().max(1))) {
                        // Every fourth time a whole batch (its segment becomes an orphan)…
                        Some(one) if i % 4 == 0 => a.iter().filter(|x| x.2 == one.2).map(|x| x.0).collect(),
                        // …else three places here and there (their segments stay).
                        _ => (0..3).filter_map(|_| a.get(rng.random_range(0..a.len().max(1))).map(|x| x.0)).collect(),
                    };
                    picked.into_iter().collect()
                };
                if ids.is_empty() {
                    // Nothing acknowledged yet: wait for the writers (pacing, not a timing).
                    tokio::time::sleep(Duration::from_millis(5)).await;
                    continue;
                }
                bounded("delete_places", c.delete_places("m", ids.clone())).await.unwrap();
                deleted.lock().unwrap().extend(ids);
                i += 1;
                tokio::task::yield_now().await;
            }
        });
    }
    for _ in 0..2 {
        let (c, q) = (c.clone(), q.clone());
        tasks.spawn(async move {
            for _ in 0..30 {
                let hits = bounded("RANSAC query", c.query(ransac(&q))).await.unwrap().hits;
                assert_eq!(hits[0].place_id, 1, "{hits:?}");
                assert!(hits[0].is_match, "{:?}", hits[0]);
            }
        });
    }
    {
        let c = c.clone();
        tasks.spawn(async move {
            for _ in 0..3 {
                let mut out = Vec::new();
                let n = bounded("export", c.export_map_to("m", &mut out, |_| {})).await.unwrap();
                assert_eq!(n as usize, out.len());
            }
        });
    }
    while let Some(r) = tasks.join_next().await {
        r.unwrap();
    }
    assert!(metric(&s, "placedb_feature_cache_bytes").await <= 40_000.0);
    s.terminate().await;

    // Housekeeping at start-up: a segment goes exactly when no place of its batch is left.
    let s = with_objects(&s3, &dir, "mix", &args).await;
    let c = s.client().await;
    let uid = c.get_map("m").await.unwrap().uid;
    let (acked, deleted) = (acked.lock().unwrap().clone(), deleted.lock().unwrap().clone());
    let live: Vec<&(u64, pb::Place, u64)> = acked.iter().filter(|(id, ..)| !deleted.contains(id)).collect();
    let mut batches = HashSet::new();
    for (id, sent, batch) in &live {
        let got = c.get_place("m", *id).await.unwrap();
        assert_eq!(
            (got.vision.as_ref(), got.lidar.as_ref()),
            (sent.vision.as_ref(), sent.lidar.as_ref()),
            "place {id}"
        );
        batches.insert(*batch);
    }
    // One segment per writer batch with a place left, plus the aliased map's one batch.
    let expected = batches.len() + 1;
    assert!(batches.len() < 50, "some batches lost every place to the deleter");
    until("housekeeping leaves one segment per batch with a place left", async || {
        s3.list(&format!("mix/maps/{uid:016x}/")).await.len() == expected
    })
    .await;
    assert_eq!(c.get_map("m").await.unwrap().place_count, 25 + live.len() as u64);
    let hits = c.query(ransac(&q)).await.unwrap().hits;
    assert_eq!(hits[0].place_id, 1);
}
