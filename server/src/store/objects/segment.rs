//! Where local features sit in a bucket, as pure functions: the object names, a batch's
//! segment (the places' encoded `LocalRecord`s back to back, each one ranged GET), and
//! which listed objects housekeeping may delete.
//!
//! Layout under the `--objects` prefix: `maps/<uid as 16 hex>/<segment>`. The map's
//! incarnation (not its name) is the folder, so a map deleted and created again never
//! shares objects with its old self, and a whole folder goes when its incarnation does.
//! A segment's name is 32 random hex digits plus `.seg`, and it is put with
//! `If-None-Match: *`, so no object is ever overwritten. The catalog (redb or
//! PostgreSQL) holds each place's `(segment, offset, len)`: that is the segment's index.

/// The folder of every map's segments, under the prefix (what housekeeping lists).
pub fn maps_folder(prefix: &str) -> String {
    join(prefix, "maps/")
}

/// The folder of one map incarnation's segments, under the prefix.
pub fn map_folder(prefix: &str, uid: u64) -> String {
    join(prefix, &format!("maps/{uid:016x}"))
}

/// The full object name of a segment of that map.
pub fn object_name(prefix: &str, uid: u64, segment: &str) -> String {
    format!("{}/{segment}", map_folder(prefix, uid))
}

fn join(prefix: &str, rest: &str) -> String {
    match prefix.trim_matches('/') {
        "" => rest.to_string(),
        p => format!("{p}/{rest}"),
    }
}

/// A fresh, unique segment name.
pub fn new_segment_name() -> String {
    format!("{:016x}{:016x}.seg", rand::random::<u64>(), rand::random::<u64>())
}

/// What a listed object is, read from its name: a segment of a map incarnation, or
/// something placedb did not write (left alone).
#[derive(Debug, PartialEq, Eq)]
pub enum Listed<'a> {
    Segment { uid: u64, segment: &'a str },
    Other,
}

/// Reads a listed object's name (the full name, prefix included).
pub fn parse<'a>(prefix: &str, name: &'a str) -> Listed<'a> {
    let root = maps_folder(prefix);
    let Some(rest) = name.strip_prefix(root.as_str()) else { return Listed::Other };
    let Some((uid, segment)) = rest.split_once('/') else { return Listed::Other };
    // Only names this module wrote: exactly 16 hex digits.
    let uid = match u64::from_str_radix(uid, 16) {
        Ok(n) if uid.len() == 16 => n,
        _ => return Listed::Other,
    };
    if segment.contains('/') || !segment.ends_with(".seg") {
        return Listed::Other;
    }
    Listed::Segment { uid, segment }
}

/// One batch's segment: the records in order, and the byte range of each.
pub fn pack(records: &[Vec<u8>]) -> (Vec<u8>, Vec<(u64, u32)>) {
    let mut body = Vec::with_capacity(records.iter().map(Vec::len).sum());
    let mut ranges = Vec::with_capacity(records.len());
    for r in records {
        ranges.push((body.len() as u64, r.len() as u32));
        body.extend_from_slice(r);
    }
    (body, ranges)
}

/// Whether housekeeping deletes a listed segment: no committed place references it, no
/// batch of this node is about to commit it, and it is older than the grace period (a
/// batch of another node may still commit a younger one; `ObjectsStore` refuses to commit
/// a segment put more than half the grace ago, so an older one never gains a reference).
pub fn collectable(referenced: bool, pending: bool, age: std::time::Duration, grace: std::time::Duration) -> bool {
    !referenced && !pending && age >= grace
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_foreign_objects_are_left_alone() {
        for prefix in ["", "fleet/a", "/fleet/a/"] {
            let seg = new_segment_name();
            let name = object_name(prefix, 0xabc, &seg);
            assert_eq!(parse(prefix, &name), Listed::Segment { uid: 0xabc, segment: &seg }, "{name}");
            assert_eq!(parse(prefix, &format!("{name}.tmp")), Listed::Other);
            assert_eq!(parse(prefix, &format!("{}/x/{seg}", map_folder(prefix, 1))), Listed::Other);
        }
        assert_eq!(parse("p", "p/maps/xyz/a.seg"), Listed::Other);
        assert_eq!(parse("p", "q/maps/0000000000000001/a.seg"), Listed::Other);
        assert_ne!(new_segment_name(), new_segment_name());
    }

    #[test]
    fn a_packed_segment_gives_back_each_record_by_its_range() {
        let records = vec![vec![1u8, 2, 3], Vec::new(), vec![9; 1000]];
        let (body, ranges) = pack(&records);
        for (r, (off, len)) in records.iter().zip(&ranges) {
            assert_eq!(&body[*off as usize..*off as usize + *len as usize], r.as_slice());
        }
        assert_eq!(body.len(), 1003);
    }

    #[test]
    fn only_old_unreferenced_idle_segments_are_collected() {
        let (g, old, young) =
            (std::time::Duration::from_secs(60), std::time::Duration::from_secs(61), std::time::Duration::from_secs(5));
        assert!(collectable(false, false, old, g));
        assert!(!collectable(true, false, old, g), "referenced");
        assert!(!collectable(false, true, old, g), "a batch of this node may commit it");
        assert!(!collectable(false, false, young, g), "a batch of another node may commit it");
    }
}
