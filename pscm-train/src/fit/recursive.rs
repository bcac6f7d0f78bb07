//! The recursive form of the linear path ([`pscm_core::linear`]): a one-step predictor of the
//! next observation's standardised increment from the last `L` pairs and the step's action,
//! with random Fourier features of that regressor (a nonlinear ARX model), fitted by ridge
//! regression and rolled out over the horizon by the core.
//!
//! `Δz_t = z(o_t) − z(o_{t−1}) ≈ W_1ᵀ[r_t ; 1] + U_rᵀ z_r(r_t)`, `r_t` the history of the last
//! `L` standardised pairs and `z(a_t)` (the core's regressors, [`crate::fit::linear`]'s rows
//! at horizon 1), over every step `t ≥ L` of the training trajectories. Each target
//! coordinate is scaled to unit variance for the solve (so one λ grid serves every dataset)
//! and the weights scaled back. λ is the given one, or chosen from [`LAMBDAS`] by the k-step
//! rollout error on held-out training trajectories (the last fifth), then the fit is
//! redone on them all.

use crate::data::{Trajectory, observation_range};
use crate::fit::features::{FeatureMap, bandwidth, frequencies};
use crate::fit::linear::{Shape, Standardise, regressors};
use crate::linalg::rows::Rows;
use crate::linalg::{LinalgError, solve_ridge};
use faer::Mat;
use pscm_core::linear::{LinearRef, PathUnits};
use pscm_core::{Dims, Tensor};

/// Stream of the recursive map's frequencies (after the two-stage maps' 0–4).
pub const STREAM: u64 = 5;

/// The ridge λ grid searched when none is given (standardised targets).
pub const LAMBDAS: [f64; 5] = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1];

/// What the fit needs besides the data.
#[derive(Clone, Copy)]
pub struct Setup<'a> {
    /// Observation dimension.
    pub d_o: usize,
    /// Action dimension.
    pub d_a: usize,
    /// Horizon k (of the rollout λ is chosen by).
    pub k: usize,
    /// Lags L.
    pub lags: usize,
    /// Random features D (0: the one-step predictor is linear).
    pub features: usize,
    /// λ, or `None` to choose it from [`LAMBDAS`].
    pub lambda: Option<f64>,
    /// Seed of the frequencies.
    pub seed: u64,
    /// Percentile of the pairwise distances the bandwidth is (50: the median heuristic).
    pub bandwidth_percentile: f64,
    /// Rows the bandwidth is estimated on.
    pub bandwidth_rows: usize,
    /// The regressors' standardisation (the observation and action maps').
    pub z: Standardise<'a>,
    /// The forecast's units: observation mean and scale.
    pub obs_mean: &'a [f64],
    /// See `obs_mean`.
    pub obs_scale: &'a [f64],
}

/// A fitted recursive path: `W_1` (`(n+1) × d_o`, row-major), the map (its projection holds
/// `U_r`, `2D × d_o`) and the λ it was fitted with.
#[derive(Clone, Debug)]
pub struct Fitted {
    /// `W_1`.
    pub w: Vec<f64>,
    /// The map `r ↦ U_rᵀ z_r(r)`.
    pub map: FeatureMap,
    /// The ridge λ used.
    pub lambda: f64,
}

/// The one-step rows of `trajs`: `(trajectory, t)` for every `t ≥ L`.
fn steps(trajs: &[&Trajectory], d_o: usize, lags: usize) -> Vec<(usize, usize)> {
    trajs
        .iter()
        .enumerate()
        .flat_map(|(i, t)| (lags..t.len(d_o)).map(move |s| (i, s)))
        .collect()
}

/// Fits the recursive path on `trajs`.
pub fn fit(s: &Setup<'_>, trajs: &[&Trajectory]) -> Result<Fitted, LinalgError> {
    let shape = Shape {
        d_o: s.d_o,
        d_a: s.d_a,
        k: 1,
        lags: s.lags,
    };
    // r_t without the constant: n inputs.
    let n = shape.dim() - 1;
    let rows = steps(trajs, s.d_o, s.lags);
    let mut r = Mat::<f64>::zeros(rows.len(), n);
    let mut y = Mat::<f64>::zeros(rows.len(), s.d_o);
    let mut buf = vec![0.0; n + 1];
    for (row, &(i, t)) in rows.iter().enumerate() {
        regressors(shape, s.z, trajs[i], t, &mut buf);
        for c in 0..n {
            r[(row, c)] = buf[c];
        }
        // Δz_t = z(o_t) − z(o_{t−1}); the newest pair of r starts at n − d_a − (d_o + d_a).
        let newest = n - s.d_a - (s.d_o + s.d_a);
        for c in 0..s.d_o {
            let zo = (trajs[i].obs[t * s.d_o + c] - s.z.obs.offset[c]) * s.z.obs.inv_scale[c];
            y[(row, c)] = zo - buf[newest + c];
        }
    }
    // The map's own standardisation of r, and its bandwidth (median heuristic by default).
    let (offset, inv_scale) = column_standardisation(&r);
    let standardised =
        Mat::<f64>::from_fn(r.nrows(), n, |i, j| (r[(i, j)] - offset[j]) * inv_scale[j]);
    let sigma = if s.features > 0 {
        bandwidth(
            standardised.as_ref(),
            s.bandwidth_percentile,
            s.bandwidth_rows,
            s.seed ^ (STREAM << 32) ^ 0xB1,
        )
    } else {
        1.0
    };
    let map_shell = FeatureMap {
        seed: s.seed,
        stream: STREAM,
        sigma,
        num_freqs: s.features,
        offset,
        inv_scale,
        out_dim: s.d_o,
        proj: Vec::new(),
        freqs: frequencies(s.seed, STREAM, n, s.features, sigma),
        trained_freqs: None,
        linear: false,
        orthogonal: false,
    };
    // Targets at unit variance per coordinate.
    let y_scale: Vec<f64> = (0..s.d_o)
        .map(|c| {
            let col: Vec<f64> = (0..y.nrows()).map(|i| y[(i, c)]).collect();
            let sd = std_dev(&col);
            if sd > 0.0 && sd.is_finite() { sd } else { 1.0 }
        })
        .collect();
    let y = Mat::<f64>::from_fn(y.nrows(), s.d_o, |i, c| y[(i, c)] / y_scale[c]);
    let width = 2 * s.features + n + 1;
    let row_features = |i: usize, out: &mut [f64]| features(&map_shell, &standardised, &r, i, out);
    // Gram matrices of the held-out trajectories and of the rest.
    let held_from = if s.lambda.is_none() && trajs.len() >= 2 {
        trajs.len() - trajs.len().div_ceil(5)
    } else {
        trajs.len()
    };
    let split = rows.partition_point(|&(i, _)| i < held_from);
    let gram = |range: std::ops::Range<usize>| {
        let x = Rows::from_fn(width, range.len(), |j, out| {
            row_features(range.start + j, out)
        });
        let t = Rows::from_fn(s.d_o, range.len(), |j, out| {
            for c in 0..s.d_o {
                out[c] = y[(range.start + j, c)];
            }
        });
        let mut g = Mat::<f64>::zeros(width, width);
        let mut b = Mat::<f64>::zeros(width, s.d_o);
        x.zip_chunks(&t, |_, cx, cy| {
            g += cx.transpose() * cx;
            b += cx.transpose() * cy;
        });
        (g, b)
    };
    let (g_fit, b_fit) = gram(0..split);
    let assemble = |theta: &Mat<f64>, lambda: f64| -> Fitted {
        let mut map = map_shell.clone();
        map.proj = (0..2 * s.features)
            .flat_map(|j| (0..s.d_o).map(move |c| (j, c)))
            .map(|(j, c)| theta[(j, c)] * y_scale[c])
            .collect();
        let w = (0..n + 1)
            .flat_map(|j| (0..s.d_o).map(move |c| (j, c)))
            .map(|(j, c)| theta[(2 * s.features + j, c)] * y_scale[c])
            .collect();
        Fitted { w, map, lambda }
    };
    let lambda = match s.lambda {
        Some(l) => l,
        None if split < rows.len() && split > 0 => {
            let held = &trajs[held_from..];
            let mut best = (f64::INFINITY, LAMBDAS[0]);
            for &l in &LAMBDAS {
                let theta = solve_ridge(g_fit.clone(), b_fit.clone(), l, "recursive path")?;
                let err = rollout_error(s, &assemble(&theta, l), held, &trajs[..held_from]);
                if err < best.0 {
                    best = (err, l);
                }
            }
            best.1
        }
        None => 1e-3,
    };
    let (g, b) = if split < rows.len() {
        let (g_held, b_held) = gram(split..rows.len());
        (&g_fit + &g_held, &b_fit + &b_held)
    } else {
        (g_fit, b_fit)
    };
    let theta = solve_ridge(g, b, lambda, "recursive path")?;
    Ok(assemble(&theta, lambda))
}

/// Row `i` of the solve's design: `[D^{−1/2}cos(Ωs_i) ; D^{−1/2}sin(Ωs_i) ; r_i ; 1]`, the
/// terms the core's rollout computes (`s_i` the map's standardised `r_i`).
fn features(map: &FeatureMap, s: &Mat<f64>, r: &Mat<f64>, i: usize, out: &mut [f64]) {
    let (nf, n) = (map.num_freqs, r.ncols());
    let scale = 1.0 / (nf.max(1) as f64).sqrt();
    for j in 0..nf {
        let u: f64 = (0..n).map(|c| s[(i, c)] * map.freqs[j * n + c]).sum();
        let (sin, cos) = u.sin_cos();
        out[j] = cos * scale;
        out[nf + j] = sin * scale;
    }
    for c in 0..n {
        out[2 * nf + c] = r[(i, c)];
    }
    out[2 * nf + n] = 1.0;
}

/// Mean and inverse standard deviation of each column (inverse scale 1 for a constant one).
fn column_standardisation(x: &Mat<f64>) -> (Vec<f64>, Vec<f64>) {
    (0..x.ncols())
        .map(|j| {
            let col: Vec<f64> = (0..x.nrows()).map(|i| x[(i, j)]).collect();
            let mean = col.iter().sum::<f64>() / col.len().max(1) as f64;
            let sd = std_dev(&col);
            (
                mean,
                if sd > 1e-12 && sd.is_finite() {
                    1.0 / sd
                } else {
                    1.0
                },
            )
        })
        .unzip()
}

fn std_dev(x: &[f64]) -> f64 {
    let n = x.len().max(1) as f64;
    let mean = x.iter().sum::<f64>() / n;
    (x.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n).sqrt()
}

/// The core's view of a fitted path and the units it forecasts in, for `dims`.
pub fn linear_ref<'a>(f: &'a Fitted, lags: usize) -> LinearRef<'a> {
    LinearRef {
        lags,
        w: Tensor::f64(&f.w, f.w.len() / f.map.out_dim.max(1), f.map.out_dim),
        recursive: Some(f.map.as_core()),
    }
}

/// Units of the forecast: the regressors' standardisation, `obs_mean`/`obs_scale`, the clamp.
pub fn units<'a>(s: &Setup<'a>, lo: &'a [f64], hi: &'a [f64]) -> PathUnits<'a> {
    PathUnits {
        obs_offset: Tensor::vector(&s.z.obs.offset),
        obs_inv_scale: Tensor::vector(&s.z.obs.inv_scale),
        act_offset: Tensor::vector(&s.z.act.offset),
        act_inv_scale: Tensor::vector(&s.z.act.inv_scale),
        obs_mean: Tensor::vector(s.obs_mean),
        obs_scale: Tensor::vector(s.obs_scale),
        obs_min: Tensor::vector(lo),
        obs_max: Tensor::vector(hi),
    }
}

/// Dims the rollout reads (d_o, d_a, k; the PSCM's are irrelevant to it).
pub fn path_dims(d_o: usize, d_a: usize, k: usize) -> Dims {
    Dims {
        d_o,
        d_a,
        k,
        p: 1,
        p_o: 1,
        p_a: 1,
        p_fo: 1,
        p_fa: 1,
        p_xo: 1,
        p_xa: 1,
        p_oo: 1,
    }
}

/// The path's forecast of the window at `t` of `traj` (standardised units, `k·d_o`) into
/// `out`: the core's rollout from the history the filter has at `t`.
pub fn window_forecast(
    s: &Setup<'_>,
    lin: &LinearRef<'_>,
    units: &PathUnits<'_>,
    traj: &Trajectory,
    t: usize,
    out: &mut [f64],
) {
    let shape = Shape {
        d_o: s.d_o,
        d_a: s.d_a,
        k: s.k,
        lags: s.lags,
    };
    let mut x = vec![0.0; shape.dim()];
    regressors(shape, s.z, traj, t, &mut x);
    let history = &x[..s.lags * (s.d_o + s.d_a)];
    out.iter_mut().for_each(|v| *v = 0.0);
    lin.add_forecast(
        &path_dims(s.d_o, s.d_a, s.k),
        units,
        history,
        &traj.act[t * s.d_a..(t + s.k) * s.d_a],
        out,
    );
}

/// Mean over windows (t ≥ max(L, burn-in), t + k ≤ T) and horizons of the rollout's squared
/// error in original units, summed over coordinates, on `held` (clamped to the range of
/// `fit_on`, as the protocol clamps to the training range).
fn rollout_error(s: &Setup<'_>, f: &Fitted, held: &[&Trajectory], fit_on: &[&Trajectory]) -> f64 {
    let (lo, hi) = observation_range(fit_on, s.d_o);
    let units = units(s, &lo, &hi);
    let lin = linear_ref(f, s.lags);
    let mut out = vec![0.0; s.k * s.d_o];
    let (mut total, mut count) = (0.0, 0usize);
    let start = s.lags.max(crate::fit::config::BURN_IN);
    for traj in held {
        let len = traj.len(s.d_o);
        for t in start..(len + 1).saturating_sub(s.k) {
            window_forecast(s, &lin, &units, traj, t, &mut out);
            for h in 0..s.k {
                for c in 0..s.d_o {
                    let pred = out[h * s.d_o + c] * s.obs_scale[c] + s.obs_mean[c];
                    let e = pred - traj.obs[(t + h) * s.d_o + c];
                    total += e * e;
                }
            }
            count += 1;
        }
    }
    if count == 0 || !total.is_finite() {
        f64::INFINITY
    } else {
        total / count as f64
    }
}
