//! A query ready to run: what [`Query::resolve`] makes of a request once it is valid. The
//! map's defaults and the built-in ones are applied, the channel is its index, the
//! modalities to re-rank with are checked against the map, and every tuning value is
//! concrete, so the planner, the scan and the re-ranker take it as it is and never
//! re-resolve or re-validate.

use super::{Filter, LocalFeatures, LocalModality, Modality, Rerank, Scoring};

/// Built-in defaults where neither the query nor the map sets a value.
pub const DEFAULT_MIN_MATCHES_VISION: u32 = 10;
pub const DEFAULT_MIN_MATCHES_LIDAR: u32 = 40;
pub const DEFAULT_INLIER_THRESHOLD_VISION: f32 = 4.0;
pub const DEFAULT_INLIER_THRESHOLD_LIDAR: f32 = 0.3;
pub const DEFAULT_SUPERFEATURE_RATIO: f32 = 0.8;
/// `is_match` on a geometric score where nobody set a threshold: calibrated on the
/// evaluation scenes of docs/bench/lidar.md (#34); the other scorings have none.
pub const DEFAULT_THRESHOLD_GEOMETRIC: f32 = 0.5;

#[derive(Clone, Debug, PartialEq)]
pub struct Resolved {
    /// The channel's position in the schema (and in the map's indices).
    pub channel: usize,
    /// The global descriptor (from the image, where the channel's encoder made it).
    pub vector: Vec<f32>,
    pub vision: LocalFeatures,
    pub lidar: LocalFeatures,
    /// Hits returned.
    pub k: usize,
    /// Candidates the global stage retrieves: `k`, or with re-ranking (or a Scan Context
    /// channel's shift re-rank) `max(candidates, k)`.
    pub wanted: usize,
    /// The channel's Scan Context shape, where a LiDAR encoder fills it: its candidates
    /// are re-ranked by the column-shift distance before anything else.
    pub scan_context: Option<placedb_verify::scan_context::ScanContextParams>,
    /// The query scan's surface, where it came as a cloud: LiDAR fits are refined on it.
    pub lidar_surface: Option<std::sync::Arc<super::LidarSurface>>,
    pub rerank: Rerank,
    /// The modalities re-ranking uses (empty without re-ranking), each one the map keeps
    /// and the query carries.
    pub modalities: Vec<LocalModality>,
    pub modality: Modality,
    pub filter: Filter,
    /// "Now" for `exclude_recent`.
    pub stamp_ns: i64,
    pub seed: u64,
    /// Never the ANN index.
    pub exact: bool,
    /// The HNSW search width: the query's, else the channel's, at least `wanted`; 0 on
    /// an exact channel.
    pub ef_search: usize,
    pub tuning: Tuning,
}

impl Resolved {
    pub fn local(&self, m: LocalModality) -> &LocalFeatures {
        m.pick(&self.vision, &self.lidar)
    }
}

/// Re-ranking and decision values, query over map over built-in.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tuning {
    /// `is_match = score > threshold`; where nobody set one, `+∞` (never a match), or
    /// [`DEFAULT_THRESHOLD_GEOMETRIC`] on a geometric score.
    pub threshold: f32,
    pub min_matches_vision: u32,
    pub min_matches_lidar: u32,
    pub inlier_threshold_vision: f32,
    pub inlier_threshold_lidar: f32,
    /// Lowe's ratio for descriptor matches; `None` is a real choice: no ratio test.
    pub ratio_test: Option<f32>,
    pub superfeature_ratio: f32,
    /// How this query's re-rank kind is scored.
    pub scoring: Scoring,
}

impl Tuning {
    /// (minimum matches, inlier threshold) of a modality's RANSAC.
    pub fn ransac(&self, m: LocalModality) -> (u32, f32) {
        match m {
            LocalModality::Vision => (self.min_matches_vision, self.inlier_threshold_vision),
            LocalModality::Lidar => (self.min_matches_lidar, self.inlier_threshold_lidar),
        }
    }
}

/// The last step of [`Query::resolve`]: `q` is valid, names `schema.channels[channel]`
/// and has the map's defaults merged into its params; this checks the re-ranking parts
/// against the map and fixes every value.
pub(super) fn finish(q: super::Query, schema: &super::MapSchema, channel: usize) -> Result<Resolved, super::Invalid> {
    let c = &schema.channels[channel];
    let modalities = if q.rerank == Rerank::None { Vec::new() } else { rerank_modalities(schema, &q)? };
    let scan_context = schema.scan_context(channel);
    let wanted = if q.rerank == Rerank::None && scan_context.is_none() { q.k } else { q.candidates.max(q.k) };
    let ef_search = match c.index.kind {
        super::IndexKind::Exact => 0,
        super::IndexKind::Hnsw => if q.ef_search > 0 { q.ef_search } else { c.index.ef_search as usize }.max(wanted),
    };
    let p = &q.params;
    let scoring = scoring(&q, scan_context.is_some() && modalities.contains(&LocalModality::Lidar))?;
    let built_in = if scoring == Scoring::Geometric { DEFAULT_THRESHOLD_GEOMETRIC } else { f32::INFINITY };
    let tuning = Tuning {
        threshold: p.threshold.unwrap_or(built_in),
        min_matches_vision: p.min_matches_vision.unwrap_or(DEFAULT_MIN_MATCHES_VISION),
        min_matches_lidar: p.min_matches_lidar.unwrap_or(DEFAULT_MIN_MATCHES_LIDAR),
        inlier_threshold_vision: p.inlier_threshold_vision.unwrap_or(DEFAULT_INLIER_THRESHOLD_VISION),
        inlier_threshold_lidar: p.inlier_threshold_lidar.unwrap_or(DEFAULT_INLIER_THRESHOLD_LIDAR),
        ratio_test: p.ratio_test,
        superfeature_ratio: p.superfeature_ratio.unwrap_or(DEFAULT_SUPERFEATURE_RATIO),
        scoring,
    };
    Ok(Resolved {
        channel,
        vector: q.vector,
        vision: q.vision,
        lidar: q.lidar,
        k: q.k,
        wanted,
        scan_context,
        lidar_surface: q.lidar_surface,
        rerank: q.rerank,
        modalities,
        modality: q.modality,
        filter: q.filter,
        stamp_ns: q.stamp_ns,
        seed: q.seed,
        exact: q.exact,
        ef_search,
        tuning,
    })
}

/// How the query is scored, the one place that decides: its own choice, else the map's
/// default for its re-rank kind (a geometric default only where it can score), else the
/// built-in. `lidar_on_scan_context`: the query verifies LiDAR on a Scan Context channel.
/// Scan Context's distance is bounded and means the same on every map, so such a query
/// is scored by it and its verification together (#34); elsewhere by counting, as is a
/// query with a threshold above 1, set on the inlier-count scale before #34.
fn scoring(q: &super::Query, lidar_on_scan_context: bool) -> Result<Scoring, super::Invalid> {
    use super::Invalid;
    let geometric = q.rerank == Rerank::Ransac && lidar_on_scan_context;
    let counted_threshold = q.params.threshold.is_some_and(|t| t > 1.0);
    let asked = q.params.scoring.or(q.params.scoring_for(q.rerank).filter(|s| *s != Scoring::Geometric || geometric));
    let scoring = asked.unwrap_or(if geometric && !counted_threshold { Scoring::Geometric } else { Scoring::Count });
    match (q.rerank, scoring) {
        (Rerank::Ransac, Scoring::Geometric) if !geometric => Err(Invalid::new(
            "scoring",
            "SCORING_GEOMETRIC scores LiDAR verification on a Scan Context channel (its distance is the first term)",
        )),
        (Rerank::Ransac, Scoring::Geometric) if counted_threshold => Err(Invalid::new(
            "threshold",
            format!(
                "{} is above the geometric score's range [0, 1] (SCORING_GEOMETRIC); send a threshold in [0, 1], or scoring SCORING_COUNT to compare it with inlier counts",
                q.params.threshold.unwrap_or_default()
            ),
        )),
        (Rerank::Superfeatures, Scoring::Geometric) => {
            Err(Invalid::new("scoring", "SCORING_GEOMETRIC applies to RERANK_RANSAC"))
        }
        (Rerank::Ransac, Scoring::Normalized) => {
            Err(Invalid::new("scoring", "SCORING_NORMALIZED applies to RERANK_SUPERFEATURES"))
        }
        (Rerank::Superfeatures, Scoring::Fused) => Err(Invalid::new("scoring", "SCORING_FUSED applies to RERANK_RANSAC")),
        _ => Ok(scoring),
    }
}

/// The modalities a re-ranking query uses, each checked to exist in the map and the query.
fn rerank_modalities(schema: &super::MapSchema, q: &super::Query) -> Result<Vec<LocalModality>, super::Invalid> {
    use super::Invalid;
    let sf = q.rerank == Rerank::Superfeatures;
    let needed =
        |m: LocalModality| if sf { schema.local(m).has_superfeatures() } else { schema.local(m).has_keypoints() };
    let part = if sf { "superfeatures" } else { "keypoints" };
    let asked: Vec<LocalModality> = LocalModality::ALL.into_iter().filter(|m| q.modality.includes(*m)).collect();
    let usable: Vec<LocalModality> = asked.iter().copied().filter(|m| needed(*m)).collect();
    if usable.is_empty() {
        let why = format!("the map keeps no {part} for {:?} re-ranking with modality {:?}", q.rerank, q.modality);
        return Err(Invalid::new("modality", why));
    }
    if q.modality != Modality::Both && usable.len() < asked.len() {
        return Err(Invalid::new("modality", format!("the map keeps no {} {part}", asked[0].name())));
    }
    for m in &usable {
        let f = q.local(*m);
        if (sf && f.superfeatures.is_empty()) || (!sf && f.descriptors.is_empty()) {
            return Err(Invalid::new(
                format!("{}.{}", m.name(), if sf { "superfeatures" } else { "descriptors" }),
                format!(
                    "the query has no {} {part}, needed for {:?} re-ranking (or choose another modality)",
                    m.name(),
                    q.rerank
                ),
            ));
        }
    }
    Ok(usable)
}
