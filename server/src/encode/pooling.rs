//! A model's output to descriptors: pooling of `[1, T, C]` tokens (or a ready vector),
//! L2 normalisation, and the patch tokens as local features placed at their patch
//! centres. Pure functions on slices.

use crate::model::{LocalFeatures, Pooling};

/// GeM's exponent (the common choice for retrieval, p = 3) and its clamp, which keeps
/// the cube root of negative activations defined.
const GEM_P: f32 = 3.0;
const GEM_EPS: f32 = 1e-6;

/// `(T, C)` of a token output `[1, T, C]` or `[T, C]`.
pub fn tokens(shape: &[usize]) -> Result<(usize, usize), String> {
    match shape {
        [1, t, c] | [t, c] if *t >= 2 && *c >= 1 => Ok((*t, *c)),
        _ => Err(format!(
            "gives shape {shape:?}; token pooling needs [1, T, C] with T >= 2 (a class token, then patches)"
        )),
    }
}

/// The global descriptor from the output `data` of shape `shape`.
pub fn pool(pooling: Pooling, shape: &[usize], data: &[f32]) -> Result<Vec<f32>, String> {
    if pooling == Pooling::None {
        return match shape {
            [1, d] | [d] if *d >= 1 => Ok(data.to_vec()),
            _ => Err(format!("gives shape {shape:?}; POOLING_NONE needs [1, D]")),
        };
    }
    let (t, c) = tokens(shape)?;
    let patches = &data[c..t * c];
    let n = (t - 1) as f32;
    Ok(match pooling {
        Pooling::Cls => data[..c].to_vec(),
        Pooling::Mean => (0..c).map(|j| patches.chunks_exact(c).map(|p| p[j]).sum::<f32>() / n).collect(),
        Pooling::Gem => (0..c)
            .map(|j| {
                (patches.chunks_exact(c).map(|p| p[j].max(GEM_EPS).powf(GEM_P)).sum::<f32>() / n).powf(1.0 / GEM_P)
            })
            .collect(),
        Pooling::None => unreachable!("handled above"),
    })
}

/// Scales `v` to unit length (a zero vector stays zero).
pub fn l2_normalize(v: &mut [f32]) {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
    v.iter_mut().for_each(|x| *x /= norm);
}

/// Columns × rows of a patch grid of `patches` cells over a `width` × `height` input:
/// the factorisation whose aspect matches the input's.
pub fn grid(patches: usize, width: usize, height: usize) -> Result<(usize, usize), String> {
    let cols = ((patches as f64 * width as f64 / height as f64).sqrt().round() as usize).max(1);
    if !patches.is_multiple_of(cols) {
        return Err(format!("{patches} patch tokens do not form a grid with the input's aspect {width}x{height}"));
    }
    Ok((cols, patches / cols))
}

/// The patch tokens 1..T as local features: descriptor = the token (unit length when
/// `normalize`), keypoint = its patch centre in the original image's pixels, score 1.
pub fn patch_features(
    shape: &[usize],
    data: &[f32],
    input: (usize, usize),
    image: (usize, usize),
    normalize: bool,
) -> Result<LocalFeatures, String> {
    let (t, c) = tokens(shape)?;
    let (cols, rows) = grid(t - 1, input.0, input.1)?;
    let mut descriptors = data[c..t * c].to_vec();
    if normalize {
        descriptors.chunks_exact_mut(c).for_each(l2_normalize);
    }
    let (sx, sy) = (image.0 as f32 / cols as f32, image.1 as f32 / rows as f32);
    let keypoints = (0..t - 1).flat_map(|k| [((k % cols) as f32 + 0.5) * sx, ((k / cols) as f32 + 0.5) * sy]).collect();
    Ok(LocalFeatures { keypoints, descriptors, scores: vec![1.0; t - 1], superfeatures: Vec::new() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 1 class token [9, 9] and patches [1, -2], [3, 4], [5, 0], [-1, 2] (T = 5, C = 2).
    const OUT: [f32; 10] = [9.0, 9.0, 1.0, -2.0, 3.0, 4.0, 5.0, 0.0, -1.0, 2.0];

    #[test]
    fn each_pooling_follows_its_definition() {
        let shape = [1, 5, 2];
        assert_eq!(pool(Pooling::Cls, &shape, &OUT).unwrap(), vec![9.0, 9.0]);
        assert_eq!(pool(Pooling::Mean, &shape, &OUT).unwrap(), vec![2.0, 1.0]);
        let gem = pool(Pooling::Gem, &shape, &OUT).unwrap();
        let e = GEM_EPS.powi(3);
        let want = [((1.0f32 + 27.0 + 125.0 + e) / 4.0).cbrt(), ((e + 64.0 + e + 8.0) / 4.0).cbrt()];
        assert!((gem[0] - want[0]).abs() < 1e-5 && (gem[1] - want[1]).abs() < 1e-5, "{gem:?} vs {want:?}");
        assert_eq!(pool(Pooling::None, &[1, 3], &[1.0, 2.0, 3.0]).unwrap(), vec![1.0, 2.0, 3.0]);
        assert!(pool(Pooling::None, &[1, 5, 2], &OUT).unwrap_err().contains("[1, D]"));
        assert!(pool(Pooling::Mean, &[1, 10], &OUT).unwrap_err().contains("[1, T, C]"));
    }

    #[test]
    fn normalising_gives_unit_length() {
        let mut v = [3.0, 4.0];
        l2_normalize(&mut v);
        assert_eq!(v, [0.6, 0.8]);
        let mut z = [0.0, 0.0];
        l2_normalize(&mut z);
        assert_eq!(z, [0.0, 0.0]);
    }

    #[test]
    fn patches_sit_at_their_centres_in_image_pixels() {
        // 4 patches of a square input: a 2 x 2 grid; the image is 100 x 60 pixels.
        let f = patch_features(&[1, 5, 2], &OUT, (32, 32), (100, 60), false).unwrap();
        assert_eq!(f.keypoints, vec![25.0, 15.0, 75.0, 15.0, 25.0, 45.0, 75.0, 45.0]);
        assert_eq!(f.descriptors, OUT[2..].to_vec());
        assert_eq!(f.scores, vec![1.0; 4]);
        let n = patch_features(&[1, 5, 2], &OUT, (32, 32), (100, 60), true).unwrap();
        assert!(n.descriptors.chunks(2).all(|d| ((d[0] * d[0] + d[1] * d[1]) - 1.0).abs() < 1e-6));
    }

    #[test]
    fn grids_follow_the_input_aspect() {
        assert_eq!(grid(256, 224, 224).unwrap(), (16, 16));
        assert_eq!(grid(8, 32, 16).unwrap(), (4, 2));
        assert_eq!(grid(8, 16, 32).unwrap(), (2, 4));
        assert!(grid(7, 32, 16).is_err());
    }
}
