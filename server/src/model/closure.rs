//! Loop closures as data: a relative-pose constraint between two stored places, its
//! state as the consistency check decides it, and the map's `ClosureConfig`.

use super::Invalid;
use placedb_verify::{loops, pcm, se3};

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum ClosureState {
    #[default]
    Pending,
    Accepted,
    Rejected,
    Revoked,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Closure {
    pub id: u64,
    pub from_place: u64,
    pub to_place: u64,
    /// Row-major 4×4, from-place frame → to-place frame.
    pub transform: Vec<f64>,
    /// Row-major 6×6 over (rotation, translation), or empty: derived.
    pub covariance: Vec<f64>,
    pub inliers: u32,
    pub state: ClosureState,
    pub reason: String,
    /// The map seq of its latest change.
    pub seq: u64,
    pub source: String,
    /// Set once one of its places is deleted: revoked for good.
    pub gone: bool,
}

#[derive(Clone, Debug, PartialEq)]
pub struct RobotDrift {
    pub robot_id: String,
    pub rotation_drift_rad: f64,
    pub translation_drift_m: f64,
}

/// How closures are checked (zero fields: the defaults, filled in at CreateMap).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ClosureConfig {
    pub rotation_drift_rad: f64,
    pub translation_drift_m: f64,
    pub confidence: f64,
    pub min_group: u32,
    pub temporal_k: u32,
    pub ambiguity_ratio: f64,
    pub anchor_robot_id: String,
    pub anchor_session_id: String,
    pub closure_rotation_sigma_rad: f64,
    pub closure_translation_sigma_m: f64,
    pub fixed_drift: bool,
    pub robot_drift: Vec<RobotDrift>,
}

/// The inlier count at which a closure without a covariance gets the configured sigmas;
/// fewer inliers scale its variance up by `INLIERS_FULL / inliers`.
pub const INLIERS_FULL: u32 = 30;
/// Closures one AddClosures may carry.
pub const MAX_CLOSURES_PER_CALL: usize = 10_000;

fn or(v: f64, d: f64) -> f64 {
    if v == 0.0 {
        d
    } else {
        v
    }
}

impl ClosureConfig {
    /// Zero fields replaced by the documented defaults.
    pub fn with_defaults(&self) -> ClosureConfig {
        ClosureConfig {
            rotation_drift_rad: or(self.rotation_drift_rad, 0.0014),
            translation_drift_m: or(self.translation_drift_m, 0.014),
            confidence: or(self.confidence, 0.99),
            min_group: if self.min_group == 0 { 3 } else { self.min_group },
            temporal_k: if self.temporal_k == 0 { 3 } else { self.temporal_k },
            ambiguity_ratio: or(self.ambiguity_ratio, 0.5),
            closure_rotation_sigma_rad: or(self.closure_rotation_sigma_rad, 0.01),
            closure_translation_sigma_m: or(self.closure_translation_sigma_m, 0.05),
            ..self.clone()
        }
    }

    pub fn validate(&self, field: &str) -> Result<(), Invalid> {
        let positive = |name: &str, v: f64, max: f64| -> Result<(), Invalid> {
            if !v.is_finite() || v < 0.0 || v > max {
                return Err(Invalid::new(format!("{field}.{name}"), format!("must be in [0, {max}] (got {v})")));
            }
            Ok(())
        };
        positive("rotation_drift_rad", self.rotation_drift_rad, 1.0)?;
        positive("translation_drift_m", self.translation_drift_m, 10.0)?;
        positive("closure_rotation_sigma_rad", self.closure_rotation_sigma_rad, 3.0)?;
        positive("closure_translation_sigma_m", self.closure_translation_sigma_m, 100.0)?;
        if self.confidence != 0.0 && !(0.5..=0.9999).contains(&self.confidence) {
            return Err(Invalid::new(
                format!("{field}.confidence"),
                format!("must be in [0.5, 0.9999] (got {})", self.confidence),
            ));
        }
        if self.ambiguity_ratio != 0.0 && !(self.ambiguity_ratio > 0.0 && self.ambiguity_ratio <= 1.0) {
            return Err(Invalid::new(
                format!("{field}.ambiguity_ratio"),
                format!("must be in (0, 1] (got {})", self.ambiguity_ratio),
            ));
        }
        if self.min_group > 1000 || self.temporal_k > 1000 {
            return Err(Invalid::new(format!("{field}.min_group"), "min_group and temporal_k must be at most 1000"));
        }
        if !self.anchor_session_id.is_empty() && self.anchor_robot_id.is_empty() {
            return Err(Invalid::new(format!("{field}.anchor_session_id"), "needs anchor_robot_id"));
        }
        for (i, d) in self.robot_drift.iter().enumerate() {
            let f = format!("robot_drift[{i}]");
            if d.robot_id.is_empty() {
                return Err(Invalid::new(format!("{field}.{f}.robot_id"), "must not be empty"));
            }
            positive(&format!("{f}.rotation_drift_rad"), d.rotation_drift_rad, 1.0)?;
            positive(&format!("{f}.translation_drift_m"), d.translation_drift_m, 10.0)?;
        }
        Ok(())
    }

    /// The graph's settings (a config with its defaults filled in).
    pub fn graph(&self) -> loops::Config {
        loops::Config {
            threshold: pcm::chi2_6(self.confidence),
            min_group: self.min_group as usize,
            temporal_k: self.temporal_k as usize,
            ambiguity_ratio: self.ambiguity_ratio,
            calibrate: !self.fixed_drift,
            ..loops::Config::default()
        }
    }

    /// A robot's drift: its own override where it has one.
    pub fn drift(&self, robot: &str) -> pcm::Drift {
        let (r, t) = self
            .robot_drift
            .iter()
            .find(|d| d.robot_id == robot)
            .map(|d| {
                (or(d.rotation_drift_rad, self.rotation_drift_rad), or(d.translation_drift_m, self.translation_drift_m))
            })
            .unwrap_or((self.rotation_drift_rad, self.translation_drift_m));
        pcm::Drift::from_sigmas(r, t)
    }

    /// A closure's covariance: its own, or the configured sigmas scaled by its inliers.
    pub fn covariance(&self, c: &Closure) -> se3::Cov {
        if c.covariance.len() == 36 {
            let mut m = [0.0; 36];
            m.copy_from_slice(&c.covariance);
            return m;
        }
        let k = if c.inliers == 0 || c.inliers >= INLIERS_FULL { 1.0 } else { INLIERS_FULL as f64 / c.inliers as f64 };
        let (r, t) = (self.closure_rotation_sigma_rad, self.closure_translation_sigma_m);
        se3::diag(r * r * k, t * t * k)
    }
}

impl Closure {
    /// Shape checks that need no map: a rigid transform, a symmetric positive-definite
    /// covariance, two different places.
    pub fn validate(&self, field: &str) -> Result<se3::Iso, Invalid> {
        if self.from_place == 0 || self.to_place == 0 {
            return Err(Invalid::new(format!("{field}.from_place"), "from_place and to_place must both name a place"));
        }
        if self.from_place == self.to_place {
            return Err(Invalid::new(format!("{field}.to_place"), "a closure joins two different places"));
        }
        if self.transform.len() != 16 {
            return Err(Invalid::new(
                format!("{field}.transform"),
                format!("must have 16 values (row-major 4x4), got {}", self.transform.len()),
            ));
        }
        let iso = se3::Iso::from_matrix(&self.transform).ok_or_else(|| {
            Invalid::new(
                format!("{field}.transform"),
                "must be a rigid transform: an orthonormal rotation (det +1) and a last row of 0 0 0 1",
            )
        })?;
        match self.covariance.len() {
            0 => {}
            36 => {
                let c = &self.covariance;
                let symmetric = (0..6)
                    .all(|i| (0..6).all(|j| (c[i * 6 + j] - c[j * 6 + i]).abs() <= 1e-9 * (1.0 + c[i * 6 + j].abs())));
                let mut m = [0.0; 36];
                m.copy_from_slice(c);
                if !c.iter().all(|v| v.is_finite()) || !symmetric || se3::cholesky(&m).is_none() {
                    return Err(Invalid::new(format!("{field}.covariance"), "must be symmetric positive definite"));
                }
            }
            n => {
                return Err(Invalid::new(
                    format!("{field}.covariance"),
                    format!("must have 36 values (row-major 6x6) or none, got {n}"),
                ))
            }
        }
        if self.source.len() > 128 {
            return Err(Invalid::new(format!("{field}.source"), "must be at most 128 bytes"));
        }
        Ok(iso)
    }

    /// Whether it involves one of the robot's places (given the places' robots).
    pub fn touches(&self, robot_of: impl Fn(u64) -> Option<String>, robot: &str) -> bool {
        [self.from_place, self.to_place].iter().any(|&p| robot_of(p).as_deref() == Some(robot))
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum AlignmentState {
    Unaligned,
    Aligned,
    Ambiguous,
}

/// A trajectory's frame in the map frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Alignment {
    pub robot_id: String,
    pub session_id: String,
    pub anchor_robot_id: String,
    pub anchor_session_id: String,
    /// Row-major 4×4, trajectory frame → map frame; empty unless aligned.
    pub transform: Vec<f64>,
    pub covariance: Vec<f64>,
    pub closures: u32,
    pub state: AlignmentState,
    pub seq: u64,
}

impl Alignment {
    pub fn from_aligned(
        robot: &str,
        session: &str,
        anchor_robot: &str,
        anchor_session: &str,
        found: Option<placedb_verify::alignment::Aligned>,
        seq: u64,
    ) -> Alignment {
        use placedb_verify::alignment::AlignState;
        let mut a = Alignment {
            robot_id: robot.into(),
            session_id: session.into(),
            anchor_robot_id: anchor_robot.into(),
            anchor_session_id: anchor_session.into(),
            transform: Vec::new(),
            covariance: Vec::new(),
            closures: 0,
            state: AlignmentState::Unaligned,
            seq,
        };
        if let Some(f) = found {
            a.state = match f.state {
                AlignState::Unaligned => AlignmentState::Unaligned,
                AlignState::Aligned => AlignmentState::Aligned,
                AlignState::Ambiguous => AlignmentState::Ambiguous,
            };
            if a.state == AlignmentState::Aligned {
                a.transform = f.frames.t.matrix().to_vec();
                a.covariance = f.frames.cov.to_vec();
                a.closures = f.closures.len() as u32;
            }
        }
        a
    }
}
