//! Every model value the wire carries reads back as it was written: the two halves of
//! each conversion (`convert.rs`, `convert_closures.rs`) are written field by field, and
//! these properties hold them to each other.

use super::*;
use crate::api::convert_closures::{closure, closure_out};
use crate::model::arbitrary;
use proptest::prelude::*;

proptest! {
    #![proptest_config(ProptestConfig { cases: 64, ..ProptestConfig::default() })]

    #[test]
    fn a_place_reads_back_as_it_was_sent(p in arbitrary::place()) {
        let mut back = place(place_out(p.clone()));
        // The server assigns seqs: what a client sends is ignored on the way in.
        prop_assert_eq!(back.seq, 0);
        back.seq = p.seq;
        prop_assert_eq!(back, p);
    }

    #[test]
    fn a_schema_reads_back_as_it_was_sent(s in arbitrary::schema()) {
        prop_assert_eq!(schema(Some(schema_out(&s))).unwrap(), s);
    }

    /// What a client may send of a closure reads back; what the server decides (id,
    /// seq, state, reason, gone) it never takes from a client.
    #[test]
    fn a_closure_reads_back_as_it_was_sent(c in arbitrary::closure()) {
        let sent = crate::model::Closure {
            from_place: c.from_place,
            to_place: c.to_place,
            transform: c.transform.clone(),
            covariance: c.covariance.clone(),
            inliers: c.inliers,
            source: c.source.clone(),
            ..Default::default()
        };
        prop_assert_eq!(closure(closure_out(c)), sent);
    }
}
