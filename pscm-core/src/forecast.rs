//! The k-step forecast (docs/algorithm.md §6):
//! `[ô_t..ô_{t+k−1}] = reshape(W_hᵀ(q_t ⊗ φ_fa(ā_t)) + W_linᵀ x_t, k×d_o)`, from a state that
//! has not yet seen `o_t`, given the planned actions `ā_t = [a_t..a_{t+k−1}]` (time-major);
//! the second term is the linear path's ([`crate::linear`]), if the model has one.

use crate::filter::check_input;
use crate::{Error, ModelRef, Real, State};

/// Writes the forecast of `o_t..o_{t+k−1}` (time-major, `k·d_o` values, original units,
/// clamped to the training range) into `out`. `future_actions` holds `k·d_a` values,
/// time-major. Needs no scratch beyond a `P`-vector on the stack.
pub fn forecast<S: Real, const P: usize, const W: usize, const H: usize>(
    model: &ModelRef<'_>,
    state: &State<S, P, W, H>,
    future_actions: &[S],
    out: &mut [S],
) -> Result<(), Error> {
    let d = model.dims();
    let m = &model.parts;
    check_input("future_actions", future_actions, d.k * d.d_a)?;
    let n_out = d.k * d.d_o;
    if out.len() != n_out {
        return Err(Error::InputLength {
            input: "forecast output",
            expected: n_out,
            found: out.len(),
        });
    }
    let q = state.as_slice();
    if q.len() != d.p {
        return Err(Error::InputLength {
            input: "state",
            expected: d.p,
            found: q.len(),
        });
    }
    if d.p_fa > P {
        return Err(Error::Capacity {
            what: "p_fa",
            needed: d.p_fa,
            available: P,
        });
    }
    let mut psi = [S::ZERO; P];
    let psi_a = &mut psi[..d.p_fa];
    m.fut_act_map.apply(future_actions, psi_a);

    // ô = Σ_{s,j} q_s·ψa_j·W_h[(s, j), :]: every row of W_h in order, its coefficient
    // q_s·ψa_j made as the block kernel reaches it; a q15 blob stores W_h output-major
    // (BLOB.md "q15", flag bit 5), each output one integer dot with the coefficients
    out.iter_mut().for_each(|x| *x = S::ZERO);
    let psi_a = &*psi_a;
    let coeffs = q
        .iter()
        .flat_map(|&qs| psi_a.iter().map(move |&pa| qs * pa));
    if !m.w_h.q15_dot_rows_from(0, coeffs.clone(), out) {
        m.w_h.axpy_rows_from(0, 1, coeffs, out);
    }
    // ô += W_linᵀ x_t, the linear path's part (crate::linear)
    let history_len = crate::linear::model_history_len(model);
    if history_len > H {
        out.iter_mut().for_each(|x| *x = S::ZERO);
        return Err(Error::Capacity {
            what: "linear path history",
            needed: history_len,
            available: H,
        });
    }
    crate::linear::add_forecast(model, state.history(model), future_actions, out);
    // Extreme planned actions or states can overflow the products: never return such a
    // forecast as a number.
    if let Some(index) = out.iter().position(|y| !y.is_finite()) {
        out.iter_mut().for_each(|x| *x = S::ZERO);
        return Err(Error::NonFinite {
            input: "forecast",
            index,
        });
    }
    // Back to original units, clamped to the training range of each coordinate.
    for (idx, y) in out.iter_mut().enumerate() {
        let i = idx % d.d_o;
        let v = *y * m.obs_scale.get::<S>(i) + m.obs_mean.get::<S>(i);
        let (lo, hi) = (m.obs_min.get::<S>(i), m.obs_max.get::<S>(i));
        *y = if v < lo {
            lo
        } else if v > hi {
            hi
        } else {
            v
        };
    }
    Ok(())
}
