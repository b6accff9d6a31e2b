//! A history checker in the manner of Jepsen, for several placedb nodes on one store:
//! clients record every operation as it was invoked and how it ended (ok, fail, or
//! unknown: a timeout or a dropped connection, which may or may not have applied), and
//! the checker compares the history with what the nodes hold afterwards — each map
//! incarnation's event log, and every `Watch` stream each node served.
//!
//! Places carry a tag in their `robot_id` (`t<tag>`), which the log keeps for every
//! event (a deleted place's event still names its robot), so that each logged add can be
//! traced to the operation that sent it. Pure: it reads the records, nothing else.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::time::Duration;

/// How a recorded call ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    Ok,
    /// Definitely not applied (the server said so: invalid, exists, not found, refused).
    Fail,
    /// Applied or not: the answer was lost.
    Unknown,
}

#[derive(Clone, Debug)]
pub enum Op {
    /// An AddPlaces of places tagged `tags` (ids: 0 where the server assigns) under
    /// idempotency `key`; `ids` and `last_seq` as answered when ok.
    Add {
        key: String,
        tags: Vec<u64>,
        explicit: Vec<u64>,
        ids: Vec<u64>,
        last_seq: u64,
    },
    Delete {
        id: u64,
    },
    /// A query with `min_seq` for the place an acknowledged add of `tag` stored as `id`:
    /// whether the answer held it.
    Read {
        min_seq: u64,
        tag: u64,
        id: u64,
        found: bool,
    },
    /// A robot's token refused on `node`, `after` its revocation was acknowledged
    /// (a call, or an open stream ending).
    Refused {
        robot: String,
        node: usize,
        what: &'static str,
        after: Duration,
    },
}

#[derive(Clone, Debug)]
pub struct Entry {
    /// The map incarnation (phase) the call was made in.
    pub phase: usize,
    pub node: usize,
    pub outcome: Outcome,
    pub op: Op,
    /// The order invocations were made in (a global counter).
    pub invoked: u64,
    pub returned: u64,
}

/// One logged change as a node reports it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LogEvent {
    pub seq: u64,
    pub added: bool,
    pub id: u64,
    pub tag: u64,
}

/// What the nodes held of one map incarnation at the end of its phase.
#[derive(Clone, Debug, Default)]
pub struct Incarnation {
    pub phase: usize,
    pub uid: u64,
    pub log: Vec<LogEvent>,
    /// Every Watch stream served in the phase: (node, events in order received).
    pub watches: Vec<(usize, Vec<LogEvent>)>,
    /// (node, place count, last seq) each node reported at the end.
    pub heads: Vec<(usize, u64, u64)>,
}

/// The tag a place carries in its robot id.
pub fn robot_of(tag: u64) -> String {
    format!("t{tag}")
}

pub fn tag_of(robot_id: &str) -> Option<u64> {
    robot_id.strip_prefix('t')?.parse().ok()
}

/// Tags name their phase: `phase * PHASE_TAGS + n`.
pub const PHASE_TAGS: u64 = 1_000_000_000;

/// Every anomaly the history shows, in words (empty: none).
pub fn check(history: &[Entry], incarnations: &[Incarnation], revocation_bound: Duration) -> Vec<String> {
    let mut bad = Vec::new();
    for inc in incarnations {
        check_log(inc, &mut bad);
        let entries: Vec<&Entry> = history.iter().filter(|e| e.phase == inc.phase).collect();
        check_adds(inc, &entries, &mut bad);
        check_reads(&entries, &mut bad);
    }
    for e in history {
        if let Op::Refused { robot, node, what, after } = &e.op {
            if *after > revocation_bound {
                bad.push(format!("{robot} was refused by node {node} ({what}) {after:?} after its revocation, past {revocation_bound:?}"));
            }
        }
    }
    bad
}

/// The log is gapless and in order; each Watch stream is a prefix of it; the nodes agree
/// on the head; no event carries another phase's tag.
fn check_log(inc: &Incarnation, bad: &mut Vec<String>) {
    let p = inc.phase;
    for (i, e) in inc.log.iter().enumerate() {
        if e.seq != i as u64 + 1 {
            bad.push(format!("phase {p}: log position {i} holds seq {} (a gap or reorder)", e.seq));
            break;
        }
    }
    for e in &inc.log {
        if e.tag / PHASE_TAGS != p as u64 {
            bad.push(format!("phase {p}: seq {} carries tag {} of phase {}", e.seq, e.tag, e.tag / PHASE_TAGS));
        }
    }
    for (node, w) in &inc.watches {
        if w.len() > inc.log.len() || w[..] != inc.log[..w.len()] {
            let at = w.iter().zip(&inc.log).position(|(a, b)| a != b).unwrap_or(w.len().min(inc.log.len()));
            bad.push(format!(
                "phase {p}: node {node}'s Watch differs from the log at position {at}: {:?} vs {:?}",
                w.get(at),
                inc.log.get(at)
            ));
        }
    }
    let places = live_places(&inc.log).len() as u64;
    let last = inc.log.last().map_or(0, |e| e.seq);
    for &(node, count, seq) in &inc.heads {
        if (count, seq) != (places, last) {
            bad.push(format!(
                "phase {p}: node {node} holds {count} places at seq {seq}; the log says {places} at {last}"
            ));
        }
    }
}

/// Ids present after the whole log.
fn live_places(log: &[LogEvent]) -> HashSet<u64> {
    let mut live = HashSet::new();
    for e in log {
        if e.added {
            live.insert(e.id);
        } else {
            live.remove(&e.id);
        }
    }
    live
}

/// Every acknowledged add is in the log once, under the ids it was answered with;
/// none (acknowledged, failed or unknown) is applied twice; answers under one key agree.
fn check_adds(inc: &Incarnation, entries: &[&Entry], bad: &mut Vec<String>) {
    let p = inc.phase;
    let mut logged: HashMap<u64, Vec<u64>> = HashMap::new();
    for e in inc.log.iter().filter(|e| e.added) {
        logged.entry(e.tag).or_default().push(e.id);
    }
    for (tag, ids) in &logged {
        if ids.len() > 1 {
            bad.push(format!("phase {p}: tag {tag} was added {} times (ids {ids:?})", ids.len()));
        }
    }
    let mut by_key: BTreeMap<&str, Vec<&Vec<u64>>> = BTreeMap::new();
    let mut sent = HashSet::new();
    for e in entries {
        let Op::Add { key, tags, explicit, ids, .. } = &e.op else { continue };
        sent.extend(tags.iter().copied());
        match e.outcome {
            Outcome::Ok => {
                by_key.entry(key).or_default().push(ids);
                for (i, tag) in tags.iter().enumerate() {
                    match logged.get(tag) {
                        None => {
                            bad.push(format!("phase {p}: acknowledged add of tag {tag} (key {key}) is not in the log"))
                        }
                        Some(l) if l[0] != ids[i] => bad
                            .push(format!("phase {p}: tag {tag} was answered as id {} but logged as {}", ids[i], l[0])),
                        Some(_) => {}
                    }
                    if explicit[i] != 0 && explicit[i] != ids[i] {
                        bad.push(format!("phase {p}: explicit id {} came back as {}", explicit[i], ids[i]));
                    }
                }
            }
            Outcome::Fail => {
                // This try was refused: the batch may only be in the log if another try
                // under the key was acknowledged or lost its answer.
                let other_try = entries
                    .iter()
                    .any(|o| matches!(&o.op, Op::Add { key: k, .. } if k == key) && o.outcome != Outcome::Fail);
                for tag in tags.iter().filter(|t| logged.contains_key(t) && !other_try) {
                    bad.push(format!("phase {p}: the refused add of tag {tag} (key {key}) was applied"));
                }
            }
            Outcome::Unknown => {}
        }
    }
    for (key, answers) in by_key {
        if answers.windows(2).any(|w| w[0] != w[1]) {
            bad.push(format!("phase {p}: key {key} was answered with different ids: {answers:?}"));
        }
    }
    for tag in logged.keys().filter(|t| !sent.contains(t)) {
        bad.push(format!("phase {p}: the log holds tag {tag}, which no client of this phase sent"));
    }
}

/// A `min_seq` read of an acknowledged add finds it unless a delete of it was invoked
/// before the read returned.
fn check_reads(entries: &[&Entry], bad: &mut Vec<String>) {
    for e in entries.iter().filter(|e| e.outcome == Outcome::Ok) {
        let Op::Read { min_seq, tag, id, found } = &e.op else { continue };
        let deleted =
            entries.iter().any(|d| matches!(d.op, Op::Delete { id: x } if x == *id) && d.invoked < e.returned);
        if !found && !deleted {
            bad.push(format!(
                "phase {}: node {} answered a min_seq {min_seq} query without place {id} (tag {tag}) added at or before it",
                e.phase, e.node
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(seq: u64, added: bool, id: u64, tag: u64) -> LogEvent {
        LogEvent { seq, added, id, tag }
    }

    fn add(key: &str, tag: u64, id: u64, outcome: Outcome) -> Entry {
        let op = Op::Add { key: key.into(), tags: vec![tag], explicit: vec![0], ids: vec![id], last_seq: 1 };
        Entry { phase: 0, node: 0, outcome, op, invoked: 0, returned: 1 }
    }

    fn inc(log: Vec<LogEvent>) -> Incarnation {
        let watches = vec![(0, log[..1].to_vec())];
        Incarnation { phase: 0, uid: 1, log, watches, heads: vec![] }
    }

    #[test]
    fn a_clean_history_has_no_anomaly() {
        let h = [add("k1", 1, 10, Outcome::Ok), add("k2", 2, 11, Outcome::Unknown)];
        let i = inc(vec![ev(1, true, 10, 1), ev(2, true, 11, 2), ev(3, false, 10, 1)]);
        assert_eq!(check(&h, &[i], Duration::from_secs(1)), Vec::<String>::new());
    }

    #[test]
    fn each_kind_of_anomaly_is_found() {
        let h = [
            add("k1", 1, 10, Outcome::Ok),
            add("k2", 2, 11, Outcome::Ok),
            add("k3", 3, 12, Outcome::Fail),
            Entry {
                phase: 0,
                node: 1,
                outcome: Outcome::Ok,
                op: Op::Read { min_seq: 1, tag: 1, id: 10, found: false },
                invoked: 2,
                returned: 3,
            },
        ];
        // Tag 1 twice, tag 2 missing, tag 3 applied though refused, a gap at seq 3.
        let mut i = inc(vec![ev(1, true, 10, 1), ev(2, true, 13, 1), ev(4, true, 12, 3)]);
        i.watches.push((1, vec![ev(2, true, 13, 1)]));
        let found = check(&h, &[i], Duration::from_secs(1)).join("\n");
        for want in [
            "added 2 times",
            "tag 2 (key k2) is not in the log",
            "refused add of tag 3",
            "gap",
            "Watch differs",
            "without place 10",
        ] {
            assert!(found.contains(want), "{want:?} not in:\n{found}");
        }
    }
}
