//! Loop closures and alignments between prost and the model.

use crate::model as m;
use placedb_proto::v1 as pb;

pub fn state(s: i32, field: &str) -> Result<Option<m::ClosureState>, m::Invalid> {
    Ok(match pb::ClosureState::try_from(s) {
        Ok(pb::ClosureState::Unspecified) => None,
        Ok(pb::ClosureState::ClosurePending) => Some(m::ClosureState::Pending),
        Ok(pb::ClosureState::ClosureAccepted) => Some(m::ClosureState::Accepted),
        Ok(pb::ClosureState::ClosureRejected) => Some(m::ClosureState::Rejected),
        Ok(pb::ClosureState::ClosureRevoked) => Some(m::ClosureState::Revoked),
        Err(_) => return Err(m::Invalid::new(field, format!("unknown closure state {s}"))),
    })
}

pub fn state_out(s: m::ClosureState) -> pb::ClosureState {
    match s {
        m::ClosureState::Pending => pb::ClosureState::ClosurePending,
        m::ClosureState::Accepted => pb::ClosureState::ClosureAccepted,
        m::ClosureState::Rejected => pb::ClosureState::ClosureRejected,
        m::ClosureState::Revoked => pb::ClosureState::ClosureRevoked,
    }
}

/// A closure as a client sends it: the server's fields (id, state, reason, seq) ignored.
pub fn closure(c: pb::Closure) -> m::Closure {
    m::Closure {
        from_place: c.from_place,
        to_place: c.to_place,
        transform: c.transform,
        covariance: c.covariance,
        inliers: c.inliers,
        source: c.source,
        ..m::Closure::default()
    }
}

pub fn closure_out(c: m::Closure) -> pb::Closure {
    pb::Closure {
        id: c.id,
        from_place: c.from_place,
        to_place: c.to_place,
        transform: c.transform,
        covariance: c.covariance,
        inliers: c.inliers,
        state: state_out(c.state) as i32,
        reason: c.reason,
        seq: c.seq,
        source: c.source,
    }
}

pub fn config(c: pb::ClosureConfig) -> m::ClosureConfig {
    m::ClosureConfig {
        rotation_drift_rad: c.rotation_drift_rad,
        translation_drift_m: c.translation_drift_m,
        confidence: c.confidence,
        min_group: c.min_group,
        temporal_k: c.temporal_k,
        ambiguity_ratio: c.ambiguity_ratio,
        anchor_robot_id: c.anchor_robot_id,
        anchor_session_id: c.anchor_session_id,
        closure_rotation_sigma_rad: c.closure_rotation_sigma_rad,
        closure_translation_sigma_m: c.closure_translation_sigma_m,
        fixed_drift: c.fixed_drift,
        robot_drift: c
            .robot_drift
            .into_iter()
            .map(|d| m::RobotDrift {
                robot_id: d.robot_id,
                rotation_drift_rad: d.rotation_drift_rad,
                translation_drift_m: d.translation_drift_m,
            })
            .collect(),
    }
}

pub fn config_out(c: &m::ClosureConfig) -> pb::ClosureConfig {
    pb::ClosureConfig {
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
            .map(|d| pb::RobotDrift {
                robot_id: d.robot_id.clone(),
                rotation_drift_rad: d.rotation_drift_rad,
                translation_drift_m: d.translation_drift_m,
            })
            .collect(),
    }
}

pub fn alignment_out(a: m::Alignment) -> pb::Alignment {
    let state = match a.state {
        m::AlignmentState::Unaligned => pb::AlignmentState::AlignmentUnaligned,
        m::AlignmentState::Aligned => pb::AlignmentState::AlignmentAligned,
        m::AlignmentState::Ambiguous => pb::AlignmentState::AlignmentAmbiguous,
    };
    pb::Alignment {
        robot_id: a.robot_id,
        session_id: a.session_id,
        anchor_robot_id: a.anchor_robot_id,
        anchor_session_id: a.anchor_session_id,
        transform: a.transform,
        covariance: a.covariance,
        closures: a.closures,
        state: state as i32,
        seq: a.seq,
    }
}
