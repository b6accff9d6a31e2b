//! Poses in time: rigid transforms (a translation and a unit quaternion w, x, y, z),
//! one frame's track interpolated at any stamp (linear in position, slerp in
//! rotation), and a TF tree that chains such tracks and fixed links between frames.

use std::collections::HashMap;

/// A rigid transform `x ↦ R(q) x + t`: the pose of a child frame in its parent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Iso {
    pub t: [f64; 3],
    /// w, x, y, z; unit length.
    pub q: [f64; 4],
}

fn qmul(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    [
        a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3],
        a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2],
        a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1],
        a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0],
    ]
}

impl Iso {
    pub const IDENTITY: Iso = Iso { t: [0.0; 3], q: [1.0, 0.0, 0.0, 0.0] };

    /// Normalises `q` (a zero quaternion, as some drivers send, is the identity).
    pub fn new(t: [f64; 3], q: [f64; 4]) -> Iso {
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let q = if n > 1e-12 && n.is_finite() { q.map(|v| v / n) } else { [1.0, 0.0, 0.0, 0.0] };
        Iso { t, q }
    }

    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        let p = qmul(qmul(self.q, [0.0, v[0], v[1], v[2]]), [self.q[0], -self.q[1], -self.q[2], -self.q[3]]);
        [p[1], p[2], p[3]]
    }

    pub fn apply(&self, v: [f64; 3]) -> [f64; 3] {
        let r = self.rotate(v);
        [r[0] + self.t[0], r[1] + self.t[1], r[2] + self.t[2]]
    }

    /// `self ∘ other`: other's pose taken into self's parent.
    pub fn then(&self, other: &Iso) -> Iso {
        Iso::new(self.apply(other.t), qmul(self.q, other.q))
    }

    /// From a row-major 4 × 4 rigid transform (placedb's `transform` fields).
    pub fn from_matrix(m: &[f64]) -> Option<Iso> {
        if m.len() != 16 {
            return None;
        }
        let r = |i: usize, j: usize| m[4 * i + j];
        let trace = r(0, 0) + r(1, 1) + r(2, 2);
        // Shepperd's method: divide by the largest of the four candidates.
        let q = if trace > 0.0 {
            let s = 2.0 * (1.0 + trace).sqrt();
            [0.25 * s, (r(2, 1) - r(1, 2)) / s, (r(0, 2) - r(2, 0)) / s, (r(1, 0) - r(0, 1)) / s]
        } else if r(0, 0) > r(1, 1) && r(0, 0) > r(2, 2) {
            let s = 2.0 * (1.0 + r(0, 0) - r(1, 1) - r(2, 2)).sqrt();
            [(r(2, 1) - r(1, 2)) / s, 0.25 * s, (r(0, 1) + r(1, 0)) / s, (r(0, 2) + r(2, 0)) / s]
        } else if r(1, 1) > r(2, 2) {
            let s = 2.0 * (1.0 + r(1, 1) - r(0, 0) - r(2, 2)).sqrt();
            [(r(0, 2) - r(2, 0)) / s, (r(0, 1) + r(1, 0)) / s, 0.25 * s, (r(1, 2) + r(2, 1)) / s]
        } else {
            let s = 2.0 * (1.0 + r(2, 2) - r(0, 0) - r(1, 1)).sqrt();
            [(r(1, 0) - r(0, 1)) / s, (r(0, 2) + r(2, 0)) / s, (r(1, 2) + r(2, 1)) / s, 0.25 * s]
        };
        Some(Iso::new([r(0, 3), r(1, 3), r(2, 3)], q))
    }

    pub fn inverse(&self) -> Iso {
        let q = [self.q[0], -self.q[1], -self.q[2], -self.q[3]];
        let inv = Iso { t: [0.0; 3], q };
        let t = inv.rotate(self.t);
        Iso { t: [-t[0], -t[1], -t[2]], q }
    }

    /// The rotation angle of `self⁻¹ ∘ other` in radians, and the distance between
    /// their positions: how far a robot moved and turned from self to other.
    pub fn travel_to(&self, other: &Iso) -> (f64, f64) {
        let d = self.inverse().then(other);
        let angle = 2.0 * d.q[0].abs().min(1.0).acos();
        (d.t.iter().map(|v| v * v).sum::<f64>().sqrt(), angle)
    }

    /// The pose a share `s` (0..=1) of the way from self to other: positions linearly,
    /// rotations by slerp along the shorter arc.
    pub fn lerp(&self, other: &Iso, s: f64) -> Iso {
        let t = std::array::from_fn(|i| self.t[i] + s * (other.t[i] - self.t[i]));
        let mut b = other.q;
        let mut dot: f64 = (0..4).map(|i| self.q[i] * b[i]).sum();
        if dot < 0.0 {
            b = b.map(|v| -v);
            dot = -dot;
        }
        let q = if dot > 0.9995 {
            std::array::from_fn(|i| self.q[i] + s * (b[i] - self.q[i]))
        } else {
            let theta = dot.acos();
            let (wa, wb) = (((1.0 - s) * theta).sin() / theta.sin(), (s * theta).sin() / theta.sin());
            std::array::from_fn(|i| wa * self.q[i] + wb * b[i])
        };
        Iso::new(t, q)
    }
}

/// A pose of `child` in `parent` at `stamp_ns`: read from one `Odometry`, one `PoseStamped`
/// (its child frame is empty), or one transform of a `TFMessage`.
#[derive(Debug, Clone, PartialEq)]
pub struct Stamped {
    pub stamp_ns: i64,
    pub parent: String,
    pub child: String,
    pub pose: Iso,
}

/// One frame's poses over time, sorted by stamp.
#[derive(Debug, Default, Clone)]
pub struct Track {
    stamps: Vec<i64>,
    poses: Vec<Iso>,
}

impl Track {
    /// From poses in any order; of two at one stamp the later given wins.
    pub fn new(mut samples: Vec<(i64, Iso)>) -> Track {
        samples.sort_by_key(|s| s.0);
        let mut track = Track::default();
        for (stamp, pose) in samples {
            if track.stamps.last() == Some(&stamp) {
                *track.poses.last_mut().expect("a stamp has a pose") = pose;
            } else {
                track.stamps.push(stamp);
                track.poses.push(pose);
            }
        }
        track
    }

    /// Adds a pose as it arrives (live odometry): appended when newest, else put in order.
    pub fn push(&mut self, stamp: i64, pose: Iso) {
        match self.stamps.binary_search(&stamp) {
            Ok(i) => self.poses[i] = pose,
            Err(i) => {
                self.stamps.insert(i, stamp);
                self.poses.insert(i, pose);
            }
        }
    }

    /// Forgets the poses before `stamp` but the last of them (which brackets it).
    pub fn trim_before(&mut self, stamp: i64) {
        let i = self.stamps.partition_point(|&s| s < stamp).saturating_sub(1);
        self.stamps.drain(..i);
        self.poses.drain(..i);
    }

    pub fn len(&self) -> usize {
        self.stamps.len()
    }

    pub fn is_empty(&self) -> bool {
        self.stamps.is_empty()
    }

    /// First and last stamp.
    pub fn span(&self) -> Option<(i64, i64)> {
        Some((*self.stamps.first()?, *self.stamps.last()?))
    }

    /// The pose at `stamp`, interpolated between the two poses around it; `None`
    /// outside the track's span (no extrapolation).
    pub fn at(&self, stamp: i64) -> Option<Iso> {
        let (first, last) = self.span()?;
        if stamp < first || stamp > last {
            return None;
        }
        let i = self.stamps.partition_point(|&s| s <= stamp);
        if i == 0 {
            return Some(self.poses[0]);
        }
        if i == self.stamps.len() {
            return Some(self.poses[i - 1]);
        }
        let (t0, t1) = (self.stamps[i - 1], self.stamps[i]);
        let s = (stamp - t0) as f64 / (t1 - t0) as f64;
        Some(self.poses[i - 1].lerp(&self.poses[i], s))
    }
}

/// A link of the TF tree: a child's parent and its pose in it, fixed or in time.
#[derive(Debug, Clone)]
enum Link {
    Fixed(Iso),
    Moving(Track),
}

/// Frames connected by `/tf_static` (fixed) and `/tf` (moving) links.
#[derive(Debug, Default, Clone)]
pub struct TfTree {
    links: HashMap<String, (String, Link)>,
}

/// Links deeper than this are a loop in the tree.
const MAX_DEPTH: usize = 64;

impl TfTree {
    /// From every transform of the bag's `/tf_static` and `/tf` messages; a frame
    /// keeps the parent its first transform names.
    pub fn new(fixed: &[Stamped], moving: &[Stamped]) -> TfTree {
        let mut links = HashMap::new();
        for s in fixed {
            links.entry(s.child.clone()).or_insert((s.parent.clone(), Link::Fixed(s.pose)));
        }
        // Child -> (parent, its poses in time).
        type Samples<'a> = (&'a str, Vec<(i64, Iso)>);
        let mut tracks: HashMap<&str, Samples> = HashMap::new();
        for s in moving {
            let e = tracks.entry(&s.child).or_insert((&s.parent, Vec::new()));
            if e.0 == s.parent {
                e.1.push((s.stamp_ns, s.pose));
            }
        }
        for (child, (parent, samples)) in tracks {
            links.entry(child.to_string()).or_insert((parent.to_string(), Link::Moving(Track::new(samples))));
        }
        TfTree { links }
    }

    /// A `/tf_static` transform arriving live; the first one for a frame stays.
    pub fn insert_fixed(&mut self, s: &Stamped) {
        self.links.entry(s.child.clone()).or_insert((s.parent.clone(), Link::Fixed(s.pose)));
    }

    pub fn has(&self, frame: &str) -> bool {
        self.links.contains_key(frame) || self.links.values().any(|(p, _)| p == frame)
    }

    /// `frame`'s pose in its root, with the root's name; `None` where a moving link has
    /// no pose at `stamp`.
    fn to_root(&self, frame: &str, stamp: i64) -> Option<(String, Iso)> {
        let (mut at, mut pose) = (frame.to_string(), Iso::IDENTITY);
        for _ in 0..MAX_DEPTH {
            let Some((parent, link)) = self.links.get(&at) else { return Some((at, pose)) };
            let step = match link {
                Link::Fixed(p) => *p,
                Link::Moving(track) => track.at(stamp)?,
            };
            pose = step.then(&pose);
            at = parent.clone();
        }
        None
    }

    /// The pose of `child` in `parent` at `stamp`: `Ok(None)` where a moving link on the
    /// way has no pose then; an error naming the frames where no chain joins them.
    pub fn lookup(&self, parent: &str, child: &str, stamp: i64) -> Result<Option<Iso>, String> {
        if parent == child {
            return Ok(Some(Iso::IDENTITY));
        }
        for f in [parent, child] {
            if !self.has(f) {
                return Err(format!("frame {f:?} appears in no /tf or /tf_static transform"));
            }
        }
        let (Some((root_p, p)), Some((root_c, c))) = (self.to_root(parent, stamp), self.to_root(child, stamp)) else {
            return Ok(None);
        };
        if root_p != root_c {
            return Err(format!(
                "frames {parent:?} and {child:?} are not connected: their trees end in {root_p:?} and {root_c:?}"
            ));
        }
        Ok(Some(p.inverse().then(&c)))
    }

    /// The track of `child` in `parent` sampled at every stamp of the moving links on the
    /// way: how a `/tf` pose stream (e.g. odom → base_link) becomes one [`Track`].
    pub fn track(&self, parent: &str, child: &str) -> Result<Track, String> {
        let mut stamps = Vec::new();
        let mut at = child.to_string();
        for _ in 0..MAX_DEPTH {
            match self.links.get(&at) {
                Some((p, link)) => {
                    if let Link::Moving(t) = link {
                        stamps.extend(&t.stamps);
                    }
                    if p == parent {
                        break;
                    }
                    at = p.clone();
                }
                None => break,
            }
        }
        stamps.sort_unstable();
        stamps.dedup();
        let mut samples = Vec::with_capacity(stamps.len());
        for s in stamps {
            if let Some(pose) = self.lookup(parent, child, s)? {
                samples.push((s, pose));
            }
        }
        Ok(Track::new(samples))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn yaw(a: f64) -> [f64; 4] {
        [(a / 2.0).cos(), 0.0, 0.0, (a / 2.0).sin()]
    }

    fn close(a: [f64; 3], b: [f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < tol)
    }

    fn arb_iso() -> impl Strategy<Value = Iso> {
        (prop::array::uniform3(-50.0..50.0f64), prop::array::uniform4(-1.0..1.0f64))
            .prop_filter("a rotation", |(_, q)| q.iter().map(|v| v * v).sum::<f64>() > 0.01)
            .prop_map(|(t, q)| Iso::new(t, q))
    }

    proptest! {
        #[test]
        fn a_matrix_gives_back_its_rotation(a in arb_iso(), p in prop::array::uniform3(-10.0..10.0f64)) {
            let cols = [a.rotate([1.0, 0.0, 0.0]), a.rotate([0.0, 1.0, 0.0]), a.rotate([0.0, 0.0, 1.0])];
            let mut m = [0.0; 16];
            for i in 0..3 {
                for j in 0..3 {
                    m[4 * i + j] = cols[j][i];
                }
                m[4 * i + 3] = a.t[i];
            }
            m[15] = 1.0;
            prop_assert!(close(Iso::from_matrix(&m).unwrap().apply(p), a.apply(p), 1e-9));
        }

        #[test]
        fn inverse_undoes_and_then_composes(a in arb_iso(), b in arb_iso(), p in prop::array::uniform3(-10.0..10.0f64)) {
            prop_assert!(close(a.inverse().apply(a.apply(p)), p, 1e-9));
            prop_assert!(close(a.then(&b).apply(p), a.apply(b.apply(p)), 1e-9));
        }

        /// Ground truth: a robot turning at a constant rate on a straight line; the
        /// interpolated pose at any stamp between two samples is the true one.
        #[test]
        fn a_constant_motion_is_interpolated_exactly(rate in -1.0..1.0f64, v in 0.0..3.0f64, s in 0.0..1.0f64) {
            let truth = |t: f64| Iso::new([v * t, 0.5 * v * t, 0.1 * t], yaw(rate * t));
            let track = Track::new(vec![(2_000_000_000, truth(2.0)), (1_000_000_000, truth(1.0))]);
            let stamp = 1_000_000_000 + (s * 1e9) as i64;
            let got = track.at(stamp).unwrap();
            let want = truth(stamp as f64 / 1e9);
            prop_assert!(close(got.t, want.t, 1e-6));
            let (_, angle) = got.travel_to(&want);
            prop_assert!(angle < 1e-6, "{} rad off", angle);
        }
    }

    #[test]
    fn a_live_track_takes_poses_in_any_order_and_forgets_old_ones() {
        let mut t = Track::default();
        for s in [30, 10, 20, 40] {
            t.push(s, Iso::new([s as f64, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]));
        }
        assert_eq!(t.at(25).unwrap().t[0], 25.0);
        t.trim_before(25);
        assert_eq!(t.span(), Some((20, 40)), "the pose before 25 stays: it brackets 25");
        assert!(t.at(15).is_none());
    }

    #[test]
    fn a_track_answers_only_inside_its_span_and_at_its_ends() {
        let track = Track::new(vec![(10, Iso::new([0.0; 3], yaw(0.0))), (20, Iso::new([1.0, 0.0, 0.0], yaw(3.0)))]);
        assert!(track.at(9).is_none() && track.at(21).is_none());
        assert_eq!(track.at(10).unwrap().t, [0.0; 3]);
        assert_eq!(track.at(20).unwrap().t, [1.0, 0.0, 0.0]);
        // Slerp takes the shorter arc: halfway from 0 to 3 rad is 1.5 rad.
        let half = track.at(15).unwrap();
        assert!((2.0 * half.q[3].atan2(half.q[0]) - 1.5).abs() < 1e-9, "{half:?}");
    }

    #[test]
    fn the_tree_chains_moving_and_fixed_links() {
        let s = |stamp, parent: &str, child: &str, pose| Stamped {
            stamp_ns: stamp,
            parent: parent.into(),
            child: child.into(),
            pose,
        };
        let lidar = Iso::new([0.5, 0.0, 1.0], yaw(std::f64::consts::FRAC_PI_2));
        let fixed = vec![s(0, "base_link", "velodyne", lidar)];
        let moving = vec![
            s(0, "odom", "base_link", Iso::new([0.0; 3], yaw(0.0))),
            s(10, "odom", "base_link", Iso::new([10.0, 0.0, 0.0], yaw(0.0))),
            s(0, "map", "odom", Iso::new([100.0, 0.0, 0.0], yaw(0.0))),
            s(10, "map", "odom", Iso::new([100.0, 0.0, 0.0], yaw(0.0))),
        ];
        let tf = TfTree::new(&fixed, &moving);
        let body = tf.lookup("odom", "base_link", 5).unwrap().unwrap();
        assert!(close(body.t, [5.0, 0.0, 0.0], 1e-9));
        let sensor = tf.lookup("odom", "velodyne", 5).unwrap().unwrap();
        assert!(close(sensor.t, [5.5, 0.0, 1.0], 1e-9));
        assert!(close(sensor.apply([1.0, 0.0, 0.0]), [5.5, 1.0, 1.0], 1e-9), "the sensor looks left");
        let in_map = tf.lookup("map", "velodyne", 5).unwrap().unwrap();
        assert!(close(in_map.t, [105.5, 0.0, 1.0], 1e-9));
        assert!(tf.lookup("odom", "base_link", 11).unwrap().is_none(), "past the last /tf");
        assert!(tf.lookup("odom", "camera", 5).unwrap_err().contains("camera"));
        let track = tf.track("odom", "velodyne").unwrap();
        assert_eq!(track.len(), 2);
    }
}
