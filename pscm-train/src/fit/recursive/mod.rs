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
//! **Control-affine** (`affine`, [`pscm_core::linear`]): the map reads the observations
//! alone (its inverse scales 0 on the actions) and the design row holds each of its features
//! `φ_j` times `[1, w_1, …, w_m]`, the regressor's actions ([`pscm_core::linear::affine_inputs`]),
//! interleaved (`f[j·(1+m) + i] = w_i·φ_j`), so that the solve's rows of `φ_j` are row `j` of
//! the map's projection `[U_0, U_1, …, U_m]` as the core stores it; `W_1` still reads every
//! input but the oldest action. On the swimmer (numpy, D = 1000, λ 0.1, seeds 0–2, unrefined,
//! without the PSCM's residual) it took the test's h = 10 from 1.0–1.2 to 0.70–0.72 and the
//! validation's mean over horizons from 0.16 to 0.13.
//!
//! **Blocks** (`block` B): the D features are split into ⌈D/B⌉ nearly equal blocks of
//! consecutive frequencies, each fitted by its own ridge regression `[U_b ; W_b]` on its
//! block's features and the linear part, and the path is their average weighted by the
//! blocks' sizes `D_b/D`: one map of D features whose `U_r` rows are the blocks'
//! `U_b·√(D_b/D)` (a block's features are scaled by `D_b^{−1/2}`, the map's by `D^{−1/2}`)
//! and `W_1 = Σ_b (D_b/D)·W_b`. The device runs it as any map of D features. An average of
//! ridges on independent draws of frequencies is a lower-variance estimate than one ridge
//! on the draw they make together and costs `N·(2D)²/⌈D/B⌉` to build in the primal form
//! instead of `N·(2D)²`, its memory `(2B)²` instead of `(2D)²`.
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
    /// Features per ridge block B (≥ 1; "Blocks" above).
    pub block: usize,
    /// λ, or `None` to choose it from [`LAMBDAS`].
    pub lambda: Option<f64>,
    /// σ of the history noise, or `None` to choose it from [`NOISES`].
    pub noise: Option<f64>,
    /// The bandwidth as a multiple of the median heuristic's (`None`: 1).
    pub bandwidth_scale: Option<f64>,
    /// How the step sees the history, or `None` to choose it from [`FORMS`].
    pub form: Option<StepForm>,
    /// Whether the step is control-affine, or `None` to choose it as the form.
    pub affine: Option<bool>,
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
/// `U_r`, `2D × d_o`, or `2D × (1+m)·d_o` for a control-affine step) and the λ and σ it was fitted with.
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
    /// Whether the step is control-affine.
    pub affine: bool,
    /// What the refinement through the rollout did (`None`: not run).
    pub refined: Option<rollout::Refined>,
}

/// How a design row of the one-step regression is laid out: the regressor's shape and whether
/// the step is control-affine (module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Layout {
    pub d_o: usize,
    pub d_a: usize,
    pub lags: usize,
    pub affine: bool,
}

impl Layout {
    /// The layout of a fitted path of `s`.
    pub fn of(s: &Setup<'_>, affine: bool) -> Layout {
        Layout {
            d_o: s.d_o,
            d_a: s.d_a,
            lags: s.lags,
            affine,
        }
    }

    /// Multipliers `m` of a control-affine step (`L·d_a`; 0 otherwise).
    pub fn terms(&self) -> usize {
        if self.affine { self.lags * self.d_a } else { 0 }
    }

    /// Columns of a design row of `nf` features: `2·nf·(1+m) + n + 1`.
    pub fn width(&self, nf: usize) -> usize {
        2 * nf * (1 + self.terms()) + self.lags * (self.d_o + self.d_a) + self.d_a + 1
    }

    /// The regressor's columns `W_1` leaves out: the oldest pair's action.
    pub fn unread(&self) -> std::ops::Range<usize> {
        self.d_o..self.d_o + self.d_a
    }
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
    fn map(&self, form: StepForm, affine: bool, scale: f64) -> FeatureMap {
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
        // A control-affine step's map reads the observations alone.
        if affine {
            for c in pscm_core::linear::affine_inputs(s.d_o, s.d_a, s.lags) {
                offset[c] = 0.0;
                inv_scale[c] = 0.0;
            }
        }
        let out_dim = pscm_core::linear::step_map_outputs(s.d_o, s.d_a, s.lags, affine);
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
            out_dim,
            proj: Vec::new(),
            freqs: frequencies(s.seed, STREAM, n, s.features, sigma),
            trained_freqs: None,
            linear: false,
            orthogonal: false,
        }
    }

    /// The layout of a design of this setup with or without the control-affine step.
    fn layout(&self, affine: bool) -> Layout {
        Layout::of(self.s, affine)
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
        affine: bool,
        range: std::ops::Range<usize>,
        sigma: f64,
    ) -> RidgeSystem {
        let layout = self.layout(affine);
        let (width, d_o, n) = (layout.width(map.num_freqs), self.s.d_o, self.r.ncols());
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
            features(map, layout, &r, out);
        });
        let t = Rows::from_fn(d_o, copies * len, |j, out| {
            let mut r = vec![0.0; n];
            row_of(j, &mut r, out);
        });
        RidgeSystem::build(&x, &t)
    }

    /// The solutions of every block of `map` ("Blocks"), for each of `lambdas`: one ridge
    /// system per block over the rows `range` (σ > 0: with their noisy copies), solved for
    /// every λ before the next block's is built, then combined into one solution of `map`'s
    /// width (`2D·(1+m) + n + 1`, [`Layout::width`]) per λ.
    #[allow(clippy::too_many_arguments)]
    fn solve_blocks(
        &self,
        map: &FeatureMap,
        form: StepForm,
        affine: bool,
        range: std::ops::Range<usize>,
        sigma: f64,
        lambdas: &[f64],
    ) -> Result<Vec<Mat<f64>>, LinalgError> {
        let (nf, n, d_o) = (map.num_freqs, self.r.ncols(), self.s.d_o);
        let layout = self.layout(affine);
        let per = 1 + layout.terms();
        let mut combined = vec![Mat::<f64>::zeros(layout.width(nf), d_o); lambdas.len()];
        for b in blocks(nf, self.s.block) {
            let nb = b.len();
            let sub = FeatureMap {
                num_freqs: nb,
                freqs: map.freqs[b.start * n..b.end * n].to_vec(),
                ..map.clone()
            };
            let system = self.system(&sub, form, affine, range.clone(), sigma);
            // A block's features are D_b^{-1/2}·(cos, sin), the map's D^{-1/2}·(cos, sin):
            // U_r's rows are U_b·√(D_b/D); the linear part is the size-weighted mean.
            let share = nb as f64 / nf.max(1) as f64;
            let root = share.sqrt();
            // Feature jj of the block (cos then sin) is feature `at(jj)` of the map.
            let at = |jj: usize| {
                if jj < nb {
                    b.start + jj
                } else {
                    nf + b.start + (jj - nb)
                }
            };
            for (out, &lambda) in combined.iter_mut().zip(lambdas) {
                let theta = system.solve(lambda, "recursive path")?;
                for c in 0..d_o {
                    for jj in 0..2 * nb {
                        for i in 0..per {
                            out[(at(jj) * per + i, c)] = theta[(jj * per + i, c)] * root;
                        }
                    }
                    for j in 0..=n {
                        out[(2 * nf * per + j, c)] += theta[(2 * nb * per + j, c)] * share;
                    }
                }
            }
        }
        Ok(combined)
    }

    /// The path of the solution `theta` (weights scaled back to `Δz`'s units; the oldest
    /// action's row of `W_1` exactly 0).
    fn assemble(&self, theta: &Mat<f64>, map: &FeatureMap, c: Choice) -> Fitted {
        let (nf, n, d_o) = (map.num_freqs, self.r.ncols(), self.s.d_o);
        // The design's rows j·(1+m) + i of φ_j are the projection's row j, column block i
        // ([U_0, U_1, …], `2D × (1+m)·d_o` row-major): the same flat order.
        let rows = 2 * nf * (1 + self.layout(c.affine).terms());
        let mut map = map.clone();
        map.proj = (0..rows)
            .flat_map(|j| (0..d_o).map(move |c| (j, c)))
            .map(|(j, c)| theta[(j, c)] * self.y_scale[c])
            .collect();
        let w = (0..n + 1)
            .flat_map(|j| (0..d_o).map(move |c| (j, c)))
            .map(|(j, c)| {
                if (d_o..self.pair).contains(&j) {
                    0.0
                } else {
                    theta[(rows + j, c)] * self.y_scale[c]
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
            affine: c.affine,
            refined: None,
        }
    }
}

/// The settings a fit chooses: the form, λ, σ and the bandwidth multiple.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Choice {
    form: StepForm,
    affine: bool,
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
    let open = s.lambda.is_none() || s.noise.is_none() || s.form.is_none() || s.affine.is_none();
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
        affine: s.affine.unwrap_or(false),
        lambda: s.lambda.unwrap_or(1e-3),
        noise: s.noise.unwrap_or(0.0),
        bandwidth_scale: s.bandwidth_scale.unwrap_or(1.0),
    };
    let chosen = if can_score {
        // (error, choice) of the best so far; each form and σ costs one ridge system.
        let mut best = (f64::INFINITY, given);
        let score = |best: &mut (f64, Choice),
                     (form, affine): (StepForm, bool),
                     sigma: f64,
                     lambdas: &[f64]|
         -> Result<(), LinalgError> {
            let map = design.map(form, affine, given.bandwidth_scale);
            let thetas = design.solve_blocks(&map, form, affine, 0..split, sigma, lambdas)?;
            for (theta, &lambda) in thetas.iter().zip(lambdas) {
                let c = Choice {
                    form,
                    affine,
                    lambda,
                    noise: sigma,
                    ..given
                };
                let err = rollout_error(s, &design.assemble(theta, &map, c), scored_on, fit_on);
                if err < best.0 {
                    *best = (err, c);
                }
            }
            Ok(())
        };
        // The form, the step and λ without noise (or at the given σ), then σ in the chosen
        // form and step, at the chosen λ and a tenth of it.
        let lambdas: Vec<f64> = s.lambda.map_or(LAMBDAS.to_vec(), |l| vec![l]);
        let forms: Vec<StepForm> = s.form.map_or(FORMS.to_vec(), |f| vec![f]);
        // A control-affine step whose map output exceeds the core's bound is not a candidate
        // (given explicitly, `two_stage` refuses it before the fit).
        let affine_fits = pscm_core::linear::step_map_outputs(s.d_o, s.d_a, s.lags, true)
            <= pscm_core::features::MAX_FEATURE_INPUT;
        let steps: Vec<bool> = s.affine.map_or(
            if affine_fits {
                vec![false, true]
            } else {
                vec![false]
            },
            |a| vec![a],
        );
        for &form in &forms {
            for &affine in &steps {
                score(&mut best, (form, affine), given.noise, &lambdas)?;
            }
        }
        if s.noise.is_none() {
            let at = best.1;
            let lambdas = match s.lambda {
                Some(l) => vec![l],
                None => vec![at.lambda, at.lambda / 10.0],
            };
            for &sigma in NOISES.iter().filter(|&&x| x > 0.0) {
                score(&mut best, (at.form, at.affine), sigma, &lambdas)?;
            }
        }
        best.1
    } else {
        given
    };
    let map = design.map(chosen.form, chosen.affine, chosen.bandwidth_scale);
    let theta = design.solve_blocks(
        &map,
        chosen.form,
        chosen.affine,
        0..design.rows.len(),
        chosen.noise,
        &[chosen.lambda],
    )?;
    let mut fitted = design.assemble(&theta[0], &map, chosen);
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

/// The blocks of `features` frequencies at most `block` each ("Blocks"): ⌈D/B⌉ ranges of
/// nearly equal length (`b·D/m .. (b+1)·D/m`), covering `0..D` in order; one empty range for
/// D = 0 (the linear step alone).
fn blocks(features: usize, block: usize) -> Vec<std::ops::Range<usize>> {
    let m = features.div_ceil(block.max(1)).max(1);
    (0..m)
        .map(|b| b * features / m..(b + 1) * features / m)
        .collect()
}

/// Row of the solve's design for the regressor `r`:
/// `[D^{−1/2}cos(Ωs) ; D^{−1/2}sin(Ωs) ; r' ; 1]`, the terms the core's rollout computes (`s`
/// the map's standardised `r`; `r'` is `r` with the oldest action, which `W_1` does not read,
/// at 0). Control-affine (`layout.affine`): each feature `φ_j` of the first part becomes
/// `[φ_j, w_1·φ_j, …, w_m·φ_j]` (the regressor's actions, module doc).
pub(crate) fn features(map: &FeatureMap, layout: Layout, r: &[f64], out: &mut [f64]) {
    let (nf, n) = (map.num_freqs, r.len());
    let s: Vec<f64> = (0..n)
        .map(|c| (r[c] - map.offset[c]) * map.inv_scale[c])
        .collect();
    let scale = 1.0 / (nf.max(1) as f64).sqrt();
    let u: Vec<f64> = (0..nf)
        .map(|j| (0..n).map(|c| s[c] * map.freqs[j * n + c]).sum())
        .collect();
    let per = 1 + layout.terms();
    let lin = 2 * nf * per;
    if per == 1 {
        let (cos, rest) = out.split_at_mut(nf);
        crate::fit::trig::scaled_sin_cos(&u, scale, &mut rest[..nf], cos);
    } else {
        let mut phi = vec![0.0; 2 * nf];
        let (cos, sin) = phi.split_at_mut(nf);
        crate::fit::trig::scaled_sin_cos(&u, scale, sin, cos);
        let w: Vec<f64> = pscm_core::linear::affine_inputs(layout.d_o, layout.d_a, layout.lags)
            .map(|c| r[c])
            .collect();
        for (j, &f) in phi.iter().enumerate() {
            let row = &mut out[j * per..(j + 1) * per];
            row[0] = f;
            for (o, &wi) in row[1..].iter_mut().zip(&w) {
                *o = wi * f;
            }
        }
    }
    let unread = layout.unread();
    for c in 0..n {
        out[lin + c] = if unread.contains(&c) { 0.0 } else { r[c] };
    }
    out[lin + n] = 1.0;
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
    // W_1 has a row per input and the constant; its columns are d_o (a control-affine
    // map's output is wider).
    let rows = f.map.input_dim() + 1;
    LinearRef {
        lags,
        w: Tensor::f64(&f.w, rows, f.w.len() / rows),
        recursive: Some(f.map.as_core()),
        form: f.form,
        affine: f.affine,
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

    /// `trajectories` synth trajectories of `steps` steps.
    fn synth(trajectories: usize, steps: usize) -> crate::data::Dataset {
        generate(&SynthConfig {
            trajectories,
            steps,
            ..SynthConfig::default()
        })
    }

    /// The standardisation and units of the tests' one-dimensional synth data.
    struct TestUnits {
        obs: FeatureMap,
        act: FeatureMap,
        mean: [f64; 1],
        scale: [f64; 1],
    }

    impl TestUnits {
        fn new() -> Self {
            TestUnits {
                obs: z_map(vec![0.1], vec![1.7]),
                act: z_map(vec![0.0], vec![3.0]),
                mean: [0.05],
                scale: [0.6],
            }
        }

        /// A path of 12 features in blocks of `block`, the rest as given.
        fn setup(
            &self,
            k: usize,
            lags: usize,
            block: usize,
            lambda: Option<f64>,
            noise: Option<f64>,
            (form, affine): (Option<StepForm>, Option<bool>),
        ) -> Setup<'_> {
            Setup {
                d_o: 1,
                d_a: 1,
                k,
                lags,
                features: 12,
                block,
                lambda,
                noise,
                bandwidth_scale: None,
                form,
                affine,
                seed: 4,
                bandwidth_percentile: 50.0,
                bandwidth_rows: 500,
                refine: 0,
                z: Standardise {
                    obs: &self.obs,
                    act: &self.act,
                },
                obs_mean: &self.mean,
                obs_scale: &self.scale,
            }
        }
    }

    /// Blocks cover the features in order, nearly equal, none above the block size.
    #[test]
    fn blocks_split_the_features_nearly_equally() {
        assert_eq!(blocks(2000, 2000), vec![0..2000]);
        assert_eq!(
            blocks(8000, 2000),
            [0..2000, 2000..4000, 4000..6000, 6000..8000]
        );
        assert_eq!(blocks(4096, 2000), [0..1365, 1365..2730, 2730..4096]);
        assert_eq!(blocks(12, 5), [0..4, 4..8, 8..12]);
        assert_eq!(blocks(0, 2000), vec![0..0]);
        for (d, b) in [(1, 1), (7, 3), (2001, 2000), (9999, 4096)] {
            let r = blocks(d, b);
            assert_eq!((r[0].start, r[r.len() - 1].end), (0, d));
            assert!(r.windows(2).all(|w| w[0].end == w[1].start));
            assert!(r.iter().all(|x| x.len() <= b && x.len() + 1 >= d / r.len()));
        }
    }

    /// A blocked fit predicts the average of its blocks' own ridge regressions weighted by
    /// their sizes: each block's features at its own `D_b^{−1/2}` scale, solved alone, and
    /// the combined map at `D^{−1/2}` agree on every training row.
    #[test]
    fn a_blocked_fit_is_the_size_weighted_mean_of_its_blocks_ridges() {
        let ds = synth(3, 50);
        let trajs: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let u = TestUnits::new();
        let (lambda, form) = (1e-3, StepForm::Differences);
        for affine in [false, true] {
            let s = u.setup(1, 2, 5, Some(lambda), Some(0.0), (Some(form), Some(affine)));
            let design = Design::build(&s, &trajs);
            let layout = design.layout(affine);
            let map = design.map(form, affine, 1.0);
            let rows = 0..design.rows.len();
            let theta = design
                .solve_blocks(&map, form, affine, rows.clone(), 0.0, &[lambda])
                .unwrap();
            let choice = Choice {
                form,
                affine,
                lambda,
                noise: 0.0,
                bandwidth_scale: 1.0,
            };
            let f = design.assemble(&theta[0], &map, choice);
            let n = design.r.ncols();
            let (mut x, mut y) = (vec![0.0; n], [0.0]);
            let predict = |m: &FeatureMap, theta: &[f64], x: &[f64]| -> f64 {
                let mut feat = vec![0.0; layout.width(m.num_freqs)];
                features(m, layout, x, &mut feat);
                feat.iter().zip(theta).map(|(a, b)| a * b).sum()
            };
            let combined: Vec<f64> = f.map.proj.iter().chain(&f.w).copied().collect();
            let parts: Vec<(f64, FeatureMap, Vec<f64>)> = blocks(12, 5)
                .into_iter()
                .map(|b| {
                    let sub = FeatureMap {
                        num_freqs: b.len(),
                        freqs: map.freqs[b.start * n..b.end * n].to_vec(),
                        ..map.clone()
                    };
                    let t = design
                        .system(&sub, form, affine, rows.clone(), 0.0)
                        .solve(lambda, "block")
                        .unwrap();
                    let t = (0..t.nrows())
                        .map(|i| t[(i, 0)] * design.y_scale[0])
                        .collect();
                    (b.len() as f64 / 12.0, sub, t)
                })
                .collect();
            assert_eq!(parts.len(), 3);
            for row in rows {
                design.row(row, 0.0, form, &mut x, &mut y);
                let want: f64 = parts.iter().map(|(w, m, t)| w * predict(m, t, &x)).sum();
                let got = predict(&f.map, &combined, &x);
                assert!(
                    (got - want).abs() < 1e-10 * (1.0 + want.abs()),
                    "affine {affine} row {row}: combined {got}, blocks' mean {want}"
                );
            }
        }
    }

    /// What the ridge fits is what the core rolls out: for each form, with and without the
    /// history noise, the design's one-step prediction `[U_r ; W_1]ᵀ[z_r(x) ; x ; 1]` of every
    /// training row equals the core's forecast at k = 1 from that row's history, the oldest
    /// action has no weight, and the choice on validation picks from the grids.
    #[test]
    fn the_design_is_the_cores_one_step_in_each_form() {
        let ds = synth(4, 60);
        let trajs: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let u = TestUnits::new();
        let kinds = FORMS
            .into_iter()
            .flat_map(|f| [(f, 12, false), (f, 5, false), (f, 12, true), (f, 5, true)]);
        for (form, block, affine) in kinds {
            for noise in [0.0, 0.01] {
                let step = (Some(form), Some(affine));
                let s = u.setup(1, 3, block, Some(1e-4), Some(noise), step);
                let f = fit(&s, &trajs[..3], &[]).unwrap();
                assert_eq!((f.form, f.noise, f.lambda), (form, noise, 1e-4));
                assert_eq!(f.affine, affine);
                // W_1's row of a_{t−L} (index d_o = 1) and the map's inverse scale there.
                assert_eq!((f.w[1], f.map.inv_scale[1]), (0.0, 0.0));
                let design = Design::build(&s, &trajs[..3]);
                let (lo, hi) = observation_range(&trajs[..3], 1);
                // A range that never binds: the comparison is of the step alone.
                let (lo, hi) = ([lo[0] - 100.0], [hi[0] + 100.0]);
                let units = units(&s, &lo, &hi);
                let lin = linear_ref(&f, s.lags);
                let n = design.r.ncols();
                let layout = design.layout(affine);
                let width = layout.width(f.map.num_freqs);
                let (mut x, mut y, mut feat, mut out) =
                    (vec![0.0; n], [0.0], vec![0.0; width], [0.0]);
                // The projection's flat order is the design's (d_o = 1).
                let rows = f.map.proj.len();
                assert_eq!(rows + n + 1, width);
                for (row, &(i, t)) in design.rows.iter().enumerate() {
                    design.row(row, 0.0, form, &mut x, &mut y);
                    features(&f.map, layout, &x, &mut feat);
                    let dz: f64 = (0..rows).map(|j| feat[j] * f.map.proj[j]).sum::<f64>()
                        + (0..=n).map(|j| feat[rows + j] * f.w[j]).sum::<f64>();
                    let last = trajs[i].obs[t - 1];
                    let level = (u.obs.inv_scale[0] * (last - u.obs.offset[0]) + dz)
                        / u.obs.inv_scale[0]
                        + u.obs.offset[0];
                    window_forecast(&s, &lin, &units, trajs[i], t, &mut out);
                    let core = out[0] * u.scale[0] + u.mean[0];
                    assert!(
                        (core - level).abs() < 1e-9 * (1.0 + level.abs()),
                        "{form:?} affine {affine} σ {noise} row {row}: core {core}, design {level}"
                    );
                }
            }
        }
        // Chosen on validation: from the grids.
        let s = u.setup(5, 2, 12, None, None, (None, None));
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
