//! Small dense kernels on row-major slices: the Cholesky solve of the kernel Bayes rule and the
//! conditional operator of stage 1. No allocation: callers pass every buffer; a buffer
//! shorter than its dimensions need is an [`Error::InputLength`], never a panic.

use crate::tensor::{WIDE, column_blocks};
use crate::{Error, Real};

/// `a·b`, or [`Error::Overflow`] naming `what`.
pub(crate) fn product(a: usize, b: usize, what: &'static str) -> Result<usize, Error> {
    a.checked_mul(b).ok_or(Error::Overflow { what })
}

/// Checks that the buffer `input` holds at least `needed` elements.
fn at_least(input: &'static str, found: usize, needed: usize) -> Result<(), Error> {
    if found < needed {
        return Err(Error::InputLength {
            input,
            expected: needed,
            found,
        });
    }
    Ok(())
}

/// In-place Cholesky factorisation `G = L·Lᵀ` of the symmetric `n×n` matrix in `g`
/// (row-major; only the lower triangle is read, `L` overwrites it).
pub fn cholesky_in_place<S: Real>(g: &mut [S], n: usize) -> Result<(), Error> {
    at_least("cholesky matrix", g.len(), product(n, n, "cholesky n×n")?)?;
    // The sums over k run in order over row slices (one bounds check a row, not two a term):
    // the bits of the indexed loops.
    for j in 0..n {
        // L[j,j] = sqrt(G[j,j] − Σ_{k<j} L[j,k]²)
        let mut d = g[j * n + j];
        for &l in &g[j * n..j * n + j] {
            d -= l * l;
        }
        if d.partial_cmp(&S::ZERO) != Some(core::cmp::Ordering::Greater) {
            return Err(Error::NotPositiveDefinite { index: j });
        }
        let d = d.sqrt();
        g[j * n + j] = d;
        // L[i,j] = (G[i,j] − Σ_{k<j} L[i,k]·L[j,k]) / L[j,j]
        for i in j + 1..n {
            let mut s = g[i * n + j];
            for (&a, &b) in g[i * n..i * n + j].iter().zip(&g[j * n..j * n + j]) {
                s -= a * b;
            }
            g[i * n + j] = s / d;
        }
    }
    Ok(())
}

/// Solves `L·Lᵀ·x = b` in place (`x` overwrites `b`), with `L` from [`cholesky_in_place`].
pub fn cholesky_solve_in_place<S: Real>(l: &[S], n: usize, b: &mut [S]) -> Result<(), Error> {
    at_least("cholesky factor", l.len(), product(n, n, "cholesky n×n")?)?;
    at_least("right-hand side", b.len(), n)?;
    // Forward: L·y = b.
    for i in 0..n {
        let mut s = b[i];
        for (&a, &y) in l[i * n..i * n + i].iter().zip(&b[..i]) {
            s -= a * y;
        }
        b[i] = s / l[i * n + i];
    }
    // Backward: Lᵀ·x = y (the column L[k, i] for k > i, read a row at a time).
    for i in (0..n).rev() {
        let mut s = b[i];
        for (row, &x) in l[(i + 1) * n..n * n].chunks_exact(n).zip(&b[i + 1..n]) {
            s -= row[i] * x;
        }
        b[i] = s / l[i * n + i];
    }
    Ok(())
}

/// `y = Wᵀx` for a row-major `W` of `x.len()` rows and `y.len()` columns.
#[inline]
pub fn mat_t_vec<S: Real>(w: &[S], x: &[S], y: &mut [S]) -> Result<(), Error> {
    let m = y.len();
    at_least("matrix", w.len(), product(x.len(), m, "matrix rows×cols")?)?;
    y.iter_mut().for_each(|v| *v = S::ZERO);
    for (i, &xi) in x.iter().enumerate() {
        let row = &w[i * m..(i + 1) * m];
        for (yj, &wij) in y.iter_mut().zip(row) {
            *yj += xi * wij;
        }
    }
    Ok(())
}

/// `C = A·B` with `A` row-major `m×n` and `B` given transposed, `B_t` row-major `p×n`:
/// `C[r, j] = A[r, :]·B_t[j, :]` (`m×p`, row-major), each sum in index order. The filter's
/// `C = C_ξ·B` (docs/algorithm.md §5 step 2); `pscm-core/benches/nalgebra.rs` measures it against
/// nalgebra's `gemm` on views of the same buffers.
pub fn mat_mul_bt<S: Real>(
    a: &[S],
    b_t: &[S],
    c: &mut [S],
    m: usize,
    n: usize,
    p: usize,
) -> Result<(), Error> {
    at_least("matrix A", a.len(), product(m, n, "A m×n")?)?;
    at_least("matrix Bᵀ", b_t.len(), product(p, n, "Bᵀ p×n")?)?;
    at_least("product C", c.len(), product(m, p, "C m×p")?)?;
    for r in 0..m {
        let a_row = &a[r * n..(r + 1) * n];
        let c_row = &mut c[r * p..(r + 1) * p];
        // A block of A's row at a time in registers while every row of Bᵀ adds its products
        // (each sum from zero, in order: the bits of the plain dot).
        c_row.iter_mut().for_each(|x| *x = S::ZERO);
        column_blocks!(n, WIDE, k0, N => dot_block::<S, N>(a_row, b_t, n, k0, c_row));
    }
    Ok(())
}

/// `c[j] += Σ_{i<N} a[k0 + i]·b_t[j·n + k0 + i]` for every row `j` of `b_t` (`n` long) that
/// `c` has, the `N` elements of `a` in registers.
#[inline(always)]
fn dot_block<S: Real, const N: usize>(a: &[S], b_t: &[S], n: usize, k0: usize, c: &mut [S]) {
    let Some(ab) = a.get(k0..k0 + N) else {
        return;
    };
    let ab: [S; N] = core::array::from_fn(|i| ab[i]);
    for (cj, row) in c.iter_mut().zip(b_t.chunks_exact(n.max(1))) {
        let Some(w) = row.get(k0..k0 + N) else {
            break;
        };
        let mut t = *cj;
        for (&x, &b) in ab.iter().zip(w) {
            t += x * b;
        }
        *cj = t;
    }
}

/// `y[c] += Σ_k a[k]·w[k·cols + c]` for `c < min(cols, y.len())`: the rows of a row-major
/// `w` weighted by `a`, a block of columns at a time (8, 4, 2, 1) with the block's `y[c]` in
/// registers across the rows — the bits of one row after another. Rows past the end of `w`
/// are not read.
pub(crate) fn add_rows<S: Real>(a: &[S], w: &[S], cols: usize, y: &mut [S]) {
    if cols == 0 {
        return;
    }
    let width = cols.min(y.len());
    column_blocks!(width, WIDE, c0, N => add_columns::<S, N>(a, w, cols, c0, y));
}

/// `y[c0 + i] += Σ_k a[k]·w[k·cols + c0 + i]` for `i < N`, each sum in row order.
#[inline(always)]
fn add_columns<S: Real, const N: usize>(a: &[S], w: &[S], cols: usize, c0: usize, y: &mut [S]) {
    let Some(block) = y.get_mut(c0..c0 + N) else {
        return;
    };
    let mut acc: [S; N] = core::array::from_fn(|i| block[i]);
    for (&f, row) in a.iter().zip(w.chunks_exact(cols)) {
        let Some(r) = row.get(c0..c0 + N) else {
            break;
        };
        for (t, &x) in acc.iter_mut().zip(r) {
            *t += f * x;
        }
    }
    block.copy_from_slice(&acc);
}

/// Number of scratch elements [`conditional_operator`] needs for a `da×db` operator
/// (saturating: an impossible size is refused by the operator's own check). Trainer only
/// (feature `host`).
#[cfg(any(test, feature = "host"))]
pub const fn conditional_operator_scratch(da: usize, db: usize) -> usize {
    db.saturating_mul(db)
        .saturating_add(da.saturating_mul(db).saturating_mul(2))
}

/// The regularised conditional operator of stage 1 (docs/algorithm.md §3), trainer only (feature
/// `host`):
///
/// `Q = Ĉ_AB · Ĉ_BB · (Ĉ_BBᵀĈ_BB + λI)⁻¹`, with `Ĉ_AB` `da×db` and `Ĉ_BB` `db×db`, row-major.
///
/// The squared form stays valid when `Ĉ_BB` is not positive definite. Each row `r` of `Q`
/// solves `(Ĉ_BBᵀĈ_BB + λI)·rᵀ = (Ĉ_AB·Ĉ_BB)[row]ᵀ`, so one Cholesky factor serves all rows.
///
/// The trainer computes one per window (N of them per regression), so every loop runs over a
/// contiguous row innermost (it vectorises) while each element's sum keeps the order of the
/// textbook loop (`Σ_k` ascending, as [`cholesky_solve_in_place`] does for one right-hand
/// side): the same bits, several times faster than sums one element at a time.
#[cfg(any(test, feature = "host"))]
pub fn conditional_operator<S: Real>(
    c_ab: &[S],
    c_bb: &[S],
    da: usize,
    db: usize,
    lambda: S,
    out: &mut [S],
    scratch: &mut [S],
) -> Result<(), Error> {
    let bb = product(db, db, "Ĉ_BB db×db")?;
    let ab = product(da, db, "Ĉ_AB da×db")?;
    at_least("Ĉ_AB", c_ab.len(), ab)?;
    at_least("Ĉ_BB", c_bb.len(), bb)?;
    at_least("operator output", out.len(), ab)?;
    at_least(
        "scratch",
        scratch.len(),
        conditional_operator_scratch(da, db),
    )?;
    let (g, rest) = scratch.split_at_mut(bb);
    let (m, mt) = rest.split_at_mut(ab);
    let (c_ab, c_bb) = (&c_ab[..ab], &c_bb[..bb]);
    // G = Ĉ_BBᵀĈ_BB + λI: G[i,j] = Σ_k Ĉ_BB[k,i]·Ĉ_BB[k,j] (lower triangle, then mirrored).
    g.iter_mut().for_each(|x| *x = S::ZERO);
    for row in c_bb.chunks_exact(db) {
        for (i, &a) in row.iter().enumerate() {
            for (x, &b) in g[i * db..i * db + i + 1].iter_mut().zip(row) {
                *x += a * b;
            }
        }
    }
    for i in 0..db {
        g[i * db + i] += lambda;
        for j in 0..i {
            g[j * db + i] = g[i * db + j];
        }
    }
    cholesky_in_place(g, db)?;
    // M = Ĉ_AB·Ĉ_BB: M[r,j] = Σ_k Ĉ_AB[r,k]·Ĉ_BB[k,j].
    m.iter_mut().for_each(|x| *x = S::ZERO);
    for (mrow, arow) in m.chunks_exact_mut(db).zip(c_ab.chunks_exact(db)) {
        for (&a, brow) in arow.iter().zip(c_bb.chunks_exact(db)) {
            for (x, &b) in mrow.iter_mut().zip(brow) {
                *x += a * b;
            }
        }
    }
    // Qᵀ = G⁻¹·Mᵀ, all da right-hand sides at once on Mᵀ (db×da, row i = column i of M).
    for (i, trow) in mt.chunks_exact_mut(da).enumerate() {
        for (r, x) in trow.iter_mut().enumerate() {
            *x = m[r * db + i];
        }
    }
    // Forward L·Y = Mᵀ: Y[i] = (Mᵀ[i] − Σ_{k<i} L[i,k]·Y[k]) / L[i,i].
    for i in 0..db {
        let (done, now) = mt.split_at_mut(i * da);
        let now = &mut now[..da];
        for k in 0..i {
            let l = g[i * db + k];
            for (x, &y) in now.iter_mut().zip(&done[k * da..(k + 1) * da]) {
                *x -= l * y;
            }
        }
        let d = g[i * db + i];
        now.iter_mut().for_each(|x| *x = *x / d);
    }
    // Backward Lᵀ·X = Y: X[i] = (Y[i] − Σ_{k>i} L[k,i]·X[k]) / L[i,i].
    for i in (0..db).rev() {
        let (now, done) = mt.split_at_mut((i + 1) * da);
        let now = &mut now[i * da..];
        for k in i + 1..db {
            let l = g[k * db + i];
            let xk = &done[(k - i - 1) * da..(k - i) * da];
            for (x, &y) in now.iter_mut().zip(xk) {
                *x -= l * y;
            }
        }
        let d = g[i * db + i];
        now.iter_mut().for_each(|x| *x = *x / d);
    }
    for (r, orow) in out[..ab].chunks_exact_mut(db).enumerate() {
        for (j, x) in orow.iter_mut().enumerate() {
            *x = mt[j * da + r];
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cholesky_solves_spd_system() {
        // G = [[4,2,0],[2,5,1],[0,1,3]], x = [1,−2,0.5] ⇒ b = G·x
        let g0 = [4.0, 2.0, 0.0, 2.0, 5.0, 1.0, 0.0, 1.0, 3.0];
        let x = [1.0, -2.0, 0.5];
        let mut b = [0.0; 3];
        for i in 0..3 {
            for j in 0..3 {
                b[i] += g0[i * 3 + j] * x[j];
            }
        }
        let mut g = g0;
        cholesky_in_place(&mut g, 3).unwrap();
        cholesky_solve_in_place(&g, 3, &mut b).unwrap();
        for i in 0..3 {
            assert!((b[i] - x[i]).abs() < 1e-14);
        }
    }

    #[test]
    fn short_buffers_are_errors_not_panics() {
        let mut g = [1.0f64; 3];
        assert!(matches!(
            cholesky_in_place(&mut g, 2),
            Err(Error::InputLength { expected: 4, .. })
        ));
        assert!(cholesky_solve_in_place(&[1.0f64; 4], 2, &mut [0.0; 1]).is_err());
        assert!(cholesky_in_place(&mut g, usize::MAX).is_err());
        assert!(mat_t_vec(&[1.0f64; 3], &[1.0; 2], &mut [0.0; 2]).is_err());
        assert!(mat_mul_bt(&[1.0f64; 5], &[1.0; 6], &mut [0.0; 4], 2, 3, 2).is_err());
        // [[1,2,3],[4,5,6]]·[[1,0],[0,1],[1,1]] = [[4,5],[10,11]]
        let mut c = [0.0f64; 4];
        mat_mul_bt(
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            &[1.0, 0.0, 1.0, 0.0, 1.0, 1.0],
            &mut c,
            2,
            3,
            2,
        )
        .unwrap();
        assert_eq!(c, [4.0, 5.0, 10.0, 11.0]);
        let mut out = [0.0f64; 6];
        let mut scratch = [0.0f64; 3];
        assert!(
            conditional_operator(&[1.0; 6], &[1.0; 4], 3, 2, 0.1, &mut out, &mut scratch).is_err()
        );
        assert!(
            conditional_operator(
                &[1.0; 6],
                &[1.0; 4],
                usize::MAX,
                2,
                0.1,
                &mut out,
                &mut scratch
            )
            .is_err()
        );
    }

    /// The four-at-a-time loops have the bits of the plain sums, in f32 (where a reordered
    /// sum would show).
    #[test]
    fn blocked_products_have_the_bits_of_the_plain_loops() {
        let val = |i: usize| (crate::rng::standard_normal(5, 6, i as u64) * 3.0) as f32;
        // n = 15: blocks of 8, 4, 2 and 1 of A's rows
        let (m, n, p) = (3, 15, 10);
        let a: [f32; 45] = core::array::from_fn(val);
        let b_t: [f32; 150] = core::array::from_fn(|i| val(200 + i));
        let mut c = [0.0f32; 30];
        mat_mul_bt(&a, &b_t, &mut c, m, n, p).unwrap();
        for r in 0..m {
            for j in 0..p {
                let mut acc = 0.0f32;
                for k in 0..n {
                    acc += a[r * n + k] * b_t[j * n + k];
                }
                assert_eq!(c[r * p + j].to_bits(), acc.to_bits(), "C[{r}, {j}]");
            }
        }
        // y += Σ_k a_k·W[k, :] over 7 rows of 10 (column blocks of 8 and 2)
        let (mut y, mut want) = ([0.5f32; 10], [0.5f32; 10]);
        add_rows(&a[..7], &b_t, 10, &mut y);
        for k in 0..7 {
            for col in 0..10 {
                want[col] += a[k] * b_t[k * 10 + col];
            }
        }
        assert_eq!(y.map(f32::to_bits), want.map(f32::to_bits));
        add_rows(&a[..7], &b_t, 0, &mut y);
        add_rows(&a, &b_t[..15], 10, &mut y);
    }

    #[test]
    fn the_sliced_cholesky_has_the_bits_of_the_indexed_loops() {
        fn textbook<S: Real>(g: &mut [S], n: usize, b: &mut [S]) {
            for j in 0..n {
                let mut d = g[j * n + j];
                for k in 0..j {
                    d -= g[j * n + k] * g[j * n + k];
                }
                let d = d.sqrt();
                g[j * n + j] = d;
                for i in j + 1..n {
                    let mut s = g[i * n + j];
                    for k in 0..j {
                        s -= g[i * n + k] * g[j * n + k];
                    }
                    g[i * n + j] = s / d;
                }
            }
            for i in 0..n {
                let mut s = b[i];
                for k in 0..i {
                    s -= g[i * n + k] * b[k];
                }
                b[i] = s / g[i * n + i];
            }
            for i in (0..n).rev() {
                let mut s = b[i];
                for k in i + 1..n {
                    s -= g[k * n + i] * b[k];
                }
                b[i] = s / g[i * n + i];
            }
        }
        fn check<S: Real>() {
            for n in 1..=9usize {
                // G = MᵀM + I, positive definite.
                let mut g = [S::ZERO; 81];
                for i in 0..n {
                    for j in 0..n {
                        let mut s = if i == j { S::ONE } else { S::ZERO };
                        for r in 0..n {
                            let m =
                                |a: usize, b: usize| S::from_f64(((7 * a + 3 * b) as f64).sin());
                            s += m(r, i) * m(r, j);
                        }
                        g[i * n + j] = s;
                    }
                }
                let mut b = [S::ZERO; 9];
                for (i, x) in b.iter_mut().enumerate().take(n) {
                    *x = S::from_f64(i as f64 - 2.5);
                }
                let (mut g0, mut b0) = (g, b);
                textbook(&mut g0[..n * n], n, &mut b0[..n]);
                cholesky_in_place(&mut g[..n * n], n).unwrap();
                cholesky_solve_in_place(&g[..n * n], n, &mut b[..n]).unwrap();
                for k in 0..n * n {
                    assert_eq!(g[k].to_f64().to_bits(), g0[k].to_f64().to_bits(), "n {n}");
                }
                for k in 0..n {
                    assert_eq!(b[k].to_f64().to_bits(), b0[k].to_f64().to_bits(), "n {n}");
                }
            }
        }
        check::<f32>();
        check::<f64>();
    }

    #[test]
    fn cholesky_rejects_indefinite() {
        let mut g = [1.0, 2.0, 2.0, 1.0];
        assert_eq!(
            cholesky_in_place(&mut g, 2),
            Err(Error::NotPositiveDefinite { index: 1 })
        );
    }

    #[test]
    fn conditional_operator_inverts_identity_like_bb() {
        // With Ĉ_BB = I and λ→0, Q → Ĉ_AB.
        let c_ab = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]; // 3×2
        let c_bb = [1.0, 0.0, 0.0, 1.0];
        let mut out = [0.0; 6];
        let mut scratch = [0.0; conditional_operator_scratch(3, 2)];
        conditional_operator(&c_ab, &c_bb, 3, 2, 1e-12, &mut out, &mut scratch).unwrap();
        for i in 0..6 {
            assert!((out[i] - c_ab[i]).abs() < 1e-9);
        }
        // Ĉ_BB = 2I, λ = 0 ⇒ Q = Ĉ_AB·2I·(4I)⁻¹ = Ĉ_AB / 2.
        let c_bb = [2.0, 0.0, 0.0, 2.0];
        conditional_operator(&c_ab, &c_bb, 3, 2, 0.0, &mut out, &mut scratch).unwrap();
        for i in 0..6 {
            assert!((out[i] - c_ab[i] / 2.0).abs() < 1e-12);
        }
    }

    /// The vectorising loops give the bits of the textbook ones: each element's sum in the
    /// same order (`Σ_k` ascending), one right-hand side at a time through
    /// [`cholesky_solve_in_place`].
    #[test]
    fn conditional_operator_has_the_bits_of_the_textbook_loops() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        };
        for (da, db) in [(1, 1), (3, 2), (7, 5), (20, 20), (4, 9)] {
            let (mut c_ab, mut c_bb) = ([0.0f64; 400], [0.0f64; 400]);
            c_ab[..da * db].iter_mut().for_each(|x| *x = next());
            c_bb[..db * db].iter_mut().for_each(|x| *x = next());
            let (c_ab, c_bb) = (&c_ab[..da * db], &c_bb[..db * db]);
            let lambda = 1e-3;
            // Textbook: G[i,j] = Σ_k C[k,i]·C[k,j] (+λ), Cholesky, each row of M solved alone.
            let mut g = [0.0f64; 400];
            let g = &mut g[..db * db];
            for i in 0..db {
                for j in 0..=i {
                    let mut s = 0.0;
                    for k in 0..db {
                        s += c_bb[k * db + i] * c_bb[k * db + j];
                    }
                    if i == j {
                        s += lambda;
                    }
                    g[i * db + j] = s;
                    g[j * db + i] = s;
                }
            }
            cholesky_in_place(g, db).unwrap();
            let mut expected = [0.0f64; 400];
            let expected = &mut expected[..da * db];
            for r in 0..da {
                let row = &mut expected[r * db..(r + 1) * db];
                for j in 0..db {
                    let mut s = 0.0;
                    for k in 0..db {
                        s += c_ab[r * db + k] * c_bb[k * db + j];
                    }
                    row[j] = s;
                }
                cholesky_solve_in_place(g, db, row).unwrap();
            }
            let mut out = [0.0f64; 400];
            let mut scratch = [0.0f64; 1200];
            let out = &mut out[..da * db];
            let scratch = &mut scratch[..conditional_operator_scratch(da, db)];
            conditional_operator(c_ab, c_bb, da, db, lambda, out, scratch).unwrap();
            for (x, y) in out.iter().zip(expected.iter()) {
                assert_eq!(x.to_bits(), y.to_bits(), "{da}×{db}: {x} vs {y}");
            }
        }
    }
}
