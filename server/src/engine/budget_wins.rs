//! The budget's memory of verified pairs: revisits come in runs, so a candidate next to
//! a verified pair of the same two robots (both stamps within `NEAR_NS`) is priced at the
//! rate such candidates have verified at, not by its global distance alone.

use crate::model::Query;
use std::collections::{HashMap, VecDeque};
use std::sync::Arc;

/// A candidate pair: a Localize keyframe `q` and one of its global hits `h`.
#[derive(Clone)]
pub(super) struct Cand {
    pub q: u64,
    pub h: u64,
    pub robot_q: Arc<str>,
    pub robot_h: Arc<str>,
    pub distance: f32,
    pub need_q: bool,
    pub need_h: bool,
    pub stamp_q: i64,
    pub stamp_h: i64,
    /// Chosen next to an earlier verified pair of the same robots (`Wins::near`).
    pub near: bool,
    /// The keyframe's query, without its descriptors: how the pair is verified.
    pub template: Arc<Query>,
    pub record: bool,
}

/// Two robots, in a fixed order.
type RobotPair = (Arc<str>, Arc<str>);

/// Stamps within this of a verified pair's (both ends, same robots) make a pair "near".
const NEAR_NS: u64 = 5_000_000_000;
/// Verified pairs remembered per robot pair.
const WINS_PER_PAIR: usize = 256;

/// Verified pairs by robot pair, newest last, and how pairs chosen next to one verified.
#[derive(Default)]
pub(super) struct Wins {
    by_robots: HashMap<RobotPair, VecDeque<(i64, i64)>>,
    /// (verified, tried) of pairs chosen near a verified one.
    pub rate: (f64, f64),
}

impl Wins {
    /// The robot pair in a fixed order, with the stamps in the same order.
    fn key(c: &Cand) -> (RobotPair, (i64, i64)) {
        if c.robot_q <= c.robot_h {
            ((c.robot_q.clone(), c.robot_h.clone()), (c.stamp_q, c.stamp_h))
        } else {
            ((c.robot_h.clone(), c.robot_q.clone()), (c.stamp_h, c.stamp_q))
        }
    }

    pub fn add(&mut self, c: &Cand) {
        let (k, st) = Wins::key(c);
        let list = self.by_robots.entry(k).or_default();
        list.push_back(st);
        if list.len() > WINS_PER_PAIR {
            list.pop_front();
        }
    }

    pub fn near(&self, c: &Cand) -> bool {
        let (k, (a, b)) = Wins::key(c);
        self.by_robots
            .get(&k)
            .is_some_and(|l| l.iter().any(|&(x, y)| x.abs_diff(a) <= NEAR_NS && y.abs_diff(b) <= NEAR_NS))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cand(rq: &str, sq: i64, rh: &str, sh: i64) -> Cand {
        Cand {
            q: 1,
            h: 2,
            robot_q: rq.into(),
            robot_h: rh.into(),
            distance: 0.5,
            need_q: false,
            need_h: false,
            stamp_q: sq * 1_000_000_000,
            stamp_h: sh * 1_000_000_000,
            near: false,
            template: Default::default(),
            record: false,
        }
    }

    #[test]
    fn a_pair_is_near_a_verified_one_of_the_same_robots_within_five_seconds_at_both_ends() {
        let mut w = Wins::default();
        w.add(&cand("a", 100, "b", 40));
        assert!(w.near(&cand("a", 104, "b", 36)));
        assert!(w.near(&cand("b", 44, "a", 96)), "either robot may be the keyframe's");
        assert!(!w.near(&cand("a", 106, "b", 40)), "6 s later at one end");
        assert!(!w.near(&cand("a", 100, "c", 40)), "another robot");
    }
}
