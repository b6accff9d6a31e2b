//! Writes the seed corpora (`corpus/<target>/seed-*`) from real encoded messages, records
//! and snapshot files: `cargo +nightly fuzz build seeds` then `fuzz/target/x86_64-unknown-linux-gnu/release/seeds`. The
//! files are small and committed; what the fuzzers add beside them is not.

use placedb_fuzz::store::records::{EventRecord, HeaderRecord, LocalRecord, MapRecord, PlaceRecord, RobotRecord};
use placedb_fuzz::{join, schema, seed_place};
use placedb_proto::v1 as pb;
use placedb_server::api::convert;
use placedb_server::model::EventKind;
use placedb_server::store::{Event, StoredRobot};
use prost::Message;
use std::path::Path;

fn write(dir: &Path, name: &str, bytes: &[u8]) {
    std::fs::create_dir_all(dir).expect("corpus directory");
    std::fs::write(dir.join(format!("seed-{name}")), bytes).expect("write seed");
}

fn named(name: &str, rec: Vec<u8>) -> Vec<u8> {
    let mut b = vec![name.len() as u8];
    b.extend_from_slice(name.as_bytes());
    b.extend(rec);
    b
}

fn keyed(key: u64, rec: Vec<u8>) -> Vec<u8> {
    let mut b = key.to_le_bytes().to_vec();
    b.extend(rec);
    b
}

fn records(dir: &Path) {
    for rich in [false, true] {
        let mut parts = vec![
            (0u8, named("m", MapRecord::new("m", &schema(rich), 1_700_000_000_000_000_000).encode_to_vec())),
            (1, named("m", HeaderRecord { next_id: 5, last_seq: 4, bytes: 0 }.encode_to_vec())),
        ];
        for id in 1..=2u64 {
            let mut p = convert::place(seed_place(rich, id));
            p.seq = id;
            parts.push((2, keyed(id, PlaceRecord::from_place(&p).encode_to_vec())));
            if let Some(l) = LocalRecord::from_place(&p) {
                let mut b = keyed(id, 0u32.to_le_bytes().to_vec());
                b.extend(l.encode_to_vec());
                parts.push((3, b));
            }
            let e = Event { seq: id, kind: EventKind::Added, place_id: id, robot_id: p.robot_id.clone(), time_ns: 7, closure: None };
            parts.push((4, keyed(id, EventRecord::new(&e).encode_to_vec())));
        }
        let robot = StoredRobot { robot_id: "r0".into(), secret_hash: [7; 32], created_ns: 3 };
        parts.push((5, named("r0", RobotRecord::new(&robot).encode_to_vec())));
        write(dir, if rich { "rich-map" } else { "plain-map" }, &join(&parts));
    }
    // Regression (fixed in b393958): a stored last_seq of u64::MAX overflowed at start-up.
    let map = MapRecord::new("m", &schema(false), 1).encode_to_vec();
    let header = HeaderRecord { next_id: 1, last_seq: u64::MAX, bytes: 0 }.encode_to_vec();
    write(dir, "last-seq-max", &join(&[(0, named("m", map)), (1, named("m", header))]));
}

/// Map `m` exported as a snapshot file.
fn exported(rich: bool) -> Vec<u8> {
    let engine = placedb_fuzz::engine_with_map(rich);
    let mut file = Vec::new();
    engine.export_map("m", &mut file).expect("export m");
    file
}

/// A snapshot file's frames as (kind, body).
fn frames(file: &[u8]) -> Vec<(u8, Vec<u8>)> {
    let mut out = Vec::new();
    let mut b = &file[12..];
    while b.len() > 5 && b[0] != 0xFF {
        let n = u32::from_le_bytes(b[1..5].try_into().unwrap()) as usize;
        out.push((b[0], b[5..5 + n].to_vec()));
        b = &b[5 + n..];
    }
    out
}

fn snapshot(dir: &Path) {
    for rich in [false, true] {
        let file = exported(rich);
        let mut raw = vec![1u8];
        raw.extend_from_slice(&file);
        write(dir, &format!("raw-{}", if rich { "rich" } else { "plain" }), &raw);
        let parts: Vec<(u8, Vec<u8>)> = frames(&file).into_iter().map(|(k, b)| (k - 1, b)).collect();
        let mut framed = vec![0u8];
        framed.extend(join(&parts));
        write(dir, &format!("framed-{}", if rich { "rich" } else { "plain" }), &framed);
    }
    // Regression (fixed in b393958): a header's last_seq of u64::MAX overflowed the import.
    let map = MapRecord::new("m", &schema(false), 1).encode_to_vec();
    let mut header = vec![0x0a];
    prost::encoding::encode_varint(map.len() as u64, &mut header);
    header.extend(map);
    header.push(0x18);
    prost::encoding::encode_varint(u64::MAX, &mut header);
    let mut framed = vec![0u8];
    framed.extend(join(&[(0, header)]));
    write(dir, "last-seq-max", &framed);
}

fn query(rerank: pb::Rerank) -> pb::QueryRequest {
    let p = seed_place(true, 9);
    pb::QueryRequest {
        map: "m".into(),
        channel: "g".into(),
        global_descriptor: p.global_descriptors["g"].values.clone(),
        vision: p.vision.clone(),
        lidar: p.lidar.clone(),
        k: 3,
        candidates: 4,
        rerank: rerank as i32,
        filter: Some(pb::Filter { robots: vec!["r1".into()], ..Default::default() }),
        ..Default::default()
    }
}

fn validate(dir: &Path) {
    let msg = |kind: u8, flags: u8, m: &dyn Fn() -> Vec<u8>| {
        let mut b = vec![kind, flags];
        b.extend(m());
        b
    };
    let create = pb::CreateMapRequest { name: "n".into(), schema: Some(convert::schema_out(&schema(true))) };
    write(dir, "create-map", &msg(0, 1, &|| create.encode_to_vec()));
    let mut explicit = seed_place(true, 10);
    explicit.id = 10;
    let add = pb::AddPlacesRequest { map: "m".into(), places: vec![seed_place(true, 0), explicit], ..Default::default() };
    write(dir, "add-places", &msg(1, 1, &|| add.encode_to_vec()));
    let plain = pb::AddPlacesRequest { map: "m".into(), places: vec![seed_place(false, 0)], ..Default::default() };
    write(dir, "add-places-plain", &msg(1, 0, &|| plain.encode_to_vec()));
    for (name, r) in [("none", pb::Rerank::None), ("ransac", pb::Rerank::Ransac), ("sf", pb::Rerank::Superfeatures)] {
        write(dir, &format!("query-{name}"), &msg(2, 1, &|| query(r).encode_to_vec()));
    }
    let loc = |add: bool| pb::LocalizeRequest {
        keyframe: Some(seed_place(true, 11)),
        query: Some(query(pb::Rerank::Ransac)),
        add,
        locals: vec![],
        ..Default::default()
    };
    let stream = join(&[(0, loc(false).encode_to_vec()), (0, loc(true).encode_to_vec())]);
    write(dir, "localize", &msg(3, 1, &|| stream.clone()));
    let watch = pb::WatchRequest { map: "m".into(), after_seq: 2, ..Default::default() };
    write(dir, "watch", &msg(4, 1, &|| watch.encode_to_vec()));
    write(dir, "get-place", &msg(5, 1, &|| pb::GetPlaceRequest { map: "m".into(), id: 1 }.encode_to_vec()));
    write(
        dir,
        "delete-places",
        &msg(6, 1, &|| pb::DeletePlacesRequest { map: "m".into(), ids: vec![1, 9] }.encode_to_vec()),
    );
    write(dir, "get-map", &msg(7, 1, &|| pb::GetMapRequest { name: "m".into() }.encode_to_vec()));
    write(dir, "delete-map", &msg(8, 1, &|| pb::DeleteMapRequest { name: "m".into() }.encode_to_vec()));
    write(dir, "export-map", &msg(9, 1, &|| pb::ExportMapRequest { map: "m".into() }.encode_to_vec()));
}

fn rest_json(dir: &Path) {
    let msg = |route: u8, flags: u8, body: Vec<u8>| {
        let mut b = vec![route, flags];
        b.extend(body);
        b
    };
    let create = pb::CreateMapRequest { name: "n".into(), schema: Some(convert::schema_out(&schema(true))) };
    write(dir, "create-map", &msg(0, 1, serde_json::to_vec(&create).unwrap()));
    for (name, r) in [("none", pb::Rerank::None), ("ransac", pb::Rerank::Ransac), ("sf", pb::Rerank::Superfeatures)] {
        write(dir, &format!("query-{name}"), &msg(1, 1, serde_json::to_vec(&query(r)).unwrap()));
    }
    write(dir, "robots", &msg(2, 1, br#"{"robot_id":"r9"}"#.to_vec()));
    write(dir, "snapshot-raw", &msg(3, 0, exported(false)));
    let parts: Vec<(u8, Vec<u8>)> = frames(&exported(false)).into_iter().map(|(k, b)| (k - 1, b)).collect();
    write(dir, "snapshot-framed", &msg(4, 0, join(&parts)));
    write(dir, "list-places", &msg(5, 1, b"robot=r1&after_seq=1&limit=2".to_vec()));
    write(dir, "delete-where", &msg(6, 1, b"session=s1&stamp_min_ns=2000000000".to_vec()));
    write(dir, "place-path", &msg(7, 1, join(&[(0, b"m".to_vec()), (0, b"3".to_vec())])));
}

fn main() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus");
    records(&root.join("records"));
    snapshot(&root.join("snapshot"));
    validate(&root.join("validate"));
    rest_json(&root.join("rest_json"));
    println!("seeds written under {}", root.display());
}
