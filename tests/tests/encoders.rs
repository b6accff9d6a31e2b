//! Encoders in the server, end to end: maps whose channels are filled by the tiny ONNX
//! models in tests/models, places added and queries sent as PNG images over gRPC and
//! REST, and the stored descriptors compared with what Python's onnxruntime computed
//! for the same images (tests/models/reference.json, tools/encoders/reference.py).
//! Needs the ONNX Runtime library: `scripts/install-onnxruntime` (scripts/test runs it).

use base64::Engine as _;
use placedb_client::pb;
use placedb_tests::Server;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use tonic::Code;

fn models_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("models")
}

/// The runtime the server loads: `ORT_DYLIB_PATH`, else what scripts/install-onnxruntime put in target/.
fn ort_path() -> String {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return p.to_string_lossy().into_owned();
    }
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../target/onnxruntime/libonnxruntime.so");
    assert!(p.exists(), "no ONNX Runtime at {}: run scripts/install-onnxruntime (scripts/test does)", p.display());
    p.to_string_lossy().into_owned()
}

async fn server() -> Server {
    let tmp = tempfile::tempdir().unwrap().keep();
    let dir = models_dir();
    Server::start_in_env(&tmp.join("data"), &["--model-dir", dir.to_str().unwrap()], &[("ORT_DYLIB_PATH", &ort_path())])
        .await
}

fn reference() -> Vec<Value> {
    let text = std::fs::read_to_string(models_dir().join("reference.json")).unwrap();
    serde_json::from_str::<Value>(&text).unwrap()["cases"].as_array().unwrap().clone()
}

fn floats(v: &Value) -> Vec<f32> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect()
}

fn image(name: &str) -> Vec<u8> {
    std::fs::read(models_dir().join(name)).unwrap()
}

fn pooling(name: &str) -> i32 {
    pb::Pooling::from_str_name(name).unwrap_or_else(|| panic!("pooling {name}")) as i32
}

fn encoder(e: &Value) -> pb::Encoder {
    pb::Encoder {
        name: e["name"].as_str().unwrap().into(),
        model: e["model"].as_str().unwrap().into(),
        input: e["input"].as_str().unwrap().into(),
        output: e["output"].as_str().unwrap().into(),
        width: e["width"].as_u64().unwrap() as u32,
        height: e["height"].as_u64().unwrap() as u32,
        mean: floats(&e["mean"]),
        std: floats(&e["std"]),
        pooling: pooling(e["pooling"].as_str().unwrap()),
        normalize: e["normalize"].as_bool().unwrap(),
        local_features: e["local_features"].as_bool().unwrap(),
    }
}

/// A map with one channel `g` of `dim` filled by `enc`, and vision features of `token_dim` if it has local features.
fn schema(enc: pb::Encoder, dim: u32, token_dim: u32) -> pb::MapSchema {
    let vision = enc.local_features.then(|| pb::LocalSchema {
        descriptor_dim: token_dim,
        keypoint_dim: 2,
        ..Default::default()
    });
    pb::MapSchema {
        channels: vec![pb::DescriptorChannel {
            name: "g".into(),
            dim,
            metric: pb::Metric::L2 as i32,
            encoder: enc.name.clone(),
            ..Default::default()
        }],
        vision,
        encoders: vec![enc],
        ..Default::default()
    }
}

fn assert_close(what: &str, got: &[f32], want: &[f32]) {
    assert_eq!(got.len(), want.len(), "{what}: {} values, want {}", got.len(), want.len());
    let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    assert!(worst <= 1e-4, "{what}: differs from onnxruntime by {worst}");
}

fn by_image(robot: &str, png: Vec<u8>) -> pb::Place {
    pb::Place { robot_id: robot.into(), image: png, ..Default::default() }
}

#[tokio::test]
async fn stored_descriptors_match_python_onnxruntime_for_every_pooling() {
    let s = server().await;
    let c = s.client().await;
    let cases = reference();
    assert!(cases.len() >= 8, "reference.json has {} cases", cases.len());
    for (i, case) in cases.iter().enumerate() {
        let name = case["name"].as_str().unwrap();
        let want = floats(&case["global"]);
        let token_dim = case["output_shape"].as_array().unwrap().last().unwrap().as_u64().unwrap() as u32;
        let map = format!("case-{i}");
        c.create_map(&map, schema(encoder(&case["encoder"]), want.len() as u32, token_dim)).await.unwrap();
        let png = image(case["image"].as_str().unwrap());
        let id = c.add_places(&map, vec![by_image("cam", png)]).await.unwrap_or_else(|e| panic!("{name}: {e}")).ids[0];
        let p = c.get_place(&map, id).await.unwrap();
        assert_close(&format!("{name} global"), &p.global_descriptors["g"].values, &want);
        match (&case["vision"], p.vision) {
            (Value::Null, v) => assert!(v.is_none(), "{name}: vision features without local_features"),
            (w, Some(v)) => {
                assert_close(&format!("{name} keypoints"), &v.keypoints, &floats(&w["keypoints"]));
                assert_close(&format!("{name} descriptors"), &v.descriptors, &floats(&w["descriptors"]));
                assert_close(&format!("{name} scores"), &v.scores, &floats(&w["scores"]));
            }
            (_, None) => panic!("{name}: no vision features stored"),
        }
    }
}

/// Four look-different images in one map; each, sent again as a query, finds its own place.
async fn photo_map(s: &Server) -> (Vec<u64>, Vec<&'static str>) {
    let c = s.client().await;
    let case = &reference()[0];
    let enc = encoder(&case["encoder"]);
    c.create_map("photos", schema(enc, 8, 8)).await.unwrap();
    let files = vec!["images/a_40x36.png", "images/b_64x48.png", "images/c_32x32.png", "images/d_17x29.png"];
    let places = files.iter().map(|f| by_image("cam", image(f))).collect();
    (c.add_places("photos", places).await.unwrap().ids, files)
}

#[tokio::test]
async fn a_query_by_image_finds_the_place_of_that_image_over_grpc_and_rest() {
    let s = server().await;
    let (ids, files) = photo_map(&s).await;
    let c = s.client().await;
    for (id, f) in ids.iter().zip(&files) {
        let q = pb::QueryRequest { map: "photos".into(), image: image(f), k: 4, ..Default::default() };
        let r = c.query(q).await.unwrap();
        assert_eq!(r.hits[0].place_id, *id, "{f}: {:?}", r.hits);
        assert!(r.hits[0].global_distance < 1e-4, "{f}: its own descriptor is {} away", r.hits[0].global_distance);
        assert!(r.timing.unwrap().encode_ms > 0.0);

        let body = json!({"image": base64::engine::general_purpose::STANDARD.encode(image(f)), "k": 2});
        let (status, v) = s.http_json("POST", "/v1/maps/photos/query", Some(&body.to_string())).await;
        assert_eq!(status, 200, "{v}");
        assert_eq!(
            v["hits"][0]["place_id"].as_str().or(v["hits"][0]["placeId"].as_str()),
            Some(id.to_string().as_str()),
            "{v}"
        );
    }
    // RANSAC on the patch features: an image against itself verifies.
    let q = pb::QueryRequest {
        map: "photos".into(),
        image: image(files[1]),
        k: 1,
        rerank: pb::Rerank::Ransac as i32,
        modality: pb::Modality::Vision as i32,
        ..Default::default()
    };
    let r = s.client().await.query(q).await.unwrap();
    assert_eq!(r.hits[0].place_id, ids[1], "{:?}", r.hits);
    assert!(r.hits[0].inliers_vision > 0, "{:?}", r.hits[0]);
}

#[tokio::test]
async fn rest_adds_places_by_base64_image() {
    let s = server().await;
    let case = &reference()[1];
    let want = floats(&case["global"]);
    s.client().await.create_map("rest", schema(encoder(&case["encoder"]), want.len() as u32, 8)).await.unwrap();
    let b64 = base64::engine::general_purpose::STANDARD.encode(image(case["image"].as_str().unwrap()));
    let body = json!({"places": [{"robot_id": "op", "image": b64}]});
    let (status, v) = s.http_json("POST", "/v1/maps/rest/places", Some(&body.to_string())).await;
    assert_eq!(status, 201, "{v}");
    let id = v["ids"][0].as_str().unwrap();
    let (status, p) = s.http_json("GET", &format!("/v1/maps/rest/places/{id}"), None).await;
    assert_eq!(status, 200, "{p}");
    let got = floats(&p["global_descriptors"]["g"]["values"]);
    assert_close("REST-added place", &got, &want);
    assert!(p.get("image").is_none_or(|i| i.as_str() == Some("")), "the image is not stored: {p}");
}

#[tokio::test]
async fn bad_images_and_declarations_are_refused_naming_the_field() {
    let s = server().await;
    let c = s.client().await;
    let case = &reference()[0];
    let good = encoder(&case["encoder"]);
    c.create_map("m", schema(good.clone(), 8, 8)).await.unwrap();
    let err = |r: Result<pb::AddPlacesResponse, placedb_client::Error>| match r {
        Err(placedb_client::Error::Status(st)) => (st.code(), st.message().to_string()),
        other => panic!("expected a refusal, got {other:?}"),
    };
    let png = image("images/a_40x36.png");
    let (code, msg) =
        err(c.add_places("m", vec![by_image("r", png.clone()), by_image("r", b"not an image".to_vec())]).await);
    assert_eq!(code, Code::InvalidArgument);
    assert!(msg.contains("places[1].image"), "{msg}");
    let mut both = by_image("r", png.clone());
    both.global_descriptors.insert("g".into(), pb::Vector { values: vec![0.0; 8] });
    let (code, msg) = err(c.add_places("m", vec![both]).await);
    assert_eq!(code, Code::InvalidArgument);
    assert!(msg.contains("places[0].global_descriptors[\"g\"]"), "{msg}");
    assert_eq!(c.get_map("m").await.unwrap().place_count, 0, "a refused batch adds nothing");

    let refused = |mut e: pb::Encoder, edit: &dyn Fn(&mut pb::Encoder), dim: u32| {
        edit(&mut e);
        schema(e, dim, 8)
    };
    let bad: Vec<(pb::MapSchema, Code, &str)> = vec![
        (refused(good.clone(), &|e| e.input = "image".into(), 8), Code::InvalidArgument, "schema.encoders[0].input"),
        (refused(good.clone(), &|e| e.output = "logits".into(), 8), Code::InvalidArgument, "schema.encoders[0].output"),
        (refused(good.clone(), &|e| e.width = 64, 8), Code::InvalidArgument, "schema.encoders[0].input"),
        (refused(good.clone(), &|_| {}, 9), Code::InvalidArgument, "schema.channels[0].dim"),
        (
            refused(good.clone(), &|e| e.model = "../models/tiny_tokens.onnx".into(), 8),
            Code::InvalidArgument,
            "schema.encoders[0].model",
        ),
        (refused(good.clone(), &|e| e.model = "missing.onnx".into(), 8), Code::FailedPrecondition, "missing.onnx"),
    ];
    for (i, (sch, code, field)) in bad.into_iter().enumerate() {
        let name = format!("bad-{i}");
        match c.create_map(&name, sch).await {
            Err(placedb_client::Error::Status(st)) => {
                assert_eq!(st.code(), code, "{field}: {}", st.message());
                assert!(st.message().contains(field), "{field}: {}", st.message());
            }
            other => panic!("{field}: expected a refusal, got {other:?}"),
        }
        assert!(c.get_map(&name).await.is_err(), "a refused CreateMap leaves no map");
    }
}

#[tokio::test]
async fn without_onnx_runtime_the_server_starts_and_says_how_to_install_it() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = models_dir();
    let args = ["--model-dir", dir.to_str().unwrap()];
    let s =
        Server::start_in_env(&tmp.path().join("data"), &args, &[("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so")])
            .await;
    let c = s.client().await;
    c.create_map("plain", placedb_tests::schema(4, pb::Metric::L2)).await.unwrap();
    match c.create_map("enc", schema(encoder(&reference()[0]["encoder"]), 8, 8)).await {
        Err(placedb_client::Error::Status(st)) => {
            assert_eq!(st.code(), Code::FailedPrecondition, "{}", st.message());
            assert!(st.message().contains("scripts/install-onnxruntime"), "{}", st.message());
        }
        other => panic!("expected FAILED_PRECONDITION, got {other:?}"),
    }
}

#[tokio::test]
async fn an_encoder_map_survives_a_restart_and_keeps_encoding() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let dir = models_dir();
    let args = ["--model-dir", dir.to_str().unwrap()];
    let ort = ort_path();
    let env = [("ORT_DYLIB_PATH", ort.as_str())];
    let s = Server::start_in_env(&data, &args, &env).await;
    let case = &reference()[2];
    let sch = schema(encoder(&case["encoder"]), 8, 8);
    s.client().await.create_map("m", sch.clone()).await.unwrap();
    assert_eq!(s.terminate().await, Some(0));
    let s = Server::start_in_env(&data, &args, &env).await;
    let c = s.client().await;
    let info = c.get_map("m").await.unwrap();
    assert_eq!(info.schema.unwrap().encoders, sch.encoders, "the declaration is stored");
    let id = c.add_places("m", vec![by_image("r", image(case["image"].as_str().unwrap()))]).await.unwrap().ids[0];
    let p = c.get_place("m", id).await.unwrap();
    assert_close("after restart", &p.global_descriptors["g"].values, &floats(&case["global"]));
}
