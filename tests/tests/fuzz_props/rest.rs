//! `main.rs`'s REST half: arbitrary and mutated JSON bodies against the real
//! server on loopback, for every route that takes a body.

use super::strategies::*;
use super::*;

/// Field names of the JSON mapping (both spellings), enum names, numbers as strings.
const WORDS: &[&str] = &[
    "name",
    "schema",
    "channels",
    "dim",
    "metric",
    "vision",
    "lidar",
    "descriptor_dim",
    "keypointDim",
    "keypoint_dim",
    "superfeature_dim",
    "superfeature_count",
    "defaults",
    "threshold",
    "scoring",
    "map",
    "channel",
    "global_descriptor",
    "globalDescriptor",
    "keypoints",
    "descriptors",
    "scores",
    "superfeatures",
    "k",
    "candidates",
    "rerank",
    "modality",
    "filter",
    "robots",
    "exclude_robots",
    "sessions",
    "stamp_min_ns",
    "exclude_recent",
    "robot_id",
    "window_ns",
    "near",
    "center",
    "radius_m",
    "ratio_test",
    "seed",
    "stamp_ns",
    "min_matches_vision",
    "inlier_threshold_lidar",
    "superfeature_ratio",
    "METRIC_COSINE",
    "METRIC_L2",
    "RERANK_RANSAC",
    "RERANK_SUPERFEATURES",
    "MODALITY_LIDAR",
    "SCORING_FUSED",
    "SCORING_NORMALIZED",
    "g",
    "18446744073709551615",
    "-1",
    "1e400",
    "NaN",
    "Infinity",
];

fn json_value() -> impl Strategy<Value = Value> {
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::Bool),
        any::<i64>().prop_map(|n| json!(n)),
        any::<u64>().prop_map(|n| json!(n)),
        prop::sample::select(vec![0.5f64, -0.0, 1e300, -1e-300, 4.0, 4096.0, 4097.0]).prop_map(|f| json!(f)),
        prop::sample::select(WORDS).prop_map(|s| json!(s)),
        "\\PC{0,8}".prop_map(Value::String),
    ];
    leaf.prop_recursive(3, 32, 6, |inner| {
        let key = prop_oneof![3 => prop::sample::select(WORDS).prop_map(String::from), 1 => "[a-z_]{0,6}"];
        prop_oneof![
            prop::collection::vec(inner.clone(), 0..6).prop_map(Value::Array),
            prop::collection::vec((key, inner), 0..6).prop_map(|kv| Value::Object(kv.into_iter().collect())),
        ]
    })
}

/// `base` with the value at one path (up to three levels down) replaced by `v`.
fn replaced(mut base: Value, path: Vec<prop::sample::Index>, v: Value) -> Value {
    fn put(at: &mut Value, path: &[prop::sample::Index], v: Value) {
        let Some((i, rest)) = path.split_first() else { return *at = v };
        match at {
            Value::Object(o) if !o.is_empty() => {
                let k = o.keys().nth(i.index(o.len())).cloned().unwrap();
                put(o.get_mut(&k).unwrap(), rest, v)
            }
            Value::Array(a) if !a.is_empty() => {
                let n = a.len();
                put(&mut a[i.index(n)], rest, v)
            }
            _ => *at = v,
        }
    }
    put(&mut base, &path, v);
    base
}

/// Bodies for a route whose valid body is `base`: arbitrary JSON, `base` with a part
/// replaced, and `base`'s text with bytes changed.
fn bodies(base: Value) -> impl Strategy<Value = Vec<u8>> {
    let text = serde_json::to_vec(&base).unwrap();
    prop_oneof![
        2 => json_value().prop_map(|v| serde_json::to_vec(&v).unwrap()),
        3 => (prop::collection::vec(any::<prop::sample::Index>(), 1..4), json_value())
            .prop_map(move |(path, v)| serde_json::to_vec(&replaced(base.clone(), path, v)).unwrap()),
        2 => mutated(text),
    ]
}

fn valid_query() -> pb::QueryRequest {
    let mut rng = StdRng::seed_from_u64(8);
    let p = random_place(&mut rng, DIM as usize, "r2", 3);
    pb::QueryRequest {
        global_descriptor: p.global_descriptors["g"].values.clone(),
        vision: p.vision,
        lidar: p.lidar,
        k: 2,
        candidates: 3,
        rerank: pb::Rerank::Ransac as i32,
        filter: Some(pb::Filter { robots: vec!["r1".into()], ..Default::default() }),
        ..Default::default()
    }
}

/// What the server answers for `body` on `path`, checked: never a 5xx, and a 400 for
/// a body that is no JSON. Returns the status.
fn post(rt: &tokio::runtime::Runtime, s: &Server, path: &str, body: &[u8]) -> Result<u16, TestCaseError> {
    let (status, text) = rt.block_on(http_request(&s.http, "POST", path, Some(body), None));
    prop_assert!(status < 500, "POST {path} {:?}: {status} {text}", String::from_utf8_lossy(body));
    if serde_json::from_slice::<Value>(body).is_err() && !path.ends_with("/snapshot") {
        prop_assert_eq!(status, 400, "a body that is no JSON: {}", text);
    }
    Ok(status)
}

#[test]
fn arbitrary_json_bodies_never_get_a_5xx_from_the_real_server() {
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let s = rt.block_on(Server::start());
    rt.block_on(async {
        let c = s.client().await;
        c.create_map("m", wire_schema()).await.unwrap();
        c.add_places("m", seed_places()).await.unwrap();
    });
    let (limits, schema) = (Limits::default(), model_schema());
    // (route, status) pairs seen, to show both answers were reached.
    let statuses = std::cell::RefCell::new(std::collections::BTreeSet::new());

    let create = serde_json::to_value(pb::CreateMapRequest { name: "n".into(), schema: Some(wire_schema()) }).unwrap();
    let mut runner = TestRunner::new(config(300));
    runner
        .run(&bodies(create), |body| {
            let status = post(&rt, &s, "/v1/maps", &body)?;
            statuses.borrow_mut().insert(("/v1/maps", status));
            if let Ok(req) = serde_json::from_slice::<pb::CreateMapRequest>(&body) {
                let pure = convert::schema(req.schema.clone())
                    .and_then(|mut sc| validate_map_name(&req.name, &limits).and_then(|()| sc.validate(&limits)));
                if let Err(why) = pure {
                    prop_assert_eq!(status, 400, "validation refused: {}", why);
                } else {
                    prop_assert!(matches!(status, 201 | 409), "an accepted CreateMap: {status}");
                }
            }
            Ok(())
        })
        .unwrap();

    let query = serde_json::to_value(valid_query()).unwrap();
    let mut runner = TestRunner::new(config(300));
    runner
        .run(&bodies(query), |body| {
            let status = post(&rt, &s, "/v1/maps/m/query", &body)?;
            statuses.borrow_mut().insert(("query", status));
            if let Ok(req) = serde_json::from_slice::<pb::QueryRequest>(&body) {
                if !req.map.is_empty() && req.map != "m" {
                    prop_assert_eq!(status, 400);
                    return Ok(());
                }
                match convert::query(req).and_then(|q| q.resolve(&schema, &limits)) {
                    Err(why) => prop_assert_eq!(status, 400, "validation refused: {}", why),
                    Ok(q) if q.rerank == m::Rerank::None => prop_assert_eq!(status, 200),
                    Ok(_) => prop_assert!(matches!(status, 200 | 400), "{status}"),
                }
            }
            Ok(())
        })
        .unwrap();

    let mut runner = TestRunner::new(config(120));
    runner
        .run(&bodies(json!({ "robot_id": "r9" })), |body| {
            let status = post(&rt, &s, "/v1/maps/m/robots", &body)?;
            statuses.borrow_mut().insert(("robots", status));
            Ok(())
        })
        .unwrap();

    // Snapshot uploads: a real export with bytes changed, each under a fresh name.
    let export = rt.block_on(async {
        let mut file = Vec::new();
        s.client().await.export_map_to("m", &mut file, |_| {}).await.unwrap();
        file
    });
    let n = std::cell::Cell::new(0);
    let mut runner = TestRunner::new(config(80));
    runner
        .run(&mutated(export), |file| {
            n.set(n.get() + 1);
            let status = post(&rt, &s, &format!("/v1/maps/imp{}/snapshot", n.get()), &file)?;
            prop_assert!(matches!(status, 201 | 400), "snapshot upload: {status}");
            Ok(())
        })
        .unwrap();

    // The server still answers, and map m is as it was.
    let (status, _) = rt.block_on(s.http("GET", "/healthz", None));
    assert_eq!(status, 200);
    let (status, info) = rt.block_on(s.http_json("GET", "/v1/maps/m", None));
    assert_eq!(status, 200, "{info}");
    assert_eq!(info["place_count"], json!(SEEDED.len().to_string()), "{info}");
    let statuses = statuses.into_inner();
    for (route, status) in [("/v1/maps", 201), ("/v1/maps", 400), ("query", 200), ("query", 400), ("robots", 201)] {
        assert!(statuses.contains(&(route, status)), "no {status} from {route} in {statuses:?}");
    }
}
