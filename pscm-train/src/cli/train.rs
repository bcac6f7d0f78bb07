//! `pscm-train train`: fit a PSCM (optionally refined, the best of several feature seeds) and
//! write its model folder; with `--val`, print its validation table.

use super::{
    DataArgs, HyperArgs, LEARNING_CURVE_FILES, MODEL_FILES, ProgressArgs, SeedArgs,
    learning_curve_files, load, model_files, out, outln,
};
use anyhow::Result;
use clap::Args;
use indicatif::HumanCount;
use pscm_train::eval::protocol::{Protocol, test_variance};
use pscm_train::eval::report::{ModelScore, Report};
use pscm_train::fit::config::Preset;
use pscm_train::linalg::rows::with_row_progress;
use pscm_train::output::{check_out_files, write_dir};
use pscm_train::tune::restarts;
use std::path::PathBuf;
use std::time::Instant;

/// Fit a PSCM on trajectories of a CSV and write model.json and config.json.
#[derive(Args)]
pub struct TrainArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Training trajectory ids, e.g. `0-9`.
    #[arg(long)]
    train: String,
    /// Validation trajectory ids: their MSE table is printed after training.
    #[arg(long)]
    val: Option<String>,
    /// Accept training and validation ids that overlap (a warning is printed).
    #[arg(long)]
    allow_overlap: bool,
    #[command(flatten)]
    hyper: HyperArgs,
    /// The values of the settings left out: `pscm` (a recursive linear path of 2 lags and
    /// 2000 random features, and 300 epochs of refinement of the whole filter but its
    /// frequencies: the most accurate defaults found, docs/ACCURACY.md) or `paper` (the
    /// paper's PSCM: no linear path, no refinement).
    #[arg(long, value_enum, default_value_t = Preset::Pscm)]
    preset: Preset,
    #[command(flatten)]
    seed: SeedArgs,
    /// Output folder for the model.
    #[arg(long)]
    out: PathBuf,
    /// Threads of the fit and the refinement (default: every core; at most 256). The model
    /// is the same, bit for bit, on any number.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=256))]
    jobs: Option<u64>,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// Runs `train`.
pub fn run(a: TrainArgs) -> Result<()> {
    let cfg = a.hyper.config_with(a.seed.seed, a.preset)?;
    pscm_train::parallel::set_jobs(a.jobs.map_or(0, |n| n as usize));
    let restarts = a.seed.restarts;
    let mut names = MODEL_FILES.to_vec();
    if restarts > 1 {
        names.push("restarts.csv");
    }
    if cfg.refine.is_some() {
        names.extend(LEARNING_CURVE_FILES);
    }
    check_out_files(&a.out, &names)?;
    let ds = load(&a.data.data)?;
    let train_set = ds.select(&a.train)?;
    ds.check_min_len(
        &train_set,
        cfg.min_train_len(),
        &format!("training with L={}, k={}", cfg.past, cfg.horizon),
    )?;
    let val_set = a.val.as_deref().map(|v| ds.select(v)).transpose()?;
    let val_refs = val_set.clone().unwrap_or_default();
    if let Some(spec) = &a.val {
        ds.check_disjoint(
            &[
                ("training", &a.train, &train_set),
                ("validation", spec, &val_refs),
            ],
            a.allow_overlap,
        )?;
    }
    restarts::check(restarts, &val_refs)?;
    // With refinement, a bar over every restart's epochs at most (early stopping may end a
    // restart sooner, so the estimate is an upper bound); without, a spinner of the stages.
    let epochs = cfg.refine.as_ref().map(|r| r.iterations);
    let bar = match epochs {
        Some(n) => a.progress.bar((restarts * n) as u64),
        None => a.progress.spinner(),
    };
    let start = Instant::now();
    // The stage, and while the fit streams its windows the throughput of its passes.
    let stage = std::rc::Rc::new(std::cell::RefCell::new(String::new()));
    let show = |p: restarts::Progress<'_>| {
        if let (
            Some(n),
            restarts::Progress::Refine {
                restart, iteration, ..
            },
        ) = (epochs, &p)
        {
            bar.set_position((restart * n + iteration) as u64);
        }
        let message = p.to_string();
        bar.set_message(message.clone());
        *stage.borrow_mut() = message;
    };
    let throughput = {
        let (bar, stage, streamed) = (bar.clone(), stage.clone(), std::cell::Cell::new(0u64));
        move |rows: usize| {
            streamed.set(streamed.get() + rows as u64);
            let rate = streamed.get() as f64 / start.elapsed().as_secs_f64().max(1e-3);
            bar.set_message(format!(
                "{} · {} window rows through the passes, {}/s",
                stage.borrow(),
                HumanCount(streamed.get()),
                HumanCount(rate as u64)
            ));
        }
    };
    let fits = with_row_progress(throughput, || {
        restarts::fit_all(&train_set, &val_refs, ds.d_o, ds.d_a, &cfg, restarts, &show)
    })?;
    let chosen = restarts::choose(fits, &train_set, &val_refs, cfg.refine.as_ref(), &show)?;
    bar.finish_and_clear();
    let mut files = model_files(&chosen.model)?;
    if restarts > 1 {
        files.push(("restarts.csv".into(), restarts_csv(&chosen).into_bytes()));
    }
    if let Some(rep) = &chosen.refine {
        files.extend(learning_curve_files(rep)?);
    }
    let seconds = start.elapsed().as_secs_f64();
    write_dir(&a.out, &files)?;
    if restarts > 1 {
        for (i, c) in chosen.candidates.iter().enumerate() {
            outln!(
                "restart {} seed {}: validation MSE (mean over horizons) {:.6} in {:.2} s{}",
                c.restart + 1,
                c.seed,
                c.val_mse,
                c.seconds,
                if i == chosen.chosen { "  <- kept" } else { "" }
            )?;
        }
    }
    let model = chosen.model;
    if let Some(rep) = &chosen.refine {
        outln!(
            "refined {} epochs in {:.2} s (best epoch {}); learning curve in {}",
            rep.curve.len() - 1,
            rep.seconds,
            rep.best_iteration,
            a.out.join("learning_curve.svg").display()
        )?;
    }
    let steps: usize = train_set.iter().map(|t| t.len(ds.d_o)).sum();
    outln!(
        "trained {} on {} trajectories ({steps} steps) in {seconds:.2} s ({:.0} steps/s, up to {} \
         threads); wrote {}",
        cfg.method.model_name(),
        train_set.len(),
        steps as f64 / seconds.max(1e-9),
        pscm_train::parallel::jobs(),
        a.out.display()
    )?;
    if let (Some(val_set), Some(spec)) = (val_set, &a.val) {
        let report = Report {
            dataset: format!("{} validation {spec}", a.data.data.display()),
            horizons: (1..=cfg.horizon).collect(),
            test_variance: test_variance(&val_set, ds.d_o),
            seeds: None,
            models: vec![ModelScore {
                name: cfg.method.model_name().into(),
                mse: Protocol::for_model(&model).mse(&model, &val_set)?,
                train_seconds: seconds,
                mse_min: None,
                mse_max: None,
            }],
        };
        out!("{}", report.table())?;
    }
    Ok(())
}

/// `restarts.csv`: every restart's seed, validation MSE and time; the kept one marked.
fn restarts_csv(chosen: &restarts::Chosen) -> String {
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
    csv
}
