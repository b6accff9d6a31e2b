//! Images to model input: PNG or JPEG decoded to RGB8, resized bilinearly with pixel
//! centres aligned, and scaled per channel into one NCHW float32 tensor. Pure functions,
//! written out so a numpy reference (tools/encoders/reference.py) can match them to the
//! last bit; a resampling library's filters and rounding would not.

use std::io::Cursor;

/// Decoded pixels, row-major RGB.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u8>,
}

/// Largest side accepted; bounds the decoder's allocation together with [`MAX_DECODE_BYTES`].
pub const MAX_SIDE: u32 = 8192;
/// What one decode may allocate.
pub const MAX_DECODE_BYTES: u64 = 256 << 20;

/// A reader of a PNG or JPEG (sniffed from its first bytes); anything else is refused.
fn reader(bytes: &[u8]) -> Result<image::ImageReader<Cursor<&[u8]>>, String> {
    if bytes.is_empty() {
        return Err("is empty".into());
    }
    let reader = image::ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| format!("cannot be read: {e}"))?;
    match reader.format() {
        Some(image::ImageFormat::Png | image::ImageFormat::Jpeg) => Ok(reader),
        Some(f) => Err(format!("is {f:?}; send PNG or JPEG")),
        None => Err("is neither PNG nor JPEG (unrecognised first bytes)".into()),
    }
}

/// Width and height from a PNG's or JPEG's header, decoding nothing; refuses what
/// [`decode`] would (not PNG or JPEG, a side past [`MAX_SIDE`]).
pub fn dimensions(bytes: &[u8]) -> Result<(u32, u32), String> {
    let (w, h) = reader(bytes)?.into_dimensions().map_err(|e| format!("cannot be read: {e}"))?;
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(format!("is {w} × {h}; the largest side accepted is {MAX_SIDE}"));
    }
    Ok((w, h))
}

/// Decodes a PNG or JPEG (sniffed from its first bytes). `Err` says what is wrong in
/// words a client can act on.
pub fn decode(bytes: &[u8]) -> Result<Rgb, String> {
    let mut reader = reader(bytes)?;
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(MAX_SIDE);
    limits.max_image_height = Some(MAX_SIDE);
    limits.max_alloc = Some(MAX_DECODE_BYTES);
    reader.limits(limits);
    let img = reader.decode().map_err(|e| format!("cannot be decoded: {e}"))?;
    let rgb = img.to_rgb8();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    if width == 0 || height == 0 {
        return Err("has no pixels".into());
    }
    Ok(Rgb { width, height, pixels: rgb.into_raw() })
}

/// For each output coordinate: the two source indices and the weight of the second.
/// Source position `(o + 0.5) · in / out − 0.5`, clamped to the image.
fn taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|o| {
            let s = ((o as f32 + 0.5) * scale - 0.5).clamp(0.0, (input - 1) as f32);
            let i0 = s.floor() as usize;
            (i0, (i0 + 1).min(input - 1), s - i0 as f32)
        })
        .collect()
}

/// The model input for `img`: `[3, height, width]` values `(v/255 − mean[c]) / std[c]`
/// after a bilinear resize; `mean`/`std` empty mean 0 and 1.
pub fn to_tensor(img: &Rgb, width: usize, height: usize, mean: &[f32], std: &[f32]) -> Vec<f32> {
    let xs = taps(img.width, width);
    let ys = taps(img.height, height);
    let mut out = vec![0f32; 3 * width * height];
    let row = img.width * 3;
    for c in 0..3 {
        let m = mean.get(c).copied().unwrap_or(0.0);
        let s = std.get(c).copied().unwrap_or(1.0);
        let plane = &mut out[c * width * height..(c + 1) * width * height];
        for (oy, &(y0, y1, fy)) in ys.iter().enumerate() {
            let (r0, r1) = (&img.pixels[y0 * row..(y0 + 1) * row], &img.pixels[y1 * row..(y1 + 1) * row]);
            for (ox, &(x0, x1, fx)) in xs.iter().enumerate() {
                let p = |r: &[u8], x: usize| r[x * 3 + c] as f32;
                let top = (1.0 - fx) * p(r0, x0) + fx * p(r0, x1);
                let bottom = (1.0 - fx) * p(r1, x0) + fx * p(r1, x1);
                let v = (1.0 - fy) * top + fy * bottom;
                plane[oy * width + ox] = (v / 255.0 - m) / s;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn img(width: usize, height: usize, f: impl Fn(usize, usize, usize) -> u8) -> Rgb {
        let mut pixels = Vec::new();
        for y in 0..height {
            for x in 0..width {
                pixels.extend((0..3).map(|c| f(x, y, c)));
            }
        }
        Rgb { width, height, pixels }
    }

    #[test]
    fn the_same_size_copies_pixels_and_normalises() {
        let im = img(5, 4, |x, y, c| (x * 40 + y * 7 + c) as u8);
        let t = to_tensor(&im, 5, 4, &[0.5, 0.0, 0.25], &[0.5, 1.0, 2.0]);
        for (c, (m, s)) in [(0.5f32, 0.5f32), (0.0, 1.0), (0.25, 2.0)].iter().enumerate() {
            for y in 0..4 {
                for x in 0..5 {
                    let v = (x * 40 + y * 7 + c) as f32;
                    assert_eq!(t[c * 20 + y * 5 + x], (v / 255.0 - m) / s);
                }
            }
        }
    }

    #[test]
    fn a_linear_ramp_stays_linear_between_pixel_centres() {
        // Halving a horizontal ramp 0, 10, …, 70: output pixel o covers inputs 2o and 2o+1.
        let im = img(8, 2, |x, _, _| (x * 10) as u8);
        let t = to_tensor(&im, 4, 1, &[], &[]);
        for (o, v) in t[..4].iter().enumerate() {
            let want = (2 * o) as f32 * 10.0 + 5.0;
            assert!((v * 255.0 - want).abs() < 1e-3, "{o}: {} vs {want}", v * 255.0);
        }
    }

    #[test]
    fn upscaling_clamps_at_the_borders() {
        let im = img(2, 1, |x, _, _| if x == 0 { 0 } else { 200 });
        let t = to_tensor(&im, 4, 1, &[], &[]);
        let v: Vec<f32> = t[..4].iter().map(|v| v * 255.0).collect();
        assert!((v[0] - 0.0).abs() < 1e-3 && (v[3] - 200.0).abs() < 1e-3, "{v:?}");
        assert!((v[1] - 50.0).abs() < 1e-3 && (v[2] - 150.0).abs() < 1e-3, "{v:?}");
    }

    #[test]
    fn undecodable_bytes_are_refused_with_a_reason() {
        assert!(decode(b"").unwrap_err().contains("empty"));
        assert!(decode(b"GIF89a....").unwrap_err().contains("PNG or JPEG"));
        let mut png = Vec::new();
        let im = image::RgbImage::from_fn(3, 2, |x, y| image::Rgb([x as u8, y as u8, 9]));
        im.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        let ok = decode(&png).unwrap();
        assert_eq!((ok.width, ok.height, &ok.pixels[..3]), (3, 2, &[0u8, 0, 9][..]));
        assert!(decode(&png[..png.len() / 2]).unwrap_err().contains("cannot be decoded"));
    }

    fn png_of(width: u32, height: u32) -> Vec<u8> {
        let mut png = Vec::new();
        let im =
            image::RgbImage::from_fn(width, height, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, (x ^ y) as u8]));
        im.write_to(&mut Cursor::new(&mut png), image::ImageFormat::Png).unwrap();
        png
    }

    proptest::proptest! {
        /// Hostile bytes (a real PNG with bytes flipped, cut or appended) give an answer, never a panic.
        #[test]
        fn damaged_images_never_panic(
            flips in proptest::collection::vec((0usize..4096, proptest::num::u8::ANY), 0..8),
            cut in 0usize..4096,
            w in 1u32..40,
            h in 1u32..40,
        ) {
            let mut png = png_of(w, h);
            for (at, v) in flips {
                let n = png.len();
                png[at % n] = v;
            }
            png.truncate(cut.max(8));
            if let Ok(img) = decode(&png) {
                let t = to_tensor(&img, 7, 5, &[], &[]);
                proptest::prop_assert_eq!(t.len(), 3 * 7 * 5);
            }
        }
    }
}
