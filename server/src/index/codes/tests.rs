//! The coded rows' error bound against the f32 dot product, for both codes and rows of
//! every magnitude.
use super::*;
use rand::{rngs::StdRng, Rng, SeedableRng};

fn bound_holds<C: Code>(seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed);
    for dim in [1usize, 7, 8, 33, 256, 1000] {
        let mut rows = CodedRows::<C>::new(dim);
        let mut exact = Vec::new();
        for r in 0..200 {
            let scale = 10f32.powi(r % 20 - 10);
            let row: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0f32..1.0) * scale).collect();
            rows.push(&row);
            exact.push(row);
        }
        let q: Vec<f32> = (0..dim).map(|_| rng.random_range(-3.0f32..3.0)).collect();
        let qn = q.iter().map(|x| x * x).sum::<f32>().sqrt() * (1.0 + 1e-5);
        for (r, row) in exact.iter().enumerate() {
            let (a, b) = rows.dot_bound(r, &q, qn);
            let truth = crate::index::dot(&q, row);
            assert!((truth - a).abs() <= b, "dim {dim} row {r}: |{truth} - {a}| > {b}");
        }
    }
}

#[test]
fn the_int8_bound_holds_for_rows_of_every_magnitude() {
    bound_holds::<I8>(5);
}

#[test]
fn the_f16_bound_holds_for_rows_of_every_magnitude() {
    if super::super::half::supported() {
        bound_holds::<super::super::half::F16>(6);
    }
}

#[test]
fn int8_codes_round_and_saturate() {
    assert_eq!(I8::encode(126.6), I8(127));
    assert_eq!(I8::encode(-300.0), I8(-127));
    assert_eq!(I8::encode(0.4), I8(0));
    let mut rows = CodedRows::<I8>::new(3);
    rows.push(&[0.5, -1.0, 0.25]);
    assert_eq!(rows.codes, vec![I8(64), I8(-127), I8(32)]);
    let (a, b) = rows.dot_bound(0, &[1.0, 1.0, 1.0], 3f32.sqrt() * 1.0001);
    assert!((a - (-0.25)).abs() <= b && b < 0.02, "{a} ± {b}");
}

#[test]
fn the_kernel_matches_the_scalar_sum() {
    let mut rng = StdRng::seed_from_u64(9);
    for n in [0usize, 1, 31, 32, 33, 256, 259] {
        let q: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let c: Vec<I8> = (0..n).map(|_| I8(rng.random_range(-127i8..=127))).collect();
        let want: f64 = q.iter().zip(&c).map(|(a, b)| f64::from(*a) * f64::from(b.0)).sum();
        let got = I8::dot(&q, &c);
        assert!((f64::from(got) - want).abs() <= 1e-4 * (1.0 + want.abs()), "n {n}: {got} vs {want}");
    }
}
