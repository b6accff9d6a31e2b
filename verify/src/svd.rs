//! Small dense SVDs for the model fits, without allocation: one-sided (Hestenes)
//! Jacobi on square matrices up to 9×9, and a Householder reduction of a tall matrix
//! to its triangular factor R, whose right singular vectors are those of A. A general
//! SVD routine spends most of its time on set-up at these sizes (faer took 26 µs for a
//! 9×9 and 100 µs for a 128×9 on our machine; this takes a few µs), and RANSAC calls
//! it thousands of times per query.

/// `a = U Σ Vᵀ` for a square `N × N` row-major matrix, as `(W, V)` with `W = A V`:
/// the columns of `W` are `σᵢ uᵢ`, mutually orthogonal, and `V` is orthogonal.
/// Singular values are the column norms of `W`; nothing is sorted.
pub fn jacobi<const N: usize>(a: [[f64; N]; N]) -> ([[f64; N]; N], [[f64; N]; N]) {
    let mut w = a;
    let mut v = [[0.0; N]; N];
    for (i, row) in v.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    for _sweep in 0..40 {
        let mut rotated = false;
        for p in 0..N {
            for q in p + 1..N {
                let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
                for row in &w {
                    alpha += row[p] * row[p];
                    beta += row[q] * row[q];
                    gamma += row[p] * row[q];
                }
                if gamma == 0.0 || gamma.abs() <= 1e-15 * (alpha * beta).sqrt() {
                    continue;
                }
                rotated = true;
                // The rotation that makes columns p and q orthogonal (Rutishauser's form).
                let zeta = (beta - alpha) / (2.0 * gamma);
                let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = c * t;
                for m in [&mut w, &mut v] {
                    for row in m.iter_mut() {
                        let (x, y) = (row[p], row[q]);
                        row[p] = c * x - s * y;
                        row[q] = s * x + c * y;
                    }
                }
            }
        }
        if !rotated {
            break;
        }
    }
    (w, v)
}

/// Index of the column of `w` with the smallest norm.
pub fn smallest_column<const N: usize>(w: &[[f64; N]; N]) -> usize {
    let norm2 = |j: usize| w.iter().map(|r| r[j] * r[j]).sum::<f64>();
    (1..N).fold(0, |best, j| if norm2(j) < norm2(best) { j } else { best })
}

/// The `9 × 9` upper-triangular R of `A = Q R` for a tall `m × 9` matrix given by rows
/// (Householder reflections; rows beyond the first nine become zero and are dropped).
/// Fewer than nine rows are padded with zero rows.
pub fn triangular_factor(rows: &mut [[f64; 9]]) -> [[f64; 9]; 9] {
    let m = rows.len();
    for k in 0..9.min(m) {
        let norm = rows[k..].iter().map(|r| r[k] * r[k]).sum::<f64>().sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if rows[k][k] > 0.0 { -norm } else { norm };
        // v = x − α e₁ (stored over column k below the diagonal), H = I − 2 v vᵀ / vᵀv.
        let v0 = rows[k][k] - alpha;
        let vtv = v0 * v0 + rows[k + 1..].iter().map(|r| r[k] * r[k]).sum::<f64>();
        if vtv == 0.0 {
            continue;
        }
        for j in k + 1..9 {
            let s = v0 * rows[k][j] + rows[k + 1..].iter().map(|r| r[k] * r[j]).sum::<f64>();
            let f = 2.0 * s / vtv;
            rows[k][j] -= f * v0;
            for r in rows[k + 1..].iter_mut() {
                r[j] -= f * r[k];
            }
        }
        rows[k][k] = alpha;
        rows[k + 1..].iter_mut().for_each(|r| r[k] = 0.0);
    }
    let mut r = [[0.0; 9]; 9];
    for (i, row) in rows.iter().take(9).enumerate() {
        r[i][i..].copy_from_slice(&row[i..]);
    }
    r
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{rngs::StdRng, Rng, SeedableRng};

    fn mul<const N: usize>(a: &[[f64; N]; N], b: &[[f64; N]; N]) -> [[f64; N]; N] {
        std::array::from_fn(|i| std::array::from_fn(|j| (0..N).map(|k| a[i][k] * b[k][j]).sum()))
    }

    #[test]
    fn jacobi_gives_an_orthogonal_v_and_orthogonal_columns() {
        let mut rng = StdRng::seed_from_u64(1);
        for _ in 0..50 {
            let a: [[f64; 9]; 9] = std::array::from_fn(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0)));
            let (w, v) = jacobi(a);
            let av = mul(&a, &v);
            for i in 0..9 {
                for j in 0..9 {
                    assert!((av[i][j] - w[i][j]).abs() < 1e-12);
                    let vtv: f64 = (0..9).map(|k| v[k][i] * v[k][j]).sum();
                    assert!((vtv - if i == j { 1.0 } else { 0.0 }).abs() < 1e-12);
                    if i != j {
                        let wtw: f64 = (0..9).map(|k| w[k][i] * w[k][j]).sum();
                        assert!(wtw.abs() < 1e-12);
                    }
                }
            }
        }
    }

    #[test]
    fn a_rank_deficient_matrix_has_a_zero_column() {
        // Rank 2: the third row is the sum of the first two.
        let a = [[1.0, 2.0, 3.0], [-1.0, 0.5, 2.0], [0.0, 2.5, 5.0]];
        let (w, v) = jacobi(a);
        let j = smallest_column(&w);
        let x: [f64; 3] = std::array::from_fn(|i| v[i][j]);
        for row in &a {
            assert!((row[0] * x[0] + row[1] * x[1] + row[2] * x[2]).abs() < 1e-12);
        }
    }

    #[test]
    fn triangular_factor_keeps_the_gram_matrix() {
        // AᵀA = RᵀR for any A = QR.
        let mut rng = StdRng::seed_from_u64(2);
        for m in [4usize, 9, 30, 200] {
            let a: Vec<[f64; 9]> = (0..m).map(|_| std::array::from_fn(|_| rng.random_range(-3.0..3.0))).collect();
            let r = triangular_factor(&mut a.clone());
            for i in 0..9 {
                for j in 0..9 {
                    let ata: f64 = a.iter().map(|row| row[i] * row[j]).sum();
                    let rtr: f64 = (0..9).map(|k| r[k][i] * r[k][j]).sum();
                    assert!((ata - rtr).abs() < 1e-9 * (1.0 + ata.abs()), "m = {m} ({i},{j})");
                    if i > j {
                        assert_eq!(r[i][j], 0.0);
                    }
                }
            }
        }
    }
}
