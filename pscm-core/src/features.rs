//! Projected random Fourier features, `φ_X(x) = U_Xᵀ z(x)` (ALGORITHM.md §2).
//!
//! `z(x) = D^{−1/2}·[cos(V_Xᵀs) ; sin(V_Xᵀs)]` with `s` the standardised input
//! `s_i = (x_i − offset_i)·inv_scale_i`; it approximates the Gaussian kernel
//! `exp(−‖s−s'‖²/2σ_X²)` when the frequencies are drawn from `N(0, 1/σ_X²)`. The projection
//! `U_X` (2D×p) keeps the top-p left singular vectors of the training features.
//! `z` is never stored: each frequency's cos/sin is folded into `φ` as soon as it is computed.

use crate::{Error, Real, Tensor};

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
        for j in 0..n_freq {
            // u_j = ω_jᵀ s;  φ += D^{−1/2}·(cos(u_j)·U[j, :] + sin(u_j)·U[D+j, :])
            let u = self.freqs.dot_row(j, 0, s);
            let (sin, cos) = u.sin_cos();
            self.proj.axpy_row(j, cos * r, out);
            self.proj.axpy_row(n_freq + j, sin * r, out);
        }
    }
}
