//! `pscm-train synth-check`: replay a synthetic-system CSV through the generator from fitted
//! start states and report the residual.

use super::{DataArgs, load, outln};
use anyhow::{Result, bail};
use clap::Args;
use pscm_train::data::synth;

/// Replay a synthetic-system CSV through the generator from fitted start states and report
/// the residual (how well the generator's equations match the data).
#[derive(Args)]
pub struct SynthCheckArgs {
    #[command(flatten)]
    data: DataArgs,
    /// RK4 sub-steps per sample.
    #[arg(long, default_value_t = 10)]
    substeps: usize,
}

/// Runs `synth-check`.
pub fn run(a: SynthCheckArgs) -> Result<()> {
    if a.substeps == 0 {
        bail!("--substeps must be at least 1");
    }
    let ds = load(&a.data.data)?;
    if (ds.d_o, ds.d_a) != (1, 1) {
        bail!(
            "{}: the synthetic system has d_o = d_a = 1, the file has d_o={}, d_a={}",
            a.data.data.display(),
            ds.d_o,
            ds.d_a
        );
    }
    let fits = synth::fit_replay(&ds, a.substeps);
    outln!(
        "{:>5} {:>10} {:>10} {:>10} {:>10} {:>8}",
        "traj",
        "x1(0)",
        "x2(0)",
        "rms res",
        "max res",
        "obs rms"
    )?;
    for f in &fits {
        outln!(
            "{:>5} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>8.4}",
            f.id,
            f.x0[0],
            f.x0[1],
            f.rms,
            f.max_abs,
            f.obs_rms
        )?;
    }
    let n = fits.len() as f64;
    let rms = (fits.iter().map(|f| f.rms * f.rms).sum::<f64>() / n).sqrt();
    let obs = (fits.iter().map(|f| f.obs_rms * f.obs_rms).sum::<f64>() / n).sqrt();
    outln!(
        "overall: residual rms {rms:.4} against observation rms {obs:.4} ({:.1}%)",
        100.0 * rms / obs
    )?;
    Ok(())
}
