//! `placedb_msgs/msg/LoopClosure`, what the bridge publishes for each closure state
//! change (the definition a ROS 2 workspace builds: `ros/placedb_msgs/msg/LoopClosure.msg`),
//! encoded and decoded field by field in the `.msg` order.

use crate::cdr::{Reader, Result, Writer};
use crate::msgs::{put_header, put_iso, put_time};
use crate::poses::Iso;

pub const LOOP_CLOSURE: &str = "placedb_msgs/msg/LoopClosure";

/// One keyframe of a closure.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Endpoint {
    pub robot: String,
    pub session: String,
    pub place: u64,
    pub stamp_ns: i64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LoopClosure {
    pub stamp_ns: i64,
    pub map: String,
    pub id: u64,
    /// 1 pending, 2 accepted, 3 rejected, 4 revoked (placedb's ClosureState numbers).
    pub state: u8,
    pub reason: String,
    pub from: Endpoint,
    pub to: Endpoint,
    pub measurement: Iso,
    /// Row-major 6 × 6 over (x, y, z, rot x, rot y, rot z).
    pub covariance: [f64; 36],
    pub inliers: u32,
    pub source: String,
}

/// placedb's covariance, over (rotation, translation), in ROS order (translation,
/// rotation): the blocks swapped.
pub fn covariance_ros_order(rot_trans: &[f64]) -> [f64; 36] {
    let mut out = [0.0; 36];
    if rot_trans.len() != 36 {
        return out;
    }
    let swap = |i: usize| (i + 3) % 6;
    for r in 0..6 {
        for c in 0..6 {
            out[6 * swap(r) + swap(c)] = rot_trans[6 * r + c];
        }
    }
    out
}

/// The covariance placedb checks a closure with when it came without one, in ROS order:
/// the rule `ClosureConfig` documents (`sigma_rad`, `sigma_m` at 30 inliers or more,
/// 0 for the defaults 0.01 rad and 0.05 m; fewer inliers scale the variances by
/// 30 / inliers).
pub fn derived_covariance(sigma_rad: f64, sigma_m: f64, inliers: u32) -> [f64; 36] {
    let r = if sigma_rad > 0.0 { sigma_rad } else { 0.01 };
    let t = if sigma_m > 0.0 { sigma_m } else { 0.05 };
    let k = if inliers == 0 || inliers >= 30 { 1.0 } else { 30.0 / f64::from(inliers) };
    let mut out = [0.0; 36];
    for i in 0..3 {
        out[7 * i] = t * t * k;
        out[7 * (i + 3)] = r * r * k;
    }
    out
}

fn put_endpoint(w: &mut Writer, e: &Endpoint) {
    w.string(&e.robot);
    w.string(&e.session);
    w.u64(e.place);
    put_time(w, e.stamp_ns);
}

fn endpoint(r: &mut Reader) -> Result<Endpoint> {
    let (robot, session, place) = (r.string()?, r.string()?, r.u64()?);
    let stamp_ns = i64::from(r.i32()?) * 1_000_000_000 + i64::from(r.u32()?);
    Ok(Endpoint { robot, session, place, stamp_ns })
}

impl LoopClosure {
    pub fn to_cdr(&self) -> Vec<u8> {
        let mut w = Writer::new(false);
        put_header(&mut w, self.stamp_ns, &self.map);
        w.u64(self.id);
        w.u8(self.state);
        w.string(&self.reason);
        put_endpoint(&mut w, &self.from);
        put_endpoint(&mut w, &self.to);
        put_iso(&mut w, &self.measurement);
        for v in self.covariance {
            w.f64(v);
        }
        for i in 0..6 {
            w.f64(self.covariance[7 * i].max(0.0).sqrt());
        }
        w.u32(self.inliers);
        w.string(&self.source);
        w.finish()
    }

    pub fn from_cdr(data: &[u8]) -> Result<LoopClosure> {
        let mut r = Reader::new(data)?;
        let h = crate::msgs::header_from(&mut r)?;
        let id = r.u64()?;
        let state = r.u8()?;
        let reason = r.string()?;
        let from = endpoint(&mut r)?;
        let to = endpoint(&mut r)?;
        let measurement = crate::msgs::iso_from(&mut r)?;
        let mut covariance = [0.0; 36];
        for v in covariance.iter_mut() {
            *v = r.f64()?;
        }
        for _ in 0..6 {
            r.f64()?;
        }
        let inliers = r.u32()?;
        let source = r.string()?;
        Ok(LoopClosure {
            stamp_ns: h.stamp_ns,
            map: h.frame_id,
            id,
            state,
            reason,
            from,
            to,
            measurement,
            covariance,
            inliers,
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_closure_reads_back_and_its_covariance_is_in_ros_order() {
        let mut c = [0.0; 36];
        for i in 0..3 {
            c[7 * i] = 0.01; // rotation variances
            c[7 * (i + 3)] = 0.25; // translation variances
        }
        c[3] = 0.002; // rot x – trans x
        let ros = covariance_ros_order(&c);
        let d = derived_covariance(0.0, 0.0, 15);
        assert_eq!((d[0], d[35]), (0.05 * 0.05 * 2.0, 0.01 * 0.01 * 2.0), "15 inliers double the variances");
        assert_eq!((ros[0], ros[21], ros[3 * 6]), (0.25, 0.01, 0.002), "translation first, the cross term moved");
        let lc = LoopClosure {
            stamp_ns: 1_700_000_000_000_000_123,
            map: "moon".into(),
            id: 42,
            state: 2,
            reason: "consistent with 3".into(),
            from: Endpoint { robot: "b".into(), session: "day1".into(), place: 9, stamp_ns: 5 },
            to: Endpoint { robot: "a".into(), session: "day1".into(), place: 2, stamp_ns: 3 },
            measurement: Iso::new([1.0, -2.0, 0.5], [0.9, 0.1, 0.0, 0.4]),
            covariance: ros,
            inliers: 87,
            source: "localize".into(),
        };
        let data = lc.to_cdr();
        assert_eq!(LoopClosure::from_cdr(&data).unwrap(), lc);
        for cut in [0, 10, data.len() - 1] {
            assert!(LoopClosure::from_cdr(&data[..cut]).is_err());
        }
    }
}
