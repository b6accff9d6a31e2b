//! Reduced-precision copies of an index's rows, for a faster exact scan. The f32 scan is
//! bound by memory bandwidth (100 000 × 256-d rows are 100 MB per query); int8 codes are
//! a quarter of that, f16 ones half. Each approximate dot product comes with a bound on
//! its error (the row's coding error, measured when it is stored, plus the float rounding
//! of both sums), so the scan keeps every row that could still be in the true top-k and
//! rescores exactly those in f32: the answer is the f32 scan's, bit for bit.

/// A code for one value of a row scaled by the row's [`Code::scale`].
pub trait Code: Copy + Default + Send + Sync + 'static {
    /// The scale of a row whose largest magnitude is `max` (> 0).
    fn scale(max: f32) -> f32;
    /// The code of `v` (a value divided by its row's scale).
    fn encode(v: f32) -> Self;
    /// The exact f32 value a code stands for.
    fn decode(self) -> f32;
    /// `⟨q, c⟩` with `c` decoded, summed in f32.
    fn dot(q: &[f32], c: &[Self]) -> f32;
}

/// Signed bytes: `x ≈ scale · c` with `scale = max |x| / 127` and `c` in −127..=127.
#[derive(Clone, Copy, Default, Debug, PartialEq)]
pub struct I8(pub i8);

impl Code for I8 {
    fn scale(max: f32) -> f32 {
        max / 127.0
    }
    fn encode(v: f32) -> Self {
        I8(v.round().clamp(-127.0, 127.0) as i8)
    }
    fn decode(self) -> f32 {
        f32::from(self.0)
    }
    #[inline]
    fn dot(q: &[f32], c: &[Self]) -> f32 {
        #[cfg(target_arch = "x86_64")]
        if super::fma_ok() {
            // SAFETY: `fma_ok` checked that the CPU has AVX2 and FMA.
            return unsafe { dot_i8_avx2(q, c) };
        }
        q.iter().zip(c).map(|(a, b)| a * f32::from(b.0)).sum()
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn dot_i8_avx2(q: &[f32], c: &[I8]) -> f32 {
    use std::arch::x86_64::*;
    let (qp, cp) = (q.as_ptr(), c.as_ptr().cast::<i8>());
    super::kernels::fold8(
        q.len().min(c.len()),
        |i, s| {
            let x = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(_mm_loadl_epi64(cp.add(i).cast())));
            _mm256_fmadd_ps(_mm256_loadu_ps(qp.add(i)), x, s)
        },
        |i| *qp.add(i) * f32::from(*cp.add(i)),
    )
}

/// The coded rows of an index, parallel to its f32 rows: each row `x` is stored as
/// `scale · c`, beside `err = ‖x − scale·c‖` and `norm = ‖x‖` (both rounded up), which
/// bound the approximation.
#[derive(Debug, Default)]
pub struct CodedRows<C: Code> {
    dim: usize,
    codes: Vec<C>,
    scale: Vec<f32>,
    err: Vec<f32>,
    norm: Vec<f32>,
}

/// The unit roundoff of f32.
const U: f32 = 1.0 / 16_777_216.0;

fn encode<C: Code>(row: &[f32]) -> (Vec<C>, f32, f32, f32) {
    let max = row.iter().fold(0f32, |m, x| m.max(x.abs()));
    if max == 0.0 {
        return (vec![C::default(); row.len()], 0.0, 0.0, 0.0);
    }
    let scale = C::scale(max);
    let codes: Vec<C> = row.iter().map(|x| C::encode(x / scale)).collect();
    let (mut e2, mut n2) = (0f64, 0f64);
    for (x, c) in row.iter().zip(&codes) {
        let back = f64::from(scale) * f64::from(c.decode());
        e2 += (f64::from(*x) - back).powi(2);
        n2 += f64::from(*x).powi(2);
    }
    // Rounded up, so the bounds they feed stay bounds.
    let up = |v: f64| (v.sqrt() * (1.0 + 1e-6)) as f32 * (1.0 + 4.0 * U);
    (codes, scale, up(e2), up(n2))
}

impl<C: Code> CodedRows<C> {
    pub fn new(dim: usize) -> Self {
        CodedRows { dim, codes: Vec::new(), scale: Vec::new(), err: Vec::new(), norm: Vec::new() }
    }

    pub fn push(&mut self, row: &[f32]) {
        let (codes, scale, err, norm) = encode::<C>(row);
        super::pages::reserve(&mut self.codes, codes.len());
        self.codes.extend_from_slice(&codes);
        self.scale.push(scale);
        self.err.push(err);
        self.norm.push(norm);
    }

    pub fn set(&mut self, r: usize, row: &[f32]) {
        let (codes, scale, err, norm) = encode::<C>(row);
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
        self.codes.len() * std::mem::size_of::<C>() + self.scale.len() * 12
    }

    /// `(a, b)`: `a` approximates `⟨q, x_r⟩` and `|⟨q, x_r⟩ − a| ≤ b` holds also against the
    /// f32 sum the exact scan computes (`q_norm` = ‖q‖, rounded up). The slack term is
    /// twice the worst-case rounding of an n-term f32 dot product, γ_n·‖q‖·‖x‖.
    #[inline]
    pub fn dot_bound(&self, r: usize, q: &[f32], q_norm: f32) -> (f32, f32) {
        let c = &self.codes[r * self.dim..(r + 1) * self.dim];
        let a = self.scale[r] * C::dot(q, c);
        let slack = 2.0 * (self.dim as f32 + 4.0) * U * q_norm * (self.norm[r] + self.err[r]);
        (a, (q_norm * self.err[r] + slack) * (1.0 + 16.0 * U) + f32::MIN_POSITIVE)
    }

    /// ‖x_r‖ rounded up.
    pub fn norm(&self, r: usize) -> f32 {
        self.norm[r]
    }
}

#[cfg(test)]
mod tests;
