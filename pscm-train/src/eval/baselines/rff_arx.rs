//! Kernel ARX: the ARX regressors (past observations and actions, future actions) mapped
//! through random Fourier features of a Gaussian kernel, plus the linear regressors
//! themselves, then one direct multi-horizon ridge regression to `[o_i..o_{i+k−1}]`.
//!
//! `ψ(x) = [D^{−1/2}·cos(Ωx) ; D^{−1/2}·sin(Ωx) ; x ; 1]`, `Ω` (D×d) with rows ~ N(0, σ⁻²I),
//! σ by the median trick over training regressors; `ô = Wᵀψ(x)`. The linear part keeps the
//! baseline at least as good as ARX where the system is nearly linear.

use super::arx::{Arx, direct_forecasts};
use super::{ARX_LAGS, selection_sets, standardized_windows, validation_score};
use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster};
use crate::fit::features::{bandwidth, frequencies};
use crate::fit::windows::Standardizer;
use crate::linalg::rows::Rows;
use crate::linalg::{LinalgError, normal_equations, solve_ridge};
use faer::Mat;

/// Ridge strengths RFF-ARX chooses among on validation.
pub const RFF_ARX_LAMBDAS: [f64; 6] = [1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0];

/// Stream of the RFF-ARX frequencies in the core's generator (distinct from the PSCM maps).
const STREAM: u64 = 0x4152_5846; // "ARXF"

/// A fitted kernel ARX forecaster.
#[derive(Clone, Debug)]
pub struct RffArx {
    std: Standardizer,
    lag: usize,
    k: usize,
    num_freqs: usize,
    /// Frequencies `Ω`, `D×d` row-major, already divided by σ.
    freqs: Vec<f64>,
    /// Kernel bandwidth σ.
    pub sigma: f64,
    /// Chosen ridge λ.
    pub lambda: f64,
    w: Mat<f64>,
}

/// What a fit at one lag shares across the ridge strengths: the normal equations.
struct Normal {
    std: Standardizer,
    sigma: f64,
    freqs: Vec<f64>,
    gram: Mat<f64>,
    cross: Mat<f64>,
}

impl RffArx {
    /// `ψ(x)` of one regressor row `x` (whose last entry is the intercept 1).
    fn features(freqs: &[f64], num_freqs: usize, x: &[f64], out: &mut [f64]) {
        let d = x.len() - 1;
        let r = 1.0 / (num_freqs as f64).sqrt();
        for j in 0..num_freqs {
            // u_j = ω_jᵀx
            let u: f64 = freqs[j * d..(j + 1) * d]
                .iter()
                .zip(&x[..d])
                .map(|(w, v)| w * v)
                .sum();
            let (sin, cos) = pscm_core::Real::sin_cos(u);
            out[j] = cos * r;
            out[num_freqs + j] = sin * r;
        }
        out[2 * num_freqs..].copy_from_slice(x);
    }

    fn normal_equations(
        train: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        lag: usize,
        num_freqs: usize,
        seed: u64,
    ) -> Normal {
        let (std, data, idx) = standardized_windows(train, d_o, d_a, lag, k);
        let dim = Arx::regressor_dim(d_o, d_a, lag, k);
        let regressors = |r: usize, out: &mut [f64]| {
            let (j, i) = idx[r];
            Arx::regressors(&data[j].0, &data[j].1, d_o, d_a, lag, k, i, out)
        };
        let x = Rows::from_fn(dim, idx.len(), regressors).collect();
        let sigma = bandwidth(x.subcols(0, dim - 1), 50.0, 2000, seed ^ STREAM);
        let freqs = frequencies(seed, STREAM, dim - 1, num_freqs, sigma);
        let (gram, cross) = {
            let psi = Rows::from_fn(2 * num_freqs + dim, idx.len(), |r, out| {
                let row: Vec<f64> = (0..dim).map(|c| x[(r, c)]).collect();
                Self::features(&freqs, num_freqs, &row, out)
            });
            let y = Rows::from_fn(k * d_o, idx.len(), |r, out| {
                let (j, i) = idx[r];
                out.copy_from_slice(&data[j].0[i * d_o..(i + k) * d_o]);
            });
            normal_equations(&psi, &y)
        };
        Normal {
            std,
            sigma,
            freqs,
            gram,
            cross,
        }
    }

    fn solve(
        n: &Normal,
        lag: usize,
        k: usize,
        num_freqs: usize,
        lambda: f64,
    ) -> Result<RffArx, LinalgError> {
        let w = solve_ridge(n.gram.clone(), n.cross.clone(), lambda, "RFF-ARX")?;
        Ok(RffArx {
            std: n.std.clone(),
            lag,
            k,
            num_freqs,
            freqs: n.freqs.clone(),
            sigma: n.sigma,
            lambda,
            w,
        })
    }

    /// Fits with a given lag, number of frequencies D and λ on the training trajectories.
    pub fn fit_with(
        train: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        lag: usize,
        num_freqs: usize,
        lambda: f64,
        seed: u64,
    ) -> Result<RffArx, LinalgError> {
        let n = Self::normal_equations(train, d_o, d_a, k, lag, num_freqs, seed);
        Self::solve(&n, lag, k, num_freqs, lambda)
    }

    /// Chooses lag (≤ `max_lag`) and λ by mean validation MSE over horizons, then refits on
    /// `train`; without validation trajectories the last fifth of training validates.
    pub fn fit(
        train: &[&Trajectory],
        val: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        max_lag: usize,
        num_freqs: usize,
        seed: u64,
    ) -> Result<RffArx, LinalgError> {
        let Some((fit_set, val_set)) = selection_sets(train, val) else {
            return Self::fit_with(train, d_o, d_a, k, max_lag.min(10), num_freqs, 1e-2, seed);
        };
        let mut best: Option<(f64, RffArx)> = None;
        for &lag in ARX_LAGS.iter().filter(|&&l| l <= max_lag.max(1)) {
            let n = Self::normal_equations(&fit_set, d_o, d_a, k, lag, num_freqs, seed);
            for &lambda in &RFF_ARX_LAMBDAS {
                let Ok(m) = Self::solve(&n, lag, k, num_freqs, lambda) else {
                    continue;
                };
                if let Some(score) = validation_score(&m, &fit_set, &val_set, d_o, k)
                    .filter(|&s| best.as_ref().is_none_or(|(b, _)| s < *b))
                {
                    best = Some((score, m));
                }
            }
        }
        let Some((_, m)) = best else {
            return Self::fit_with(train, d_o, d_a, k, max_lag.min(10), num_freqs, 1e-2, seed);
        };
        if val.is_empty() {
            Self::fit_with(train, d_o, d_a, k, m.lag, num_freqs, m.lambda, seed)
        } else {
            Ok(m)
        }
    }

    /// The chosen lag.
    pub fn lag(&self) -> usize {
        self.lag
    }
}

impl Forecaster for RffArx {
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
            &|x, psi| Self::features(&self.freqs, self.num_freqs, x, psi),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::protocol::Protocol;

    /// A static non-linearity o_t = sin(2·a_t) that ARX cannot represent and RFF-ARX can.
    #[test]
    fn rff_arx_fits_a_static_nonlinearity_that_arx_misses() {
        let trajs = crate::eval::baselines::driven(3, 6, 120, 1.5, |_, act| {
            act.iter().map(|a| (2.0 * a).sin() + 0.5 * a * a).collect()
        });
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let (train, val, test) = (&refs[..4], &refs[4..5], &refs[5..]);
        let p = Protocol::from_training(train, 1, 2);
        let rff = RffArx::fit(train, val, 1, 1, 2, 3, 300, 0).unwrap();
        let arx = Arx::fit(train, val, 1, 1, 2, 3).unwrap();
        let (e_rff, e_arx) = (p.mse(&rff, test).unwrap(), p.mse(&arx, test).unwrap());
        assert!(
            e_rff[0] < 0.1 * e_arx[0] && e_rff[0] < 5e-3,
            "rff {e_rff:?} arx {e_arx:?} (lag {}, λ {})",
            rff.lag(),
            rff.lambda
        );
    }
}
