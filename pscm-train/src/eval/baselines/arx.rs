//! Linear ARX: a direct multi-horizon ridge regression on past observations and actions.

use super::{selection_sets, standardized_windows, validation_score};
use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster};
use crate::fit::windows::Standardizer;
use crate::linalg::ridge;
use crate::linalg::rows::Rows;
use faer::{Mat, MatRef};

/// Linear ARX, direct multi-horizon: one ridge regression from
/// `[o_{i−lag}..o_{i−1} ; a_{i−lag}..a_{i−1} ; a_i..a_{i+k−1} ; 1]` to `[o_i..o_{i+k−1}]`, in
/// standardised units. Steps before the trajectory's start repeat o_0 and the mean action.
#[derive(Clone, Debug)]
pub struct Arx {
    std: Standardizer,
    lag: usize,
    k: usize,
    /// Chosen ridge λ.
    pub lambda: f64,
    w: Mat<f64>,
}

/// Lags and ridge strengths ARX chooses among on validation.
pub const ARX_LAGS: [usize; 6] = [1, 2, 3, 5, 10, 20];
/// Ridge strengths ARX chooses among on validation.
pub const ARX_LAMBDAS: [f64; 9] = [1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0];

impl Arx {
    /// Length of a regressor row: `lag·(d_o + d_a)` past, `k·d_a` future actions, 1.
    pub(crate) fn regressor_dim(d_o: usize, d_a: usize, lag: usize, k: usize) -> usize {
        lag * (d_o + d_a) + k * d_a + 1
    }

    /// The regressor row of window i, written into `out`.
    pub(crate) fn regressors(
        std_o: &[f64],
        std_a: &[f64],
        d_o: usize,
        d_a: usize,
        lag: usize,
        k: usize,
        i: usize,
        out: &mut [f64],
    ) {
        let mut c = 0;
        for s in 0..lag {
            let t = (i + s) as isize - lag as isize;
            let t = t.max(0) as usize;
            out[c..c + d_o].copy_from_slice(&std_o[t * d_o..(t + 1) * d_o]);
            c += d_o;
        }
        for s in 0..lag {
            let t = (i + s) as isize - lag as isize;
            if t < 0 {
                out[c..c + d_a].iter_mut().for_each(|x| *x = 0.0);
            } else {
                let t = t as usize;
                out[c..c + d_a].copy_from_slice(&std_a[t * d_a..(t + 1) * d_a]);
            }
            c += d_a;
        }
        out[c..c + k * d_a].copy_from_slice(&std_a[i * d_a..(i + k) * d_a]);
        out[c + k * d_a] = 1.0;
    }

    /// Fits with a given lag and λ on every window t ≥ lag of the training trajectories.
    pub fn fit_with(
        train: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        lag: usize,
        lambda: f64,
    ) -> Result<Arx, crate::linalg::LinalgError> {
        let (std, data, idx) = standardized_windows(train, d_o, d_a, lag, k);
        let dim = Self::regressor_dim(d_o, d_a, lag, k);
        let x = Rows::from_fn(dim, idx.len(), |r, out| {
            let (j, i) = idx[r];
            Self::regressors(&data[j].0, &data[j].1, d_o, d_a, lag, k, i, out)
        });
        let y = Rows::from_fn(k * d_o, idx.len(), |r, out| {
            let (j, i) = idx[r];
            out.copy_from_slice(&data[j].0[i * d_o..(i + k) * d_o]);
        });
        let w = ridge(&x, &y, lambda, "ARX")?;
        Ok(Arx {
            std,
            lag,
            k,
            lambda,
            w,
        })
    }

    /// Chooses lag and λ by mean validation MSE over horizons, then refits on `train`.
    /// Without validation trajectories, the last fifth of the training set validates.
    pub fn fit(
        train: &[&Trajectory],
        val: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        max_lag: usize,
    ) -> Result<Arx, crate::linalg::LinalgError> {
        let Some((fit_set, val_set)) = selection_sets(train, val) else {
            return Self::fit_with(train, d_o, d_a, k, max_lag.min(10), 1e-3);
        };
        let mut best: Option<(f64, usize, f64)> = None;
        for &lag in ARX_LAGS.iter().filter(|&&l| l <= max_lag.max(1)) {
            for &lambda in &ARX_LAMBDAS {
                let m = Self::fit_with(&fit_set, d_o, d_a, k, lag, lambda)?;
                // No `let` chain: the crates build with their rust-version, 1.85.
                if let Some(score) = validation_score(&m, &fit_set, &val_set, d_o, k)
                    .filter(|&s| best.is_none_or(|(b, _, _)| s < b))
                {
                    best = Some((score, lag, lambda));
                }
            }
        }
        let (_, lag, lambda) = best.unwrap_or((0.0, max_lag.min(10), 1e-3));
        Self::fit_with(train, d_o, d_a, k, lag, lambda)
    }

    /// The chosen lag.
    pub fn lag(&self) -> usize {
        self.lag
    }
}

impl Forecaster for Arx {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        direct_forecasts(
            &self.std,
            self.lag,
            self.k,
            self.w.as_ref(),
            traj,
            burn_in,
            visit,
            &|x, out| out.copy_from_slice(x),
        )
    }
}

/// The forecast loop of a direct multi-horizon regression on the ARX regressors x_i (lag
/// `lag`): at every window `ô = Wᵀψ(x_i)` in standardised units, turned back into raw ones.
/// `features` writes ψ(x) (of length `W.nrows()`); ARX's is the identity.
pub(crate) fn direct_forecasts(
    std: &Standardizer,
    lag: usize,
    k: usize,
    w: MatRef<'_, f64>,
    traj: &Trajectory,
    burn_in: usize,
    visit: &mut dyn FnMut(usize, &[f64]),
    features: &dyn Fn(&[f64], &mut [f64]),
) -> Result<(), EvalError> {
    let (d_o, d_a) = (std.obs_mean.len(), std.act_mean.len());
    let (o, a) = std.apply(traj);
    let mut x = vec![0.0; Arx::regressor_dim(d_o, d_a, lag, k)];
    let mut psi = vec![0.0; w.nrows()];
    let mut y = vec![0.0; k * d_o];
    for i in burn_in.max(1)..=traj.len(d_o).saturating_sub(k) {
        Arx::regressors(&o, &a, d_o, d_a, lag, k, i, &mut x);
        features(&x, &mut psi);
        crate::linalg::apply_t(w, &psi, &mut y);
        std.obs_to_raw(&mut y);
        visit(i, &y);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::protocol::Protocol;

    /// On a noiseless linear system o_t = 0.8·o_{t−1} + 0.5·a_t, ARX is exact at every horizon.
    #[test]
    fn arx_is_exact_on_a_linear_system() {
        let trajs = crate::eval::baselines::driven(0, 6, 80, 1.0, |_, act| {
            let mut o = 0.3;
            act.iter()
                .map(|a| {
                    o = 0.8 * o + 0.5 * a;
                    o
                })
                .collect()
        });
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let arx = Arx::fit(&refs[..4], &refs[4..5], 1, 1, 5, 20).unwrap();
        let p = Protocol::from_training(&refs[..4], 1, 5);
        let mse = p.mse(&arx, &refs[5..]).unwrap();
        assert!(
            mse.iter().all(|m| *m < 1e-6),
            "{mse:?} (lag {}, λ {})",
            arx.lag(),
            arx.lambda
        );
    }
}
