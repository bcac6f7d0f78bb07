//! [`Counted`]: an `f32` that counts every arithmetic operation the core performs on it.
//!
//! Running the core's `step` and `forecast` with `S = Counted` gives the exact operation mix of
//! the device path (the arithmetic is the f32 arithmetic, bit for bit); the counts feed the
//! cycle estimates of [`super::profiles`]. Counters are per thread.
#![allow(clippy::suspicious_arithmetic_impl)]

use pscm_core::Real;
use std::cell::Cell;
use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub, SubAssign};

/// Operation counts of one piece of work.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct OpCounts {
    /// Additions and subtractions.
    pub add: u64,
    /// Multiplications.
    pub mul: u64,
    /// Divisions.
    pub div: u64,
    /// Square roots.
    pub sqrt: u64,
    /// Sines and cosines (each call counts one).
    pub trig: u64,
    /// Comparisons.
    pub cmp: u64,
    /// Integer multiply-adds of sums taken block by block (the integer path's sums over q15
    /// weights: the filter's products by columns, the dots of more than one block — the
    /// forecast's `W_h` —, the solve's, the phases').
    pub imac: u64,
    /// Integer multiply-adds of one-pass dots over contiguous rows, two a pair (the feature
    /// maps' projections, the one-block dots of `Tensor::dot_rows`: `smlad` on the M4).
    pub idot: u64,
    /// Conversions between a float and an integer mantissa (the integer path's quantisation
    /// of its operands, one per value, and of each block's sum back to float).
    pub conv: u64,
    /// Sine–cosine pairs computed in integers (the integer path's table and interpolation).
    pub itrig: u64,
    /// Calls of the integer path's kernels (a feature map's projection, a q15 tensor's
    /// product, a quantised matrix's products): each call's fixed work.
    pub icall: u64,
}

impl OpCounts {
    /// Multiply-adds: the multiplications (every one is followed by an accumulation here).
    pub fn mac(&self) -> u64 {
        self.mul
    }

    /// Element-wise difference (`self − before`).
    pub fn since(&self, before: &OpCounts) -> OpCounts {
        OpCounts {
            add: self.add - before.add,
            mul: self.mul - before.mul,
            div: self.div - before.div,
            sqrt: self.sqrt - before.sqrt,
            trig: self.trig - before.trig,
            cmp: self.cmp - before.cmp,
            imac: self.imac - before.imac,
            idot: self.idot - before.idot,
            conv: self.conv - before.conv,
            itrig: self.itrig - before.itrig,
            icall: self.icall - before.icall,
        }
    }
}

thread_local! {
    static COUNTS: Cell<OpCounts> = const { Cell::new(OpCounts { add: 0, mul: 0, div: 0, sqrt: 0, trig: 0, cmp: 0, imac: 0, idot: 0, conv: 0, itrig: 0, icall: 0 }) };
}

/// Increments one counter (the operator impls call it, hence the module-level allow).
fn bump(f: impl FnOnce(&mut OpCounts)) {
    COUNTS.with(|c| {
        let mut v = c.get();
        f(&mut v);
        c.set(v);
    });
}

/// The counts so far on this thread.
pub fn counts() -> OpCounts {
    COUNTS.with(Cell::get)
}

/// An `f32` whose operations are counted.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Counted(pub f32);

impl PartialOrd for Counted {
    fn partial_cmp(&self, other: &Self) -> Option<std::cmp::Ordering> {
        bump(|c| c.cmp += 1);
        self.0.partial_cmp(&other.0)
    }
}

macro_rules! binop {
    ($tr:ident, $f:ident, $field:ident, $op:tt, $atr:ident, $af:ident) => {
        impl $tr for Counted {
            type Output = Counted;
            #[inline]
            fn $f(self, rhs: Counted) -> Counted {
                bump(|c| c.$field += 1);
                Counted(self.0 $op rhs.0)
            }
        }
        impl $atr for Counted {
            #[inline]
            fn $af(&mut self, rhs: Counted) {
                *self = *self $op rhs;
            }
        }
    };
}
binop!(Add, add, add, +, AddAssign, add_assign);
binop!(Sub, sub, add, -, SubAssign, sub_assign);
binop!(Mul, mul, mul, *, MulAssign, mul_assign);

impl Div for Counted {
    type Output = Counted;
    fn div(self, rhs: Counted) -> Counted {
        bump(|c| c.div += 1);
        Counted(self.0 / rhs.0)
    }
}

impl Neg for Counted {
    type Output = Counted;
    fn neg(self) -> Counted {
        Counted(-self.0)
    }
}

impl Real for Counted {
    const ZERO: Self = Counted(0.0);
    const ONE: Self = Counted(1.0);
    fn from_f64(x: f64) -> Self {
        Counted(x as f32)
    }
    fn from_f32(x: f32) -> Self {
        Counted(x)
    }
    fn to_f64(self) -> f64 {
        self.0 as f64
    }
    fn sqrt(self) -> Self {
        bump(|c| c.sqrt += 1);
        Counted(Real::sqrt(self.0))
    }
    fn cos(self) -> Self {
        bump(|c| c.trig += 1);
        Counted(Real::cos(self.0))
    }
    fn sin(self) -> Self {
        bump(|c| c.trig += 1);
        Counted(Real::sin(self.0))
    }
    /// Counted as two trigonometric evaluations (a conservative cost: one shared reduction).
    fn sin_cos(self) -> (Self, Self) {
        bump(|c| c.trig += 2);
        let (s, c) = Real::sin_cos(self.0);
        (Counted(s), Counted(c))
    }
    fn abs(self) -> Self {
        Counted(self.0.abs())
    }
    fn is_finite(self) -> bool {
        self.0.is_finite()
    }
    fn exponent(self) -> i32 {
        bump(|c| c.conv += 1);
        Real::exponent(self.0)
    }
    fn block_key(self) -> i32 {
        // Integer work on the bits (a few instructions), not a conversion: uncounted.
        Real::block_key(self.0)
    }
    fn split(self) -> Option<(i32, i32)> {
        // The bits' fields (a few integer instructions): uncounted, as `block_key`.
        Real::split(self.0)
    }
    fn to_mantissa(self, shift: i32) -> i32 {
        bump(|c| c.conv += 1);
        self.0.to_mantissa(shift)
    }
    fn from_mantissa(m: i32, exp: i32) -> Self {
        bump(|c| c.conv += 1);
        Counted(f32::from_mantissa(m, exp))
    }
    fn note_integer_products(n: usize) {
        bump(|c| c.imac += n as u64);
    }
    fn note_integer_pair_products(n: usize) {
        bump(|c| c.idot += n as u64);
    }
    fn note_integer_sin_cos() {
        bump(|c| c.itrig += 1);
    }
    fn note_integer_call() {
        bump(|c| c.icall += 1);
    }
}
