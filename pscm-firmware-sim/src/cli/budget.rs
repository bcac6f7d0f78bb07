//! `pscm-firmware-sim budget`: count the operations of one step, one forecast and (for an
//! agent) one `act`; estimate µs, CPU share per tick, flash and RAM fit on MCU profiles.

use super::{outln, read};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_firmware_sim::counted::OpCounts;
use pscm_firmware_sim::profiles::{self, Profile};
use pscm_firmware_sim::sim;
use std::io::Write;
use std::path::PathBuf;

/// Count the operations of one step, one forecast and (for an agent) one `act`; estimate
/// µs, CPU share per tick, flash and RAM fit on MCU profiles.
#[derive(Args)]
pub struct BudgetArgs {
    /// The model blob.
    #[arg(long, required_unless_present = "print_profiles")]
    blob: Option<PathBuf>,
    /// Print the built-in profiles as JSON (the form `--profile-file` reads: a template for
    /// a profile of your own) and exit.
    #[arg(long, conflicts_with_all = ["blob", "profile", "profile_file"])]
    print_profiles: bool,
    /// One profile (default: every built-in one): cortex-m4f, cortex-m7, cortex-m0plus, esp32-s3.
    #[arg(long)]
    profile: Option<String>,
    /// A JSON file with a list of profiles (overrides the built-in ones).
    #[arg(long)]
    profile_file: Option<PathBuf>,
    /// Control rate in Hz.
    #[arg(long, default_value_t = 100.0, allow_negative_numbers = true)]
    rate: f64,
    /// Count one forecast per tick in the CPU share.
    #[arg(long)]
    with_forecast: bool,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
}

/// Runs `budget`.
pub fn run(a: BudgetArgs) -> Result<()> {
    let BudgetArgs {
        blob,
        print_profiles,
        profile,
        profile_file,
        rate,
        with_forecast,
        json,
    } = a;
    if print_profiles {
        outln!("{}", serde_json::to_string_pretty(&profiles::builtin())?)?;
        return Ok(());
    }
    let Some(blob) = blob else {
        bail!("budget needs --blob FILE (or --print-profiles)");
    };
    if !(rate > 0.0 && rate.is_finite()) {
        bail!("--rate {rate}: the control rate must be a positive number of ticks per second");
    }
    let bytes = read(&blob)?;
    let budget = sim::budget(&bytes).map_err(|e| anyhow::anyhow!("{}: {e}", blob.display()))?;
    let mut list: Vec<Profile> = match &profile_file {
        Some(f) => serde_json::from_slice(&read(f)?)
            .with_context(|| format!("{}: not a list of profiles", f.display()))?,
        None => profiles::builtin(),
    };
    if let Some(name) = &profile {
        list.retain(|p| &p.name == name);
        if list.is_empty() {
            bail!(
                "unknown profile `{name}`; known: {}",
                profiles::builtin()
                    .iter()
                    .map(|p| p.name.clone())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
    }
    let fits: Vec<sim::Fit> = list
        .iter()
        .map(|p| budget.on(p, rate, with_forecast))
        .collect();
    if json {
        outln!(
            "{}",
            serde_json::json!({ "budget": budget, "rate_hz": rate, "profiles": fits })
        )?;
        return Ok(());
    }
    let s = &budget.step;
    let f = &budget.forecast;
    outln!(
        "{}: flash {} B, RAM {} B (f32 state + scratch)",
        blob.display(),
        budget.flash,
        budget.ram
    )?;
    outln!(
        "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}{:>12}{:>13}{:>8}{:>14}{:>11}",
        "per",
        "mul-add",
        "add",
        "div",
        "sqrt",
        "sin/cos",
        "regen. freq",
        "int mul-add",
        "int pair m-a",
        "conv",
        "int sin/cos",
        "int calls"
    )?;
    ops_row("step", s, budget.normals_step)?;
    ops_row("forecast", f, budget.normals_forecast)?;
    if let Some(a) = &budget.act {
        ops_row("act", a, 0)?;
    }
    let act = if budget.act.is_some() {
        " and one act"
    } else {
        ""
    };
    outln!(
        "at {rate} Hz{}:",
        if with_forecast {
            format!(", one step{act} and one forecast per tick")
        } else {
            format!(", one step{act} per tick")
        }
    )?;
    outln!(
        "{:<16}{:>12}{:>10}{:>14}{:>11}{:>7}{:>7}",
        "profile",
        "µs/step",
        "µs/act",
        "µs/forecast",
        "CPU share",
        "flash",
        "RAM"
    )?;
    for fit in &fits {
        let yes = |b: bool| if b { "fits" } else { "NO" };
        outln!(
            "{:<16}{:>12.1}{:>10}{:>14.1}{:>10.1}%{:>7}{:>7}",
            fit.profile,
            fit.step_us,
            fit.act_us.map_or("-".into(), |a| format!("{a:.1}")),
            fit.forecast_us,
            100.0 * fit.cpu_share,
            yes(fit.flash_fits),
            yes(fit.ram_fits)
        )?;
    }
    Ok(())
}

/// One row of `budget`'s table of operations.
fn ops_row(name: &str, o: &OpCounts, normals: u64) -> std::io::Result<()> {
    outln!(
        "{:<10}{:>12}{:>10}{:>8}{:>8}{:>10}{:>12}{:>12}{:>13}{:>8}{:>14}{:>11}",
        name,
        o.mac(),
        o.add,
        o.div,
        o.sqrt,
        o.trig,
        normals,
        o.imac,
        o.idot,
        o.conv,
        o.itrig,
        o.icall
    )
}
