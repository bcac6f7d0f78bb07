//! The integer path's arithmetic (blob weight type `q15`, [`crate::blob::WeightType::Q15`]):
//! the sums of products over a Q15 weight tensor run in integers.
//!
//! A Q15 tensor stores what an `i16` one stores — `W[r, c] = q[r, c]·scale_r`, `|q| ≤ 32767` —
//! and the block kernels over it ([`crate::tensor::Tensor::axpy_rows`], `dot_rows`, the feature
//! maps' projection) compute `Σ_j f_j·q[j, c]` without a float multiply or add per term:
//!
//! 1. a block of at most [`BLOCK`] float operands `f_j` (coefficients with their row's scale
//!    folded in, or the elements of `x`) is quantised to mantissas with one shared power of
//!    two ([`quantise`]): `e = exponent(max_j |f_j|)` (`|f_j| < 2^e`), `m_j = round(f_j·2^(15−e))`,
//!    `|m_j| ≤ 32767`, so `f_j ≈ m_j·2^(e−15)` to half a unit of the block's largest;
//! 2. `acc = Σ_j m_j·q[j, c]` in `i64`, each product exact in 32 bits (`|m_j·q| < 2^30`);
//! 3. the block's sum is `(acc >> 5)·2^(e − 15 + 5)` ([`block_sum`]): at most 32 products
//!    (`|acc| < 2^35`) shifted into 30 bits, converted once to the float type and scaled by a
//!    power of two — one conversion per output and block, not one multiply-add per term.
//!
//! Every step is integer arithmetic or an exactly specified float operation (libm's `frexp`,
//! `scalbn`, `round`; a conversion from `i32`), so host and device compute the same bits; the
//! float paths' f32 rounding of every product and sum is gone, and what replaces it is the
//! mantissa's 15 bits against the block's largest operand. On a core without a float unit
//! (the Cortex-M0) a float multiply-add is two library calls of ~100 instructions each; here a
//! term is a 16-bit load, a 32-bit multiply and a 64-bit add.

use crate::Real;

/// Operands a block takes: `32·(2^15 − 1)² < 2^35`, so [`BLOCK_SHIFT`] bits bring a block's
/// sum into 30 bits.
pub const BLOCK: usize = 32;

/// The right shift of a block's `i64` sum before its conversion: `log2(BLOCK)`.
pub const BLOCK_SHIFT: u32 = 5;

/// Bits of a mantissa below its sign: `|m| < 2^15`.
pub const MANTISSA_BITS: i32 = 15;

/// The largest mantissa, `2^15 − 1` (a rounding to `2^15` is clamped to it).
pub const MANTISSA_MAX: i32 = (1 << MANTISSA_BITS) - 1;

/// Quantises `f` (at most [`BLOCK`] values) into `m[..f.len()]`: `f_j ≈ m_j·2^exp`, the
/// returned `exp = exponent(max_j |f_j|) − 15`, `m_j = round(f_j·2^−exp)` clamped to
/// ±[`MANTISSA_MAX`]. An all-zero block is all-zero mantissas with `exp = 0`. `None` when a
/// value is not finite (the caller makes its outputs NaN, so the filter's finiteness checks
/// see it).
/// The mantissas may be `i32` or, side by side as 16-bit weights are, `i16` ([`Mantissa`]).
#[inline]
pub fn quantise<S: Real, M: Mantissa>(f: &[S], m: &mut [M]) -> Option<i32> {
    // exponent(max |f_j|) = max exponent(f_j): the exponent grows with the magnitude.
    let key = S::max_block_key(f);
    if key == i32::MAX {
        return None;
    }
    if key == i32::MIN {
        m.iter_mut().take(f.len()).for_each(|mj| *mj = M::of(0));
        return Some(0);
    }
    let shift = MANTISSA_BITS - key;
    for (mj, &x) in m.iter_mut().zip(f) {
        *mj = M::of(x.to_mantissa(shift).clamp(-MANTISSA_MAX, MANTISSA_MAX));
    }
    Some(-shift)
}

/// An integer a [`quantise`]d mantissa (within ±[`MANTISSA_MAX`]) is stored in.
pub trait Mantissa: Copy {
    /// `v`, which is within ±[`MANTISSA_MAX`].
    fn of(v: i32) -> Self;
}

impl Mantissa for i32 {
    #[inline(always)]
    fn of(v: i32) -> Self {
        v
    }
}

impl Mantissa for i16 {
    #[inline(always)]
    fn of(v: i32) -> Self {
        v as i16
    }
}

/// A block's sum `acc·2^exp` as a float: `(acc >> 5)·2^(exp + 5)` (the shift floors; `acc`
/// is at most [`BLOCK`] products of two mantissas, `|acc| < 2^35`).
#[inline]
pub fn block_sum<S: Real>(acc: i64, exp: i32) -> S {
    S::from_mantissa((acc >> BLOCK_SHIFT) as i32, exp + BLOCK_SHIFT as i32)
}

/// `Σ_k x_k·w_k` in integers (each product exact in 32 bits, the sum in 64).
#[inline(always)]
fn dot(x: &[i32], w: &[i16]) -> i64 {
    x.iter().zip(w).map(|(&x, &w)| (x * w as i32) as i64).sum()
}

/// Mantissas a quantised matrix of the filter keeps on the stack ([`Quantised`]): `p_ξa·p_fa`,
/// `p_ξo·p_fa` and `p_o²` up to 512 (every model with p ≤ 22); a larger one takes the float
/// products.
pub const MATRIX_CAP: usize = 512;

/// Stack bytes the integer path takes beyond the float path's during a step: one quantised
/// operand ([`Quantised`], its mantissas and exponents) and its callers' blocks — measured
/// +1,568 B on the nRF51 at p = 10 and +1,328 B on the stm32f405 at p = 20, rounded up.
pub const EXTRA_STACK: usize = 2048;

/// A matrix of floats as 16-bit mantissas with one exponent per row or per column, at most
/// [`MATRIX_CAP`] elements and [`BLOCK`] rows or columns: the integer path's operand of a
/// product of two activations (`C_ξ·B`, `A·C`, `C_ooᵀC_oo`), quantised once and used by every
/// row of the other factor.
pub struct Quantised {
    m: [i16; MATRIX_CAP],
    exps: [i32; BLOCK],
    rows: usize,
    cols: usize,
}

impl Quantised {
    /// An empty matrix, to be filled in place ([`Quantised::fill_by_rows`],
    /// [`Quantised::fill_by_columns`]): the value is a kilobyte, so it is never moved.
    #[allow(clippy::new_without_default)]
    pub const fn new() -> Self {
        Quantised {
            m: [0; MATRIX_CAP],
            exps: [0; BLOCK],
            rows: 0,
            cols: 0,
        }
    }

    /// `x` (`rows×cols`, row-major) quantised row by row ([`quantise`] on each row); false
    /// (and an empty matrix) if it is too large (more than [`MATRIX_CAP`] elements, or more
    /// than [`BLOCK`] rows or columns), shorter than its shape or not finite.
    pub fn fill_by_rows<S: Real>(&mut self, x: &[S], rows: usize, cols: usize) -> bool {
        let Some(x) = self.shape(x, rows, cols) else {
            return false;
        };
        let mut m = [0i32; BLOCK];
        for (r, row) in x.chunks_exact(cols.max(1)).enumerate() {
            let Some(e) = quantise(row, &mut m) else {
                self.rows = 0;
                return false;
            };
            self.exps[r] = e;
            for (t, &v) in self.m[r * cols..(r + 1) * cols].iter_mut().zip(&m) {
                *t = v as i16;
            }
        }
        true
    }

    /// `x` (`rows×cols`, row-major) quantised column by column (each column one block), and
    /// kept column-major (a column's mantissas contiguous, for the column sums of
    /// [`Quantised::combine_rows`] and [`Quantised::gram_lower`]); false as for
    /// [`Quantised::fill_by_rows`].
    pub fn fill_by_columns<S: Real>(&mut self, x: &[S], rows: usize, cols: usize) -> bool {
        let Some(x) = self.shape(x, rows, cols) else {
            return false;
        };
        let mut column = [S::ZERO; BLOCK];
        let mut m = [0i32; BLOCK];
        for c in 0..cols {
            for (t, row) in column.iter_mut().zip(x.chunks_exact(cols)) {
                *t = row[c];
            }
            let Some(e) = quantise(&column[..rows], &mut m) else {
                self.rows = 0;
                return false;
            };
            self.exps[c] = e;
            for (t, &v) in self.m[c * rows..(c + 1) * rows].iter_mut().zip(&m) {
                *t = v as i16;
            }
        }
        true
    }

    /// Sets the shape if it fits, and returns the `rows×cols` elements of `x`.
    fn shape<'x, S>(&mut self, x: &'x [S], rows: usize, cols: usize) -> Option<&'x [S]> {
        let n = rows.checked_mul(cols)?;
        let fits = n <= MATRIX_CAP && rows <= BLOCK && cols <= BLOCK;
        let x = x.get(..n).filter(|_| fits);
        (self.rows, self.cols) = if x.is_some() { (rows, cols) } else { (0, 0) };
        x
    }

    /// `out[j] = a·X[j, :]` for every row `j` of a row-quantised `X` whose rows are as long as
    /// `a`: `a` one block, each dot summed in integers (`X` `rows×len(a)`, `out` `rows` long).
    /// Non-finite `a` makes every output NaN.
    pub fn dots_with_rows<S: Real>(&self, a: &[S], out: &mut [S]) {
        S::note_integer_call();
        let mut ma = [0i32; BLOCK];
        let n = self.cols.min(a.len());
        let Some(ea) = quantise(&a[..n], &mut ma) else {
            out.iter_mut().for_each(|o| *o = S::ZERO);
            return poison(out);
        };
        let rows = self.m[..self.rows * self.cols].chunks_exact(self.cols.max(1));
        for ((o, row), &e) in out.iter_mut().zip(rows).zip(&self.exps) {
            S::note_integer_products(n);
            *o = block_sum(dot(&ma[..n], row), ea + e);
        }
    }

    /// `out[c] = Σ_r a[r]·X[r, c]` for a column-quantised `X` (`len(a) = rows`): `a` one
    /// block, each column's sum in integers. Non-finite `a` makes every output NaN.
    pub fn combine_rows<S: Real>(&self, a: &[S], out: &mut [S]) {
        S::note_integer_call();
        let mut ma = [0i32; BLOCK];
        let n = self.rows.min(a.len());
        let Some(ea) = quantise(&a[..n], &mut ma) else {
            out.iter_mut().for_each(|o| *o = S::ZERO);
            return poison(out);
        };
        let columns = self.m[..self.rows * self.cols].chunks_exact(self.rows.max(1));
        for ((o, &e), column) in out.iter_mut().zip(&self.exps).zip(columns) {
            S::note_integer_products(n);
            *o = block_sum(dot(&ma[..n], column), ea + e);
        }
    }

    /// The lower triangle of `XᵀX` for a column-quantised `X` (`g[i·n + j]`, `j ≤ i`, `n` the
    /// columns; the rest of `g` is left): each sum over the rows in integers.
    pub fn gram_lower<S: Real>(&self, g: &mut [S]) {
        S::note_integer_call();
        let (rows, n) = (self.rows, self.cols);
        let column = |c: usize| &self.m[c * rows..(c + 1) * rows];
        let mut ci = [0i32; BLOCK];
        for i in 0..n {
            ci.iter_mut()
                .zip(column(i))
                .for_each(|(t, &v)| *t = v as i32);
            let gi = g.get_mut(i * n..).unwrap_or(&mut []);
            for (j, gij) in gi.iter_mut().take(i + 1).enumerate() {
                S::note_integer_products(rows);
                *gij = block_sum(dot(&ci[..rows], column(j)), self.exps[i] + self.exps[j]);
            }
        }
    }
}

/// NaN, added to every output of a block whose operands were not finite.
#[inline]
pub(crate) fn poison<S: Real>(y: &mut [S]) {
    let nan = S::from_f64(f64::NAN);
    y.iter_mut().for_each(|v| *v += nan);
}

/// Bits of a phase: a turn is `2^24` ([`sin_cos_q15`]).
pub const PHASE_BITS: u32 = 24;

/// Entries of [`SIN_Q15`], a whole turn: `2^10`.
const TABLE_BITS: u32 = 10;

/// `round(32767·sin(2πi/1024))`, i = 0..1024 (test `the_table_is_the_rounded_sine`).
#[rustfmt::skip]
const SIN_Q15: [i16; 1 << TABLE_BITS] = [
    0, 201, 402, 603, 804, 1005, 1206, 1407, 1608, 1809, 2009, 2210, 2410, 2611, 2811, 3012,
    3212, 3412, 3612, 3811, 4011, 4210, 4410, 4609, 4808, 5007, 5205, 5404, 5602, 5800, 5998, 6195,
    6393, 6590, 6786, 6983, 7179, 7375, 7571, 7767, 7962, 8157, 8351, 8545, 8739, 8933, 9126, 9319,
    9512, 9704, 9896, 10087, 10278, 10469, 10659, 10849, 11039, 11228, 11417, 11605, 11793, 11980, 12167, 12353,
    12539, 12725, 12910, 13094, 13279, 13462, 13645, 13828, 14010, 14191, 14372, 14553, 14732, 14912, 15090, 15269,
    15446, 15623, 15800, 15976, 16151, 16325, 16499, 16673, 16846, 17018, 17189, 17360, 17530, 17700, 17869, 18037,
    18204, 18371, 18537, 18703, 18868, 19032, 19195, 19357, 19519, 19680, 19841, 20000, 20159, 20317, 20475, 20631,
    20787, 20942, 21096, 21250, 21403, 21554, 21705, 21856, 22005, 22154, 22301, 22448, 22594, 22739, 22884, 23027,
    23170, 23311, 23452, 23592, 23731, 23870, 24007, 24143, 24279, 24413, 24547, 24680, 24811, 24942, 25072, 25201,
    25329, 25456, 25582, 25708, 25832, 25955, 26077, 26198, 26319, 26438, 26556, 26674, 26790, 26905, 27019, 27133,
    27245, 27356, 27466, 27575, 27683, 27790, 27896, 28001, 28105, 28208, 28310, 28411, 28510, 28609, 28706, 28803,
    28898, 28992, 29085, 29177, 29268, 29358, 29447, 29534, 29621, 29706, 29791, 29874, 29956, 30037, 30117, 30195,
    30273, 30349, 30424, 30498, 30571, 30643, 30714, 30783, 30852, 30919, 30985, 31050, 31113, 31176, 31237, 31297,
    31356, 31414, 31470, 31526, 31580, 31633, 31685, 31736, 31785, 31833, 31880, 31926, 31971, 32014, 32057, 32098,
    32137, 32176, 32213, 32250, 32285, 32318, 32351, 32382, 32412, 32441, 32469, 32495, 32521, 32545, 32567, 32589,
    32609, 32628, 32646, 32663, 32678, 32692, 32705, 32717, 32728, 32737, 32745, 32752, 32757, 32761, 32765, 32766,
    32767, 32766, 32765, 32761, 32757, 32752, 32745, 32737, 32728, 32717, 32705, 32692, 32678, 32663, 32646, 32628,
    32609, 32589, 32567, 32545, 32521, 32495, 32469, 32441, 32412, 32382, 32351, 32318, 32285, 32250, 32213, 32176,
    32137, 32098, 32057, 32014, 31971, 31926, 31880, 31833, 31785, 31736, 31685, 31633, 31580, 31526, 31470, 31414,
    31356, 31297, 31237, 31176, 31113, 31050, 30985, 30919, 30852, 30783, 30714, 30643, 30571, 30498, 30424, 30349,
    30273, 30195, 30117, 30037, 29956, 29874, 29791, 29706, 29621, 29534, 29447, 29358, 29268, 29177, 29085, 28992,
    28898, 28803, 28706, 28609, 28510, 28411, 28310, 28208, 28105, 28001, 27896, 27790, 27683, 27575, 27466, 27356,
    27245, 27133, 27019, 26905, 26790, 26674, 26556, 26438, 26319, 26198, 26077, 25955, 25832, 25708, 25582, 25456,
    25329, 25201, 25072, 24942, 24811, 24680, 24547, 24413, 24279, 24143, 24007, 23870, 23731, 23592, 23452, 23311,
    23170, 23027, 22884, 22739, 22594, 22448, 22301, 22154, 22005, 21856, 21705, 21554, 21403, 21250, 21096, 20942,
    20787, 20631, 20475, 20317, 20159, 20000, 19841, 19680, 19519, 19357, 19195, 19032, 18868, 18703, 18537, 18371,
    18204, 18037, 17869, 17700, 17530, 17360, 17189, 17018, 16846, 16673, 16499, 16325, 16151, 15976, 15800, 15623,
    15446, 15269, 15090, 14912, 14732, 14553, 14372, 14191, 14010, 13828, 13645, 13462, 13279, 13094, 12910, 12725,
    12539, 12353, 12167, 11980, 11793, 11605, 11417, 11228, 11039, 10849, 10659, 10469, 10278, 10087, 9896, 9704,
    9512, 9319, 9126, 8933, 8739, 8545, 8351, 8157, 7962, 7767, 7571, 7375, 7179, 6983, 6786, 6590,
    6393, 6195, 5998, 5800, 5602, 5404, 5205, 5007, 4808, 4609, 4410, 4210, 4011, 3811, 3612, 3412,
    3212, 3012, 2811, 2611, 2410, 2210, 2009, 1809, 1608, 1407, 1206, 1005, 804, 603, 402, 201,
    0, -201, -402, -603, -804, -1005, -1206, -1407, -1608, -1809, -2009, -2210, -2410, -2611, -2811, -3012,
    -3212, -3412, -3612, -3811, -4011, -4210, -4410, -4609, -4808, -5007, -5205, -5404, -5602, -5800, -5998, -6195,
    -6393, -6590, -6786, -6983, -7179, -7375, -7571, -7767, -7962, -8157, -8351, -8545, -8739, -8933, -9126, -9319,
    -9512, -9704, -9896, -10087, -10278, -10469, -10659, -10849, -11039, -11228, -11417, -11605, -11793, -11980, -12167, -12353,
    -12539, -12725, -12910, -13094, -13279, -13462, -13645, -13828, -14010, -14191, -14372, -14553, -14732, -14912, -15090, -15269,
    -15446, -15623, -15800, -15976, -16151, -16325, -16499, -16673, -16846, -17018, -17189, -17360, -17530, -17700, -17869, -18037,
    -18204, -18371, -18537, -18703, -18868, -19032, -19195, -19357, -19519, -19680, -19841, -20000, -20159, -20317, -20475, -20631,
    -20787, -20942, -21096, -21250, -21403, -21554, -21705, -21856, -22005, -22154, -22301, -22448, -22594, -22739, -22884, -23027,
    -23170, -23311, -23452, -23592, -23731, -23870, -24007, -24143, -24279, -24413, -24547, -24680, -24811, -24942, -25072, -25201,
    -25329, -25456, -25582, -25708, -25832, -25955, -26077, -26198, -26319, -26438, -26556, -26674, -26790, -26905, -27019, -27133,
    -27245, -27356, -27466, -27575, -27683, -27790, -27896, -28001, -28105, -28208, -28310, -28411, -28510, -28609, -28706, -28803,
    -28898, -28992, -29085, -29177, -29268, -29358, -29447, -29534, -29621, -29706, -29791, -29874, -29956, -30037, -30117, -30195,
    -30273, -30349, -30424, -30498, -30571, -30643, -30714, -30783, -30852, -30919, -30985, -31050, -31113, -31176, -31237, -31297,
    -31356, -31414, -31470, -31526, -31580, -31633, -31685, -31736, -31785, -31833, -31880, -31926, -31971, -32014, -32057, -32098,
    -32137, -32176, -32213, -32250, -32285, -32318, -32351, -32382, -32412, -32441, -32469, -32495, -32521, -32545, -32567, -32589,
    -32609, -32628, -32646, -32663, -32678, -32692, -32705, -32717, -32728, -32737, -32745, -32752, -32757, -32761, -32765, -32766,
    -32767, -32766, -32765, -32761, -32757, -32752, -32745, -32737, -32728, -32717, -32705, -32692, -32678, -32663, -32646, -32628,
    -32609, -32589, -32567, -32545, -32521, -32495, -32469, -32441, -32412, -32382, -32351, -32318, -32285, -32250, -32213, -32176,
    -32137, -32098, -32057, -32014, -31971, -31926, -31880, -31833, -31785, -31736, -31685, -31633, -31580, -31526, -31470, -31414,
    -31356, -31297, -31237, -31176, -31113, -31050, -30985, -30919, -30852, -30783, -30714, -30643, -30571, -30498, -30424, -30349,
    -30273, -30195, -30117, -30037, -29956, -29874, -29791, -29706, -29621, -29534, -29447, -29358, -29268, -29177, -29085, -28992,
    -28898, -28803, -28706, -28609, -28510, -28411, -28310, -28208, -28105, -28001, -27896, -27790, -27683, -27575, -27466, -27356,
    -27245, -27133, -27019, -26905, -26790, -26674, -26556, -26438, -26319, -26198, -26077, -25955, -25832, -25708, -25582, -25456,
    -25329, -25201, -25072, -24942, -24811, -24680, -24547, -24413, -24279, -24143, -24007, -23870, -23731, -23592, -23452, -23311,
    -23170, -23027, -22884, -22739, -22594, -22448, -22301, -22154, -22005, -21856, -21705, -21554, -21403, -21250, -21096, -20942,
    -20787, -20631, -20475, -20317, -20159, -20000, -19841, -19680, -19519, -19357, -19195, -19032, -18868, -18703, -18537, -18371,
    -18204, -18037, -17869, -17700, -17530, -17360, -17189, -17018, -16846, -16673, -16499, -16325, -16151, -15976, -15800, -15623,
    -15446, -15269, -15090, -14912, -14732, -14553, -14372, -14191, -14010, -13828, -13645, -13462, -13279, -13094, -12910, -12725,
    -12539, -12353, -12167, -11980, -11793, -11605, -11417, -11228, -11039, -10849, -10659, -10469, -10278, -10087, -9896, -9704,
    -9512, -9319, -9126, -8933, -8739, -8545, -8351, -8157, -7962, -7767, -7571, -7375, -7179, -6983, -6786, -6590,
    -6393, -6195, -5998, -5800, -5602, -5404, -5205, -5007, -4808, -4609, -4410, -4210, -4011, -3811, -3612, -3412,
    -3212, -3012, -2811, -2611, -2410, -2210, -2009, -1809, -1608, -1407, -1206, -1005, -804, -603, -402, -201,
];

/// Largest |u| [`sin_cos_q15`] reduces in integers: `u·2^24/2π` stays below `2^31`.
pub const SIN_COS_Q15_REDUCED_MAX: f32 = 512.0;

/// `(sin u, cos u)` as Q15 integers (`32767·sin u` to within 1.1 units), for the integer
/// path's feature maps: `u` to 21 fractional bits, the phase `⌊u·2^24/2π⌋` from it in integers
/// modulo a turn (`2^24`), then the
/// table `SIN_Q15` at its top 10 bits, interpolated linearly over the other 14 and rounded
/// (the line's error at most `(2π/1024)²/8·32767 = 0.15` units, the table's and the
/// interpolation's roundings half a unit each). `|u| > 512` takes the float pair, times 32767,
/// rounded; a non-finite `u` is `None`.
#[inline]
pub fn sin_cos_q15<S: Real>(u: S) -> Option<(i32, i32)> {
    if !u.is_finite() {
        return None;
    }
    if u.abs() > S::from_f32(SIN_COS_Q15_REDUCED_MAX) {
        let (s, c) = u.sin_cos();
        let unit = S::from_f64(32767.0);
        return Some(((s * unit).to_mantissa(0), (c * unit).to_mantissa(0)));
    }
    // u in units of 2^−21 (|u| ≤ 2^9: within 2^30), then the phase in units of 2^−24 turns,
    // u·2^24/2π = U·(4/π), in integers: C = round(2^30·4/π), U·C < 2^61.
    const C: i64 = 1_367_130_551;
    S::note_integer_sin_cos();
    let fixed_u = u.to_mantissa(21) as i64;
    let phase = ((fixed_u * C) >> 30) as u32;
    Some((
        sine_at(phase),
        sine_at(phase.wrapping_add(1 << (PHASE_BITS - 2))),
    ))
}

/// [`SIN_Q15`] with each entry's step to the next beside it, one word an entry: `y_i` in the
/// low 16 bits, `y_{i+1} − y_i` (the last entry's to the first) in the high 16, so that an
/// interpolated sine reads one word, not two entries. Built at compile time from the table
/// (flash: 4 KB; `SIN_Q15` itself is a constant and takes none).
static SIN_STEP_Q15: [u32; 1 << TABLE_BITS] = {
    let n = 1 << TABLE_BITS;
    let mut t = [0u32; 1 << TABLE_BITS];
    let mut i = 0;
    while i < n {
        let y0 = SIN_Q15[i] as i32;
        let y1 = SIN_Q15[(i + 1) % n] as i32;
        t[i] = (y0 as u16 as u32) | (((y1 - y0) as u16 as u32) << 16);
        i += 1;
    }
    t
};

/// `32767·sin(2π·phase/2^24)` from [`SIN_Q15`] at the phase's top 10 bits, interpolated
/// linearly over the other 14 and rounded (bits above the 24th are whole turns, ignored):
/// one word of [`SIN_STEP_Q15`], the entry and its step.
#[inline(always)]
fn sine_at(phase: u32) -> i32 {
    let phase = phase & ((1 << PHASE_BITS) - 1);
    let frac_bits = PHASE_BITS - TABLE_BITS;
    let i = (phase >> frac_bits) as usize;
    let frac = (phase & ((1 << frac_bits) - 1)) as i32;
    let entry = SIN_STEP_Q15[i & ((1 << TABLE_BITS) - 1)];
    let (y0, step) = (entry as i16 as i32, (entry as i32) >> 16);
    // y0 + (y1 − y0)·frac/2^14, rounded (|y1 − y0| ≤ 202, so the product fits 22 bits)
    y0 + ((step * frac + (1 << (frac_bits - 1))) >> frac_bits)
}

/// `(sin 2πθ, cos 2πθ)` as Q15 integers for a phase `θ = turn/2^32` (a fraction of a turn,
/// wrapping): [`sin_cos_q15`]'s table at the phase's top 24 bits, within 1.1 units of
/// `32767·sin` (test `the_pair_of_a_phase_is_within_a_unit_of_the_sine`). No float operation:
/// the pair of the integer phases [`Turns`] computes.
#[inline]
pub fn sin_cos_of_turn(turn: u32) -> (i32, i32) {
    let phase = turn >> (32 - PHASE_BITS);
    (
        sine_at(phase),
        sine_at(phase.wrapping_add(1 << (PHASE_BITS - 2))),
    )
}

/// `round(2^32/2π)`: a radian on the scale of `2^−32` turns (30 bits).
const TURN_PER_RADIAN: i64 = 683_565_276;

/// `⌊x·2^e·2^32⌋` modulo `2^32`: the value `x·2^e` turns as a phase on the scale of `2^−32`
/// turns. Whole turns drop out of the two's complement wrap, so a left shift needs only the
/// low 32 bits of `x`, and a shift of 32 or more is a whole number of turns (0).
#[inline(always)]
fn turn_of(x: i64, e: i32) -> u32 {
    let k = e.saturating_add(32);
    if k >= 32 {
        0
    } else if k >= 0 {
        (x as u32) << k
    } else {
        (x >> k.unsigned_abs().min(63)) as u32
    }
}

/// A standardised input in turns, `t = s/2π`, for the integer phases of the integer path's
/// feature maps: `θ_j = ω_jᵀt` modulo a turn with no float operation per frequency — on a
/// core without a float unit a float multiply-add is two library calls; here the phase is
/// one 64-bit product per coordinate and a shift, exact but for the last bit of each `t_i`.
///
/// Each `t_i = m_i·2^{e_i}` (`|m_i| < 2^30`: `s_i`'s split ([`Real::split`]) normalised to
/// 30 bits, times `round(2^32/2π)`, the top 30 bits kept), and the same values as one block
/// of 15-bit mantissas `q_i·2^{q_exp}` for frequencies stored as Q15 rows. `N` coordinates
/// at most (at most [`BLOCK`]): a one-coordinate map's `Turns<1>` is three words to set, not
/// three blocks.
pub struct Turns<const N: usize = BLOCK> {
    m: [i32; N],
    e: [i32; N],
    q: [i32; N],
    q_exp: i32,
    len: usize,
}

impl<const N: usize> Turns<N> {
    /// `s` in turns; `None` when it has more than `N` (or [`BLOCK`]) coordinates or one that
    /// is not finite (the caller then takes the float phase, which makes the outputs NaN for
    /// the latter).
    pub fn of<S: Real>(s: &[S]) -> Option<Self> {
        if s.len() > N || s.len() > BLOCK {
            return None;
        }
        let mut t = Turns {
            m: [0; N],
            e: [0; N],
            q: [0; N],
            q_exp: 0,
            len: s.len(),
        };
        // t_i = s_i/2π = m_s·2^{e_s}·C·2^−32 = ⌊m_s·C/2^30⌋·2^{e_s − 2}, m_s normalised to
        // 30 bits (exact: a left shift) so that the product keeps 30 of them.
        let mut top = i32::MIN;
        for ((m, e), &x) in t.m.iter_mut().zip(t.e.iter_mut()).zip(s) {
            let (ms, es) = x.split()?;
            if ms == 0 {
                continue;
            }
            let up = ms.unsigned_abs().leading_zeros() as i32 - 2;
            let (ms, es) = if up > 0 {
                (ms << up, es - up)
            } else {
                (ms, es)
            };
            *m = ((ms as i64 * TURN_PER_RADIAN) >> 30) as i32;
            *e = es - 2;
            let bits = 32 - m.unsigned_abs().leading_zeros() as i32;
            top = top.max(*e + bits);
        }
        // One block of 15-bit mantissas: |t_i| < 2^top, q_i = round(t_i·2^{15−top}).
        if top != i32::MIN {
            t.q_exp = top - MANTISSA_BITS;
            for ((q, &m), &e) in t.q.iter_mut().zip(&t.m).zip(&t.e).take(t.len) {
                let shift = (t.q_exp - e).clamp(1, 62) as u32;
                let rounded = (m as i64 + (1i64 << (shift - 1))) >> shift;
                *q = (rounded as i32).clamp(-MANTISSA_MAX, MANTISSA_MAX);
            }
        }
        Some(t)
    }

    /// `θ = ω·t` for a frequency row stored as little-endian `f32` (`row` its `4·d` bytes):
    /// each `ω_i` split exactly from its bits, `m_{ω,i}·m_i` exact in 64 bits, the terms
    /// summed modulo a turn. `None` for a frequency that is not finite.
    #[inline]
    pub fn phase_of_f32_row(&self, row: &[u8]) -> Option<u32> {
        let mut turn = 0u32;
        let terms = self.m.iter().zip(&self.e).take(self.len);
        for (w, (&m, &e)) in row.chunks_exact(4).zip(terms) {
            // The chunk as an array: one word read (four byte reads and their shifts when the
            // compiler takes the bytes apart for the fields).
            let (mw, ew) = f32::from_le_bytes(w.try_into().unwrap_or([0; 4])).split()?;
            turn = turn.wrapping_add(turn_of(mw as i64 * m as i64, ew + e));
        }
        Some(turn)
    }

    /// `θ = ω·t_0` for a frequency of a one-coordinate input: [`Turns::phase_of_f32_row`] of
    /// a one-element row (the same bits) without the row's loop, which is most of a
    /// one-coordinate map's per-frequency work. `None` for a frequency that is not finite.
    ///
    /// A normal `ω` whose product lands within 62 bits of the phase's scale (every frequency
    /// of a model in practice) takes the significand from the bits and one right shift, the
    /// case [`turn_of`] reaches through its branches; any other `ω`, the general split.
    #[inline]
    pub fn phase_of_f32(&self, omega: f32) -> Option<u32> {
        let (m0, e0) = (self.m.first().copied()?, self.e.first().copied()?);
        let bits = omega.to_bits();
        let biased = ((bits >> 23) & 0xff) as i32;
        // turn_of(mw·m0, ew + e0), ew = biased − 150: a right shift by −(ew + e0 + 32).
        let right = 118i32.saturating_sub(biased).saturating_sub(e0);
        if biased != 0 && biased != 0xff && (0..=62).contains(&right) {
            let mw = ((bits & 0x7f_ffff) | 0x80_0000) as i32;
            let mw = if bits >> 31 == 1 { -mw } else { mw };
            return Some(((mw as i64 * m0 as i64) >> right) as u32);
        }
        let (mw, ew) = omega.split()?;
        Some(turn_of(mw as i64 * m0 as i64, ew + e0))
    }

    /// `θ = scale·Σ_i w_i·t_i` for a frequency row stored as Q15 integers `w_i` (`row` its
    /// `2·d` bytes) with its row's scale: the dot with the 15-bit block in integers
    /// (`< 32·2^30`), times the scale's 24-bit significand (`< 2^59`), one shift. `None` for
    /// a scale that is not finite.
    #[inline]
    pub fn phase_of_q15_row(&self, row: &[u8], scale: f32) -> Option<u32> {
        let (ms, es) = scale.split()?;
        let mut acc = 0i64;
        for (w, &q) in row.chunks_exact(2).zip(&self.q[..self.len]) {
            acc += (q * i16::from_le_bytes([w[0], w[1]]) as i32) as i64;
        }
        Some(turn_of(acc * ms as i64, es + self.q_exp))
    }

    /// Coordinates held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// No coordinates.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::standard_normal;

    /// A block's mantissas reproduce every value to half a unit of `2^exp`, use the full
    /// 15 bits for the largest, and the sum of a block is the exact integer sum, shifted.
    #[test]
    fn quantised_blocks_are_within_half_a_unit_and_sums_are_exact() {
        for k in 0..2_000u64 {
            let n = 1 + (k % BLOCK as u64) as usize;
            let scale = [1e-30, 1e-6, 1.0, 3e4, 1e30][(k % 5) as usize];
            let f: [f32; BLOCK] =
                core::array::from_fn(|i| (standard_normal(3, k, i as u64) * scale) as f32);
            let f = &f[..n];
            let mut m = [0i32; BLOCK];
            let exp = quantise(f, &mut m).unwrap();
            let unit = libm::scalbn(1.0, exp);
            let max = f.iter().fold(0.0f32, |a, x| a.max(x.abs()));
            for (&x, &mj) in f.iter().zip(&m) {
                assert!(mj.abs() <= MANTISSA_MAX);
                let err = (x as f64 - mj as f64 * unit).abs();
                assert!(err <= 0.5 * unit * (1.0 + 1e-12), "{x:e} {mj} {unit:e}");
            }
            let top = m[..n].iter().map(|x| x.abs()).max().unwrap();
            assert!(
                top >= 1 << 14,
                "the largest uses the top bit: {top} of {max:e}"
            );
        }
        // Zeros, and a value that is not finite.
        let mut m = [7i32; 4];
        assert_eq!(quantise(&[0.0f32; 4], &mut m), Some(0));
        assert_eq!(m, [0; 4]);
        assert_eq!(quantise(&[1.0f32, f32::NAN], &mut m), None);
        assert_eq!(quantise(&[1.0f64, f64::INFINITY], &mut m), None);
        // The sum: (acc >> 5)·2^(exp + 5), exactly when acc's low bits are zero.
        assert_eq!(block_sum::<f32>(3 << 5, -3), 12.0);
        assert_eq!(block_sum::<f64>(-(5 << 5), 2), -640.0);
        assert_eq!(block_sum::<f32>(31, 0), 0.0);
        assert_eq!(block_sum::<f32>(-1, 0), -32.0);
        let most = BLOCK as i64 * (MANTISSA_MAX as i64).pow(2);
        assert_eq!(block_sum::<f64>(most, 0), ((most >> 5) << 5) as f64);
    }

    /// f32's key of the largest magnitude, found on the bits, is the largest of the keys:
    /// across signs, zeros, subnormals, normals, infinities and NaN; and `i16` mantissas are
    /// the `i32` ones.
    #[test]
    fn the_largest_key_on_the_bits_is_the_keys_maximum() {
        let specials = [
            0.0f32,
            -0.0,
            1e-45,
            -3e-41,
            1.2e-38,
            -1.0,
            3.5,
            -f32::MAX,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        for k in 0..5_000u64 {
            let n = (k % 9) as usize;
            let xs: [f32; 8] = core::array::from_fn(|i| {
                let pick = standard_normal(31, k, i as u64);
                if pick > 1.0 {
                    specials[(k as usize + i) % specials.len()]
                } else {
                    (pick * [1e-40, 1e-3, 1.0, 1e30][(k % 4) as usize]) as f32
                }
            });
            let xs = &xs[..n.min(8)];
            let want = xs.iter().map(|x| x.block_key()).max().unwrap_or(i32::MIN);
            assert_eq!(f32::max_block_key(xs), want, "{xs:?}");
            let (mut a, mut b) = ([0i32; 8], [0i16; 8]);
            assert_eq!(quantise(xs, &mut a), quantise(xs, &mut b));
            assert!(a.iter().zip(&b).all(|(&a, &b)| a == b as i32));
        }
    }

    /// The table is `round(32767·sin(2πi/1024))` by libm.
    #[test]
    fn the_table_is_the_rounded_sine() {
        for (i, &v) in SIN_Q15.iter().enumerate() {
            let x = 32767.0 * libm::sin(2.0 * core::f64::consts::PI * i as f64 / 1024.0);
            assert_eq!(v as f64, libm::round(x), "entry {i}");
            // The packed table: the entry and its step to the next (the last to the first).
            let next = SIN_Q15[(i + 1) % 1024];
            let e = SIN_STEP_Q15[i];
            assert_eq!(
                (e as i16, (e as i32) >> 16),
                (v, next as i32 - v as i32),
                "{i}"
            );
        }
    }

    /// The Q15 pair is within 1.1 units of `32767·(sin u, cos u)` (the table's and the
    /// interpolation's roundings, the line's 0.15) over every |u| it reduces itself, within a
    /// unit beyond, and refuses what is not finite.
    #[test]
    fn the_q15_pair_is_within_a_unit_of_the_sine() {
        let mut worst = 0.0f64;
        for k in 0..200_000u64 {
            let scale = [0.01, 1.0, 10.0, 100.0, 170.0][(k % 5) as usize];
            let u = (standard_normal(21, 0, k) * scale) as f32;
            let (s, c) = sin_cos_q15(u).unwrap();
            let (s64, c64) = libm::sincos(u as f64);
            worst = worst
                .max((s as f64 - 32767.0 * s64).abs())
                .max((c as f64 - 32767.0 * c64).abs());
        }
        assert!(worst <= 1.1, "worst {worst} units");
        for u in [600.0f32, -1e4, 3e7] {
            let (s, c) = sin_cos_q15(u).unwrap();
            let (s64, c64) = libm::sincos(u as f64);
            assert!((s as f64 - 32767.0 * s64).abs() <= 1.0, "{u}");
            assert!((c as f64 - 32767.0 * c64).abs() <= 1.0, "{u}");
        }
        assert_eq!(sin_cos_q15(0.0f32), Some((0, 32767)));
        assert_eq!(sin_cos_q15(f32::NAN), None);
        assert_eq!(sin_cos_q15(f64::INFINITY), None);
    }

    /// The pair of a phase is within 1.1 units of `32767·(sin, cos)` of `2π·phase/2^32`.
    #[test]
    fn the_pair_of_a_phase_is_within_a_unit_of_the_sine() {
        let mut worst = 0.0f64;
        for k in 0..200_000u64 {
            let turn = (standard_normal(22, 0, k).abs() * 1e9) as u64 as u32;
            let (s, c) = sin_cos_of_turn(turn);
            let (s64, c64) =
                libm::sincos(2.0 * core::f64::consts::PI * turn as f64 / 2f64.powi(32));
            worst = worst
                .max((s as f64 - 32767.0 * s64).abs())
                .max((c as f64 - 32767.0 * c64).abs());
        }
        assert!(worst <= 1.1, "worst {worst} units");
        assert_eq!(sin_cos_of_turn(0), (0, 32767));
        assert_eq!(sin_cos_of_turn(1 << 30), (32767, 0));
    }

    /// The integer phases are `ω·s/2π` modulo a turn to within `2^−28` of `Σ|ω_i s_i|/2π`
    /// for f32 rows (any magnitude: whole turns drop out exactly), and to within the 15-bit block's
    /// rounding for Q15 rows; a non-finite input or frequency is refused.
    #[test]
    fn integer_phases_are_the_reduced_products() {
        // The distance between a phase and the exact ω·s/2π, in turns, modulo a turn (f64 of
        // the f32 values: exact products of 24-bit significands).
        let distance = |turn: u32, exact: f64| {
            let d = turn as f64 / 2f64.powi(32) - exact.rem_euclid(1.0);
            d - libm::round(d)
        };
        let tau = 2.0 * core::f64::consts::PI;
        for k in 0..20_000u64 {
            let d = 1 + (k % 7) as usize;
            let size = [1e-3, 1.0, 30.0, 1e4][(k % 4) as usize];
            let s: [f32; 7] =
                core::array::from_fn(|i| (standard_normal(23, k, i as u64) * size) as f32);
            let w: [f32; 7] =
                core::array::from_fn(|i| (standard_normal(24, k, i as u64) * 3.0) as f32);
            let t = Turns::<BLOCK>::of(&s[..d]).unwrap();
            let row: [u8; 28] = core::array::from_fn(|b| w[b / 4].to_le_bytes()[b % 4]);
            let exact: f64 = (0..d).map(|i| w[i] as f64 * s[i] as f64).sum::<f64>() / tau;
            let got = t.phase_of_f32_row(&row[..4 * d]).unwrap();
            if d == 1 {
                // The one-coordinate phase is the one-element row's, to the bit, in a
                // `Turns<1>` as in a block's.
                assert_eq!(t.phase_of_f32(w[0]), Some(got));
                let t1 = Turns::<1>::of(&s[..1]).unwrap();
                assert_eq!(t1.phase_of_f32(w[0]), Some(got));
            }
            // t_i to 2^−28 relative (30 bits, floored; the constant's rounding), each term
            // floored to 2^−32 turns.
            let size: f64 = (0..d)
                .map(|i| (w[i] as f64 * s[i] as f64).abs())
                .sum::<f64>()
                / tau;
            let bound = size * 2f64.powi(-28) + d as f64 * 2f64.powi(-32);
            assert!(distance(got, exact).abs() <= bound, "{k}: {got} {exact}");
            // Q15 rows: w_i = q_i·scale, the block of t to 15 bits.
            let scale = 3.0f32 / 32767.0 * 4.0;
            let q: [i16; 7] = core::array::from_fn(|i| (w[i] / scale).round() as i16);
            let row: [u8; 14] = core::array::from_fn(|b| q[b / 2].to_le_bytes()[b % 2]);
            let exact: f64 = (0..d)
                .map(|i| q[i] as f64 * scale as f64 * s[i] as f64)
                .sum::<f64>()
                / tau;
            let got = t.phase_of_q15_row(&row[..2 * d], scale).unwrap();
            let top = s[..d].iter().fold(0.0f64, |a, &x| a.max(x.abs() as f64)) / tau;
            let terms: f64 = (0..d).map(|i| (q[i] as f64 * scale as f64).abs()).sum();
            let bound = terms * top * 2f64.powi(-14) + 2f64.powi(-30);
            assert!(distance(got, exact).abs() <= bound, "{k}: {got} {exact}");
        }
        // Frequencies on either side of the one-coordinate phase's single shift (zeros,
        // subnormals, products below a phase unit or past whole turns): the row's bits.
        for s0 in [1e-30f32, -2e-3, 1.0, -7.5, 3e4, 1e30] {
            let t = Turns::<1>::of(&[s0]).unwrap();
            for w0 in [
                0.0f32, -0.0, 1e-45, -3e-41, 1e-38, 2e-20, -1.0, 0.75, 4e9, -3e38,
            ] {
                let row = w0.to_le_bytes();
                assert_eq!(
                    t.phase_of_f32(w0),
                    t.phase_of_f32_row(&row),
                    "ω {w0:e}, s {s0:e}"
                );
            }
            assert_eq!(t.phase_of_f32(f32::NAN), None);
        }
        assert!(Turns::<1>::of(&[1.0f32, 2.0]).is_none());
        assert!(Turns::<BLOCK>::of(&[1.0f32, f32::NAN]).is_none());
        assert!(Turns::<BLOCK>::of(&[0.5f32; BLOCK + 1]).is_none());
        let t = Turns::<BLOCK>::of(&[0.0f32, 2.0]).unwrap();
        assert_eq!(t.phase_of_f32_row(&[0u8; 8]), Some(0));
        let inf = f32::INFINITY.to_le_bytes();
        assert_eq!(
            t.phase_of_f32_row(&[0, 0, 0, 0, inf[0], inf[1], inf[2], inf[3]]),
            None
        );
        assert_eq!(t.phase_of_q15_row(&[1, 0, 1, 0], f32::NAN), None);
        // A quarter turn: ω·s = π/2.
        let t = Turns::<BLOCK>::of(&[core::f32::consts::FRAC_PI_2]).unwrap();
        let (sin, cos) = sin_cos_of_turn(t.phase_of_f32_row(&1.0f32.to_le_bytes()).unwrap());
        assert_eq!((sin, cos), (32767, 0));
    }

    /// `split` is exact for f32 (every kind of value) and agrees with f64 on f32's values.
    #[test]
    fn split_is_the_exact_significand_and_exponent() {
        for x in [
            1.0f32,
            -1.5,
            3e-41,
            -f32::MAX,
            f32::MIN_POSITIVE,
            0.1,
            12345.678,
        ] {
            let (m, e) = x.split().unwrap();
            assert!(m.unsigned_abs() < 1 << 24);
            assert_eq!(m as f64 * 2f64.powi(e), x as f64, "{x}");
            let (m64, e64) = (x as f64).split().unwrap();
            assert_eq!(m64 as f64 * 2f64.powi(e64), x as f64, "{x} in f64");
        }
        assert_eq!(0.0f32.split(), Some((0, -149)));
        assert_eq!((-0.0f64).split(), Some((0, 0)));
        assert_eq!(f32::NAN.split(), None);
        assert_eq!(f64::NEG_INFINITY.split(), None);
    }

    /// The quantised matrices' products (`C_ξ·B`, `A·C`, `CᵀC`, `Cᵀf`) are within 2^−13 of the
    /// f64 products relative to the sum of the terms' magnitudes; shapes past the capacity are
    /// refused (the float products run instead).
    #[test]
    fn quantised_products_are_close_to_f64_and_the_capacity_holds() {
        const N: usize = 12;
        const K: usize = 9;
        let x: [f32; N * K] = core::array::from_fn(|i| {
            let e = [1e-3, 1.0, 30.0][i % 3];
            (standard_normal(5, 5, i as u64) * e) as f32
        });
        let a: [f32; K] = core::array::from_fn(|i| standard_normal(5, 6, i as u64) as f32);
        let b: [f32; N] = core::array::from_fn(|i| standard_normal(5, 7, i as u64) as f32);
        let close = |got: f32, terms: &mut dyn Iterator<Item = f64>| {
            let (exact, size) = terms.fold((0.0, 0.0), |(s, m), t| (s + t, m + t.abs()));
            assert!(
                (got as f64 - exact).abs() <= size * 2f64.powi(-13),
                "{got} {exact}"
            );
        };
        let mut q = Quantised::new();
        assert!(q.fill_by_rows(&x, N, K));
        let mut out = [0.0f32; N];
        q.dots_with_rows(&a, &mut out);
        for (j, &o) in out.iter().enumerate() {
            close(o, &mut (0..K).map(|e| a[e] as f64 * x[j * K + e] as f64));
        }
        assert!(q.fill_by_columns(&x, N, K));
        let mut out = [0.0f32; K];
        q.combine_rows(&b, &mut out);
        for (c, &o) in out.iter().enumerate() {
            close(o, &mut (0..N).map(|r| b[r] as f64 * x[r * K + c] as f64));
        }
        let mut g = [0.0f32; K * K];
        q.gram_lower(&mut g);
        for i in 0..K {
            for j in 0..=i {
                close(
                    g[i * K + j],
                    &mut (0..N).map(|r| x[r * K + i] as f64 * x[r * K + j] as f64),
                );
            }
        }
        // Past the capacity, too long a block, too short a slice, a non-finite element.
        let big = [0.5f32; MATRIX_CAP + 1];
        assert!(!q.fill_by_rows(&big, 1, MATRIX_CAP + 1));
        assert!(!q.fill_by_columns(&big, BLOCK + 1, 2));
        assert!(!q.fill_by_rows(&x[..10], N, K));
        let mut bad = x;
        bad[7] = f32::NAN;
        assert!(!q.fill_by_rows(&bad, N, K) && !q.fill_by_columns(&bad, N, K));
    }

    /// f32 and f64 quantise a value both represent to the same mantissas.
    #[test]
    fn both_precisions_quantise_alike() {
        for k in 0..500u64 {
            let f: [f32; 8] = core::array::from_fn(|i| standard_normal(9, k, i as u64) as f32);
            let f64s = f.map(|x| x as f64);
            let (mut a, mut b) = ([0i32; 8], [0i32; 8]);
            assert_eq!(quantise(&f, &mut a), quantise(&f64s, &mut b));
            assert_eq!(a, b);
        }
    }
}
