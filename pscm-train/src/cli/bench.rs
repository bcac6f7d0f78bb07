//! `pscm-train bench`: train every known model (or those named) on one split, over one seed
//! or several, and print the MSE table.

use super::plot::{BENCH_PLOT_FILES, bench_plot_files};
use super::tune::TuneArgs;
use super::{
    DataArgs, GruArgs, HyperArgs, ProgressArgs, SeedArgs, load, print_or_json, split_label,
};
use anyhow::Result;
use clap::Args;
use pscm_train::bench::{self, Split};
use pscm_train::data::parse_id_ranges;
use pscm_train::eval::report::Report;
use pscm_train::fit::config::{Config, Preset};
use pscm_train::output::{check_out_files, write_dir};
use std::path::PathBuf;

/// Train every known model (or those named) on one split and print the MSE table.
#[derive(Args)]
pub struct BenchArgs {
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
    /// Accept training, validation and test ids of one file that overlap (a warning is
    /// printed).
    #[arg(long)]
    allow_overlap: bool,
    /// Comma-separated models: last-obs, arx, rff-arx, n4sid, gru, pscm-joint, pscm-cond,
    /// pscm-joint-refined, pscm-cond-refined, pscm-tuned (default: all but pscm-tuned; the
    /// refined ones with --refine). pscm-tuned runs `tune`'s search on --val within the
    /// --time-limit, --screen, --arms, --max-epochs and --jobs given here.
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
    seed: SeedArgs,
    #[command(flatten)]
    gru: GruArgs,
    #[command(flatten)]
    tune: TuneArgs,
    /// Print exactly one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// Runs `bench`.
pub fn run(a: BenchArgs) -> Result<()> {
    let cfg = a.hyper.config(a.seed.seed)?;
    // `pscm-defaults`: what `train` makes with the same explicit settings.
    let defaults = a.hyper.config_with(a.seed.seed, Preset::Pscm)?;
    let gru = a.gru.config()?;
    let tune = a.tune.limits()?;
    // Every fit of the bench (and pscm-tuned's trials) on --jobs threads.
    pscm_train::parallel::set_jobs(tune.jobs);
    let models = bench::parse_models(a.models.as_deref(), cfg.refine.is_some())?;
    if let Some(dir) = &a.plot {
        check_out_files(dir, &BENCH_PLOT_FILES)?;
    }
    let seed_list: Vec<u64> = match &a.seeds {
        Some(spec) => parse_id_ranges(spec)?.into_iter().collect(),
        None => vec![cfg.seed],
    };
    let ds = load(&a.data.data)?;
    let test_ds = a.test_data.as_deref().map(load).transpose()?;
    let test_src = test_ds.as_ref().unwrap_or(&ds);
    test_src.check_dims(ds.d_o, ds.d_a, &ds.source)?;
    let val = a
        .val
        .as_deref()
        .map(|v| ds.select(v))
        .transpose()?
        .unwrap_or_default();
    let split = Split {
        label: split_label(
            &a.data.data,
            &a.train,
            a.val.as_deref(),
            &a.test,
            a.test_data.as_deref().unwrap_or(&a.data.data),
        ),
        train: ds.select(&a.train)?,
        val,
        test: test_src.select(&a.test)?,
        d_o: ds.d_o,
        d_a: ds.d_a,
    };
    let mut sets = vec![("training", a.train.as_str(), &split.train[..])];
    if let Some(v) = &a.val {
        sets.push(("validation", v, &split.val[..]));
    }
    if test_ds.is_none() {
        sets.push(("test", &a.test, &split.test[..]));
    }
    ds.check_disjoint(&sets, a.allow_overlap)?;
    let purpose = format!("training with L={}, k={}", cfg.past, cfg.horizon);
    ds.check_min_len(&split.train, cfg.min_train_len(), &purpose)?;
    test_src.check_min_len(
        &split.test,
        pscm_train::fit::config::BURN_IN + cfg.horizon,
        "evaluation (burn-in 10 + k)",
    )?;
    let bar = a.progress.bar((seed_list.len() * models.len()) as u64);
    let mut runs = Vec::new();
    let mut panels = Vec::new();
    for (n, &seed) in seed_list.iter().enumerate() {
        let cfg = Config {
            seed,
            ..cfg.clone()
        };
        let defaults = Config {
            seed,
            ..defaults.clone()
        };
        let run = bench::run(
            &split,
            &models,
            &cfg,
            &defaults,
            a.seed.restarts,
            &gru,
            &tune,
            &|s| {
                if let Some(m) = models.iter().position(|m| m == s) {
                    bar.set_position((n * models.len() + m) as u64);
                }
                bar.set_message(format!("seed {seed}: {s}"));
            },
        )?;
        if a.plot.is_some() && panels.is_empty() {
            let two = &split.test[..split.test.len().min(2)];
            panels = bench::traces(&run, two, &[1, cfg.horizon])?;
        }
        runs.push(run.report);
    }
    bar.finish_and_clear();
    let report = if a.seeds.is_some() {
        Report::aggregate(&runs, seed_list)
    } else {
        runs.remove(0)
    };
    if let Some(dir) = &a.plot {
        write_dir(dir, &bench_plot_files(&report, &panels)?)?;
        eprintln!(
            "wrote {} and {}",
            dir.join("mse.png").display(),
            dir.join("traces.png").display()
        );
    }
    print_or_json(&report, a.json)
}
