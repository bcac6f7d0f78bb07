//! `pscm-train summary`: per-coordinate statistics of a trajectory CSV.

use super::{DataArgs, load, out, outln};
use anyhow::Result;
use clap::Args;

/// Print summary statistics of a trajectory CSV (or of a selection of it).
#[derive(Args)]
pub struct SummaryArgs {
    #[command(flatten)]
    data: DataArgs,
    /// Trajectory ids to summarise (default: all).
    #[arg(long)]
    select: Option<String>,
}

/// Runs `summary`.
pub fn run(a: SummaryArgs) -> Result<()> {
    let ds = load(&a.data.data)?;
    let set = match &a.select {
        Some(s) => ds.select(s)?,
        None => ds.trajectories.iter().collect(),
    };
    outln!("{}: d_o={}, d_a={}", ds.source, ds.d_o, ds.d_a)?;
    out!("{}", ds.summary(&set))?;
    Ok(())
}
