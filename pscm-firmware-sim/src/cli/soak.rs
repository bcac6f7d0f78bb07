//! `pscm-firmware-sim soak`: drive the firmware with the synthetic system generated live, next
//! to the f64 reference.

use super::{check_share, outln, read, verdict};
use anyhow::Result;
use clap::Args;
use pscm_firmware_sim::sim;
use pscm_train::fit::model::Model;
use std::io::Write;
use std::path::PathBuf;

/// Drive the firmware with the synthetic system generated live, next to the f64 reference.
#[derive(Args)]
pub struct SoakArgs {
    /// The model blob.
    #[arg(long)]
    blob: PathBuf,
    /// The trained model folder (the f64 reference).
    #[arg(long)]
    model: PathBuf,
    /// Ticks to run.
    #[arg(long, default_value_t = 1_000_000)]
    ticks: u64,
    /// Seed of the actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Exit non-zero when more than this share of ticks fault (clean data: none should).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    max_fault_share: f64,
    /// Print no progress bar (it is also off when stderr is not a terminal).
    #[arg(long)]
    quiet: bool,
}

/// Runs `soak`.
pub fn run(a: SoakArgs) -> Result<()> {
    let SoakArgs {
        blob,
        model,
        ticks,
        seed,
        max_fault_share,
        quiet,
    } = a;
    check_share(max_fault_share)?;
    let bytes = read(&blob)?;
    let reference = Model::load(&model.join("model.json"))?;
    let start = std::time::Instant::now();
    let bar = indicatif::ProgressBar::new(ticks);
    if quiet {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "[{elapsed}] {bar:30} {pos}/{len} ticks (about {eta} left)",
            )
            .expect("a valid template"),
        );
    }
    let r = sim::soak(&bytes, &reference, ticks, seed, &|t| bar.set_position(t))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    bar.finish_and_clear();
    outln!(
        "{} ticks in {:.1} s: faults {} {:?}, plant restarts {}, non-finite {}, max ‖q‖ {:.4}, drift against f64: final {:.3e}, mean {:.3e}, max {:.3e} ({} ticks above 1e-3)",
        r.ticks,
        start.elapsed().as_secs_f64(),
        r.faults,
        r.fault_kinds,
        r.plant_restarts,
        r.non_finite,
        r.max_state_norm,
        r.final_drift,
        r.mean_drift,
        r.max_drift,
        r.ticks_above_1e_3
    )?;
    verdict(sim::fault_verdict(r.faults, r.ticks, max_fault_share))
}
