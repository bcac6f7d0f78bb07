//! Projected random Fourier features, `φ_X(x) = U_Xᵀ z(x)` (ALGORITHM.md §2).
//!
//! `z(x) = D^{−1/2}·[cos(V_Xᵀs) ; sin(V_Xᵀs)]` with `s` the standardised input
//! `s_i = (x_i − offset_i)·inv_scale_i`; it approximates the Gaussian kernel
//! `exp(−‖s−s'‖²/2σ_X²)` when the frequencies are drawn from `N(0, 1/σ_X²)`. The projection
//! `U_X` (2D×p) keeps the top-p left singular vectors of the training features.
//! `z` is never stored: each frequency's cos/sin is folded into `φ` as soon as it is computed.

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
    /// Projection `U_X` (`2D×p`: cos rows first, then sin rows).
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
        self.proj.cols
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
        self.offset.expect(name, d, 1)?;
        self.inv_scale.expect(name, d, 1)?;
        self.freqs.expect(name, n_freq, d)?;
        let rows = n_freq
            .checked_mul(2)
            .ok_or(Error::Overflow { what: name })?;
        self.proj.expect(name, rows, p)
    }

    /// `out = φ_X(x)` (`out.len() = p`, `x.len() = d`).
    ///
    /// Cost: `2·d + D·d + 2D·p` multiply-adds and `D` cos/sin pairs.
    pub fn apply<S: Real>(&self, x: &[S], out: &mut [S]) {
        let d = self.input_dim().min(MAX_FEATURE_INPUT);
        let mut s = [S::ZERO; MAX_FEATURE_INPUT];
        for (i, (si, &xi)) in s.iter_mut().zip(x).take(d).enumerate() {
            *si = (xi - self.offset.get(i)) * self.inv_scale.get(i);
        }
        let s = &s[..d];
        out.iter_mut().for_each(|v| *v = S::ZERO);
        let n_freq = self.num_freqs();
        let r = S::ONE / S::from_f64(n_freq as f64).sqrt();
        // A `match`, not a `let` chain: the core builds with its declared rust-version (1.85),
        // and `let` chains are stable only from 1.88.
        match (self.freqs.storage, self.proj.storage) {
            (Storage::F64(freqs), Storage::F64(proj))
                if freqs.len() == self.freqs.len() && proj.len() == self.proj.len() =>
            {
                apply_f64(
                    s,
                    freqs,
                    proj,
                    n_freq,
                    self.freqs.cols,
                    self.proj.cols,
                    r,
                    out,
                )
            }
            _ => self.accumulate(s, r, out),
        }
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

/// [`FeatureMapRef::apply`]'s loop over frequencies for weights in host `f64` memory (the
/// trainer's maps): the very operations of the generic loop, in the same order, so the same
/// bits (tested), for tensors whose storage holds all their elements (a short one takes the
/// generic loop), with the rows sliced once per frequency instead of matched per element
/// kind in every row kernel — the features are most of the host filter's time.
#[allow(clippy::too_many_arguments)]
fn apply_f64<S: Real>(
    s: &[S],
    freqs: &[f64],
    proj: &[f64],
    n_freq: usize,
    freq_cols: usize,
    p: usize,
    r: S,
    out: &mut [S],
) {
    fn row(data: &[f64], r: usize, cols: usize, n: usize) -> &[f64] {
        let start = r.saturating_mul(cols);
        data.get(start..start.saturating_add(n)).unwrap_or(&[])
    }
    let n = s.len().min(freq_cols);
    for j in 0..n_freq {
        // u_j = ω_jᵀ s
        let mut u = S::ZERO;
        for (&sc, &w) in s.iter().zip(row(freqs, j, freq_cols, n)) {
            u += sc * S::from_f64(w);
        }
        let (sin, cos) = u.sin_cos();
        // φ += D^{−1/2}·(cos(u_j)·U[j, :] + sin(u_j)·U[D+j, :]), element by element.
        let (a, b) = (cos * r, sin * r);
        let (uc, us) = (row(proj, j, p, p), row(proj, n_freq + j, p, p));
        for (o, (&wc, &ws)) in out.iter_mut().zip(uc.iter().zip(us)) {
            *o += a * S::from_f64(wc);
            *o += b * S::from_f64(ws);
        }
    }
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

    /// The f64 loop is a speed-up only: the same bits as the row kernels, in f64 and f32.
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
