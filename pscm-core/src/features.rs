//! Projected random Fourier features, `φ_X(x) = U_Xᵀ z(x)` (docs/algorithm.md §2).
//!
//! `z(x) = D^{−1/2}·[cos(V_Xᵀs) ; sin(V_Xᵀs)]` with `s` the standardised input
//! `s_i = (x_i − offset_i)·inv_scale_i`; it approximates the Gaussian kernel
//! `exp(−‖s−s'‖²/2σ_X²)` when the frequencies are drawn from `N(0, 1/σ_X²)`. The projection
//! `U_X` (2D×p) keeps the top-p left singular vectors of the training features.
//! `z` is never stored: each frequency's cos/sin is folded into `φ` as soon as it is computed.

use crate::fixed;
use crate::tensor::{Elements, F32s, F64s, I8s, I16s, WIDE, column_blocks, dot_columns};
use crate::{Error, Real, Storage, Tensor};

/// Largest input dimension a feature map takes (the standardised input lives on the stack).
pub const MAX_FEATURE_INPUT: usize = 128;

/// A view of one feature map's parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FeatureMapRef<'a> {
    /// Standardisation offset per input coordinate (`d×1`).
    pub offset: Tensor<'a>,
    /// Standardisation inverse scale per input coordinate (`d×1`).
    pub inv_scale: Tensor<'a>,
    /// Frequencies `V_Xᵀ` (`D×d`): row `j` is `ω_j`, already divided by `σ_X`.
    pub freqs: Tensor<'a>,
    /// Projection `U_X` (`2D×p`: cos rows first, then sin rows). Stored as Q15 (the integer
    /// path) it is `p×2D`, output-major with each frequency's cosine and sine weights side by
    /// side: `P[k, 2j] = U[j, k]`, `P[k, 2j+1] = U[D+j, k]` (BLOB.md "q15").
    pub proj: Tensor<'a>,
}

impl FeatureMapRef<'_> {
    /// Input dimension `d`.
    pub fn input_dim(&self) -> usize {
        self.offset.rows
    }

    /// Number of frequencies `D`.
    pub fn num_freqs(&self) -> usize {
        self.freqs.rows
    }

    /// Output dimension `p`.
    pub fn out_dim(&self) -> usize {
        match self.proj.storage {
            Storage::Q15 { .. } => self.proj.rows,
            _ => self.proj.cols,
        }
    }

    /// Checks every shape against `(d, p)`; `name` says which map failed.
    pub fn validate(&self, name: &'static str, d: usize, p: usize) -> Result<(), Error> {
        if d > MAX_FEATURE_INPUT {
            return Err(Error::Capacity {
                what: name,
                needed: d,
                available: MAX_FEATURE_INPUT,
            });
        }
        let n_freq = self.num_freqs();
        if n_freq == 0 {
            return Err(Error::Dimension {
                tensor: name,
                expected: 1,
                found: 0,
            });
        }
        self.offset.check_shape(name, d, 1)?;
        self.inv_scale.check_shape(name, d, 1)?;
        self.freqs.check_shape(name, n_freq, d)?;
        let rows = n_freq
            .checked_mul(2)
            .ok_or(Error::Overflow { what: name })?;
        match self.proj.storage {
            Storage::Q15 { .. } => self.proj.check_shape(name, p, rows)?,
            _ => self.proj.check_shape(name, rows, p)?,
        }
        // The integer path multiplies the stored integers by the Q15 pair directly: one scale
        // for every row of a Q15 projection.
        if let Storage::Q15 { scales, .. } = self.proj.storage {
            let first = scales.get(..4);
            if scales.chunks_exact(4).any(|b| Some(b) != first) {
                return Err(Error::InvalidParameter { name });
            }
        }
        Ok(())
    }

    /// `out = φ_X(x)` (`out.len() = p`, `x.len() = d`).
    ///
    /// Cost: `2·d + D·d + 2D·p` multiply-adds and `D` cos/sin pairs.
    pub fn apply<S: Real>(&self, x: &[S], out: &mut [S]) {
        // The standardised input on the stack, in an array no longer than it needs (a
        // one-coordinate map clears one element, not MAX_FEATURE_INPUT).
        match self.input_dim() {
            0..=1 => self.apply_sized::<S, 1>(x, out),
            2..=16 => self.apply_sized::<S, 16>(x, out),
            _ => self.apply_sized::<S, MAX_FEATURE_INPUT>(x, out),
        }
    }

    /// [`FeatureMapRef::apply`] with the standardised input in an `N`-element array.
    #[inline(always)]
    fn apply_sized<S: Real, const N: usize>(&self, x: &[S], out: &mut [S]) {
        let d = self.input_dim().min(N);
        let mut s = [S::ZERO; N];
        for (i, (si, &xi)) in s.iter_mut().zip(x).take(d).enumerate() {
            *si = (xi - self.offset.get(i)) * self.inv_scale.get(i);
        }
        self.apply_standardised(&s[..d], out);
    }

    /// [`FeatureMapRef::apply`] of the standardised input `s`.
    #[inline(never)]
    fn apply_standardised<S: Real>(&self, s: &[S], out: &mut [S]) {
        out.iter_mut().for_each(|v| *v = S::ZERO);
        let n_freq = self.num_freqs();
        let r = S::ONE / S::from_f64(n_freq as f64).sqrt();
        // The storage pairs blobs and the trainer make run a loop monomorphic in both (the
        // features are most of a step's time); any other takes the generic row kernels.
        let (d, p) = (self.freqs.cols, self.out_dim());
        let (f, u) = (self.freqs.storage, self.proj.storage);
        match (f, u) {
            (Storage::F64(f), Storage::F64(u)) => {
                apply_kinds(s, F64s(f), F64s(u), n_freq, d, p, r, out)
            }
            (Storage::F32(f), Storage::F32(u)) if WIDE => {
                apply_f32_blocks(s, F32s(f), F32s(u), n_freq, d, p, r, out)
            }
            (Storage::F32(f), Storage::F32(u)) => {
                apply_kinds(s, F32s(f), F32s(u), n_freq, d, p, r, out)
            }
            (Storage::F32(f), Storage::I16 { data, scales }) => {
                apply_kinds(s, F32s(f), I16s { data, scales }, n_freq, d, p, r, out)
            }
            (Storage::F32(f), Storage::I8 { data, scales }) => {
                apply_kinds(s, F32s(f), I8s { data, scales }, n_freq, d, p, r, out)
            }
            (_, Storage::Q15 { data, scales }) => self.apply_q15(s, r, data, scales, out),
            _ => self.accumulate(s, r, out),
        }
    }

    /// `out = r·scale·Σ_j (cos(ω_jᵀs)·U[j, :] + sin(ω_jᵀs)·U[D+j, :])` for a Q15 projection,
    /// the integer path ([`crate::fixed`]). Its rows share one scale (checked at load), so the
    /// pair `(cos u_j, sin u_j)` in Q15 (from the integer phase of [`FeatureMapRef::pairs_q15`])
    /// multiplies the stored integers directly, and it is stored output-major with each
    /// frequency's two weights side by side (`P[k, 2j] = U[j, k]`, `P[k, 2j+1] = U[D+j, k]`,
    /// BLOB.md "q15"): an output's sum over a block of 16 frequencies reads the frequency's
    /// two weights and its pair side by side, two 16×16 products (one dual multiply-add,
    /// `smlad`, on cores with the DSP extension) summed in 32 bits and shifted right by 4, the
    /// block's 16 such sums in an `i32` held in a register and converted once; the blocks'
    /// sums are added on the scale of the shifted products and brought to `2^(4 − 15)`, then
    /// `r·scale`, once an output at the end (`out` starts at zero; a power of two is exact, so
    /// these are the bits of each block's sum scaled before it is added). The order of a
    /// block's products does not matter: integer sums are exact.
    /// A one-coordinate input's phases need one coordinate in turns (`Turns<1>`); any other,
    /// a block of them.
    fn apply_q15<S: Real>(&self, s: &[S], r: S, data: &[u8], scales: &[u8], out: &mut [S]) {
        if s.len() == 1 {
            self.apply_q15_turns::<S, 1>(s, r, data, scales, out)
        } else {
            self.apply_q15_turns::<S, { fixed::BLOCK }>(s, r, data, scales, out)
        }
    }

    /// [`FeatureMapRef::apply_q15`] with the input in turns held in a `Turns<N>`.
    #[inline(never)]
    fn apply_q15_turns<S: Real, const N: usize>(
        &self,
        s: &[S],
        r: S,
        data: &[u8],
        scales: &[u8],
        out: &mut [S],
    ) {
        const FREQS: usize = fixed::BLOCK / 2;
        const PAIR_SHIFT: u32 = 4;
        S::note_integer_call();
        let (n_freq, p) = (self.num_freqs(), self.out_dim());
        let scale = match scales.get(..4) {
            Some(b) => S::from_f32(f32::from_le_bytes([b[0], b[1], b[2], b[3]])),
            None => S::ZERO,
        };
        // The block's pairs as 16-bit integers side by side, as the weights are.
        let mut pairs = [0i16; fixed::BLOCK];
        let turns = fixed::Turns::<N>::of(s);
        // An output's stored row: D pairs of i16 weights, 4 bytes a frequency.
        let row_bytes = n_freq.saturating_mul(4).max(1);
        let width = p.min(out.len());
        let mut j0 = 0;
        while j0 < n_freq {
            let n = FREQS.min(n_freq - j0);
            if !self.pairs_q15(turns.as_ref(), s, j0, &mut pairs[..2 * n]) {
                fixed::poison(out);
            } else {
                let pairs = &pairs[..2 * n];
                S::note_integer_pair_products(2 * n * width);
                let (from, to) = (4 * j0, 4 * (j0 + n));
                for (o, row) in out[..width].iter_mut().zip(data.chunks_exact(row_bytes)) {
                    let Some(block) = row.get(from..to) else {
                        break;
                    };
                    // Σ_j (cos_j·U[j, k] + sin_j·U[D+j, k]) >> 4: each product at most
                    // (2^15 − 1)^2, so the pair within an i32 and the 16 pairs of a block too
                    // (16·2·(2^15 − 1)^2/2^4 < 2^31). Two adjacent 16-bit reads of each side
                    // (arrays of the chunk, not byte reads): the M4's dual multiply `smlad`.
                    let mut acc = 0i32;
                    for (w, x) in block.chunks_exact(4).zip(pairs.chunks_exact(2)) {
                        let wc = i16::from_le_bytes(w[..2].try_into().unwrap_or([0; 2])) as i32;
                        let ws = i16::from_le_bytes(w[2..].try_into().unwrap_or([0; 2])) as i32;
                        acc += (wc * x[0] as i32 + ws * x[1] as i32) >> PAIR_SHIFT;
                    }
                    *o += S::from_i32(acc);
                }
            }
            j0 += n;
        }
        let unit = S::from_mantissa(1, PAIR_SHIFT as i32 - fixed::MANTISSA_BITS);
        let factor = r * scale;
        out.iter_mut().take(p).for_each(|o| *o = *o * unit * factor);
    }

    /// The Q15 pairs `(cos u_j, sin u_j)`, `u_j = ω_jᵀs`, of the frequencies `j0..j0 + n`
    /// into `m` (`2n` long; each within ±32767, the table's range and `32767·sin`'s); false if
    /// one is not finite. Frequencies stored as `f32` or Q15
    /// rows take the integer phase `θ_j = ω_jᵀs/2π` of [`fixed::Turns`] and
    /// [`fixed::sin_cos_of_turn`] (no float operation per frequency); any other storage, or
    /// an input of more than [`fixed::BLOCK`] coordinates, `u_j` in float and
    /// [`fixed::sin_cos_q15`].
    fn pairs_q15<S: Real, const N: usize>(
        &self,
        turns: Option<&fixed::Turns<N>>,
        s: &[S],
        j0: usize,
        m: &mut [i16],
    ) -> bool {
        let d = self.freqs.cols;
        let mut finite = true;
        let put = |pair: &mut [i16], phase: Option<u32>| match phase {
            Some(phase) => {
                S::note_integer_products(d);
                S::note_integer_sin_cos();
                let (sin, cos) = fixed::sin_cos_of_turn(phase);
                (pair[0], pair[1]) = (cos as i16, sin as i16);
                true
            }
            None => false,
        };
        match (turns, self.freqs.storage) {
            (Some(t), Storage::F32(bytes)) if d == 1 => {
                let omegas = bytes.get(j0 * 4..).unwrap_or(&[]).chunks_exact(4);
                for (pair, w) in m.chunks_exact_mut(2).zip(omegas) {
                    let omega = f32::from_le_bytes(w.try_into().unwrap_or([0; 4]));
                    finite &= put(pair, t.phase_of_f32(omega));
                }
            }
            (Some(t), Storage::F32(bytes)) if d > 0 => {
                let rows = bytes.get(j0 * d * 4..).unwrap_or(&[]).chunks_exact(4 * d);
                for (pair, row) in m.chunks_exact_mut(2).zip(rows) {
                    finite &= put(pair, t.phase_of_f32_row(row));
                }
            }
            (Some(t), Storage::Q15 { data, scales }) if d > 0 => {
                let rows = data.get(j0 * d * 2..).unwrap_or(&[]).chunks_exact(2 * d);
                let row_scales = scales.get(j0 * 4..).unwrap_or(&[]).chunks_exact(4);
                for ((pair, row), b) in m.chunks_exact_mut(2).zip(rows).zip(row_scales) {
                    let scale = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    finite &= put(pair, t.phase_of_q15_row(row, scale));
                }
            }
            _ => {
                // u_j = ω_jᵀ s for the block's frequencies, then each pair in Q15.
                let mut u = [S::ZERO; fixed::BLOCK / 2];
                let n = m.len() / 2;
                self.freqs.dot_rows(j0, s, &mut u[..n]);
                for (pair, &uj) in m.chunks_exact_mut(2).zip(&u[..n]) {
                    match fixed::sin_cos_q15(uj) {
                        Some((sin, cos)) => (pair[0], pair[1]) = (cos as i16, sin as i16),
                        None => finite = false,
                    }
                }
            }
        }
        finite
    }

    /// `out += Σ_j r·(cos(ω_jᵀs)·U[j, :] + sin(ω_jᵀs)·U[D+j, :])` through the row kernels
    /// of any storage.
    fn accumulate<S: Real>(&self, s: &[S], r: S, out: &mut [S]) {
        let n_freq = self.num_freqs();
        for j in 0..n_freq {
            // u_j = ω_jᵀ s;  φ += D^{−1/2}·(cos(u_j)·U[j, :] + sin(u_j)·U[D+j, :])
            let u = self.freqs.dot_row(j, 0, s);
            let (sin, cos) = u.sin_cos();
            self.proj.axpy_row(j, cos * r, out);
            self.proj.axpy_row(n_freq + j, sin * r, out);
        }
    }
}

/// [`FeatureMapRef::apply`]'s loop over frequencies, monomorphic in the storage kinds of the
/// frequencies `F` (`D×d`) and the projection `U` (`2D×p`): the very operations of the
/// generic row kernels, in the same order, so the same bits (tested), with each row's
/// storage matched at compile time instead of in every row kernel call. Out of line, one
/// function a pair of kinds, as [`apply_f32_blocks`] is.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn apply_kinds<S: Real, F: Elements, U: Elements>(
    s: &[S],
    freqs: F,
    proj: U,
    n_freq: usize,
    d: usize,
    p: usize,
    r: S,
    out: &mut [S],
) {
    let rows = freqs
        .rows::<S>(0, d, n_freq)
        .zip(proj.rows::<S>(0, p, n_freq))
        .zip(proj.rows::<S>(n_freq, p, n_freq));
    for (((_, omega), (cos_scale, cos_row)), (sin_scale, sin_row)) in rows {
        // u_j = ω_jᵀ s (frequencies stored in a float kind: no row scale)
        let mut u = S::ZERO;
        for (&sc, w) in s.iter().zip(omega) {
            u += sc * w;
        }
        let (sin, cos) = u.sin_cos();
        // φ += D^{−1/2}·(cos(u_j)·U[j, :] + sin(u_j)·U[D+j, :]), element by element (a row
        // scale, if any, folded into each coefficient as the row kernel folds it).
        let (a, b) = (cos * r, sin * r);
        let fa = cos_scale.map_or(a, |scale| a * scale);
        let fb = sin_scale.map_or(b, |scale| b * scale);
        for (o, (wc, ws)) in out.iter_mut().zip(cos_row.zip(sin_row)) {
            *o += fa * wc;
            *o += fb * ws;
        }
    }
}

/// Frequencies whose pairs [`apply_f32_blocks`] computes before the projection's columns
/// take them (two stack arrays of this many coefficients).
const FREQ_BLOCK: usize = 16;

/// [`apply_kinds`] for f32 frequencies and an f32 projection on a core with a float unit
/// ([`crate::tensor::WIDE`]; the blobs' f32 weights on the M4F and M7), with the same bits.
///
/// A block of [`FREQ_BLOCK`] frequencies at a time: their coefficients
/// `a_j = D^{−1/2}·cos(ω_jᵀs)` and `b_j = D^{−1/2}·sin(ω_jᵀs)`, then the projection a block
/// of columns at a time ([`pair_columns`]: tens, then an eight or a five, then 4, 2, 1 — a
/// state of p = 5, 10 or 20 in whole blocks — with the block's sums in registers). Each `φ_k` still takes `+= a_j·U[j, k]`
/// then `+= b_j·U[D+j, k]` for `j` in order: the very sums of [`apply_kinds`], with each
/// `φ_k` read and written once a block instead of once a frequency (tested).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn apply_f32_blocks<S: Real>(
    s: &[S],
    freqs: F32s<'_>,
    proj: F32s<'_>,
    n_freq: usize,
    d: usize,
    p: usize,
    r: S,
    out: &mut [S],
) {
    let width = p.min(out.len());
    let (mut a, mut b) = ([S::ZERO; FREQ_BLOCK], [S::ZERO; FREQ_BLOCK]);
    let mut j0 = 0;
    while j0 < n_freq {
        let n = FREQ_BLOCK.min(n_freq - j0);
        // u_j = ω_jᵀ s for the block's frequencies, into `a`: the dot kernel's blocks of
        // inputs held in registers across the rows, each sum in input order from zero (the
        // bits of the frequency loop's).
        let u = &mut a[..n];
        u.fill(S::ZERO);
        column_blocks!(d.min(s.len()), true, c0, N => dot_columns::<S, _, N>(freqs, j0, d, c0, s, u));
        for (aj, bj) in a[..n].iter_mut().zip(b[..n].iter_mut()) {
            let (sin, cos) = aj.sin_cos();
            (*aj, *bj) = (cos * r, sin * r);
        }
        let (a, b) = (&a[..n], &b[..n]);
        // Blocks of ten, then one of eight or five, then 4, 2, 1: p = 5, 10, 20 in whole
        // blocks (each block a pass over the rows, which costs its row steps).
        let mut c0 = 0;
        while c0 + 10 <= width {
            pair_columns::<S, 10>(proj, j0, n_freq, p, c0, a, b, out);
            c0 += 10;
        }
        if c0 + 8 <= width {
            pair_columns::<S, 8>(proj, j0, n_freq, p, c0, a, b, out);
            c0 += 8;
        } else if c0 + 5 <= width {
            pair_columns::<S, 5>(proj, j0, n_freq, p, c0, a, b, out);
            c0 += 5;
        }
        column_blocks!(width - c0, true, k0, N => pair_columns::<S, N>(proj, j0, n_freq, p, c0 + k0, a, b, out));
        j0 += n;
    }
}

/// `φ[c0 + i] += a_j·U[j0 + j, c0 + i]`, then `+= b_j·U[D + j0 + j, c0 + i]`, for each `j`
/// of the block in order and `i < N`: the `N` sums held in registers across the block's
/// frequencies. `out` is at least `c0 + N` long. Out of line: each block's loop is compiled
/// on its own, whatever the others around it.
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn pair_columns<S: Real, const N: usize>(
    proj: F32s<'_>,
    j0: usize,
    n_freq: usize,
    p: usize,
    c0: usize,
    a: &[S],
    b: &[S],
    out: &mut [S],
) {
    let Some(block) = out.get_mut(c0..c0 + N) else {
        return;
    };
    let mut acc: [S; N] = core::array::from_fn(|i| block[i]);
    let cos_rows = proj.row_columns::<S, N>(j0, p, a.len(), c0);
    let sin_rows = proj.row_columns::<S, N>(n_freq + j0, p, b.len(), c0);
    for ((&aj, &bj), (wc, ws)) in a.iter().zip(b).zip(cos_rows.zip(sin_rows)) {
        for ((t, &c), &s) in acc.iter_mut().zip(wc.iter()).zip(ws.iter()) {
            *t += aj * c;
            *t += bj * s;
        }
    }
    block.copy_from_slice(&acc);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::standard_normal;

    const D_IN: usize = 3;
    const N_FREQ: usize = 57;
    const P: usize = 7;

    fn draw<const N: usize>(stream: u64) -> [f64; N] {
        core::array::from_fn(|i| standard_normal(3, stream, i as u64))
    }

    /// A map of `N_FREQ` f32 frequencies over `D_IN` inputs with the projection `proj`.
    fn test_map<'a>(
        offset: &'a [f64; D_IN],
        inv_scale: &'a [f64; D_IN],
        freq_bytes: &'a [u8],
        proj: Storage<'a>,
    ) -> FeatureMapRef<'a> {
        FeatureMapRef {
            offset: Tensor::vector(offset),
            inv_scale: Tensor::vector(inv_scale),
            freqs: Tensor {
                storage: Storage::F32(freq_bytes),
                rows: N_FREQ,
                cols: D_IN,
            },
            proj: Tensor {
                storage: proj,
                rows: 2 * N_FREQ,
                cols: P,
            },
        }
    }

    /// The monomorphic loop of each storage pair a blob holds (f32 frequencies; f32, i16 or
    /// i8 projection) has the bits of the generic row kernels, in f32.
    #[test]
    fn the_blob_kinds_loop_has_the_bits_of_the_row_kernels() {
        let (offset, inv_scale) = (draw::<D_IN>(1), draw::<D_IN>(2));
        let freqs = draw::<{ N_FREQ * D_IN }>(3);
        let proj = draw::<{ 2 * N_FREQ * P }>(4);
        let mut freq_bytes = [0u8; 4 * N_FREQ * D_IN];
        for (b, &w) in freq_bytes.chunks_exact_mut(4).zip(&freqs) {
            b.copy_from_slice(&(w as f32).to_le_bytes());
        }
        let mut proj_f32 = [0u8; 4 * 2 * N_FREQ * P];
        let mut proj_i16 = [0u8; 2 * 2 * N_FREQ * P];
        let mut proj_i8 = [0u8; 2 * N_FREQ * P];
        let (mut sc16, mut sc8) = ([0u8; 4 * 2 * N_FREQ], [0u8; 4 * 2 * N_FREQ]);
        for r in 0..2 * N_FREQ {
            let max = (0..P).map(|c| proj[r * P + c].abs()).fold(0.0, f64::max);
            let (s16, s8) = ((max / 32767.0) as f32, (max / 127.0) as f32);
            sc16[4 * r..4 * r + 4].copy_from_slice(&s16.to_le_bytes());
            sc8[4 * r..4 * r + 4].copy_from_slice(&s8.to_le_bytes());
            for c in 0..P {
                let i = r * P + c;
                proj_f32[4 * i..4 * i + 4].copy_from_slice(&(proj[i] as f32).to_le_bytes());
                let q = libm::round(proj[i] / s16 as f64) as i16;
                proj_i16[2 * i..2 * i + 2].copy_from_slice(&q.to_le_bytes());
                proj_i8[i] = libm::round(proj[i] / s8 as f64) as i8 as u8;
            }
        }
        let projections = [
            Storage::F32(&proj_f32),
            Storage::I16 {
                data: &proj_i16,
                scales: &sc16,
            },
            Storage::I8 {
                data: &proj_i8,
                scales: &sc8,
            },
        ];
        for storage in projections {
            let map = test_map(&offset, &inv_scale, &freq_bytes, storage);
            for k in 0..100u64 {
                let x: [f32; D_IN] =
                    core::array::from_fn(|i| (3.0 * standard_normal(5, k, i as u64)) as f32);
                let s: [f32; D_IN] =
                    core::array::from_fn(|i| (x[i] - offset[i] as f32) * inv_scale[i] as f32);
                let (mut fast, mut rows) = ([0.0f32; P], [0.0f32; P]);
                map.apply(&x, &mut fast);
                map.accumulate(&s, 1.0 / libm::sqrtf(N_FREQ as f32), &mut rows);
                assert_eq!(
                    fast.map(f32::to_bits),
                    rows.map(f32::to_bits),
                    "{storage:?}"
                );
            }
        }
    }

    /// The f32 maps' block loop has the bits of the frequency-by-frequency one for widths
    /// that take every block (10, 8, 4, 2, 1) and a frequency count with a partial block.
    #[test]
    fn the_f32_block_loop_has_the_bits_of_the_frequency_loop() {
        const D: usize = 37;
        let freqs = draw::<{ D * D_IN }>(3);
        let freq_bytes: [u8; 4 * D * D_IN] =
            core::array::from_fn(|i| (freqs[i / 4] as f32).to_le_bytes()[i % 4]);
        for p in [1usize, 3, 5, 7, 8, 10, 16, 20, 25, 33] {
            let proj: [f64; 2 * D * 33] = draw::<{ 2 * D * 33 }>(4);
            let mut bytes = [0u8; 4 * 2 * D * 33];
            for (b, &w) in bytes.chunks_exact_mut(4).zip(&proj[..2 * D * p]) {
                b.copy_from_slice(&(w as f32).to_le_bytes());
            }
            let bytes = &bytes[..4 * 2 * D * p];
            for k in 0..20u64 {
                let s: [f32; D_IN] =
                    core::array::from_fn(|i| (2.0 * standard_normal(5, k, i as u64)) as f32);
                let r = 1.0 / libm::sqrtf(D as f32);
                let (mut blocks, mut freq) = ([0.0f32; 33], [0.0f32; 33]);
                apply_f32_blocks(
                    &s,
                    F32s(&freq_bytes),
                    F32s(bytes),
                    D,
                    D_IN,
                    p,
                    r,
                    &mut blocks[..p],
                );
                apply_kinds(
                    &s,
                    F32s(&freq_bytes),
                    F32s(bytes),
                    D,
                    D_IN,
                    p,
                    r,
                    &mut freq[..p],
                );
                assert_eq!(blocks.map(f32::to_bits), freq.map(f32::to_bits), "p = {p}");
            }
        }
    }

    /// A Q15 projection (one scale for every row: the integer path) gives the features of the
    /// same integers read as i16 within 2^−12 of their size; a Q15 projection whose rows'
    /// scales differ is refused at load.
    #[test]
    fn the_integer_features_are_close_to_the_float_ones_and_need_one_scale() {
        let (offset, inv_scale) = (draw::<D_IN>(1), draw::<D_IN>(2));
        let freqs = draw::<{ N_FREQ * D_IN }>(3);
        let proj = draw::<{ 2 * N_FREQ * P }>(4);
        let freq_bytes: [u8; 4 * N_FREQ * D_IN] =
            core::array::from_fn(|i| (freqs[i / 4] as f32).to_le_bytes()[i % 4]);
        let max = proj.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let s16 = (max / 32767.0) as f32;
        let mut data = [0u8; 2 * 2 * N_FREQ * P];
        for (i, &w) in proj.iter().enumerate() {
            let q = libm::round(w / s16 as f64) as i16;
            data[2 * i..2 * i + 2].copy_from_slice(&q.to_le_bytes());
        }
        let mut scales = [0u8; 4 * 2 * N_FREQ];
        for r in 0..2 * N_FREQ {
            scales[4 * r..4 * r + 4].copy_from_slice(&s16.to_le_bytes());
        }
        // The integer path's layout of the same integers: output-major, each frequency's
        // cosine and sine weights side by side, one scale per output row.
        let mut interleaved = [0u8; 2 * 2 * N_FREQ * P];
        for k in 0..P {
            for j in 0..N_FREQ {
                for (half, row) in [j, N_FREQ + j].into_iter().enumerate() {
                    let at = 2 * (k * 2 * N_FREQ + 2 * j + half);
                    interleaved[at..at + 2].copy_from_slice(&data[2 * (row * P + k)..][..2]);
                }
            }
        }
        let map = |storage| test_map(&offset, &inv_scale, &freq_bytes, storage);
        let integer_map = |scales| FeatureMapRef {
            proj: Tensor {
                storage: Storage::Q15 {
                    data: &interleaved,
                    scales,
                },
                rows: P,
                cols: 2 * N_FREQ,
            },
            ..map(Storage::F32(&[]))
        };
        let integer = integer_map(&scales[..4 * P]);
        let float = map(Storage::I16 {
            data: &data,
            scales: &scales,
        });
        assert_eq!(integer.out_dim(), P);
        // The 2D×p shape of the other storages is a dimension error for Q15.
        assert!(
            map(Storage::Q15 {
                data: &data,
                scales: &scales,
            })
            .validate("test", D_IN, P)
            .is_err()
        );
        integer.validate("test", D_IN, P).unwrap();
        for k in 0..100u64 {
            let x: [f32; D_IN] =
                core::array::from_fn(|i| (3.0 * standard_normal(5, k, i as u64)) as f32);
            let (mut got, mut want) = ([0.0f32; P], [0.0f32; P]);
            integer.apply(&x, &mut got);
            float.apply(&x, &mut want);
            let size = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-3);
            for (g, w) in got.iter().zip(&want) {
                assert!((g - w).abs() <= size * 2f32.powi(-12), "{g} {w}");
            }
        }
        let mut uneven_scales = scales;
        uneven_scales[4..8].copy_from_slice(&(2.0 * s16).to_le_bytes());
        let uneven = integer_map(&uneven_scales[..4 * P]);
        assert_eq!(
            uneven.validate("test", D_IN, P),
            Err(Error::InvalidParameter { name: "test" })
        );
    }

    /// The f64 maps' loop is a speed-up only: the same bits as the row kernels, in f64 and f32.
    #[test]
    fn the_f64_loop_has_the_bits_of_the_row_kernels() {
        let (offset, inv_scale) = (draw::<D_IN>(1), draw::<D_IN>(2));
        let freqs = draw::<{ N_FREQ * D_IN }>(3);
        let proj = draw::<{ 2 * N_FREQ * P }>(4);
        let map = FeatureMapRef {
            offset: Tensor::vector(&offset),
            inv_scale: Tensor::vector(&inv_scale),
            freqs: Tensor::f64(&freqs, N_FREQ, D_IN),
            proj: Tensor::f64(&proj, 2 * N_FREQ, P),
        };
        for k in 0..200u64 {
            let x: [f64; D_IN] = core::array::from_fn(|i| 3.0 * standard_normal(5, k, i as u64));
            let s: [f64; D_IN] = core::array::from_fn(|i| (x[i] - offset[i]) * inv_scale[i]);
            let (mut fast, mut rows) = ([0.0f64; P], [0.0f64; P]);
            map.apply(&x, &mut fast);
            map.accumulate(&s, 1.0 / libm::sqrt(N_FREQ as f64), &mut rows);
            assert_eq!(fast.map(f64::to_bits), rows.map(f64::to_bits), "x = {x:?}");
            let x32 = x.map(|v| v as f32);
            let s32: [f32; D_IN] =
                core::array::from_fn(|i| (x32[i] - offset[i] as f32) * inv_scale[i] as f32);
            let (mut fast, mut rows) = ([0.0f32; P], [0.0f32; P]);
            map.apply(&x32, &mut fast);
            map.accumulate(&s32, 1.0 / libm::sqrtf(N_FREQ as f32), &mut rows);
            assert_eq!(fast.map(f32::to_bits), rows.map(f32::to_bits), "x = {x:?}");
        }
    }
}
