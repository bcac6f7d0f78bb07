//! `pscm-train`: fit, evaluate and benchmark predictive state controlled models.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use pscm_core::blob::WeightType;
use pscm_train::baselines::{GruConfig, LastObs};
use pscm_train::bench::{self, Split};
use pscm_train::config::{Config, Stage1Method};
use pscm_train::data::{Dataset, parse_id_ranges};
use pscm_train::eval::{DeviceModel, Protocol, state_error, test_variance};
use pscm_train::export::{self, Footprint};
use pscm_train::model::Model;
use pscm_train::output::{ensure_dir, write_atomic};
use pscm_train::refine::{Optimizer, RefineConfig};
use pscm_train::report::{ModelScore, Report};
use pscm_train::synth::{self, SynthConfig};
use pscm_train::{plot, restarts};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Learn predictive state controlled models (PSCMs) from (action, observation) trajectories.
#[derive(Parser)]
#[command(name = "pscm-train", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Generate the synthetic benchmark, train joint and conditional PSCMs, compare with the
    /// reference models, print the table and write the report and models.
    Demo {
        /// Output folder for report.md, report.json and the models.
        #[arg(long, default_value = "pscm-demo")]
        out: PathBuf,
        /// Seed of the data generator and of the models.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Fit a PSCM on trajectories of a CSV and write model.json and config.json.
    Train {
        #[command(flatten)]
        data: DataArgs,
        /// Training trajectory ids, e.g. `0-9`.
        #[arg(long)]
        train: String,
        /// Validation trajectory ids: their MSE table is printed after training.
        #[arg(long)]
        val: Option<String>,
        #[command(flatten)]
        hyper: HyperArgs,
        /// Output folder for the model.
        #[arg(long)]
        out: PathBuf,
    },
    /// Evaluate a trained model on test trajectories (paper protocol), next to last-obs.
    Eval {
        /// Model folder written by `train`.
        #[arg(long)]
        model: PathBuf,
        #[command(flatten)]
        data: DataArgs,
        /// Test trajectory ids, e.g. `15-24`.
        #[arg(long)]
        test: String,
        /// Print one JSON object instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Train every known model (or those named) on one split and print the MSE table.
    Bench {
        #[command(flatten)]
        data: DataArgs,
        /// Training trajectory ids.
        #[arg(long)]
        train: String,
        /// Validation trajectory ids (model selection of the references).
        #[arg(long)]
        val: Option<String>,
        /// Test trajectory ids.
        #[arg(long)]
        test: String,
        /// Take the test trajectories from this file instead (same dimensions).
        #[arg(long)]
        test_data: Option<PathBuf>,
        /// Comma-separated models: last-obs, arx, rff-arx, n4sid, gru, pscm-joint, pscm-cond,
        /// pscm-joint-refined, pscm-cond-refined (default: all; the refined ones with --refine).
        #[arg(long)]
        models: Option<String>,
        /// Run once per seed in this id range (e.g. `0-4`) and report mean, min and max.
        #[arg(long, conflicts_with = "seed")]
        seeds: Option<String>,
        /// Write `mse.png` (MSE against horizon, every model) and `traces.png` (forecast vs truth
        /// on the first two test trajectories at horizons 1 and k), with their CSVs, here.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[command(flatten)]
        hyper: HyperArgs,
        #[command(flatten)]
        gru: GruArgs,
        /// Print exactly one JSON object on stdout instead of the table.
        #[arg(long)]
        json: bool,
    },
    /// Export a trained model as a device blob; print the flash and RAM it needs.
    Export {
        /// Model folder written by `train`.
        #[arg(long)]
        model: PathBuf,
        /// Weight storage: f32, or i16/i8 with a symmetric per-row scale.
        #[arg(long, value_enum, default_value_t = WeightArg::F32)]
        weights: WeightArg,
        /// Leave the random frequencies out: the device regenerates them from the seed.
        #[arg(long)]
        regenerate_features: bool,
        /// Output blob file.
        #[arg(long)]
        out: PathBuf,
        /// Also run the f32 device path against the f64 reference on these trajectories.
        #[arg(long, requires = "check_test")]
        check_data: Option<PathBuf>,
        /// Trajectory ids of `--check-data` to compare on.
        #[arg(long, requires = "check_data")]
        check_test: Option<String>,
    },
    /// Print a blob's header, dimensions and sizes.
    Inspect {
        /// The blob file.
        blob: PathBuf,
    },
    /// Write a synthetic-system dataset as trajectory CSV.
    Generate {
        /// Output CSV.
        #[arg(long)]
        out: PathBuf,
        /// Number of trajectories.
        #[arg(long, default_value_t = 25)]
        trajectories: usize,
        /// Steps per trajectory.
        #[arg(long, default_value_t = 100)]
        steps: usize,
        /// Generator seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Replay a synthetic-system CSV through the generator from fitted start states and
    /// report the residual (how well the generator's equations match the data).
    SynthCheck {
        #[command(flatten)]
        data: DataArgs,
        /// RK4 sub-steps per sample.
        #[arg(long, default_value_t = 10)]
        substeps: usize,
    },
    /// Redraw the plots of a `bench --plot DIR` folder from its `report.json` and
    /// `traces.csv` (no retraining).
    Plot {
        /// The folder `bench --plot` wrote.
        #[arg(long)]
        dir: PathBuf,
    },
    /// Print summary statistics of a trajectory CSV (or of a selection of it).
    Summary {
        #[command(flatten)]
        data: DataArgs,
        /// Trajectory ids to summarise (default: all).
        #[arg(long)]
        select: Option<String>,
    },
}

/// Weight storage of an exported blob.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum WeightArg {
    /// 32-bit floats.
    F32,
    /// 16-bit integers, one f32 scale per row.
    I16,
    /// 8-bit integers, one f32 scale per row.
    I8,
}

impl WeightArg {
    fn kind(self) -> WeightType {
        match self {
            WeightArg::F32 => WeightType::F32,
            WeightArg::I16 => WeightType::I16,
            WeightArg::I8 => WeightType::I8,
        }
    }
}

#[derive(Args)]
struct DataArgs {
    /// Trajectory CSV: header `traj,obs_0..,act_0..`, one row per step.
    #[arg(long)]
    data: PathBuf,
}

/// Settings of the GRU baseline of `bench`.
#[derive(Args, Clone)]
struct GruArgs {
    /// GRU baseline: hidden sizes to choose among on validation.
    #[arg(long, value_delimiter = ',', default_values_t = [8usize, 16, 32])]
    gru_hidden: Vec<usize>,
    /// GRU baseline: epochs at most (early stopping on validation ends it sooner).
    #[arg(long, default_value_t = 400)]
    gru_epochs: usize,
    /// GRU baseline: initial Adam step size.
    #[arg(long, default_value_t = 1e-2)]
    gru_learning_rate: f64,
    /// GRU baseline: epochs without a better validation loss before the step is halved.
    #[arg(long, default_value_t = 20)]
    gru_patience: usize,
    /// GRU baseline: forecast the observation itself instead of its change from the
    /// observation fed to the cell.
    #[arg(long)]
    gru_direct: bool,
}

impl GruArgs {
    fn config(&self) -> GruConfig {
        GruConfig {
            hidden: self.gru_hidden.clone(),
            max_epochs: self.gru_epochs,
            learning_rate: self.gru_learning_rate,
            patience: self.gru_patience,
            residual: !self.gru_direct,
            ..GruConfig::default()
        }
    }
}

/// Hyper-parameters; defaults are the paper's.
#[derive(Args, Debug, Clone)]
struct HyperArgs {
    /// Past window length L.
    #[arg(long, default_value_t = 20)]
    past: usize,
    /// Future window length (forecast horizon) k.
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Random Fourier frequencies D per feature map.
    #[arg(long, default_value_t = 1000)]
    num_freqs: usize,
    /// Projection and state dimension p.
    #[arg(long, default_value_t = 20)]
    p: usize,
    /// Ridge regulariser λ.
    #[arg(long, default_value_t = 1e-3)]
    lambda: f64,
    /// Regulariser of the filter's kernel-Bayes-rule solve.
    #[arg(long, default_value_t = 1e-3)]
    lambda_filter: f64,
    /// Percentile of pairwise squared distances for the kernel bandwidth (50 = median trick).
    #[arg(long, default_value_t = 50.0)]
    bandwidth_percentile: f64,
    /// Rows subsampled for the bandwidth.
    #[arg(long, default_value_t = 2000)]
    bandwidth_rows: usize,
    /// Randomised-SVD oversampling.
    #[arg(long, default_value_t = 20)]
    oversample: usize,
    /// Randomised-SVD power iterations.
    #[arg(long, default_value_t = 2)]
    power_iters: usize,
    /// Stage-1 method (train only; bench trains both).
    #[arg(long, value_enum, default_value_t = Stage1Method::Joint)]
    method: Stage1Method,
    /// Do not standardise observations and actions before the kernels.
    #[arg(long)]
    no_standardize: bool,
    /// Bound on the state norm ‖q‖ in the filter.
    #[arg(long)]
    state_norm_clamp: Option<f64>,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Refine by back-propagation through time for this many epochs (0 = no refinement).
    #[arg(long, default_value_t = 0)]
    refine: usize,
    /// Refinement optimiser.
    #[arg(long, value_enum, default_value_t = Optimizer::Adam)]
    optimizer: Optimizer,
    /// Refinement initial step size.
    #[arg(long, default_value_t = 1e-3)]
    learning_rate: f64,
    /// Refinement global gradient-norm clip (0 = none).
    #[arg(long, default_value_t = 10.0)]
    clip_norm: f64,
    /// Refinement mini-batch size in trajectories (0 = all).
    #[arg(long, default_value_t = 0)]
    batch: usize,
    /// Truncate back-propagation to windows of this many steps (0 = whole trajectories).
    #[arg(long, default_value_t = 0)]
    bptt: usize,
    /// Steps at the start of each trajectory without loss during refinement.
    #[arg(long, default_value_t = 10)]
    refine_burn_in: usize,
    /// Keep q_0 fixed during refinement.
    #[arg(long)]
    freeze_q0: bool,
    /// Stop refining after this many step halvings without improvement.
    #[arg(long, default_value_t = 6)]
    max_halvings: usize,
    /// Epochs without a new best validation loss before the step is halved.
    #[arg(long, default_value_t = 3)]
    patience: usize,
    /// Decoupled weight decay of the refined weight matrices (AdamW style).
    #[arg(long, default_value_t = 0.0)]
    weight_decay: f64,
    /// Model the observation increments o_t − o_{t−1} (for drifting observations such as
    /// positions); forecasts are summed back onto the last observation.
    #[arg(long)]
    increments: bool,
    /// Refinement loss weight of horizon h ∝ h^α (mean 1; 0 = every horizon alike).
    #[arg(long, default_value_t = 0.0)]
    horizon_weight_power: f64,
    /// Add a linear kernel to the history kernel (stage 1 keeps the linear part of the past;
    /// trainer only, the device is unchanged).
    #[arg(long)]
    history_linear: bool,
    /// Fit (and refine) this many models from different feature seeds and keep the one of
    /// lowest mean validation MSE (needs validation trajectories when above 1).
    #[arg(long, default_value_t = 1)]
    restarts: usize,
}

impl HyperArgs {
    fn config(&self) -> Result<Config> {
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
            seed: self.seed,
            increments: self.increments,
            history_linear: self.history_linear,
            refine: (self.refine > 0).then_some(RefineConfig {
                iterations: self.refine,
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
                seed: self.seed,
            }),
        };
        cfg.check()?;
        Ok(cfg)
    }
}

/// A spinner on stderr whose message names the current stage.
fn spinner() -> ProgressBar {
    let bar = ProgressBar::new_spinner();
    bar.set_style(
        ProgressStyle::with_template("{spinner} [{elapsed}] {msg}").expect("valid template"),
    );
    bar.enable_steady_tick(std::time::Duration::from_millis(120));
    bar
}

fn load(path: &Path) -> Result<Dataset> {
    Ok(Dataset::load(path)?)
}

fn print_or_json(report: &Report, json: bool) {
    if json {
        println!(
            "{}",
            serde_json::to_string(report).expect("a report serialises")
        );
    } else {
        print!("{}", report.table());
    }
}

fn write_model(dir: &Path, model: &Model) -> Result<()> {
    ensure_dir(dir)?;
    write_atomic(&dir.join("model.json"), model.to_json().as_bytes())?;
    let config = serde_json::to_string_pretty(&model.config).expect("a config serialises");
    write_atomic(&dir.join("config.json"), config.as_bytes())?;
    Ok(())
}

/// Writes `restarts.csv` (every restart's seed, validation MSE and time; the kept one marked)
/// next to a model.
fn write_restarts(dir: &Path, chosen: &restarts::Chosen) -> Result<()> {
    ensure_dir(dir)?;
    let mut csv = String::from("restart,seed,val_mse_mean,seconds,kept\n");
    for (i, c) in chosen.candidates.iter().enumerate() {
        csv.push_str(&format!(
            "{},{},{:e},{:.3},{}\n",
            c.restart,
            c.seed,
            c.val_mse,
            c.seconds,
            i == chosen.chosen
        ));
    }
    write_atomic(&dir.join("restarts.csv"), csv.as_bytes())
}

/// Writes `learning_curve.csv` and `learning_curve.svg` next to a model.
fn write_curve(dir: &Path, rep: &pscm_train::refine::RefineReport) -> Result<()> {
    write_atomic(
        &dir.join("learning_curve.csv"),
        plot::learning_curve_csv(&rep.curve).as_bytes(),
    )?;
    let svg = plot::learning_curve_svg(&rep.curve, "refinement by BPTT")
        .map_err(|e| anyhow::anyhow!("plot: {e}"))?;
    write_atomic(&dir.join("learning_curve.svg"), svg.as_bytes())
}

fn split_label(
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

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(cli) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo { out, seed } => demo(&out, seed),
        Command::Train {
            data,
            train,
            val,
            hyper,
            out,
        } => {
            let cfg = hyper.config()?;
            let restarts = hyper.restarts;
            let ds = load(&data.data)?;
            let train_set = ds.select(&train)?;
            ds.check_min_len(
                &train_set,
                cfg.min_train_len(),
                &format!("training with L={}, k={}", cfg.past, cfg.horizon),
            )?;
            let val_set = val.as_deref().map(|v| ds.select(v)).transpose()?;
            let val_refs = val_set.clone().unwrap_or_default();
            restarts::check(restarts, &val_refs)?;
            let bar = spinner();
            let start = Instant::now();
            let show = |p: restarts::Progress<'_>| bar.set_message(p.to_string());
            let fits = restarts::fit_all(&train_set, ds.d_o, ds.d_a, &cfg, restarts, &show)?;
            let chosen = restarts::choose(fits, &train_set, &val_refs, cfg.refine.as_ref(), &show)?;
            bar.finish_and_clear();
            if restarts > 1 {
                write_restarts(&out, &chosen)?;
                for (i, c) in chosen.candidates.iter().enumerate() {
                    println!(
                        "restart {} seed {}: validation MSE (mean over horizons) {:.6} in {:.2} s{}",
                        c.restart + 1,
                        c.seed,
                        c.val_mse,
                        c.seconds,
                        if i == chosen.chosen { "  <- kept" } else { "" }
                    );
                }
            }
            let (model, report) = (chosen.model, chosen.refine);
            let seconds = start.elapsed().as_secs_f64();
            write_model(&out, &model)?;
            if let Some(rep) = &report {
                write_curve(&out, rep)?;
                println!(
                    "refined {} epochs in {:.2} s (best epoch {}); learning curve in {}",
                    rep.curve.len() - 1,
                    rep.seconds,
                    rep.best_iteration,
                    out.join("learning_curve.svg").display()
                );
            }
            println!(
                "trained {} on {} trajectories in {seconds:.2} s; wrote {}",
                cfg.method.model_name(),
                train_set.len(),
                out.display()
            );
            if let (Some(val_set), Some(spec)) = (val_set, val) {
                let protocol = Protocol {
                    obs_min: model.obs_min.clone(),
                    obs_max: model.obs_max.clone(),
                    ..Protocol::from_training(&train_set, ds.d_o, cfg.horizon)
                };
                let report = Report {
                    dataset: format!("{} validation {spec}", data.data.display()),
                    horizons: (1..=cfg.horizon).collect(),
                    test_variance: test_variance(&val_set, ds.d_o),
                    seeds: None,
                    models: vec![ModelScore {
                        name: cfg.method.model_name().into(),
                        mse: protocol.mse(&model, &val_set)?,
                        train_seconds: seconds,
                        mse_min: None,
                        mse_max: None,
                    }],
                };
                print!("{}", report.table());
            }
            Ok(())
        }
        Command::Eval {
            model,
            data,
            test,
            json,
        } => {
            let m = Model::load(&model.join("model.json"))?;
            let ds = load(&data.data)?;
            if (ds.d_o, ds.d_a) != (m.dims.d_o, m.dims.d_a) {
                bail!(
                    "{}: d_o={}, d_a={}, but the model expects d_o={}, d_a={}",
                    data.data.display(),
                    ds.d_o,
                    ds.d_a,
                    m.dims.d_o,
                    m.dims.d_a
                );
            }
            let test_set = ds.select(&test)?;
            let k = m.dims.k;
            let protocol = Protocol {
                d_o: ds.d_o,
                k,
                burn_in: pscm_train::eval::BURN_IN,
                obs_min: m.obs_min.clone(),
                obs_max: m.obs_max.clone(),
            };
            ds.check_min_len(
                &test_set,
                protocol.burn_in + k,
                "evaluation (burn-in 10 + k)",
            )?;
            let report = Report {
                dataset: format!("{} test {test}", data.data.display()),
                horizons: (1..=k).collect(),
                test_variance: test_variance(&test_set, ds.d_o),
                seeds: None,
                models: vec![
                    ModelScore {
                        name: "last-obs".into(),
                        mse: protocol.mse(&LastObs { d_o: ds.d_o, k }, &test_set)?,
                        train_seconds: 0.0,
                        mse_min: None,
                        mse_max: None,
                    },
                    ModelScore {
                        name: m.config.method.model_name().into(),
                        mse: protocol.mse(&m, &test_set)?,
                        train_seconds: 0.0,
                        mse_min: None,
                        mse_max: None,
                    },
                ],
            };
            print_or_json(&report, json);
            Ok(())
        }
        Command::Bench {
            data,
            train,
            val,
            test,
            test_data,
            models,
            seeds,
            plot: plot_dir,
            hyper,
            gru,
            json,
        } => {
            let cfg = hyper.config()?;
            let gru = gru.config();
            let models = bench::parse_models(models.as_deref(), cfg.refine.is_some())?;
            let ds = load(&data.data)?;
            let test_ds = test_data.as_deref().map(load).transpose()?;
            let test_src = test_ds.as_ref().unwrap_or(&ds);
            if (test_src.d_o, test_src.d_a) != (ds.d_o, ds.d_a) {
                return Err(pscm_train::data::DataError::DimensionMismatch {
                    what: format!("{} and {}", ds.source, test_src.source),
                    a_o: ds.d_o,
                    a_a: ds.d_a,
                    b_o: test_src.d_o,
                    b_a: test_src.d_a,
                }
                .into());
            }
            let split = Split {
                label: split_label(
                    &data.data,
                    &train,
                    val.as_deref(),
                    &test,
                    test_data.as_deref().unwrap_or(&data.data),
                ),
                train: ds.select(&train)?,
                val: val
                    .as_deref()
                    .map(|v| ds.select(v))
                    .transpose()?
                    .unwrap_or_default(),
                test: test_src.select(&test)?,
                d_o: ds.d_o,
                d_a: ds.d_a,
            };
            let purpose = format!("training with L={}, k={}", cfg.past, cfg.horizon);
            ds.check_min_len(&split.train, cfg.min_train_len(), &purpose)?;
            test_src.check_min_len(
                &split.test,
                pscm_train::eval::BURN_IN + cfg.horizon,
                "evaluation (burn-in 10 + k)",
            )?;
            let seed_list: Vec<u64> = match &seeds {
                Some(spec) => parse_id_ranges(spec)?.into_iter().collect(),
                None => vec![cfg.seed],
            };
            let bar = spinner();
            let mut runs = Vec::new();
            let mut panels = Vec::new();
            for &seed in &seed_list {
                let cfg = Config {
                    seed,
                    ..cfg.clone()
                };
                let run = bench::run(&split, &models, &cfg, hyper.restarts, &gru, &|s| {
                    bar.set_message(format!("seed {seed}: {s}"))
                })?;
                if plot_dir.is_some() && panels.is_empty() {
                    let two = &split.test[..split.test.len().min(2)];
                    panels = bench::traces(&run, two, &[1, cfg.horizon])?;
                }
                runs.push(run.report);
            }
            bar.finish_and_clear();
            let report = if seeds.is_some() {
                Report::aggregate(&runs, seed_list)
            } else {
                runs.remove(0)
            };
            if let Some(dir) = &plot_dir {
                write_bench_plots(dir, &report, &panels)?;
            }
            print_or_json(&report, json);
            Ok(())
        }
        Command::Export {
            model,
            weights,
            regenerate_features,
            out,
            check_data,
            check_test,
        } => {
            let m = Model::load(&model.join("model.json"))?;
            let bytes = export::to_blob(&m, weights.kind(), regenerate_features)
                .context("encoding the blob")?;
            let loaded =
                pscm_core::blob::load(&bytes).context("the exported blob does not load")?;
            let fp = Footprint::of(bytes.len(), &loaded);
            let check = match (&check_data, &check_test) {
                (Some(path), Some(ids)) => Some((load(path)?, ids.clone())),
                _ => None,
            };
            write_atomic(&out, &bytes)?;
            let freqs = if regenerate_features {
                "regenerated"
            } else {
                "stored"
            };
            println!(
                "wrote {} ({:?} weights, frequencies {freqs})",
                out.display(),
                weights.kind()
            );
            println!("flash: {} bytes", fp.flash);
            println!(
                "RAM:   {} bytes state q + {} bytes step scratch; State<f32, {}, {}> = {} bytes; stack during a step or forecast ≤ {} bytes",
                fp.state,
                fp.scratch,
                loaded.dims().max_vector(),
                loaded.dims().step_scratch(),
                fp.state_struct,
                fp.stack
            );
            if let Some((ds, ids)) = check {
                let test = ds.select(&ids)?;
                let k = m.dims.k;
                let protocol = Protocol {
                    d_o: ds.d_o,
                    k,
                    burn_in: pscm_train::eval::BURN_IN,
                    obs_min: m.obs_min.clone(),
                    obs_max: m.obs_max.clone(),
                };
                let device = DeviceModel { blob: bytes };
                let reference = protocol.mse(&m, &test)?;
                let dev = protocol.mse(&device, &test)?;
                let (worst, mean) = state_error(&m, &device, &test)?;
                let row = |label: &str, v: &[f64]| {
                    println!(
                        "{label:<22}{}",
                        v.iter().map(|x| format!("{x:>10.5}")).collect::<String>()
                    )
                };
                println!(
                    "{:<22}{}",
                    "horizon",
                    (1..=k).map(|h| format!("{h:>10}")).collect::<String>()
                );
                row("MSE f64 reference", &reference);
                row("MSE f32 device", &dev);
                let change: Vec<f64> = reference
                    .iter()
                    .zip(&dev)
                    .map(|(r, d)| 100.0 * (d - r) / r)
                    .collect();
                row("relative change %", &change);
                println!("state error |q_dev - q_ref|/|q_ref|: max {worst:.3e}, mean {mean:.3e}");
            }
            Ok(())
        }
        Command::Inspect { blob } => {
            let bytes =
                std::fs::read(&blob).with_context(|| format!("{}: cannot read", blob.display()))?;
            let header = pscm_core::blob::parse_header(&bytes)
                .with_context(|| format!("{}", blob.display()))?;
            let model =
                pscm_core::blob::load(&bytes).with_context(|| format!("{}", blob.display()))?;
            let d = model.dims();
            let freqs = if header.regenerated {
                "regenerated from the seed"
            } else {
                "stored"
            };
            println!(
                "{}: pscm blob, format version {}, {:?} weights, frequencies {freqs}",
                blob.display(),
                header.version,
                header.weights
            );
            println!(
                "bytes: {} (header 12, payload {}, CRC 4; CRC-32 {:#010x})",
                bytes.len(),
                header.payload_len,
                header.crc
            );
            println!(
                "dims: d_o={} d_a={} k={} p={} p_o={} p_a={} p_fo={} p_fa={} p_xo={} p_xa={} p_oo={}",
                d.d_o, d.d_a, d.k, d.p, d.p_o, d.p_a, d.p_fo, d.p_fa, d.p_xo, d.p_xa, d.p_oo
            );
            let parts = model.parts();
            let tensors = [
                ("w_ex", parts.w_ex),
                ("w_oo", parts.w_oo),
                ("u_xa", parts.u_xa),
                ("u_oo", parts.u_oo),
                ("u_xo", parts.u_xo),
                ("u_st", parts.u_st),
                ("w_h", parts.w_h),
            ];
            for (name, t) in tensors {
                println!(
                    "  {name:<11} {:>5}x{:<5} {:>8} bytes",
                    t.rows,
                    t.cols,
                    t.stored_bytes()
                );
            }
            for (name, f) in [
                ("obs_map", parts.obs_map),
                ("act_map", parts.act_map),
                ("fut_act_map", parts.fut_act_map),
            ] {
                println!(
                    "  {name:<11} D={:<5} freqs {:>8} bytes, projection {:>8} bytes",
                    f.num_freqs(),
                    f.freqs.stored_bytes(),
                    f.proj.stored_bytes()
                );
            }
            let fp = Footprint::of(bytes.len(), &model);
            println!(
                "RAM: state {} B, step scratch {} B, State<f32, {}, {}> = {} B",
                fp.state,
                fp.scratch,
                d.max_vector(),
                d.step_scratch(),
                fp.state_struct
            );
            Ok(())
        }
        Command::Generate {
            out,
            trajectories,
            steps,
            seed,
        } => {
            if trajectories == 0 || steps == 0 {
                bail!("--trajectories and --steps must be at least 1");
            }
            let ds = synth::generate(&SynthConfig {
                trajectories,
                steps,
                seed,
                ..Default::default()
            });
            write_atomic(&out, to_csv(&ds).as_bytes())?;
            eprintln!(
                "wrote {} trajectories × {steps} steps to {}",
                trajectories,
                out.display()
            );
            Ok(())
        }
        Command::SynthCheck { data, substeps } => {
            let ds = load(&data.data)?;
            if (ds.d_o, ds.d_a) != (1, 1) {
                bail!(
                    "{}: the synthetic system has d_o = d_a = 1, the file has d_o={}, d_a={}",
                    data.data.display(),
                    ds.d_o,
                    ds.d_a
                );
            }
            let fits = synth::fit_replay(&ds, substeps);
            println!(
                "{:>5} {:>10} {:>10} {:>10} {:>10} {:>8}",
                "traj", "x1(0)", "x2(0)", "rms res", "max res", "obs rms"
            );
            for f in &fits {
                println!(
                    "{:>5} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>8.4}",
                    f.id, f.x0[0], f.x0[1], f.rms, f.max_abs, f.obs_rms
                );
            }
            let n = fits.len() as f64;
            let rms = (fits.iter().map(|f| f.rms * f.rms).sum::<f64>() / n).sqrt();
            let obs = (fits.iter().map(|f| f.obs_rms * f.obs_rms).sum::<f64>() / n).sqrt();
            println!(
                "overall: residual rms {rms:.4} against observation rms {obs:.4} ({:.1}%)",
                100.0 * rms / obs
            );
            Ok(())
        }
        Command::Plot { dir } => {
            let read = |name: &str| {
                let path = dir.join(name);
                std::fs::read_to_string(&path)
                    .with_context(|| format!("{}: cannot read", path.display()))
            };
            let report: Report =
                serde_json::from_str(&read("report.json")?).with_context(|| {
                    format!("{}: not a bench report", dir.join("report.json").display())
                })?;
            let panels = plot::traces_from_csv(&read("traces.csv")?)
                .map_err(|e| anyhow::anyhow!("{}: {e}", dir.join("traces.csv").display()))?;
            write_bench_plots(&dir, &report, &panels)
        }
        Command::Summary { data, select } => {
            let ds = load(&data.data)?;
            let set = match &select {
                Some(s) => ds.select(s)?,
                None => ds.trajectories.iter().collect(),
            };
            println!("{}: d_o={}, d_a={}", ds.source, ds.d_o, ds.d_a);
            print!("{}", ds.summary(&set));
            Ok(())
        }
    }
}

/// Trajectory CSV text (floats written losslessly).
fn to_csv(ds: &Dataset) -> String {
    let mut s = String::from("traj");
    (0..ds.d_o).for_each(|i| s.push_str(&format!(",obs_{i}")));
    (0..ds.d_a).for_each(|i| s.push_str(&format!(",act_{i}")));
    s.push('\n');
    for t in &ds.trajectories {
        for (o, a) in t.obs.chunks_exact(ds.d_o).zip(t.act.chunks_exact(ds.d_a)) {
            s.push_str(&t.id.to_string());
            o.iter()
                .chain(a)
                .for_each(|v| s.push_str(&format!(",{v:?}")));
            s.push('\n');
        }
    }
    s
}

/// Writes the benchmark's plots and their data: `mse.png`, `mse.csv`, `report.json`,
/// `traces.png`, `traces.csv`.
fn write_bench_plots(dir: &Path, report: &Report, panels: &[plot::TracePanel]) -> Result<()> {
    ensure_dir(dir)?;
    let seeds = report
        .seeds
        .as_ref()
        .map(|s| format!(", seeds {}–{} (bars: min–max)", s[0], s[s.len() - 1]))
        .unwrap_or_default();
    let title = format!("MSE against horizon{seeds}");
    let png =
        plot::mse_vs_horizon_png(report, &title).map_err(|e| anyhow::anyhow!("MSE plot: {e}"))?;
    write_atomic(&dir.join("mse.png"), &png)?;
    write_atomic(&dir.join("mse.csv"), plot::mse_csv(report).as_bytes())?;
    write_atomic(
        &dir.join("report.json"),
        serde_json::to_string_pretty(report)
            .context("report")?
            .as_bytes(),
    )?;
    let png = plot::traces_png(panels, 2).map_err(|e| anyhow::anyhow!("trace plot: {e}"))?;
    write_atomic(&dir.join("traces.png"), &png)?;
    write_atomic(&dir.join("traces.csv"), plot::traces_csv(panels).as_bytes())?;
    eprintln!(
        "wrote {} and {}",
        dir.join("mse.png").display(),
        dir.join("traces.png").display()
    );
    Ok(())
}

fn demo(out: &Path, seed: u64) -> Result<()> {
    let ds = synth::generate(&SynthConfig {
        seed,
        ..Default::default()
    });
    let cfg = Config {
        seed,
        ..Config::default()
    };
    let split = Split {
        label: format!("{} train 0-9 val 10-14 test 15-24", ds.source),
        train: ds.select("0-9")?,
        val: ds.select("10-14")?,
        test: ds.select("15-24")?,
        d_o: 1,
        d_a: 1,
    };
    let models = bench::parse_models(None, false)?;
    let bar = spinner();
    let gru = GruConfig {
        seed,
        ..GruConfig::default()
    };
    let run = bench::run(&split, &models, &cfg, 1, &gru, &|s| {
        bar.set_message(s.to_string())
    })?;
    let (report, trained) = (run.report, run.models);
    bar.finish_and_clear();
    let table = report.table();
    print!("{table}");
    ensure_dir(out)?;
    for (name, model) in &trained {
        write_model(&out.join(name), model)?;
    }
    let md = format!(
        "# pscm demo\n\nSynthetic system of Boots, Gretton and Gordon (2013), 25 trajectories × 100 steps, \
         generator seed {seed}; paper split and protocol; PSCM defaults L=20, k=10, D=1000, p=20, λ=1e-3.\n\n```\n{table}```\n\n\
         Models: {}.\n",
        trained
            .iter()
            .map(|(n, _)| format!("`{n}/model.json`"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    write_atomic(&out.join("report.md"), md.as_bytes())?;
    write_atomic(
        &out.join("report.json"),
        serde_json::to_string_pretty(&report)
            .context("report")?
            .as_bytes(),
    )?;
    eprintln!("wrote {}", out.display());
    Ok(())
}
