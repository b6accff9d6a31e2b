//! Prost records of loop closures and of a map's `ClosureConfig` (the tags are the disk
//! format of every backend; a closure is also carried whole by its change-log entry).

use crate::model::{Closure, ClosureConfig, ClosureState, RobotDrift};

#[derive(Clone, PartialEq, prost::Message)]
pub struct ClosureRecord {
    #[prost(uint64, tag = "1")]
    pub id: u64,
    #[prost(uint64, tag = "2")]
    pub from_place: u64,
    #[prost(uint64, tag = "3")]
    pub to_place: u64,
    #[prost(double, repeated, tag = "4")]
    pub transform: Vec<f64>,
    #[prost(double, repeated, tag = "5")]
    pub covariance: Vec<f64>,
    #[prost(uint32, tag = "6")]
    pub inliers: u32,
    /// 1 pending, 2 accepted, 3 rejected, 4 revoked (as the proto).
    #[prost(uint32, tag = "7")]
    pub state: u32,
    #[prost(string, tag = "8")]
    pub reason: String,
    #[prost(uint64, tag = "9")]
    pub seq: u64,
    #[prost(string, tag = "10")]
    pub source: String,
    #[prost(bool, tag = "11")]
    pub gone: bool,
}

impl ClosureRecord {
    pub fn of(c: &Closure) -> Self {
        ClosureRecord {
            id: c.id,
            from_place: c.from_place,
            to_place: c.to_place,
            transform: c.transform.clone(),
            covariance: c.covariance.clone(),
            inliers: c.inliers,
            state: match c.state {
                ClosureState::Pending => 1,
                ClosureState::Accepted => 2,
                ClosureState::Rejected => 3,
                ClosureState::Revoked => 4,
            },
            reason: c.reason.clone(),
            seq: c.seq,
            source: c.source.clone(),
            gone: c.gone,
        }
    }

    pub fn closure(self) -> Result<Closure, String> {
        let state = match self.state {
            1 => ClosureState::Pending,
            2 => ClosureState::Accepted,
            3 => ClosureState::Rejected,
            4 => ClosureState::Revoked,
            s => return Err(format!("closure {}: unknown state {s}", self.id)),
        };
        if self.transform.len() != 16 || !matches!(self.covariance.len(), 0 | 36) {
            return Err(format!("closure {}: transform or covariance of the wrong size", self.id));
        }
        Ok(Closure {
            id: self.id,
            from_place: self.from_place,
            to_place: self.to_place,
            transform: self.transform,
            covariance: self.covariance,
            inliers: self.inliers,
            state,
            reason: self.reason,
            seq: self.seq,
            source: self.source,
            gone: self.gone,
        })
    }
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct RobotDriftRecord {
    #[prost(string, tag = "1")]
    pub robot_id: String,
    #[prost(double, tag = "2")]
    pub rotation_drift_rad: f64,
    #[prost(double, tag = "3")]
    pub translation_drift_m: f64,
}

#[derive(Clone, PartialEq, prost::Message)]
pub struct ClosureConfigRecord {
    #[prost(double, tag = "1")]
    pub rotation_drift_rad: f64,
    #[prost(double, tag = "2")]
    pub translation_drift_m: f64,
    #[prost(double, tag = "3")]
    pub confidence: f64,
    #[prost(uint32, tag = "4")]
    pub min_group: u32,
    #[prost(uint32, tag = "5")]
    pub temporal_k: u32,
    #[prost(double, tag = "6")]
    pub ambiguity_ratio: f64,
    #[prost(string, tag = "7")]
    pub anchor_robot_id: String,
    #[prost(string, tag = "8")]
    pub anchor_session_id: String,
    #[prost(double, tag = "9")]
    pub closure_rotation_sigma_rad: f64,
    #[prost(double, tag = "10")]
    pub closure_translation_sigma_m: f64,
    #[prost(bool, tag = "11")]
    pub fixed_drift: bool,
    #[prost(message, repeated, tag = "12")]
    pub robot_drift: Vec<RobotDriftRecord>,
}

impl ClosureConfigRecord {
    pub fn of(c: &ClosureConfig) -> Self {
        ClosureConfigRecord {
            rotation_drift_rad: c.rotation_drift_rad,
            translation_drift_m: c.translation_drift_m,
            confidence: c.confidence,
            min_group: c.min_group,
            temporal_k: c.temporal_k,
            ambiguity_ratio: c.ambiguity_ratio,
            anchor_robot_id: c.anchor_robot_id.clone(),
            anchor_session_id: c.anchor_session_id.clone(),
            closure_rotation_sigma_rad: c.closure_rotation_sigma_rad,
            closure_translation_sigma_m: c.closure_translation_sigma_m,
            fixed_drift: c.fixed_drift,
            robot_drift: c
                .robot_drift
                .iter()
                .map(|d| RobotDriftRecord {
                    robot_id: d.robot_id.clone(),
                    rotation_drift_rad: d.rotation_drift_rad,
                    translation_drift_m: d.translation_drift_m,
                })
                .collect(),
        }
    }

    pub fn config(&self) -> ClosureConfig {
        ClosureConfig {
            rotation_drift_rad: self.rotation_drift_rad,
            translation_drift_m: self.translation_drift_m,
            confidence: self.confidence,
            min_group: self.min_group,
            temporal_k: self.temporal_k,
            ambiguity_ratio: self.ambiguity_ratio,
            anchor_robot_id: self.anchor_robot_id.clone(),
            anchor_session_id: self.anchor_session_id.clone(),
            closure_rotation_sigma_rad: self.closure_rotation_sigma_rad,
            closure_translation_sigma_m: self.closure_translation_sigma_m,
            fixed_drift: self.fixed_drift,
            robot_drift: self
                .robot_drift
                .iter()
                .map(|d| RobotDrift {
                    robot_id: d.robot_id.clone(),
                    rotation_drift_rad: d.rotation_drift_rad,
                    translation_drift_m: d.translation_drift_m,
                })
                .collect(),
        }
    }
}
