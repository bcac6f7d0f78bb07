//! The linear path's fit ([`pscm_core::linear`]): a direct multi-horizon ridge regression,
//! ARX's form, from the last `L` standardised (observation, action) pairs, the standardised
//! planned actions and a constant to the standardised forecast window. It is fitted first;
//! the PSCM's horizon predictor is then fitted on what it leaves, and the refinement tunes
//! both together.
//!
//! The regressors are the core's, element for element: `z(x) = (x − offset)·inv_scale` with
//! the offsets and inverse scales of the model's observation and action maps, zeros before a
//! trajectory's first step (the history a fresh [`pscm_core::State`] holds).

use crate::data::Trajectory;
use crate::fit::features::FeatureMap;
use crate::linalg::rows::Rows;
use crate::linalg::{LinalgError, ridge};
use faer::Mat;

/// The shapes of a linear path: what a regressor row holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shape {
    /// Observation dimension.
    pub d_o: usize,
    /// Action dimension.
    pub d_a: usize,
    /// Horizon k.
    pub k: usize,
    /// Lags L.
    pub lags: usize,
}

impl Shape {
    /// Length of a regressor row: `L·(d_o + d_a) + k·d_a + 1`.
    pub fn dim(&self) -> usize {
        self.lags * (self.d_o + self.d_a) + self.k * self.d_a + 1
    }
}

/// The standardisation the regressors use: the model's observation and action maps'.
#[derive(Clone, Copy)]
pub struct Standardise<'a> {
    /// `φ_o` (offset, inverse scale of the observations).
    pub obs: &'a FeatureMap,
    /// `φ_a` (offset, inverse scale of the actions).
    pub act: &'a FeatureMap,
}

impl Standardise<'_> {
    /// `z(o)_i`.
    pub fn obs(&self, i: usize, x: f64) -> f64 {
        (x - self.obs.offset[i]) * self.obs.inv_scale[i]
    }

    fn act(&self, i: usize, x: f64) -> f64 {
        (x - self.act.offset[i]) * self.act.inv_scale[i]
    }
}

/// The regressor row `x_t` of step `t` of `traj` (as the filter sees it, `t + k ≤ T`) into
/// `out` (`shape.dim()`): the pairs `[z(o_s), z(a_s)]` for s = t−L..t−1 (zeros for s < 0),
/// then `z(a_t)..z(a_{t+k−1})`, then 1.
pub fn regressors(shape: Shape, z: Standardise<'_>, traj: &Trajectory, t: usize, out: &mut [f64]) {
    let Shape { d_o, d_a, k, lags } = shape;
    let mut c = 0;
    for back in (1..=lags).rev() {
        match t.checked_sub(back) {
            Some(s) => {
                for i in 0..d_o {
                    out[c + i] = z.obs(i, traj.obs[s * d_o + i]);
                }
                for i in 0..d_a {
                    out[c + d_o + i] = z.act(i, traj.act[s * d_a + i]);
                }
            }
            None => out[c..c + d_o + d_a].iter_mut().for_each(|x| *x = 0.0),
        }
        c += d_o + d_a;
    }
    for j in 0..k * d_a {
        out[c + j] = z.act(j % d_a, traj.act[t * d_a + j]);
    }
    out[c + k * d_a] = 1.0;
}

/// Fits `W_lin` (`shape.dim() × k·d_o`) by ridge regression of the standardised windows
/// `targets` (row r = the window of `windows[r] = (trajectory, t)`) on their regressors.
pub fn fit(
    shape: Shape,
    z: Standardise<'_>,
    trajs: &[&Trajectory],
    windows: &[(usize, usize)],
    targets: &Mat<f64>,
    lambda: f64,
) -> Result<Mat<f64>, LinalgError> {
    let x = Rows::from_fn(shape.dim(), windows.len(), |r, out| {
        let (i, t) = windows[r];
        regressors(shape, z, trajs[i], t, out)
    });
    ridge(&x, &Rows::of(targets), lambda, "linear path W_lin")
}

/// `targets − X·W_lin`: what the linear path leaves of each window, for the PSCM to fit.
pub fn residuals(
    shape: Shape,
    z: Standardise<'_>,
    trajs: &[&Trajectory],
    windows: &[(usize, usize)],
    targets: &Mat<f64>,
    w: &Mat<f64>,
) -> Mat<f64> {
    let x = Rows::from_fn(shape.dim(), windows.len(), |r, out| {
        let (i, t) = windows[r];
        regressors(shape, z, trajs[i], t, out)
    });
    let predicted = x.times(w.as_ref());
    targets - &predicted
}
