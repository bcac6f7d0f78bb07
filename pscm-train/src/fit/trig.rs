//! Sine and cosine of many f64 arguments at once, for the random features of a fit.
//!
//! A fit evaluates `cos(ωⱼᵀs)` and `sin(ωⱼᵀs)` for every frequency of every window on every
//! pass that cannot keep the features in memory: 5 maps × D × N pairs, the largest share of
//! its time when libm's `sincos` (musl's, one branchy call per pair) computed them. Here a
//! slice of arguments is reduced and evaluated without calls or data-dependent branches in
//! the common case, in blocks the compiler vectorises (two lanes on the x86-64 baseline):
//!
//! - reduction: `k = round(x·2/π)` by the `1.5·2⁵²` trick (plain additions round to nearest),
//!   `r = x − k·C₁ − k·C₂ − k·C₃` with π/2 = C₁ + C₂ + C₃ split Cody–Waite style (C₁ and C₂ of
//!   33 significant bits, so `k·C₁` and `k·C₂` are exact for |k| < 2²⁰), |r| ≤ π/4;
//! - evaluation: musl's `__sin`/`__cos` minimax polynomials on r (degree 13 and 14), with
//!   `cos` summed as `w + ((1 − w) − r²/2 + r⁴·P(r²))`, `w = 1 − r²/2`, as musl does;
//! - quadrant: k mod 4 swaps and negates the pair.
//!
//! |x| beyond [`REDUCED_MAX`], ±0 and non-finite x take libm's `sincos`, whose reduction is
//! exact at any size. The pair is within a few units in the last place of libm's (the test
//! measures it); the core keeps libm's (device features are computed there, not here).

// The constants are musl's as published (more digits than a double holds; each parses to the
// double musl uses).
#![allow(clippy::excessive_precision)]

/// Largest |x| reduced here; beyond it, libm's `sincos`. `|k| ≤ 2¹⁹`, so `k·C₁` and `k·C₂`
/// stay exact.
pub const REDUCED_MAX: f64 = 524_288.0;

/// 2/π.
const TWO_OVER_PI: f64 = core::f64::consts::FRAC_2_PI;
/// 1.5·2⁵²: adding and subtracting it rounds a double of magnitude < 2⁵¹ to an integer.
const ROUNDER: f64 = 6_755_399_441_055_744.0;
/// π/2 in three parts (musl's `pio2_1`, `pio2_2`, `pio2_3`, 33 significant bits each; the
/// tail beyond them, ~8.5·10⁻³², is left out: an error of |k|·8.5·10⁻³² in r).
const C1: f64 = 1.570_796_326_734_125_614_17e+00;
const C2: f64 = 6.077_100_506_303_965_976_60e-11;
const C3: f64 = 2.022_266_248_711_166_455_80e-21;

// musl's __sin coefficients (|r| ≤ π/4, error < 2⁻⁵⁸).
const S1: f64 = -1.666_666_666_666_663_243_48e-01;
const S2: f64 = 8.333_333_333_322_489_461_24e-03;
const S3: f64 = -1.984_126_982_985_794_931_34e-04;
const S4: f64 = 2.755_731_370_707_006_767_89e-06;
const S5: f64 = -2.505_076_025_340_686_341_95e-08;
const S6: f64 = 1.589_690_995_211_550_102_21e-10;

// musl's __cos coefficients (|r| ≤ π/4, error < 2⁻⁵⁸).
const K1: f64 = 4.166_666_666_666_660_190_37e-02;
const K2: f64 = -1.388_888_888_887_410_957_49e-03;
const K3: f64 = 2.480_158_728_947_672_941_78e-05;
const K4: f64 = -2.755_731_435_139_066_330_35e-07;
const K5: f64 = 2.087_572_321_298_174_827_90e-09;
const K6: f64 = -1.135_964_755_778_819_482_65e-11;

/// `(sin x, cos x)` of one argument, reduced here when 0 < |x| ≤ [`REDUCED_MAX`].
#[inline(always)]
pub fn sin_cos(x: f64) -> (f64, f64) {
    if reduced_here(x) {
        reduced(x)
    } else {
        pscm_core::Real::sin_cos(x)
    }
}

/// Whether [`reduced`] takes `x` (±0 does not: the polynomial would lose the sign of
/// sin(−0) = −0; nor do NaN, the infinities and |x| > [`REDUCED_MAX`]).
#[inline(always)]
fn reduced_here(x: f64) -> bool {
    x.abs() <= REDUCED_MAX && x != 0.0
}

/// The pair by the reduction and polynomials of the module doc, without branches (the
/// quadrant selects by bit masks), for 0 < |x| ≤ [`REDUCED_MAX`].
#[inline(always)]
fn reduced(x: f64) -> (f64, f64) {
    // k = round(x·2/π): the low bits of t's mantissa are k + 2⁵¹, so t's bits mod 4 are k mod 4.
    let t = x * TWO_OVER_PI + ROUNDER;
    let k = t - ROUNDER;
    let q = t.to_bits() & 3;
    // r = x − k·π/2
    let r = ((x - k * C1) - k * C2) - k * C3;
    let z = r * r;
    // sin r = r + r³·(S1 + z·(S2 + … + z·S6))
    let ps = S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)));
    let sin_r = r + r * z * (S1 + z * ps);
    // cos r = 1 − z/2 + z²·(K1 + z·(K2 + … + z·K6)), the 1 − z/2 part compensated.
    let pc = z * (K1 + z * (K2 + z * (K3 + z * (K4 + z * (K5 + z * K6)))));
    let hz = 0.5 * z;
    let w = 1.0 - hz;
    let cos_r = w + (((1.0 - w) - hz) + z * pc);
    // Quadrant q: (sin x, cos x) = (s, c), (c, −s), (−s, −c), (−c, s) for q = 0, 1, 2, 3:
    // odd q swaps the pair; bit 1 of q (of q + 1) is the sign of sin x (of cos x).
    let swap = 0u64.wrapping_sub(q & 1);
    let (sb, cb) = (sin_r.to_bits(), cos_r.to_bits());
    let s = (sb & !swap) | (cb & swap);
    let c = (cb & !swap) | (sb & swap);
    (
        f64::from_bits(s ^ ((q & 2) << 62)),
        f64::from_bits(c ^ (((q + 1) & 2) << 62)),
    )
}

/// [`reduced`] of a block, written stage by stage over fixed-size arrays (the same
/// operations in the same order, so the same bits) so that each stage vectorises. Not
/// inlined: inlined into the loop of [`scaled_sin_cos`], the compiler no longer vectorises it
/// (measured: scalar code, 1.5× slower).
#[inline(never)]
fn reduced_block(x: &[f64; BLOCK], scale: f64, sin: &mut [f64; BLOCK], cos: &mut [f64; BLOCK]) {
    let (mut t, mut r, mut z) = ([0.0; BLOCK], [0.0; BLOCK], [0.0; BLOCK]);
    for j in 0..BLOCK {
        t[j] = x[j] * TWO_OVER_PI + ROUNDER;
    }
    for j in 0..BLOCK {
        let k = t[j] - ROUNDER;
        r[j] = ((x[j] - k * C1) - k * C2) - k * C3;
    }
    for j in 0..BLOCK {
        z[j] = r[j] * r[j];
    }
    let (mut sin_r, mut cos_r) = ([0.0; BLOCK], [0.0; BLOCK]);
    for j in 0..BLOCK {
        let z = z[j];
        let ps = S2 + z * (S3 + z * (S4 + z * (S5 + z * S6)));
        sin_r[j] = r[j] + r[j] * z * (S1 + z * ps);
    }
    for j in 0..BLOCK {
        let z = z[j];
        let pc = z * (K1 + z * (K2 + z * (K3 + z * (K4 + z * (K5 + z * K6)))));
        let hz = 0.5 * z;
        let w = 1.0 - hz;
        cos_r[j] = w + (((1.0 - w) - hz) + z * pc);
    }
    for j in 0..BLOCK {
        let q = t[j].to_bits() & 3;
        let swap = 0u64.wrapping_sub(q & 1);
        let (sb, cb) = (sin_r[j].to_bits(), cos_r[j].to_bits());
        let s = f64::from_bits(((sb & !swap) | (cb & swap)) ^ ((q & 2) << 62));
        let c = f64::from_bits(((cb & !swap) | (sb & swap)) ^ (((q + 1) & 2) << 62));
        sin[j] = scale * s;
        cos[j] = scale * c;
    }
}

/// Arguments per block of [`scaled_sin_cos`]: a block entirely in [`reduced`]'s range runs
/// without a branch per argument.
const BLOCK: usize = 16;

/// `sin[j] = scale·sin(x[j])`, `cos[j] = scale·cos(x[j])` for every argument: the cos and sin
/// blocks of a random-feature row `z = D^{−1/2}[cos(Ωs); sin(Ωs)]`.
pub fn scaled_sin_cos(x: &[f64], scale: f64, sin: &mut [f64], cos: &mut [f64]) {
    assert!(
        sin.len() == x.len() && cos.len() == x.len(),
        "scaled_sin_cos: lengths differ"
    );
    let mut xs = x.chunks(BLOCK);
    let mut ss = sin.chunks_mut(BLOCK);
    let mut cs = cos.chunks_mut(BLOCK);
    while let (Some(x), Some(s), Some(c)) = (xs.next(), ss.next(), cs.next()) {
        if !x.iter().fold(true, |all, &v| all & reduced_here(v)) {
            for j in 0..x.len() {
                let (sx, cx) = sin_cos(x[j]);
                s[j] = scale * sx;
                c[j] = scale * cx;
            }
            continue;
        }
        match (
            <&[f64; BLOCK]>::try_from(x),
            <&mut [f64; BLOCK]>::try_from(&mut *s),
            <&mut [f64; BLOCK]>::try_from(&mut *c),
        ) {
            (Ok(x), Ok(s), Ok(c)) => reduced_block(x, scale, s, c),
            // The last, short block: padded with 1s, which the reduction takes.
            _ => {
                let mut padded = [1.0; BLOCK];
                padded[..x.len()].copy_from_slice(x);
                let (mut sb, mut cb) = ([0.0; BLOCK], [0.0; BLOCK]);
                reduced_block(&padded, scale, &mut sb, &mut cb);
                s.copy_from_slice(&sb[..s.len()]);
                c.copy_from_slice(&cb[..c.len()]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Distance of `a` from `b` in units of the last place of the larger of |b| and 2⁻¹⁰ (a
    /// result near 0 is judged on an absolute scale: its relative error is meaningless).
    fn ulps(a: f64, b: f64) -> f64 {
        let scale = b.abs().max(2f64.powi(-10));
        (a - b).abs() / (scale * f64::EPSILON)
    }

    fn worst_over(xs: impl Iterator<Item = f64>) -> f64 {
        xs.map(|x| {
            let (s, c) = sin_cos(x);
            let (ls, lc) = pscm_core::Real::sin_cos(x);
            ulps(s, ls).max(ulps(c, lc))
        })
        .fold(0.0, f64::max)
    }

    /// Within 2 units in the last place of libm's pair over the arguments a fit sees (|x| of
    /// standardised inputs times Gaussian frequencies: mostly below 30) and up to the
    /// reduction bound, including the quadrant edges k·π/4.
    #[test]
    fn the_pair_is_within_two_ulps_of_libms() {
        let dense = worst_over((-300_000..=300_000).map(|i| i as f64 * 1e-4));
        let wide = worst_over((0..200_000).map(|i| (i as f64 * 2.621_437_7) - 262_143.0));
        let edges = worst_over((-4_000..4_000).flat_map(|k| {
            let e = k as f64 * core::f64::consts::FRAC_PI_4;
            [e, e.next_up(), e.next_down()]
        }));
        eprintln!("worst ulps: dense {dense:.2}, wide {wide:.2}, edges {edges:.2}");
        assert!(
            dense <= 2.0 && wide <= 2.0 && edges <= 2.0,
            "{dense} {wide} {edges}"
        );
    }

    #[test]
    fn large_and_non_finite_arguments_take_libms_pair() {
        for x in [
            REDUCED_MAX.next_up(),
            -1e6,
            1e300,
            f64::MAX,
            f64::INFINITY,
            f64::NAN,
        ] {
            let (s, c) = sin_cos(x);
            let (ls, lc) = pscm_core::Real::sin_cos(x);
            assert_eq!(
                (s.to_bits(), c.to_bits()),
                (ls.to_bits(), lc.to_bits()),
                "{x}"
            );
        }
        let (s, c) = sin_cos(-0.0);
        assert_eq!((s.to_bits(), c), ((-0.0f64).to_bits(), 1.0));
        // A block with one argument out of range: each takes its own path.
        let x = [0.3, 1e7, -0.0, 2.0, 5.0, 6.0, 7.0, f64::NAN, 9.0];
        let (mut s, mut c) = ([0.0; 9], [0.0; 9]);
        scaled_sin_cos(&x, 1.0, &mut s, &mut c);
        for j in 0..9 {
            let (sx, cx) = sin_cos(x[j]);
            assert_eq!(
                (s[j].to_bits(), c[j].to_bits()),
                (sx.to_bits(), cx.to_bits())
            );
        }
    }

    proptest! {
        /// sin² + cos² = 1 and agreement with libm for any argument in the reduced range.
        #[test]
        fn the_pair_agrees_with_libm_anywhere_reduced(x in -REDUCED_MAX..REDUCED_MAX) {
            let (s, c) = sin_cos(x);
            let (ls, lc) = pscm_core::Real::sin_cos(x);
            prop_assert!(ulps(s, ls) <= 2.0 && ulps(c, lc) <= 2.0, "{x}: {s} {ls} {c} {lc}");
            prop_assert!((s * s + c * c - 1.0).abs() < 4.0 * f64::EPSILON);
        }
    }

    #[test]
    fn scaled_blocks_are_the_scaled_pairs() {
        let x: Vec<f64> = (0..21).map(|i| i as f64 * 3.7 - 30.0).collect();
        let (mut s, mut c) = ([0.0; 21], [0.0; 21]);
        scaled_sin_cos(&x, 0.5, &mut s, &mut c);
        for j in 0..21 {
            let (sx, cx) = sin_cos(x[j]);
            assert_eq!((s[j], c[j]), (0.5 * sx, 0.5 * cx));
        }
    }
}
