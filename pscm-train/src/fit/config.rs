//! Hyper-parameters of a PSCM, checked once before any work (defaults: the paper's).

use crate::optim::Optimizer;
use serde::{Deserialize, Serialize};

/// Steps at the start of every trajectory that are scored by no loss and no metric: the
/// filter's warm-up from q_0. The evaluation protocol (docs/algorithm.md §8) starts its windows at
/// i ≥ `BURN_IN`, and the refinement's loss skips the same steps by default.
pub const BURN_IN: usize = 10;

/// The values of the settings a user leaves out (`train --preset`): pscm's defaults, the
/// best combination of the accuracy levers found on validation (docs/ACCURACY.md), or the
/// paper's settings. Both share every other default (L = 20, k = 10, D = 1000, p = 20,
/// λ = 1e-3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A recursive linear path of 2 lags and 2000 random features beside the state, refined
    /// through its rollout for up to 60 epochs, and 300 epochs of refinement of the whole
    /// filter but its frequencies (`--linear 2 --recursive 2000 --recursive-refine 60
    /// --refine 300 --refine-scope filter`; `--recursive 0` gives the direct path, of 5 lags
    /// unless `--linear` says otherwise).
    Pscm,
    /// The paper's PSCM: no linear path, no refinement.
    Paper,
}

impl Preset {
    /// Lags of the linear path (0: none), for its recursive form or its direct one.
    pub fn linear_lags(self, recursive: bool) -> usize {
        match (self, recursive) {
            (Preset::Pscm, false) => 5,
            (Preset::Pscm, true) => 2,
            (Preset::Paper, false) => 0,
            (Preset::Paper, true) => 2,
        }
    }

    /// Random features of the linear path's recursive form (0: the direct form).
    pub fn recursive_features(self) -> usize {
        match self {
            Preset::Pscm => 2000,
            Preset::Paper => 0,
        }
    }

    /// Epochs of the recursive path's refinement through its rollout (0: none).
    pub fn recursive_refine_epochs(self) -> usize {
        match self {
            Preset::Pscm => 60,
            Preset::Paper => 0,
        }
    }

    /// Epochs of refinement (0: none).
    pub fn refine_epochs(self) -> usize {
        match self {
            Preset::Pscm => 300,
            Preset::Paper => 0,
        }
    }

    /// What the refinement moves.
    pub fn refine_scope(self) -> RefineScope {
        match self {
            Preset::Pscm => RefineScope::Filter,
            Preset::Paper => RefineScope::Weights,
        }
    }
}

/// Which stage-1 regression estimates the conditional operators (docs/algorithm.md §3).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Stage1Method {
    /// Regress the joint and marginal covariances on history, then apply kernel Bayes rule.
    Joint,
    /// Regress the future features directly on history ⊗ future-action features.
    Conditional,
}

impl Stage1Method {
    /// The model name used in reports (`pscm-joint`, `pscm-cond`).
    pub fn model_name(self) -> &'static str {
        match self {
            Stage1Method::Joint => "pscm-joint",
            Stage1Method::Conditional => "pscm-cond",
        }
    }
}

/// Every setting of a PSCM fit. Written next to every model as `config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// Past window length L.
    pub past: usize,
    /// Future window length (forecast horizon) k.
    pub horizon: usize,
    /// Random Fourier frequencies D per feature map.
    pub num_freqs: usize,
    /// Projection and state dimension p.
    pub p: usize,
    /// Ridge regulariser λ of every regression and of the conditional-operator inverses.
    pub lambda: f64,
    /// Regulariser of the filter's kernel-Bayes-rule solve.
    pub lambda_filter: f64,
    /// Percentile of pairwise squared distances that sets the bandwidth (50 = median trick).
    pub bandwidth_percentile: f64,
    /// Rows subsampled for the bandwidth.
    pub bandwidth_rows: usize,
    /// Randomised-SVD oversampling.
    pub oversample: usize,
    /// Randomised-SVD power iterations.
    pub power_iters: usize,
    /// Stage-1 method.
    pub method: Stage1Method,
    /// Standardise each observation and action coordinate before the kernels.
    pub standardize: bool,
    /// Optional bound on ‖q‖ in the filter.
    pub state_norm_clamp: Option<f64>,
    /// Seed of every random choice (frequencies, sketches, subsamples).
    pub seed: u64,
    /// Model the observation increments `Δo_t = o_t − o_{t−1}` instead of the observations
    /// (forecasts are summed back onto the last observation); omitted from `config.json`
    /// when off, so other models keep their bytes.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub increments: bool,
    /// Add a linear kernel to the history kernel, `k_h(x, y) = exp(−‖x−y‖²/2σ²) + xᵀy/d`
    /// (standardised histories), so that stage 1 keeps the linear part of the past that the
    /// top-p projection of Gaussian features loses. Trainer only: the history map never runs
    /// on a device. Omitted from `config.json` when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub history_linear: bool,
    /// Orthogonal random features (blocks of orthogonal directions with Gaussian lengths,
    /// [`crate::fit::features::orthogonal_frequencies`]) instead of i.i.d. Gaussian
    /// frequencies: the kernel estimate's variance is lower for the same D. A device cannot
    /// regenerate them (the blob stores them). Omitted from `config.json` when off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub orthogonal_features: bool,
    /// The linear path beside the state ([`pscm_core::linear`]), if any: fitted first, the
    /// horizon predictor then fitted on what it leaves (omitted from `config.json` when
    /// absent, so other models keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub linear: Option<LinearConfig>,
    /// Local refinement by BPTT after the two-stage regression, if any (omitted from
    /// `config.json` when absent, so unrefined models keep their bytes).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refine: Option<RefineConfig>,
    /// The bilinear filter ([`pscm_core::bilinear`], `--filter bilinear`) in place of
    /// kernel Bayes rule, if chosen (omitted from `config.json` for kernel Bayes rule).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bilinear: Option<BilinearConfig>,
}

/// Settings of the bilinear filter (`--filter bilinear`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BilinearConfig {
    /// Rank R of its factorisation (`--bilinear-rank`).
    pub rank: usize,
}

/// Settings of the linear path (`--linear L`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearConfig {
    /// Lags L: the last L (observation, action) pairs are regressors.
    pub lags: usize,
    /// Ridge λ of its regression in the direct form (standardised units).
    pub lambda: f64,
    /// The recursive form (`--recursive D`): a one-step predictor with D random features,
    /// rolled out over the horizon ([`crate::fit::recursive`]); `None` for the direct form
    /// (omitted from `config.json` then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recursive: Option<RecursiveConfig>,
}

/// Most random features of the recursive path (its map's frequencies and `U_r`, `2D × d_o`).
pub const MAX_RECURSIVE_FEATURES: usize = 32768;

/// Most random features of one ridge block of the recursive path: a block's solve holds
/// `(2B + n + 1)²` f64 in memory (0.5 GB at 4096).
pub const MAX_RECURSIVE_BLOCK: usize = 4096;

/// Random features per ridge block of the recursive path when none is given
/// ([`crate::fit::recursive`], "Blocks").
pub const DEFAULT_RECURSIVE_BLOCK: usize = 2000;

/// Settings of the linear path's recursive form.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecursiveConfig {
    /// Random Fourier features D of the one-step regressor (≥ 1).
    pub features: usize,
    /// Features per ridge block B: the D features are fitted in ⌈D/B⌉ ridge regressions of
    /// nearly equal blocks whose predictions are averaged ([`crate::fit::recursive`],
    /// "Blocks"); `None`: [`DEFAULT_RECURSIVE_BLOCK`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub block: Option<usize>,
    /// Ridge λ of the one-step regression (unit-variance targets); `None` chooses it from
    /// [`crate::fit::recursive::LAMBDAS`] on the validation trajectories (or held-out
    /// training ones).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lambda: Option<f64>,
    /// σ of the noise on the one-step rows' history (`z` units, 0: none); `None` chooses it
    /// from [`crate::fit::recursive::NOISES`] as λ is chosen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise: Option<f64>,
    /// The one-step map's bandwidth as a multiple of the median heuristic's (`None`: 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bandwidth: Option<f64>,
    /// How the one-step map sees the history ([`pscm_core::linear::StepForm`]); `None`
    /// chooses it from [`crate::fit::recursive::FORMS`] as λ is chosen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub form: Option<pscm_core::linear::StepForm>,
    /// Whether the step is control-affine ([`pscm_core::linear`]); `None` chooses it on the
    /// validation rollouts as the form is chosen.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub affine: Option<bool>,
    /// Epochs of the refinement through the rollout
    /// ([`crate::fit::recursive::rollout::refine`]; 0, omitted from `config.json`: none).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub refine: usize,
}

fn is_zero(x: &usize) -> bool {
    *x == 0
}

impl RecursiveConfig {
    /// `features` random features, everything else chosen by the fit.
    pub fn new(features: usize) -> Self {
        RecursiveConfig {
            features,
            block: None,
            lambda: None,
            noise: None,
            bandwidth: None,
            form: None,
            affine: None,
            refine: 0,
        }
    }
}

impl Default for Config {
    fn default() -> Self {
        Config {
            past: 20,
            horizon: 10,
            num_freqs: 1000,
            p: 20,
            lambda: 1e-3,
            lambda_filter: 1e-3,
            bandwidth_percentile: 50.0,
            bandwidth_rows: 2000,
            oversample: 20,
            power_iters: 2,
            method: Stage1Method::Joint,
            standardize: true,
            state_norm_clamp: None,
            seed: 0,
            increments: false,
            history_linear: false,
            orthogonal_features: false,
            linear: None,
            refine: None,
            bilinear: None,
        }
    }
}

/// Settings of the refinement; written into `config.json` when used.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RefineConfig {
    /// Passes over the training trajectories (epochs).
    pub iterations: usize,
    /// Optimiser.
    pub optimizer: Optimizer,
    /// Initial step size.
    pub learning_rate: f64,
    /// Global gradient-norm clip (0 = none).
    pub clip_norm: f64,
    /// Trajectories per mini-batch (0 = all).
    pub batch: usize,
    /// Truncate back-propagation to windows of this many steps (0 = full trajectories).
    pub bptt: usize,
    /// Steps at the start of each trajectory that carry no loss (as in the evaluation).
    pub burn_in: usize,
    /// Learn the initial state q_0 too.
    pub learn_q0: bool,
    /// Stop after the step size has been halved this many times without improvement.
    pub max_halvings: usize,
    /// Epochs without a new best validation loss before the step is halved.
    #[serde(default = "default_patience")]
    pub patience: usize,
    /// Decoupled weight decay (AdamW): each step also shrinks the weights by `lr·decay·w`.
    #[serde(default)]
    pub weight_decay: f64,
    /// Loss weight of horizon h ∝ h^α (normalised to mean 1); 0 weighs every horizon alike,
    /// α > 0 favours the long horizons.
    #[serde(default)]
    pub horizon_weight_power: f64,
    /// Seed of the mini-batch order.
    pub seed: u64,
    /// Which parameters the refinement moves (omitted from `config.json` at the default,
    /// [`RefineScope::Weights`], so earlier models keep their bytes).
    #[serde(default, skip_serializing_if = "RefineScope::is_weights")]
    pub scope: RefineScope,
}

/// Which parameters a refinement moves (`--refine-scope`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RefineScope {
    /// W_ex, W_oo, W_h, q_0 (and the linear path's W_lin): the paper's refinement.
    #[default]
    Weights,
    /// Also every projection the filter and forecast use — U_ξa, U_oo, U_ξo, U_st and the
    /// projections of φ_o, φ_a, φ_fa — and the kernel-Bayes-rule regulariser (through its
    /// logarithm). The frequencies stay the seed's, so `export --regenerate-features` holds.
    Filter,
    /// Also the frequencies of φ_o, φ_a and φ_fa: the whole filter. The device can no
    /// longer regenerate them from the seed; the blob stores them.
    All,
}

impl RefineScope {
    /// The default scope (for `skip_serializing_if`).
    pub fn is_weights(&self) -> bool {
        *self == RefineScope::Weights
    }
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            iterations: 0,
            optimizer: Optimizer::Adam,
            learning_rate: 1e-3,
            clip_norm: 10.0,
            batch: 0,
            bptt: 0,
            burn_in: BURN_IN,
            learn_q0: true,
            max_halvings: 6,
            patience: 3,
            weight_decay: 0.0,
            horizon_weight_power: 0.0,
            seed: 0,
            scope: RefineScope::Weights,
        }
    }
}

fn default_patience() -> usize {
    3
}

/// A setting out of range.
#[derive(Debug, thiserror::Error)]
#[error("invalid setting `{field}` = {value}: {expected}")]
pub struct ConfigError {
    /// The setting.
    pub field: &'static str,
    /// Its value.
    pub value: String,
    /// What is allowed.
    pub expected: &'static str,
}

impl Config {
    /// Checks every setting; the error names the first one out of range.
    pub fn check(&self) -> Result<(), ConfigError> {
        let fail = |field, value: String, expected| {
            Err(ConfigError {
                field,
                value,
                expected,
            })
        };
        let positive = [
            ("past", self.past),
            ("horizon", self.horizon),
            ("num_freqs", self.num_freqs),
            ("p", self.p),
            ("bandwidth_rows", self.bandwidth_rows),
        ];
        for (field, v) in positive {
            if v == 0 {
                return fail(field, v.to_string(), "must be at least 1");
            }
        }
        if self.num_freqs > pscm_core::blob::MAX_DIM as usize {
            return fail(
                "num_freqs",
                self.num_freqs.to_string(),
                "must be at most 65536 (the most frequencies a model blob may declare, so that every model exports)",
            );
        }
        if self.p > pscm_core::filter::HOST_STATE_CAPACITY {
            return fail(
                "p",
                self.p.to_string(),
                "must be at most 64 (the core's state capacity)",
            );
        }
        if self.bandwidth_rows < 2 {
            return fail(
                "bandwidth_rows",
                self.bandwidth_rows.to_string(),
                "must be at least 2",
            );
        }
        for (field, v) in [
            ("lambda", self.lambda),
            ("lambda_filter", self.lambda_filter),
        ] {
            if !(v > 0.0 && v.is_finite()) {
                return fail(field, v.to_string(), "must be a positive finite number");
            }
        }
        if !(self.bandwidth_percentile > 0.0 && self.bandwidth_percentile <= 100.0) {
            return fail(
                "bandwidth_percentile",
                self.bandwidth_percentile.to_string(),
                "must be in (0, 100]",
            );
        }
        if let Some(b) = &self.bilinear {
            if b.rank == 0 || b.rank > pscm_core::bilinear::MAX_RANK {
                return fail("bilinear.rank", b.rank.to_string(), "must be 1 to 4096");
            }
            if let Some(c) = self.state_norm_clamp {
                return fail(
                    "state_norm_clamp",
                    c.to_string(),
                    "has no effect on the bilinear filter, whose state has the norm ρ at every \
                     step: drop --state-norm-clamp or use --filter kbr",
                );
            }
        }
        if let Some(l) = &self.linear {
            if l.lags == 0 || l.lags > pscm_core::linear::MAX_LAGS {
                return fail(
                    "linear.lags",
                    l.lags.to_string(),
                    "must be in 1..=256 (the lags a blob's linear path may have)",
                );
            }
            if !(l.lambda > 0.0 && l.lambda.is_finite()) {
                return fail(
                    "linear.lambda",
                    l.lambda.to_string(),
                    "must be a positive finite number",
                );
            }
            if let Some(r) = &l.recursive {
                if r.features == 0 || r.features > MAX_RECURSIVE_FEATURES {
                    return fail(
                        "linear.recursive.features",
                        r.features.to_string(),
                        "must be in 1..=32768",
                    );
                }
                if r.block.is_some_and(|b| b == 0 || b > MAX_RECURSIVE_BLOCK) {
                    return fail(
                        "linear.recursive.block",
                        r.block.map_or(String::new(), |b| b.to_string()),
                        "must be in 1..=4096 (a block's ridge solves a (2B + n + 1)² system in memory: 0.5 GB at 4096)",
                    );
                }
                if r.lambda.is_some_and(|x| !(x > 0.0 && x.is_finite())) {
                    return fail(
                        "linear.recursive.lambda",
                        r.lambda.map_or(String::new(), |x| x.to_string()),
                        "must be a positive finite number",
                    );
                }
                if r.noise.is_some_and(|x| !(0.0..=1.0).contains(&x)) {
                    return fail(
                        "linear.recursive.noise",
                        r.noise.map_or(String::new(), |x| x.to_string()),
                        "must be a number in 0..=1 (standard deviations of the standardised observations)",
                    );
                }
                if r.bandwidth.is_some_and(|x| !(x > 0.0 && x <= 100.0)) {
                    return fail(
                        "linear.recursive.bandwidth",
                        r.bandwidth.map_or(String::new(), |x| x.to_string()),
                        "must be a number in (0, 100] (a multiple of the median heuristic's bandwidth)",
                    );
                }
                if self.increments {
                    return fail(
                        "linear.recursive",
                        format!("{} features", r.features),
                        "the recursive path forecasts the observations' increments itself: drop --increments",
                    );
                }
            }
        }
        if let Some(r) = &self.refine {
            if !(r.learning_rate > 0.0 && r.learning_rate.is_finite()) {
                return fail(
                    "refine.learning_rate",
                    r.learning_rate.to_string(),
                    "must be a positive finite number",
                );
            }
            if !(r.clip_norm >= 0.0 && r.clip_norm.is_finite()) {
                return fail(
                    "refine.clip_norm",
                    r.clip_norm.to_string(),
                    "must be a finite number ≥ 0 (0 = no clipping)",
                );
            }
            if !(r.weight_decay >= 0.0 && r.weight_decay.is_finite()) {
                return fail(
                    "refine.weight_decay",
                    r.weight_decay.to_string(),
                    "must be a finite number ≥ 0",
                );
            }
            if !(r.horizon_weight_power.is_finite() && r.horizon_weight_power.abs() <= 8.0) {
                return fail(
                    "refine.horizon_weight_power",
                    r.horizon_weight_power.to_string(),
                    "must be a finite number in [−8, 8]",
                );
            }
        }
        if let (Some(c), Some(_)) = (self.state_norm_clamp, &self.refine) {
            // The refinement's forward pass and its exact gradient follow the filter without
            // the clamp; refining a clamped filter would optimise a different model.
            return fail(
                "state_norm_clamp",
                c.to_string(),
                "cannot be combined with refinement (the BPTT gradient does not model the \
                 clamp): drop --state-norm-clamp or --refine",
            );
        }
        if let Some(c) = self.state_norm_clamp {
            if !(c > 0.0 && c.is_finite()) {
                return fail(
                    "state_norm_clamp",
                    c.to_string(),
                    "must be a positive finite number",
                );
            }
        }
        Ok(())
    }

    /// Minimum trajectory length for training: one window needs L + k + 1 steps.
    pub fn min_train_len(&self) -> usize {
        self.past + self.horizon + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refinement_with_a_state_norm_clamp_is_refused() {
        let clamped = Config {
            state_norm_clamp: Some(10.0),
            ..Config::default()
        };
        clamped.check().unwrap();
        let refined = Config {
            refine: Some(RefineConfig::default()),
            ..clamped
        };
        let e = refined.check().unwrap_err().to_string();
        assert!(e.contains("cannot be combined with refinement"), "{e}");
    }
}
