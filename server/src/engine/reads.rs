//! The read path: single places, listings, stats, and queries (retrieve with filters
//! inside the scan → fetch local features → re-rank → decide).

use super::{rerank, Engine, Error, Result, Stop};
use crate::model::{Hit, MapStats, Place, PlaceSummary, Query, QueryResult, Rerank, Resolved, Timing};
use std::sync::OnceLock;
use std::time::Instant;

/// The query plan's one rule: a `near` filter scans only the places the spatial index
/// finds inside its ball when those are at most this share of the map. Past it the
/// contiguous, vectorised, parallel full scan beats looking rows up by id.
pub(crate) const SPATIAL_MAX_SHARE: f64 = 0.10;

/// [`SPATIAL_MAX_SHARE`], or `PLACEDB_SPATIAL_MAX_SHARE` from the environment: 0 turns
/// the spatial path off, which is how the benchmark measures the full scan it replaces.
fn spatial_max_share() -> f64 {
    static SHARE: OnceLock<f64> = OnceLock::new();
    *SHARE.get_or_init(|| {
        std::env::var("PLACEDB_SPATIAL_MAX_SHARE")
            .ok()
            .and_then(|v| v.parse::<f64>().ok())
            .filter(|v| (0.0..=1.0).contains(v))
            .unwrap_or(SPATIAL_MAX_SHARE)
    })
}

/// An HNSW channel answers from its graph while at most this many rows are unlinked
/// (each ANN query scans them exactly); past it, as while the graph is first built, the
/// exact scan answers.
pub(crate) const ANN_MAX_TAIL: usize = 16_384;

/// Below this estimated share of eligible places a filtered graph search walks through
/// ever more ineligible nodes to fill its top-k, and may miss some, so the exact scan
/// answers; its result is then the exact filtered top-k.
pub(crate) const ANN_MIN_SHARE: f64 = 0.05;

/// A `robots` filter whose robots hold at most this share of the map scores only their
/// places (looked up by id); past it the scan's contiguous rows win.
pub(crate) const ROBOTS_MAX_SHARE: f64 = 0.10;

/// Rows the planner samples to estimate how many places a filter accepts.
const SHARE_SAMPLE: usize = 1024;

/// How a query finds its candidates. The first three give the same answer (every row
/// they look at passes the whole filter, and every eligible row is looked at); the graph
/// returns only eligible places too, but may miss some of the true top-k.
pub(super) enum Plan {
    /// Every row, no filter.
    Scan,
    /// Every row, each checked against the filter.
    FilteredScan,
    /// Only the places the spatial index finds within the `near` filter.
    Spatial(Vec<u64>),
    /// The channel's HNSW graph with this search width, plus its unlinked tail.
    Ann(usize),
    /// Only the places of the robots the filter names.
    Robots(Vec<u64>),
}

impl Plan {
    pub(super) const NAMES: [&'static str; 5] = ["scan", "filtered_scan", "spatial", "ann", "robots"];
    pub(super) fn index(&self) -> usize {
        match self {
            Plan::Scan => 0,
            Plan::FilteredScan => 1,
            Plan::Spatial(_) => 2,
            Plan::Ann(_) => 3,
            Plan::Robots(_) => 4,
        }
    }
}

/// The planner: the one place that picks a query's plan, with the reason in words.
/// A `near` ball holding few places (at most [`SPATIAL_MAX_SHARE`] of the map) is read
/// from the spatial index; a `robots` filter naming robots with few places (at most
/// [`ROBOTS_MAX_SHARE`]) scores just those; otherwise an HNSW channel whose graph is ready answers from
/// it, unless the query asks for `exact` or its filter leaves fewer than
/// [`ANN_MIN_SHARE`] of the places; otherwise a scan checks the filter row by row.
pub(super) fn plan(st: &super::live::MapState, q: &Resolved) -> (Plan, String) {
    let rows = st.places.len();
    let filter = &q.filter;
    let share = spatial_max_share();
    let mut note = String::new();
    if let Some(near) = filter.near.as_ref() {
        let cap = (rows as f64 * share) as usize;
        match (share > 0.0).then(|| st.spatial.within(near, cap)).flatten() {
            Some(ids) => {
                let why =
                    format!("spatial: {} places within {} m, of {rows} (at most {cap} pays)", ids.len(), near.radius_m);
                return (Plan::Spatial(ids), why);
            }
            None if share == 0.0 => note = " (the spatial index is off)".into(),
            None => note = format!("; more than {cap} places lie within {} m", near.radius_m),
        }
    }
    if !filter.robots.is_empty() {
        let cap = (rows as f64 * ROBOTS_MAX_SHARE) as usize;
        // Each robot once, however often the filter names it (its places are one set).
        let names: std::collections::BTreeSet<&str> = filter.robots.iter().map(String::as_str).collect();
        let sets: Vec<&std::collections::HashSet<u64>> = names.iter().filter_map(|r| st.by_robot.get(*r)).collect();
        let n: usize = sets.iter().map(|s| s.len()).sum();
        if n <= cap {
            let ids: Vec<u64> = sets.into_iter().flatten().copied().collect();
            let why = format!("robots: the {n} places of {} robot(s), of {rows} (at most {cap} pays)", names.len());
            return (Plan::Robots(ids), why);
        }
    }
    let index = &st.indices[q.channel];
    if let Some((linked, all)) = index.ann_coverage() {
        let tail = all - linked;
        if q.exact {
            note += " (exact requested)";
        } else if tail > ANN_MAX_TAIL {
            note += &format!(" (the graph links {linked} of {all} rows so far)");
        } else {
            let ef = q.ef_search;
            let accepted = if filter.is_empty() { None } else { Some(estimate_share(st, q)) };
            match accepted {
                Some(s) if s < ANN_MIN_SHARE => {
                    note += &format!(
                        " (about {:.1} % of places pass the filter, below the {:.0} % a graph search needs)",
                        s * 100.0,
                        ANN_MIN_SHARE * 100.0
                    )
                }
                _ => {
                    let pass =
                        accepted.map_or(String::new(), |s| format!(", about {:.0} % pass the filter", s * 100.0));
                    return (
                        Plan::Ann(ef),
                        format!("ann: HNSW ef_search {ef} over {linked} rows + {tail} unlinked{pass}"),
                    );
                }
            }
        }
    }
    if filter.is_empty() {
        (Plan::Scan, format!("scan: all {rows} rows, no filter{note}"))
    } else {
        (Plan::FilteredScan, format!("filtered scan: {rows} rows, the filter checked on each{note}"))
    }
}

/// The share of a channel's places `q`'s filter accepts, from [`SHARE_SAMPLE`] rows
/// spread evenly over the index.
fn estimate_share(st: &super::live::MapState, q: &Resolved) -> f64 {
    let ids = st.indices[q.channel].sample_ids(SHARE_SAMPLE);
    let accepted =
        ids.iter().filter(|id| st.places.get(id).is_some_and(|m| q.filter.accepts(&m.key(), q.stamp_ns))).count();
    accepted as f64 / ids.len().max(1) as f64
}

impl Engine {
    /// Queries answered by each plan since start: (name, count).
    pub fn plan_counts(&self) -> Vec<(&'static str, u64)> {
        let n = |i: usize| self.plans[i].load(std::sync::atomic::Ordering::Relaxed);
        Plan::NAMES.iter().enumerate().map(|(i, name)| (*name, n(i))).collect()
    }

    pub fn get_place(&self, map: &str, id: u64) -> Result<Place> {
        let live = self.map(map)?;
        self.store.get_place(live.at(), id, true)?.ok_or_else(|| Error::NoPlace { map: map.to_string(), id })
    }

    /// Place metadata in seq order, after `after_seq`, at most `limit`.
    pub fn list_places(
        &self,
        map: &str,
        robot: Option<&str>,
        session: Option<&str>,
        after_seq: u64,
        limit: usize,
    ) -> Result<Vec<PlaceSummary>> {
        let live = self.map(map)?;
        let st = live.read();
        Ok(st
            .by_seq
            .range(after_seq.saturating_add(1)..)
            .filter_map(|(_, id)| st.places.get(id).map(|m| (*id, m)))
            .filter(|(_, m)| robot.is_none_or(|r| *m.robot_id == *r) && session.is_none_or(|s| *m.session_id == *s))
            .take(limit)
            .map(|(id, m)| PlaceSummary {
                id,
                robot_id: m.robot_id.to_string(),
                session_id: m.session_id.to_string(),
                stamp_ns: m.stamp_ns,
                pose: m.pose.clone(),
                labels: m.labels.clone(),
                seq: m.seq,
            })
            .collect())
    }

    pub fn stats(&self, map: &str) -> Result<MapStats> {
        let live = self.map(map)?;
        let mut stats = {
            let st = live.read();
            let mut s = MapStats { place_count: st.places.len() as u64, last_seq: st.last_seq, ..MapStats::default() };
            for m in st.places.values() {
                *s.per_robot.entry(m.robot_id.to_string()).or_default() += 1;
                *s.per_session.entry(m.session_id.to_string()).or_default() += 1;
            }
            s
        };
        stats.bytes_on_disk = self.store.bytes_on_disk(live.at())?;
        Ok(stats)
    }

    /// Retrieval (exact, filters inside the scan) and optional re-ranking, within the
    /// server's `query_timeout`.
    pub fn query(&self, map: &str, query: Query) -> Result<QueryResult> {
        self.query_until(map, query, Stop::default())
    }

    /// `query`, stopping early (DEADLINE_EXCEEDED / CANCELLED) as `stop` says.
    pub fn query_until(&self, map: &str, mut query: Query, mut stop: Stop) -> Result<QueryResult> {
        let started = Instant::now();
        let server_deadline = started + self.config.query_timeout;
        stop.deadline = Some(stop.deadline.map_or(server_deadline, |d| d.min(server_deadline)));
        let live = self.map(map)?;
        // An unstamped query is anchored at its receive time, as an unstamped place is.
        if query.stamp_ns == 0 {
            query.stamp_ns = super::now_ns();
        }
        if let Some(seq) = query.min_seq {
            self.wait_applied(&live, seq, stop.deadline)?;
        }
        let encode_ms = self.encode_query(&live.schema, &mut query)?;
        let q = query.resolve(&live.schema, &self.config.limits)?;
        let wanted = q.wanted;

        let (hits, reason): (Vec<Hit>, String) = {
            let st = live.read();
            let eligible = |id: u64| st.places.get(&id).is_some_and(|m| q.filter.accepts(&m.key(), q.stamp_ns));
            let index = &st.indices[q.channel];
            let (chosen, why) = plan(&st, &q);
            self.plans[chosen.index()].fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            // What the index holds: the vector, or a Scan Context's ring key.
            let key = live.schema.index_key(q.channel, &q.vector);
            let found = match chosen {
                Plan::Spatial(ids) | Plan::Robots(ids) => index.search_among(&key, wanted, &ids, &eligible),
                Plan::Ann(ef) if q.filter.is_empty() => index.search_ann(&key, wanted, ef, None).unwrap_or_default(),
                Plan::Ann(ef) => index.search_ann(&key, wanted, ef, Some(&eligible)).unwrap_or_default(),
                Plan::Scan => self.pools.scan(|| index.search(&key, wanted, &|_| true)),
                Plan::FilteredScan => self.pools.scan(|| index.search(&key, wanted, &eligible)),
            };
            // Every lookup first, then the copies: the lookups are independent cache
            // misses, which overlap when no allocation sits between them.
            let metas: Vec<_> = found.into_iter().filter_map(|nb| Some((nb, st.places.get(&nb.id)?))).collect();
            let hits = metas.into_iter().map(|(nb, m)| m.hit(nb.id, nb.distance)).collect();
            (hits, why)
        };
        let retrieved = Instant::now();

        let mut hits = match q.rerank {
            Rerank::None if q.scan_context.is_none() => rerank::decide_global(hits, &q),
            _ => {
                stop.check()?;
                rerank::rerank(self, live.at(), &live.schema, &q, hits, &stop)?
            }
        };
        hits.truncate(q.k);
        let done = Instant::now();
        Ok(QueryResult {
            hits,
            timing: Timing {
                // The image's encoding is reported apart (it ran before the scan).
                retrieve_ms: (retrieved - started).as_secs_f64() * 1e3 - encode_ms,
                rerank_ms: (done - retrieved).as_secs_f64() * 1e3,
                total_ms: (done - started).as_secs_f64() * 1e3,
                encode_ms,
            },
            plan: reason,
        })
    }
}
