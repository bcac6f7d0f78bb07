//! The linear path beside the state: a direct linear
//! predictor of the forecast window from the last `L` (observation, action) pairs and the
//! planned actions, in ARX's form, to which the PSCM adds its forecast of what it leaves,
//!
//! `ô_std = W_linᵀ x_t + W_hᵀ(q_t ⊗ φ_fa(ā_t))`,
//! `x_t = [z(o_{t−L}), z(a_{t−L}), …, z(o_{t−1}), z(a_{t−1}), z(a_t), …, z(a_{t+k−1}), 1]`,
//!
//! where `z` standardises each coordinate as the feature maps do,
//! `z(o) = (o − offset_o)·inv_scale_o` and `z(a) = (a − offset_a)·inv_scale_a` (the offsets
//! and inverse scales of `φ_o` and `φ_a`). Before the first step the history holds zeros (the
//! training mean). The predictive state's update is unchanged; the history rides in the
//! [`crate::State`], its capacity `H` in the state's type.

use crate::{Dims, Error, ModelRef, Real, Tensor};

/// The most lags a linear path may have (far beyond ARX's longest, 20).
pub const MAX_LAGS: usize = 256;

/// The linear path's parameters: its lags `L` and `W_lin`, an `(L·(d_o+d_a) + k·d_a + 1) ×
/// k·d_o` matrix (rows: the history pairs oldest first, the planned actions, the constant;
/// outputs in standardised units, as `W_h`'s).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LinearRef<'a> {
    /// Lags `L` (≥ 1).
    pub lags: usize,
    /// `W_lin`.
    pub w: Tensor<'a>,
}

impl LinearRef<'_> {
    /// Rows of `W_lin`: `L·(d_o + d_a)` history, `k·d_a` planned actions, 1 constant.
    pub fn regressor_dim(d: &Dims, lags: usize) -> usize {
        history_len(d, lags)
            .saturating_add(d.k.saturating_mul(d.d_a))
            .saturating_add(1)
    }

    /// Checks the lags and the shape and finiteness of `W_lin`.
    pub fn validate(&self, d: &Dims) -> Result<(), Error> {
        if self.lags == 0 || self.lags > MAX_LAGS {
            return Err(Error::Capacity {
                what: "linear path lags (1 to 256)",
                needed: self.lags,
                available: MAX_LAGS,
            });
        }
        self.w.expect(
            "w_lin",
            Self::regressor_dim(d, self.lags),
            d.k.saturating_mul(d.d_o),
        )
    }
}

/// Elements of the history of a linear path with `lags` lags: `lags·(d_o + d_a)`.
pub const fn history_len(d: &Dims, lags: usize) -> usize {
    lags.saturating_mul(d.d_o.saturating_add(d.d_a))
}

/// Elements of the history `model` keeps (0 without a linear path).
pub fn model_history_len(model: &ModelRef<'_>) -> usize {
    model
        .parts()
        .linear
        .as_ref()
        .map_or(0, |l| history_len(&model.dims(), l.lags))
}

/// Shifts `history` (length [`model_history_len`]) by one pair and appends
/// `[z(obs), z(action)]`: what [`crate::step`] does after an update.
pub fn push<S: Real>(model: &ModelRef<'_>, history: &mut [S], action: &[S], obs: &[S]) {
    let d = model.dims();
    let m = model.parts();
    let pair = d.d_o + d.d_a;
    if history.len() < pair {
        return;
    }
    history.copy_within(pair.., 0);
    let n = history.len();
    let newest = &mut history[n - pair..];
    let (o_slot, a_slot) = newest.split_at_mut(d.d_o);
    for (i, (z, &x)) in o_slot.iter_mut().zip(obs).enumerate() {
        *z = (x - m.obs_map.offset.get(i)) * m.obs_map.inv_scale.get(i);
    }
    for (i, (z, &x)) in a_slot.iter_mut().zip(action).enumerate() {
        *z = (x - m.act_map.offset.get(i)) * m.act_map.inv_scale.get(i);
    }
}

/// `out += W_linᵀ x_t` (standardised units) for the history and the planned actions
/// `ā_t` (`k·d_a`, time-major); nothing without a linear path.
///
/// Cost: `(L·(d_o+d_a) + k·d_a + 1)·k·d_o` multiply-adds.
pub fn add_forecast<S: Real>(
    model: &ModelRef<'_>,
    history: &[S],
    future_actions: &[S],
    out: &mut [S],
) {
    let Some(lin) = model.parts().linear.as_ref() else {
        return;
    };
    let d = model.dims();
    let m = model.parts();
    let mut row = 0;
    for &x in history {
        lin.w.axpy_row(row, x, out);
        row += 1;
    }
    for (j, &a) in future_actions.iter().enumerate() {
        let i = j % d.d_a.max(1);
        let z = (a - m.act_map.offset.get(i)) * m.act_map.inv_scale.get(i);
        lin.w.axpy_row(row, z, out);
        row += 1;
    }
    lin.w.axpy_row(row, S::ONE, out);
}
