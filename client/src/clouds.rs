//! Point-cloud files into a `PointCloud`: NumPy `.npy` (N × 3, or N × 4 with intensity),
//! PCD (ASCII or binary), PLY (ASCII or binary, the `vertex` element's x, y, z and an
//! optional intensity) and LAS 1.0–1.4 (uncompressed; scaled coordinates). What a robot
//! logs, read without a dependency. Errors name the file and what to do.

use placedb_proto::v1 as pb;
use std::path::Path;

/// Reads a cloud file by its extension (`.npy`, `.pcd`, `.ply`, `.las`).
pub fn read(path: &Path) -> Result<pb::PointCloud, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    let parsed = match ext.as_str() {
        "npy" => npy(&bytes),
        "pcd" => pcd(&bytes),
        "ply" => ply(&bytes),
        "las" => las(&bytes),
        "laz" => Err("LAZ is compressed: decompress it (laszip -i in.laz -o out.las) or send it with the Python client (laspy[lazrs])".into()),
        _ => Err("unknown cloud format: use .npy, .pcd, .ply or .las".into()),
    };
    parsed.map_err(|e| format!("{}: {e}", path.display()))
}

/// Rows of `cols` values (x, y, z[, intensity]) into a cloud.
fn from_rows(rows: &[f32], cols: usize) -> pb::PointCloud {
    let mut c = pb::PointCloud::default();
    for r in rows.chunks_exact(cols) {
        c.points.extend_from_slice(&r[..3]);
        if cols > 3 {
            c.intensity.push(r[3]);
        }
    }
    c
}

fn take(b: &[u8], at: usize, n: usize) -> Result<&[u8], String> {
    at.checked_add(n).and_then(|end| b.get(at..end)).ok_or_else(|| "the file ends early (truncated?)".to_string())
}

/// `a × b × c` bytes, or an error for a header whose counts cannot be right.
fn bytes_of(a: usize, b: usize, c: usize) -> Result<usize, String> {
    a.checked_mul(b).and_then(|x| x.checked_mul(c)).ok_or_else(|| format!("a header count of {b} cannot be right"))
}

fn npy(b: &[u8]) -> Result<pb::PointCloud, String> {
    if !b.starts_with(b"\x93NUMPY") || b.len() < 10 {
        return Err("not a NumPy .npy file".into());
    }
    let (len, start) = match b[6] {
        1 => (u16::from_le_bytes([b[8], b[9]]) as usize, 10),
        _ => (u32::from_le_bytes(take(b, 8, 4)?.try_into().unwrap()) as usize, 12),
    };
    let header = std::str::from_utf8(take(b, start, len)?).map_err(|_| "the header is not text")?;
    if header.contains("'fortran_order': True") {
        return Err("Fortran-ordered arrays are not read; save with np.ascontiguousarray".into());
    }
    let descr = header.split("'descr':").nth(1).and_then(|s| s.split('\'').nth(1)).ok_or("no 'descr' in the header")?;
    let shape = header.split("'shape':").nth(1).and_then(|s| s.split(')').next()).ok_or("no 'shape' in the header")?;
    let dims: Vec<usize> =
        shape.trim_start_matches([' ', '(']).split(',').filter_map(|d| d.trim().parse().ok()).collect();
    let [n, cols] = dims[..] else { return Err(format!("shape ({shape}): expected (N, 3) or (N, 4)")) };
    if cols != 3 && cols != 4 {
        return Err(format!("shape ({n}, {cols}): expected (N, 3) or (N, 4)"));
    }
    let data = &b[start + len..];
    let values: Vec<f32> = match descr {
        "<f4" => take(data, 0, bytes_of(4, n, cols)?)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect(),
        "<f8" => take(data, 0, bytes_of(8, n, cols)?)?
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
            .collect(),
        d => return Err(format!("dtype {d:?}: expected float32 or float64 (little-endian)")),
    };
    Ok(from_rows(&values, cols))
}

/// Appends one point: columns `xyz` (and `inten`) of a row, read by `get`.
fn push(
    cloud: &mut pb::PointCloud,
    xyz: &[usize],
    inten: Option<usize>,
    get: impl Fn(usize) -> Result<f32, String>,
) -> Result<(), String> {
    for &c in xyz {
        cloud.points.push(get(c)?);
    }
    if let Some(c) = inten {
        cloud.intensity.push(get(c)?);
    }
    Ok(())
}

/// One numeric field of a binary record: its offset, size and kind (`f` float, `i`, `u`).
#[derive(Clone, Copy)]
struct Field {
    offset: usize,
    size: usize,
    kind: u8,
}

fn read_field(rec: &[u8], f: Field, big_endian: bool) -> Result<f32, String> {
    let raw = rec.get(f.offset..f.offset + f.size).ok_or("the file ends early (truncated?)")?;
    let mut a = [0u8; 8];
    a[..f.size].copy_from_slice(raw);
    if big_endian {
        a[..f.size].reverse();
    }
    Ok(match (f.kind, f.size) {
        (b'f', 4) => f32::from_le_bytes(a[..4].try_into().unwrap()),
        (b'f', 8) => f64::from_le_bytes(a) as f32,
        (b'u', n) => (u64::from_le_bytes(a) & (u64::MAX >> (64 - 8 * n))) as f32,
        (b'i', n) => ((u64::from_le_bytes(a) << (64 - 8 * n)) as i64 >> (64 - 8 * n)) as f32,
        (k, n) => return Err(format!("a {n}-byte field of type {:?} is not read", k as char)),
    })
}

/// The x, y, z (and intensity, if any) of `names`, as indices.
fn xyz_columns(names: &[String], intensity: &[&str]) -> Result<(Vec<usize>, Option<usize>), String> {
    let col = |n: &str| names.iter().position(|f| f == n);
    let xyz = ["x", "y", "z"].iter().map(|n| col(n).ok_or(format!("no field {n:?}"))).collect::<Result<_, _>>()?;
    Ok((xyz, intensity.iter().find_map(|n| col(n))))
}

fn pcd(b: &[u8]) -> Result<pb::PointCloud, String> {
    let (mut names, mut sizes, mut kinds, mut counts, mut points) = (vec![], vec![], vec![], vec![], 0usize);
    let mut at = 0;
    let data = loop {
        let end = b[at..].iter().position(|&c| c == b'\n').ok_or("no DATA line in the header")? + at;
        let line = String::from_utf8_lossy(&b[at..end]).trim().to_string();
        at = end + 1;
        let mut words = line.split_whitespace();
        let key = words.next().unwrap_or("");
        let rest: Vec<String> = words.map(str::to_string).collect();
        match key {
            "FIELDS" => names = rest,
            "SIZE" => sizes = rest.iter().map(|s| s.parse().unwrap_or(0)).collect(),
            "TYPE" => kinds = rest.iter().map(|s| s.to_ascii_lowercase().as_bytes()[0]).collect(),
            "COUNT" => counts = rest.iter().map(|s| s.parse().unwrap_or(1)).collect(),
            "POINTS" => points = rest.first().and_then(|s| s.parse().ok()).ok_or("a bad POINTS line")?,
            "DATA" => break rest.first().cloned().unwrap_or_default(),
            _ => {}
        }
    };
    // COUNT may be left out (or short): 1 each.
    counts.resize(names.len(), 1);
    let (xyz, inten) = xyz_columns(&names, &["intensity", "i"])?;
    let mut cloud = pb::PointCloud::default();
    match data.as_str() {
        "ascii" => {
            // A field of COUNT n takes n columns.
            let start: Vec<usize> = (0..names.len()).map(|i| counts[..i].iter().sum()).collect();
            let text = String::from_utf8_lossy(&b[at..]);
            for line in text.lines().filter(|l| !l.trim().is_empty()).take(points) {
                let v: Vec<f32> = line.split_whitespace().map(|s| s.parse().unwrap_or(f32::NAN)).collect();
                let get = |i: usize| v.get(start[i]).copied().ok_or(format!("a data line has {} values", v.len()));
                push(&mut cloud, &xyz, inten, get)?;
            }
        }
        "binary" => {
            let mut fields = Vec::new();
            let mut offset = 0;
            for i in 0..names.len() {
                let (size, kind) =
                    (*sizes.get(i).ok_or("SIZE has fewer entries than FIELDS")?, *kinds.get(i).unwrap_or(&b'f'));
                if ![1, 2, 4, 8].contains(&size) {
                    return Err(format!("field {:?} has SIZE {size}; 1, 2, 4 or 8 bytes are read", names[i]));
                }
                fields.push(Field { offset, size, kind });
                offset = bytes_of(size, counts[i], 1)?.checked_add(offset).ok_or("a record size cannot be right")?;
            }
            for rec in b[at..].chunks(offset.max(1)).take(points) {
                push(&mut cloud, &xyz, inten, |c| read_field(rec, fields[c], false))?;
            }
        }
        other => {
            return Err(format!(
                "DATA {other}: only ascii and binary PCD are read (pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)"
            ))
        }
    }
    if cloud.points.len() != 3 * points {
        return Err(format!("the header says {points} points, the data holds {}", cloud.points.len() / 3));
    }
    Ok(cloud)
}

fn ply(b: &[u8]) -> Result<pb::PointCloud, String> {
    if !b.starts_with(b"ply") {
        return Err("not a PLY file".into());
    }
    let end = b.windows(10).position(|w| w == b"end_header").ok_or("no end_header")?;
    let header = String::from_utf8_lossy(&b[..end]);
    let mut data = end + 10;
    while data < b.len() && b[data] != b'\n' {
        data += 1;
    }
    data += 1;
    let (mut format, mut n, mut in_vertex, mut seen_vertex) = (String::new(), 0usize, false, false);
    let (mut names, mut fields, mut offset) = (Vec::new(), Vec::new(), 0usize);
    for line in header.lines() {
        let w: Vec<&str> = line.split_whitespace().collect();
        match w.as_slice() {
            ["format", f, ..] => format = f.to_string(),
            ["element", "vertex", count] => {
                (in_vertex, seen_vertex) = (true, true);
                n = count.parse().map_err(|_| "a bad vertex count")?;
            }
            ["element", ..] if !seen_vertex => return Err("the vertex element must come first".into()),
            ["element", ..] => in_vertex = false,
            ["property", "list", ..] if in_vertex => return Err("list properties on vertices are not read".into()),
            ["property", ty, name] if in_vertex => {
                let (size, kind) = match *ty {
                    "float" | "float32" => (4, b'f'),
                    "double" | "float64" => (8, b'f'),
                    "uchar" | "uint8" => (1, b'u'),
                    "char" | "int8" => (1, b'i'),
                    "ushort" | "uint16" => (2, b'u'),
                    "short" | "int16" => (2, b'i'),
                    "uint" | "uint32" => (4, b'u'),
                    "int" | "int32" => (4, b'i'),
                    t => return Err(format!("property type {t:?} is not read")),
                };
                names.push(name.to_string());
                fields.push(Field { offset, size, kind });
                offset += size;
            }
            _ => {}
        }
    }
    let (xyz, inten) = xyz_columns(&names, &["intensity", "scalar_intensity", "scalar_Intensity"])?;
    let mut cloud = pb::PointCloud::default();
    match format.as_str() {
        "ascii" => {
            let text = String::from_utf8_lossy(&b[data.min(b.len())..]);
            for line in text.lines().filter(|l| !l.trim().is_empty()).take(n) {
                let v: Vec<f32> = line.split_whitespace().map(|s| s.parse().unwrap_or(f32::NAN)).collect();
                let get = |i: usize| v.get(i).copied().ok_or(format!("a vertex line has {} values", v.len()));
                push(&mut cloud, &xyz, inten, get)?;
            }
        }
        "binary_little_endian" | "binary_big_endian" => {
            let big = format == "binary_big_endian";
            let body = take(b, data, bytes_of(n, offset, 1)?)?;
            for rec in body.chunks_exact(offset.max(1)) {
                push(&mut cloud, &xyz, inten, |c| read_field(rec, fields[c], big))?;
            }
        }
        f => return Err(format!("format {f:?}: expected ascii, binary_little_endian or binary_big_endian")),
    }
    if cloud.points.len() != 3 * n {
        return Err(format!("the header says {n} vertices, the data holds {}", cloud.points.len() / 3));
    }
    Ok(cloud)
}

fn las(b: &[u8]) -> Result<pb::PointCloud, String> {
    if !b.starts_with(b"LASF") {
        return Err("not a LAS file".into());
    }
    let u16_at = |at| take(b, at, 2).map(|s| u16::from_le_bytes(s.try_into().unwrap()));
    let u32_at = |at| take(b, at, 4).map(|s| u32::from_le_bytes(s.try_into().unwrap()));
    let f64_at = |at| take(b, at, 8).map(|s| f64::from_le_bytes(s.try_into().unwrap()));
    let (minor, offset, format, record) =
        (take(b, 25, 1)?[0], u32_at(96)? as usize, take(b, 104, 1)?[0], u16_at(105)? as usize);
    if format & 0xC0 != 0 {
        return Err("the points are LAZ-compressed: decompress them (laszip) or use the Python client".into());
    }
    if record < 20 {
        return Err(format!("a point record of {record} bytes is too short"));
    }
    let mut n = u32_at(107)? as u64;
    if minor >= 4 && n == 0 {
        n = take(b, 247, 8).map(|s| u64::from_le_bytes(s.try_into().unwrap()))?;
    }
    let scale = [f64_at(131)?, f64_at(139)?, f64_at(147)?];
    let origin = [f64_at(155)?, f64_at(163)?, f64_at(171)?];
    let body = take(b, offset, bytes_of(n as usize, record, 1)?)?;
    let mut cloud = pb::PointCloud::default();
    for rec in body.chunks_exact(record) {
        for k in 0..3 {
            let raw = i32::from_le_bytes(rec[4 * k..4 * k + 4].try_into().unwrap());
            cloud.points.push((raw as f64 * scale[k] + origin[k]) as f32);
        }
        cloud.intensity.push(u16::from_le_bytes([rec[12], rec[13]]) as f32);
    }
    Ok(cloud)
}

#[cfg(test)]
mod tests;
