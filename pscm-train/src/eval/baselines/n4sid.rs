//! N4SID subspace identification (Van Overschee and De Moor 1994) of a linear state-space
//! model in innovation form, with its Kalman predictor and k-step simulation given the
//! planned actions. Order chosen on validation.
//!
//! Model (standardised units): `x_{t+1} = A x_t + B u_t + K e_t`, `o_t = C x_t + D u_t + e_t`
//! with `u_t = [a_t ; 1]`: the constant input carries the offsets that standardisation moves
//! into an otherwise linear system (without it an affine system of order n needs order n + 1).
//!
//! 1. At every t with a full past (length L) and future (length f = k) window: past
//!    `w_t = [o_{t−L}..o_{t−1} ; a_{t−L}..a_{t−1}]`, future actions `u_t = a_t..a_{t+f−1}`,
//!    future observations `y_t = o_t..o_{t+f−1}`. Ridge-regress `y_t ≈ L_wᵀw_t + L_uᵀu_t`;
//!    the oblique projection of the future outputs on the past along the future inputs is
//!    `O_t = L_wᵀw_t` (= Γ_f x_t, Γ_f the extended observability matrix).
//! 2. The state sequence spans the dominant row space of `O`: with `V_n` the top-n
//!    eigenvectors of `Σ_t O_t O_tᵀ`, `x_t = S⁻¹V_nᵀO_t` (S scales each state to unit variance).
//! 3. `[x_{t+1} ; o_t] ≈ [A B ; C D]·[x_t ; u_t]` by least squares over consecutive t; the
//!    residuals give the noise covariances Q = cov(w), R = cov(e), S = cov(w, e), and the
//!    Riccati recursion the Kalman gains.
//!
//! Forecast at i: Kalman-filter `x̂_{t+1} = A x̂_t + B a_t + K_t(o_t − C x̂_t − D a_t)` from
//! x̂_0 = 0 with prior covariance the identified states' covariance (time-varying gain K_t from
//! the noise covariances of the residuals) up to i, then `ô_{i+h} = C x_{i+h} + D a_{i+h}`, `x_{i+h+1} = A x_{i+h} + B a_{i+h}`.

use super::{selection_sets, standardized_windows, validation_score};
use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster};
use crate::fit::windows::Standardizer;
use crate::linalg::rows::Rows;
use crate::linalg::{LinalgError, ridge, top_eigenvectors};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};

/// Highest state dimension N4SID tries.
pub const N4SID_MAX_ORDER: usize = 20;

/// Relative ridge of the regressions (times the number of rows): numerical safety only.
const RIDGE: f64 = 1e-10;

/// A fitted N4SID model with its Kalman predictor.
#[derive(Clone, Debug)]
pub struct N4sid {
    std: Standardizer,
    k: usize,
    /// State dimension n.
    pub order: usize,
    a: Mat<f64>,
    b: Mat<f64>,
    c: Mat<f64>,
    d: Mat<f64>,
    /// Steady-state Kalman gain (stability check of the predictor).
    gain: Mat<f64>,
    /// Noise covariances cov(w), cov(e) (with the floor), cov(w, e).
    q: Mat<f64>,
    r: Mat<f64>,
    s: Mat<f64>,
    /// Covariance of the identified states: the filter's prior at t = 0.
    p0: Mat<f64>,
}

/// Step 1 and the eigen-decomposition of step 2, shared by every order.
struct Subspace {
    std: Standardizer,
    /// Standardised (observations, actions) of each training trajectory.
    data: Vec<(Vec<f64>, Vec<f64>)>,
    /// (trajectory, t) of every window.
    windows: Vec<(usize, usize)>,
    /// Oblique projections `O_t`, one row per window.
    proj: Mat<f64>,
    /// Eigenvectors of `OᵀO`, descending.
    basis: Mat<f64>,
}

impl Subspace {
    fn new(
        train: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        past: usize,
        f: usize,
    ) -> Result<Subspace, LinalgError> {
        let (std, data, windows) = standardized_windows(train, d_o, d_a, past, f);
        let dw = past * (d_o + d_a);
        let n_rows = windows.len();
        // x = [w_t ; u_t],  y = y_t
        let proj = {
            let x = Rows::from_fn(dw + f * d_a + 1, n_rows, |r, out| {
                let (j, t) = windows[r];
                let (o, a) = &data[j];
                out[..past * d_o].copy_from_slice(&o[(t - past) * d_o..t * d_o]);
                out[past * d_o..dw].copy_from_slice(&a[(t - past) * d_a..t * d_a]);
                out[dw..dw + f * d_a].copy_from_slice(&a[t * d_a..(t + f) * d_a]);
                // The constant input (see the module doc).
                out[dw + f * d_a] = 1.0;
            });
            let y = Rows::from_fn(f * d_o, n_rows, |r, out| {
                let (j, t) = windows[r];
                out.copy_from_slice(&data[j].0[t * d_o..(t + f) * d_o]);
            });
            let theta = ridge(&x, &y, RIDGE * n_rows as f64, "N4SID projection")?;
            // O_t = L_wᵀ w_t: the rows of [w_t] times the first dw rows of Θ.
            let xm = x.collect();
            xm.subcols(0, dw) * theta.subrows(0, dw)
        };
        let gram = proj.transpose() * &proj;
        let basis = top_eigenvectors(&gram, gram.nrows(), "N4SID")?;
        Ok(Subspace {
            std,
            data,
            windows,
            proj,
            basis,
        })
    }

    /// Fits A, B, C, D and K at order n.
    fn model(&self, n: usize, d_o: usize, d_a: usize, k: usize) -> Result<N4sid, LinalgError> {
        let rows = self.windows.len();
        // x_t = S⁻¹ V_nᵀ O_t, each state scaled to unit mean square.
        let mut states = &self.proj * self.basis.subcols(0, n);
        for c in 0..n {
            let ms = (0..rows).map(|r| states[(r, c)].powi(2)).sum::<f64>() / rows.max(1) as f64;
            let s = if ms > 1e-300 { ms.sqrt() } else { 1.0 };
            for r in 0..rows {
                states[(r, c)] /= s;
            }
        }
        // Consecutive windows of one trajectory: (row of t, row of t+1).
        let pairs: Vec<(usize, usize)> = (0..rows.saturating_sub(1))
            .filter(|&r| {
                self.windows[r].0 == self.windows[r + 1].0
                    && self.windows[r + 1].1 == self.windows[r].1 + 1
            })
            .map(|r| (r, r + 1))
            .collect();
        let regressor = |r: usize, out: &mut [f64]| {
            let (j, t) = self.windows[r];
            for c in 0..n {
                out[c] = states[(r, c)];
            }
            out[n..n + d_a].copy_from_slice(&self.data[j].1[t * d_a..(t + 1) * d_a]);
            out[n + d_a] = 1.0;
        };
        let target = |r: usize, r1: usize, out: &mut [f64]| {
            let (j, t) = self.windows[r];
            for c in 0..n {
                out[c] = states[(r1, c)];
            }
            out[n..].copy_from_slice(&self.data[j].0[t * d_o..(t + 1) * d_o]);
        };
        let x = Rows::from_fn(n + d_a + 1, pairs.len(), |i, out| {
            regressor(pairs[i].0, out)
        });
        let y = Rows::from_fn(n + d_o, pairs.len(), |i, out| {
            target(pairs[i].0, pairs[i].1, out)
        });
        let ridge_n = RIDGE * pairs.len() as f64;
        // Θ is (n+d_a+1)×(n+d_o) with [x_{t+1}; o_t] = Θᵀ[x_t; a_t; 1].
        let theta = ridge(&x, &y, ridge_n, "N4SID system matrices")?;
        let a = Mat::from_fn(n, n, |i, j| theta[(j, i)]);
        let b = Mat::from_fn(n, d_a + 1, |i, j| theta[(n + j, i)]);
        let c = Mat::from_fn(d_o, n, |i, j| theta[(j, n + i)]);
        let d = Mat::from_fn(d_o, d_a + 1, |i, j| theta[(n + j, n + i)]);
        // Residuals w_t (state), e_t (output) and their covariances Q, R, S.
        let (mut q, mut r, mut s) = (
            Mat::<f64>::zeros(n, n),
            Mat::<f64>::zeros(d_o, d_o),
            Mat::<f64>::zeros(n, d_o),
        );
        let (mut xr, mut yr) = (vec![0.0; n + d_a + 1], vec![0.0; n + d_o]);
        for &(r0, r1) in &pairs {
            regressor(r0, &mut xr);
            target(r0, r1, &mut yr);
            let res: Vec<f64> = (0..n + d_o)
                .map(|col| {
                    yr[col]
                        - (0..n + d_a + 1)
                            .map(|i| theta[(i, col)] * xr[i])
                            .sum::<f64>()
                })
                .collect();
            let (w, e) = res.split_at(n);
            for i in 0..n {
                for j in 0..n {
                    q[(i, j)] += w[i] * w[j];
                }
                for j in 0..d_o {
                    s[(i, j)] += w[i] * e[j];
                }
            }
            for i in 0..d_o {
                for j in 0..d_o {
                    r[(i, j)] += e[i] * e[j];
                }
            }
        }
        let count = pairs.len().max(1) as f64;
        let (mut q, mut r, s) = (q / count, r / count, s / count);
        for i in 0..n {
            q[(i, i)] += NOISE_FLOOR;
        }
        for i in 0..d_o {
            r[(i, i)] += NOISE_FLOOR;
        }
        let gain = kalman_gain(&a, &c, &q, &r, &s)?;
        let p0 = states.transpose() * &states / rows.max(1) as f64;
        Ok(N4sid {
            std: self.std.clone(),
            k,
            order: n,
            a,
            b,
            c,
            d,
            gain,
            q,
            r,
            s,
            p0,
        })
    }
}

/// Variance floor added to R and Q in standardised units, so that the Kalman recursion is
/// defined on noiseless data.
const NOISE_FLOOR: f64 = 1e-8;

/// One step of the Kalman recursion from prior covariance P: the gain
/// `K = (A P Cᵀ + S)(C P Cᵀ + R)⁻¹` and the next prior `A P Aᵀ + Q − K (A P Cᵀ + S)ᵀ`.
fn riccati_step(
    a: &Mat<f64>,
    c: &Mat<f64>,
    q: &Mat<f64>,
    r: &Mat<f64>,
    s: &Mat<f64>,
    p: &Mat<f64>,
) -> Result<(Mat<f64>, Mat<f64>), LinalgError> {
    let apc = a * p * c.transpose() + s;
    let cpc = c * p * c.transpose() + r;
    let llt = cpc
        .llt(Side::Lower)
        .map_err(|_| LinalgError::NotPositiveDefinite {
            what: "N4SID innovation covariance".into(),
        })?;
    // K = APCᵀ(CPCᵀ + R)⁻¹, computed as ((CPCᵀ + R)⁻¹ (APCᵀ)ᵀ)ᵀ.
    let gain = llt.solve(apc.transpose()).transpose().to_owned();
    let next = a * p * a.transpose() + q - &gain * apc.transpose();
    Ok((gain, next))
}

/// Steady-state Kalman gain of `x' = A x + w`, `o = C x + e`, cov(w) = Q, cov(e) = R,
/// cov(w, e) = S, by iterating the Riccati recursion
/// `P ← A P Aᵀ + Q − (A P Cᵀ + S)(C P Cᵀ + R)⁻¹(A P Cᵀ + S)ᵀ` to convergence;
/// `K = (A P Cᵀ + S)(C P Cᵀ + R)⁻¹`.
fn kalman_gain(
    a: &Mat<f64>,
    c: &Mat<f64>,
    q: &Mat<f64>,
    r: &Mat<f64>,
    s: &Mat<f64>,
) -> Result<Mat<f64>, LinalgError> {
    let mut p = q.clone();
    let mut gain = Mat::<f64>::zeros(a.nrows(), c.nrows());
    for _ in 0..2000 {
        let (k, next) = riccati_step(a, c, q, r, s, &p)?;
        gain = k;
        let change = (&next - &p).norm_l2() / p.norm_l2().max(1e-300);
        p = next;
        if !change.is_finite() {
            break;
        }
        if change < 1e-12 {
            break;
        }
    }
    Ok(gain)
}

/// `y = M x` for a small dense matrix.
fn mul_add(m: &Mat<f64>, x: &[f64], y: &mut [f64]) {
    for (i, yi) in y.iter_mut().enumerate() {
        *yi += (0..m.ncols()).map(|j| m[(i, j)] * x[j]).sum::<f64>();
    }
}

impl N4sid {
    /// Spectral radius estimate of the predictor's transition `A − K C`, ‖M^64‖_F^{1/64}.
    pub fn predictor_radius(&self) -> f64 {
        let m = &self.a - &self.gain * &self.c;
        let mut p = m.clone();
        for _ in 0..6 {
            p = &p * &p;
            let norm = p.norm_l2();
            if !(norm.is_finite() && norm > 0.0) {
                return if norm == 0.0 { 0.0 } else { f64::INFINITY };
            }
        }
        p.norm_l2().powf(1.0 / 64.0)
    }

    /// Fits at every order 1..=min(f·d_o, 20) with a stable predictor and keeps the one with
    /// the lowest mean validation MSE over horizons (the last fifth of training validates when
    /// there is no validation set), then refits on `train`.
    pub fn fit(
        train: &[&Trajectory],
        val: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        past: usize,
    ) -> Result<N4sid, LinalgError> {
        let max_order = (k * d_o).min(N4SID_MAX_ORDER);
        let chosen = match selection_sets(train, val) {
            None => max_order.min(4),
            Some((fit_set, val_set)) => {
                let sub = Subspace::new(&fit_set, d_o, d_a, past, k)?;
                let mut best: Option<(f64, usize)> = None;
                for n in 1..=max_order {
                    let Ok(m) = sub.model(n, d_o, d_a, k) else {
                        continue;
                    };
                    if m.predictor_radius() >= 1.0 {
                        continue;
                    }
                    if let Some(score) = validation_score(&m, &fit_set, &val_set, d_o, k)
                        .filter(|&s| best.is_none_or(|(b, _)| s < b))
                    {
                        best = Some((score, n));
                    }
                }
                best.map(|(_, n)| n).unwrap_or(1)
            }
        };
        Subspace::new(train, d_o, d_a, past, k)?.model(chosen, d_o, d_a, k)
    }
}

impl Forecaster for N4sid {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let (d_o, d_a, k, n) = (
            self.std.obs_mean.len(),
            self.std.act_mean.len(),
            self.k,
            self.order,
        );
        let (o, a) = self.std.apply(traj);
        let len = traj.len(d_o);
        // u_t = [a_t ; 1]
        let input = |t: usize| {
            let mut u = a[t * d_a..(t + 1) * d_a].to_vec();
            u.push(1.0);
            u
        };
        let mut state = vec![0.0; n];
        let mut cov = self.p0.clone();
        let mut out = vec![0.0; k * d_o];
        let (mut x, mut next, mut y) = (vec![0.0; n], vec![0.0; n], vec![0.0; d_o]);
        for i in 0..len {
            if i >= burn_in && i + k <= len {
                x.copy_from_slice(&state);
                for h in 0..k {
                    let u = input(i + h);
                    y.iter_mut().for_each(|v| *v = 0.0);
                    mul_add(&self.c, &x, &mut y);
                    mul_add(&self.d, &u, &mut y);
                    out[h * d_o..(h + 1) * d_o].copy_from_slice(&y);
                    next.iter_mut().for_each(|v| *v = 0.0);
                    mul_add(&self.a, &x, &mut next);
                    mul_add(&self.b, &u, &mut next);
                    std::mem::swap(&mut x, &mut next);
                }
                self.std.obs_to_raw(&mut out);
                visit(i, &out);
            }
            // Kalman filter update with (a_i, o_i), gain K_i from the prior covariance P_i.
            let u = input(i);
            y.iter_mut().for_each(|v| *v = 0.0);
            mul_add(&self.c, &state, &mut y);
            mul_add(&self.d, &u, &mut y);
            let innovation: Vec<f64> = (0..d_o).map(|c| o[i * d_o + c] - y[c]).collect();
            let gain = match riccati_step(&self.a, &self.c, &self.q, &self.r, &self.s, &cov) {
                Ok((gain, next)) => {
                    cov = next;
                    gain
                }
                // Only reachable with a broken covariance: fall back to the steady state.
                Err(_) => self.gain.clone(),
            };
            next.iter_mut().for_each(|v| *v = 0.0);
            mul_add(&self.a, &state, &mut next);
            mul_add(&self.b, &u, &mut next);
            mul_add(&gain, &innovation, &mut next);
            std::mem::swap(&mut state, &mut next);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::protocol::Protocol;
    use rand::Rng;

    /// A noiseless damped oscillator driven by its input: order 2 is exact, so the chosen
    /// model forecasts every horizon to numerical precision.
    #[test]
    fn n4sid_identifies_a_second_order_system() {
        let trajs = crate::eval::baselines::driven(4, 6, 150, 1.0, |rng, act| {
            let (mut p, mut v) = (rng.random_range(-1.0..1.0), 0.0);
            act.iter()
                .map(|a| {
                    // x_{t+1} = A x_t + B a_t, o_t = p_t + 0.1 a_t
                    let o = p + 0.1 * a;
                    (p, v) = (p + 0.1 * v, 0.95 * v - 0.2 * p + 0.3 * a);
                    o
                })
                .collect()
        });
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let m = N4sid::fit(&refs[..4], &refs[4..5], 1, 1, 5, 10).unwrap();
        let mut p = Protocol::from_training(&refs[..4], 1, 5);
        (p.obs_min, p.obs_max) = (vec![-1e9], vec![1e9]);
        let mse = p.mse(&m, &refs[5..]).unwrap();
        assert!(
            mse.iter().all(|e| *e < 1e-6),
            "{mse:?} at order {}",
            m.order
        );
        assert!(m.order >= 2 && m.predictor_radius() < 1.0);
    }
}
