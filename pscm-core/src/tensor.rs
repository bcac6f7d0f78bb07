//! [`Tensor`]: a row-major matrix read in place from wherever it is stored — host `f64`
//! memory, or little-endian bytes in flash as `f32`, or `i16`/`i8` with one symmetric scale
//! per row (`W[r, c] = q[r, c]·scale_r`), or regenerated on the fly from the portable
//! generator (random Fourier frequencies: `W[r, c] = n(seed, stream, r·cols + c)/σ`).
//! Index arithmetic saturates, so even an unvalidated tensor cannot make a read panic.
//!
//! Every kernel works a whole row at a time (`y += a·W[r, :]`, `W[r, c0..]·x`), so a quantised
//! row costs one scale multiply; the block kernels (`axpy_rows`, `axpy_block`, `dot_rows`,
//! `dot_segments`) work a block of rows with the storage kind matched once for the block, so
//! the loops inside are monomorphic (one decoder per kind) — on a Cortex-M4F a row of ten
//! elements cost as much in matching and bounds as in arithmetic when it was matched per row.
//! Reads are bounds-checked slices: a tensor inconsistent with its bytes reads short, never panics;
//! [`Tensor::validate`] rejects such tensors at load.

use crate::rng::standard_normal;
use crate::{Error, Real, fixed};

/// Where a tensor's elements live and how they are encoded.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Storage<'a> {
    /// Host memory, `f64` (the reference).
    F64(&'a [f64]),
    /// Little-endian `f32` bytes.
    F32(&'a [u8]),
    /// Little-endian `i16` bytes and one little-endian `f32` scale per row.
    I16 {
        /// `rows·cols` values, 2 bytes each.
        data: &'a [u8],
        /// `rows` scales, 4 bytes each.
        scales: &'a [u8],
    },
    /// The bytes of [`Storage::I16`], run by the integer path ([`crate::fixed`]): the block
    /// kernels sum their products in integers; element reads and single rows are `i16`'s.
    Q15 {
        /// `rows·cols` values, 2 bytes each.
        data: &'a [u8],
        /// `rows` scales, 4 bytes each.
        scales: &'a [u8],
    },
    /// `i8` bytes and one little-endian `f32` scale per row.
    I8 {
        /// `rows·cols` values, 1 byte each.
        data: &'a [u8],
        /// `rows` scales, 4 bytes each.
        scales: &'a [u8],
    },
    /// Regenerated: element `i` is `standard_normal(seed, stream, i)/σ`, computed in f64
    /// exactly as the trainer computes it.
    Normal {
        /// Model seed.
        seed: u64,
        /// Stream of this feature map.
        stream: u64,
        /// Kernel bandwidth σ.
        sigma: f64,
    },
}

/// A `rows×cols` row-major matrix (a vector is `n×1`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tensor<'a> {
    /// The elements.
    pub storage: Storage<'a>,
    /// Rows.
    pub rows: usize,
    /// Columns.
    pub cols: usize,
}

#[inline]
fn f32_at(bytes: &[u8], i: usize) -> f32 {
    let at = i.saturating_mul(4);
    match bytes.get(at..at.saturating_add(4)) {
        Some(b) => f32::from_le_bytes([b[0], b[1], b[2], b[3]]),
        None => 0.0,
    }
}

impl<'a> Tensor<'a> {
    /// A host `f64` matrix.
    pub const fn f64(data: &'a [f64], rows: usize, cols: usize) -> Self {
        Tensor {
            storage: Storage::F64(data),
            rows,
            cols,
        }
    }

    /// A host `f64` vector (`n×1`).
    pub const fn vector(data: &'a [f64]) -> Self {
        Tensor {
            storage: Storage::F64(data),
            rows: data.len(),
            cols: 1,
        }
    }

    /// Number of elements.
    pub const fn len(&self) -> usize {
        self.rows.saturating_mul(self.cols)
    }

    /// True when the tensor has no element.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Bytes the tensor occupies where it is stored (0 when regenerated).
    pub fn stored_bytes(&self) -> usize {
        match self.storage {
            Storage::F64(d) => 8 * d.len(),
            Storage::F32(d) => d.len(),
            Storage::I16 { data, scales }
            | Storage::Q15 { data, scales }
            | Storage::I8 { data, scales } => data.len() + scales.len(),
            Storage::Normal { .. } => 0,
        }
    }

    /// Checks that the storage holds exactly `rows×cols` elements (and `rows` scales; none
    /// for a tensor without elements, as the bilinear filter's model has in place of the
    /// kernel-Bayes-rule tensors).
    pub fn validate(&self, name: &'static str) -> Result<(), Error> {
        let n = self.len();
        let scale_rows = if n == 0 { 0 } else { self.rows };
        let check = |found: usize, expected: usize| {
            if found == expected {
                Ok(())
            } else {
                Err(Error::Dimension {
                    tensor: name,
                    expected,
                    found,
                })
            }
        };
        match self.storage {
            Storage::F64(d) => check(d.len(), n),
            Storage::F32(d) => check(d.len(), n.saturating_mul(4)),
            Storage::I16 { data, scales } | Storage::Q15 { data, scales } => {
                check(data.len(), n.saturating_mul(2))?;
                check(scales.len(), scale_rows.saturating_mul(4))
            }
            Storage::I8 { data, scales } => {
                check(data.len(), n)?;
                check(scales.len(), scale_rows.saturating_mul(4))
            }
            Storage::Normal { sigma, .. } => {
                if sigma.is_finite() && sigma > 0.0 {
                    Ok(())
                } else {
                    Err(Error::InvalidParameter { name })
                }
            }
        }
    }

    /// Checks that every stored float (elements of f64/f32 tensors, the row scales of i16/i8
    /// ones) is finite; the error names the tensor and the first bad element. Integers are
    /// always finite, and a regenerated tensor's σ is checked by [`Tensor::validate`].
    pub fn check_finite(&self, name: &'static str) -> Result<(), Error> {
        let bad = |index| {
            Err(Error::NonFiniteParameter {
                tensor: name,
                index,
            })
        };
        match self.storage {
            Storage::F64(d) => match d.iter().position(|x| !x.is_finite()) {
                Some(i) => bad(i),
                None => Ok(()),
            },
            Storage::F32(d) => match (0..d.len() / 4).position(|i| !f32_at(d, i).is_finite()) {
                Some(i) => bad(i),
                None => Ok(()),
            },
            Storage::I16 { scales, .. }
            | Storage::Q15 { scales, .. }
            | Storage::I8 { scales, .. } => {
                match (0..scales.len() / 4).position(|i| !f32_at(scales, i).is_finite()) {
                    // A scale multiplies a whole row: report the row's first element.
                    Some(r) => bad(r.saturating_mul(self.cols)),
                    None => Ok(()),
                }
            }
            Storage::Normal { .. } => Ok(()),
        }
    }

    /// Checks the shape against what the model's dimensions require, then the storage.
    pub fn check_shape(&self, name: &'static str, rows: usize, cols: usize) -> Result<(), Error> {
        if self.rows != rows || self.cols != cols {
            return Err(Error::Dimension {
                tensor: name,
                expected: rows.saturating_mul(cols),
                found: self.len(),
            });
        }
        self.validate(name)?;
        self.check_finite(name)
    }

    /// Element `i` of the row-major layout.
    #[inline]
    pub fn get<S: Real>(&self, i: usize) -> S {
        match self.storage {
            Storage::F64(d) => S::from_f64(d.get(i).copied().unwrap_or(0.0)),
            Storage::F32(d) => S::from_f32(f32_at(d, i)),
            Storage::I16 { data, scales } | Storage::Q15 { data, scales } => {
                let q = data
                    .get(i.saturating_mul(2)..i.saturating_mul(2).saturating_add(2))
                    .map(|b| i16::from_le_bytes([b[0], b[1]]))
                    .unwrap_or(0);
                S::from_f32(q as f32) * S::from_f32(f32_at(scales, i / self.cols.max(1)))
            }
            Storage::I8 { data, scales } => {
                let q = data.get(i).map(|&b| b as i8).unwrap_or(0);
                S::from_f32(q as f32) * S::from_f32(f32_at(scales, i / self.cols.max(1)))
            }
            Storage::Normal {
                seed,
                stream,
                sigma,
            } => S::from_f64(standard_normal(seed, stream, i as u64) / sigma),
        }
    }

    /// The same elements read as a `rows×cols` matrix of the same size, for a storage without
    /// row scales (the float kinds and the regenerated one), so a block kernel can take rows
    /// side by side as one long row; `None` for the integer kinds (their scales belong to the
    /// stored rows) or another size.
    pub fn reshaped(&self, rows: usize, cols: usize) -> Option<Tensor<'a>> {
        let scaled = matches!(
            self.storage,
            Storage::I16 { .. } | Storage::Q15 { .. } | Storage::I8 { .. }
        );
        (!scaled && rows.checked_mul(cols) == Some(self.len())).then_some(Tensor {
            storage: self.storage,
            rows,
            cols,
        })
    }

    /// `y[c] += a·W[r, c]` for `c < min(cols, y.len())`.
    #[inline]
    pub fn axpy_row<S: Real>(&self, r: usize, a: S, y: &mut [S]) {
        let cols = self.cols;
        dispatch!(self, e => axpy(e, r, cols, a, y))
    }

    /// `y[c] += Σ_j a[j]·W[r0 + j, c]` (`j < a.len()`, `c < min(cols, y.len())`): `Wᵀa` over
    /// a block of rows — the bits of [`Tensor::axpy_row`] called for each `j` in order.
    #[inline]
    pub fn axpy_rows<S: Real>(&self, r0: usize, a: &[S], y: &mut [S]) {
        self.axpy_rows_strided(r0, 1, a, y)
    }

    /// `y[c] += Σ_j a[j]·W[r0 + j·stride, c]`: [`Tensor::axpy_rows`] over every `stride`-th
    /// row (as `Bᵀ[j, :] = Σ_i φa_i·U_ξa[(i, j), :]` reads rows `j, j + p_fa, …`).
    ///
    /// A block of columns at a time (8, then 4, 2, 1): the block's `y[c]` are held in
    /// registers while every row adds its products, so each `y[c]` is read and written once
    /// for the whole sum and a row costs one step of the row iterator, however short the rows
    /// are (a state of p = 10 makes rows of ten). Each `y[c]` takes its products in row order:
    /// the very sums, in the very order, of one row after another (the same bits). The storage
    /// is matched once; a tensor shorter than its shape reads short.
    #[inline]
    pub fn axpy_rows_strided<S: Real>(&self, r0: usize, stride: usize, a: &[S], y: &mut [S]) {
        self.axpy_rows_from(r0, stride, a.iter().copied(), y)
    }

    /// [`Tensor::axpy_rows_strided`] with the coefficients `a_j` drawn from an iterator, one
    /// row each, as many rows as it yields (or the storage holds): a sum over many rows whose
    /// coefficients are computed on the fly (the forecast's `q_s·ψa_j` over every row of
    /// `W_h`) in one block, without a buffer for them all. The same bits as the rows one
    /// after another.
    #[inline]
    pub fn axpy_rows_from<S: Real>(
        &self,
        r0: usize,
        stride: usize,
        a: impl Iterator<Item = S>,
        y: &mut [S],
    ) {
        let (cols, stride) = (self.cols, stride.max(1));
        let width = cols.min(y.len());
        let y = &mut y[..width];
        if let Storage::Q15 { data, scales } = self.storage {
            return q15_axpy_rows(I16s { data, scales }, r0, stride, cols, a, y);
        }
        dispatch!(self, e => {
            // The coefficients f_j = a_j·scale_j of up to ROWS rows at a time, folded once for
            // every block of columns.
            let mut a = a;
            let mut scales = e.scales_from::<S>(r0, stride);
            let mut f = [S::ZERO; ROWS];
            let mut rk = r0;
            loop {
                let mut m = 0;
                for (fj, (aj, scale)) in f.iter_mut().zip((&mut a).zip(&mut scales)) {
                    *fj = fold(aj, scale);
                    m += 1;
                }
                let f = &f[..m];
                // f32 rows on a core with a float unit: blocks of ten first (a state of
                // p = 10 or 20, an output of k·d_o = 10, in whole blocks).
                let mut c0 = 0;
                if row_cut(&e) {
                    while c0 + 10 <= width {
                        axpy_columns::<S, _, 10>(e, rk, cols, stride, c0, f, y);
                        c0 += 10;
                    }
                }
                column_blocks!(width - c0, wide(&e), k0, N => axpy_columns::<S, _, N>(e, rk, cols, stride, c0 + k0, f, y));
                if m < ROWS {
                    break;
                }
                rk = rk.saturating_add(m.saturating_mul(stride));
            }
        })
    }

    /// `y[j·cols + c] += a·W[r0 + j, c]` for the `y.len()/cols` rows from `r0`: a block of
    /// rows, scaled, added to a matrix of the same row length — the bits of
    /// [`Tensor::axpy_row`] row by row, with the storage matched once.
    #[inline]
    pub fn axpy_block<S: Real>(&self, r0: usize, a: S, y: &mut [S]) {
        let cols = self.cols;
        if cols == 0 {
            return;
        }
        let n = y.len() / cols;
        dispatch!(self, e => {
            for (yj, (scale, row)) in y.chunks_exact_mut(cols).zip(e.rows::<S>(r0, cols, n)) {
                add_scaled(fold(a, scale), row, yj);
            }
        })
    }

    /// `Σ_c W[r, c0 + c]·x[c]` for `c < x.len()` (and within the row).
    #[inline]
    pub fn dot_row<S: Real>(&self, r: usize, c0: usize, x: &[S]) -> S {
        let cols = self.cols;
        dispatch!(self, e => dot(e, r, cols, c0, x))
    }

    /// `out[j] = W[r0 + j, :]·x` for `j < out.len()`: `W x` over a block of rows — the bits
    /// of [`Tensor::dot_row`] row by row. A block of `x` at a time (8, 4, 2, 1 elements) held
    /// in registers while every row adds its products to its sum, so a row of ten costs no
    /// more than its arithmetic; each sum keeps its order, and a row's scale multiplies it at
    /// the end.
    #[inline]
    pub fn dot_rows<S: Real>(&self, r0: usize, x: &[S], out: &mut [S]) {
        let cols = self.cols;
        let width = cols.min(x.len());
        if let Storage::Q15 { data, scales } = self.storage {
            return q15_dot_rows(I16s { data, scales }, r0, cols, &x[..width], out);
        }
        out.iter_mut().for_each(|o| *o = S::ZERO);
        dispatch!(self, e => {
            // As in [`Tensor::axpy_rows_from`]: f32 rows take blocks of ten first.
            let mut c0 = 0;
            if row_cut(&e) {
                while c0 + 10 <= width {
                    dot_columns::<S, _, 10>(e, r0, cols, c0, x, out);
                    c0 += 10;
                }
            }
            column_blocks!(width - c0, wide(&e), k0, N => dot_columns::<S, _, N>(e, r0, cols, c0 + k0, x, out));
            for (j, o) in out.iter_mut().enumerate() {
                *o = scaled(*o, e.scale::<S>(r0.saturating_add(j)));
            }
        })
    }

    /// For a Q15 tensor, `out[j] = W[r0 + j, :]·x` with `x` drawn from an iterator (as much of
    /// it as a row holds): [`Tensor::dot_rows`] without a buffer for the whole of `x`, a block
    /// of [`fixed::BLOCK`] at a time — the forecast's `q_s·ψa_j` against `W_h`, which a q15
    /// blob stores output-major. False, `out` untouched, for any other storage.
    pub fn q15_dot_rows_from<S: Real>(
        &self,
        r0: usize,
        x: impl Iterator<Item = S>,
        out: &mut [S],
    ) -> bool {
        let Storage::Q15 { data, scales } = self.storage else {
            return false;
        };
        q15_dot_rows_iter(I16s { data, scales }, r0, self.cols, x, out);
        true
    }

    /// `f(k, W[r, k·n .. (k+1)·n]·x)` for each whole segment `k` of row `r`, `n = x.len()`:
    /// a row read as `cols/n` consecutive vectors (as `W_oo`'s row is `p_oo` blocks of `p_a`)
    /// — the bits of [`Tensor::dot_row`] per segment; four segments at a time share the
    /// loads of `x`.
    #[inline]
    pub fn dot_segments<S: Real>(&self, r: usize, x: &[S], mut f: impl FnMut(usize, S)) {
        let (cols, n) = (self.cols, x.len());
        if n == 0 {
            return;
        }
        let segments = cols / n;
        let start = r.saturating_mul(cols);
        let at = |k: usize| start.saturating_add(k.saturating_mul(n));
        dispatch!(self, e => {
            let scale = e.scale::<S>(r);
            let mut k = 0;
            while k + 4 <= segments {
                let spans = [0, 1, 2, 3].map(|i| e.span::<S>(at(k + i), at(k + i + 1)));
                for (i, d) in dot4(x, spans).into_iter().enumerate() {
                    f(k + i, scaled(d, scale));
                }
                k += 4;
            }
            for k in k..segments {
                f(k, scaled_dot(x, e.span::<S>(at(k), at(k + 1)), scale));
            }
        })
    }
}

/// [`Tensor::axpy_rows_from`] on a Q15 tensor ([`crate::fixed`]): each block of up to
/// [`fixed::BLOCK`] rows has its coefficients `f_j = a_j·scale_j` quantised to one power of
/// two, and `y[c] += 2^exp·Σ_j m_j·q[r_j, c]` summed in integers, a block of columns at a time.
/// Out of line: one copy of the code however many call sites (flash on the device).
#[inline(never)]
fn q15_axpy_rows<S: Real>(
    e: I16s<'_>,
    r0: usize,
    stride: usize,
    cols: usize,
    a: impl Iterator<Item = S>,
    y: &mut [S],
) {
    let mut a = a;
    S::note_integer_call();
    let mut scales = e.scales_from::<S>(r0, stride);
    let mut f = [S::ZERO; fixed::BLOCK];
    let mut m = [0i32; fixed::BLOCK];
    let mut rk = r0;
    loop {
        let mut n = 0;
        for (fj, (aj, scale)) in f.iter_mut().zip((&mut a).zip(&mut scales)) {
            *fj = fold(aj, scale);
            n += 1;
        }
        if n == 0 {
            break;
        }
        match fixed::quantise(&f[..n], &mut m) {
            Some(exp) => {
                let m = &m[..n];
                if WIDE {
                    let width = y.len();
                    let mut c0 = 0;
                    while c0 + 4 <= width {
                        q15_axpy_columns::<S, 4>(e.data, rk, cols, stride, c0, m, exp, y);
                        c0 += 4;
                    }
                    while c0 < width {
                        q15_axpy_columns::<S, 1>(e.data, rk, cols, stride, c0, m, exp, y);
                        c0 += 1;
                    }
                } else {
                    q15_axpy_by_rows(e.data, rk, cols, stride, m, exp, y);
                }
            }
            None => fixed::poison(y),
        }
        if n < fixed::BLOCK {
            break;
        }
        rk = rk.saturating_add(n.saturating_mul(stride));
    }
}

/// `y[c0 + i] += 2^exp·Σ_j m_j·q[r0 + j·stride, c0 + i]` for `i < N`: `N` `i64` sums over the
/// block's rows (each product exact in 32 bits), one conversion each.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn q15_axpy_columns<S: Real, const N: usize>(
    data: &[u8],
    r0: usize,
    cols: usize,
    stride: usize,
    c0: usize,
    m: &[i32],
    exp: i32,
    y: &mut [S],
) {
    let Some(block) = y.get_mut(c0..c0 + N) else {
        return;
    };
    let start = r0.saturating_mul(cols).saturating_add(c0).saturating_mul(2);
    let step = stride.saturating_mul(cols).saturating_mul(2).max(1);
    let rows = data.get(start..).unwrap_or(&[]).chunks(step);
    let mut acc = [0i64; N];
    for (&mj, row) in m.iter().zip(rows) {
        let Some(b) = row.get(..2 * N) else {
            break;
        };
        S::note_integer_products(N);
        for (i, t) in acc.iter_mut().enumerate() {
            let q = i16::from_le_bytes([b[2 * i], b[2 * i + 1]]) as i32;
            *t += (mj * q) as i64;
        }
    }
    for (yc, &t) in block.iter_mut().zip(&acc) {
        *yc += fixed::block_sum::<S>(t, exp);
    }
}

/// `y[c] += 2^exp·Σ_j m_j·q[r0 + j·stride, c]`: the rows taken in turn, each row's products
/// added to [`Q15_COLUMNS`] `i64` sums of columns (each product exact in 32 bits; integer sums
/// are exact, so the order is free and the bits are those of any other), one conversion a sum.
/// A row read contiguously costs no per-column setup, which a core without registers to spare
/// (the M0: eight) pays for column blocks.
#[inline(always)]
fn q15_axpy_by_rows<S: Real>(
    data: &[u8],
    r0: usize,
    cols: usize,
    stride: usize,
    m: &[i32],
    exp: i32,
    y: &mut [S],
) {
    let step = stride.saturating_mul(cols).saturating_mul(2).max(1);
    for (k, yk) in y.chunks_mut(Q15_COLUMNS).enumerate() {
        let c0 = k * Q15_COLUMNS;
        let start = r0.saturating_mul(cols).saturating_add(c0).saturating_mul(2);
        let rows = data.get(start..).unwrap_or(&[]).chunks(step);
        let mut acc = [0i64; Q15_COLUMNS];
        let acc = &mut acc[..yk.len()];
        let width = 2 * acc.len();
        let mut rows = m.iter().zip(rows.map_while(|row| row.get(..width)));
        // Two rows at a time: |m_j·q| ≤ (2^15 − 1)², so two products' sum fits an i32 and
        // one 64-bit addition serves both.
        while let Some((&m0, b0)) = rows.next() {
            let Some((&m1, b1)) = rows.next() else {
                S::note_integer_products(acc.len());
                for (t, q) in acc.iter_mut().zip(b0.chunks_exact(2)) {
                    *t += (m0 * i16::from_le_bytes([q[0], q[1]]) as i32) as i64;
                }
                break;
            };
            S::note_integer_products(2 * acc.len());
            let pairs = b0.chunks_exact(2).zip(b1.chunks_exact(2));
            for (t, (q0, q1)) in acc.iter_mut().zip(pairs) {
                let p0 = m0 * i16::from_le_bytes([q0[0], q0[1]]) as i32;
                let p1 = m1 * i16::from_le_bytes([q1[0], q1[1]]) as i32;
                *t += (p0 + p1) as i64;
            }
        }
        for (yc, &t) in yk.iter_mut().zip(acc.iter()) {
            *yc += fixed::block_sum::<S>(t, exp);
        }
    }
}

/// Columns [`q15_axpy_by_rows`] sums at a time (`8·Q15_COLUMNS` bytes of stack).
const Q15_COLUMNS: usize = 32;

/// [`Tensor::dot_rows`] on a Q15 tensor ([`crate::fixed`]): `x` quantised a block of
/// [`fixed::BLOCK`] elements at a time, each row's products with the block summed in integers,
/// the blocks' sums added in order, then the row's scale. Out of line, as [`q15_axpy_rows`].
///
/// A row's products are taken two at a time, the row's two adjacent 16-bit weights against two
/// adjacent 16-bit mantissas (`|m| ≤ 2^15 − 1`, `|q| ≤ 2^15`: the pair's sum fits an `i32`),
/// one 64-bit addition a pair (the M4's dual multiply-add `smuad`); integer sums are exact, so
/// the bits are those of the element-by-element loop.
#[inline(never)]
fn q15_dot_rows<S: Real>(e: I16s<'_>, r0: usize, cols: usize, x: &[S], out: &mut [S]) {
    S::note_integer_call();
    // The block's mantissas as 16-bit integers side by side, as the weights are.
    let mut pairs = [0i16; fixed::BLOCK];
    let (rows, row_bytes, scales) = rows_from(e, r0, cols);
    // Whole rows of one block (the bilinear factors, W x of a short x): each output's dot,
    // its conversion and its scale in one pass over exactly-sized rows — the bits of the
    // general loop below (`0 + s` is `s`; the block's sum is never −0).
    if x.len() == cols && cols <= fixed::BLOCK {
        let Some(exp) = fixed::quantise(x, &mut pairs) else {
            out.iter_mut().for_each(|o| *o = S::ZERO);
            fixed::poison(out);
            for (o, scale) in out.iter_mut().zip(scales) {
                *o = scaled(*o, Some(S::from_f32(scale)));
            }
            return;
        };
        let n = x.len();
        let (whole, last) = pairs[..n].split_at(n & !1);
        // Every output with a row is written; any past the stored rows is 0.
        let mut written = 0;
        for ((o, row), scale) in out.iter_mut().zip(rows.chunks_exact(row_bytes)).zip(scales) {
            written += 1;
            let words = row.chunks_exact(4);
            let tail = words.remainder();
            let mut acc = 0i64;
            for (w, x) in words.zip(whole.chunks_exact(2)) {
                let w0 = i16::from_le_bytes(w[..2].try_into().unwrap_or([0; 2])) as i32;
                let w1 = i16::from_le_bytes(w[2..].try_into().unwrap_or([0; 2])) as i32;
                acc += (w0 * x[0] as i32 + w1 * x[1] as i32) as i64;
            }
            if let ([w0, w1], [x]) = (tail, last) {
                acc += (i16::from_le_bytes([*w0, *w1]) as i32 * *x as i32) as i64;
            }
            S::note_integer_pair_products(n);
            *o = fixed::block_sum::<S>(acc, exp) * S::from_f32(scale);
        }
        out.iter_mut().skip(written).for_each(|o| *o = S::ZERO);
        return;
    }
    q15_dot_rows_blocks(rows, row_bytes, scales, x.iter().copied(), out);
}

/// [`Tensor::q15_dot_rows_from`]'s kernel, out of line as [`q15_dot_rows`].
#[inline(never)]
fn q15_dot_rows_iter<S: Real>(
    e: I16s<'_>,
    r0: usize,
    cols: usize,
    x: impl Iterator<Item = S>,
    out: &mut [S],
) {
    S::note_integer_call();
    let (rows, row_bytes, scales) = rows_from(e, r0, cols);
    q15_dot_rows_blocks(rows, row_bytes, scales, x.take(cols), out);
}

/// A Q15 tensor's rows from `r0` on (each `2·cols` bytes, walked in step with the outputs: no
/// index arithmetic per output), the bytes of a row, and each row's scale (0 past the stored
/// ones, as `f32_at` reads them), one word read.
#[inline(always)]
fn rows_from<'t>(
    e: I16s<'t>,
    r0: usize,
    cols: usize,
) -> (&'t [u8], usize, impl Iterator<Item = f32> + 't) {
    let row_bytes = cols.saturating_mul(2).max(1);
    let rows = e.data.get(r0.saturating_mul(row_bytes)..).unwrap_or(&[]);
    let scales = e.scales.get(r0.saturating_mul(4)..).unwrap_or(&[]);
    let scales = scales
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap_or([0; 4])))
        .chain(core::iter::repeat(0.0));
    (rows, row_bytes, scales)
}

/// The general loop of [`q15_dot_rows`], `x` drawn from an iterator a block of
/// [`fixed::BLOCK`] at a time (no buffer for the whole of it: the forecast's `q_s·ψa_j`
/// against `W_h` stored output-major, [`Tensor::q15_dot_rows_from`]): each block quantised,
/// each row's products with it summed in integers two a pair, the blocks' sums added in
/// order, then each row's scale. `rows` are the stored rows from the first output on
/// (`row_bytes` each), `scales` their scales. Inlined into its two callers, each out of line.
#[inline(always)]
fn q15_dot_rows_blocks<S: Real>(
    rows: &[u8],
    row_bytes: usize,
    scales: impl Iterator<Item = f32>,
    x: impl Iterator<Item = S>,
    out: &mut [S],
) {
    let mut pairs = [0i16; fixed::BLOCK];
    let mut xb = [S::ZERO; fixed::BLOCK];
    let mut x = x;
    out.iter_mut().for_each(|o| *o = S::ZERO);
    let mut at = 0;
    loop {
        let mut n = 0;
        for (t, v) in xb.iter_mut().zip(&mut x) {
            *t = v;
            n += 1;
        }
        if n == 0 {
            break;
        }
        let xb = &xb[..n];
        if let Some(exp) = fixed::quantise(xb, &mut pairs) {
            let (whole, last) = pairs[..n].split_at(n & !1);
            for (o, row) in out.iter_mut().zip(rows.chunks(row_bytes)) {
                let bytes = row.get(at..).unwrap_or(&[]);
                let bytes = bytes.get(..2 * n).unwrap_or(bytes);
                let words = bytes.chunks_exact(4);
                let tail = words.remainder();
                let mut acc = 0i64;
                let mut terms = 0;
                for (w, x) in words.zip(whole.chunks_exact(2)) {
                    let w0 = i16::from_le_bytes(w[..2].try_into().unwrap_or([0; 2])) as i32;
                    let w1 = i16::from_le_bytes(w[2..].try_into().unwrap_or([0; 2])) as i32;
                    acc += (w0 * x[0] as i32 + w1 * x[1] as i32) as i64;
                    terms += 2;
                }
                if let ([w0, w1], [x]) = (tail, last) {
                    acc += (i16::from_le_bytes([*w0, *w1]) as i32 * *x as i32) as i64;
                    terms += 1;
                }
                // Block by block, each output's sum and its loop paid a block: the
                // counter's first kind (budget's `imac`), not the one-pass dots'.
                S::note_integer_products(terms);
                *o += fixed::block_sum::<S>(acc, exp);
            }
        } else {
            fixed::poison(out);
        }
        if n < fixed::BLOCK {
            break;
        }
        at += 2 * fixed::BLOCK;
    }
    for (o, scale) in out.iter_mut().zip(scales) {
        *o = scaled(*o, Some(S::from_f32(scale)));
    }
}

/// A coefficient with a row's scale folded in (`a·scale`), or as it is (float kinds).
#[inline(always)]
fn fold<S: Real>(a: S, scale: Option<S>) -> S {
    match scale {
        Some(scale) => a * scale,
        None => a,
    }
}

/// `y[c0 + i] += Σ_j f[j]·w[j, c0 + i]` for `i < N`, `w[j, :]` the stored elements of row
/// `r0 + j·stride` (unscaled: `f_j` has the row's scale folded in, as [`axpy`] folds it): the
/// `N` sums held in registers across the rows, each in row order. `y` is at least `c0 + N`
/// long.
#[inline(always)]
fn axpy_columns<S: Real, E: Elements, const N: usize>(
    e: E,
    r0: usize,
    cols: usize,
    stride: usize,
    c0: usize,
    f: &[S],
    y: &mut [S],
) {
    let Some(block) = y.get_mut(c0..c0 + N) else {
        return;
    };
    let mut acc: [S; N] = core::array::from_fn(|i| block[i]);
    // Consecutive rows take the cut checked once for the block (on a core with a float
    // unit; on the others a product's library call dwarfs the cut, and the code is smaller).
    if E::ROW_CUT && WIDE && stride == 1 {
        add_columns(&mut acc, f, e.row_columns::<S, N>(r0, cols, f.len(), c0));
    } else {
        add_columns(
            &mut acc,
            f,
            e.columns::<S, N>(r0, cols, stride, f.len(), c0),
        );
    }
    block.copy_from_slice(&acc);
}

/// `acc[i] += Σ_j f[j]·w_j[i]` over the rows `w_j` in order.
#[inline(always)]
fn add_columns<S: Real, const N: usize>(
    acc: &mut [S; N],
    f: &[S],
    rows: impl Iterator<Item = [S; N]>,
) {
    for (&fj, w) in f.iter().zip(rows) {
        for (t, &wi) in acc.iter_mut().zip(w.iter()) {
            *t += fj * wi;
        }
    }
}

/// `out[j] += Σ_{i<N} x[c0 + i]·w[j, c0 + i]` (the stored elements of row `r0 + j`, in
/// order), the `N` elements of `x` held in registers across the rows.
#[inline(always)]
pub(crate) fn dot_columns<S: Real, E: Elements, const N: usize>(
    e: E,
    r0: usize,
    cols: usize,
    c0: usize,
    x: &[S],
    out: &mut [S],
) {
    let Some(xb) = x.get(c0..c0 + N) else {
        return;
    };
    let xb: [S; N] = core::array::from_fn(|i| xb[i]);
    // As in [`axpy_columns`]: the cut checked once on a core with a float unit.
    if E::ROW_CUT && WIDE {
        dot_rows_into(&xb, e.row_columns::<S, N>(r0, cols, out.len(), c0), out);
    } else {
        dot_rows_into(&xb, e.columns::<S, N>(r0, cols, 1, out.len(), c0), out);
    }
}

/// `out[j] += Σ_i x[i]·w_j[i]` over the rows `w_j` in order.
#[inline(always)]
fn dot_rows_into<S: Real, const N: usize>(
    x: &[S; N],
    rows: impl Iterator<Item = [S; N]>,
    out: &mut [S],
) {
    for (o, w) in out.iter_mut().zip(rows) {
        let mut t = *o;
        for (&xi, &wi) in x.iter().zip(w.iter()) {
            t += xi * wi;
        }
        *o = t;
    }
}

/// A sum times a row's scale, if it has one.
#[inline(always)]
fn scaled<S: Real>(acc: S, scale: Option<S>) -> S {
    match scale {
        Some(scale) => acc * scale,
        None => acc,
    }
}

/// Four dots with the same `x`, `Σ_c x_c·w_k[c]` each in index order: the bits of four
/// [`scaled_dot`]s without their scales.
#[inline(always)]
pub(crate) fn dot4<S: Real, I: Iterator<Item = S>>(x: &[S], rows: [I; 4]) -> [S; 4] {
    let [i0, i1, i2, i3] = rows;
    let mut acc = [S::ZERO; 4];
    for ((((&xc, w0), w1), w2), w3) in x.iter().zip(i0).zip(i1).zip(i2).zip(i3) {
        acc[0] += xc * w0;
        acc[1] += xc * w1;
        acc[2] += xc * w2;
        acc[3] += xc * w3;
    }
    acc
}

/// `y[c] += f·w_c` over a row's elements.
#[inline(always)]
fn add_scaled<S: Real>(f: S, row: impl Iterator<Item = S>, y: &mut [S]) {
    for (yc, w) in y.iter_mut().zip(row) {
        *yc += f * w;
    }
}

/// `Σ_c x_c·w_c`, times the row's scale if it has one.
#[inline(always)]
fn scaled_dot<S: Real>(x: &[S], row: impl Iterator<Item = S>, scale: Option<S>) -> S {
    let mut acc = S::ZERO;
    for (&xc, w) in x.iter().zip(row) {
        acc += xc * w;
    }
    scaled(acc, scale)
}

/// Rows whose coefficients the axpy kernels fold at a time (a stack buffer of this many).
const ROWS: usize = 32;

/// Whether the kernels take columns in blocks of 8, 4 and 2 (then single ones): where a float
/// unit keeps a block's sums in registers. On an Arm core without one (the `eabi` targets, soft
/// float) every product is a library call, so blocks gain nothing and cost flash: there the
/// columns go one at a time. Either way each sum is the same, in the same order (the same bits).
pub(crate) const WIDE: bool = !cfg!(all(target_arch = "arm", target_abi = "eabi"));

/// [`WIDE`] for a storage kind (a regenerated tensor's elements cost far more than a block
/// saves: one column at a time).
#[inline(always)]
fn wide<E: Elements>(_: &E) -> bool {
    WIDE && E::BLOCKS
}

/// Whether a kind's kernels take its cut of consecutive rows ([`Elements::ROW_CUT`]) and its
/// wider blocks: f32 rows on a core with a float unit ([`WIDE`]).
#[inline(always)]
fn row_cut<E: Elements>(_: &E) -> bool {
    E::ROW_CUT && WIDE
}

/// `$body` for each block of columns `$c0..$c0 + $n` of `0..$width`, `$n` a `const` of the
/// block (8, 8, …, 4, 2, then 1; only 1 unless `$wide`).
macro_rules! column_blocks {
    ($width:expr, $wide:expr, $c0:ident, $n:ident => $body:expr) => {{
        let width = $width;
        let mut $c0 = 0;
        if $wide {
            while $c0 + 8 <= width {
                const $n: usize = 8;
                $body;
                $c0 += 8;
            }
            if $c0 + 4 <= width {
                const $n: usize = 4;
                $body;
                $c0 += 4;
            }
            if $c0 + 2 <= width {
                const $n: usize = 2;
                $body;
                $c0 += 2;
            }
        }
        while $c0 < width {
            const $n: usize = 1;
            $body;
            $c0 += 1;
        }
    }};
}
pub(crate) use column_blocks;

/// Runs `$body` with `$e` bound to the tensor's storage as an [`Elements`] value: the one
/// `match` on the storage kind, outside the body's loops, so each loop is monomorphic.
macro_rules! dispatch {
    ($t:expr, $e:ident => $body:expr) => {
        match $t.storage {
            Storage::F64(d) => {
                let $e = F64s(d);
                $body
            }
            Storage::F32(d) => {
                let $e = F32s(d);
                $body
            }
            // A Q15 tensor's element reads are i16's; its block sums take `crate::fixed`.
            Storage::I16 { data, scales } | Storage::Q15 { data, scales } => {
                let $e = I16s { data, scales };
                $body
            }
            Storage::I8 { data, scales } => {
                let $e = I8s { data, scales };
                $body
            }
            Storage::Normal {
                seed,
                stream,
                sigma,
            } => {
                let $e = Normals {
                    seed,
                    stream,
                    sigma,
                };
                $body
            }
        }
    };
}
use dispatch;

/// One storage kind's elements, decoded: what the row kernels are generic over.
pub(crate) trait Elements: Copy {
    /// Whether column blocks pay for this kind ([`WIDE`]).
    const BLOCKS: bool = true;
    /// Whether [`Elements::row_columns`] has a cut of its own (else it is `columns`, and the
    /// kernels do not build a second copy of their loop for it).
    const ROW_CUT: bool = false;
    /// Elements `start..end` of the row-major layout, unscaled (an integer kind's stored
    /// integers), ending early where the storage does.
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S>;
    /// Row `r`'s scale (`None`, the default, for the float kinds).
    #[inline(always)]
    fn scale<S: Real>(self, r: usize) -> Option<S> {
        let _ = r;
        None
    }
    /// The scales of rows `r0, r0 + stride, …` (`None` for the float kinds, endless), ending
    /// where the storage does.
    #[inline(always)]
    fn scales_from<S: Real>(self, r0: usize, stride: usize) -> impl Iterator<Item = Option<S>> {
        let _ = (r0, stride);
        core::iter::repeat(None)
    }
    /// Columns `c0..c0 + N` of the `n` rows `r0, r0 + stride, …` of a `cols`-column layout,
    /// each row's `N` elements (unscaled); ends early where the storage does. Callers keep
    /// `c0 + N ≤ cols`.
    #[inline(always)]
    fn columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        stride: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        (0..n).map_while(move |j| {
            let r = r0.saturating_add(j.saturating_mul(stride));
            let start = r.saturating_mul(cols).saturating_add(c0);
            let mut w = [S::ZERO; N];
            let mut span = self.span::<S>(start, start.saturating_add(N));
            for wi in w.iter_mut() {
                *wi = span.next()?;
            }
            Some(w)
        })
    }
    /// [`Elements::columns`] of `n` consecutive rows (stride 1), the rows cut from one
    /// slice checked once: a row costs an iterator step (what kinds without a faster cut
    /// take: `columns` itself).
    #[inline(always)]
    fn row_columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        self.columns::<S, N>(r0, cols, 1, n, c0)
    }
    /// Rows `r0..r0 + n` of a `cols`-column layout, each as its scale and its elements
    /// (unscaled), sliced once for the block: a row costs an iterator step, not a bounds
    /// computation. Ends early where the storage does.
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)>;
}

/// The bytes from row `r0` of rows `width` bytes long, cut into those rows.
#[inline(always)]
fn byte_rows(
    bytes: &[u8],
    r0: usize,
    width: usize,
    n: usize,
) -> core::iter::Take<core::slice::ChunksExact<'_, u8>> {
    bytes
        .get(r0.saturating_mul(width)..)
        .unwrap_or(&[])
        .chunks_exact(width.max(1))
        .take(if width == 0 { 0 } else { n })
}

/// Rows `r0..r0 + n` of a `cols`-column layout of `size`-byte elements, whole (each chunk
/// `size·cols` long), for a block of columns `c0..c0 + N`: none unless `c0 + N ≤ cols`, checked
/// once here, so the block's bytes `size·c0..size·(c0 + N)` are in every row and their reads
/// need no check of their own.
#[inline(always)]
fn column_rows<const N: usize>(
    bytes: &[u8],
    size: usize,
    r0: usize,
    cols: usize,
    n: usize,
    c0: usize,
) -> core::iter::Take<core::slice::ChunksExact<'_, u8>> {
    let width = cols.saturating_mul(size);
    match c0.checked_add(N) {
        Some(end) if end <= cols => byte_rows(bytes, r0, width, n),
        _ => byte_rows(&[], 0, width, 0),
    }
}

/// Row scales from row `r0`, as f32 values.
#[inline(always)]
fn scale_rows(scales: &[u8], r0: usize) -> impl Iterator<Item = f32> + '_ {
    scales
        .get(r0.saturating_mul(4)..)
        .unwrap_or(&[])
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
}

#[derive(Clone, Copy)]
pub(crate) struct F64s<'a>(pub(crate) &'a [f64]);
#[derive(Clone, Copy)]
pub(crate) struct F32s<'a>(pub(crate) &'a [u8]);
#[derive(Clone, Copy)]
pub(crate) struct I16s<'a> {
    pub(crate) data: &'a [u8],
    pub(crate) scales: &'a [u8],
}
#[derive(Clone, Copy)]
pub(crate) struct I8s<'a> {
    pub(crate) data: &'a [u8],
    pub(crate) scales: &'a [u8],
}
#[derive(Clone, Copy)]
struct Normals {
    seed: u64,
    stream: u64,
    sigma: f64,
}

impl Elements for F64s<'_> {
    #[inline(always)]
    fn columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        stride: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        let start = r0.saturating_mul(cols).saturating_add(c0);
        let step = stride.saturating_mul(cols).max(1);
        let rows = self.0.get(start..).unwrap_or(&[]).chunks(step).take(n);
        rows.map_while(|row| {
            let w = row.get(..N)?;
            Some(core::array::from_fn(|i| S::from_f64(w[i])))
        })
    }
    #[inline(always)]
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S> {
        self.0
            .get(start..end)
            .unwrap_or(&[])
            .iter()
            .map(|&w| S::from_f64(w))
    }
    #[inline(always)]
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)> {
        self.0
            .get(r0.saturating_mul(cols)..)
            .unwrap_or(&[])
            .chunks_exact(cols.max(1))
            .take(if cols == 0 { 0 } else { n })
            .map(|row| (None, row.iter().map(|&w| S::from_f64(w))))
    }
}

impl Elements for F32s<'_> {
    const ROW_CUT: bool = true;
    #[inline(always)]
    fn row_columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        let from = 4 * c0;
        column_rows::<N>(self.0, 4, r0, cols, n, c0).map(move |row| {
            core::array::from_fn(|i| {
                let b = &row[from + 4 * i..from + 4 * i + 4];
                S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            })
        })
    }
    #[inline(always)]
    fn columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        stride: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        let start = r0.saturating_mul(cols).saturating_add(c0).saturating_mul(4);
        let step = stride.saturating_mul(cols).saturating_mul(4).max(1);
        let rows = self.0.get(start..).unwrap_or(&[]).chunks(step).take(n);
        rows.map_while(|row| {
            let b = row.get(..4 * N)?;
            let w = core::array::from_fn(|i| {
                S::from_f32(f32::from_le_bytes([
                    b[4 * i],
                    b[4 * i + 1],
                    b[4 * i + 2],
                    b[4 * i + 3],
                ]))
            });
            Some(w)
        })
    }
    #[inline(always)]
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S> {
        self.0
            .get(start.saturating_mul(4)..end.saturating_mul(4))
            .unwrap_or(&[])
            .chunks_exact(4)
            .map(|b| S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])))
    }
    #[inline(always)]
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)> {
        byte_rows(self.0, r0, cols.saturating_mul(4), n).map(|row| {
            let values = row
                .chunks_exact(4)
                .map(|b| S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])));
            (None, values)
        })
    }
}

impl Elements for I16s<'_> {
    #[inline(always)]
    fn scales_from<S: Real>(self, r0: usize, stride: usize) -> impl Iterator<Item = Option<S>> {
        let scales = self.scales.get(r0.saturating_mul(4)..).unwrap_or(&[]);
        scales
            .chunks(stride.saturating_mul(4).max(1))
            .map_while(|b| b.get(..4))
            .map(|b| Some(S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))))
    }
    #[inline(always)]
    fn columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        stride: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        let start = r0.saturating_mul(cols).saturating_add(c0).saturating_mul(2);
        let step = stride.saturating_mul(cols).saturating_mul(2).max(1);
        let rows = self.data.get(start..).unwrap_or(&[]).chunks(step).take(n);
        rows.map_while(|row| {
            let b = row.get(..2 * N)?;
            Some(core::array::from_fn(|i| {
                S::from_f32(i16::from_le_bytes([b[2 * i], b[2 * i + 1]]) as f32)
            }))
        })
    }
    #[inline(always)]
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S> {
        self.data
            .get(start.saturating_mul(2)..end.saturating_mul(2))
            .unwrap_or(&[])
            .chunks_exact(2)
            .map(|b| S::from_f32(i16::from_le_bytes([b[0], b[1]]) as f32))
    }
    #[inline(always)]
    fn scale<S: Real>(self, r: usize) -> Option<S> {
        Some(S::from_f32(f32_at(self.scales, r)))
    }
    #[inline(always)]
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)> {
        byte_rows(self.data, r0, cols.saturating_mul(2), n)
            .zip(scale_rows(self.scales, r0))
            .map(|(row, scale)| {
                let values = row
                    .chunks_exact(2)
                    .map(|b| S::from_f32(i16::from_le_bytes([b[0], b[1]]) as f32));
                (Some(S::from_f32(scale)), values)
            })
    }
}

impl Elements for I8s<'_> {
    #[inline(always)]
    fn scales_from<S: Real>(self, r0: usize, stride: usize) -> impl Iterator<Item = Option<S>> {
        let scales = self.scales.get(r0.saturating_mul(4)..).unwrap_or(&[]);
        scales
            .chunks(stride.saturating_mul(4).max(1))
            .map_while(|b| b.get(..4))
            .map(|b| Some(S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]]))))
    }
    #[inline(always)]
    fn columns<S: Real, const N: usize>(
        self,
        r0: usize,
        cols: usize,
        stride: usize,
        n: usize,
        c0: usize,
    ) -> impl Iterator<Item = [S; N]> {
        let start = r0.saturating_mul(cols).saturating_add(c0);
        let step = stride.saturating_mul(cols).max(1);
        let rows = self.data.get(start..).unwrap_or(&[]).chunks(step).take(n);
        rows.map_while(|row| {
            let b = row.get(..N)?;
            Some(core::array::from_fn(|i| S::from_f32(b[i] as i8 as f32)))
        })
    }
    #[inline(always)]
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S> {
        self.data
            .get(start..end)
            .unwrap_or(&[])
            .iter()
            .map(|&b| S::from_f32(b as i8 as f32))
    }
    #[inline(always)]
    fn scale<S: Real>(self, r: usize) -> Option<S> {
        Some(S::from_f32(f32_at(self.scales, r)))
    }
    #[inline(always)]
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)> {
        byte_rows(self.data, r0, cols, n)
            .zip(scale_rows(self.scales, r0))
            .map(|(row, scale)| {
                let values = row.iter().map(|&b| S::from_f32(b as i8 as f32));
                (Some(S::from_f32(scale)), values)
            })
    }
}

impl Elements for Normals {
    const BLOCKS: bool = false;
    #[inline(always)]
    fn span<S: Real>(self, start: usize, end: usize) -> impl Iterator<Item = S> {
        (start..end).map(move |i| {
            S::from_f64(standard_normal(self.seed, self.stream, i as u64) / self.sigma)
        })
    }
    #[inline(always)]
    fn rows<S: Real>(
        self,
        r0: usize,
        cols: usize,
        n: usize,
    ) -> impl Iterator<Item = (Option<S>, impl Iterator<Item = S>)> {
        (r0..r0.saturating_add(n)).map(move |r| {
            let start = r.saturating_mul(cols);
            (None, self.span(start, start.saturating_add(cols)))
        })
    }
}

/// `y[c] += a·W[r, c]`: with a row scale, `f = a·scale_r` once, then `y[c] += f·q[r, c]`.
#[inline(always)]
pub(crate) fn axpy<S: Real, E: Elements>(e: E, r: usize, cols: usize, a: S, y: &mut [S]) {
    let start = r.saturating_mul(cols);
    let f = match e.scale::<S>(r) {
        Some(scale) => a * scale,
        None => a,
    };
    for (yc, w) in y
        .iter_mut()
        .zip(e.span::<S>(start, start.saturating_add(cols)))
    {
        *yc += f * w;
    }
}

/// `Σ_c W[r, c0 + c]·x[c]`: with a row scale, the sum of `x[c]·q[r, c0 + c]` times `scale_r`.
#[inline(always)]
pub(crate) fn dot<S: Real, E: Elements>(e: E, r: usize, cols: usize, c0: usize, x: &[S]) -> S {
    let start = r.saturating_mul(cols).saturating_add(c0);
    let n = x.len().min(cols.saturating_sub(c0));
    let mut acc = S::ZERO;
    for (&xc, w) in x.iter().zip(e.span::<S>(start, start.saturating_add(n))) {
        acc += xc * w;
    }
    match e.scale::<S>(r) {
        Some(scale) => acc * scale,
        None => acc,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_storage_reads_the_same_matrix() {
        // W = [[1, −2, 3], [0.5, 0, −1]]
        let w = [1.0, -2.0, 3.0, 0.5, 0.0, -1.0];
        let f32b: [u8; 24] = {
            let mut b = [0u8; 24];
            for (i, v) in w.iter().enumerate() {
                b[4 * i..4 * i + 4].copy_from_slice(&(*v as f32).to_le_bytes());
            }
            b
        };
        // i16 with scales 3/32767 and 1/32767: q = round(w/scale)
        let scales_v = [3.0f32 / 32767.0, 1.0 / 32767.0];
        let mut i16b = [0u8; 12];
        let mut i8b = [0u8; 6];
        let mut sc16 = [0u8; 8];
        let mut sc8 = [0u8; 8];
        let scales8 = [3.0f32 / 127.0, 1.0 / 127.0];
        for r in 0..2 {
            sc16[4 * r..4 * r + 4].copy_from_slice(&scales_v[r].to_le_bytes());
            sc8[4 * r..4 * r + 4].copy_from_slice(&scales8[r].to_le_bytes());
            for c in 0..3 {
                let i = r * 3 + c;
                let q = libm::round(w[i] / scales_v[r] as f64) as i16;
                i16b[2 * i..2 * i + 2].copy_from_slice(&q.to_le_bytes());
                i8b[i] = libm::round(w[i] / scales8[r] as f64) as i8 as u8;
            }
        }
        let tensors = [
            (Tensor::f64(&w, 2, 3), 0.0),
            (
                Tensor {
                    storage: Storage::F32(&f32b),
                    rows: 2,
                    cols: 3,
                },
                1e-7,
            ),
            (
                Tensor {
                    storage: Storage::I16 {
                        data: &i16b,
                        scales: &sc16,
                    },
                    rows: 2,
                    cols: 3,
                },
                1e-4,
            ),
            (
                Tensor {
                    storage: Storage::I8 {
                        data: &i8b,
                        scales: &sc8,
                    },
                    rows: 2,
                    cols: 3,
                },
                2e-2,
            ),
        ];
        for (t, tol) in tensors {
            t.validate("w").unwrap();
            for i in 0..6 {
                assert!((t.get::<f64>(i) - w[i]).abs() <= tol, "{:?} {i}", t.storage);
            }
            let mut y = [0.0f64; 3];
            t.axpy_row(1, 2.0, &mut y);
            assert!((y[0] - 1.0).abs() <= 2.0 * tol && (y[2] + 2.0).abs() <= 2.0 * tol);
            let d = t.dot_row(0, 1, &[1.0f64, 1.0]);
            assert!((d - 1.0).abs() <= 2.0 * tol, "{d}");
        }
    }

    /// The element-wise arithmetic of each storage kind, written out: `y += a·w` for the
    /// float kinds and `y += (a·scale)·q` for the integer ones; a dot is `Σ x·w` (times the
    /// scale). The block kernels must give exactly these bits.
    fn reference_axpy(t: &Tensor<'_>, r: usize, a: f32, y: &mut [f32]) {
        for (c, yc) in y.iter_mut().enumerate().take(t.cols) {
            let i = r * t.cols + c;
            *yc += match t.storage {
                Storage::I16 { data, scales } => {
                    let q = i16::from_le_bytes([data[2 * i], data[2 * i + 1]]) as f32;
                    (a * f32_at(scales, r)) * q
                }
                Storage::I8 { data, scales } => (a * f32_at(scales, r)) * (data[i] as i8 as f32),
                _ => a * t.get::<f32>(i),
            };
        }
    }

    fn reference_dot(t: &Tensor<'_>, r: usize, c0: usize, x: &[f32]) -> f32 {
        let mut acc = 0.0f32;
        for (c, &xc) in x.iter().enumerate().take(t.cols - c0) {
            let i = r * t.cols + c0 + c;
            acc += xc
                * match t.storage {
                    Storage::I16 { data, .. } => {
                        i16::from_le_bytes([data[2 * i], data[2 * i + 1]]) as f32
                    }
                    Storage::I8 { data, .. } => data[i] as i8 as f32,
                    _ => t.get::<f32>(i),
                };
        }
        match t.storage {
            Storage::I16 { scales, .. } | Storage::I8 { scales, .. } => acc * f32_at(scales, r),
            _ => acc,
        }
    }

    /// Every block kernel, in every storage kind, has the bits of the element-wise reference
    /// (a 12×15 matrix read as blocks, strided rows, rows and segments, each through the
    /// blocked loops and their remainders: 15 columns are blocks of 8, 4, 2 and 1).
    #[test]
    fn the_block_kernels_have_the_bits_of_the_element_wise_arithmetic() {
        const R: usize = 12;
        const C: usize = 15;
        let w: [f64; R * C] = core::array::from_fn(|i| standard_normal(9, 1, i as u64));
        let mut f32b = [0u8; 4 * R * C];
        let (mut i16b, mut i8b) = ([0u8; 2 * R * C], [0u8; R * C]);
        let (mut sc16, mut sc8) = ([0u8; 4 * R], [0u8; 4 * R]);
        for r in 0..R {
            let max = (0..C).map(|c| w[r * C + c].abs()).fold(0.0, f64::max);
            let (s16, s8) = ((max / 32767.0) as f32, (max / 127.0) as f32);
            sc16[4 * r..4 * r + 4].copy_from_slice(&s16.to_le_bytes());
            sc8[4 * r..4 * r + 4].copy_from_slice(&s8.to_le_bytes());
            for c in 0..C {
                let i = r * C + c;
                f32b[4 * i..4 * i + 4].copy_from_slice(&(w[i] as f32).to_le_bytes());
                let q = libm::round(w[i] / s16 as f64) as i16;
                i16b[2 * i..2 * i + 2].copy_from_slice(&q.to_le_bytes());
                i8b[i] = libm::round(w[i] / s8 as f64) as i8 as u8;
            }
        }
        let storages = [
            Storage::F64(&w),
            Storage::F32(&f32b),
            Storage::I16 {
                data: &i16b,
                scales: &sc16,
            },
            Storage::I8 {
                data: &i8b,
                scales: &sc8,
            },
            Storage::Normal {
                seed: 4,
                stream: 2,
                sigma: 0.7,
            },
        ];
        let a: [f32; 6] = [0.3, -1.7, 2.25, 0.8, -0.05, 1.4];
        let x: [f32; 2] = [1.1, -0.45];
        let x8: [f32; C] = core::array::from_fn(|i| 0.2 - 0.37 * i as f32 + 0.05 * (i * i) as f32);
        for storage in storages {
            let t = Tensor {
                storage,
                rows: R,
                cols: C,
            };
            // axpy_rows: y += Σ_j a_j·W[2 + j, :] (a block of four, then two)
            let (mut y, mut want) = ([0.5f32; C], [0.5f32; C]);
            t.axpy_rows(2, &a, &mut y);
            for (j, &aj) in a.iter().enumerate() {
                reference_axpy(&t, 2 + j, aj, &mut want);
            }
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "axpy_rows {storage:?}"
            );
            // every second row from 1: rows 1, 3, …, 11
            let (mut y, mut want) = ([-0.25f32; C], [-0.25f32; C]);
            t.axpy_rows_strided(1, 2, &a, &mut y);
            for (j, &aj) in a.iter().enumerate() {
                reference_axpy(&t, 1 + 2 * j, aj, &mut want);
            }
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "strided {storage:?}"
            );
            // a y shorter than the rows: its 7 columns only (blocks of 4, 2, 1)
            let (mut y, mut want) = ([0.75f32; 7], [0.75f32; 7]);
            t.axpy_rows(0, &a[..5], &mut y);
            for (j, &aj) in a[..5].iter().enumerate() {
                reference_axpy(&t, j, aj, &mut want);
            }
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "short y {storage:?}"
            );
            // axpy_block: rows 1..4 into a 3×C matrix
            let (mut y, mut want) = ([0.25f32; 3 * C], [0.25f32; 3 * C]);
            t.axpy_block(1, -0.6, &mut y);
            for j in 0..3 {
                reference_axpy(&t, 1 + j, -0.6, &mut want[j * C..(j + 1) * C]);
            }
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "axpy_block {storage:?}"
            );
            // dot_rows over rows 3..9 (four, then two)
            let mut out = [0.0f32; 6];
            t.dot_rows(3, &x8, &mut out);
            for (j, &o) in out.iter().enumerate() {
                let want = reference_dot(&t, 3 + j, 0, &x8);
                assert_eq!(o.to_bits(), want.to_bits(), "dot_rows {storage:?}");
            }
            // dot_segments of row 4: four segments of 2; eight of 1 (two blocks of four)
            for xs in [&x[..], &x[..1]] {
                let mut seen = 0;
                t.dot_segments(4, xs, |k, v| {
                    assert_eq!(k, seen, "segments in order");
                    let want = reference_dot(&t, 4, xs.len() * k, xs);
                    assert_eq!(v.to_bits(), want.to_bits(), "dot_segments {storage:?}");
                    seen += 1;
                });
                assert_eq!(seen, C / xs.len(), "dot_segments {storage:?}");
            }
            // The single-row kernels, too.
            let (mut y, mut want) = ([0.0f32; C], [0.0f32; C]);
            t.axpy_row(5, 1.3, &mut y);
            reference_axpy(&t, 5, 1.3, &mut want);
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "axpy_row {storage:?}"
            );
            let d = t.dot_row(0, 1, &x);
            assert_eq!(
                d.to_bits(),
                reference_dot(&t, 0, 1, &x).to_bits(),
                "dot_row {storage:?}"
            );
        }
    }

    /// The f32 cut of consecutive rows checked once (`row_columns`) reads the elements of the
    /// general strided one (`columns`, stride 1) for every block of columns and row range,
    /// and none when the block passes the last column.
    #[test]
    fn row_columns_read_what_columns_read() {
        const R: usize = 5;
        const C: usize = 7;
        let w: [f64; R * C] = core::array::from_fn(|i| (i as f64 * 0.37).sin() * 100.0);
        let f32b: [u8; 4 * R * C] =
            core::array::from_fn(|i| (w[i / 4] as f32).to_le_bytes()[i % 4]);
        fn check<E: Elements, const N: usize>(e: E) {
            for r0 in 0..R {
                for n in 0..=R - r0 {
                    for c0 in 0..=C {
                        let fast: [[f32; N]; R] = {
                            let mut out = [[f32::NAN; N]; R];
                            let mut count = 0;
                            for (o, w) in out.iter_mut().zip(e.row_columns::<f32, N>(r0, C, n, c0))
                            {
                                *o = w;
                                count += 1;
                            }
                            assert_eq!(count, if c0 + N <= C { n } else { 0 }, "{r0} {n} {c0}");
                            out
                        };
                        if c0 + N <= C {
                            for (j, w) in e.columns::<f32, N>(r0, C, 1, n, c0).enumerate() {
                                assert_eq!(w.map(f32::to_bits), fast[j].map(f32::to_bits));
                            }
                        }
                    }
                }
            }
        }
        check::<_, 1>(F32s(&f32b));
        check::<_, 4>(F32s(&f32b));
        check::<_, 8>(F32s(&f32b));
    }

    /// The integer axpy by rows (the M0's) and by column blocks (the other targets') give
    /// the same bits: integer sums are exact in any order.
    #[test]
    fn the_integer_axpy_by_rows_has_the_bits_of_the_column_blocks() {
        const R: usize = 40;
        const C: usize = 70;
        let data: [u8; 2 * R * C] = core::array::from_fn(|i| {
            let q = (standard_normal(4, 1, (i / 2) as u64) * 9000.0) as i16;
            q.to_le_bytes()[i % 2]
        });
        let f: [f32; 32] = core::array::from_fn(|j| (standard_normal(4, 2, j as u64)) as f32);
        let mut m = [0i32; 32];
        let exp = crate::fixed::quantise(&f, &mut m).unwrap();
        for (r0, stride, n, width) in [(0, 1, 32, C), (2, 1, 7, C), (1, 2, 19, 33), (0, 1, 32, 5)] {
            let (mut by_rows, mut by_cols) = ([0.5f32; C], [0.5f32; C]);
            let m = &m[..n];
            q15_axpy_by_rows(&data, r0, C, stride, m, exp, &mut by_rows[..width]);
            let y = &mut by_cols[..width];
            let mut c0 = 0;
            while c0 + 4 <= width {
                q15_axpy_columns::<f32, 4>(&data, r0, C, stride, c0, m, exp, y);
                c0 += 4;
            }
            while c0 < width {
                q15_axpy_columns::<f32, 1>(&data, r0, C, stride, c0, m, exp, y);
                c0 += 1;
            }
            assert_eq!(
                by_rows.map(f32::to_bits),
                by_cols.map(f32::to_bits),
                "r0 {r0} stride {stride} n {n} width {width}"
            );
            assert_ne!(by_rows[width - 1], 0.5);
        }
    }

    /// More rows than one block of coefficients (`ROWS`): the blocks follow one another in row
    /// order, so the sums keep the bits of one row after another (f32 and i8, 70 rows of 11).
    /// The integer path's block kernels over a Q15 tensor: the written-out arithmetic of
    /// `crate::fixed` (coefficients with their row's scale folded in, quantised 32 rows at a
    /// time, integer sums per column, each block's sum converted and added in order), through
    /// every column block and remainder, past a block of rows, strided; and within 2^−13 of
    /// the f64 products relative to the sum of the terms' magnitudes.
    #[test]
    fn q15_kernels_are_the_written_out_integer_arithmetic_and_close_to_f64() {
        const R: usize = 70;
        const C: usize = 11;
        let w: [f64; R * C] = core::array::from_fn(|i| standard_normal(9, 3, i as u64));
        let (mut data, mut scales) = ([0u8; 2 * R * C], [0u8; 4 * R]);
        for r in 0..R {
            let max = (0..C).map(|c| w[r * C + c].abs()).fold(0.0, f64::max);
            let s = (max / 32767.0) as f32;
            scales[4 * r..4 * r + 4].copy_from_slice(&s.to_le_bytes());
            for c in 0..C {
                let q = libm::round(w[r * C + c] / s as f64) as i16;
                data[2 * (r * C + c)..2 * (r * C + c) + 2].copy_from_slice(&q.to_le_bytes());
            }
        }
        let t = Tensor {
            storage: Storage::Q15 {
                data: &data,
                scales: &scales,
            },
            rows: R,
            cols: C,
        };
        let q = |r: usize, c: usize| {
            i16::from_le_bytes([data[2 * (r * C + c)], data[2 * (r * C + c) + 1]])
        };
        let scale = |r: usize| {
            f32::from_le_bytes([
                scales[4 * r],
                scales[4 * r + 1],
                scales[4 * r + 2],
                scales[4 * r + 3],
            ])
        };
        let a: [f32; 40] = core::array::from_fn(|i| (standard_normal(2, 8, i as u64) * 3.0) as f32);
        for (r0, stride, n) in [(0, 1, 40), (3, 1, 7), (1, 2, 33), (5, 1, 32)] {
            let coeffs = &a[..n];
            let mut y = [0.25f32; C];
            t.axpy_rows_strided(r0, stride, coeffs, &mut y);
            // Written out: blocks of 32 rows, each quantised and summed in integers.
            let mut want = [0.25f32; C];
            for (b, block) in coeffs.chunks(crate::fixed::BLOCK).enumerate() {
                let rows: [usize; 32] = core::array::from_fn(|j| r0 + (32 * b + j) * stride);
                let f: [f32; 32] = core::array::from_fn(|j| {
                    if j < block.len() {
                        block[j] * scale(rows[j])
                    } else {
                        0.0
                    }
                });
                let mut m = [0i32; 32];
                let exp = crate::fixed::quantise(&f[..block.len()], &mut m).unwrap();
                for (c, wc) in want.iter_mut().enumerate() {
                    let acc: i64 = (0..block.len())
                        .map(|j| (m[j] * q(rows[j], c) as i32) as i64)
                        .sum();
                    *wc += crate::fixed::block_sum::<f32>(acc, exp);
                }
            }
            assert_eq!(
                y.map(f32::to_bits),
                want.map(f32::to_bits),
                "axpy r0 {r0} stride {stride} n {n}"
            );
            // Close to the f64 sum of the stored weights.
            for (c, &yc) in y.iter().enumerate() {
                let terms = (0..n).map(|j| {
                    coeffs[j] as f64 * q(r0 + j * stride, c) as f64 * scale(r0 + j * stride) as f64
                });
                let (exact, size) = terms.fold((0.25, 0.0), |(s, m), t| (s + t, m + t.abs()));
                assert!(
                    (yc as f64 - exact).abs() <= size * 2f64.powi(-13),
                    "{c}: {yc} {exact}"
                );
            }
        }
        // dot_rows: each row's dot with x (one block of 11), times its scale.
        let x: [f32; C] = core::array::from_fn(|i| (standard_normal(6, 1, i as u64) * 0.7) as f32);
        let mut out = [0.0f32; 9];
        t.dot_rows(4, &x, &mut out);
        let mut m = [0i32; 32];
        let exp = crate::fixed::quantise(&x, &mut m).unwrap();
        for (j, &o) in out.iter().enumerate() {
            let acc: i64 = (0..C).map(|c| (m[c] * q(4 + j, c) as i32) as i64).sum();
            let want = crate::fixed::block_sum::<f32>(acc, exp) * scale(4 + j);
            assert_eq!(o.to_bits(), want.to_bits(), "dot row {j}");
        }
        // A non-finite coefficient makes every output NaN (the filter's checks see it).
        let mut y = [0.0f32; C];
        t.axpy_rows(0, &[1.0, f32::INFINITY], &mut y);
        assert!(y.iter().all(|v| v.is_nan()));
    }

    /// `dot_rows` over a Q15 tensor, whole rows of one block (its fast path, odd and even
    /// lengths) and rows past a block or longer than `x` (the general loop): the written-out
    /// arithmetic of `crate::fixed` — `x` quantised a block at a time, each row's products
    /// summed in integers, the blocks' sums added in order, then the row's scale — bit for bit.
    #[test]
    fn q15_dot_rows_are_the_written_out_integer_arithmetic() {
        const R: usize = 6;
        const C: usize = 45;
        let w: [f64; R * C] = core::array::from_fn(|i| standard_normal(4, 7, i as u64));
        for cols in [10, 11, 32, 45] {
            let (mut data, mut scales) = ([0u8; 2 * R * C], [0u8; 4 * R]);
            for r in 0..R {
                let max = (0..cols).map(|c| w[r * C + c].abs()).fold(0.0, f64::max);
                let s = (max / 32767.0) as f32;
                scales[4 * r..4 * r + 4].copy_from_slice(&s.to_le_bytes());
                for c in 0..cols {
                    let q = libm::round(w[r * C + c] / s as f64) as i16;
                    data[2 * (r * cols + c)..2 * (r * cols + c) + 2]
                        .copy_from_slice(&q.to_le_bytes());
                }
            }
            let t = Tensor {
                storage: Storage::Q15 {
                    data: &data[..2 * R * cols],
                    scales: &scales,
                },
                rows: R,
                cols,
            };
            let q = |r: usize, c: usize| {
                let at = 2 * (r * cols + c);
                i16::from_le_bytes([data[at], data[at + 1]]) as i32
            };
            let scale = |r: usize| f32::from_le_bytes(scales[4 * r..4 * r + 4].try_into().unwrap());
            let x: [f32; C] =
                core::array::from_fn(|i| (standard_normal(6, 2, i as u64) * 0.9) as f32);
            for (r0, len) in [(0, cols), (1, cols), (2, cols - 3)] {
                let x = &x[..len];
                let mut out = [7.0f32; R];
                let out = &mut out[..R - r0];
                t.dot_rows(r0, x, out);
                // x drawn from an iterator, a block at a time: the same bits (the one-block
                // fast path's among them).
                let mut from = [-3.0f32; R];
                let from = &mut from[..R - r0];
                assert!(t.q15_dot_rows_from(r0, x.iter().copied(), from));
                for (a, b) in from.iter().zip(out.iter()) {
                    assert_eq!(a.to_bits(), b.to_bits(), "cols {cols} r0 {r0} x {len}");
                }
                for (j, &o) in out.iter().enumerate() {
                    let mut want = 0.0f32;
                    for (b, xb) in x.chunks(crate::fixed::BLOCK).enumerate() {
                        let mut m = [0i32; 32];
                        let exp = crate::fixed::quantise(xb, &mut m).unwrap();
                        let acc: i64 = (0..xb.len())
                            .map(|c| (m[c] * q(r0 + j, 32 * b + c)) as i64)
                            .sum();
                        want += crate::fixed::block_sum::<f32>(acc, exp);
                    }
                    let want = want * scale(r0 + j);
                    assert_eq!(
                        o.to_bits(),
                        want.to_bits(),
                        "cols {cols} r0 {r0} x {len} row {j}"
                    );
                }
            }
            // Any other storage: not this kernel's, `out` untouched.
            let f = Tensor {
                storage: Storage::F32(&data[..4 * R]),
                rows: R,
                cols: 2,
            };
            let mut out = [7.0f32; R];
            assert!(!f.q15_dot_rows_from(0, x.iter().copied(), &mut out));
            assert_eq!(out, [7.0; R]);
        }
    }

    #[test]
    fn axpy_rows_past_a_block_of_coefficients_keeps_the_row_order() {
        const R: usize = 70;
        const C: usize = 11;
        let w: [f64; R * C] = core::array::from_fn(|i| standard_normal(5, 3, i as u64));
        let mut f32b = [0u8; 4 * R * C];
        let (mut i8b, mut sc8) = ([0u8; R * C], [0u8; 4 * R]);
        for r in 0..R {
            let s8 = (0..C).map(|c| w[r * C + c].abs()).fold(0.0, f64::max) / 127.0;
            sc8[4 * r..4 * r + 4].copy_from_slice(&(s8 as f32).to_le_bytes());
            for c in 0..C {
                let i = r * C + c;
                f32b[4 * i..4 * i + 4].copy_from_slice(&(w[i] as f32).to_le_bytes());
                i8b[i] = libm::round(w[i] / (s8 as f32) as f64) as i8 as u8;
            }
        }
        let a: [f32; 68] = core::array::from_fn(|j| 0.9 - 0.031 * j as f32);
        for storage in [
            Storage::F32(&f32b),
            Storage::I8 {
                data: &i8b,
                scales: &sc8,
            },
        ] {
            let t = Tensor {
                storage,
                rows: R,
                cols: C,
            };
            let (mut y, mut want) = ([0.125f32; C], [0.125f32; C]);
            t.axpy_rows(1, &a, &mut y);
            for (j, &aj) in a.iter().enumerate() {
                reference_axpy(&t, 1 + j, aj, &mut want);
            }
            assert_eq!(y.map(f32::to_bits), want.map(f32::to_bits), "{storage:?}");
        }
    }

    #[test]
    fn validation_names_the_tensor_and_reads_never_panic() {
        let short = [0u8; 5];
        let t = Tensor {
            storage: Storage::F32(&short),
            rows: 2,
            cols: 3,
        };
        assert_eq!(
            t.validate("u_st"),
            Err(Error::Dimension {
                tensor: "u_st",
                expected: 24,
                found: 5
            })
        );
        let mut y = [0.0f32; 3];
        t.axpy_row(5, 1.0, &mut y);
        t.axpy_rows(1, &[1.0; 4], &mut y);
        t.axpy_block(3, 1.0, &mut [0.0f32; 9]);
        t.dot_rows(1, &[1.0; 3], &mut [0.0f32; 4]);
        t.dot_segments(1, &[] as &[f32], |_, _| {
            panic!("no segment of an empty vector")
        });
        let empty = Tensor {
            storage: Storage::F32(&short),
            rows: 2,
            cols: 0,
        };
        empty.axpy_block(0, 1.0, &mut [0.0f32; 3]);
        assert_eq!(t.dot_row(9, 2, &[1.0f32; 4]), 0.0);
        assert_eq!(t.get::<f32>(100), 0.0);
    }
}
