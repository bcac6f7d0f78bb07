//! `pscm-train tune`: search the PSCM settings on validation trajectories (optionally among
//! those that fit a device) and write the best model like `train`, with `tune.csv`.

use super::export::WeightArg;
use super::{
    DataArgs, LEARNING_CURVE_FILES, MODEL_FILES, ProgressArgs, learning_curve_files, load,
    model_files, out, outln,
};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_train::device::profiles::{self, Profile};
use pscm_train::eval::protocol::test_variance;
use pscm_train::eval::report::{ModelScore, Report};
use pscm_train::fit::config::Config;
use pscm_train::output::{check_out_files, write_dir};
use pscm_train::tune::{self, DeviceTarget, Limits, Phase, Space, Status};
use std::path::PathBuf;
use std::time::Duration;

/// The search's limits (shared with `bench --models …,pscm-tuned`).
#[derive(Args, Clone, Debug)]
pub struct TuneArgs {
    /// Stop the search after this many seconds, keeping the best model found (a fit under
    /// way finishes first). Without it, the search runs its full plan.
    #[arg(long, allow_negative_numbers = true)]
    pub time_limit: Option<f64>,
    /// Structures to screen by an unrefined fit, at most.
    #[arg(long, default_value_t = Limits::default().screen)]
    pub screen: usize,
    /// Refinement arms (a structure × refinement settings) of the first rung.
    #[arg(long, default_value_t = Limits::default().arms)]
    pub arms: usize,
    /// Refinement epochs of the last rung (rungs: /27, /9, /3 and this; 0 = no refinement).
    #[arg(long, default_value_t = Limits::default().max_epochs)]
    pub max_epochs: usize,
    /// Threads (default: every core): trials run side by side, and a fit or refinement
    /// alone uses them all. Results are the same on any number.
    #[arg(long)]
    pub jobs: Option<usize>,
}

impl TuneArgs {
    /// The checked limits.
    pub fn limits(&self) -> Result<Limits> {
        let time_limit = match self.time_limit {
            None => None,
            Some(t) if t > 0.0 && t.is_finite() && t < 1e9 => Some(Duration::from_secs_f64(t)),
            Some(t) => bail!("--time-limit {t}: expected a positive number of seconds"),
        };
        if self.screen == 0 {
            bail!("--screen 0: the search needs at least one structure to screen");
        }
        if self.jobs == Some(0) {
            bail!("--jobs 0: expected at least one worker thread");
        }
        Ok(Limits {
            time_limit,
            screen: self.screen,
            arms: self.arms,
            max_epochs: self.max_epochs,
            jobs: self.jobs.unwrap_or(Limits::default().jobs),
        })
    }
}

/// Search the PSCM settings on validation trajectories; write the best model and tune.csv.
#[derive(Args)]
pub struct TuneCmdArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Training trajectory ids, e.g. `0-9`.
    #[arg(long)]
    train: String,
    /// Validation trajectory ids: every trial is scored on them.
    #[arg(long)]
    val: String,
    /// Accept training and validation ids that overlap (a warning is printed).
    #[arg(long)]
    allow_overlap: bool,
    /// Forecast horizon k.
    #[arg(long, default_value_t = 10)]
    horizon: usize,
    /// Seed of the search and of every fit.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    limits: TuneArgs,
    /// Keep only models that fit this MCU profile (cortex-m4f, cortex-m7, cortex-m0plus,
    /// esp32-s3, or one of --profile-file): blob in flash, state in RAM, step within a tick.
    #[arg(long)]
    profile: Option<String>,
    /// A JSON file with a list of profiles (as `pscm-firmware-sim budget` reads).
    #[arg(long, requires = "profile")]
    profile_file: Option<PathBuf>,
    /// Control rate in Hz of the profile's constraint.
    #[arg(
        long,
        default_value_t = 100.0,
        allow_negative_numbers = true,
        requires = "profile"
    )]
    rate: f64,
    /// Weight type of the blob the profile's constraint is checked on.
    #[arg(long, value_enum, default_value_t = WeightArg::F32, requires = "profile")]
    weights: WeightArg,
    /// Count one forecast per tick too in the profile's time constraint.
    #[arg(long, requires = "profile")]
    with_forecast: bool,
    /// Output folder for the best model.
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// The device target of `--profile`, if any.
fn target(a: &TuneCmdArgs) -> Result<Option<DeviceTarget>> {
    let Some(name) = &a.profile else {
        return Ok(None);
    };
    if !(a.rate > 0.0 && a.rate.is_finite()) {
        bail!(
            "--rate {}: the control rate must be a positive number of ticks per second",
            a.rate
        );
    }
    let list: Vec<Profile> = match &a.profile_file {
        Some(f) => {
            let bytes =
                std::fs::read(f).with_context(|| format!("{}: cannot read", f.display()))?;
            serde_json::from_slice(&bytes)
                .with_context(|| format!("{}: not a list of profiles", f.display()))?
        }
        None => profiles::builtin(),
    };
    let Some(profile) = list.iter().find(|p| &p.name == name).cloned() else {
        bail!(
            "unknown profile `{name}`; known: {}",
            list.iter()
                .map(|p| p.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    Ok(Some(DeviceTarget {
        profile,
        rate_hz: a.rate,
        weights: a.weights.kind(),
        with_forecast: a.with_forecast,
    }))
}

/// Runs `tune`.
pub fn run(a: TuneCmdArgs) -> Result<()> {
    let limits = a.limits.limits()?;
    pscm_train::parallel::set_jobs(limits.jobs);
    let target = target(&a)?;
    let names = [&MODEL_FILES[..], &["tune.csv"], &LEARNING_CURVE_FILES[..]].concat();
    check_out_files(&a.out, &names)?;
    let base = Config {
        horizon: a.horizon,
        seed: a.seed,
        ..Config::default()
    };
    base.check()?;
    let ds = load(&a.data.data)?;
    let train = ds.select(&a.train)?;
    let val = ds.select(&a.val)?;
    ds.check_disjoint(
        &[("training", &a.train, &train), ("validation", &a.val, &val)],
        a.allow_overlap,
    )?;
    ds.check_min_len(
        &val,
        pscm_train::fit::config::BURN_IN + a.horizon,
        "validation (burn-in 10 + k)",
    )?;
    let min_len = train.iter().map(|t| t.len(ds.d_o)).min().unwrap_or(0);
    let space = Space::for_data(min_len, a.horizon).with_context(|| {
        format!(
            "the shortest training trajectory has {min_len} steps; tune needs L + k + 1 ≤ \
             {min_len} with L ≥ 5 and k = {} (give longer trajectories or a smaller --horizon)",
            a.horizon
        )
    })?;
    // A bar over the planned trials; with a time limit (brackets until it), over its seconds.
    let start = std::time::Instant::now();
    let bar = match limits.time_limit {
        Some(t) => a.progress.bar(t.as_secs()),
        None => a.progress.bar(limits.planned() as u64),
    };
    let outcome = tune::search(
        &train,
        &val,
        ds.d_o,
        ds.d_a,
        &base,
        &space,
        &limits,
        target.as_ref(),
        &|p| {
            bar.set_position(match limits.time_limit {
                Some(_) => start.elapsed().as_secs(),
                None => p.done as u64,
            });
            let best = p
                .best
                .map(|(v, id)| format!(", best validation MSE {v:.5} (trial {id})"))
                .unwrap_or_default();
            bar.set_message(format!("{} trials{best}", p.done));
        },
    )?;
    bar.finish_and_clear();
    let chosen = &outcome.trials[outcome.best];
    let mut files = model_files(&outcome.model)?;
    files.push((
        "tune.csv".into(),
        tune::record::tune_csv(&outcome.trials, a.horizon, outcome.best)?,
    ));
    if let Some(rep) = &outcome.refine {
        files.extend(learning_curve_files(rep)?);
    }
    write_dir(&a.out, &files)?;
    let count = |f: &dyn Fn(&tune::Trial) -> bool| outcome.trials.iter().filter(|t| f(t)).count();
    outln!(
        "{} trials in {:.0} s{}: {} screened, {} refined; {} did not fit the device, {} failed",
        outcome.trials.len(),
        outcome.seconds,
        if outcome.stopped_by_limit {
            " (stopped at the time limit)"
        } else {
            ""
        },
        count(&|t| t.phase == Phase::Screen),
        count(&|t| t.phase != Phase::Screen),
        count(&|t| matches!(t.status, Status::DoesNotFit(_))),
        count(&|t| matches!(t.status, Status::Failed(_))),
    )?;
    outln!(
        "best: trial {} ({}): {}",
        chosen.id,
        phase_name(chosen.phase),
        settings(&chosen.config)
    )?;
    if let (Some(d), Some(t)) = (&chosen.device, &target) {
        outln!(
            "on {} at {} Hz with {:?} weights: flash {} B, RAM {} B, {:.1} µs per step ({:.1} % of a tick)",
            t.profile.name,
            t.rate_hz,
            t.weights,
            d.flash,
            d.ram,
            d.step_us,
            100.0 * d.fit.cpu_share
        )?;
    }
    outln!(
        "wrote {} (model.json, config.json, tune.csv)",
        a.out.display()
    )?;
    let report = Report {
        dataset: format!("{} validation {}", a.data.data.display(), a.val),
        horizons: (1..=a.horizon).collect(),
        test_variance: test_variance(&val, ds.d_o),
        seeds: None,
        models: vec![ModelScore {
            name: "pscm-tuned".into(),
            mse: chosen.val_mse.clone(),
            train_seconds: outcome.seconds,
            mse_min: None,
            mse_max: None,
        }],
    };
    out!("{}", report.table())?;
    Ok(())
}

fn phase_name(p: Phase) -> String {
    match p {
        Phase::Screen => "unrefined".into(),
        Phase::Rung(i) => format!("refined, rung {}", i + 1),
    }
}

/// The searched settings of `c` as the `train` flags that give the same model (from the
/// paper's preset, so that what `c` leaves out stays out).
pub fn settings(c: &Config) -> String {
    let mut s = format!(
        "--preset paper --past {} --num-freqs {} --p {} --lambda {} --lambda-filter {} --bandwidth-percentile {} --method {}",
        c.past,
        c.num_freqs,
        c.p,
        c.lambda,
        c.lambda_filter,
        c.bandwidth_percentile,
        match c.method {
            pscm_train::fit::config::Stage1Method::Joint => "joint",
            pscm_train::fit::config::Stage1Method::Conditional => "conditional",
        }
    );
    if c.increments {
        s.push_str(" --increments");
    }
    if c.history_linear {
        s.push_str(" --history-linear");
    }
    if c.orthogonal_features {
        s.push_str(" --orthogonal-features");
    }
    if let Some(b) = &c.bilinear {
        s.push_str(&format!(" --filter bilinear --bilinear-rank {}", b.rank));
    }
    if let Some(l) = &c.linear {
        s.push_str(&format!(
            " --linear {} --linear-lambda {}",
            l.lags, l.lambda
        ));
        if let Some(r) = &l.recursive {
            s.push_str(&format!(" --recursive {}", r.features));
            if let Some(lambda) = r.lambda {
                s.push_str(&format!(" --recursive-lambda {lambda}"));
            }
        }
    }
    if let Some(r) = &c.refine {
        s.push_str(&format!(
            " --refine {} --learning-rate {} --weight-decay {} --batch {} --patience {} --max-halvings {} --refine-scope {}",
            r.iterations,
            r.learning_rate,
            r.weight_decay,
            r.batch,
            r.patience,
            r.max_halvings,
            format!("{:?}", r.scope).to_lowercase()
        ));
    }
    s
}
