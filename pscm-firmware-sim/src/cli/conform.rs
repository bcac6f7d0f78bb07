//! `pscm-firmware-sim conform`: run the device path and the f64 reference side by side; exit
//! non-zero on failure.

use super::{outln, read};
use anyhow::Result;
use clap::Args;
use pscm_firmware_sim::sim;
use pscm_train::data::Dataset;
use pscm_train::fit::model::Model;
use std::io::Write;
use std::path::PathBuf;

/// Run the device path and the f64 reference side by side; exit non-zero on failure.
#[derive(Args)]
pub struct ConformArgs {
    /// The model blob.
    #[arg(long)]
    blob: PathBuf,
    /// The trained model folder (the f64 reference).
    #[arg(long)]
    model: PathBuf,
    /// Trajectory CSV.
    #[arg(long)]
    data: PathBuf,
    /// Trajectory ids to compare on.
    #[arg(long)]
    test: String,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `conform`.
pub fn run(a: ConformArgs) -> Result<()> {
    let ConformArgs {
        blob,
        model,
        data,
        test,
        json,
    } = a;
    let bytes = read(&blob)?;
    let reference = Model::load(&model.join("model.json"))?;
    let ds = Dataset::load(&data)?;
    ds.check_dims(
        reference.dims.d_o,
        reference.dims.d_a,
        &format!("the model {}", model.display()),
    )?;
    let trajs = ds.select(&test)?;
    ds.check_min_len(
        &trajs,
        pscm_train::fit::config::BURN_IN + reference.dims.k,
        "conformance (burn-in 10 + k)",
    )?;
    let report = sim::conform(&bytes, &reference, &trajs).map_err(|e| anyhow::anyhow!("{e}"))?;
    if json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        let row = |label: &str, v: &[f64], pct: bool| {
            outln!(
                "{label:<22}{}",
                v.iter()
                    .map(|x| if pct {
                        format!("{:>10.4}", 100.0 * x)
                    } else {
                        format!("{x:>10.5}")
                    })
                    .collect::<String>()
            )
        };
        outln!(
            "{} ({} weights) against {} on {} steps",
            blob.display(),
            report.weights,
            model.display(),
            report.steps
        )?;
        outln!(
            "{:<22}{}",
            "horizon",
            (1..=report.mse_reference.len())
                .map(|h| format!("{h:>10}"))
                .collect::<String>()
        )?;
        row("MSE f64 reference", &report.mse_reference, false)?;
        row("MSE device", &report.mse_device, false)?;
        row("relative change %", &report.mse_relative_change, true)?;
        outln!(
            "state error (relative): max {:.3e}, mean {:.3e}; forecast difference max {:.3e}",
            report.state_error_max,
            report.state_error_mean,
            report.forecast_error_max
        )?;
        outln!(
            "tolerances: MSE change ≤ {} %, mean state error ≤ {:e} → {}",
            100.0 * report.mse_tolerance,
            report.state_tolerance,
            if report.pass { "PASS" } else { "FAIL" }
        )?;
    }
    if !report.pass {
        std::process::exit(1);
    }
    Ok(())
}
