//! The bandwidth budget (docs/budget.md): Localize's keyframes on a map with a budget
//! offer their global hits as candidate pairs; each period the server chooses pairs to
//! verify (`verify::budget::select`), asks the robots on their open streams for the
//! deferred local features the chosen pairs need, and verifies a pair once both ends
//! have them (`budget_verify.rs`).
//!
//! All of it is the serving node's memory (`BudgetBook`, a leaf lock): places and
//! uploads are stored writes, the pool and the requests are not.

use super::budget_wins::{Cand, Wins};
use super::live::LiveMap;
use super::{Engine, Result};
use crate::model::{Budget, Closure, ClosureState, Hit, Modality, Query};
use crate::sync::Locked;
use placedb_verify::budget::{self as sel, Candidate, Limits, SuccessModel, PRIOR_WEIGHT};
use std::collections::{HashMap, HashSet, VecDeque};
use std::sync::Arc;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;

/// Candidate pairs kept per map (the oldest go first).
pub const MAX_POOL: usize = 20_000;
/// Verified outcomes the success model is fitted to, newest kept: a map's early
/// periods (nothing revisited yet, every pair fails) must not outweigh what comes later.
const MAX_HISTORY: usize = 1_000;
/// A keyframe's local features, before the map's first upload says otherwise.
const DEFAULT_KEYFRAME_BYTES: u64 = 64 * 1024;
/// How much more a pair that would join two unconnected robot components is worth.
const JOIN_WEIGHT: f64 = 4.0;
/// A pair less likely than this to verify is not worth a thin link's bytes.
pub const MIN_P: f64 = 0.05;

/// A request for local features not answered within this long is dropped.
pub fn answer_timeout(b: &Budget) -> Duration {
    (3 * b.period()).max(Duration::from_secs(5))
}

/// Stream numbers, unique in the process (a map deleted and created again keeps none).
static NEXT_STREAM: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);
/// Pairs chosen in one period at most, whatever the map's robots.
const MAX_PAIRS_PER_PERIOD: usize = 1_000;

/// What the budget sends a robot on its open Localize stream.
#[derive(Debug)]
pub enum Push {
    /// Places of this robot whose local features the server wants, and which part.
    Wanted(Vec<(u64, Modality)>),
    /// A chosen pair verified: the keyframe it is about, the hit, the closures it made.
    Verified { for_place: u64, hits: Vec<Hit>, closures: Vec<Closure> },
}

struct Chosen {
    cand: Cand,
    /// Places whose features are still to arrive.
    waiting: Vec<u64>,
}

/// Counters since start, for `/metrics`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct BudgetCounts {
    pub verified: u64,
    pub succeeded: u64,
    pub asked: u64,
    pub dropped: u64,
}

#[derive(Default)]
pub struct BudgetBook {
    pool: VecDeque<Cand>,
    /// Pairs in the pool or chosen (so a pair is offered once while it waits); a pair
    /// leaves when verified, dropped or evicted, so this stays as small as the pool.
    pairs: HashSet<(u64, u64)>,
    chosen: Vec<Chosen>,
    /// Outstanding requests: place → (its robot, when asked).
    asked: HashMap<u64, (Arc<str>, Instant)>,
    /// Deferred places whose features arrived since start.
    uploaded: HashSet<u64>,
    /// Each robot's open stream: (stream number, sender).
    /// Newest last: a robot's pushes go to its newest open stream.
    streams: HashMap<Arc<str>, Vec<(u64, mpsc::UnboundedSender<Push>)>>,
    history: VecDeque<(f32, bool)>,
    model: SuccessModel,
    /// Bytes and count of uploads, for the size estimate.
    uploads: (u64, u64),
    wins: Wins,
    /// Upload bytes each robot may still be asked for (a token bucket).
    credit: HashMap<Arc<str>, f64>,
    last_period: Option<Instant>,
    pub counts: BudgetCounts,
}

/// What a request asks for: every part the map has. A place is deferred as a whole, so
/// its upload must serve every later pair, whichever modality that pair verifies.
fn all_parts(live: &LiveMap) -> Modality {
    match (live.schema.vision.descriptor_dim > 0, live.schema.lidar.descriptor_dim > 0) {
        (true, false) => Modality::Vision,
        (false, true) => Modality::Lidar,
        _ => Modality::Both,
    }
}

/// `live`'s budget state: a leaf lock, nothing else is taken while it is held.
pub(super) fn book(live: &LiveMap) -> std::sync::MutexGuard<'_, BudgetBook> {
    live.feature::<BudgetBook>().locked()
}

impl BudgetBook {
    fn push(&mut self, robot: &str, p: Push) {
        let Some(list) = self.streams.get_mut(robot) else { return };
        list.retain(|(_, tx)| !tx.is_closed());
        if let Some((_, tx)) = list.last() {
            let _ = tx.send(p);
        }
        if list.is_empty() {
            self.streams.remove(robot);
        }
    }

    fn estimate(&self) -> u64 {
        self.uploads.0.checked_div(self.uploads.1).unwrap_or(DEFAULT_KEYFRAME_BYTES)
    }

    fn missing(&self, place: u64, needed: bool) -> bool {
        needed && !self.uploaded.contains(&place)
    }

    /// Drops requests older than `timeout` and the chosen pairs that waited on them.
    fn expire(&mut self, now: Instant, timeout: Duration) {
        let late: HashSet<u64> =
            self.asked.iter().filter(|(_, (_, at))| now.duration_since(*at) > timeout).map(|(&p, _)| p).collect();
        if late.is_empty() {
            return;
        }
        self.counts.dropped += late.len() as u64;
        self.asked.retain(|p, _| !late.contains(p));
        let (gone, kept): (Vec<Chosen>, Vec<Chosen>) =
            std::mem::take(&mut self.chosen).into_iter().partition(|c| c.waiting.iter().any(|w| late.contains(w)));
        gone.iter().for_each(|c| self.forget(&c.cand));
        self.chosen = kept;
    }

    /// A chosen pair is done with (verified, dropped, or one of its places deleted).
    pub(super) fn forget(&mut self, c: &Cand) {
        self.pairs.remove(&(c.q, c.h));
    }

    /// One period's choice: asks for what the chosen pairs need; returns those ready now.
    fn select(&mut self, b: &Budget, joined: &[(Arc<str>, Arc<str>)], modality: Modality, now: Instant) -> Vec<Cand> {
        // The prior's scale: twice the median distance of the candidates (any metric).
        let mut ds: Vec<f32> = self.pool.iter().map(|c| c.distance).filter(|d| d.is_finite()).collect();
        let scale = if ds.is_empty() {
            2.0
        } else {
            let mid = ds.len() / 2;
            2.0 * *ds.select_nth_unstable_by(mid, f32::total_cmp).1
        };
        self.model = SuccessModel::fit(&self.history.iter().copied().collect::<Vec<_>>(), scale);
        let mut index: HashMap<Arc<str>, u32> = HashMap::new();
        let id = |r: &Arc<str>, index: &mut HashMap<Arc<str>, u32>| {
            let n = index.len() as u32;
            *index.entry(r.clone()).or_insert(n)
        };
        // Robots joined by accepted closures share a component (union-find).
        let mut parent: Vec<u32> = Vec::new();
        fn root(parent: &mut [u32], mut x: u32) -> u32 {
            while parent[x as usize] != x {
                parent[x as usize] = parent[parent[x as usize] as usize];
                x = parent[x as usize];
            }
            x
        }
        let grow = |parent: &mut Vec<u32>, n: u32| (parent.len() as u32..=n).for_each(|i| parent.push(i));
        for (a, b) in joined {
            let (ia, ib) = (id(a, &mut index), id(b, &mut index));
            grow(&mut parent, ia.max(ib));
            let (ra, rb) = (root(&mut parent, ia), root(&mut parent, ib));
            parent[ra as usize] = rb;
        }
        let est = self.estimate();
        let mut slots: Vec<usize> = Vec::new();
        let mut cands: Vec<Candidate> = Vec::new();
        let mut low: Option<(f64, (usize, Candidate))> = None;
        let mut query_robots: HashSet<Arc<str>> = HashSet::new();
        for (i, c) in self.pool.iter().enumerate() {
            let reachable = |place: u64, robot: &Arc<str>, need: bool| {
                !self.missing(place, need) || self.asked.contains_key(&place) || self.streams.contains_key(robot)
            };
            if !reachable(c.q, &c.robot_q, c.need_q) || !reachable(c.h, &c.robot_h, c.need_h) {
                continue;
            }
            let cost = |place: u64, need: bool| {
                if self.missing(place, need) && !self.asked.contains_key(&place) {
                    est
                } else {
                    0
                }
            };
            let cold = self.model.p(c.distance);
            // Revisits come in runs: next to a verified pair of the same robots, the rate
            // such pairs have verified at (shrunk towards the distance model's).
            let p = if self.wins.near(c) {
                let (s, n) = self.wins.rate;
                (s + PRIOR_WEIGHT * cold) / (n + PRIOR_WEIGHT)
            } else {
                cold
            };
            if p < MIN_P && low.is_some_and(|(lp, _)| lp >= p) {
                continue;
            }
            let (ra, rb) = (id(&c.robot_q, &mut index), id(&c.robot_h, &mut index));
            grow(&mut parent, ra.max(rb));
            let cand = Candidate {
                a: c.q,
                b: c.h,
                robot_a: ra,
                robot_b: rb,
                comp_a: root(&mut parent, ra),
                comp_b: root(&mut parent, rb),
                p,
                cost_a: cost(c.q, c.need_q),
                cost_b: cost(c.h, c.need_h),
            };
            if p < MIN_P {
                low = Some((p, (i, cand)));
                continue;
            }
            query_robots.insert(c.robot_q.clone());
            cands.push(cand);
            slots.push(i);
        }
        // Nothing worth a link's bytes: the likeliest pair still goes, so that a map
        // whose every pair failed so far (no revisit yet) keeps learning.
        if let (true, Some((_, (i, cand)))) = (cands.is_empty(), low) {
            query_robots.insert(self.pool[i].robot_q.clone());
            cands.push(cand);
            slots.push(i);
        }
        // Per robot, a bucket of upload bytes: each period adds uplink_bytes_per_s ×
        // period_s, up to ten periods' worth (at least two keyframes), so a link slower
        // than one keyframe per period still gets one now and then.
        let mut names: Vec<Arc<str>> = vec![Arc::from(""); index.len()];
        index.iter().for_each(|(r, &n)| names[n as usize] = r.clone());
        let bytes = names
            .iter()
            .map(|r| match b.uplink_bytes_per_s {
                0 => u64::MAX,
                bps => {
                    let fill = bps as f64 * b.period().as_secs_f64();
                    let cap = (10.0 * fill).max(2.0 * est as f64);
                    let credit = self.credit.entry(r.clone()).or_insert(0.0);
                    *credit = (*credit + fill).min(cap);
                    *credit as u64
                }
            })
            .collect();
        let pairs = (b.verifications_per_period as usize * query_robots.len()).min(MAX_PAIRS_PER_PERIOD);
        let limits = Limits { pairs, bytes };
        let picked = sel::select(&cands, &limits, JOIN_WEIGHT);
        let mut take: Vec<usize> = picked.iter().map(|&k| slots[k]).collect();
        take.sort_unstable();
        let mut chosen = Vec::with_capacity(take.len());
        for i in take.into_iter().rev() {
            chosen.extend(self.pool.remove(i));
        }
        let mut wanted: HashMap<Arc<str>, Vec<(u64, Modality)>> = HashMap::new();
        let mut ready = Vec::new();
        for mut c in chosen {
            c.near = self.wins.near(&c);
            let mut waiting = Vec::new();
            for (place, robot, need) in [(c.q, &c.robot_q, c.need_q), (c.h, &c.robot_h, c.need_h)] {
                if !self.missing(place, need) {
                    continue;
                }
                waiting.push(place);
                if let std::collections::hash_map::Entry::Vacant(slot) = self.asked.entry(place) {
                    slot.insert((robot.clone(), now));
                    self.counts.asked += 1;
                    if let Some(credit) = self.credit.get_mut(robot) {
                        *credit = (*credit - est as f64).max(0.0);
                    }
                    wanted.entry(robot.clone()).or_default().push((place, modality));
                }
            }
            if waiting.is_empty() {
                ready.push(c);
            } else {
                self.chosen.push(Chosen { cand: c, waiting });
            }
        }
        for (robot, list) in wanted {
            self.push(&robot, Push::Wanted(list));
        }
        ready
    }

    /// Features of `ids` arrived: the chosen pairs they complete.
    /// `stored` of them were uploaded now, `bytes` in all (the size estimate).
    fn arrived(&mut self, ids: &[u64], stored: usize, bytes: u64) -> Vec<Cand> {
        self.uploads.0 += bytes;
        self.uploads.1 += stored as u64;
        for id in ids {
            self.uploaded.insert(*id);
            self.asked.remove(id);
        }
        let mut ready = Vec::new();
        let mut left = Vec::with_capacity(self.chosen.len());
        for mut c in std::mem::take(&mut self.chosen) {
            c.waiting.retain(|w| !ids.contains(w));
            if c.waiting.is_empty() {
                ready.push(c.cand);
            } else {
                left.push(c);
            }
        }
        self.chosen = left;
        ready
    }

    /// A verified pair's outcome: learnt from, and sent to the keyframe's robot.
    pub(super) fn outcome(&mut self, c: &Cand, hits: Vec<Hit>, closures: Vec<Closure>) {
        self.forget(c);
        let ok = hits.first().is_some_and(|h| h.is_match);
        self.counts.verified += 1;
        self.counts.succeeded += u64::from(ok);
        if c.near {
            self.wins.rate.0 += f64::from(u8::from(ok));
            self.wins.rate.1 += 1.0;
        } else {
            // The distance model describes pairs with no verified neighbour.
            self.history.push_back((c.distance, ok));
            if self.history.len() > MAX_HISTORY {
                self.history.pop_front();
            }
        }
        if ok {
            self.wins.add(c);
        }
        self.push(&c.robot_q, Push::Verified { for_place: c.q, hits, closures });
    }
}

impl Engine {
    /// The map's bandwidth budget, if its schema sets one.
    pub fn budget_of(&self, map: &str) -> Result<Option<Budget>> {
        Ok(self.map(map)?.schema.budget.clone())
    }

    /// Opens `robot`'s mailbox on a map with a budget (a newer stream of the same robot
    /// takes it over); `None` when the map has no budget.
    pub fn budget_attach(&self, map: &str, robot: &str) -> Result<Option<(u64, mpsc::UnboundedReceiver<Push>)>> {
        let live = self.map(map)?;
        if live.schema.budget.is_none() {
            return Ok(None);
        }
        let (tx, rx) = mpsc::unbounded_channel();
        let n = NEXT_STREAM.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let robot: Arc<str> = robot.into();
        let mut book = book(&live);
        // Requests still open for this robot (it reconnected): asked again on this stream.
        let open: Vec<u64> = book.asked.iter().filter(|(_, (r, _))| *r == robot).map(|(&p, _)| p).collect();
        if !open.is_empty() {
            let _ = tx.send(Push::Wanted(open.into_iter().map(|p| (p, all_parts(&live))).collect()));
        }
        book.streams.entry(robot).or_default().push((n, tx));
        Ok(Some((n, rx)))
    }

    /// Closes the mailbox opened as `stream` (not a newer one of the same robot).
    pub fn budget_detach(&self, map: &str, robot: &str, stream: u64) {
        if let Ok(live) = self.map(map) {
            let mut book = book(&live);
            if let Some(list) = book.streams.get_mut(robot) {
                list.retain(|(n, _)| *n != stream);
                if list.is_empty() {
                    book.streams.remove(robot);
                }
            }
        }
    }

    /// A keyframe's global hits become candidate pairs.
    /// `template`: the keyframe's query settings (`Query::settings`), for verifying them.
    pub fn budget_offer(&self, map: &str, q: u64, hits: &[Hit], template: Query, record: bool) -> Result<()> {
        let live = self.map(map)?;
        let template = Arc::new(template);
        let cands: Vec<Cand> = {
            let st = live.read();
            let Some(qm) = st.places.get(&q) else { return Ok(()) };
            hits.iter()
                .filter(|h| h.place_id != q)
                .filter_map(|h| {
                    let hm = st.places.get(&h.place_id)?;
                    Some(Cand {
                        q,
                        h: h.place_id,
                        robot_q: qm.robot_id.clone(),
                        robot_h: hm.robot_id.clone(),
                        distance: h.global_distance,
                        need_q: qm.locals_deferred,
                        need_h: hm.locals_deferred,
                        stamp_q: qm.stamp_ns,
                        stamp_h: hm.stamp_ns,
                        near: false,
                        template: template.clone(),
                        record,
                    })
                })
                .collect()
        };
        let mut book = book(&live);
        for c in cands {
            if !book.pairs.contains(&(c.h, c.q)) && book.pairs.insert((c.q, c.h)) {
                book.pool.push_back(c);
            }
        }
        while book.pool.len() > MAX_POOL {
            if let Some(old) = book.pool.pop_front() {
                book.pairs.remove(&(old.q, old.h));
            }
        }
        Ok(())
    }

    /// Runs the period's choice when one is due: drops unanswered requests, chooses,
    /// asks, and verifies the chosen pairs that need nothing more.
    pub fn budget_tick(&self, map: &str) -> Result<()> {
        let live = self.map(map)?;
        let Some(b) = live.schema.budget.clone() else { return Ok(()) };
        let now = Instant::now();
        {
            let mut book = book(&live);
            if book.last_period.is_some_and(|t| now.duration_since(t) < b.period()) {
                return Ok(());
            }
            book.last_period = Some(now);
        }
        let joined = joined_robots(&live);
        let ready = {
            let mut book = book(&live);
            book.expire(now, answer_timeout(&b));
            book.select(&b, &joined, all_parts(&live), now)
        };
        self.verify_ready(&live, ready);
        Ok(())
    }

    /// Deferred features arrived for `ids` (stored): verifies the pairs they complete.
    pub(super) fn budget_arrived(&self, live: &Arc<LiveMap>, ids: &[u64], stored: usize, bytes: u64) {
        let ready = book(live).arrived(ids, stored, bytes);
        self.verify_ready(live, ready);
    }

    /// Counters of every map with a budget, for `/metrics`.
    pub fn budget_counts(&self) -> Vec<(String, BudgetCounts)> {
        self.list_maps()
            .into_iter()
            .filter_map(|m| {
                let live = self.map(&m.name).ok()?;
                live.schema.budget.as_ref()?;
                let counts = book(&live).counts;
                Some((m.name, counts))
            })
            .collect()
    }
}

/// Robot pairs joined by an accepted closure (closures, then state: the map's order).
fn joined_robots(live: &LiveMap) -> Vec<(Arc<str>, Arc<str>)> {
    let ends: Vec<(u64, u64)> = super::closures::closure_book(live)
        .closures
        .values()
        .filter(|c| c.state == ClosureState::Accepted && !c.gone)
        .map(|c| (c.from_place, c.to_place))
        .collect();
    let st = live.read();
    ends.iter()
        .filter_map(|(a, b)| Some((st.places.get(a)?.robot_id.clone(), st.places.get(b)?.robot_id.clone())))
        .collect()
}
