//! The recursive form of the linear path ([`pscm_core::linear`]): a one-step predictor of the
//! next observation's standardised increment from the last `L` observations and the actions
//! that drove them, with random Fourier features of that regressor (a nonlinear ARX model),
//! fitted by ridge regression and rolled out over the horizon by the core.
//!
//! `Δz_t = z(o_t) − z(o_{t−1}) ≈ W_1ᵀ[r_t ; 1] + U_rᵀ z_r(r_t)`, `r_t` the core's regressor
//! (the last `L` standardised pairs and `z(a_t)`, [`crate::fit::linear`]'s rows at horizon
//! 1), over every step `t ≥ L` of the training trajectories. The oldest pair's action
//! `a_{t−L}` acted before `o_{t−L}` was seen, so it tells the step nothing the observations
//! do not: the fit leaves it out (the map's inverse scale and `W_1`'s row are 0 there, so the
//! core's regressor keeps its layout). A random-feature map of an input that does not matter
//! spends its frequencies on it: on synth (L = 2, D = 2000, λ = 1e-5) the rollout's
//! h = 10 error falls from 0.0053 to 0.0032 without it.
//!
//! **Noise on the history** (`σ`): one more copy of each row, its history's observations
//! moved by `σ·ε` (ε standard normal, in `z` units) and its target the increment from the
//! moved last observation, `z(o_t) − (z(o_{t−1}) + σε)`. The step then learns to bring a
//! history off the data back to it: a rolled-out forecast, which drifts off the set the
//! observations lie on (the circle of a pendulum's (cos θ, sin θ)), is pulled back instead of
//! running away (collected pendulum, h = 10: 0.67 without, 0.003 with σ = 0.01).
//!
//! Each target coordinate is scaled to unit variance for the solve (so one λ grid serves
//! every dataset) and the weights scaled back. λ and σ are the given ones, or chosen by the
//! k-step rollout error: λ from [`LAMBDAS`] with σ = 0, then σ from [`NOISES`] at the chosen
//! λ and a tenth of it. The error is measured on the validation trajectories when there are
//! any (the fit then uses every training trajectory), else on the last fifth of the training
//! trajectories, and the fit redone on them all.
//!
//! **Refined through the rollout** (`refine` epochs, [`rollout`]): the ridge minimises the
//! one-step error; the forecast feeds its own steps back, and [`rollout::refine`] then moves
//! `U_r` and `W_1` by the gradient of the k-step rollout's error, stopped on the trajectories
//! the choice above is scored on.

pub mod rollout;

use crate::data::{Trajectory, observation_range};
use crate::fit::features::{FeatureMap, bandwidth, frequencies};
use crate::fit::linear::{Shape, Standardise, regressors};
use crate::linalg::rows::Rows;
use crate::linalg::{LinalgError, RidgeSystem};
use faer::Mat;
use pscm_core::linear::{LinearRef, PathUnits, StepForm};
use pscm_core::rng::standard_normal;
use pscm_core::{Dims, Tensor};

/// Stream of the recursive map's frequencies (after the two-stage maps' 0–4).
pub const STREAM: u64 = 5;

/// Stream of the history noise (`ε`).
const NOISE_STREAM: u64 = STREAM ^ 0x4e4f_0000;

/// The ridge λ grid searched when none is given (standardised targets).
pub const LAMBDAS: [f64; 7] = [1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1];

/// The history noise σ searched when none is given (`z` units; 0: no noisy copy).
pub const NOISES: [f64; 4] = [0.0, 0.001, 0.003, 0.01];

/// The forms searched when none is given.
pub const FORMS: [StepForm; 2] = [StepForm::Levels, StepForm::Differences];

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
    /// σ of the history noise, or `None` to choose it from [`NOISES`].
    pub noise: Option<f64>,
    /// The bandwidth as a multiple of the median heuristic's (`None`: 1).
    pub bandwidth_scale: Option<f64>,
    /// How the step sees the history, or `None` to choose it from [`FORMS`].
    pub form: Option<StepForm>,
    /// Seed of the frequencies.
    pub seed: u64,
    /// Percentile of the pairwise distances the bandwidth is (50: the median heuristic).
    pub bandwidth_percentile: f64,
    /// Rows the bandwidth is estimated on.
    pub bandwidth_rows: usize,
    /// Epochs of the refinement through the rollout ([`rollout::refine`]; 0: the ridge's
    /// weights as they are).
    pub refine: usize,
    /// The regressors' standardisation (the observation and action maps').
    pub z: Standardise<'a>,
    /// The forecast's units: observation mean and scale.
    pub obs_mean: &'a [f64],
    /// See `obs_mean`.
    pub obs_scale: &'a [f64],
}

/// A fitted recursive path: `W_1` (`(n+1) × d_o`, row-major), the map (its projection holds
/// `U_r`, `2D × d_o`) and the λ and σ it was fitted with.
#[derive(Clone, Debug)]
pub struct Fitted {
    /// `W_1`.
    pub w: Vec<f64>,
    /// The map `r ↦ U_rᵀ z_r(r)`.
    pub map: FeatureMap,
    /// The ridge λ used.
    pub lambda: f64,
    /// The history noise σ used.
    pub noise: f64,
    /// The bandwidth multiple used.
    pub bandwidth_scale: f64,
    /// The form used.
    pub form: StepForm,
    /// What the refinement through the rollout did (`None`: not run).
    pub refined: Option<rollout::Refined>,
}

/// The one-step rows of `trajs`: `(trajectory, t)` for every `t ≥ L`.
fn steps(trajs: &[&Trajectory], d_o: usize, lags: usize) -> Vec<(usize, usize)> {
    trajs
        .iter()
        .enumerate()
        .flat_map(|(i, t)| (lags..t.len(d_o)).map(move |s| (i, s)))
        .collect()
}

/// The one-step regression: regressors `r` (`n` columns, the core's pairs layout, levels),
/// targets `Δz` (unit variance per coordinate, `y_scale` the scales) and the noise `ε` of
/// each row's history observations (`L·d_o` columns).
struct Design<'s> {
    s: &'s Setup<'s>,
    rows: Vec<(usize, usize)>,
    r: Mat<f64>,
    y: Mat<f64>,
    y_scale: Vec<f64>,
    eps: Mat<f64>,
    pair: usize,
}

impl<'s> Design<'s> {
    fn build(s: &'s Setup<'s>, trajs: &[&Trajectory]) -> Design<'s> {
        let shape = Shape {
            d_o: s.d_o,
            d_a: s.d_a,
            k: 1,
            lags: s.lags,
        };
        // r_t without the constant: n inputs.
        let n = shape.dim() - 1;
        let pair = s.d_o + s.d_a;
        let rows = steps(trajs, s.d_o, s.lags);
        let mut r = Mat::<f64>::zeros(rows.len(), n);
        let mut y = Mat::<f64>::zeros(rows.len(), s.d_o);
        let mut buf = vec![0.0; n + 1];
        // The newest pair of r starts at n − d_a − (d_o + d_a).
        let newest = n - s.d_a - pair;
        for (row, &(i, t)) in rows.iter().enumerate() {
            regressors(shape, s.z, trajs[i], t, &mut buf);
            for c in 0..n {
                r[(row, c)] = buf[c];
            }
            // Δz_t = z(o_t) − z(o_{t−1})
            for c in 0..s.d_o {
                let zo = s.z.obs(c, trajs[i].obs[t * s.d_o + c]);
                y[(row, c)] = zo - buf[newest + c];
            }
        }
        // Targets at unit variance per coordinate.
        let y_scale: Vec<f64> = (0..s.d_o)
            .map(|c| {
                let col: Vec<f64> = (0..y.nrows()).map(|i| y[(i, c)]).collect();
                let sd = std_dev(&col);
                if sd > 0.0 && sd.is_finite() { sd } else { 1.0 }
            })
            .collect();
        let y = Mat::<f64>::from_fn(y.nrows(), s.d_o, |i, c| y[(i, c)] / y_scale[c]);
        let noise_cols = s.lags * s.d_o;
        let eps = Mat::<f64>::from_fn(rows.len(), noise_cols, |i, j| {
            standard_normal(s.seed, NOISE_STREAM, (i * noise_cols + j) as u64)
        });
        Design {
            s,
            rows,
            r,
            y,
            y_scale,
            eps,
            pair,
        }
    }

    /// The map of the regressors in `form`: their standardisation (the oldest action left
    /// out, inverse scale 0), the bandwidth (`scale` times the median heuristic's) and the
    /// frequencies.
    fn map(&self, form: StepForm, scale: f64) -> FeatureMap {
        let (s, n) = (self.s, self.r.ncols());
        let mut x = Mat::<f64>::zeros(self.r.nrows(), n);
        let mut row = vec![0.0; n];
        for i in 0..self.r.nrows() {
            for (c, v) in row.iter_mut().enumerate() {
                *v = self.r[(i, c)];
            }
            form.rewrite(s.d_o, s.d_a, s.lags, &mut row);
            for (c, &v) in row.iter().enumerate() {
                x[(i, c)] = v;
            }
        }
        let (mut offset, mut inv_scale) = column_standardisation(&x);
        for c in s.d_o..self.pair {
            offset[c] = 0.0;
            inv_scale[c] = 0.0;
        }
        let standardised =
            Mat::<f64>::from_fn(x.nrows(), n, |i, j| (x[(i, j)] - offset[j]) * inv_scale[j]);
        let sigma = if s.features > 0 {
            scale
                * bandwidth(
                    standardised.as_ref(),
                    s.bandwidth_percentile,
                    s.bandwidth_rows,
                    s.seed ^ (STREAM << 32) ^ 0xB1,
                )
        } else {
            1.0
        };
        FeatureMap {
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
        }
    }

    /// Columns of the solve: `2D + n + 1`.
    fn width(&self) -> usize {
        2 * self.s.features + self.r.ncols() + 1
    }

    /// Row `i`'s regressor (in `form`) and target, its history observations moved by `σ·ε_i`
    /// (the target then the increment from the moved last observation).
    fn row(&self, i: usize, sigma: f64, form: StepForm, r: &mut [f64], y: &mut [f64]) {
        let (d_o, lags) = (self.s.d_o, self.s.lags);
        for (c, v) in r.iter_mut().enumerate() {
            *v = self.r[(i, c)];
        }
        for (c, v) in y.iter_mut().enumerate() {
            *v = self.y[(i, c)];
        }
        if sigma > 0.0 {
            for lag in 0..lags {
                for c in 0..d_o {
                    r[lag * self.pair + c] += sigma * self.eps[(i, lag * d_o + c)];
                }
            }
            // z(o_t) − (z(o_{t−1}) + σε), in the targets' unit-variance scale.
            for (c, v) in y.iter_mut().enumerate() {
                *v -= sigma * self.eps[(i, (lags - 1) * d_o + c)] / self.y_scale[c];
            }
        }
        form.rewrite(d_o, self.s.d_a, lags, r);
    }

    /// The ridge system ([`RidgeSystem`]: `Σ xxᵀ` and `Σ x yᵀ`, or with fewer rows than
    /// columns its dual) over the rows `range` (and, for σ > 0, their noisy copies) through
    /// `map`, the regressors in `form`.
    fn system(
        &self,
        map: &FeatureMap,
        form: StepForm,
        range: std::ops::Range<usize>,
        sigma: f64,
    ) -> RidgeSystem {
        let (width, d_o, n) = (self.width(), self.s.d_o, self.r.ncols());
        let copies = if sigma > 0.0 { 2 } else { 1 };
        let len = range.len();
        let row_of = |j: usize, r: &mut [f64], y: &mut [f64]| {
            let (copy, i) = (j / len.max(1), range.start + j % len.max(1));
            self.row(i, if copy == 0 { 0.0 } else { sigma }, form, r, y);
        };
        let x = Rows::from_fn(width, copies * len, |j, out| {
            let mut r = vec![0.0; n];
            let mut y = vec![0.0; d_o];
            row_of(j, &mut r, &mut y);
            features(map, &r, out);
        });
        let t = Rows::from_fn(d_o, copies * len, |j, out| {
            let mut r = vec![0.0; n];
            row_of(j, &mut r, out);
        });
        RidgeSystem::build(&x, &t)
    }

    /// The path of the solution `theta` (weights scaled back to `Δz`'s units; the oldest
    /// action's row of `W_1` exactly 0).
    fn assemble(&self, theta: &Mat<f64>, map: &FeatureMap, c: Choice) -> Fitted {
        let (nf, n, d_o) = (map.num_freqs, self.r.ncols(), self.s.d_o);
        let mut map = map.clone();
        map.proj = (0..2 * nf)
            .flat_map(|j| (0..d_o).map(move |c| (j, c)))
            .map(|(j, c)| theta[(j, c)] * self.y_scale[c])
            .collect();
        let w = (0..n + 1)
            .flat_map(|j| (0..d_o).map(move |c| (j, c)))
            .map(|(j, c)| {
                if (d_o..self.pair).contains(&j) {
                    0.0
                } else {
                    theta[(2 * nf + j, c)] * self.y_scale[c]
                }
            })
            .collect();
        Fitted {
            w,
            map,
            lambda: c.lambda,
            noise: c.noise,
            bandwidth_scale: c.bandwidth_scale,
            form: c.form,
            refined: None,
        }
    }
}

/// The settings a fit chooses: the form, λ, σ and the bandwidth multiple.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Choice {
    form: StepForm,
    lambda: f64,
    noise: f64,
    bandwidth_scale: f64,
}

/// Fits the recursive path on `trajs`, choosing what `s` leaves open on `val` (or, when
/// `val` is empty, on the last fifth of `trajs`).
pub fn fit(
    s: &Setup<'_>,
    trajs: &[&Trajectory],
    val: &[&Trajectory],
) -> Result<Fitted, LinalgError> {
    let design = Design::build(s, trajs);
    let open = s.lambda.is_none() || s.noise.is_none() || s.form.is_none();
    // Where the choice is scored: the validation trajectories, or the held-out fifth.
    let held_from = if open && val.is_empty() && trajs.len() >= 2 {
        trajs.len() - trajs.len().div_ceil(5)
    } else {
        trajs.len()
    };
    let split = design.rows.partition_point(|&(i, _)| i < held_from);
    let (scored_on, fit_on) = if val.is_empty() {
        (&trajs[held_from..], &trajs[..held_from])
    } else {
        (val, trajs)
    };
    let can_score = open
        && split > 0
        && scored_on
            .iter()
            .any(|t| t.len(s.d_o) >= s.lags.max(crate::fit::config::BURN_IN) + s.k);
    let given = Choice {
        form: s.form.unwrap_or(StepForm::Differences),
        lambda: s.lambda.unwrap_or(1e-3),
        noise: s.noise.unwrap_or(0.0),
        bandwidth_scale: s.bandwidth_scale.unwrap_or(1.0),
    };
    let chosen = if can_score {
        // (error, choice) of the best so far; each form and σ costs one ridge system.
        let mut best = (f64::INFINITY, given);
        let score = |best: &mut (f64, Choice),
                     form: StepForm,
                     sigma: f64,
                     lambdas: &[f64]|
         -> Result<(), LinalgError> {
            let map = design.map(form, given.bandwidth_scale);
            let system = design.system(&map, form, 0..split, sigma);
            for &lambda in lambdas {
                let theta = system.solve(lambda, "recursive path")?;
                let c = Choice {
                    form,
                    lambda,
                    noise: sigma,
                    ..given
                };
                let err = rollout_error(s, &design.assemble(&theta, &map, c), scored_on, fit_on);
                if err < best.0 {
                    *best = (err, c);
                }
            }
            Ok(())
        };
        // The form and λ without noise (or at the given σ), then σ in the chosen form, at
        // the chosen λ and a tenth of it.
        let lambdas: Vec<f64> = s.lambda.map_or(LAMBDAS.to_vec(), |l| vec![l]);
        let forms: Vec<StepForm> = s.form.map_or(FORMS.to_vec(), |f| vec![f]);
        for &form in &forms {
            score(&mut best, form, given.noise, &lambdas)?;
        }
        if s.noise.is_none() {
            let at = best.1;
            let lambdas = match s.lambda {
                Some(l) => vec![l],
                None => vec![at.lambda, at.lambda / 10.0],
            };
            for &sigma in NOISES.iter().filter(|&&x| x > 0.0) {
                score(&mut best, at.form, sigma, &lambdas)?;
            }
        }
        best.1
    } else {
        given
    };
    let map = design.map(chosen.form, chosen.bandwidth_scale);
    let theta = design
        .system(&map, chosen.form, 0..design.rows.len(), chosen.noise)
        .solve(chosen.lambda, "recursive path")?;
    let mut fitted = design.assemble(&theta, &map, chosen);
    if s.refine > 0 {
        // Stopped on the validation trajectories, or on the last fifth of the training ones
        // (refined then on the rest); the clamp is the model's, the range of all of `trajs`.
        let (train, stop) = if !val.is_empty() {
            (trajs, val)
        } else {
            let held = trajs.len() - trajs.len().div_ceil(5).min(trajs.len() / 2);
            trajs.split_at(held)
        };
        let (lo, hi) = observation_range(trajs, s.d_o);
        let report = rollout::refine(s, &mut fitted, train, stop, &lo, &hi, s.refine);
        fitted.refined = Some(report);
    }
    Ok(fitted)
}

/// Row of the solve's design for the regressor `r`:
/// `[D^{−1/2}cos(Ωs) ; D^{−1/2}sin(Ωs) ; r' ; 1]`, the terms the core's rollout computes (`s`
/// the map's standardised `r`; `r'` is `r` with the columns the map leaves out, inverse
/// scale 0, at 0).
fn features(map: &FeatureMap, r: &[f64], out: &mut [f64]) {
    let (nf, n) = (map.num_freqs, r.len());
    let s: Vec<f64> = (0..n)
        .map(|c| (r[c] - map.offset[c]) * map.inv_scale[c])
        .collect();
    let scale = 1.0 / (nf.max(1) as f64).sqrt();
    let u: Vec<f64> = (0..nf)
        .map(|j| (0..n).map(|c| s[c] * map.freqs[j * n + c]).sum())
        .collect();
    let (cos, rest) = out.split_at_mut(nf);
    crate::fit::trig::scaled_sin_cos(&u, scale, &mut rest[..nf], cos);
    for c in 0..n {
        out[2 * nf + c] = if map.inv_scale[c] == 0.0 { 0.0 } else { r[c] };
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
        form: f.form,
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};

    /// A standardisation-only map (what `z` reads of `φ_o`, `φ_a`).
    pub(super) fn z_map(offset: Vec<f64>, inv_scale: Vec<f64>) -> FeatureMap {
        FeatureMap {
            seed: 0,
            stream: 0,
            sigma: 1.0,
            num_freqs: 0,
            offset,
            inv_scale,
            out_dim: 0,
            proj: Vec::new(),
            freqs: Vec::new(),
            trained_freqs: None,
            linear: false,
            orthogonal: false,
        }
    }

    /// What the ridge fits is what the core rolls out: for each form, with and without the
    /// history noise, the design's one-step prediction `[U_r ; W_1]ᵀ[z_r(x) ; x ; 1]` of every
    /// training row equals the core's forecast at k = 1 from that row's history, the oldest
    /// action has no weight, and the choice on validation picks from the grids.
    #[test]
    fn the_design_is_the_cores_one_step_in_each_form() {
        let ds = generate(&SynthConfig {
            trajectories: 4,
            steps: 60,
            ..SynthConfig::default()
        });
        let trajs: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let (obs, act) = (z_map(vec![0.1], vec![1.7]), z_map(vec![0.0], vec![3.0]));
        let (mean, scale) = ([0.05], [0.6]);
        let setup = |k, lags, lambda, noise, form| Setup {
            d_o: 1,
            d_a: 1,
            k,
            lags,
            features: 12,
            lambda,
            noise,
            bandwidth_scale: None,
            form,
            seed: 4,
            bandwidth_percentile: 50.0,
            bandwidth_rows: 500,
            refine: 0,
            z: Standardise {
                obs: &obs,
                act: &act,
            },
            obs_mean: &mean,
            obs_scale: &scale,
        };
        for form in FORMS {
            for noise in [0.0, 0.01] {
                let s = setup(1, 3, Some(1e-4), Some(noise), Some(form));
                let f = fit(&s, &trajs[..3], &[]).unwrap();
                assert_eq!((f.form, f.noise, f.lambda), (form, noise, 1e-4));
                // W_1's row of a_{t−L} (index d_o = 1) and the map's inverse scale there.
                assert_eq!((f.w[1], f.map.inv_scale[1]), (0.0, 0.0));
                let design = Design::build(&s, &trajs[..3]);
                let (lo, hi) = observation_range(&trajs[..3], 1);
                // A range that never binds: the comparison is of the step alone.
                let (lo, hi) = ([lo[0] - 100.0], [hi[0] + 100.0]);
                let units = units(&s, &lo, &hi);
                let lin = linear_ref(&f, s.lags);
                let n = design.r.ncols();
                let (mut x, mut y, mut feat, mut out) =
                    (vec![0.0; n], [0.0], vec![0.0; design.width()], [0.0]);
                for (row, &(i, t)) in design.rows.iter().enumerate() {
                    design.row(row, 0.0, form, &mut x, &mut y);
                    features(&f.map, &x, &mut feat);
                    let nf = f.map.num_freqs;
                    let dz: f64 = (0..2 * nf).map(|j| feat[j] * f.map.proj[j]).sum::<f64>()
                        + (0..=n).map(|j| feat[2 * nf + j] * f.w[j]).sum::<f64>();
                    let last = trajs[i].obs[t - 1];
                    let level = (obs.inv_scale[0] * (last - obs.offset[0]) + dz) / obs.inv_scale[0]
                        + obs.offset[0];
                    window_forecast(&s, &lin, &units, trajs[i], t, &mut out);
                    let core = out[0] * scale[0] + mean[0];
                    assert!(
                        (core - level).abs() < 1e-9 * (1.0 + level.abs()),
                        "{form:?} σ {noise} row {row}: core {core}, design {level}"
                    );
                }
            }
        }
        // Chosen on validation: from the grids.
        let s = setup(5, 2, None, None, None);
        let f = fit(&s, &trajs[..3], &trajs[3..]).unwrap();
        assert!(NOISES.contains(&f.noise), "{}", f.noise);
        assert!(
            LAMBDAS
                .iter()
                .any(|&g| g == f.lambda || g / 10.0 == f.lambda),
            "{}",
            f.lambda
        );
        // Same seed, same bits.
        let again = fit(&s, &trajs[..3], &trajs[3..]).unwrap();
        assert_eq!((again.w, again.map.proj), (f.w, f.map.proj));
    }
}
