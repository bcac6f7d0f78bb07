//! The scalar the arithmetic is generic over: `f64` for the host reference, `f32` on a device.
//!
//! Every transcendental goes through `libm`, a pure-Rust implementation, so the same inputs
//! give the same bits on every machine and target.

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
        libm::cosf(self)
    }
    #[inline]
    fn sin(self) -> Self {
        libm::sinf(self)
    }
    #[inline]
    fn sin_cos(self) -> (Self, Self) {
        libm::sincosf(self)
    }
    #[inline]
    fn abs(self) -> Self {
        libm::fabsf(self)
    }
    #[inline]
    fn is_finite(self) -> bool {
        f32::is_finite(self)
    }
}

/// Index of the first non-finite element of `xs`, if any.
pub fn first_non_finite<S: Real>(xs: &[S]) -> Option<usize> {
    xs.iter().position(|x| !x.is_finite())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::standard_normal;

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
        for x in [0.0f64, -0.0, 1e-300, core::f64::consts::PI, 1e300] {
            assert_eq!(Real::sin_cos(x).0.to_bits(), Real::sin(x).to_bits());
            assert_eq!(Real::sin_cos(x).1.to_bits(), Real::cos(x).to_bits());
        }
    }
}
