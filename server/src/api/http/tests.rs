//! The route table against the router, and the body rules of `http.rs`.

use super::extract::*;
use super::*;
use axum::body::Bytes;
use axum::http::StatusCode;
use std::collections::BTreeSet;

#[test]
fn the_table_names_each_route_once_with_its_path_parameters() {
    let mut seen = BTreeSet::new();
    let mut ids = BTreeSet::new();
    for r in routes() {
        let op = &r.op;
        assert!(seen.insert((op.method.to_string(), op.path)), "{} {} twice", op.method, op.path);
        assert!(ids.insert(op.id), "operationId {} twice", op.id);
        let in_path: BTreeSet<&str> =
            op.path.split('/').filter_map(|s| s.strip_prefix('{')?.strip_suffix('}')).collect();
        let documented: BTreeSet<&str> = op.params.iter().filter(|p| p.location == In::Path).map(|p| p.name).collect();
        assert_eq!(in_path, documented, "{} {}", op.method, op.path);
        assert!(!op.summary.is_empty() && !op.ok.1.is_empty(), "{} {} is undocumented", op.method, op.path);
    }
}

fn shared() -> Shared {
    let store = std::sync::Arc::new(crate::store::MemStore::new());
    let engine = crate::engine::Engine::open(store, crate::engine::EngineConfig::default()).unwrap();
    Shared {
        engine: std::sync::Arc::new(engine),
        metrics: Default::default(),
        admin_hash: None,
        shutdown: tokio::sync::watch::channel(false).1,
        watch_streams: std::sync::Arc::new(tokio::sync::Semaphore::new(1)),
        max_watch_streams: 1,
        gate: super::super::admission::Gate::new(8, std::time::Duration::from_millis(10)),
        localize_streams: std::sync::Arc::new(tokio::sync::Semaphore::new(1)),
        export_streams: std::sync::Arc::new(tokio::sync::Semaphore::new(1)),
    }
}

/// The router serves exactly the table: each route answers its method (not the
/// fallback), every other method on its path is 405, and other paths are the fallback.
#[tokio::test]
async fn the_router_serves_the_table_and_nothing_else() {
    use tower::ServiceExt;
    let app = router(shared(), 1 << 20);
    let ask = |method: Method, path: String| {
        let app = app.clone();
        async move {
            let req = axum::http::Request::builder().method(method).uri(path).body(axum::body::Body::empty());
            let resp = app.oneshot(req.unwrap()).await.unwrap();
            let status = resp.status();
            let body = axum::body::to_bytes(resp.into_body(), 1 << 20).await.unwrap();
            (status, String::from_utf8_lossy(&body).into_owned())
        }
    };
    let table = routes();
    let concrete = |p: &str| p.replace("{map}", "m").replace("{id}", "1").replace("{robot}", "r");
    for r in &table {
        let (status, body) = ask(r.op.method.clone(), concrete(r.op.path)).await;
        assert!(
            status != StatusCode::METHOD_NOT_ALLOWED && !body.contains("no such route"),
            "{} {}: {status} {body}",
            r.op.method,
            r.op.path
        );
        let documented = r.op.statuses();
        assert!(
            status.as_u16() == r.op.ok.0 || documented.contains(&status.as_u16()),
            "{} {}: {status} is not documented",
            r.op.method,
            r.op.path
        );
    }
    for path in table.iter().map(|r| r.op.path).collect::<BTreeSet<_>>() {
        for m in [Method::GET, Method::POST, Method::PUT, Method::DELETE, Method::PATCH] {
            if !table.iter().any(|r| r.op.path == path && r.op.method == m) {
                let (status, _) = ask(m.clone(), concrete(path)).await;
                assert_eq!(status, StatusCode::METHOD_NOT_ALLOWED, "{m} {path} is served but not in the table");
            }
        }
    }
    let (status, body) = ask(Method::GET, "/v1/nothing".into()).await;
    assert_eq!(status, StatusCode::NOT_FOUND);
    assert!(body.contains("no such route"), "{body}");
}

#[test]
fn integers_may_be_written_as_integral_floats() {
    let q: pb::QueryRequest =
        body(Ok(Bytes::from_static(br#"{"k": 5.0, "global_descriptor": [1.0, 2], "seed": 1e2, "candidates": "7"}"#)))
            .unwrap();
    assert_eq!((q.k, q.global_descriptor, q.seed, q.candidates), (5, vec![1.0, 2.0], Some(100), 7));
    let e = body::<pb::QueryRequest>(Ok(Bytes::from_static(br#"{"k": 1.5}"#))).unwrap_err();
    assert_eq!(e.code, Code::InvalidArgument);
    assert!(e.message.starts_with("malformed JSON body"), "{}", e.message);
    let e = body::<pb::QueryRequest>(Ok(Bytes::from_static(br#"{"k": 2.0, "nope": 1}"#))).unwrap_err();
    assert!(e.message.contains("nope"), "the error after the rewrite is the one reported: {}", e.message);
}

#[test]
fn only_small_bodies_are_parsed_twice() {
    // Past REPARSE_MAX_BYTES a wrong-typed body is answered from the first parse, not
    // re-read into a `Value` tree ten times its size.
    let big = format!(r#"{{"k": 5.0, "global_descriptor": [{}1]}}"#, "1,".repeat(REPARSE_MAX_BYTES / 2));
    let e = body::<pb::QueryRequest>(Ok(Bytes::from(big))).unwrap_err();
    assert!(e.message.contains("malformed JSON body"), "{}", e.message);
    let small = r#"{"k": 5.0, "global_descriptor": [1]}"#;
    assert_eq!(body::<pb::QueryRequest>(Ok(Bytes::from_static(small.as_bytes()))).unwrap().k, 5);
}

#[test]
fn infinite_distances_are_proto3_json_strings() {
    let hit = |d: f32| pb::Hit { place_id: 1, global_distance: d, score: -d, ..Default::default() };
    let mut h = hit(f32::INFINITY);
    h.homography = vec![1.0, f64::NAN, f64::NEG_INFINITY];
    let r = pb::QueryResponse { hits: vec![hit(0.5), h], timing: None, plan: String::new() };
    let v = handlers::query_json(&r);
    assert_eq!(v["hits"][0], json!({"place_id": "1", "global_distance": 0.5, "score": -0.5}));
    assert_eq!(v["hits"][1]["global_distance"], "Infinity");
    assert_eq!(v["hits"][1]["score"], "-Infinity");
    assert_eq!(v["hits"][1]["homography"], json!([1.0, "NaN", "-Infinity"]));
    // pbjson reads them back.
    let back: pb::QueryResponse = serde_json::from_value(v).unwrap();
    assert!(back.hits[1].global_distance.is_infinite() && back.hits[1].homography[1].is_nan());
}

#[test]
fn query_parameter_structs_are_read_field_by_field() {
    assert_eq!(fields_of::<handlers::ListParams>(), &["robot", "session", "after_seq", "limit"]);
}

#[test]
fn the_document_is_complete() {
    let doc: Value = serde_json::from_str(json_text()).unwrap();
    let schemas = doc["components"]["schemas"].as_object().unwrap();
    let mut all = Vec::new();
    openapi::refs(&doc, &mut all);
    for r in all {
        assert!(schemas.contains_key(&r), "{r} is referenced but not defined");
    }
    // Emitted 64-bit integers are strings, accepted ones numbers or strings.
    assert_eq!(schemas["MapInfo"]["properties"]["place_count"]["type"], "string");
    assert!(schemas["QueryRequestInput"]["properties"]["seed"]["anyOf"].is_array());
    assert_eq!(schemas["Hit"]["properties"]["place_id"]["type"], "string");
    assert_eq!(
        schemas["Place"]["properties"]["global_descriptors"]["additionalProperties"]["$ref"],
        "#/components/schemas/Vector"
    );
    let metric = &schemas["DescriptorChannelInput"]["properties"]["metric"]["anyOf"][0]["enum"];
    assert_eq!(metric[1], "METRIC_L2");
    // Proto comments become descriptions.
    let note = schemas["Hit"]["properties"]["note"]["description"].as_str().unwrap();
    assert!(note.contains("Why a part scored 0"), "{note}");
    // Every error status of every operation has its schema.
    for (path, item) in doc["paths"].as_object().unwrap() {
        for (method, op) in item.as_object().unwrap() {
            for (status, r) in op["responses"].as_object().unwrap() {
                let s: u16 = status.parse().unwrap();
                if s >= 400 {
                    assert!(!openapi::codes_for(s).is_empty(), "{method} {path}: {s} has no code");
                    assert_eq!(
                        r["content"]["application/json"]["schema"]["$ref"],
                        format!("#/components/schemas/Error{s}")
                    );
                }
            }
        }
    }
}
