//! `sensor_msgs/PointCloud2` to placedb's `PointCloud`: x, y, z (and intensity where
//! the cloud has it) read through the cloud's own field layout — any offsets, point
//! step and row step, FLOAT32 or FLOAT64 coordinates, either byte order, organized
//! (height > 1) or not. Points with a non-finite coordinate (an organized cloud's
//! misses) are dropped.

use crate::msgs::{PointCloud2, PointField};

/// Bytes of each PointField datatype, 1 (INT8) to 8 (FLOAT64).
fn size_of(datatype: u8) -> Option<usize> {
    match datatype {
        1 | 2 => Some(1),
        3 | 4 => Some(2),
        5..=7 => Some(4),
        8 => Some(8),
        _ => None,
    }
}

/// One field's value in a point, as f64.
fn read(bytes: &[u8], datatype: u8, big: bool) -> f64 {
    macro_rules! num {
        ($t:ty, $n:expr) => {{
            let b: [u8; $n] = bytes[..$n].try_into().expect("checked against point_step");
            (if big { <$t>::from_be_bytes(b) } else { <$t>::from_le_bytes(b) }) as f64
        }};
    }
    match datatype {
        1 => bytes[0] as i8 as f64,
        2 => bytes[0] as f64,
        3 => num!(i16, 2),
        4 => num!(u16, 2),
        5 => num!(i32, 4),
        6 => num!(u32, 4),
        7 => num!(f32, 4),
        _ => num!(f64, 8),
    }
}

/// The cloud's points (x, y, z row-major) and intensities (empty if it has none).
pub fn points(pc: &PointCloud2) -> Result<(Vec<f32>, Vec<f32>), String> {
    let find = |name: &str| pc.fields.iter().find(|f| f.name == name);
    let names = || pc.fields.iter().map(|f| f.name.as_str()).collect::<Vec<_>>().join(", ");
    let mut xyz = Vec::with_capacity(3);
    for axis in ["x", "y", "z"] {
        let f = find(axis).ok_or_else(|| format!("the cloud has no {axis:?} field (its fields: {})", names()))?;
        if !matches!(f.datatype, 7 | 8) {
            return Err(format!(
                "field {axis:?} has datatype {}; x, y and z must be FLOAT32 (7) or FLOAT64 (8)",
                f.datatype
            ));
        }
        xyz.push(f);
    }
    let intensity = find("intensity").or_else(|| find("i"));
    let step = pc.point_step as usize;
    let check = |f: &PointField| {
        let size =
            size_of(f.datatype).ok_or_else(|| format!("field {:?} has unknown datatype {}", f.name, f.datatype))?;
        if f.offset as usize + size > step {
            return Err(format!("field {:?} at offset {} overruns point_step {step}", f.name, f.offset));
        }
        Ok(())
    };
    for f in xyz.iter().copied().chain(intensity) {
        check(f)?;
    }
    let (h, w) = (pc.height as usize, pc.width as usize);
    let row = pc.row_step as usize;
    if h > 0 && w > 0 && (step == 0 || row < w.saturating_mul(step)) {
        return Err(format!("row_step {row} is less than width {w} × point_step {step}"));
    }
    let need = if h == 0 { 0 } else { (h - 1).saturating_mul(row).saturating_add(w.saturating_mul(step)) };
    if pc.data.len() < need {
        return Err(format!("data holds {} bytes; height {h} × row_step {row} needs {need}", pc.data.len()));
    }
    let big = pc.is_bigendian;
    let mut out = Vec::with_capacity(3 * h * w);
    let mut out_i = Vec::with_capacity(if intensity.is_some() { h * w } else { 0 });
    for r in 0..h {
        for c in 0..w {
            let p = &pc.data[r * row + c * step..][..step];
            let v = xyz.iter().map(|f| read(&p[f.offset as usize..], f.datatype, big)).collect::<Vec<_>>();
            if v.iter().any(|x| !x.is_finite()) {
                continue;
            }
            out.extend(v.iter().map(|&x| x as f32));
            if let Some(f) = intensity {
                out_i.push(read(&p[f.offset as usize..], f.datatype, big) as f32);
            }
        }
    }
    Ok((out, out_i))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{point_cloud2, point_cloud2_cdr, Header};
    use proptest::prelude::*;

    fn field(name: &str, offset: u32, datatype: u8) -> PointField {
        PointField { name: name.into(), offset, datatype, count: 1 }
    }

    /// Packs points into a layout: each field's (name, offset, datatype), a point step
    /// and row padding, in either byte order.
    fn pack(points: &[[f64; 4]], fields: &[PointField], step: u32, width: u32, pad: u32, big: bool) -> Vec<u8> {
        let height = points.len() as u32 / width;
        let row = width * step + pad;
        let mut data = vec![0xAB; (height * row) as usize];
        for (i, p) in points.iter().enumerate() {
            let (r, c) = (i as u32 / width, i as u32 % width);
            let at = (r * row + c * step) as usize;
            for f in fields {
                let v = match f.name.as_str() {
                    "x" => p[0],
                    "y" => p[1],
                    "z" => p[2],
                    _ => p[3],
                };
                let bytes: Vec<u8> = match (f.datatype, big) {
                    (7, false) => (v as f32).to_le_bytes().to_vec(),
                    (7, true) => (v as f32).to_be_bytes().to_vec(),
                    (8, false) => v.to_le_bytes().to_vec(),
                    (8, true) => v.to_be_bytes().to_vec(),
                    (4, false) => (v as u16).to_le_bytes().to_vec(),
                    (4, true) => (v as u16).to_be_bytes().to_vec(),
                    (2, _) => vec![v as u8],
                    _ => unreachable!(),
                };
                let o = at + f.offset as usize;
                data[o..o + bytes.len()].copy_from_slice(&bytes);
            }
        }
        data
    }

    fn cloud<'a>(
        data: &'a [u8],
        fields: Vec<PointField>,
        step: u32,
        width: u32,
        height: u32,
        pad: u32,
        big: bool,
    ) -> PointCloud2<'a> {
        PointCloud2 {
            header: Header { stamp_ns: 0, frame_id: "velodyne".into() },
            height,
            width,
            fields,
            is_bigendian: big,
            point_step: step,
            row_step: width * step + pad,
            data,
        }
    }

    #[test]
    fn what_msgs_writes_reads_back_as_points() {
        let pts = [1.0f32, 2.0, 3.0, -4.0, 5.5, 6.0];
        let data = point_cloud2_cdr(7, "velodyne", &pts);
        let pc = point_cloud2(&data).unwrap();
        assert_eq!(points(&pc).unwrap().0, pts.to_vec());
    }

    proptest! {
        /// Every layout reads back the points packed into it: float32 or float64 axes at
        /// any order of offsets, an intensity of several types or none, padding between
        /// points and rows, either byte order, organized or not.
        #[test]
        fn any_layout_reads_back_its_points(
            seed in any::<u64>(),
            wide in any::<bool>(),
            big in any::<bool>(),
            order in Just([0usize, 1, 2]).prop_shuffle(),
            intensity in 0u8..4,
            gap in 0u32..5,
            pad in 0u32..9,
            organized in any::<bool>(),
        ) {
            let mut rng = seed;
            let mut next = || { rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407); ((rng >> 33) as f64 / (1u64 << 31) as f64) * 100.0 - 50.0 };
            let truth: Vec<[f64; 4]> = (0..12).map(|_| [next(), next(), next(), (next() + 50.0).round()]).collect();
            let (dt, size) = if wide { (8u8, 8u32) } else { (7, 4) };
            let mut fields = Vec::new();
            let mut offset = 0;
            for &axis in &order {
                fields.push(field(["x", "y", "z"][axis], offset, dt));
                offset += size + gap;
            }
            let idt = [0u8, 7, 4, 2][intensity as usize];
            if idt != 0 {
                offset = offset.next_multiple_of(4);
                fields.push(field("intensity", offset, idt));
                offset += 4;
            }
            let step = offset + gap;
            let width = if organized { 4 } else { 12 };
            let data = pack(&truth, &fields, step, width, pad, big);
            let pc = cloud(&data, fields, step, width, 12 / width, pad, big);
            let (xyz, i) = points(&pc).unwrap();
            prop_assert_eq!(xyz.len(), 36);
            for (k, p) in truth.iter().enumerate() {
                for a in 0..3 {
                    prop_assert!((f64::from(xyz[3 * k + a]) - p[a]).abs() < 1e-4 * p[a].abs().max(1.0));
                }
            }
            if idt == 0 { prop_assert!(i.is_empty()); } else { prop_assert_eq!(i.len(), 12); prop_assert_eq!(f64::from(i[5]), truth[5][3]); }
        }
    }

    #[test]
    fn an_organized_cloud_drops_its_misses() {
        let fields = vec![field("x", 0, 7), field("y", 4, 7), field("z", 8, 7)];
        let mut pts = vec![[1.0, 2.0, 3.0, 0.0]; 6];
        pts[1][0] = f64::NAN;
        pts[4][2] = f64::INFINITY;
        let data = pack(&pts, &fields, 16, 3, 0, false);
        let (xyz, _) = points(&cloud(&data, fields, 16, 3, 2, 0, false)).unwrap();
        assert_eq!(xyz.len(), 12, "4 of 6 points are finite");
    }

    #[test]
    fn broken_layouts_are_refused_naming_what_is_wrong() {
        let xy = vec![field("x", 0, 7), field("y", 4, 7)];
        let data = vec![0u8; 64];
        let e = points(&cloud(&data, xy.clone(), 8, 8, 1, 0, false)).unwrap_err();
        assert!(e.contains("no \"z\" field") && e.contains("x, y"), "{e}");
        let mut ints = xy.clone();
        ints.push(field("z", 8, 5));
        let e = points(&cloud(&data, ints, 12, 4, 1, 0, false)).unwrap_err();
        assert!(e.contains("FLOAT32"), "{e}");
        let mut over = xy.clone();
        over.push(field("z", 8, 7));
        let e = points(&cloud(&data, over.clone(), 10, 4, 1, 0, false)).unwrap_err();
        assert!(e.contains("overruns point_step"), "{e}");
        let e = points(&cloud(&data, over, 12, 8, 1, 0, false)).unwrap_err();
        assert!(e.contains("needs 96"), "{e}");
    }
}
