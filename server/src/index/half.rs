//! IEEE binary16 codes for [`super::codes::CodedRows`]: the conversions and the F16C dot
//! product.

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
    let (qp, hp) = (q.as_ptr(), h.as_ptr());
    super::kernels::fold8(
        q.len().min(h.len()),
        |i, s| {
            let x = _mm256_cvtph_ps(_mm_loadu_si128(hp.add(i).cast()));
            _mm256_fmadd_ps(_mm256_loadu_ps(qp.add(i)), x, s)
        },
        |i| *qp.add(i) * from_f16(*hp.add(i)),
    )
}

/// IEEE binary16: `x ≈ scale · h` with `scale = max |x|`, so `h` lies in [−1, 1].
#[derive(Clone, Copy, Default, Debug, PartialEq)]
pub struct F16(pub u16);

impl super::codes::Code for F16 {
    fn scale(max: f32) -> f32 {
        max
    }
    fn encode(v: f32) -> Self {
        F16(to_f16(v))
    }
    fn decode(self) -> f32 {
        from_f16(self.0)
    }
    #[inline]
    fn dot(q: &[f32], c: &[Self]) -> f32 {
        // SAFETY of the cast: `F16` is a one-field struct of `u16`, same layout.
        dot(q, unsafe { std::slice::from_raw_parts(c.as_ptr().cast::<u16>(), c.len()) })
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
}
