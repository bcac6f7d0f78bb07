//! `pscm-train demo`: the synthetic benchmark end to end — data, the paper's split, joint
//! and conditional PSCMs next to every reference, the table, plots, report and models.

use super::plot::{BENCH_PLOT_FILES, bench_plot_files};
use super::{MODEL_FILES, ProgressArgs, model_files, out, outln};
use anyhow::Result;
use clap::Args;
use pscm_train::bench::{self, Split};
use pscm_train::data::synth::{self, SynthConfig};
use pscm_train::eval::baselines::{GruConfig, Readout};
use pscm_train::fit::config::Config;
use pscm_train::output::{check_out_files, write_dir};
use pscm_train::tune::Limits;
use std::path::PathBuf;

/// Generate the synthetic benchmark, train joint and conditional PSCMs, compare with the
/// reference models, print the table and write the report, plots and models.
#[derive(Args)]
pub struct DemoArgs {
    /// Output folder for report.md, report.json, the plots and the models.
    #[arg(long, default_value = "pscm-demo")]
    out: PathBuf,
    /// Seed of the data generator and of the models.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// Runs `demo`.
pub fn run(a: DemoArgs) -> Result<()> {
    // The paper's models beside every reference (the row of `train`'s defaults, which
    // refines for tens of seconds, is `bench`'s).
    let models: Vec<String> = bench::parse_models(None, false)?
        .into_iter()
        .filter(|m| m != "pscm-defaults")
        .collect();
    // What the demo writes: the plots, report.md, and each PSCM's model folder.
    let mut names: Vec<PathBuf> = BENCH_PLOT_FILES.iter().map(PathBuf::from).collect();
    names.push("report.md".into());
    for m in models.iter().filter(|m| m.starts_with("pscm")) {
        names.extend(MODEL_FILES.iter().map(|f| PathBuf::from(m).join(f)));
    }
    check_out_files(&a.out, &names)?;
    let seed = a.seed;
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
    let bar = a.progress.bar(models.len() as u64);
    // The readout `bench` chooses on this system's validation set (the observation; the
    // change scores 12× worse at h = 10), fixed so that the demo trains one GRU, not two.
    let gru = GruConfig {
        seed,
        readout: Readout::Observation,
        ..GruConfig::default()
    };
    let run = bench::run(
        &split,
        &models,
        &cfg,
        &cfg,
        1,
        &gru,
        &Limits::default(),
        &|s| {
            if let Some(m) = models.iter().position(|m| m == s) {
                bar.set_position(m as u64);
            }
            bar.set_message(format!("training {s}"));
        },
    )?;
    bar.set_message("plotting");
    let panels = bench::traces(&run, &split.test[..2], &[1, cfg.horizon])?;
    bar.finish_and_clear();
    let report = &run.report;
    let table = report.table();
    let meaning = format!(
        "MSE of the k-step forecasts on the test trajectories 15-24 at each horizon h (lower is \
         better; the test observations' variance, {:.4}, is the scale: an MSE near it means no \
         skill).",
        report.test_variance
    );
    let mut files = bench_plot_files(report, &panels)?;
    for (name, model) in &run.models {
        for (file, bytes) in model_files(model)? {
            files.push((PathBuf::from(name).join(file), bytes));
        }
    }
    let md = format!(
        "# pscm demo\n\nSynthetic system of Boots, Gretton and Gordon (2013), 25 trajectories × 100 steps, \
         generator seed {seed}; paper split and protocol; PSCM defaults L=20, k=10, D=1000, p=20, λ=1e-3.\n\n\
         {meaning}\n\n```\n{table}```\n\n![MSE against horizon](mse.png)\n\n![forecasts against truth](traces.png)\n\n\
         Models: {}.\n",
        run.models
            .iter()
            .map(|(n, _)| format!("`{n}/model.json`"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    files.push(("report.md".into(), md.into_bytes()));
    write_dir(&a.out, &files)?;
    out!("{table}")?;
    outln!("{meaning}")?;
    let d = a.out.display();
    outln!(
        "wrote {d}/: report.md, report.json, mse.png (MSE against horizon), traces.png \
         (forecasts against truth), and the models {}",
        run.models
            .iter()
            .map(|(n, _)| format!("{n}/"))
            .collect::<Vec<_>>()
            .join(", ")
    )?;
    Ok(())
}
