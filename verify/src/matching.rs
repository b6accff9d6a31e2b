//! Descriptor correspondences: all pairwise squared L2 distances in matrix-product form
//! (`‖x‖² + ‖y‖² − 2⟨x, y⟩`), then mutual nearest neighbours with an optional Lowe ratio
//! test. Shared by RANSAC verification and Super-feature matching.
//!
//! Two backends compute the same thing. On CPUs with AVX-512 a fused kernel computes the
//! products tile by tile in registers and folds each tile straight into the per-row
//! nearest/second-nearest and the per-column minimum, so the `|a| × |b|` matrix is never
//! written or re-read (this is what brings one query's 25 candidates under the re-ranking
//! budget). Elsewhere faer's GEMM writes the matrix and two passes reduce it. Both
//! break ties towards the lowest column index, so they agree up to float rounding.

use faer::linalg::matmul::matmul;
use faer::{Accum, MatMut, MatRef, Par};

/// One correspondence: row `query` of the first set ↔ row `candidate` of the second.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Match {
    pub query: usize,
    pub candidate: usize,
    /// Euclidean descriptor distance.
    pub distance: f32,
}

/// Per query row: nearest candidate row and the two smallest squared distances; per
/// candidate row: the smallest squared distance to any query row.
#[derive(Debug, Default, PartialEq)]
struct Nearest {
    best: Vec<usize>,
    d1: Vec<f32>,
    d2: Vec<f32>,
    col_min: Vec<f32>,
}

/// Squared L2 distances between the rows of `a` and of `b` (both row-major, `dim`
/// wide), as a row-major `|a| × |b|` matrix: the norms written first and the inner
/// products accumulated onto them by one faer GEMM. Rounding can leave entries a hair
/// below zero; consumers clamp where it matters.
pub fn squared_distances(a: &[f32], b: &[f32], dim: usize) -> Vec<f32> {
    if dim == 0 {
        return Vec::new();
    }
    let (na, nb) = (a.len() / dim, b.len() / dim);
    if na == 0 || nb == 0 {
        return vec![0.0; na * nb];
    }
    let (sa, sb) = (norms(a, dim, na), norms(b, dim, nb));
    let mut d = Vec::with_capacity(na * nb);
    for x in &sa {
        d.extend(sb.iter().map(|y| x + y));
    }
    let am = MatRef::from_row_major_slice(&a[..na * dim], na, dim);
    let bm = MatRef::from_row_major_slice(&b[..nb * dim], nb, dim);
    let dm = MatMut::from_row_major_slice_mut(&mut d, na, nb);
    matmul(dm, Accum::Add, am, bm.transpose(), -2.0f32, Par::Seq);
    d
}

/// Squared norms of the first `n` rows. Inlined so that the fused backend's copy is
/// compiled (and vectorised) for AVX-512 too.
#[inline(always)]
fn norms(m: &[f32], dim: usize, n: usize) -> Vec<f32> {
    m.chunks_exact(dim)
        .take(n)
        .map(|r| {
            let mut acc = [0.0f32; 16];
            let chunks = r.chunks_exact(16);
            let tail: f32 = chunks.remainder().iter().map(|x| x * x).sum();
            for c in chunks {
                acc.iter_mut().zip(c).for_each(|(a, x)| *a += x * x);
            }
            acc.iter().sum::<f32>() + tail
        })
        .collect()
}

/// `min` as a plain select: unlike `f32::min` (IEEE minNum, NaN-aware) this lowers to a
/// single vector instruction. Inputs here are finite or +∞.
#[inline(always)]
fn lesser(a: f32, b: f32) -> f32 {
    if b < a {
        b
    } else {
        a
    }
}

#[inline(always)]
fn greater(a: f32, b: f32) -> f32 {
    if b > a {
        b
    } else {
        a
    }
}

/// Lowest index of the smallest value of `row`, that value, and the second-smallest
/// value (∞ for a single element). The minima come from a branch-free pass over 8
/// lanes (vectorised by the compiler); the index is then searched only in the lanes
/// that attain the minimum (almost always one).
fn two_smallest(row: &[f32]) -> (usize, f32, f32) {
    let (mut m1, mut m2) = ([f32::INFINITY; 8], [f32::INFINITY; 8]);
    let chunks = row.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for l in 0..8 {
            m2[l] = lesser(m2[l], greater(m1[l], c[l]));
            m1[l] = lesser(m1[l], c[l]);
        }
    }
    let base = row.len() - rest.len();
    for &x in rest {
        m2[0] = lesser(m2[0], greater(m1[0], x));
        m1[0] = lesser(m1[0], x);
    }
    let d1 = m1.iter().fold(f32::INFINITY, |a, &b| lesser(a, b));
    // Second smallest: the winning lane's runner-up or another lane's minimum; when
    // two lanes share the minimum, that is the minimum itself.
    let (mut d2, mut seen) = (f32::INFINITY, false);
    for l in 0..8 {
        if m1[l] == d1 && !seen {
            seen = true;
            d2 = lesser(d2, m2[l]);
        } else {
            d2 = lesser(d2, m1[l]);
        }
    }
    let lane_first = |l: usize| {
        let in_lane = (l..base).step_by(8).find(|&j| row[j] == d1);
        // Lane 0 also carries the remainder.
        in_lane.or_else(|| if l == 0 { rest.iter().position(|&x| x == d1).map(|k| base + k) } else { None })
    };
    let j = (0..8).filter(|&l| m1[l] == d1).filter_map(lane_first).min().unwrap_or(usize::MAX);
    (j, d1, d2)
}

/// Entries of the distance matrix the portable backend holds at once (4 MiB): it works
/// through the query rows in bands of `TILE_ENTRIES / |b|` rows, so its memory stays
/// bounded whatever the set sizes (a 16k × 16k pair would otherwise take 1 GiB).
const TILE_ENTRIES: usize = 1 << 20;

/// The portable backend: faer GEMM one band of query rows at a time, then a row pass
/// and a column pass over that band.
fn nearest_generic(a: &[f32], b: &[f32], dim: usize) -> Nearest {
    nearest_tiled(a, b, dim, TILE_ENTRIES)
}

fn nearest_tiled(a: &[f32], b: &[f32], dim: usize, tile_entries: usize) -> Nearest {
    let (na, nb) = (a.len() / dim, b.len() / dim);
    let mut out = Nearest { col_min: vec![f32::INFINITY; nb], ..Nearest::default() };
    if nb == 0 {
        return out;
    }
    let band = (tile_entries / nb).max(1);
    for rows in a[..na * dim].chunks(band.saturating_mul(dim)) {
        let d = squared_distances(rows, b, dim);
        for row in d.chunks_exact(nb) {
            out.col_min.iter_mut().zip(row).for_each(|(c, &v)| *c = lesser(*c, v));
            let (j, d1, d2) = two_smallest(row);
            out.best.push(j);
            out.d1.push(d1);
            out.d2.push(d2);
        }
    }
    out
}

/// A query's descriptor set, prepared once and matched against many candidates (the
/// fused backend keeps it transposed into 64-row tiles; the portable one as given).
pub struct QuerySet<'a> {
    rows: &'a [f32],
    dim: usize,
    #[cfg(target_arch = "x86_64")]
    fused: Option<fused::Packed>,
}

impl<'a> QuerySet<'a> {
    /// `rows` row-major, `dim` wide (a trailing partial row is ignored).
    pub fn new(rows: &'a [f32], dim: usize) -> Self {
        let n = rows.len().checked_div(dim).unwrap_or(0);
        let rows = &rows[..n * dim];
        QuerySet {
            rows,
            dim,
            #[cfg(target_arch = "x86_64")]
            // SAFETY: only called when the CPU has AVX-512F.
            fused: (n > 0 && super::avx512()).then(|| unsafe { fused::Packed::new(rows, dim) }),
        }
    }

    fn nearest(&self, b: &[f32]) -> Nearest {
        #[cfg(target_arch = "x86_64")]
        if let Some(p) = &self.fused {
            // SAFETY: `fused` is only built when the CPU has AVX-512F.
            return unsafe { p.nearest(b) };
        }
        nearest_generic(self.rows, b, self.dim)
    }

    /// Correspondences with a candidate set (row-major, same `dim`): mutual nearest
    /// neighbours, optionally filtered by Lowe's ratio test (see [`mutual`]).
    pub fn matches(&self, candidate: &[f32], ratio: Option<f32>) -> Vec<Match> {
        if self.rows.is_empty() || candidate.len() < self.dim {
            return Vec::new();
        }
        mutual(&self.nearest(candidate), ratio)
    }
}

/// Mutual nearest neighbours from the per-row / per-column reductions.
///
/// With `ratio = Some(τ)`, a pair also needs `d1 / d2 ≤ τ` (Lowe), where `d1` and `d2`
/// are the *distances* from the query row to its nearest and second-nearest candidate
/// rows; a query row with a single candidate has no second neighbour and passes.
/// Each candidate row is matched at most once (on exact ties the first query row wins).
fn mutual(n: &Nearest, ratio: Option<f32>) -> Vec<Match> {
    let mut taken = vec![false; n.col_min.len()];
    let mut out = Vec::new();
    for (i, (&j, (&d1, &d2))) in n.best.iter().zip(n.d1.iter().zip(&n.d2)).enumerate() {
        if j >= taken.len() || d1 > n.col_min[j] || taken[j] {
            continue;
        }
        let (d1, d2) = (d1.max(0.0).sqrt(), d2.max(0.0).sqrt());
        if let Some(tau) = ratio {
            if d2.is_finite() && d1 > tau * d2 {
                continue;
            }
        }
        taken[j] = true;
        out.push(Match { query: i, candidate: j, distance: d1 });
    }
    out
}

/// Correspondences between two descriptor sets (row-major, `dim` wide); for one query
/// against many candidates prepare a [`QuerySet`] once instead.
pub fn match_descriptors(a: &[f32], b: &[f32], dim: usize, ratio: Option<f32>) -> Vec<Match> {
    QuerySet::new(a, dim).matches(b, ratio)
}

/// The fused AVX-512 backend. Query rows run along the vector lanes (64 per block, four
/// registers), candidate rows are broadcast 6 at a time, so each k step is 4 loads, 6
/// broadcasts and 24 FMAs into 24 accumulators; a query row's nearest, second-nearest
/// and argmin are carried across the whole candidate sweep. (Loads, not FMAs, bound
/// the narrower shapes: 32 rows × 8 candidates ran at 48 GMAC/s, this one at 66, on a
/// core whose FMA peak measured 70.)
#[cfg(target_arch = "x86_64")]
mod fused {
    use super::{norms, Nearest};
    use std::arch::x86_64::*;

    /// 16-lane registers per query block.
    const V: usize = 4;
    /// Query rows per block.
    const BLOCK: usize = 16 * V;
    /// Candidate rows per step.
    const NR: usize = 6;

    /// The query transposed: block `t`, component `k` holds that component of the
    /// block's rows contiguously. Padding rows are zero with an infinite norm, so
    /// their distances are +∞: they never lower a column minimum and are not reported.
    pub struct Packed {
        data: Vec<f32>,
        /// Where the 64-byte-aligned start lies in `data`.
        start: usize,
        norms: Vec<f32>,
        rows: usize,
        dim: usize,
    }

    impl Packed {
        /// # Safety
        /// The CPU must support AVX-512F.
        #[target_feature(enable = "avx512f")]
        pub unsafe fn new(a: &[f32], dim: usize) -> Packed {
            let rows = a.len() / dim;
            let blocks = rows.div_ceil(BLOCK);
            let mut data = vec![0.0f32; blocks * BLOCK * dim + 16];
            let start = data.as_ptr().align_offset(64).min(16);
            for (i, row) in a.chunks_exact(dim).enumerate() {
                let (t, lane) = (i / BLOCK, i % BLOCK);
                for (k, &x) in row.iter().enumerate() {
                    data[start + (t * dim + k) * BLOCK + lane] = x;
                }
            }
            let mut n = norms(a, dim, rows);
            n.resize(blocks * BLOCK, f32::INFINITY);
            Packed { data, start, norms: n, rows, dim }
        }

        /// # Safety
        /// The CPU must support AVX-512F.
        #[target_feature(enable = "avx512f")]
        pub unsafe fn nearest(&self, b: &[f32]) -> Nearest {
            let dim = self.dim;
            let nb = b.len() / dim;
            let bn = norms(b, dim, nb);
            let mut out = Nearest {
                best: Vec::with_capacity(self.rows),
                d1: Vec::with_capacity(self.rows),
                d2: Vec::with_capacity(self.rows),
                col_min: vec![f32::INFINITY; nb],
            };
            let (mut v1, mut v2, mut ix) = ([0.0f32; BLOCK], [0.0f32; BLOCK], [0i32; BLOCK]);
            for t in 0..self.rows.div_ceil(BLOCK) {
                let live = BLOCK.min(self.rows - t * BLOCK);
                // A short last block runs only as many registers as it has rows.
                let state = (&mut v1, &mut v2, &mut ix);
                match live.div_ceil(16) {
                    1 => self.block::<1>(t, b, &bn, &mut out.col_min, state),
                    2 => self.block::<2>(t, b, &bn, &mut out.col_min, state),
                    3 => self.block::<3>(t, b, &bn, &mut out.col_min, state),
                    _ => self.block::<V>(t, b, &bn, &mut out.col_min, state),
                }
                out.best.extend(ix[..live].iter().map(|&j| j as usize));
                out.d1.extend_from_slice(&v1[..live]);
                out.d2.extend_from_slice(&v2[..live]);
            }
            out
        }

        /// Query block `t` (its first `16 W` rows) against every candidate row: folds
        /// the column minima into `col_min` and leaves each row's two smallest squared
        /// distances and argmin in `v1`, `v2`, `ix`.
        ///
        /// # Safety
        /// The CPU must support AVX-512F; `W ≤ V`.
        #[target_feature(enable = "avx512f")]
        #[inline]
        unsafe fn block<const W: usize>(
            &self,
            t: usize,
            b: &[f32],
            bn: &[f32],
            col_min: &mut [f32],
            (v1, v2, ix): (&mut [f32; BLOCK], &mut [f32; BLOCK], &mut [i32; BLOCK]),
        ) {
            let dim = self.dim;
            let nb = bn.len();
            let minus2 = _mm512_set1_ps(-2.0);
            let qp = self.data.as_ptr().add(self.start + t * dim * BLOCK);
            let qn: [__m512; W] = std::array::from_fn(|h| _mm512_loadu_ps(self.norms.as_ptr().add(t * BLOCK + 16 * h)));
            let mut m1 = [_mm512_set1_ps(f32::INFINITY); W];
            let mut m2 = m1;
            let mut arg = [_mm512_setzero_si512(); W];
            for j0 in (0..nb).step_by(NR) {
                // A short last step repeats the last candidate row in the products
                // (keeping the loop shape fixed) and skips the copies afterwards.
                let cols: [usize; NR] = std::array::from_fn(|c| (j0 + c).min(nb - 1));
                let ptrs: [*const f32; NR] = std::array::from_fn(|c| b.as_ptr().add(cols[c] * dim));
                let mut acc = [[_mm512_setzero_ps(); W]; NR];
                for k in 0..dim {
                    let qk: [__m512; W] = std::array::from_fn(|h| _mm512_load_ps(qp.add(k * BLOCK + 16 * h)));
                    for c in 0..NR {
                        let y = _mm512_set1_ps(*ptrs[c].add(k));
                        for h in 0..W {
                            acc[c][h] = _mm512_fmadd_ps(qk[h], y, acc[c][h]);
                        }
                    }
                }
                for c in 0..NR {
                    if j0 + c >= nb {
                        break;
                    }
                    let j = cols[c];
                    let jv = _mm512_set1_epi32(j as i32);
                    let mut col = _mm512_set1_ps(f32::INFINITY);
                    for h in 0..W {
                        let d = _mm512_fmadd_ps(acc[c][h], minus2, _mm512_add_ps(qn[h], _mm512_set1_ps(bn[j])));
                        col = _mm512_min_ps(col, d);
                        // Strictly less: a query row keeps its lowest nearest column.
                        let lt = _mm512_cmp_ps_mask::<_CMP_LT_OQ>(d, m1[h]);
                        m2[h] = _mm512_min_ps(m2[h], _mm512_max_ps(m1[h], d));
                        m1[h] = _mm512_min_ps(m1[h], d);
                        arg[h] = _mm512_mask_mov_epi32(arg[h], lt, jv);
                    }
                    col_min[j] = super::lesser(col_min[j], _mm512_reduce_min_ps(col));
                }
            }
            for h in 0..W {
                _mm512_storeu_ps(v1.as_mut_ptr().add(16 * h), m1[h]);
                _mm512_storeu_ps(v2.as_mut_ptr().add(16 * h), m2[h]);
                _mm512_storeu_si512(ix.as_mut_ptr().add(16 * h).cast(), arg[h]);
            }
        }
    }
}

#[cfg(test)]
mod tests;
