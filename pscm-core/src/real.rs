//! The scalar the arithmetic is generic over: `f64` for the host reference, `f32` on a device.
//!
//! Every transcendental is pure Rust — `libm`, and for the f32 sine and cosine the
//! single-precision [`sin_cos_f32`] — so the same inputs give the same bits on every machine
//! and target.

use core::fmt::Debug;
use core::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// A real floating-point scalar with the few operations the filter needs.
pub trait Real:
    Copy
    + Debug
    + Default
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + SubAssign
    + MulAssign
{
    /// Additive identity.
    const ZERO: Self;
    /// Multiplicative identity.
    const ONE: Self;
    /// Conversion from `f64` (rounding to nearest).
    fn from_f64(x: f64) -> Self;
    /// Conversion from `f32` (exact for `f32` and `f64`).
    fn from_f32(x: f32) -> Self;
    /// Conversion to `f64` (exact for `f32` and `f64`).
    fn to_f64(self) -> f64;
    /// Square root.
    fn sqrt(self) -> Self;
    /// Cosine.
    fn cos(self) -> Self;
    /// Sine.
    fn sin(self) -> Self;
    /// `(sin x, cos x)` with one argument reduction; the same bits as [`Real::sin`] and
    /// [`Real::cos`] (tested), at about 60 % of their cost.
    fn sin_cos(self) -> (Self, Self);
    /// Absolute value.
    fn abs(self) -> Self;
    /// Neither NaN nor ±infinity.
    fn is_finite(self) -> bool;
    /// The exponent `e` of `x = m·2^e` with `½ ≤ |m| < 1` (so `|x| < 2^e`), 0 for ±0:
    /// libm's `frexp`. The integer path ([`crate::fixed`]) scales a block by it.
    fn exponent(self) -> i32;
    /// The key by which the integer path finds a block's scale: `i32::MAX` for a non-finite
    /// value, `i32::MIN` for ±0, else [`Real::exponent`]. The exponent grows with `|x|`, so
    /// the largest key of a block is the exponent of its largest magnitude (or says that a
    /// value is not finite, or that all are zero) with no float comparison.
    #[inline]
    fn block_key(self) -> i32 {
        if !self.is_finite() {
            i32::MAX
        } else if self == Self::ZERO {
            i32::MIN
        } else {
            self.exponent()
        }
    }
    /// The largest [`Real::block_key`] of `xs` (`i32::MIN` for none): a block's scale in one
    /// pass.
    #[inline]
    fn max_block_key(xs: &[Self]) -> i32 {
        xs.iter().map(|x| x.block_key()).max().unwrap_or(i32::MIN)
    }
    /// `round(x·2^shift)` (halves away from zero), saturated to the `i32` range (NaN is 0):
    /// a value's integer mantissa on the scale `2^−shift`.
    fn to_mantissa(self, shift: i32) -> i32;
    /// `m·2^exp`, rounded once (in the conversion of `m`, for |m| > 2^24 in f32).
    fn from_mantissa(m: i32, exp: i32) -> Self;
    /// `m` converted (rounded to nearest where it has more bits than the significand): the
    /// bits of `from_mantissa(m, 0)`, without its exponent's checks.
    #[inline]
    fn from_i32(m: i32) -> Self {
        Self::from_mantissa(m, 0)
    }
    /// `x = m·2^e` with `|m| ≤ 2^30` (`(0, 0)` for ±0), `None` for a value that is not
    /// finite: exact for `f32` (its 24-bit significand, from the bits), rounded to 31 bits
    /// for `f64`. The integer phases of [`crate::fixed::Turns`] multiply these mantissas.
    #[inline]
    fn split(self) -> Option<(i32, i32)> {
        match self.block_key() {
            i32::MAX => None,
            i32::MIN => Some((0, 0)),
            key => Some((self.to_mantissa(30 - key), key - 30)),
        }
    }
    /// Told by the integer path that it has summed `n` integer products (nothing in `f32` and
    /// `f64`): the hook by which the trainer's operation counter sees work done outside `Self`.
    #[inline(always)]
    fn note_integer_products(n: usize) {
        let _ = n;
    }
    /// Told by the integer path that it has summed `n` integer products two at a time over
    /// contiguous rows of 16-bit pairs in one pass (the feature maps' projections and the
    /// one-block rows of [`crate::Tensor::dot_rows`]; one dual multiply-add `smlad` a pair on
    /// the M4), which cost a core less a product than the sums taken block by block
    /// ([`Real::note_integer_products`]): the same counter's second kind.
    #[inline(always)]
    fn note_integer_pair_products(n: usize) {
        let _ = n;
    }
    /// Told by the integer path that it has computed one sine–cosine pair in integers (nothing
    /// in `f32` and `f64`), for the same counter.
    #[inline(always)]
    fn note_integer_sin_cos() {}
    /// Told by the integer path that it has entered one of its kernels (a feature map's
    /// projection, a q15 tensor's product, a quantised matrix's products): the fixed work of a
    /// call — its set-up, its arrays cleared, its loops' ends — which the counts per operation
    /// do not carry, for the same counter.
    #[inline(always)]
    fn note_integer_call() {}
}

impl Real for f64 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline]
    fn from_f32(x: f32) -> Self {
        x as f64
    }
    #[inline]
    fn from_f64(x: f64) -> Self {
        x
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self
    }
    #[inline]
    fn sqrt(self) -> Self {
        libm::sqrt(self)
    }
    #[inline]
    fn cos(self) -> Self {
        libm::cos(self)
    }
    #[inline]
    fn sin(self) -> Self {
        libm::sin(self)
    }
    #[inline]
    fn sin_cos(self) -> (Self, Self) {
        libm::sincos(self)
    }
    #[inline]
    fn abs(self) -> Self {
        libm::fabs(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f64::is_finite(self)
    }
    #[inline]
    fn exponent(self) -> i32 {
        libm::frexp(self).1
    }
    #[inline]
    fn to_mantissa(self, shift: i32) -> i32 {
        libm::round(libm::scalbn(self, shift)) as i32
    }
    #[inline]
    fn from_mantissa(m: i32, exp: i32) -> Self {
        libm::scalbn(m as f64, exp)
    }
    #[inline]
    fn from_i32(m: i32) -> Self {
        m as f64
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    #[inline]
    fn from_f32(x: f32) -> Self {
        x
    }
    #[inline]
    fn from_f64(x: f64) -> Self {
        x as f32
    }
    #[inline]
    fn to_f64(self) -> f64 {
        self as f64
    }
    #[inline]
    fn sqrt(self) -> Self {
        libm::sqrtf(self)
    }
    #[inline]
    fn cos(self) -> Self {
        sin_cos_f32(self).1
    }
    #[inline]
    fn sin(self) -> Self {
        sin_cos_f32(self).0
    }
    #[inline]
    fn sin_cos(self) -> (Self, Self) {
        sin_cos_f32(self)
    }
    #[inline]
    fn abs(self) -> Self {
        libm::fabsf(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
    /// From the exponent bits of a normal number (libm's `frexpf` for the rest): a few
    /// integer instructions on a core without a float unit.
    #[inline]
    fn exponent(self) -> i32 {
        let biased = ((self.to_bits() >> 23) & 0xff) as i32;
        if biased == 0 || biased == 0xff {
            libm::frexpf(self).1
        } else {
            biased - 126
        }
    }
    /// From the bits: the exponent field, in integers (`frexpf` for a subnormal).
    #[inline]
    fn block_key(self) -> i32 {
        let bits = self.to_bits() & 0x7fff_ffff;
        let biased = (bits >> 23) as i32;
        if biased == 0xff {
            i32::MAX
        } else if bits == 0 {
            i32::MIN
        } else if biased == 0 {
            libm::frexpf(self).1
        } else {
            biased - 126
        }
    }
    /// The key of the largest magnitude, found on the bits: `|x|`'s bits order as `|x|` does
    /// (and every non-finite value's above every finite one's), so one integer maximum and
    /// one key — the bits of the keys' maximum.
    #[inline]
    fn max_block_key(xs: &[Self]) -> i32 {
        let top = xs
            .iter()
            .fold(0u32, |m, x| m.max(x.to_bits() & 0x7fff_ffff));
        f32::from_bits(top).block_key()
    }
    /// From the bits: the 24-bit significand shifted into place and rounded half away from
    /// zero in integers — exactly `roundf(scalbnf(x, shift))`, which it takes for subnormal
    /// and non-finite `x` and for results of 2^31 and beyond.
    #[inline]
    fn to_mantissa(self, shift: i32) -> i32 {
        let bits = self.to_bits();
        let biased = ((bits >> 23) & 0xff) as i32;
        // x·2^shift = significand·2^−k
        let k = 150 - biased - shift;
        if biased == 0 || biased == 0xff || k < 1 {
            return libm::roundf(libm::scalbnf(self, shift)) as i32;
        }
        let significand = (bits & 0x7f_ffff) | 0x80_0000;
        let magnitude = if k > 25 {
            0
        } else {
            ((significand + (1 << (k - 1))) >> k) as i32
        };
        if bits >> 31 == 1 {
            -magnitude
        } else {
            magnitude
        }
    }
    /// The significand and exponent fields, exactly: `|m| < 2^24` (a subnormal's fraction
    /// with `e = −149`).
    #[inline]
    fn split(self) -> Option<(i32, i32)> {
        let bits = self.to_bits();
        let biased = ((bits >> 23) & 0xff) as i32;
        let fraction = (bits & 0x7f_ffff) as i32;
        let (m, e) = match biased {
            0xff => return None,
            0 => (fraction, -149),
            _ => (fraction | 0x80_0000, biased - 150),
        };
        Some((if bits >> 31 == 1 { -m } else { m }, e))
    }
    /// `m` converted, then its exponent bits moved by `exp` when the result stays normal
    /// (libm's `scalbnf` otherwise): exactly `scalbnf(m as f32, exp)`.
    #[inline]
    fn from_mantissa(m: i32, exp: i32) -> Self {
        let x = m as f32;
        let bits = x.to_bits();
        let biased = ((bits >> 23) & 0xff) as i32;
        let moved = biased + exp;
        if x == 0.0 || !(1..0xff).contains(&moved) {
            return libm::scalbnf(x, exp);
        }
        f32::from_bits((bits & !(0xff << 23)) | ((moved as u32) << 23))
    }
    #[inline]
    fn from_i32(m: i32) -> Self {
        m as f32
    }
}

/// Largest |x| [`sin_cos_f32`] reduces in single precision: `k = round(2x/π)` stays within
/// 13 bits, so `k·C₁` and `k·C₂` are exact (C₁, C₂ have 8 and 11 significant bits).
#[doc(hidden)]
pub const SIN_COS_F32_REDUCED_MAX: f32 = 8192.0;

/// `(sin x, cos x)` in single precision throughout, for the f32 path's features.
///
/// libm's `sinf`/`cosf` reduce their argument in f64, which a single-precision FPU (the
/// Cortex-M4F) runs in software: ~1,160 instructions a call. Here, for |x| ≤ 8192 (a feature's
/// argument ωᵀs of standardised inputs is far inside), Cody–Waite reduction in f32,
/// `y = ((x − k·C₁) − k·C₂) − k·C₃` with `k = round(2x/π)` and `C₁ + C₂ + C₃ = π/2`
/// (|y| ≤ π/4), then Cephes' minimax polynomials on [−π/4, π/4],
/// `sin y ≈ y + y·z·(s₃ + z·(s₂ + z·s₁))`, `cos y ≈ 1 − z/2 + z²·(c₃ + z·(c₂ + z·c₁))`,
/// `z = y²`, and the quadrant `k mod 4` swaps and signs the pair. Error against the f64
/// sine and cosine: 7.4e-8 absolute at most over |x| ≤ 8192 (tested ≤ 8e-8; an f32 ulp at
/// 1 is 1.19e-7). Larger or non-finite arguments take `libm::sincosf`. Plain f32 operations
/// only (Rust never fuses a multiply and an add), so every target computes the same bits.
#[inline]
#[doc(hidden)]
pub fn sin_cos_f32(x: f32) -> (f32, f32) {
    // C₁ + C₂ + C₃ = π/2 (Cephes' DP1…DP3 for π/4, doubled).
    const C1: f32 = 1.570_312_5;
    const C2: f32 = 4.837_513e-4;
    const C3: f32 = 7.549_79e-8;
    const S1: f32 = -1.951_529_6e-4;
    const S2: f32 = 8.332_161e-3;
    const S3: f32 = -1.666_665_5e-1;
    const CC1: f32 = 2.443_315_7e-5;
    const CC2: f32 = -1.388_731_6e-3;
    const CC3: f32 = 4.166_664_6e-2;
    if !x.is_finite() || libm::fabsf(x) > SIN_COS_F32_REDUCED_MAX {
        return libm::sincosf(x);
    }
    let t = x * core::f32::consts::FRAC_2_PI;
    // Round half away from zero; |t| < 5216, so the conversion is exact.
    let k = if t < 0.0 { t - 0.5 } else { t + 0.5 } as i32;
    let kf = k as f32;
    let y = ((x - kf * C1) - kf * C2) - kf * C3;
    let z = y * y;
    let s = ((S1 * z + S2) * z + S3) * z * y + y;
    let c = ((CC1 * z + CC2) * z + CC3) * z * z - 0.5 * z + 1.0;
    match k & 3 {
        0 => (s, c),
        1 => (c, -s),
        2 => (-s, -c),
        _ => (-c, s),
    }
}

/// Index of the first non-finite element of `xs`, if any.
#[doc(hidden)]
pub fn first_non_finite<S: Real>(xs: &[S]) -> Option<usize> {
    xs.iter().position(|x| !x.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::standard_normal;

    /// The single-precision sine and cosine against the f64 ones: within 8e-8 absolute
    /// (an f32 ulp at 1 is 1.19e-7) over every magnitude it reduces itself, exact at 0,
    /// odd and even, and libm's beyond.
    #[test]
    fn sin_cos_f32_is_within_a_f32_ulp_of_the_f64_pair() {
        let mut worst = 0.0f64;
        for i in 0..400_000u64 {
            let scale = [0.1, 1.0, 10.0, 100.0, 3000.0][(i % 5) as usize];
            let x = (standard_normal(11, 2, i) * scale) as f32;
            let x = x.clamp(-SIN_COS_F32_REDUCED_MAX, SIN_COS_F32_REDUCED_MAX);
            let (s, c) = sin_cos_f32(x);
            let (s64, c64) = libm::sincos(x as f64);
            worst = worst
                .max((s as f64 - s64).abs())
                .max((c as f64 - c64).abs());
            let (sn, cn) = sin_cos_f32(-x);
            assert_eq!(
                (sn.to_bits(), cn.to_bits()),
                ((-s).to_bits(), c.to_bits()),
                "{x:e}"
            );
        }
        // The ends of the reduced range, and quadrant boundaries.
        use core::f32::consts::{FRAC_PI_2, PI};
        for x in [
            8192.0f32,
            -8192.0,
            8191.999,
            FRAC_PI_2,
            PI,
            3.0 * FRAC_PI_2,
            1e-30,
        ] {
            let (s, c) = sin_cos_f32(x);
            let (s64, c64) = libm::sincos(x as f64);
            worst = worst
                .max((s as f64 - s64).abs())
                .max((c as f64 - c64).abs());
        }
        assert!(worst <= 8e-8, "worst absolute error {worst:e}");
        assert_eq!(sin_cos_f32(0.0), (0.0, 1.0));
        let big = 1e6f32;
        assert_eq!(sin_cos_f32(big), libm::sincosf(big));
        assert!(sin_cos_f32(f32::NAN).0.is_nan() && sin_cos_f32(f32::INFINITY).1.is_nan());
    }

    /// The f32 integer-path conversions from the bits are libm's `frexpf`, `roundf(scalbnf)`
    /// and `scalbnf`, bit for bit, over every magnitude (subnormals, halves, the i32 range's
    /// ends, non-finite values).
    #[test]
    fn the_f32_conversions_from_the_bits_are_libms() {
        let mut xs = [0.0f32; 4096];
        for (i, x) in xs.iter_mut().enumerate() {
            let e = [1e-40, 1e-30, 1e-3, 1.0, 7.0, 3e4, 1e9, 3e38][i % 8];
            *x = (standard_normal(4, 1, i as u64) * e) as f32;
        }
        let special = [
            0.0f32,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -2.5,
            2.5,
            32767.5,
            -32766.5,
            1e-45,
            f32::MIN_POSITIVE,
            f32::MAX,
            f32::NAN,
            f32::INFINITY,
            -f32::INFINITY,
        ];
        for &x in xs.iter().chain(&special) {
            assert_eq!(Real::exponent(x), libm::frexpf(x).1, "{x:e}");
            // The block key from the bits is the generic one (f64's, on the widened value).
            let generic = if !x.is_finite() {
                i32::MAX
            } else if x == 0.0 {
                i32::MIN
            } else {
                libm::frexpf(x).1
            };
            assert_eq!(x.block_key(), generic, "{x:e}");
            assert_eq!((x as f64).block_key(), generic, "{x:e}");
            for shift in [-140, -20, -1, 0, 1, 7, 15, 22, 30, 60, 160] {
                let want = libm::roundf(libm::scalbnf(x, shift)) as i32;
                assert_eq!(x.to_mantissa(shift), want, "{x:e} << {shift}");
            }
        }
        for m in [
            0i32,
            1,
            -1,
            3,
            32767,
            -32767,
            1 << 24,
            (1 << 24) + 1,
            i32::MAX,
            i32::MIN,
        ] {
            for exp in [-160, -149, -126, -30, -15, 0, 5, 100, 127, 200] {
                let want = libm::scalbnf(m as f32, exp);
                assert_eq!(
                    f32::from_mantissa(m, exp).to_bits(),
                    want.to_bits(),
                    "{m} {exp}"
                );
            }
        }
    }

    /// `sin_cos` is a speed-up only: bit for bit the separate `sin` and `cos`, over arguments
    /// of the sizes the features see (|u| up to ~100) and far beyond (argument reduction).
    #[test]
    fn sin_cos_has_the_bits_of_sin_and_cos() {
        for i in 0..200_000u64 {
            let scale = [1.0, 10.0, 100.0, 1e4, 1e8][(i % 5) as usize];
            let x = standard_normal(7, 1, i) * scale;
            let (s, c) = Real::sin_cos(x);
            assert_eq!(s.to_bits(), Real::sin(x).to_bits(), "sin({x:e})");
            assert_eq!(c.to_bits(), Real::cos(x).to_bits(), "cos({x:e})");
            let xf = x as f32;
            let (s, c) = Real::sin_cos(xf);
            assert_eq!(s.to_bits(), Real::sin(xf).to_bits(), "sinf({xf:e})");
            assert_eq!(c.to_bits(), Real::cos(xf).to_bits(), "cosf({xf:e})");
        }
        for x in [
            f32::NAN,
            f32::INFINITY,
            -f32::INFINITY,
            8192.0,
            8192.001,
            -1e30,
        ] {
            let (s, c) = Real::sin_cos(x);
            assert_eq!(s.to_bits(), Real::sin(x).to_bits(), "sinf({x:e})");
            assert_eq!(c.to_bits(), Real::cos(x).to_bits(), "cosf({x:e})");
        }
        for x in [0.0f64, -0.0, 1e-300, core::f64::consts::PI, 1e300] {
            assert_eq!(Real::sin_cos(x).0.to_bits(), Real::sin(x).to_bits());
            assert_eq!(Real::sin_cos(x).1.to_bits(), Real::cos(x).to_bits());
        }
    }
}
