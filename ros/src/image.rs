//! Camera messages to what a place carries: PNG or JPEG bytes for the map's image
//! encoders. `CompressedImage` (JPEG, PNG) goes as it is; a raw `Image` (rgb8, bgr8,
//! mono8, mono16 and their alpha variants) is written to PNG without loss, honouring
//! its row `step` and byte order.

use crate::msgs::{CompressedImage, Image};
use image::{ImageBuffer, Luma, Rgb};

/// The bytes as sent, once they are seen to be JPEG or PNG.
pub fn compressed(m: &CompressedImage) -> Result<Vec<u8>, String> {
    let jpeg = m.data.starts_with(&[0xFF, 0xD8, 0xFF]);
    let png = m.data.starts_with(b"\x89PNG\r\n\x1a\n");
    if jpeg || png {
        return Ok(m.data.to_vec());
    }
    Err(format!("format {:?}: the data is neither JPEG nor PNG (placedb's encoders read those two)", m.format))
}

/// A raw image as PNG.
pub fn raw(m: &Image) -> Result<Vec<u8>, String> {
    let (w, h) = (m.width as usize, m.height as usize);
    let (channels, depth) = match m.encoding.as_str() {
        "rgb8" | "bgr8" => (3, 1),
        "rgba8" | "bgra8" => (4, 1),
        "mono8" | "8UC1" => (1, 1),
        "mono16" | "16UC1" => (1, 2),
        other => {
            return Err(format!("encoding {other:?} is not read; rgb8, bgr8, rgba8, bgra8, mono8 and mono16 are"));
        }
    };
    let step = m.step as usize;
    let row_bytes = w * channels * depth;
    if w == 0 || h == 0 {
        return Err(format!("the image is {w} × {h}"));
    }
    if step < row_bytes || m.data.len() < (h - 1) * step + row_bytes {
        return Err(format!(
            "{} bytes of data with step {step} cannot hold {h} rows of {w} {} pixels",
            m.data.len(),
            m.encoding
        ));
    }
    let rows = (0..h).map(|r| &m.data[r * step..r * step + row_bytes]);
    let mut png = Vec::new();
    let cursor = &mut std::io::Cursor::new(&mut png);
    let fmt = image::ImageFormat::Png;
    let written = if depth == 2 {
        let px: Vec<u16> = rows
            .flat_map(|row| row.chunks_exact(2))
            .map(|b| if m.is_bigendian { u16::from_be_bytes([b[0], b[1]]) } else { u16::from_le_bytes([b[0], b[1]]) })
            .collect();
        ImageBuffer::<Luma<u16>, _>::from_raw(m.width, m.height, px).expect("sized above").write_to(cursor, fmt)
    } else if channels == 1 {
        let px: Vec<u8> = rows.flatten().copied().collect();
        ImageBuffer::<Luma<u8>, _>::from_raw(m.width, m.height, px).expect("sized above").write_to(cursor, fmt)
    } else {
        let bgr = m.encoding.starts_with("bgr");
        let px: Vec<u8> = rows
            .flat_map(|row| row.chunks_exact(channels))
            .flat_map(|p| if bgr { [p[2], p[1], p[0]] } else { [p[0], p[1], p[2]] })
            .collect();
        ImageBuffer::<Rgb<u8>, _>::from_raw(m.width, m.height, px).expect("sized above").write_to(cursor, fmt)
    };
    written.map_err(|e| format!("cannot write the image as PNG: {e}"))?;
    Ok(png)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::Header;

    fn img(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>, big: bool) -> Image<'static> {
        let data: &'static [u8] = Box::leak(data.into_boxed_slice());
        let header = Header { stamp_ns: 0, frame_id: "cam".into() };
        Image { header, height: h, width: w, encoding: encoding.into(), is_bigendian: big, step, data }
    }

    #[test]
    fn raw_encodings_become_the_same_pixels_in_png() {
        // 2 × 2, rows padded to 8 bytes: red, green / blue, white.
        let rgb = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]];
        for enc in ["rgb8", "bgr8"] {
            let mut data = Vec::new();
            for row in rgb.chunks(2) {
                for p in row {
                    data.extend(if enc == "bgr8" { [p[2], p[1], p[0]] } else { *p });
                }
                data.extend([9, 9]);
            }
            let png = raw(&img(enc, 2, 2, 8, data, false)).unwrap();
            let back = image::load_from_memory(&png).unwrap().to_rgb8();
            assert_eq!(back.get_pixel(0, 1).0, [0, 0, 255], "{enc}");
            assert_eq!(back.get_pixel(1, 0).0, [0, 255, 0], "{enc}");
        }
        for big in [false, true] {
            let v: u16 = 40_000;
            let b = if big { v.to_be_bytes() } else { v.to_le_bytes() };
            let png = raw(&img("mono16", 1, 1, 2, b.to_vec(), big)).unwrap();
            let back = image::load_from_memory(&png).unwrap().to_luma16();
            assert_eq!(back.get_pixel(0, 0).0, [40_000]);
        }
        let png = raw(&img("mono8", 3, 1, 3, vec![1, 2, 3], false)).unwrap();
        assert_eq!(image::load_from_memory(&png).unwrap().to_luma8().into_raw(), vec![1, 2, 3]);
    }

    #[test]
    fn what_cannot_be_an_image_is_refused() {
        let e = raw(&img("yuv422", 2, 2, 4, vec![0; 8], false)).unwrap_err();
        assert!(e.contains("yuv422"), "{e}");
        let e = raw(&img("rgb8", 2, 2, 6, vec![0; 11], false)).unwrap_err();
        assert!(e.contains("cannot hold"), "{e}");
        let m = CompressedImage {
            header: Header { stamp_ns: 0, frame_id: String::new() },
            format: "tiff".into(),
            data: b"II*\0",
        };
        assert!(compressed(&m).unwrap_err().contains("neither JPEG nor PNG"));
    }
}
