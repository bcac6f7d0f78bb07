//! The bilinear filter: a second state update beside kernel Bayes rule, the normalised
//! multiplicative update of predictive state recurrent networks (PSRNN, Downey et al.,
//! NIPS 2017), for controlled systems, in a factorised (CP) form sized for flash:
//!
//! `z = (U_qᵀq_t) ⊙ (U_oᵀφ_o(o_t)) ⊙ (U_aᵀφ_a(a_t)) ∈ R^R`, `v = U_outᵀz ∈ R^p`,
//! `q_{t+1} = ρ·v/‖v‖`,
//!
//! a rank-R decomposition of the tensor `W` of `q_{t+1} ∝ W ×₁ q_t ×₂ φ_o ×₃ φ_a`, with
//! `U_q: p×R`, `U_o: p_o×R`, `U_a: p_a×R`, `U_out: R×p` and the radius ρ (the mean norm of
//! the two-stage fit's states, which it is fitted to; docs/algorithm.md §5b). No p×p solve
//! a step: `R·(p + p_o + p_a) + R·p` multiply-adds, one square root and p divisions. A model
//! with this filter has none of the kernel-Bayes-rule tensors (`p_fo = p_ξo = p_ξa = p_oo =
//! 0`, those tensors empty);
//! the features, the forecast and the linear path are the same as the other filter's.

use crate::{Dims, Error, Real, Storage, Tensor};

/// The most factors a bilinear filter may have.
#[doc(hidden)]
pub const MAX_RANK: usize = 4096;

/// The bilinear filter's parameters (`ModelParts::bilinear`, [`crate::ModelRef::bilinear`]).
/// Each factor is its `input × output` matrix, or stored as Q15 (the integer path) its
/// transpose, `output × input` with one scale per output (BLOB.md "q15"): each output of
/// the factor's product is then one integer dot over a contiguous row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BilinearRef<'a> {
    /// Rank R: the number of factors.
    pub rank: usize,
    /// `U_q` (`p × R`): the state's factor.
    pub u_q: Tensor<'a>,
    /// `U_o` (`p_o × R`): the observation features' factor.
    pub u_o: Tensor<'a>,
    /// `U_a` (`p_a × R`): the action features' factor.
    pub u_a: Tensor<'a>,
    /// `U_out` (`R × p`): the factors back to the state.
    pub u_out: Tensor<'a>,
    /// The radius ρ of the normalised state, `‖q_{t+1}‖ = ρ`.
    pub radius: f64,
}

impl BilinearRef<'_> {
    /// Checks the rank, every factor's shape and finiteness, and ρ > 0; and that the model
    /// has none of the dimensions only kernel Bayes rule uses (`p_fo`, `p_ξo`, `p_ξa`,
    /// `p_oo` zero).
    pub fn validate(&self, d: &Dims) -> Result<(), Error> {
        if self.rank == 0 || self.rank > MAX_RANK {
            return Err(Error::Capacity {
                what: "bilinear filter rank (1 to 4096)",
                needed: self.rank,
                available: MAX_RANK,
            });
        }
        for (name, v) in [
            ("p_fo", d.p_fo),
            ("p_xo", d.p_xo),
            ("p_xa", d.p_xa),
            ("p_oo", d.p_oo),
        ] {
            if v != 0 {
                return Err(Error::Dimension {
                    tensor: name,
                    expected: 0,
                    found: v,
                });
            }
        }
        let r = self.rank;
        check_factor(&self.u_q, "bilinear u_q", d.p, r)?;
        check_factor(&self.u_o, "bilinear u_o", d.p_o, r)?;
        check_factor(&self.u_a, "bilinear u_a", d.p_a, r)?;
        check_factor(&self.u_out, "bilinear u_out", r, d.p)?;
        if !(self.radius.is_finite() && self.radius > 0.0) {
            return Err(Error::InvalidParameter {
                name: "bilinear radius",
            });
        }
        Ok(())
    }

    /// Scratch elements of one step past φa and φo: z, one factor's product and q'.
    pub const fn update_scratch(&self, d: &Dims) -> usize {
        self.rank.saturating_mul(2).saturating_add(d.p)
    }

    /// Multiply-adds of one update (the features' aside): the three factors and `U_out`,
    /// the products of z and the normalisation's squares and scalings.
    pub const fn multiply_adds(&self, d: &Dims) -> usize {
        let r = self.rank;
        r.saturating_mul(d.p + d.p_o + d.p_a + d.p)
            .saturating_add(2 * r)
            .saturating_add(2 * d.p)
    }

    /// Stored bytes of the four factors.
    pub fn stored_bytes(&self) -> usize {
        [self.u_q, self.u_o, self.u_a, self.u_out]
            .iter()
            .map(Tensor::stored_bytes)
            .sum()
    }

    /// `q_store[..p] ← ρ·v/‖v‖`, `v = U_outᵀ((U_qᵀq) ⊙ (U_oᵀφo) ⊙ (U_aᵀφa))`, with
    /// `scratch` of [`BilinearRef::update_scratch`] elements. On error (`v = 0`, or a
    /// non-finite result) `q_store` is left as it was.
    pub(crate) fn update<S: Real>(
        &self,
        d: &Dims,
        q_store: &mut [S],
        scratch: &mut [S],
        phi_a: &[S],
        phi_o: &[S],
    ) -> Result<(), Error> {
        let r = self.rank;
        let (z, rest) = scratch.split_at_mut(r);
        let (factor, rest) = rest.split_at_mut(r);
        let q_next = &mut rest[..d.p];
        // z = U_qᵀq
        product(&self.u_q, &q_store[..d.p], z);
        // z ⊙= U_oᵀφo, then z ⊙= U_aᵀφa
        for (u, phi) in [(&self.u_o, phi_o), (&self.u_a, phi_a)] {
            product(u, phi, factor);
            for (x, &f) in z.iter_mut().zip(factor.iter()) {
                *x *= f;
            }
        }
        // v = U_outᵀz
        product(&self.u_out, z, q_next);
        // q' = ρ·v/‖v‖
        let mut norm2 = S::ZERO;
        for &x in q_next.iter() {
            norm2 += x * x;
        }
        let norm = norm2.sqrt();
        if !(norm.is_finite() && norm > S::ZERO) {
            return Err(Error::Diverged);
        }
        let f = S::from_f64(self.radius) / norm;
        q_next.iter_mut().for_each(|x| *x *= f);
        if crate::real::first_non_finite(q_next).is_some() {
            return Err(Error::Diverged);
        }
        q_store[..d.p].copy_from_slice(q_next);
        Ok(())
    }
}

/// Checks a factor's shape: `input × output`, or its transpose when stored as Q15.
fn check_factor(
    u: &Tensor<'_>,
    name: &'static str,
    input: usize,
    output: usize,
) -> Result<(), Error> {
    match u.storage {
        Storage::Q15 { .. } => u.check_shape(name, output, input),
        _ => u.check_shape(name, input, output),
    }
}

/// `out = Uᵀx` for a factor `U` (`input × output`): the rows of `U` scaled by `x` and summed
/// ([`Tensor::axpy_rows`]), or for a Q15 factor, stored transposed, each output's dot with
/// `x` ([`Tensor::dot_rows`]: `x` quantised once, each sum in integers over a contiguous row).
fn product<S: Real>(u: &Tensor<'_>, x: &[S], out: &mut [S]) {
    match u.storage {
        Storage::Q15 { .. } => u.dot_rows(0, x, out),
        _ => {
            out.iter_mut().for_each(|o| *o = S::ZERO);
            u.axpy_rows(0, x, out);
        }
    }
}
