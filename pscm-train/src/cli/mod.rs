//! The `pscm-train` commands, one module each, and what they share: argument groups, the
//! progress display, fallible printing and the model-folder writer.

pub mod bench;
pub mod collect;
pub mod control;
pub mod demo;
pub mod env_bench;
pub mod eval;
pub mod export;
pub mod generate;
pub mod inspect;
pub mod plot;
pub mod summary;
pub mod synth_check;
pub mod train;
pub mod tune;

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use pscm_train::data::Dataset;
use pscm_train::eval::baselines::{GruConfig, Readout};
use pscm_train::eval::report::Report;
use pscm_train::fit::config::{
    BilinearConfig, LinearConfig, Preset, RecursiveConfig, RefineConfig, RefineScope,
};
use pscm_train::fit::config::{Config, Stage1Method};
use pscm_train::fit::model::Model;
use pscm_train::optim::Optimizer;
use std::path::{Path, PathBuf};

/// `println!` that returns an error instead of panicking when stdout is closed (e.g. piped
/// into `head`); `main` turns a broken pipe into a quiet exit.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}
/// `print!` counterpart of [`outln!`].
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*)
    }};
}
pub use pscm_train::control::args::{AdapterArgs, EnvArgs};
pub(crate) use {out, outln};

/// The trajectory file of a command.
#[derive(Args)]
pub struct DataArgs {
    /// Trajectory CSV: header `traj,obs_0..,act_0..`, one row per step. Or the shards of
    /// one dataset: a directory of CSVs (in name order) or files joined by commas
    /// (`a.csv,b.csv`), the same header in each and every trajectory id in one file only.
    #[arg(long)]
    pub data: PathBuf,
}

/// Progress on stderr: on or off for the whole command.
#[derive(Args, Clone, Copy)]
pub struct ProgressArgs {
    /// Print no progress bar (it is also off when stderr is not a terminal).
    #[arg(long)]
    pub quiet: bool,
}

impl ProgressArgs {
    /// A spinner whose message names the current stage, with the elapsed time; hidden with
    /// `--quiet` or when stderr is not a terminal.
    pub fn spinner(self) -> ProgressBar {
        let bar = ProgressBar::new_spinner();
        self.style(&bar, "{spinner} [{elapsed}] {msg}");
        bar
    }

    /// A bar of `len` units with the elapsed time, an estimate of the time left and a
    /// message; hidden like [`ProgressArgs::spinner`].
    pub fn bar(self, len: u64) -> ProgressBar {
        let bar = ProgressBar::new(len);
        self.style(
            &bar,
            "[{elapsed}] {bar:30} {pos}/{len} (about {eta} left) {msg}",
        );
        bar
    }

    fn style(self, bar: &ProgressBar, template: &str) {
        if self.quiet {
            bar.set_draw_target(ProgressDrawTarget::hidden());
            return;
        }
        // indicatif draws nothing when stderr is not a terminal.
        bar.set_style(ProgressStyle::with_template(template).expect("a valid template"));
        bar.enable_steady_tick(std::time::Duration::from_millis(120));
    }
}

/// Settings of the GRU baseline of `bench` (defaults: [`GruConfig::default`]).
#[derive(Args, Clone)]
pub struct GruArgs {
    /// GRU baseline: hidden sizes to choose among on validation.
    #[arg(long, value_delimiter = ',', default_values_t = [64usize])]
    pub gru_hidden: Vec<usize>,
    /// GRU baseline: epochs at most (early stopping on validation ends it sooner).
    #[arg(long, default_value_t = 6000)]
    pub gru_epochs: usize,
    /// GRU baseline: initial Adam step size.
    #[arg(long, default_value_t = 3e-3, allow_negative_numbers = true)]
    pub gru_learning_rate: f64,
    /// GRU baseline: epochs without a better validation loss before the step is halved.
    #[arg(long, default_value_t = 400)]
    pub gru_patience: usize,
    /// GRU baseline: what the readout forecasts — the observation, its change from the
    /// observation fed to the cell, or whichever scores better on validation.
    #[arg(long, value_enum, default_value_t = Readout::Choose)]
    pub gru_readout: Readout,
    /// GRU baseline: horizon of the training loss (1 = teacher-forced one-step loss, 0 = the
    /// protocol's k-step rollouts); validation always scores k steps.
    #[arg(long, default_value_t = 1)]
    pub gru_train_horizon: usize,
    /// GRU baseline: trajectories per gradient step.
    #[arg(long, default_value_t = 2)]
    pub gru_batch: usize,
}

impl GruArgs {
    /// The baseline's checked configuration.
    pub fn config(&self) -> Result<GruConfig> {
        let cfg = GruConfig {
            hidden: self.gru_hidden.clone(),
            max_epochs: self.gru_epochs,
            learning_rate: self.gru_learning_rate,
            patience: self.gru_patience,
            readout: self.gru_readout,
            train_horizon: self.gru_train_horizon,
            batch: self.gru_batch,
            ..GruConfig::default()
        };
        cfg.check().map_err(anyhow::Error::msg)?;
        Ok(cfg)
    }
}

/// Hyper-parameters; defaults are the paper's. Numbers may be negative on the command line
/// so that the range checks of [`Config::check`] answer them.
#[derive(Args, Debug, Clone)]
pub struct HyperArgs {
    /// Past window length L.
    #[arg(long, default_value_t = 20)]
    pub past: usize,
    /// Future window length (forecast horizon) k.
    #[arg(long, default_value_t = 10)]
    pub horizon: usize,
    /// Random Fourier frequencies D per feature map.
    #[arg(long, default_value_t = 1000)]
    pub num_freqs: usize,
    /// Projection and state dimension p.
    #[arg(long, default_value_t = 20)]
    pub p: usize,
    /// Ridge regulariser λ.
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true)]
    pub lambda: f64,
    /// Regulariser of the filter's kernel-Bayes-rule solve.
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true)]
    pub lambda_filter: f64,
    /// Percentile of pairwise squared distances for the kernel bandwidth (50 = median trick).
    #[arg(long, default_value_t = 50.0, allow_negative_numbers = true)]
    pub bandwidth_percentile: f64,
    /// Rows subsampled for the bandwidth.
    #[arg(long, default_value_t = 2000)]
    pub bandwidth_rows: usize,
    /// Randomised-SVD oversampling.
    #[arg(long, default_value_t = 20)]
    pub oversample: usize,
    /// Randomised-SVD power iterations.
    #[arg(long, default_value_t = 2)]
    pub power_iters: usize,
    /// Stage-1 method (train only; bench trains both).
    #[arg(long, value_enum, default_value_t = Stage1Method::Joint)]
    pub method: Stage1Method,
    /// Do not standardise observations and actions before the kernels.
    #[arg(long)]
    pub no_standardize: bool,
    /// Bound on the state norm ‖q‖ in the filter.
    #[arg(long, allow_negative_numbers = true)]
    pub state_norm_clamp: Option<f64>,
    /// Refine by back-propagation through time for this many epochs (0 = no refinement).
    /// Default: `train`'s preset (300 with `--preset pscm`), 0 in `bench`, 300 in `control`.
    #[arg(long)]
    pub refine: Option<usize>,
    /// Refinement optimiser.
    #[arg(long, value_enum, default_value_t = Optimizer::Adam)]
    pub optimizer: Optimizer,
    /// Refinement initial step size.
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true)]
    pub learning_rate: f64,
    /// Refinement global gradient-norm clip (0 = none).
    #[arg(long, default_value_t = 10.0, allow_negative_numbers = true)]
    pub clip_norm: f64,
    /// Refinement mini-batch size in trajectories (0 = all).
    #[arg(long, default_value_t = 0)]
    pub batch: usize,
    /// Truncate back-propagation to windows of this many steps (0 = whole trajectories).
    #[arg(long, default_value_t = 0)]
    pub bptt: usize,
    /// Steps at the start of each trajectory without loss during refinement.
    #[arg(long, default_value_t = 10)]
    pub refine_burn_in: usize,
    /// Keep q_0 fixed during refinement.
    #[arg(long)]
    pub freeze_q0: bool,
    /// Stop refining after this many step halvings without improvement.
    #[arg(long, default_value_t = 6)]
    pub max_halvings: usize,
    /// Epochs without a new best validation loss before the step is halved.
    #[arg(long, default_value_t = 3)]
    pub patience: usize,
    /// Decoupled weight decay of the refined weight matrices (AdamW style).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub weight_decay: f64,
    /// Model the observation increments o_t − o_{t−1} (for drifting observations such as
    /// positions); forecasts are summed back onto the last observation.
    #[arg(long)]
    pub increments: bool,
    /// What the refinement moves: `weights` (W_ex, W_oo, W_h, q_0 and a linear path's
    /// W_lin), `filter` (also every projection and the filter's λ; the frequencies stay the
    /// seed's, so `export --regenerate-features` holds) or `all` (also the frequencies).
    /// Default: `train`'s preset (`filter` with `--preset pscm`), `weights` in `bench`,
    /// `filter` in `control`.
    #[arg(long, value_enum)]
    pub refine_scope: Option<RefineScope>,
    /// Refinement loss weight of horizon h ∝ h^α (mean 1; 0 = every horizon alike).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub horizon_weight_power: f64,
    /// Add a linear kernel to the history kernel (stage 1 keeps the linear part of the past;
    /// trainer only, the device is unchanged).
    #[arg(long)]
    pub history_linear: bool,
    /// Orthogonal random features: the frequencies in orthogonal blocks with Gaussian lengths
    /// (lower kernel variance for the same D; the blob then stores them, no
    /// `export --regenerate-features`).
    #[arg(long)]
    pub orthogonal_features: bool,
    /// A linear path beside the state: forecasts add a direct linear predictor (ARX's form)
    /// of the last L observation and action pairs and the planned actions; the PSCM fits
    /// what it leaves. 0 = none. Default: `train`'s preset (5 with `--preset pscm`), 0 in
    /// `bench` and `control`.
    #[arg(long, value_name = "L")]
    pub linear: Option<usize>,
    /// Ridge λ of the linear path's regression in its direct form (standardised units).
    #[arg(long, default_value_t = 1e-3, allow_negative_numbers = true)]
    pub linear_lambda: f64,
    /// The linear path's recursive form with D random Fourier features: a one-step
    /// nonlinear ARX predictor of the last L pairs and the step's action, rolled out over
    /// the horizon (each forecast fed back), instead of the direct map to the window. 0 =
    /// the direct form. Needs a linear path (`--linear L`). Default: `train`'s preset (2000
    /// with `--preset pscm`), and 0 with `--increments` or `--linear 0`.
    #[arg(long, value_name = "D")]
    pub recursive: Option<usize>,
    /// Random features per ridge block of the recursive form: its D features are fitted as
    /// ⌈D/B⌉ ridge regressions of nearly equal blocks whose one-step predictions are
    /// averaged (one map of D features on the device; a block's solve holds (2B + n + 1)²
    /// numbers in memory). At most 4096. Default: 2000.
    #[arg(long, value_name = "B")]
    pub recursive_block: Option<usize>,
    /// Ridge λ of the recursive form's one-step regression (unit-variance targets).
    /// Default: chosen from 1e-7…1e-1 by the rollout's error on the validation trajectories
    /// (without any, on the last fifth of the training trajectories).
    #[arg(long, value_name = "LAMBDA", allow_negative_numbers = true)]
    pub recursive_lambda: Option<f64>,
    /// Noise σ on the history of the recursive form's one-step rows (standard deviations of
    /// the standardised observations; 0: none): teaches the step to pull a rolled-out
    /// forecast that drifts off the data back to it. Default: chosen from 0, 0.003, 0.01 as
    /// the λ is.
    #[arg(long, value_name = "SIGMA", allow_negative_numbers = true)]
    pub recursive_noise: Option<f64>,
    /// Bandwidth of the recursive form's one-step map, as a multiple of the median
    /// heuristic's. Default: 1.
    #[arg(long, value_name = "SCALE", allow_negative_numbers = true)]
    pub recursive_bandwidth: Option<f64>,
    /// How the recursive form's one-step map sees the history: `levels` (the L observations
    /// as they are) or `differences` (the newest observation and the differences of
    /// consecutive ones: the velocities a random-feature map otherwise hardly resolves).
    /// Default: chosen on validation as the λ is.
    #[arg(long, value_name = "FORM")]
    pub recursive_form: Option<StepFormArg>,
    /// Whether the recursive form's step is control-affine: affine in the actions it sees,
    /// with coefficients that are random-feature functions of the observations alone (a
    /// mechanical system is affine in its forces; such a step carries to action sequences
    /// the training data did not hold). The map's projection grows (1 + L·d_a)-fold.
    /// Default: chosen on validation as the form is.
    #[arg(long, value_name = "BOOL", action = clap::ArgAction::Set)]
    pub recursive_affine: Option<bool>,
    /// Epochs of the recursive form's refinement through its rollout: U_r and W_1 moved from
    /// the ridge's one-step solution by the gradient of the k-step forecast error (each step
    /// fed the forecasts before it), stopped on the validation trajectories (without any, on
    /// the last fifth of the training ones). 0 = the ridge's weights. The frequencies stay
    /// the seed's; the blob is unchanged in form. Default: `train`'s preset (60 with
    /// `--preset pscm`), 0 in `bench` and `control`.
    #[arg(long, value_name = "EPOCHS")]
    pub recursive_refine: Option<usize>,
    /// The filter's state update: `kbr` (kernel Bayes rule, the paper's: a p_o×p_o solve a
    /// step) or `bilinear` (the normalised multiplicative update of PSRNNs in a factorised
    /// form, q' = ρ·v/‖v‖, v = U_outᵀ((U_qᵀq)⊙(U_oᵀφo)⊙(U_aᵀφa)): no solve, a smaller blob;
    /// fitted to the stage-1 states, then refined as the other).
    #[arg(long, value_enum, default_value_t = FilterArg::Kbr)]
    pub filter: FilterArg,
    /// Rank R of the bilinear filter's factorisation (`--filter bilinear`). Default: 2p.
    #[arg(long, value_name = "R")]
    pub bilinear_rank: Option<usize>,
}

/// `--filter`'s values.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum FilterArg {
    /// Kernel Bayes rule (docs/algorithm.md §5).
    Kbr,
    /// The bilinear (PSRNN) filter (docs/algorithm.md §5b).
    Bilinear,
}

/// `--recursive-form`'s values.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum StepFormArg {
    /// The L observations as they are.
    Levels,
    /// The newest observation and the differences of consecutive ones.
    Differences,
}

impl StepFormArg {
    /// The core's form.
    pub fn form(self) -> pscm_core::linear::StepForm {
        match self {
            StepFormArg::Levels => pscm_core::linear::StepForm::Levels,
            StepFormArg::Differences => pscm_core::linear::StepForm::Differences,
        }
    }
}

/// The seed of a fit and its restarts (`train`, `bench`; `control` takes `--seeds` and fits
/// once per seed, so it has neither).
#[derive(Args, Debug, Clone)]
pub struct SeedArgs {
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Fit (and refine) this many models from different feature seeds and keep the one of
    /// lowest mean validation MSE (needs validation trajectories when above 1).
    #[arg(long, default_value_t = 1)]
    pub restarts: usize,
}

impl HyperArgs {
    /// The checked configuration, every random choice drawn from `seed`, the settings left
    /// out at the paper's values (`bench`'s PSCM rows, `control`).
    pub fn config(&self, seed: u64) -> Result<Config> {
        self.config_with(seed, Preset::Paper)
    }

    /// [`HyperArgs::config`] with the settings left out at `preset`'s values.
    pub fn config_with(&self, seed: u64, preset: Preset) -> Result<Config> {
        // `--linear 0` without `--recursive` turns the path off, the preset's form with it;
        // `--increments` takes the direct form (the recursive one forecasts increments itself).
        let recursive = match (self.recursive, self.linear) {
            (Some(d), _) => d,
            (None, Some(0)) => 0,
            (None, _) if self.increments => 0,
            (None, _) => preset.recursive_features(),
        };
        let linear = self.linear.unwrap_or(preset.linear_lags(recursive > 0));
        if recursive > 0 && linear == 0 {
            anyhow::bail!(
                "--recursive {recursive}: the recursive form is a form of the linear path; give it lags with --linear L (L ≥ 1)"
            );
        }
        if let (Some(epochs @ 1..), 0) = (self.recursive_refine, recursive) {
            anyhow::bail!(
                "--recursive-refine {epochs}: it refines the recursive form's rollout, and this model's linear path is {} (give --recursive D, D ≥ 1, or drop --recursive-refine)",
                if self.linear == Some(0) {
                    "off"
                } else {
                    "the direct form"
                }
            );
        }
        if let (Some(r), FilterArg::Kbr) = (self.bilinear_rank, self.filter) {
            anyhow::bail!(
                "--bilinear-rank {r}: it sizes the bilinear filter, and this model's filter is kernel Bayes rule (add --filter bilinear, or drop --bilinear-rank)"
            );
        }
        let refine = self.refine.unwrap_or(preset.refine_epochs());
        let refine_scope = self.refine_scope.unwrap_or(preset.refine_scope());
        let cfg = Config {
            past: self.past,
            horizon: self.horizon,
            num_freqs: self.num_freqs,
            p: self.p,
            lambda: self.lambda,
            lambda_filter: self.lambda_filter,
            bandwidth_percentile: self.bandwidth_percentile,
            bandwidth_rows: self.bandwidth_rows,
            oversample: self.oversample,
            power_iters: self.power_iters,
            method: self.method,
            standardize: !self.no_standardize,
            state_norm_clamp: self.state_norm_clamp,
            seed,
            increments: self.increments,
            history_linear: self.history_linear,
            orthogonal_features: self.orthogonal_features,
            linear: (linear > 0).then_some(LinearConfig {
                lags: linear,
                lambda: self.linear_lambda,
                recursive: (recursive > 0).then_some(RecursiveConfig {
                    features: recursive,
                    block: self.recursive_block,
                    lambda: self.recursive_lambda,
                    noise: self.recursive_noise,
                    bandwidth: self.recursive_bandwidth,
                    form: self.recursive_form.map(StepFormArg::form),
                    affine: self.recursive_affine,
                    refine: self
                        .recursive_refine
                        .unwrap_or(preset.recursive_refine_epochs()),
                }),
            }),
            refine: (refine > 0).then_some(RefineConfig {
                iterations: refine,
                optimizer: self.optimizer,
                learning_rate: self.learning_rate,
                clip_norm: self.clip_norm,
                batch: self.batch,
                bptt: self.bptt,
                burn_in: self.refine_burn_in,
                learn_q0: !self.freeze_q0,
                max_halvings: self.max_halvings,
                patience: self.patience,
                weight_decay: self.weight_decay,
                horizon_weight_power: self.horizon_weight_power,
                seed,
                scope: refine_scope,
            }),
            bilinear: (self.filter == FilterArg::Bilinear).then(|| BilinearConfig {
                rank: self
                    .bilinear_rank
                    .unwrap_or(pscm_train::fit::bilinear::default_rank(self.p)),
            }),
        };
        cfg.check()?;
        Ok(cfg)
    }
}

/// Loads a trajectory file.
pub fn load(path: &Path) -> Result<Dataset> {
    Ok(Dataset::load(path)?)
}

/// Prints a report as its table, or as one JSON object.
pub fn print_or_json(report: &Report, json: bool) -> Result<()> {
    if json {
        outln!("{}", serde_json::to_string(report)?)?;
    } else {
        out!("{}", report.table())?;
    }
    Ok(())
}

/// The files of a model folder as `train` writes them: `model.json` and `config.json`.
pub fn model_files(model: &Model) -> Result<Vec<(PathBuf, Vec<u8>)>> {
    Ok(vec![
        ("model.json".into(), model.to_json().into_bytes()),
        (
            "config.json".into(),
            serde_json::to_string_pretty(&model.config)?.into_bytes(),
        ),
    ])
}

/// The names [`model_files`] writes.
pub const MODEL_FILES: [&str; 2] = ["model.json", "config.json"];

/// The names [`learning_curve_files`] writes.
pub const LEARNING_CURVE_FILES: [&str; 2] = ["learning_curve.csv", "learning_curve.svg"];

/// `learning_curve.csv` and `learning_curve.svg` of a refinement (`train` and `tune`).
pub fn learning_curve_files(
    rep: &pscm_train::refine::RefineReport,
) -> Result<Vec<(PathBuf, Vec<u8>)>> {
    let svg = pscm_train::eval::plot::learning_curve_svg(&rep.curve, "refinement by BPTT")
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    Ok(vec![
        (
            "learning_curve.csv".into(),
            pscm_train::eval::plot::learning_curve_csv(&rep.curve).into_bytes(),
        ),
        ("learning_curve.svg".into(), svg.into_bytes()),
    ])
}

/// The label of a split in reports: files and selections.
pub fn split_label(
    path: &Path,
    train: &str,
    val: Option<&str>,
    test: &str,
    test_path: &Path,
) -> String {
    format!(
        "{} train {train}{} test {}:{test}",
        path.display(),
        val.map(|v| format!(" val {v}")).unwrap_or_default(),
        test_path.display()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Hyper {
        #[command(flatten)]
        h: HyperArgs,
    }

    fn config(args: &[&str], preset: Preset) -> Config {
        Hyper::parse_from(std::iter::once("t").chain(args.iter().copied()))
            .h
            .config_with(3, preset)
            .unwrap()
    }

    /// A preset fills in the linear path and the refinement a user leaves out; a flag given
    /// explicitly, even at the other preset's value, wins; `config` is the paper's.
    #[test]
    fn presets_fill_in_what_is_left_out_and_explicit_flags_win() {
        let pscm = config(&[], Preset::Pscm);
        let features = |c: &Config| {
            c.linear
                .as_ref()
                .and_then(|l| l.recursive.as_ref())
                .map(|r| r.features)
        };
        assert_eq!(pscm.linear.as_ref().map(|l| l.lags), Some(2));
        assert_eq!(features(&pscm), Some(2000));
        let rollout_epochs = |c: &Config| {
            c.linear
                .as_ref()
                .and_then(|l| l.recursive.as_ref())
                .map(|r| r.refine)
        };
        assert_eq!(rollout_epochs(&pscm), Some(60));
        let given = config(&["--recursive-refine", "0"], Preset::Pscm);
        assert_eq!(rollout_epochs(&given), Some(0));
        // Asked of a model without the recursive form: refused, saying why.
        for args in [
            &["--recursive", "0", "--recursive-refine", "5"][..],
            &["--linear", "0", "--recursive-refine", "5"],
            &["--recursive-refine", "5"],
        ] {
            let preset = if args.len() == 2 {
                Preset::Paper
            } else {
                Preset::Pscm
            };
            let parsed =
                Hyper::try_parse_from(std::iter::once("t").chain(args.iter().copied())).unwrap();
            let err = parsed.h.config_with(3, preset).unwrap_err().to_string();
            assert!(err.contains("--recursive-refine 5"), "{args:?}: {err}");
        }
        // The preset's 60 epochs through the rollout do not stand in the way of the direct
        // form (it has no rollout to refine).
        let direct = config(&["--recursive", "0"], Preset::Pscm);
        assert_eq!(direct.linear.as_ref().map(|l| l.lags), Some(5));
        assert_eq!(features(&direct), None);
        assert_eq!(rollout_epochs(&direct), None);
        let five = config(&["--linear", "5"], Preset::Pscm);
        assert_eq!(five.linear.as_ref().map(|l| l.lags), Some(5));
        assert_eq!(features(&five), Some(2000));
        let inc = config(&["--increments"], Preset::Pscm);
        assert_eq!(inc.linear.as_ref().map(|l| l.lags), Some(5));
        assert_eq!(features(&inc), None);
        let rolled = config(&["--recursive", "100"], Preset::Paper);
        assert_eq!(rolled.linear.as_ref().map(|l| l.lags), Some(2));
        assert_eq!(features(&rolled), Some(100));
        assert_eq!(rollout_epochs(&rolled), Some(0));
        let r = pscm.refine.as_ref().unwrap();
        assert_eq!(
            (r.iterations, r.scope, r.seed),
            (300, RefineScope::Filter, 3)
        );
        let paper = config(&[], Preset::Paper);
        assert!(paper.linear.is_none() && paper.refine.is_none());
        let paper_again = Hyper::parse_from(["t"]).h.config(3).unwrap();
        assert_eq!(paper, paper_again);
        let off = config(&["--linear", "0", "--refine", "0"], Preset::Pscm);
        assert!(off.linear.is_none() && off.refine.is_none());
        let refined = config(&["--refine", "7"], Preset::Paper);
        let r = refined.refine.as_ref().unwrap();
        assert_eq!((r.iterations, r.scope), (7, RefineScope::Weights));
        assert!(refined.linear.is_none());
        let all = config(&["--refine-scope", "all", "--linear", "2"], Preset::Pscm);
        assert_eq!(all.refine.as_ref().unwrap().scope, RefineScope::All);
        assert_eq!(all.linear.as_ref().map(|l| l.lags), Some(2));
        // Everything else is common to both presets.
        assert_eq!(
            Config {
                linear: None,
                refine: None,
                ..pscm
            },
            paper
        );
    }
}
