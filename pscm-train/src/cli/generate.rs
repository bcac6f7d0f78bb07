//! `pscm-train generate`: write trajectories of the synthetic system as CSV.

use anyhow::{Result, bail};
use clap::Args;
use pscm_train::data::Dataset;
use pscm_train::output::{check_out_file, write_atomic};
use pscm_train::synth::{self, SynthConfig};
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
    write_atomic(&a.out, to_csv(&ds).as_bytes())?;
    eprintln!(
        "wrote {} trajectories × {} steps to {}",
        a.trajectories,
        a.steps,
        a.out.display()
    );
    Ok(())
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
