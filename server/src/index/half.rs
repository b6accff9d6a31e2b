//! Half-precision copies of an index's rows, for a faster exact scan. The f32 scan is
//! bound by memory bandwidth (100 000 × 256-d rows are 100 MB per query); f16 rows are
//! half of that. Each approximate dot product comes with a bound on its error (the row's
//! rounding error, measured when it is stored, plus the float rounding of both sums), so
//! the scan can keep every row that could still be in the true top-k and rescore exactly
//! those in f32: the answer is the f32 scan's, bit for bit.

/// f32 → IEEE binary16 bits, rounding to nearest even; past the range → ±inf. (Inputs
/// here are scaled into [-1, 1].)
pub fn to_f16(x: f32) -> u16 {
    let b = x.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xff) as i32;
    let man = b & 0x7f_ffff;
    if exp == 0xff {
        return sign | 0x7c00 | if man != 0 { 0x200 } else { 0 };
    }
    let e = exp - 127 + 15;
    if e >= 0x1f {
        return sign | 0x7c00;
    }
    if e <= 0 {
        if e < -10 {
            return sign;
        }
        let m = man | 0x80_0000;
        let shift = (14 - e) as u32;
        let half = 1u32 << (shift - 1);
        let (mut r, rem) = (m >> shift, m & ((1 << shift) - 1));
        if rem > half || (rem == half && r & 1 == 1) {
            r += 1;
        }
        return sign | r as u16;
    }
    let mut r = ((e as u32) << 10) | (man >> 13);
    let rem = man & 0x1fff;
    if rem > 0x1000 || (rem == 0x1000 && r & 1 == 1) {
        r += 1; // a carry into the exponent is the right rounding too
    }
    sign | r as u16
}

/// IEEE binary16 bits → f32 (exact; what F16C's conversion gives).
pub fn from_f16(h: u16) -> f32 {
    let sign = ((h & 0x8000) as u32) << 16;
    let exp = ((h >> 10) & 0x1f) as u32;
    let man = (h & 0x3ff) as u32;
    match exp {
        0 => {
            let v = man as f32 * (1.0 / 16_777_216.0);
            if sign != 0 {
                -v
            } else {
                v
            }
        }
        0x1f => f32::from_bits(sign | 0x7f80_0000 | (man << 13)),
        _ => f32::from_bits(sign | ((exp + 112) << 23) | (man << 13)),
    }
}

/// Whether this CPU runs the f16 kernel (AVX2, FMA and F16C); elsewhere the index keeps
/// no f16 rows and scans f32 as before.
pub fn supported() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("f16c")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `⟨q, h⟩` for f16 `h`; only called where [`supported`] said yes.
#[inline]
pub fn dot(q: &[f32], h: &[u16]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: callers check `supported()` (AVX2, FMA, F16C) before building f16 rows.
        unsafe { dot_avx2(q, h) }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        q.iter().zip(h).map(|(a, b)| a * from_f16(*b)).sum()
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn dot_avx2(q: &[f32], h: &[u16]) -> f32 {
    use std::arch::x86_64::*;
    let n = q.len().min(h.len());
    let (qp, hp) = (q.as_ptr(), h.as_ptr());
    let mut acc = [_mm256_setzero_ps(); 4];
    let mut i = 0;
    while i + 32 <= n {
        for (j, a) in acc.iter_mut().enumerate() {
            let x = _mm256_cvtph_ps(_mm_loadu_si128(hp.add(i + 8 * j) as *const __m128i));
            *a = _mm256_fmadd_ps(_mm256_loadu_ps(qp.add(i + 8 * j)), x, *a);
        }
        i += 32;
    }
    while i + 8 <= n {
        let x = _mm256_cvtph_ps(_mm_loadu_si128(hp.add(i) as *const __m128i));
        acc[0] = _mm256_fmadd_ps(_mm256_loadu_ps(qp.add(i)), x, acc[0]);
        i += 8;
    }
    let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
    let mut lanes = [0f32; 8];
    _mm256_storeu_ps(lanes.as_mut_ptr(), s);
    let mut total: f32 = lanes.iter().sum();
    while i < n {
        total += *qp.add(i) * from_f16(*hp.add(i));
        i += 1;
    }
    total
}

/// The f16 rows of an index, parallel to its f32 rows: each row `x` is stored as
/// `scale · h` with `h = f16(x / scale)`, `scale = max |x_i|`, beside `err = ‖x − scale·h‖`
/// and `norm = ‖x‖` (both rounded up), which bound the approximation.
#[derive(Debug, Default)]
pub struct HalfRows {
    dim: usize,
    codes: Vec<u16>,
    scale: Vec<f32>,
    err: Vec<f32>,
    norm: Vec<f32>,
}

/// The unit roundoff of f32.
const U: f32 = 1.0 / 16_777_216.0;

fn encode(row: &[f32]) -> (Vec<u16>, f32, f32, f32) {
    let scale = row.iter().fold(0f32, |m, x| m.max(x.abs()));
    if scale == 0.0 {
        return (vec![0; row.len()], 0.0, 0.0, 0.0);
    }
    let codes: Vec<u16> = row.iter().map(|x| to_f16(x / scale)).collect();
    let (mut e2, mut n2) = (0f64, 0f64);
    for (x, h) in row.iter().zip(&codes) {
        let back = f64::from(scale) * f64::from(from_f16(*h));
        e2 += (f64::from(*x) - back).powi(2);
        n2 += f64::from(*x).powi(2);
    }
    // Rounded up, so the bounds they feed stay bounds.
    let up = |v: f64| (v.sqrt() * (1.0 + 1e-6)) as f32 * (1.0 + 4.0 * U);
    (codes, scale, up(e2), up(n2))
}

impl HalfRows {
    pub fn new(dim: usize) -> Self {
        HalfRows { dim, ..Default::default() }
    }

    pub fn push(&mut self, row: &[f32]) {
        let (codes, scale, err, norm) = encode(row);
        self.codes.extend_from_slice(&codes);
        self.scale.push(scale);
        self.err.push(err);
        self.norm.push(norm);
    }

    pub fn set(&mut self, r: usize, row: &[f32]) {
        let (codes, scale, err, norm) = encode(row);
        self.codes[r * self.dim..(r + 1) * self.dim].copy_from_slice(&codes);
        (self.scale[r], self.err[r], self.norm[r]) = (scale, err, norm);
    }

    /// Moves the last row into `r` and drops the last (the index's swap-remove).
    pub fn swap_remove(&mut self, r: usize) {
        let last = self.scale.len() - 1;
        if r != last {
            self.codes.copy_within(last * self.dim..(last + 1) * self.dim, r * self.dim);
        }
        self.codes.truncate(last * self.dim);
        self.scale.swap_remove(r);
        self.err.swap_remove(r);
        self.norm.swap_remove(r);
    }

    pub fn bytes(&self) -> usize {
        self.codes.len() * 2 + self.scale.len() * 12
    }

    /// `(a, b)`: `a` approximates `⟨q, x_r⟩` and `|⟨q, x_r⟩ − a| ≤ b` holds also against the
    /// f32 sum the exact scan computes (`q_norm` = ‖q‖, rounded up). The slack term is
    /// twice the worst-case rounding of an n-term f32 dot product, γ_n·‖q‖·‖x‖.
    #[inline]
    pub fn dot_bound(&self, r: usize, q: &[f32], q_norm: f32) -> (f32, f32) {
        let h = &self.codes[r * self.dim..(r + 1) * self.dim];
        let a = self.scale[r] * dot(q, h);
        let slack = 2.0 * (self.dim as f32 + 4.0) * U * q_norm * (self.norm[r] + self.err[r]);
        (a, (q_norm * self.err[r] + slack) * (1.0 + 16.0 * U) + f32::MIN_POSITIVE)
    }

    /// ‖x_r‖ rounded up.
    pub fn norm(&self, r: usize) -> f32 {
        self.norm[r]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn conversions_round_trip_and_round_to_nearest() {
        for bits in 0u16..=0xffff {
            let x = from_f16(bits);
            if x.is_nan() {
                continue;
            }
            assert_eq!(to_f16(x), bits, "{bits:#06x} = {x}");
        }
        assert_eq!(from_f16(to_f16(1.0 + 1.0 / 4096.0)), 1.0, "ties to even");
        assert_eq!(from_f16(to_f16(65_520.0)), f32::INFINITY);
        assert_eq!(from_f16(to_f16(1e-9)), 0.0);
    }

    #[test]
    fn the_bound_holds_for_rows_of_every_magnitude() {
        use rand::{rngs::StdRng, Rng, SeedableRng};
        if !supported() {
            return;
        }
        let mut rng = StdRng::seed_from_u64(5);
        for dim in [1usize, 7, 8, 33, 256, 1000] {
            let mut rows = HalfRows::new(dim);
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
}
