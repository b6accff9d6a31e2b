//! Unit tests of `validate.rs`.
use super::*;

fn schema() -> MapSchema {
    MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        lidar_encoders: Vec::new(),
        channels: vec![Channel::new("umf", 4, Metric::Cosine)],
        vision: LocalSchema { descriptor_dim: 3, keypoint_dim: 0, superfeature_dim: 2, superfeature_count: 2 },
        lidar: LocalSchema::default(),
        defaults: RerankParams::default(),
    }
}

fn place() -> Place {
    Place { globals: [("umf".to_string(), vec![1.0, 0.0, 0.0, 0.0])].into(), ..Place::default() }
}

#[test]
fn schema_fills_natural_keypoint_dim_and_rejects_others() {
    let mut s = schema();
    s.validate(&Limits::default()).unwrap();
    assert_eq!(s.vision.keypoint_dim, 2);
    let mut bad = schema();
    bad.vision.keypoint_dim = 3;
    let e = bad.validate(&Limits::default()).unwrap_err();
    assert_eq!(e.field, "schema.vision.keypoint_dim");
}

#[test]
fn schema_rejects_absurd_dims_and_duplicate_channels() {
    let mut s = schema();
    s.channels[0].dim = 5000;
    assert_eq!(s.validate(&Limits::default()).unwrap_err().field, "schema.channels[0].dim");
    let mut s = schema();
    s.channels.push(s.channels[0].clone());
    assert_eq!(s.validate(&Limits::default()).unwrap_err().field, "schema.channels[1].name");
}

#[test]
fn map_names_are_checked() {
    let l = Limits::default();
    assert!(validate_map_name("etna-2026_a.b", &l).is_ok());
    assert!(validate_map_name("", &l).is_err());
    assert!(validate_map_name("a/b", &l).is_err());
    assert!(validate_map_name(&"x".repeat(129), &l).is_err());
}

#[test]
fn place_checks_name_the_field() {
    let mut s = schema();
    s.validate(&Limits::default()).unwrap();
    let l = Limits::default();
    assert!(s.validate_place("places[0]", &place(), &l).is_ok());

    let mut p = place();
    p.globals.insert("umf".into(), vec![1.0, f32::NAN, 0.0, 0.0]);
    let e = s.validate_place("places[2]", &p, &l).unwrap_err();
    assert_eq!(e.field, "places[2].global_descriptors[\"umf\"][1]");

    let mut p = place();
    p.globals.insert("umf".into(), vec![0.0; 4]);
    assert!(s.validate_place("p", &p, &l).unwrap_err().reason.contains("zero vector"));

    let mut p = place();
    p.vision.keypoints = vec![1.0, 2.0, 3.0, 4.0];
    p.vision.descriptors = vec![0.0; 5];
    assert_eq!(s.validate_place("p", &p, &l).unwrap_err().field, "p.vision.descriptors");

    let mut p = place();
    p.lidar.keypoints = vec![1.0, 2.0, 3.0];
    assert_eq!(s.validate_place("p", &p, &l).unwrap_err().field, "p.lidar");

    let mut p = place();
    p.vision.superfeatures = vec![0.0; 3];
    assert_eq!(s.validate_place("p", &p, &l).unwrap_err().field, "p.vision.superfeatures");
}

#[test]
fn filter_composes_conditions() {
    let f = Filter {
        robots: vec!["a".into(), "b".into()],
        exclude_recent: Some(ExcludeRecent { robot_id: "a".into(), window_ns: 10 }),
        near: Some(Near { center: [0.0, 0.0, 0.0], radius_m: 5.0 }),
        ..Filter::default()
    };
    let key =
        |robot, stamp, x| PlaceKey { robot_id: robot, session_id: "", stamp_ns: stamp, position: Some([x, 0.0, 0.0]) };
    assert!(f.accepts(&key("a", 80, 1.0), 100));
    assert!(!f.accepts(&key("a", 95, 1.0), 100), "recent own place");
    assert!(f.accepts(&key("b", 95, 1.0), 100), "recent place of another robot");
    assert!(!f.accepts(&key("c", 10, 1.0), 100), "robot not listed");
    assert!(!f.accepts(&key("b", 10, 6.0), 100), "too far");
}

#[test]
fn unbounded_strings_and_filter_lists_are_refused_naming_the_field() {
    let mut s = schema();
    s.validate(&Limits::default()).unwrap();
    let l = Limits::default();
    let mut p = place();
    p.pose = Some(Pose { qw: 1.0, frame: "f".repeat(l.max_string_len + 1), ..Pose::default() });
    assert_eq!(s.validate_place("places[1]", &p, &l).unwrap_err().field, "places[1].pose.frame");

    let query = |filter: Filter| Query {
        min_seq: None,
        exact: false,
        ef_search: 0,
        record_closures: false,
        from_place: 0,
        image: Vec::new(),
        cloud: Default::default(),
        lidar_surface: None,
        channel: String::new(),
        vector: vec![1.0, 0.0, 0.0, 0.0],
        vision: LocalFeatures::default(),
        lidar: LocalFeatures::default(),
        k: 0,
        candidates: 0,
        rerank: Rerank::default(),
        modality: Modality::default(),
        filter,
        params: RerankParams::default(),
        stamp_ns: 0,
        seed: 0,
    };
    let many = vec!["r".to_string(); l.max_filter_values + 1];
    for (field, f) in [
        ("filter.robots", Filter { robots: many.clone(), ..Filter::default() }),
        ("filter.exclude_robots", Filter { exclude_robots: many.clone(), ..Filter::default() }),
        ("filter.sessions", Filter { sessions: many.clone(), ..Filter::default() }),
        ("filter.robots[1]", Filter { robots: vec!["a".into(), "b".repeat(300)], ..Filter::default() }),
    ] {
        assert_eq!(query(f).resolve(&s, &l).unwrap_err().field, field);
    }
    let ok = Filter { robots: vec!["r".into(); l.max_filter_values], ..Filter::default() };
    assert!(query(ok).resolve(&s, &l).is_ok(), "at the limit is fine");
}

#[test]
fn re_ranking_work_is_bounded_up_front() {
    let mut s = schema();
    s.validate(&Limits::default()).unwrap();
    let l = Limits { max_rerank_rows: 100, ..Limits::default() };
    let query = |rows: usize, candidates: usize| Query {
        min_seq: None,
        exact: false,
        ef_search: 0,
        record_closures: false,
        from_place: 0,
        image: Vec::new(),
        cloud: Default::default(),
        lidar_surface: None,
        channel: String::new(),
        vector: vec![1.0, 0.0, 0.0, 0.0],
        vision: LocalFeatures {
            keypoints: vec![1.0; 2 * rows],
            descriptors: vec![0.5; 3 * rows],
            ..LocalFeatures::default()
        },
        lidar: LocalFeatures::default(),
        k: 1,
        candidates,
        rerank: Rerank::Ransac,
        modality: Modality::Vision,
        filter: Filter::default(),
        params: RerankParams::default(),
        stamp_ns: 0,
        seed: 0,
    };
    let e = query(11, 10).resolve(&s, &l).unwrap_err();
    assert_eq!(e.field, "candidates");
    assert!(e.reason.contains("110") && e.reason.contains("max_rerank_rows"), "{}", e.reason);
    assert!(query(10, 10).resolve(&s, &l).is_ok(), "at the limit is fine");
    let global_only = Query { rerank: Rerank::None, ..query(11, 10) };
    assert!(global_only.resolve(&s, &l).is_ok(), "no re-ranking, no budget");
}

#[test]
fn encoder_declarations_take_onnx_tensor_names_and_refuse_what_cannot_work() {
    let l = Limits::default();
    let with = |edit: &dyn Fn(&mut MapSchema)| {
        let mut s = schema();
        s.channels[0].encoder = "vit".into();
        s.encoders = vec![Encoder {
            name: "vit".into(),
            model: "vit/vit_s14_tokens.onnx".into(),
            input: "input_image".into(),
            output: "/backbone/layernorm/Add_1_output_0".into(),
            width: 224,
            height: 224,
            pooling: Pooling::Gem,
            ..Encoder::default()
        }];
        edit(&mut s);
        s.validate(&l).map_err(|e| e.field)
    };
    assert_eq!(with(&|_| {}), Ok(()), "exporters' names, with '/' and digits, are fine");
    let refused = [
        (with(&|s| s.encoders[0].output = "a\nb".into()), "schema.encoders[0].output"),
        (with(&|s| s.encoders[0].input = String::new()), "schema.encoders[0].input"),
        (with(&|s| s.encoders[0].model = "../x.onnx".into()), "schema.encoders[0].model"),
        (with(&|s| s.encoders[0].width = 0), "schema.encoders[0].width"),
        (with(&|s| s.encoders[0].std = vec![1.0, 0.0, 1.0]), "schema.encoders[0].std"),
        (with(&|s| s.encoders[0].mean = vec![0.5]), "schema.encoders[0].mean"),
        (
            with(&|s| s.channels.push(Channel { encoder: "other".into(), ..Channel::new("b", 4, Metric::L2) })),
            "schema.channels[1].encoder",
        ),
        (
            with(&|s| {
                s.encoders[0].local_features = true;
                s.vision = LocalSchema::default();
            }),
            "schema.encoders[0].local_features",
        ),
    ];
    for (got, field) in refused {
        assert_eq!(got, Err(field.to_string()));
    }
}

#[test]
fn resolve_fixes_every_value_query_over_map_over_built_in() {
    let mut s = schema();
    s.channels.push(Channel {
        index: IndexSpec { kind: IndexKind::Hnsw, ..IndexSpec::default() },
        ..Channel::new("ann", 4, Metric::Cosine)
    });
    s.defaults.min_matches_vision = Some(7);
    s.defaults.threshold = Some(-0.5);
    s.validate(&Limits::default()).unwrap();
    let l = Limits::default();
    let q = |channel: &str, k: usize, ef_search: usize, params: RerankParams| Query {
        min_seq: None,
        exact: false,
        ef_search,
        record_closures: false,
        from_place: 0,
        image: Vec::new(),
        cloud: Default::default(),
        lidar_surface: None,
        channel: channel.into(),
        vector: vec![1.0, 0.0, 0.0, 0.0],
        vision: LocalFeatures::default(),
        lidar: LocalFeatures::default(),
        k,
        candidates: 0,
        rerank: Rerank::None,
        modality: Modality::default(),
        filter: Filter::default(),
        params,
        stamp_ns: 0,
        seed: 0,
    };
    // The default channel is the first (exact: no search width); built-in and map defaults.
    let r = q("", 0, 0, RerankParams::default()).resolve(&s, &l).unwrap();
    assert_eq!((r.channel, r.k, r.wanted, r.ef_search), (0, 5, 5, 0));
    assert_eq!((r.tuning.min_matches_vision, r.tuning.min_matches_lidar, r.tuning.threshold), (7, 40, -0.5));
    // The query wins over the map; an HNSW channel's ef_search (128) unless the query sets one.
    let mine = RerankParams { min_matches_vision: Some(3), threshold: Some(0.25), ..RerankParams::default() };
    let r = q("ann", 10, 0, mine).resolve(&s, &l).unwrap();
    assert_eq!((r.channel, r.ef_search, r.tuning.min_matches_vision, r.tuning.threshold), (1, 128, 3, 0.25));
    assert_eq!(q("ann", 10, 40, RerankParams::default()).resolve(&s, &l).unwrap().ef_search, 40);
    // Never narrower than the candidates it must return.
    assert_eq!(q("ann", 300, 40, RerankParams::default()).resolve(&s, &l).unwrap().ef_search, 300);
    // No threshold anywhere: never a match.
    s.defaults.threshold = None;
    assert_eq!(q("", 0, 0, RerankParams::default()).resolve(&s, &l).unwrap().tuning.threshold, f32::INFINITY);
}
