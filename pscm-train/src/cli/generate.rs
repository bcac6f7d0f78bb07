//! `pscm-train generate`: write trajectories of the synthetic system as CSV.

use anyhow::{Result, bail};
use clap::Args;
use pscm_train::data::synth::{self, SynthConfig};
use pscm_train::output::{check_out_file, write_atomic};
use std::path::PathBuf;

/// Write a synthetic-system dataset as trajectory CSV.
#[derive(Args)]
pub struct GenerateArgs {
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
}

/// Runs `generate`.
pub fn run(a: GenerateArgs) -> Result<()> {
    if a.trajectories == 0 || a.steps == 0 {
        bail!("--trajectories and --steps must be at least 1");
    }
    check_out_file(&a.out)?;
    let ds = synth::generate(&SynthConfig {
        trajectories: a.trajectories,
        steps: a.steps,
        seed: a.seed,
        ..Default::default()
    });
    write_atomic(&a.out, ds.to_csv().as_bytes())?;
    eprintln!(
        "wrote {} trajectories × {} steps to {}",
        a.trajectories,
        a.steps,
        a.out.display()
    );
    Ok(())
}
