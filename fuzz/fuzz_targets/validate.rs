//! Requests from arbitrary bytes: each message the gRPC handlers take is prost-decoded,
//! run through the same conversion (`api::convert`) and validation (`model`) with the
//! server's default `Limits`, then sent through the real tonic service (in-process) to
//! a fresh engine holding map `m`. Checked:
//! - nothing panics and no answer is a server fault (INTERNAL, UNKNOWN, DATA_LOSS);
//! - what validation refuses, the server refuses with INVALID_ARGUMENT;
//! - what validation accepts converts back to the same wire message and is served:
//!   a schema creates a map that reads back as sent, places are stored and read back
//!   as sent, a query without re-ranking answers OK.
//!
//! Input: `[kind][flags][message bytes]`. Flags: bit 0 the rich schema for `m` (three
//! channels, local features) or the plain one; bit 1 keep the map name as decoded
//! (else it is set to `m`). For Localize the message bytes are [`placedb_fuzz::parts`],
//! one LocalizeRequest each.
#![no_main]

use libfuzzer_sys::fuzz_target;
use placedb_fuzz::{grpc, grpc_unary, is_server_fault, limits, schema, GrpcReply, SEEDED_IDS};
use placedb_proto::v1 as pb;
use placedb_server::api::convert;
use placedb_server::model::{self as m, validate_map_name, Invalid};
use prost::Message;
use tonic::Code;

fn assert_no_fault(what: &str, r: &GrpcReply) {
    assert!(!is_server_fault(r.code), "{what}: a server fault for a client's input: {:?} {}", r.code, r.message);
}

fn refused(what: &str, r: &GrpcReply, why: &Invalid) {
    assert_eq!(r.code, Code::InvalidArgument, "{what}: validation refused ({why}) but the server answered {r:?}");
}

/// The schema a CreateMapRequest asks for, as CreateMap checks it.
fn checked_schema(req: &pb::CreateMapRequest) -> Result<m::MapSchema, Invalid> {
    let mut s = convert::schema(req.schema.clone())?;
    validate_map_name(&req.name, &limits())?;
    s.validate(&limits())?;
    Ok(s)
}

async fn create_map(sh: &placedb_server::api::Shared, stop: &Stop, mut req: pb::CreateMapRequest, keep: bool) {
    if !keep {
        req.name = "n".into();
    }
    let pure = checked_schema(&req);
    if let Ok(s) = &pure {
        // Accepted: the wire form of the checked schema converts back to it, and checks again.
        let mut back = convert::schema(Some(convert::schema_out(s))).expect("schema_out converts back");
        back.validate(&limits()).expect("a checked schema checks again");
        assert_eq!(&back, s, "schema → wire → schema changed it");
    }
    let r = grpc_unary(sh, stop, "CreateMap", &req).await;
    assert_no_fault("CreateMap", &r);
    match pure {
        Err(why) => refused("CreateMap", &r, &why),
        Ok(s) if req.name == "m" => assert_eq!(r.code, Code::AlreadyExists, "CreateMap of m: {r:?} ({s:?})"),
        Ok(s) => {
            assert_eq!(r.code, Code::Ok, "CreateMap of an accepted schema: {r:?}");
            let got = grpc_unary(sh, stop, "GetMap", &pb::GetMapRequest { name: req.name.clone() }).await;
            assert_eq!(got.code, Code::Ok);
            let info = pb::MapInfo::decode(&got.messages[0][..]).expect("MapInfo");
            assert_eq!(info.schema, Some(convert::schema_out(&s)), "the created map's schema");
        }
    }
}

/// The ids the engine refuses in a batch (outside validation): duplicates, taken,
/// too large for a client to pick.
fn id_trouble(places: &[pb::Place]) -> bool {
    let mut seen = std::collections::HashSet::new();
    places.iter().any(|p| p.id != 0 && (p.id >= 1 << 62 || !seen.insert(p.id) || SEEDED_IDS.contains(&p.id)))
}

async fn add_places(sh: &placedb_server::api::Shared, stop: &Stop, rich: bool, req: pb::AddPlacesRequest) {
    let s = schema(rich);
    let pure = if req.places.is_empty() {
        Err(Invalid::new("places", "the batch is empty"))
    } else {
        req.places.iter().enumerate().try_for_each(|(i, p)| {
            let place = convert::place(p.clone());
            s.validate_place(&format!("places[{i}]"), &place, &limits())?;
            // Accepted: converts back to the same wire place (empty local parts aside).
            assert_eq!(convert::place(convert::place_out(place.clone())), place, "place → wire → place");
            Ok(())
        })
    };
    let r = grpc_unary(sh, stop, "AddPlaces", &req).await;
    assert_no_fault("AddPlaces", &r);
    match pure {
        Err(why) if req.map == "m" => refused("AddPlaces", &r, &why),
        _ if req.map != "m" => assert_eq!(r.code, Code::NotFound, "AddPlaces to another map: {r:?}"),
        Err(_) => unreachable!(),
        Ok(()) if id_trouble(&req.places) => {
            assert!(matches!(r.code, Code::InvalidArgument | Code::AlreadyExists), "AddPlaces with bad ids: {r:?}")
        }
        Ok(()) => {
            assert_eq!(r.code, Code::Ok, "AddPlaces of accepted places: {r:?}");
            let added = pb::AddPlacesResponse::decode(&r.messages[0][..]).expect("AddPlacesResponse");
            assert_eq!(added.ids.len(), req.places.len());
            for (sent, id) in req.places.iter().zip(added.ids) {
                let got = grpc_unary(sh, stop, "GetPlace", &pb::GetPlaceRequest { map: "m".into(), id }).await;
                assert_eq!(got.code, Code::Ok, "GetPlace of an added place: {got:?}");
                let got = convert::place(pb::Place::decode(&got.messages[0][..]).expect("Place"));
                let want = m::Place { id, ..convert::place(sent.clone()) };
                assert_eq!(got, want, "a stored place reads back as sent");
            }
        }
    }
}

async fn query(sh: &placedb_server::api::Shared, stop: &Stop, rich: bool, req: pb::QueryRequest) {
    let pure = convert::query(req.clone()).and_then(|q| q.resolve(&schema(rich), &limits()));
    let r = grpc_unary(sh, stop, "Query", &req).await;
    assert_no_fault("Query", &r);
    if req.map != "m" {
        // Unknown enum values are refused before the map is looked up.
        let want = if convert::query(req.clone()).is_err() { Code::InvalidArgument } else { Code::NotFound };
        assert_eq!(r.code, want, "Query of another map: {r:?}");
        return;
    }
    match pure {
        Err(why) => refused("Query", &r, &why),
        Ok(q) if q.rerank == m::Rerank::None => {
            assert_eq!(r.code, Code::Ok, "an accepted query without re-ranking: {r:?}");
            let res = pb::QueryResponse::decode(&r.messages[0][..]).expect("QueryResponse");
            assert!(res.hits.len() <= q.k, "{} hits for k {}", res.hits.len(), q.k);
        }
        Ok(_) => {}
    }
}

type Stop = tokio::sync::watch::Sender<bool>;

fn decode<M: Message + Default>(b: &[u8]) -> Option<M> {
    M::decode(b).ok()
}

async fn run(kind: u8, flags: u8, body: &[u8]) {
    let (rich, keep) = (flags & 1 == 1, flags & 2 == 2);
    let (sh, stop) = placedb_fuzz::shared(placedb_fuzz::engine_with_map(rich));
    let map = |name: String| if keep { name } else { "m".to_string() };
    match kind % 10 {
        0 => {
            let Some(req) = decode::<pb::CreateMapRequest>(body) else { return };
            create_map(&sh, &stop, req, keep).await;
        }
        1 => {
            let Some(mut req) = decode::<pb::AddPlacesRequest>(body) else { return };
            req.map = map(req.map);
            add_places(&sh, &stop, rich, req).await;
        }
        2 => {
            let Some(mut req) = decode::<pb::QueryRequest>(body) else { return };
            req.map = map(req.map);
            query(&sh, &stop, rich, req).await;
        }
        3 => {
            let mut msgs = Vec::new();
            for (_, b) in placedb_fuzz::parts(body).into_iter().take(8) {
                let Some(mut req) = decode::<pb::LocalizeRequest>(b) else { return };
                if let Some(q) = req.query.as_mut() {
                    q.map = map(std::mem::take(&mut q.map));
                }
                msgs.push(req.encode_to_vec());
            }
            let r = grpc(&sh, &stop, "Localize", &msgs).await;
            assert_no_fault("Localize", &r);
        }
        4 => {
            let Some(mut req) = decode::<pb::WatchRequest>(body) else { return };
            req.map = map(req.map);
            let r = grpc_unary(&sh, &stop, "Watch", &req).await;
            assert_no_fault("Watch", &r);
        }
        5 => {
            let Some(mut req) = decode::<pb::GetPlaceRequest>(body) else { return };
            req.map = map(req.map);
            let r = grpc_unary(&sh, &stop, "GetPlace", &req).await;
            assert_no_fault("GetPlace", &r);
            let known = req.map == "m" && SEEDED_IDS.contains(&req.id);
            assert_eq!(r.code == Code::Ok, known, "GetPlace {}/{}: {r:?}", req.map, req.id);
        }
        6 => {
            let Some(mut req) = decode::<pb::DeletePlacesRequest>(body) else { return };
            req.map = map(req.map);
            let r = grpc_unary(&sh, &stop, "DeletePlaces", &req).await;
            assert_no_fault("DeletePlaces", &r);
        }
        7 => {
            let Some(req) = decode::<pb::GetMapRequest>(body) else { return };
            let r = grpc_unary(&sh, &stop, "GetMap", &req).await;
            assert_no_fault("GetMap", &r);
            assert_eq!(r.code == Code::Ok, req.name == "m", "GetMap {:?}: {r:?}", req.name);
        }
        8 => {
            let Some(req) = decode::<pb::DeleteMapRequest>(body) else { return };
            let r = grpc_unary(&sh, &stop, "DeleteMap", &req).await;
            assert_no_fault("DeleteMap", &r);
        }
        _ => {
            let Some(req) = decode::<pb::ExportMapRequest>(body) else { return };
            let r = grpc_unary(&sh, &stop, "ExportMap", &req).await;
            assert_no_fault("ExportMap", &r);
        }
    }
    // Whatever came before, the server still answers.
    let r = grpc_unary(&sh, &stop, "ListMaps", &pb::ListMapsRequest {}).await;
    assert_eq!(r.code, Code::Ok, "ListMaps after the request: {r:?}");
    // Ends whatever stream is still open (the engine is reused by the next input).
    let _ = stop.send(true);
}

fuzz_target!(|data: &[u8]| {
    let [kind, flags, body @ ..] = data else { return };
    placedb_fuzz::block_on(run(*kind, *flags, body));
});
