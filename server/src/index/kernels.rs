//! The distance kernels every index path shares (the scan, the graph, rescoring), in one
//! file so the HNSW benchmark (`bench/ann-candidates`) compiles these very loops.

use crate::model::Metric;

/// The ranking distance of a stored row to a prepared query (smaller is closer): COSINE
/// `1 − ⟨q, x⟩` (both unit length), INNER_PRODUCT `−⟨q, x⟩`, L2 `‖q − x‖²`.
#[inline]
pub fn distance(metric: Metric, q: &[f32], row: &[f32]) -> f32 {
    match metric {
        Metric::L2 => squared_l2(q, row),
        Metric::Cosine => 1.0 - dot(q, row),
        Metric::InnerProduct => -dot(q, row),
    }
}

/// Dot product. On x86-64 with AVX2 and FMA (checked once, at run time) four 8-lane
/// accumulators keep the FMA units busy: the portable loop's adds wait on each other
/// (a ~4-cycle chain per 8 values), which is what a graph walk over cached rows is
/// bound by.
#[inline]
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if fma_ok() {
        // SAFETY: `fma_ok` checked that the CPU has AVX2 and FMA.
        return unsafe { dot_fma(a, b) };
    }
    dot_portable(a, b)
}

/// Whether the AVX2 + FMA kernels run: the CPU has them and `PLACEDB_PORTABLE` is not set
/// (the switch that also turns off the re-ranking's AVX-512 paths), both read once.
#[cfg(target_arch = "x86_64")]
#[inline]
pub fn fma_ok() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| {
        std::env::var_os("PLACEDB_PORTABLE").is_none()
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
    })
}

/// Off x86-64 the portable loops always run.
#[cfg(not(target_arch = "x86_64"))]
pub fn fma_ok() -> bool {
    false
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_fma(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    fold8(
        a.len().min(b.len()),
        |i, s| _mm256_fmadd_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)), s),
        |i| *pa.add(i) * *pb.add(i),
    )
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn squared_l2_fma(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let (pa, pb) = (a.as_ptr(), b.as_ptr());
    fold8(
        a.len().min(b.len()),
        |i, s| {
            let d = _mm256_sub_ps(_mm256_loadu_ps(pa.add(i)), _mm256_loadu_ps(pb.add(i)));
            _mm256_fmadd_ps(d, d, s)
        },
        |i| (*pa.add(i) - *pb.add(i)) * (*pa.add(i) - *pb.add(i)),
    )
}

/// The loop every AVX2 kernel shares (these two, the int8 and the f16 dot products):
/// `step(i, acc)` folds values `i..i + 8` into an accumulator, four accumulators in
/// flight, then `one(i)` takes the last values one by one. Inlined into its callers, so
/// it runs with their target features; they guarantee `i + 8 ≤ n` reads are in bounds.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
pub(super) unsafe fn fold8(
    n: usize,
    step: impl Fn(usize, std::arch::x86_64::__m256) -> std::arch::x86_64::__m256,
    one: impl Fn(usize) -> f32,
) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut i = 0;
    while i + 32 <= n {
        for (j, s) in acc.iter_mut().enumerate() {
            *s = step(i + 8 * j, *s);
        }
        i += 32;
    }
    while i + 8 <= n {
        acc[0] = step(i, acc[0]);
        i += 8;
    }
    let mut total = hsum(_mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3])));
    while i < n {
        total += one(i);
        i += 1;
    }
    total
}

/// The sum of a vector's eight lanes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn hsum(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps::<1>(s, s)))
}

/// The portable dot product: independent accumulators so the compiler vectorises it.
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            acc[i] += x[i] * y[i];
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += x * y;
    }
    s
}

/// Squared Euclidean distance (the same dispatch as [`dot`]).
#[inline]
pub fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if fma_ok() {
        // SAFETY: `fma_ok` checked that the CPU has AVX2 and FMA.
        return unsafe { squared_l2_fma(a, b) };
    }
    squared_l2_portable(a, b)
}

fn squared_l2_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    let mut s: f32 = acc.iter().sum();
    for (x, y) in ra.iter().zip(rb) {
        s += (x - y) * (x - y);
    }
    s
}

/// L2-normalises in place; the caller has already refused zero vectors. The norm is
/// computed in f64, where the square of any finite f32 neither overflows (|x| up to
/// 3.4e38) nor underflows to zero (down to the subnormal 1.4e-45), so huge and tiny
/// vectors come out unit length like any other.
pub fn normalize(v: &mut [f32]) {
    let n = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        v.iter_mut().for_each(|x| *x = (f64::from(*x) / n) as f32);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    /// Whichever kernel runs (CI runs this with and without `PLACEDB_PORTABLE=1`), it
    /// agrees with an f64 sum to f32 rounding, at every length around the lane widths.
    #[test]
    fn kernels_match_an_f64_sum_at_every_length() {
        let mut rng = StdRng::seed_from_u64(3);
        for n in [0usize, 1, 7, 8, 9, 31, 32, 33, 40, 255, 256, 1000] {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let d: f64 = a.iter().zip(&b).map(|(x, y)| f64::from(*x) * f64::from(*y)).sum();
            let l: f64 = a.iter().zip(&b).map(|(x, y)| (f64::from(*x) - f64::from(*y)).powi(2)).sum();
            let tol = 1e-5 * (1.0 + n as f64);
            assert!((f64::from(dot(&a, &b)) - d).abs() <= tol, "dot n {n}");
            assert!((f64::from(squared_l2(&a, &b)) - l).abs() <= tol, "l2 n {n}");
            assert_eq!(dot(&a, &b), dot(&b, &a), "dot is symmetric n {n}");
        }
    }
}
