//! Each format written the way its usual writers do and read back.

use super::*;

fn sample() -> (Vec<[f32; 3]>, Vec<f32>) {
    let pts = (0..50).map(|i| [i as f32 * 0.5 - 3.25, (i * 7 % 13) as f32 - 6.0, 0.125 * i as f32]).collect();
    (pts, (0..50).map(|i| (i * 3) as f32).collect())
}

fn write(name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("placedb-clouds-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::write(&path, bytes).unwrap();
    path
}

fn check(c: &pb::PointCloud, with_intensity: bool) {
    let (pts, inten) = sample();
    assert_eq!(c.points, pts.concat());
    assert_eq!(c.intensity, if with_intensity { inten } else { vec![] });
}

#[test]
fn npy_float32_and_float64_with_and_without_intensity() {
    let (pts, inten) = sample();
    let npy = |descr: &str, cols: usize, rows: Vec<f64>| {
        let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': ({}, {cols}), }}", pts.len());
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut b = b"\x93NUMPY\x01\x00".to_vec();
        b.extend((header.len() as u16).to_le_bytes());
        b.extend(header.as_bytes());
        for v in rows {
            if descr == "<f4" {
                b.extend((v as f32).to_le_bytes());
            } else {
                b.extend(v.to_le_bytes());
            }
        }
        b
    };
    let three: Vec<f64> = pts.iter().flat_map(|p| p.map(f64::from)).collect();
    let four: Vec<f64> = pts.iter().zip(&inten).flat_map(|(p, i)| [p[0], p[1], p[2], *i].map(f64::from)).collect();
    check(&read(&write("a.npy", &npy("<f4", 3, three.clone()))).unwrap(), false);
    check(&read(&write("b.npy", &npy("<f8", 4, four))).unwrap(), true);
    let e = read(&write("c.npy", &npy("<i4", 3, three))).unwrap_err();
    assert!(e.contains("c.npy") && e.contains("float32"), "{e}");
}

#[test]
fn pcd_ascii_and_binary() {
    let (pts, inten) = sample();
    let head = |data: &str| {
        format!(
            "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n",
            n = pts.len()
        )
    };
    let mut ascii = head("ascii");
    for (p, i) in pts.iter().zip(&inten) {
        ascii += &format!("{} {} {} {}\n", p[0], p[1], p[2], i);
    }
    check(&read(&write("a.pcd", ascii.as_bytes())).unwrap(), true);
    let mut bin = head("binary").into_bytes();
    for (p, i) in pts.iter().zip(&inten) {
        [p[0], p[1], p[2], *i].iter().for_each(|v| bin.extend(v.to_le_bytes()));
    }
    check(&read(&write("b.pcd", &bin)).unwrap(), true);
    let e = read(&write("c.pcd", &bin[..bin.len() - 9])).unwrap_err();
    assert!(e.contains("c.pcd") && e.contains("truncated"), "{e}");
    let e = read(&write("d.pcd", head("binary_compressed").as_bytes())).unwrap_err();
    assert!(e.contains("binary_compressed") && e.contains("d.pcd"), "{e}");
    // Headers that do not add up are errors, not panics.
    let short_count = ascii.replace("COUNT 1 1 1 1", "COUNT 1");
    check(&read(&write("e.pcd", short_count.as_bytes())).unwrap(), true);
    let wide = String::from_utf8_lossy(&bin).replace("SIZE 4 4 4 4", "SIZE 16 4 4 4").into_bytes();
    assert!(read(&write("f.pcd", &wide)).unwrap_err().contains("SIZE 16"));
    let huge = head("binary").replace("COUNT 1 1 1 1", "COUNT 1 1 1 4611686018427387904");
    assert!(read(&write("g.pcd", huge.as_bytes())).unwrap_err().contains("cannot be right"));
}

#[test]
fn ply_ascii_and_both_binaries() {
    let (pts, _) = sample();
    let head = |format: &str| {
        format!(
            "ply\nformat {format} 1.0\ncomment by test\nelement vertex {}\nproperty float x\nproperty float y\nproperty double z\nproperty uchar red\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
            pts.len()
        )
    };
    let mut ascii = head("ascii");
    for p in &pts {
        ascii += &format!("{} {} {} 7\n", p[0], p[1], p[2]);
    }
    check(&read(&write("a.ply", ascii.as_bytes())).unwrap(), false);
    for (name, big) in [("b.ply", false), ("c.ply", true)] {
        let mut bin = head(if big { "binary_big_endian" } else { "binary_little_endian" }).into_bytes();
        for p in &pts {
            let (x, y, z) = (p[0], p[1], p[2] as f64);
            if big {
                bin.extend(x.to_be_bytes().into_iter().chain(y.to_be_bytes()).chain(z.to_be_bytes()));
            } else {
                bin.extend(x.to_le_bytes().into_iter().chain(y.to_le_bytes()).chain(z.to_le_bytes()));
            }
            bin.push(7);
        }
        check(&read(&write(name, &bin)).unwrap(), false);
    }
}

#[test]
fn las_scaled_coordinates_and_intensity() {
    let (pts, inten) = sample();
    let (record, offset) = (20usize, 227usize);
    let mut b = vec![0u8; offset];
    b[..4].copy_from_slice(b"LASF");
    (b[24], b[25]) = (1, 2);
    b[94..96].copy_from_slice(&(offset as u16).to_le_bytes());
    b[96..100].copy_from_slice(&(offset as u32).to_le_bytes());
    b[104] = 0;
    b[105..107].copy_from_slice(&(record as u16).to_le_bytes());
    b[107..111].copy_from_slice(&(pts.len() as u32).to_le_bytes());
    for (k, at) in [131, 139, 147].into_iter().enumerate() {
        b[at..at + 8].copy_from_slice(&0.125f64.to_le_bytes());
        b[at + 24..at + 32].copy_from_slice(&(k as f64 * 10.0).to_le_bytes());
    }
    for (p, i) in pts.iter().zip(&inten) {
        let mut rec = vec![0u8; record];
        for k in 0..3 {
            let raw = ((p[k] as f64 - k as f64 * 10.0) / 0.125).round() as i32;
            rec[4 * k..4 * k + 4].copy_from_slice(&raw.to_le_bytes());
        }
        rec[12..14].copy_from_slice(&(*i as u16).to_le_bytes());
        b.extend(rec);
    }
    check(&read(&write("a.las", &b)).unwrap(), true);
    b[104] = 0x80 | 1;
    assert!(read(&write("b.las", &b)).unwrap_err().contains("LAZ"));
    assert!(read(&write("c.laz", &b)).unwrap_err().contains("laszip"));
    assert!(read(&write("d.xyz", &b)).unwrap_err().contains(".npy, .pcd, .ply or .las"));
}
