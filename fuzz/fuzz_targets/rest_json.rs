//! REST bodies from arbitrary bytes, through the real axum router (`api::http::router`,
//! in-process via tower `oneshot`) over a fresh engine on a `MemStore` holding map `m`.
//! Checked: no answer is a 5xx; a body that is not the route's JSON is a 400; what the
//! handlers' validation refuses is a 400, what it accepts is served (a map is created
//! and reads back as sent, a query without re-ranking answers 200); and the router
//! still answers afterwards.
//!
//! Input: `[route][flags][body]`. Flags bit 0: the rich schema for `m`. Routes:
//! 0 POST /v1/maps, 1 POST /v1/maps/m/query, 2 POST /v1/maps/m/robots,
//! 3 POST /v1/maps/imp/snapshot (body as is), 4 the same with the body as snapshot
//! frames ([`placedb_fuzz::parts`], framed and checksummed), 5 GET and 6 DELETE
//! /v1/maps/m/places?{body}, 7 GET/DELETE /v1/maps/{part}/places/{part}.
#![no_main]

use http::StatusCode;
use libfuzzer_sys::fuzz_target;
use placedb_fuzz::{limits, rest, schema};
use placedb_proto::v1 as pb;
use placedb_server::api::{convert, Shared};
use placedb_server::model::{self as m, validate_map_name, Invalid};

fn pct(b: &[u8], keep: &[u8]) -> String {
    b.iter()
        .map(
            |&c| {
                if c.is_ascii_alphanumeric() || keep.contains(&c) {
                    (c as char).to_string()
                } else {
                    format!("%{c:02X}")
                }
            },
        )
        .collect()
}

async fn call(sh: &Shared, method: &str, uri: &str, body: Vec<u8>) -> Option<(StatusCode, String)> {
    let (status, body) = rest(sh, method, uri, body).await?;
    let text = String::from_utf8_lossy(&body).into_owned();
    assert!(!status.is_server_error(), "{method} {uri}: {status} {text}");
    Some((status, text))
}

fn checked_schema(req: &pb::CreateMapRequest) -> Result<m::MapSchema, Invalid> {
    let mut s = convert::schema(req.schema.clone())?;
    validate_map_name(&req.name, &limits())?;
    s.validate(&limits())?;
    Ok(s)
}

async fn create_map(sh: &Shared, body: &[u8]) {
    let (status, text) = call(sh, "POST", "/v1/maps", body.to_vec()).await.expect("a fixed URI");
    let Ok(req) = serde_json::from_slice::<pb::CreateMapRequest>(body) else {
        assert_eq!(status, StatusCode::BAD_REQUEST, "POST /v1/maps with a body that is no CreateMapRequest: {text}");
        return;
    };
    match checked_schema(&req) {
        Err(why) => assert_eq!(status, StatusCode::BAD_REQUEST, "validation refused ({why}), the server said {text}"),
        Ok(_) if req.name == "m" => assert_eq!(status, StatusCode::CONFLICT, "{text}"),
        Ok(s) => {
            assert_eq!(status, StatusCode::CREATED, "an accepted CreateMap: {text}");
            let (got, text) = call(sh, "GET", &format!("/v1/maps/{}", req.name), Vec::new()).await.expect("a map URI");
            assert_eq!(got, StatusCode::OK, "{text}");
            let info: pb::MapInfo = serde_json::from_str(&text).expect("GET /v1/maps/{map} answers a MapInfo");
            assert_eq!(info.schema, Some(convert::schema_out(&s)), "the created map's schema");
        }
    }
}

async fn query(sh: &Shared, rich: bool, body: &[u8]) {
    let (status, text) = call(sh, "POST", "/v1/maps/m/query", body.to_vec()).await.expect("a fixed URI");
    let Ok(req) = serde_json::from_slice::<pb::QueryRequest>(body) else {
        assert_eq!(status, StatusCode::BAD_REQUEST, "a body that is no QueryRequest: {text}");
        return;
    };
    if !req.map.is_empty() && req.map != "m" {
        assert_eq!(status, StatusCode::BAD_REQUEST, "a body naming another map: {text}");
        return;
    }
    match convert::query(req).and_then(|q| q.resolve(&schema(rich), &limits())) {
        Err(why) => assert_eq!(status, StatusCode::BAD_REQUEST, "validation refused ({why}), the server said {text}"),
        Ok(q) if q.rerank == m::Rerank::None => {
            assert_eq!(status, StatusCode::OK, "an accepted query without re-ranking: {text}");
            let res: pb::QueryResponse = serde_json::from_str(&text).expect("a QueryResponse");
            assert!(res.hits.len() <= q.k);
        }
        Ok(_) => {}
    }
}

async fn run(route: u8, flags: u8, body: &[u8]) {
    let rich = flags & 1 == 1;
    let (sh, stop) = placedb_fuzz::shared(placedb_fuzz::engine_with_map(rich));
    match route % 8 {
        0 => create_map(&sh, body).await,
        1 => query(&sh, rich, body).await,
        2 => {
            let (status, text) = call(&sh, "POST", "/v1/maps/m/robots", body.to_vec()).await.expect("a fixed URI");
            if serde_json::from_slice::<serde_json::Value>(body).is_err() {
                assert_eq!(status, StatusCode::BAD_REQUEST, "a body that is no JSON: {text}");
            }
            if status == StatusCode::CREATED {
                let v: serde_json::Value = serde_json::from_str(&text).expect("JSON");
                let (_, list) = call(&sh, "GET", "/v1/maps/m/robots", Vec::new()).await.expect("a fixed URI");
                let list: serde_json::Value = serde_json::from_str(&list).expect("JSON");
                let listed = list["robots"].as_array().expect("robots").iter().any(|r| r["robot_id"] == v["robot_id"]);
                assert!(listed, "a registered robot is listed: {v} not in {list}");
            }
        }
        3 => drop(call(&sh, "POST", "/v1/maps/imp/snapshot", body.to_vec()).await),
        4 => {
            let frames: Vec<(u8, &[u8])> = placedb_fuzz::parts(body).into_iter().map(|(t, b)| (1 + t % 3, b)).collect();
            let file = placedb_fuzz::snapshot_file(&frames);
            drop(call(&sh, "POST", "/v1/maps/imp/snapshot", file).await);
        }
        5 => drop(call(&sh, "GET", &format!("/v1/maps/m/places?{}", pct(body, b"&=-_.~%+")), Vec::new()).await),
        6 => drop(call(&sh, "DELETE", &format!("/v1/maps/m/places?{}", pct(body, b"&=-_.~%+")), Vec::new()).await),
        _ => {
            let p = placedb_fuzz::parts(body);
            let seg = |i: usize| p.get(i).map_or(String::new(), |(_, b)| pct(b, b"-_.~%"));
            let method = if p.first().is_some_and(|(t, _)| t & 1 == 1) { "DELETE" } else { "GET" };
            drop(call(&sh, method, &format!("/v1/maps/{}/places/{}", seg(0), seg(1)), Vec::new()).await);
        }
    }
    // Whatever came before, the router still answers.
    let (status, _) = call(&sh, "GET", "/healthz", Vec::new()).await.expect("a fixed URI");
    assert_eq!(status, StatusCode::OK);
    let (status, text) = call(&sh, "GET", "/v1/maps", Vec::new()).await.expect("a fixed URI");
    assert_eq!(status, StatusCode::OK, "{text}");
    let _ = stop.send(true);
}

fuzz_target!(|data: &[u8]| {
    let [route, flags, body @ ..] = data else { return };
    placedb_fuzz::block_on(run(*route, *flags, body));
});
