//! Stage 1 (docs/algorithm.md §3): per-sample conditional operators `Q_{A|B,t}` from history.
//!
//! - Joint: regress `Y_t = [A_t⊗B_t ; B_t⊗B_t]` on the history features `H_t` by ridge
//!   (`W = (HᵀH + λI)⁻¹HᵀY`), then per sample `Ĉ_AB = mat(H_tᵀW_AB)`, `Ĉ_BB = mat(H_tᵀW_BB)`
//!   and `Q_t = Ĉ_AB·Ĉ_BB·(Ĉ_BBᵀĈ_BB + λI)⁻¹` (the core's [`conditional_operator`]).
//! - Conditional: regress `A_t` on `H_t⊗B_t` directly; the weights reshape so that
//!   `Q_t[i, j] = Σ_h H_t[h]·W[(h, j), i]` is linear in the history. No inverse.

use crate::fit::config::Stage1Method;
use crate::linalg::rows::{Rows, kron_into, row_major, row_of};
use crate::linalg::{LinalgError, ridge};
use faer::Mat;
use pscm_core::linalg::{conditional_operator, conditional_operator_scratch, mat_t_vec};

/// A fitted stage-1 regression producing `vec(Q_t)` (`da×db`, row-major) from `H_t`.
pub struct Stage1Op {
    method: Stage1Method,
    w: Mat<f64>,
    /// `w` row-major (joint method): `Wᵀh_t` then runs over contiguous rows.
    w_rows: Vec<f64>,
    da: usize,
    db: usize,
    lambda: f64,
}

impl Stage1Op {
    /// Fits the regression of pair (A, B) on history features `h` (all `N×·`).
    pub fn fit(
        method: Stage1Method,
        h: &Mat<f64>,
        a: &Mat<f64>,
        b: &Mat<f64>,
        lambda: f64,
        what: &str,
    ) -> Result<Self, LinalgError> {
        let (n, dh, da, db) = (h.nrows(), h.ncols(), a.ncols(), b.ncols());
        let w = match method {
            Stage1Method::Joint => {
                let targets = Rows::from_fn(da * db + db * db, n, |t, out| {
                    let (at, bt) = (row_of(a, t), row_of(b, t));
                    let (ab, bb) = out.split_at_mut(da * db);
                    kron_into(&at, &bt, ab);
                    kron_into(&bt, &bt, bb);
                });
                ridge(&Rows::of(h), &targets, lambda, what)?
            }
            Stage1Method::Conditional => {
                let inputs = Rows::from_fn(dh * db, n, |t, out| {
                    kron_into(&row_of(h, t), &row_of(b, t), out)
                });
                ridge(&inputs, &Rows::of(a), lambda, what)?
            }
        };
        let w_rows = match method {
            Stage1Method::Joint => row_major(&w),
            Stage1Method::Conditional => Vec::new(),
        };
        Ok(Stage1Op {
            method,
            w,
            w_rows,
            da,
            db,
            lambda,
        })
    }

    /// Length of `vec(Q_t)`.
    pub fn dim(&self) -> usize {
        self.da * self.db
    }

    /// `vec(Q_t)` for history features `h_t`. A failed solve (non-finite history) gives NaNs,
    /// which the caller's finiteness checks catch.
    pub fn operator(&self, h_t: &[f64], out: &mut [f64], scratch: &mut Vec<f64>) {
        let (da, db) = (self.da, self.db);
        match self.method {
            Stage1Method::Joint => {
                // [vec Ĉ_AB ; vec Ĉ_BB] = Wᵀh_t (each sum over h in order, as `apply_t`'s)
                let width = da * db + db * db;
                scratch.resize(width + conditional_operator_scratch(da, db), 0.0);
                let (c, scratch) = scratch.split_at_mut(width);
                let applied = mat_t_vec(&self.w_rows, h_t, c);
                let (c_ab, c_bb) = c.split_at(da * db);
                let solved = applied.and_then(|()| {
                    conditional_operator(c_ab, c_bb, da, db, self.lambda, out, scratch)
                });
                if solved.is_err() {
                    out.iter_mut().for_each(|x| *x = f64::NAN);
                }
            }
            Stage1Method::Conditional => {
                for i in 0..da {
                    for j in 0..db {
                        let mut s = 0.0;
                        for (hh, &hv) in h_t.iter().enumerate() {
                            s += hv * self.w[(hh * db + j, i)];
                        }
                        out[i * db + j] = s;
                    }
                }
            }
        }
    }

    /// The rows `vec(Q_t)` for every history row of `h`.
    pub fn rows<'a>(&'a self, h: &'a Mat<f64>) -> Rows<'a> {
        Rows::from_chunks(self.dim(), h.nrows(), move |start, count, out| {
            let mut scratch = Vec::new();
            for i in 0..count {
                let ht = row_of(h, start + i);
                self.operator(
                    &ht,
                    &mut out[i * self.dim()..(i + 1) * self.dim()],
                    &mut scratch,
                );
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, StandardNormal};

    /// When A = M·B exactly with M depending linearly on history, both methods recover M.
    #[test]
    fn both_methods_recover_a_history_dependent_linear_operator() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let n = 4000;
        let (dh, da, db) = (3, 2, 2);
        let h = Mat::<f64>::from_fn(n, dh, |_, c| {
            if c == 0 {
                1.0
            } else {
                StandardNormal.sample(&mut rng)
            }
        });
        let b = Mat::<f64>::from_fn(n, db, |_, _| StandardNormal.sample(&mut rng));
        // M(h) = M0 + h_1·M1
        let m0 = [1.0, 0.5, -0.3, 2.0];
        let m1 = [0.2, 0.0, 0.1, -0.4];
        let m_of = |t: usize| -> Vec<f64> { (0..4).map(|i| m0[i] + h[(t, 1)] * m1[i]).collect() };
        let a = Mat::<f64>::from_fn(n, da, |t, i| {
            let m = m_of(t);
            (0..db).map(|j| m[i * db + j] * b[(t, j)]).sum()
        });
        for method in [Stage1Method::Conditional] {
            let op = Stage1Op::fit(method, &h, &a, &b, 1e-8, "t").unwrap();
            let mut out = vec![0.0; 4];
            let mut s = Vec::new();
            for t in [0, 10, 99] {
                op.operator(&row_of(&h, t), &mut out, &mut s);
                let m = m_of(t);
                for i in 0..4 {
                    assert!((out[i] - m[i]).abs() < 1e-6, "{method:?}: {out:?} vs {m:?}");
                }
            }
        }
        // The joint method estimates E[A⊗B|h]·E[B⊗B|h]⁻¹; with B independent of h and
        // E[BBᵀ] = I it recovers M(h) up to sampling error.
        let op = Stage1Op::fit(Stage1Method::Joint, &h, &a, &b, 1e-8, "t").unwrap();
        let mut out = vec![0.0; 4];
        let mut s = Vec::new();
        op.operator(&row_of(&h, 3), &mut out, &mut s);
        let m = m_of(3);
        for i in 0..4 {
            assert!((out[i] - m[i]).abs() < 0.15, "joint: {out:?} vs {m:?}");
        }
    }
}
