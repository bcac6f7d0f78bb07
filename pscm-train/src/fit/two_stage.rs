//! Two-stage regression, end to end (docs/algorithm.md §1–4): windows → features → stage 1 →
//! state projection → stage 2 → horizon predictor. Consistent, with no local optima.

use crate::data::{Trajectory, observation_range};
use crate::fit::config::{Config, ConfigError, DEFAULT_RECURSIVE_BLOCK};
use crate::fit::features::{FeatureConfig, FeatureMap};
use crate::fit::linear::{self, Shape as LinearShape, Standardise};
use crate::fit::model::{DimsRecord, LinearPath, MODEL_FORMAT, Model};
use crate::fit::stage1::Stage1Op;
use crate::fit::windows::{Standardizer, Windows};
use crate::fit::{bilinear, recursive};
use crate::linalg::rows::{CACHE_BYTES, Rows, kron_into, row_of};
use crate::linalg::{LinalgError, RsvdConfig, project_on_left_singular_vectors, ridge};
use faer::Mat;
use pscm_core::linear::StepForm;

/// Stream ids of the feature maps' frequencies (part of the model definition).
pub mod streams {
    /// History h_t.
    pub const HISTORY: u64 = 0;
    /// Observation o_t.
    pub const OBS: u64 = 1;
    /// Action a_t.
    pub const ACT: u64 = 2;
    /// Future observations ō_t.
    pub const FUT_OBS: u64 = 3;
    /// Future actions ā_t.
    pub const FUT_ACT: u64 = 4;
}

/// Why a fit failed.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    /// A setting is out of range.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The data yields no training window.
    #[error("no training window: every training trajectory needs at least L+k+1 = {needed} steps")]
    NoWindows {
        /// L+k+1.
        needed: usize,
    },
    /// A regression or decomposition failed.
    #[error(transparent)]
    Linalg(#[from] LinalgError),
    /// The bilinear filter's fit failed.
    #[error(transparent)]
    Bilinear(#[from] bilinear::BilinearError),
    /// A tensor became non-finite.
    #[error("{what} is not finite (the data or λ give an ill-posed regression)")]
    NonFinite {
        /// Which tensor.
        what: &'static str,
    },
}

pub use crate::linalg::rows::row_major;

/// The filter's fitted operators, before they become the model's tensors.
enum Filter {
    /// Kernel Bayes rule: `(p_ξo, p_ξa, p_oo)` and W_ex, W_oo, U_ξa, U_oo, U_ξo.
    Kbr {
        dims: (usize, usize, usize),
        w_ex: Mat<f64>,
        w_oo: Mat<f64>,
        u_xa: Mat<f64>,
        u_oo: Mat<f64>,
        u_xo: Mat<f64>,
    },
    /// The bilinear filter.
    Bilinear(crate::fit::model::Bilinear),
}

/// Appends a column of ones (the constant history feature, K_h = p+1).
fn with_ones(m: &Mat<f64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols() + 1, |i, j| {
        if j < m.ncols() { m[(i, j)] } else { 1.0 }
    })
}

/// Projected tensor feature `ξ_t = Uᵀ(x_t)` for rows `x_t`: fits `U` by
/// randomised SVD and returns (`U`, the projected rows).
fn project_rows(
    rows: Rows<'_>,
    p: usize,
    rsvd: RsvdConfig,
    seed: u64,
    what: &str,
) -> Result<(Mat<f64>, Mat<f64>), LinalgError> {
    // Kept in memory when small: the randomised SVD makes 4 passes (the last one projects).
    let rows = rows.cached(CACHE_BYTES);
    project_on_left_singular_vectors(&rows, p, rsvd, seed, what)
}

fn check_finite(what: &'static str, xs: &[f64]) -> Result<(), LearnError> {
    if xs.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(LearnError::NonFinite { what })
    }
}

/// Fits a PSCM on training trajectories. `progress` is told each stage's name.
pub fn fit(
    train: &[&Trajectory],
    d_o: usize,
    d_a: usize,
    cfg: &Config,
    progress: &dyn Fn(&str),
) -> Result<Model, LearnError> {
    fit_validated(train, &[], d_o, d_a, cfg, progress)
}

/// [`fit`], with validation trajectories for the settings the fit chooses itself (the
/// recursive path's λ and history noise, [`recursive::fit`]); without any, it holds out part
/// of `train` for them.
pub fn fit_validated(
    train: &[&Trajectory],
    val: &[&Trajectory],
    d_o: usize,
    d_a: usize,
    cfg: &Config,
    progress: &dyn Fn(&str),
) -> Result<Model, LearnError> {
    cfg.check()?;
    let raw_train = train;
    // With `increments`, every stage sees Δo_t in place of o_t.
    let fed: Vec<_> = train
        .iter()
        .map(|t| t.filter_input(d_o, cfg.increments))
        .collect();
    let train: Vec<&Trajectory> = fed.iter().map(|t| &**t).collect();
    let train = &train[..];
    let (l, k) = (cfg.past, cfg.horizon);
    progress("windows");
    let std = Standardizer::fit(train, d_o, d_a, cfg.standardize);
    let w = Windows::build(train, &std, l, k);
    if w.is_empty() {
        return Err(LearnError::NoWindows {
            needed: cfg.min_train_len(),
        });
    }
    let rsvd = RsvdConfig {
        oversample: cfg.oversample,
        power_iters: cfg.power_iters,
    };
    let fcfg = FeatureConfig {
        num_freqs: cfg.num_freqs,
        out_dim: cfg.p,
        bandwidth_percentile: cfg.bandwidth_percentile,
        bandwidth_rows: cfg.bandwidth_rows,
        rsvd,
        seed: cfg.seed,
        orthogonal: cfg.orthogonal_features,
    };
    let inv = |s: &[f64]| s.iter().map(|x| 1.0 / x).collect::<Vec<f64>>();
    let repeat = |v: &[f64], n: usize| {
        v.iter()
            .copied()
            .cycle()
            .take(v.len() * n)
            .collect::<Vec<f64>>()
    };

    // §2 features. History maps see standardised data already (offset 0, scale 1); the maps
    // the filter uses carry the standardisation so they take raw inputs.
    progress("features: history");
    let (_hist_map, phi_h) = FeatureMap::fit_with(
        w.hist.as_ref(),
        vec![0.0; w.hist.ncols()],
        vec![1.0; w.hist.ncols()],
        streams::HISTORY,
        &fcfg,
        cfg.history_linear,
        "U_h",
    )?;
    progress("features: observation");
    let (obs_map, phi_o) = FeatureMap::fit(
        w.obs.as_ref(),
        std.obs_mean.clone(),
        inv(&std.obs_scale),
        streams::OBS,
        &fcfg,
        "U_o",
    )?;
    progress("features: action");
    let (act_map, phi_a) = FeatureMap::fit(
        w.act.as_ref(),
        std.act_mean.clone(),
        inv(&std.act_scale),
        streams::ACT,
        &fcfg,
        "U_a",
    )?;
    progress("features: future observations");
    let (fut_obs_map, psi_o) = FeatureMap::fit(
        w.fut_obs.as_ref(),
        repeat(&std.obs_mean, k),
        repeat(&inv(&std.obs_scale), k),
        streams::FUT_OBS,
        &fcfg,
        "U_fo",
    )?;
    progress("features: future actions");
    let (fut_act_map, psi_a) = FeatureMap::fit(
        w.fut_act.as_ref(),
        repeat(&std.act_mean, k),
        repeat(&inv(&std.act_scale), k),
        streams::FUT_ACT,
        &fcfg,
        "U_fa",
    )?;

    let h = with_ones(&phi_h);
    // ψ(ō_{t+1}) is the next window's ψ(ō_t) but at each trajectory's last window.
    let psi_o_next = w.shifted(&psi_o, &fut_obs_map.apply_std(w.last_fut_obs_next.as_ref()));
    let psi_a_next = w.shifted(&psi_a, &fut_act_map.apply_std(w.last_fut_act_next.as_ref()));
    let n = w.len();
    let (p_o, p_a, p_fo, p_fa) = (phi_o.ncols(), phi_a.ncols(), psi_o.ncols(), psi_a.ncols());

    let seed = cfg.seed;
    // §3 stage 1 of the state: S_t from (ψo, ψa).
    progress("stage 1");
    let s_op = Stage1Op::fit(
        cfg.method,
        &h,
        &psi_o,
        &psi_a,
        cfg.lambda,
        "stage 1 (ψo|ψa)",
    )?;

    // State projection: q_t = U_stᵀ vec(S_t).
    progress("state projection");
    // The stage-1 operators of every window, once (5 passes follow) when they fit in memory.
    let s_rows = s_op.rows(&h).cached(CACHE_BYTES);
    let (u_st, q) = project_on_left_singular_vectors(&s_rows, cfg.p, rsvd, seed ^ 0x13, "U_st")?;
    check_finite("stage-1 states q_t", &row_major(&q))?;
    let p = q.ncols();
    let q0: Vec<f64> = (0..p)
        .map(|j| (0..n).map(|t| q[(t, j)]).sum::<f64>() / n as f64)
        .collect();

    // The filter: kernel Bayes rule's operators (§2–4), or the bilinear filter fitted to
    // carry q_t to q_{t+1} (§5b), which needs none of them.
    let filter = match &cfg.bilinear {
        Some(b) => {
            progress("bilinear filter");
            let inputs = bilinear::Inputs {
                q: &q,
                phi_o: &phi_o,
                phi_a: &phi_a,
                last: &w.last,
            };
            Filter::Bilinear(bilinear::fit(&inputs, b.rank, cfg.lambda, seed)?)
        }
        None => {
            // Derived tensor features, each projected to p by randomised SVD.
            progress("features: extended and covariance");
            // ξo_t = U_ξoᵀ(ψo_{t+1} ⊗ φ_o(o_t))
            let xo_rows = Rows::from_fn(p_fo * p_o, n, |t, out| {
                kron_into(&row_of(&psi_o_next, t), &row_of(&phi_o, t), out)
            });
            let (u_xo, xi_o) = project_rows(xo_rows, cfg.p, rsvd, seed ^ 0x10, "U_ξo")?;
            // ξa_t = U_ξaᵀ(φ_a(a_t) ⊗ ψa_{t+1})
            let xa_rows = Rows::from_fn(p_a * p_fa, n, |t, out| {
                kron_into(&row_of(&phi_a, t), &row_of(&psi_a_next, t), out)
            });
            let (u_xa, xi_a) = project_rows(xa_rows, cfg.p, rsvd, seed ^ 0x11, "U_ξa")?;
            // φoo_t = U_ooᵀ vec(φ_o φ_oᵀ)
            let oo_rows = Rows::from_fn(p_o * p_o, n, |t, out| {
                let f = row_of(&phi_o, t);
                kron_into(&f, &f, out)
            });
            let (u_oo, phi_oo) = project_rows(oo_rows, cfg.p, rsvd, seed ^ 0x12, "U_oo")?;

            // §3 stage 1: P_t from (ξo, ξa), R_t from (φoo, φa).
            progress("stage 1: extended and covariance");
            let p_op = Stage1Op::fit(cfg.method, &h, &xi_o, &xi_a, cfg.lambda, "stage 1 (ξo|ξa)")?;
            let r_op = Stage1Op::fit(
                cfg.method,
                &h,
                &phi_oo,
                &phi_a,
                cfg.lambda,
                "stage 1 (φoo|φa)",
            )?;
            // §4 stage 2: W_ex: q → vec(P_t), W_oo: q → vec(R_t).
            progress("stage 2");
            let q_rows = Rows::of(&q);
            let w_ex = ridge(&q_rows, &p_op.rows(&h), cfg.lambda, "stage 2 W_ex")?;
            let w_oo = ridge(&q_rows, &r_op.rows(&h), cfg.lambda, "stage 2 W_oo")?;
            Filter::Kbr {
                dims: (xi_o.ncols(), xi_a.ncols(), phi_oo.ncols()),
                w_ex,
                w_oo,
                u_xa,
                u_oo,
                u_xo,
            }
        }
    };

    let qa_rows = Rows::from_fn(p * p_fa, n, |t, out| {
        kron_into(&row_of(&q, t), &row_of(&psi_a, t), out)
    });
    let (w_h, linear, target) = match &cfg.linear {
        // Horizon predictor W_h = W_h1·W_dec: W_h1 = ridge(q⊗ψa → ψo), W_dec = ridge(ψo → ō).
        None => {
            progress("horizon predictor");
            let w_h1 = ridge(&qa_rows, &Rows::of(&psi_o), cfg.lambda, "W_h1")?;
            let w_dec = ridge(
                &Rows::of(&psi_o),
                &Rows::of(&w.fut_obs),
                cfg.lambda,
                "W_dec",
            )?;
            (&w_h1 * &w_dec, None, w.fut_obs.clone())
        }
        // The linear path first, W_lin = ridge(x_t → ō); then the horizon predictor on what
        // it leaves, W_h = ridge(q⊗ψa → ō − W_linᵀx).
        Some(lin) => {
            progress("linear path");
            let shape = LinearShape {
                d_o,
                d_a,
                k,
                lags: lin.lags,
            };
            let history = lin.lags.saturating_mul(d_o + d_a);
            if history > pscm_core::filter::HOST_HISTORY_CAPACITY {
                return Err(LearnError::Config(ConfigError {
                    field: "linear.lags",
                    value: lin.lags.to_string(),
                    expected: "too many for these dimensions: L·(d_o + d_a) must be at most 4096 (the host state's history capacity)",
                }));
            }
            let z = Standardise {
                obs: &obs_map,
                act: &act_map,
            };
            let (left, path) = match &lin.recursive {
                None => {
                    let w_lin = linear::fit(shape, z, train, &w.index, &w.fut_obs, lin.lambda)?;
                    let left = linear::residuals(shape, z, train, &w.index, &w.fut_obs, &w_lin);
                    let path = LinearPath {
                        lags: lin.lags,
                        form: StepForm::Levels,
                        affine: false,
                        w: row_major(&w_lin),
                        recursive: None,
                        recursive_lambda: None,
                        recursive_noise: None,
                        recursive_bandwidth: None,
                        recursive_refined: None,
                    };
                    (left, path)
                }
                // The recursive form: the one-step predictor, then what its rollout leaves
                // of each window.
                Some(rc) => {
                    let n = lin.lags * (d_o + d_a) + d_a;
                    if n > pscm_core::features::MAX_FEATURE_INPUT {
                        return Err(LearnError::Config(ConfigError {
                            field: "linear.lags",
                            value: lin.lags.to_string(),
                            expected: "too many for the recursive form: its one-step map takes L·(d_o + d_a) + d_a inputs, at most 128 (the core's feature-map bound); lower --linear or use --recursive 0",
                        }));
                    }
                    let outputs = pscm_core::linear::step_map_outputs(d_o, d_a, lin.lags, true);
                    if rc.affine == Some(true) && outputs > pscm_core::features::MAX_FEATURE_INPUT {
                        return Err(LearnError::Config(ConfigError {
                            field: "linear.recursive.affine",
                            value: "true".into(),
                            expected: "a control-affine step of at most 128 outputs: (1 + L·d_a)·d_o is above it; lower --linear or use --recursive-affine false",
                        }));
                    }
                    let setup = recursive::Setup {
                        d_o,
                        d_a,
                        k,
                        lags: lin.lags,
                        features: rc.features,
                        block: rc.block.unwrap_or(DEFAULT_RECURSIVE_BLOCK),
                        lambda: rc.lambda,
                        noise: rc.noise,
                        bandwidth_scale: rc.bandwidth,
                        form: rc.form,
                        affine: rc.affine,
                        seed: cfg.seed,
                        bandwidth_percentile: cfg.bandwidth_percentile,
                        bandwidth_rows: cfg.bandwidth_rows,
                        refine: rc.refine,
                        z,
                        obs_mean: &std.obs_mean,
                        obs_scale: &std.obs_scale,
                    };
                    let fitted = recursive::fit(&setup, train, val)?;
                    let (lo, hi) = observation_range(train, d_o);
                    let units = recursive::units(&setup, &lo, &hi);
                    let core = recursive::linear_ref(&fitted, lin.lags);
                    let mut left = w.fut_obs.clone();
                    let mut out = vec![0.0; k * d_o];
                    for (row, &(i, t)) in w.index.iter().enumerate() {
                        recursive::window_forecast(&setup, &core, &units, train[i], t, &mut out);
                        for (c, v) in out.iter().enumerate() {
                            left[(row, c)] -= v;
                        }
                    }
                    let path = LinearPath {
                        lags: lin.lags,
                        form: fitted.form,
                        affine: fitted.affine,
                        w: fitted.w.clone(),
                        recursive: Some(fitted.map.clone()),
                        recursive_lambda: Some(fitted.lambda),
                        recursive_noise: Some(fitted.noise),
                        recursive_bandwidth: Some(fitted.bandwidth_scale),
                        recursive_refined: fitted.refined,
                    };
                    (left, path)
                }
            };
            progress("horizon predictor");
            let w_h = ridge(
                &qa_rows,
                &Rows::of(&left),
                cfg.lambda,
                "W_h on the residuals",
            )?;
            check_finite("W_lin", &path.w)?;
            (w_h, Some(path), left)
        }
    };

    // The range of what the filter took (Δo for a model of increments): the core's clamp.
    let (obs_min, obs_max) = observation_range(train, d_o);
    // The observations' own range: the protocol's clamp of the summed forecasts.
    let level_range = cfg.increments.then(|| observation_range(raw_train, d_o));
    let empty = Vec::new;
    let (kbr_dims, [w_ex, w_oo, u_xa, u_oo, u_xo, u_st], bilinear) = match filter {
        Filter::Kbr {
            dims,
            w_ex,
            w_oo,
            u_xa,
            u_oo,
            u_xo,
        } => (
            (p_fo, dims.0, dims.1, dims.2),
            [w_ex, w_oo, u_xa, u_oo, u_xo, u_st].map(|m| row_major(&m)),
            None,
        ),
        Filter::Bilinear(b) => ((0, 0, 0, 0), [(); 6].map(|_| empty()), Some(b)),
    };
    let mut model = Model {
        format: MODEL_FORMAT,
        config: cfg.clone(),
        dims: DimsRecord {
            d_o,
            d_a,
            k,
            p,
            p_o,
            p_a,
            p_fo: kbr_dims.0,
            p_fa,
            p_xo: kbr_dims.1,
            p_xa: kbr_dims.2,
            p_oo: kbr_dims.3,
        },
        obs_map,
        act_map,
        fut_act_map,
        w_ex,
        w_oo,
        u_xa,
        u_oo,
        u_xo,
        u_st,
        w_h: row_major(&w_h),
        q0,
        obs_mean: std.obs_mean.clone(),
        obs_scale: std.obs_scale.clone(),
        obs_min,
        obs_max,
        level_range,
        linear,
        refined_lambda_filter: None,
        bilinear,
    };
    // The bilinear filter's states are its own, not the stage-1 estimates W_h was fitted
    // on: the horizon predictor again, on the states it will see, W_h = ridge(q⊗ψa → ō)
    // (ō less the linear path's part).
    if model.bilinear.is_some() {
        progress("horizon predictor on the bilinear filter's states");
        let qf = bilinear::filtered_states(&model, train, &w.index)?;
        let qa_rows = Rows::from_fn(p * p_fa, n, |t, out| {
            kron_into(&row_of(&qf, t), &row_of(&psi_a, t), out)
        });
        let w_h = ridge(
            &qa_rows,
            &Rows::of(&target),
            cfg.lambda,
            "W_h on the bilinear filter's states",
        )?;
        model.w_h = row_major(&w_h);
    }
    for (what, t) in [
        ("W_ex", &model.w_ex),
        ("W_oo", &model.w_oo),
        ("W_h", &model.w_h),
        ("q_0", &model.q0),
    ] {
        check_finite(what, t)?;
    }
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};

    #[test]
    fn linear_history_kernel_changes_stage_1_and_not_the_device_maps() {
        let ds = generate(&SynthConfig {
            trajectories: 4,
            steps: 80,
            ..SynthConfig::default()
        });
        let train: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let plain_cfg = Config {
            past: 6,
            horizon: 3,
            num_freqs: 80,
            p: 6,
            ..Config::default()
        };
        let cfg = Config {
            history_linear: true,
            ..plain_cfg.clone()
        };
        let plain = fit(&train, 1, 1, &plain_cfg, &|_| {}).unwrap();
        let linear = fit(&train, 1, 1, &cfg, &|_| {}).unwrap();
        // Same seed, same bits.
        assert_eq!(fit(&train, 1, 1, &cfg, &|_| {}).unwrap(), linear);
        // The maps the filter runs are the plain model's; the stage-1 results differ.
        assert_eq!(linear.obs_map, plain.obs_map);
        assert_eq!(linear.act_map, plain.act_map);
        assert_eq!(linear.fut_act_map, plain.fut_act_map);
        assert!(!linear.obs_map.linear && !linear.fut_act_map.linear);
        assert_ne!(linear.w_ex, plain.w_ex);
        assert_ne!(linear.q0, plain.q0);
        linear.as_core().unwrap();
        // The flag is recorded only when set.
        assert!(
            serde_json::to_string(&linear.config)
                .unwrap()
                .contains("history_linear")
        );
        assert!(
            !serde_json::to_string(&plain.config)
                .unwrap()
                .contains("history_linear")
        );
    }
}

#[cfg(test)]
mod recursive_tests {
    use super::*;
    use crate::data::synth::{SynthConfig, generate};
    use crate::eval::protocol::{DeviceModel, Protocol};
    use crate::fit::config::{LinearConfig, RecursiveConfig};

    /// On the nonlinear synthetic oscillator the recursive form (one step with random
    /// features, rolled out) forecasts the horizon better than the direct form of the same
    /// lags; its λ comes from the grid; `model.json` keeps it to the bit, and the f32 device
    /// path of its blob (format 5) stays within 0.1 % of the f64 reference.
    /// `--jobs` changes the time, not the model: 560 windows are 3 chunks of the streamed
    /// passes, computed on 1 thread or on 3, with and without a recursive linear path.
    #[test]
    fn a_fit_has_the_same_bits_on_one_thread_and_on_three() {
        let ds = generate(&SynthConfig {
            trajectories: 8,
            steps: 100,
            ..SynthConfig::default()
        });
        let train: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let small = Config {
            num_freqs: 40,
            p: 5,
            ..Config::default()
        };
        let recursive = Config {
            linear: Some(LinearConfig {
                lags: 2,
                lambda: 1e-3,
                recursive: Some(RecursiveConfig::new(30)),
            }),
            ..small.clone()
        };
        for cfg in [small, recursive] {
            let on = |jobs| {
                crate::parallel::with_jobs(jobs, || fit(&train, 1, 1, &cfg, &|_| {}).unwrap())
            };
            let (one, three) = (on(1), on(3));
            assert_eq!(
                serde_json::to_string(&one).unwrap(),
                serde_json::to_string(&three).unwrap()
            );
        }
    }

    #[test]
    fn the_recursive_form_beats_the_direct_one_on_a_nonlinear_system_and_exports() {
        let ds = generate(&SynthConfig {
            trajectories: 12,
            steps: 100,
            ..SynthConfig::default()
        });
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let (train, test) = all.split_at(9);
        let path = |recursive| Config {
            past: 6,
            horizon: 8,
            num_freqs: 100,
            p: 6,
            linear: Some(LinearConfig {
                lags: 2,
                lambda: 1e-3,
                recursive,
            }),
            ..Config::default()
        };
        let direct = fit(train, 1, 1, &path(None), &|_| {}).unwrap();
        let recursive = fit(train, 1, 1, &path(Some(RecursiveConfig::new(200))), &|_| {}).unwrap();
        let lin = recursive.linear.as_ref().unwrap();
        // λ from the grid (or a tenth of it, tried with the history noise).
        let l = lin.recursive_lambda.unwrap();
        assert!(
            recursive::LAMBDAS.iter().any(|&g| g == l || g / 10.0 == l),
            "{l}"
        );
        // A one-step regressor above the core's feature-map bound is refused, naming the lags.
        let wide = Config {
            linear: Some(LinearConfig {
                lags: 70,
                lambda: 1e-3,
                recursive: Some(RecursiveConfig::new(10)),
            }),
            ..path(None)
        };
        assert!(matches!(
            fit(train, 1, 1, &wide, &|_| {}),
            Err(LearnError::Config(ConfigError {
                field: "linear.lags",
                ..
            }))
        ));
        let protocol = Protocol::for_model(&recursive);
        let (d, r) = (
            protocol.mse(&direct, test).unwrap(),
            protocol.mse(&recursive, test).unwrap(),
        );
        assert!(
            r[7] < 0.5 * d[7],
            "h = 8: recursive {} against direct {}",
            r[7],
            d[7]
        );

        let json = serde_json::to_string(&recursive).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("model.json");
        std::fs::write(&file, json).unwrap();
        let back = Model::load(&file).unwrap();
        assert_eq!(protocol.mse(&back, test).unwrap(), r);

        let blob =
            crate::device::export::to_blob(&recursive, pscm_core::blob::WeightType::F32, true)
                .unwrap();
        // Format 5 for the levels' plain step, 6 for the differences', 7 for a control-affine
        // step.
        let version = match (lin.affine, lin.form) {
            (true, _) => 7,
            (false, StepForm::Levels) => 5,
            (false, StepForm::Differences) => 6,
        };
        assert_eq!(
            pscm_core::blob::parse_header(&blob).unwrap().version,
            version
        );
        device_agrees(&protocol, blob, test, &r);
        // Each step given, exported and run by the core alike.
        for affine in [false, true] {
            let given = fit(
                train,
                1,
                1,
                &path(Some(RecursiveConfig {
                    affine: Some(affine),
                    ..RecursiveConfig::new(50)
                })),
                &|_| {},
            )
            .unwrap();
            assert_eq!(given.linear.as_ref().unwrap().affine, affine);
            let protocol = Protocol::for_model(&given);
            let mse = protocol.mse(&given, test).unwrap();
            let blob =
                crate::device::export::to_blob(&given, pscm_core::blob::WeightType::F32, true)
                    .unwrap();
            let loaded = pscm_core::blob::load(&blob).unwrap();
            assert_eq!(loaded.parts().linear.unwrap().affine, affine);
            device_agrees(&protocol, blob, test, &mse);
        }

        // Refined through its rollout (stopped on validation): recorded, no worse on the
        // stopping trajectories, exported in the same format and run by the core alike.
        let (fit_on, val) = train.split_at(7);
        let refined_cfg = path(Some(RecursiveConfig {
            refine: 5,
            ..RecursiveConfig::new(200)
        }));
        let refined = fit_validated(fit_on, val, 1, 1, &refined_cfg, &|_| {}).unwrap();
        let lin = refined.linear.as_ref().unwrap();
        let report = lin.recursive_refined.unwrap();
        assert!(report.epochs >= 1, "{report:?}");
        assert!(report.stop_after <= report.stop_before, "{report:?}");
        let plain = fit_validated(
            fit_on,
            val,
            1,
            1,
            &path(Some(RecursiveConfig::new(200))),
            &|_| {},
        )
        .unwrap();
        assert!(plain.linear.as_ref().unwrap().recursive_refined.is_none());
        if report.best_epoch > 0 {
            assert_ne!(lin.w, plain.linear.as_ref().unwrap().w, "the weights moved");
        }
        let r = protocol.mse(&refined, test).unwrap();
        let blob = crate::device::export::to_blob(&refined, pscm_core::blob::WeightType::F32, true)
            .unwrap();
        device_agrees(&protocol, blob, test, &r);
    }

    /// The bilinear filter: fitted without the kernel-Bayes-rule operators (their dimensions
    /// 0), its states of norm ρ, better than the last observation, the same bits on one
    /// thread and on three, through `model.json` unchanged, and exported (format 8) and run by
    /// the core within the f32 and i16 tolerances; a refinement of it lowers the training
    /// loss it starts from.
    #[test]
    fn the_bilinear_filter_fits_refines_and_exports() {
        use crate::fit::config::BilinearConfig;
        let ds = generate(&SynthConfig {
            trajectories: 10,
            steps: 120,
            ..SynthConfig::default()
        });
        let all: Vec<&Trajectory> = ds.trajectories.iter().collect();
        let (train, test) = all.split_at(8);
        let cfg = Config {
            past: 6,
            horizon: 5,
            num_freqs: 100,
            p: 6,
            bilinear: Some(BilinearConfig { rank: 12 }),
            ..Config::default()
        };
        let m = fit(train, 1, 1, &cfg, &|_| {}).unwrap();
        let d = m.dims;
        assert_eq!((d.p_fo, d.p_xo, d.p_xa, d.p_oo), (0, 0, 0, 0));
        assert!(m.w_ex.is_empty() && m.u_st.is_empty());
        let b = m.bilinear.as_ref().unwrap();
        assert_eq!((b.rank, b.u_q.len(), b.u_out.len()), (12, 6 * 12, 12 * 6));
        let three = crate::parallel::with_jobs(3, || fit(train, 1, 1, &cfg, &|_| {}).unwrap());
        assert_eq!(m, three);
        // Every filtered state has the norm ρ.
        let core = m.as_core().unwrap();
        let mut state = Box::new(pscm_core::HostState::initial(&core).unwrap());
        for t in 0..20 {
            pscm_core::step(
                &core,
                &mut *state,
                &test[0].act[t..t + 1],
                &test[0].obs[t..t + 1],
            )
            .unwrap();
            let norm = state.as_slice().iter().map(|x| x * x).sum::<f64>().sqrt();
            assert!(
                (norm - b.radius).abs() < 1e-9 * b.radius,
                "{norm} {}",
                b.radius
            );
        }
        let protocol = Protocol::for_model(&m);
        let mse = protocol.mse(&m, test).unwrap();
        let last = protocol
            .mse(&crate::eval::baselines::LastObs { d_o: 1, k: 5 }, test)
            .unwrap();
        assert!(
            mse[4] < last[4],
            "h = 5: {} against last-obs {}",
            mse[4],
            last[4]
        );
        let json = serde_json::to_string(&m).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("model.json");
        std::fs::write(&file, json).unwrap();
        assert_eq!(Model::load(&file).unwrap(), m);
        for (kind, tolerance) in [
            (pscm_core::blob::WeightType::F32, 1e-3),
            (pscm_core::blob::WeightType::I16, 1e-2),
            // The integer path, its factors stored transposed (BLOB.md "q15"): the 2 %.
            (pscm_core::blob::WeightType::Q15, 2e-2),
        ] {
            let blob = crate::device::export::to_blob(&m, kind, true).unwrap();
            assert_eq!(pscm_core::blob::parse_header(&blob).unwrap().version, 8);
            assert!(pscm_core::blob::load(&blob).unwrap().bilinear().is_some());
            let device = protocol.mse(&DeviceModel { blob }, test).unwrap();
            for (h, (a, b)) in device.iter().zip(&mse).enumerate() {
                assert!(
                    (a - b).abs() <= tolerance * b,
                    "{kind:?} h = {}: {a} against f64 {b}",
                    h + 1
                );
            }
        }
        // The refinement moves the factors and lowers the loss it starts from.
        let seqs: Vec<crate::refine::Sequence> = train
            .iter()
            .map(|t| crate::refine::Sequence::new(&m, t))
            .collect();
        let refs: Vec<&crate::refine::Sequence> = seqs.iter().collect();
        let rcfg = crate::fit::config::RefineConfig {
            iterations: 20,
            ..Default::default()
        };
        let start = crate::refine::Params::of(&m);
        let before = crate::refine::loss_and_grad(&m, &start, &refs, &rcfg, None).unwrap();
        let mut refined = m.clone();
        crate::refine::refine(&mut refined, train, &[], &rcfg, &|_, _, _| {
            std::ops::ControlFlow::Continue(())
        })
        .unwrap();
        let after = crate::refine::Params::of(&refined);
        assert_ne!(after.bl_q, start.bl_q, "the factors moved");
        let loss = crate::refine::loss_and_grad(&refined, &after, &refs, &rcfg, None).unwrap();
        assert!(loss < before, "refined {loss} against {before}");
    }

    /// The f32 blob's forecasts score within 0.1 % of the f64 model's `host` MSE.
    fn device_agrees(protocol: &Protocol, blob: Vec<u8>, test: &[&Trajectory], host: &[f64]) {
        let device = protocol.mse(&DeviceModel { blob }, test).unwrap();
        for (h, (a, b)) in device.iter().zip(host).enumerate() {
            assert!(
                (a - b).abs() <= 1e-3 * b.max(1e-6),
                "h = {}: f32 {a} against f64 {b}",
                h + 1
            );
        }
    }
}
