//! The ROS 2 messages a bag import reads, decoded from CDR field by field as their
//! `.msg` definitions (sensor_msgs, nav_msgs, geometry_msgs, tf2_msgs) lay them out.
//! Only the fields placedb uses are kept; the rest are read past.

use crate::cdr::{Reader, Result, Writer};
pub use crate::poses::{Iso, Stamped};

pub const POINT_CLOUD2: &str = "sensor_msgs/msg/PointCloud2";
pub const IMAGE: &str = "sensor_msgs/msg/Image";
pub const COMPRESSED_IMAGE: &str = "sensor_msgs/msg/CompressedImage";
pub const ODOMETRY: &str = "nav_msgs/msg/Odometry";
pub const POSE_STAMPED: &str = "geometry_msgs/msg/PoseStamped";
pub const TF_MESSAGE: &str = "tf2_msgs/msg/TFMessage";

/// `std_msgs/Header`: the stamp in nanoseconds since the epoch, and the frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Header {
    pub stamp_ns: i64,
    pub frame_id: String,
}

/// A `std_msgs/Header` read from where `r` is.
pub fn header_from(r: &mut Reader) -> Result<Header> {
    let sec = r.i32()?;
    let nanosec = r.u32()?;
    Ok(Header { stamp_ns: i64::from(sec) * 1_000_000_000 + i64::from(nanosec), frame_id: r.string()? })
}

/// `geometry_msgs/Pose` or `Transform`: a point (or vector) then a quaternion x, y, z, w.
pub fn iso_from(r: &mut Reader) -> Result<Iso> {
    let t = [r.f64()?, r.f64()?, r.f64()?];
    let (x, y, z, w) = (r.f64()?, r.f64()?, r.f64()?, r.f64()?);
    Ok(Iso::new(t, [w, x, y, z]))
}

/// Only the header of any stamped message (every type here starts with one).
pub fn header_of(data: &[u8]) -> Result<Header> {
    header_from(&mut Reader::new(data)?)
}

#[derive(Debug, Clone, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

#[derive(Debug, Clone)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: &'a [u8],
}

pub fn point_cloud2(data: &[u8]) -> Result<PointCloud2<'_>> {
    let mut r = Reader::new(data)?;
    let header = header_from(&mut r)?;
    let (height, width) = (r.u32()?, r.u32()?);
    let n = r.count(9)?;
    let mut fields = Vec::with_capacity(n);
    for _ in 0..n {
        fields.push(PointField { name: r.string()?, offset: r.u32()?, datatype: r.u8()?, count: r.u32()? });
    }
    let is_bigendian = r.bool()?;
    let (point_step, row_step) = (r.u32()?, r.u32()?);
    let data = r.bytes()?;
    Ok(PointCloud2 { header, height, width, fields, is_bigendian, point_step, row_step, data })
}

#[derive(Debug, Clone)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: String,
    pub is_bigendian: bool,
    pub step: u32,
    pub data: &'a [u8],
}

pub fn image(data: &[u8]) -> Result<Image<'_>> {
    let mut r = Reader::new(data)?;
    let header = header_from(&mut r)?;
    let (height, width) = (r.u32()?, r.u32()?);
    let encoding = r.string()?;
    let is_bigendian = r.u8()? != 0;
    let step = r.u32()?;
    Ok(Image { header, height, width, encoding, is_bigendian, step, data: r.bytes()? })
}

#[derive(Debug, Clone)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: String,
    pub data: &'a [u8],
}

pub fn compressed_image(data: &[u8]) -> Result<CompressedImage<'_>> {
    let mut r = Reader::new(data)?;
    let header = header_from(&mut r)?;
    let format = r.string()?;
    Ok(CompressedImage { header, format, data: r.bytes()? })
}

/// `nav_msgs/Odometry`: header, child_frame_id, then the pose (covariance and twist
/// are not needed).
pub fn odometry(data: &[u8]) -> Result<Stamped> {
    let mut r = Reader::new(data)?;
    let h = header_from(&mut r)?;
    let child = r.string()?;
    Ok(Stamped { stamp_ns: h.stamp_ns, parent: h.frame_id, child, pose: iso_from(&mut r)? })
}

pub fn pose_stamped(data: &[u8]) -> Result<Stamped> {
    let mut r = Reader::new(data)?;
    let h = header_from(&mut r)?;
    Ok(Stamped { stamp_ns: h.stamp_ns, parent: h.frame_id, child: String::new(), pose: iso_from(&mut r)? })
}

/// `tf2_msgs/TFMessage`: a sequence of `geometry_msgs/TransformStamped`.
pub fn tf_message(data: &[u8]) -> Result<Vec<Stamped>> {
    let mut r = Reader::new(data)?;
    let n = r.count(60)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let h = header_from(&mut r)?;
        let child = r.string()?;
        out.push(Stamped { stamp_ns: h.stamp_ns, parent: h.frame_id, child, pose: iso_from(&mut r)? });
    }
    Ok(out)
}

/// `builtin_interfaces/Time` of a stamp in nanoseconds.
pub fn put_time(w: &mut Writer, stamp_ns: i64) {
    w.i32(stamp_ns.div_euclid(1_000_000_000) as i32);
    w.u32(stamp_ns.rem_euclid(1_000_000_000) as u32);
}

pub fn put_header(w: &mut Writer, stamp_ns: i64, frame: &str) {
    put_time(w, stamp_ns);
    w.string(frame);
}

/// `geometry_msgs/Pose` (or `Transform`): position, then the quaternion x, y, z, w.
pub fn put_iso(w: &mut Writer, p: &Iso) {
    for v in p.t.into_iter().chain([p.q[1], p.q[2], p.q[3], p.q[0]]) {
        w.f64(v);
    }
}

/// A `tf2_msgs/TFMessage` of the given transforms.
pub fn tf_message_cdr(transforms: &[Stamped]) -> Vec<u8> {
    let mut w = Writer::new(false);
    w.u32(transforms.len() as u32);
    for s in transforms {
        put_header(&mut w, s.stamp_ns, &s.parent);
        w.string(&s.child);
        put_iso(&mut w, &s.pose);
    }
    w.finish()
}

/// A `nav_msgs/Odometry` with the pose only (zero covariance and twist).
pub fn odometry_cdr(s: &Stamped) -> Vec<u8> {
    let mut w = Writer::new(false);
    put_header(&mut w, s.stamp_ns, &s.parent);
    w.string(&s.child);
    put_iso(&mut w, &s.pose);
    for _ in 0..36 + 6 + 36 {
        w.f64(0.0);
    }
    w.finish()
}

/// A `sensor_msgs/PointCloud2` of x, y, z FLOAT32 points, one row.
pub fn point_cloud2_cdr(stamp_ns: i64, frame: &str, xyz: &[f32]) -> Vec<u8> {
    let mut w = Writer::new(false);
    put_header(&mut w, stamp_ns, frame);
    let n = (xyz.len() / 3) as u32;
    w.u32(1);
    w.u32(n);
    w.u32(3);
    for (i, name) in ["x", "y", "z"].iter().enumerate() {
        w.string(name);
        w.u32(4 * i as u32);
        w.u8(7);
        w.u32(1);
    }
    w.u8(0);
    w.u32(12);
    w.u32(12 * n);
    let data: Vec<u8> = xyz[..3 * n as usize].iter().flat_map(|v| v.to_le_bytes()).collect();
    w.bytes(&data);
    w.u8(1);
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn odometry_and_tf_read_the_pose_of_the_child_in_the_parent() {
        let mut w = Writer::new(false);
        put_header(&mut w, 1_700_000_000_123_456_789, "odom");
        w.string("base_link");
        put_iso(&mut w, &Iso::new([1.0, 2.0, 3.0], [1.0, 0.0, 0.0, 0.0]));
        for _ in 0..36 {
            w.f64(0.0);
        }
        let o = odometry(&w.finish()).unwrap();
        assert_eq!((o.stamp_ns, o.parent.as_str(), o.child.as_str()), (1_700_000_000_123_456_789, "odom", "base_link"));
        assert_eq!(o.pose.t, [1.0, 2.0, 3.0]);

        let mut w = Writer::new(true);
        w.u32(2);
        for (i, child) in ["a", "bb"].iter().enumerate() {
            put_header(&mut w, 5 + i as i64, "map");
            w.string(child);
            put_iso(&mut w, &Iso::new([i as f64, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]));
        }
        let tf = tf_message(&w.finish()).unwrap();
        assert_eq!(tf.len(), 2);
        assert_eq!((tf[1].stamp_ns, tf[1].child.as_str(), tf[1].pose.t[0]), (6, "bb", 1.0));
        assert_eq!(tf[1].pose.q, [0.0, 0.0, 0.0, 1.0], "w, x, y, z");
    }

    #[test]
    fn what_is_written_reads_back() {
        let s = Stamped {
            stamp_ns: 1_700_000_000_500_000_000,
            parent: "map".into(),
            child: "b/odom".into(),
            pose: Iso::new([10.0, 5.0, 0.0], [0.9, 0.0, 0.0, 0.3]),
        };
        assert_eq!(tf_message(&tf_message_cdr(std::slice::from_ref(&s))).unwrap(), vec![s.clone()]);
        assert_eq!(odometry(&odometry_cdr(&s)).unwrap(), s);
        let data = point_cloud2_cdr(7, "velodyne", &[1.0f32, 2.0, 3.0]);
        assert_eq!(point_cloud2(&data).unwrap().header, Header { stamp_ns: 7, frame_id: "velodyne".into() });
    }
}
