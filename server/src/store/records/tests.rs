//! Unit tests of `records.rs` and `place.rs`.
use super::place::{features, features_record};
use super::*;
use crate::model::{LocalFeatures, Place};
use prost::Message;

/// The layout these records had before: `repeated float` fields.
#[derive(Clone, PartialEq, prost::Message)]
struct OldFeaturesRecord {
    #[prost(float, repeated, tag = "1")]
    keypoints: Vec<f32>,
    #[prost(float, repeated, tag = "2")]
    descriptors: Vec<f32>,
    #[prost(float, repeated, tag = "3")]
    scores: Vec<f32>,
    #[prost(float, repeated, tag = "4")]
    superfeatures: Vec<f32>,
}

#[test]
fn features_read_the_same_as_the_old_repeated_float_layout() {
    let f = LocalFeatures {
        keypoints: vec![1.5, -2.25, 224.0, f32::MIN_POSITIVE],
        descriptors: (0..300).map(|i| (i as f32 * 0.37).sin()).collect(),
        scores: vec![],
        superfeatures: vec![0.0, -0.0, 1e30],
    };
    let old = OldFeaturesRecord {
        keypoints: f.keypoints.clone(),
        descriptors: f.descriptors.clone(),
        scores: f.scores.clone(),
        superfeatures: f.superfeatures.clone(),
    };
    let new = features_record(&f).unwrap();
    // Same bytes on disk both ways, so old maps read unchanged and new ones stay
    // readable by the old layout.
    assert_eq!(old.encode_to_vec(), new.encode_to_vec());
    let read = FeaturesRecord::decode(old.encode_to_vec().as_slice()).unwrap();
    let back = features(Some(read)).unwrap();
    assert_eq!(back.keypoints, f.keypoints);
    assert_eq!(back.descriptors, f.descriptors);
    assert!(back.scores.is_empty());
    assert_eq!(
        back.superfeatures.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
        f.superfeatures.iter().map(|x| x.to_bits()).collect::<Vec<_>>()
    );
}

#[test]
fn a_truncated_float_array_is_reported_not_dropped() {
    let r = FeaturesRecord { descriptors: vec![0; 10], ..Default::default() };
    let err = features(Some(r)).unwrap_err();
    assert!(err.contains("10 bytes"), "{err}");
}

proptest::proptest! {
    /// A damaged record on disk is an error the store names, never a panic: every
    /// record type decoded from arbitrary bytes, and turned into its model type.
    #[test]
    fn arbitrary_bytes_never_panic_the_record_decoders(b in proptest::collection::vec(proptest::num::u8::ANY, 0..256)) {
        if let Ok(r) = MapRecord::decode(b.as_slice()) {
            let _ = r.schema();
            let _ = r.into_stored(&HeaderRecord::default(), None);
        }
        if let Ok(r) = PlaceRecord::decode(b.as_slice()) {
            let _ = r.into_place();
        }
        if let Ok(r) = LocalRecord::decode(b.as_slice()) {
            let _ = r.fill(&mut Place::default());
        }
        if let Ok(r) = EventRecord::decode(b.as_slice()) {
            let _ = r.into_event(1);
        }
        let _ = HeaderRecord::decode(b.as_slice());
        let _ = RobotRecord::decode(b.as_slice());
    }
}

#[test]
fn a_map_stored_with_the_one_for_both_scoring_reads_it_for_the_kind_it_fits() {
    use crate::model::{Channel, LocalSchema, Metric, RerankParams, Scoring};
    let schema = MapSchema {
        closures: None,
        budget: None,
        encoders: Vec::new(),
        channels: vec![Channel::new("g", 4, Metric::Cosine)],
        vision: LocalSchema::default(),
        lidar: LocalSchema::default(),
        defaults: RerankParams::default(),
        lidar_encoders: Vec::new(),
    };
    let mut rec = MapRecord::new("m", &schema, 0);
    let both = |code| DefaultsRecord { scoring: Some(code), ..DefaultsRecord::default() };
    // What an older server wrote: only tag 8.
    for (code, ransac, sf) in [
        (1, Some(Scoring::Count), Some(Scoring::Count)),
        (2, Some(Scoring::Fused), None),
        (3, None, Some(Scoring::Normalized)),
    ] {
        rec.defaults = Some(both(code));
        let back = MapRecord::decode(rec.encode_to_vec().as_slice()).unwrap().schema().unwrap();
        assert_eq!((back.defaults.scoring_ransac, back.defaults.scoring_superfeatures), (ransac, sf), "code {code}");
        assert_eq!(back.defaults.scoring, None);
    }
    // New records keep both per-kind defaults.
    let both_kinds = MapSchema {
        closures: None,
        budget: None,
        defaults: RerankParams {
            scoring_ransac: Some(Scoring::Fused),
            scoring_superfeatures: Some(Scoring::Normalized),
            ..RerankParams::default()
        },
        ..schema
    };
    let rec = MapRecord::new("m", &both_kinds, 0);
    assert_eq!(MapRecord::decode(rec.encode_to_vec().as_slice()).unwrap().schema().unwrap(), both_kinds);
}

proptest::proptest! {
    #![proptest_config(proptest::prelude::ProptestConfig { cases: 64, ..Default::default() })]

    /// What the store writes of a place (its metadata and globals, its local features
    /// apart) reads back as the place, through the encoded bytes.
    #[test]
    fn a_place_reads_back_from_its_records(p in crate::model::arbitrary::place()) {
        let meta = PlaceRecord::decode(PlaceRecord::from_place(&p).encode_to_vec().as_slice()).unwrap();
        let mut back = meta.into_place();
        if let Some(local) = LocalRecord::from_place(&p) {
            LocalRecord::decode(local.encode_to_vec().as_slice()).unwrap().fill(&mut back).unwrap();
        }
        proptest::prop_assert_eq!(back, p);
    }

    #[test]
    fn a_schema_reads_back_from_its_map_record(s in crate::model::arbitrary::schema()) {
        let rec = MapRecord::decode(MapRecord::new("m", &s, 7).encode_to_vec().as_slice()).unwrap();
        proptest::prop_assert_eq!(rec.schema(), Some(s));
    }

    #[test]
    fn a_closure_reads_back_from_its_record(c in crate::model::arbitrary::closure()) {
        use crate::store::closure_records::ClosureRecord;
        let rec = ClosureRecord::decode(ClosureRecord::of(&c).encode_to_vec().as_slice()).unwrap();
        proptest::prop_assert_eq!(rec.closure(), Ok(c));
    }
}
