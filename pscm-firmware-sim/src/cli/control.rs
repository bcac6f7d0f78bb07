//! `pscm-firmware-sim control`: close the loop: the firmware steps and acts on an environment,
//! next to the f64 reference agent and a random policy on the same episodes; report the mean
//! returns.

use super::{check_share, outln, parse_faults, read};
use anyhow::{Context, Result, bail};
use clap::Args;
use pscm_firmware_sim::closed_loop;
use pscm_firmware_sim::firmware::Firmware;
use pscm_train::control::agent::{Agent, agent_core};
use pscm_train::control::args::EnvArgs;
use pscm_train::control::observe::PscmState;
use std::collections::BTreeMap;
use std::io::Write;
use std::path::PathBuf;

/// Close the loop: the firmware steps and acts on an environment, next to the f64
/// reference agent and a random policy on the same episodes; report the mean returns.
#[derive(Args)]
pub struct ControlArgs {
    /// The agent's blob (`pscm-train export --model AGENT_DIR`).
    #[arg(long)]
    blob: PathBuf,
    /// The environment and what it observes.
    #[command(flatten)]
    env: EnvArgs,
    /// The trained agent directory (`control --out`): the f64 reference. Without it the
    /// reference is the blob's own parameters in f64 arithmetic.
    #[arg(long)]
    model: Option<PathBuf>,
    /// Episodes per controller.
    #[arg(long, default_value_t = 20)]
    episodes: usize,
    /// Seed of the episodes' start states (and of the random policy and the faults).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Per-tick fault probabilities on the device, as `run` takes them.
    #[arg(long)]
    inject: Option<String>,
    /// Exit non-zero when the ratio is below this (or undefined).
    #[arg(long, allow_negative_numbers = true)]
    min_ratio: Option<f64>,
    /// Exit non-zero when more than this share of the device's ticks fault (or when every
    /// tick does), as `run` does: a device that skips its ticks is not controlling.
    #[arg(long, default_value_t = 0.5, allow_negative_numbers = true)]
    max_fault_share: f64,
    /// Print one JSON object.
    #[arg(long)]
    json: bool,
    /// Print no progress bar (it is also off when stderr is not a terminal).
    #[arg(long)]
    quiet: bool,
}

/// Refuses an agent's blob on an environment it was not trained on: the environment its
/// blob names (format 3: name and observed indices), and for every blob the action bounds
/// its policy clips to, which are the training environment's (an unbounded side is stored
/// as ±`f32::MAX`).
fn check_trained_on(
    path: &std::path::Path,
    bytes: &[u8],
    loaded: &pscm_core::ModelRef<'_>,
    env: &pscm_train::control::Env,
) -> Result<()> {
    let spec = env.spec();
    if let Some(rec) =
        pscm_core::blob::environment(bytes).with_context(|| path.display().to_string())?
    {
        let observed: Vec<usize> = (0..rec.observed_len())
            .filter_map(|i| rec.observed(i))
            .map(usize::from)
            .collect();
        if rec.name != spec.name || observed != env.observed() {
            bail!(
                "{}: the agent was trained on {} observing {observed:?}, this run is {} observing {:?}",
                path.display(),
                rec.name,
                spec.name,
                env.observed()
            );
        }
    }
    let Some(policy) = &loaded.parts().policy else {
        return Ok(());
    };
    let stored = |b: f64, sign: f32| {
        if b.is_finite() {
            b as f32
        } else {
            sign * f32::MAX
        }
    };
    for i in 0..spec.act_dim {
        let (lo, hi) = (policy.act_low.get::<f32>(i), policy.act_high.get::<f32>(i));
        let (want_lo, want_hi) = (stored(spec.act_low[i], -1.0), stored(spec.act_high[i], 1.0));
        if (lo, hi) != (want_lo, want_hi) {
            bail!(
                "{}: the agent's policy clips action {i} to [{lo}, {hi}], but {} takes [{}, {}]: it was trained on another environment",
                path.display(),
                spec.name,
                spec.act_low[i],
                spec.act_high[i]
            );
        }
    }
    Ok(())
}

/// `control`: the device, the reference and the random policy on the same episodes.
pub fn run(a: ControlArgs) -> Result<()> {
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    check_share(a.max_fault_share)?;
    if let Some(min) = a.min_ratio {
        if !min.is_finite() {
            bail!("--min-ratio {min}: expected a finite number (1 = as good as the reference)");
        }
    }
    let rates = parse_faults(a.inject.as_deref())?;
    let bytes = read(&a.blob)?;
    let header =
        pscm_core::blob::parse_header(&bytes).with_context(|| a.blob.display().to_string())?;
    let loaded = pscm_core::blob::load(&bytes).with_context(|| a.blob.display().to_string())?;
    if loaded.parts().policy.is_none() {
        bail!("{}: {}", a.blob.display(), pscm_core::Error::NoPolicy);
    }
    let d = loaded.dims();
    let agent = match &a.model {
        Some(dir) => Some(Agent::load(dir)?),
        None => None,
    };
    let mut env = a.env.open()?;
    let spec = env.spec().clone();
    if (spec.obs_dim, spec.act_dim) != (d.d_o, d.d_a) {
        bail!(
            "{}: the blob takes d_o = {}, d_a = {}, but {} observes {} values (indices {:?}) and takes {} actions; choose the agent's --observe",
            a.blob.display(),
            d.d_o,
            d.d_a,
            spec.name,
            spec.obs_dim,
            env.observed(),
            spec.act_dim
        );
    }
    check_trained_on(&a.blob, &bytes, &loaded, &env)?;
    let device_agent = match &agent {
        Some(ag) => {
            if ag.file.env != a.env.env || ag.file.observe != env.observed() {
                bail!(
                    "{}: the agent was trained on {} observing {:?}, this run is {} observing {:?}",
                    ag.dir.display(),
                    ag.file.env,
                    ag.file.observe,
                    a.env.env,
                    env.observed()
                );
            }
            let (model, policy) = ag.for_device()?;
            if model.dims.p != d.p || model.dims.k != d.k {
                bail!(
                    "{} and {} are different models: p = {} and {}",
                    a.blob.display(),
                    ag.dir.display(),
                    d.p,
                    model.dims.p
                );
            }
            Some((model, policy))
        }
        None => None,
    };
    let bar = indicatif::ProgressBar::new(3 * a.episodes as u64);
    if a.quiet {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    } else {
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "[{elapsed}] {bar:30} {pos}/{len} episodes {msg}",
            )
            .expect("a valid template"),
        );
    }
    let n = a.episodes as u64;
    let mut status = BTreeMap::new();
    let mut run = |label: &str,
                   ctl: &mut dyn closed_loop::Controller,
                   faults: Option<&mut closed_loop::Faults>,
                   status: &mut BTreeMap<String, u64>|
     -> Result<Vec<f64>> {
        bar.set_message(label.to_string());
        let mut faults = faults;
        (0..n)
            .map(|i| {
                let r =
                    closed_loop::episode(&mut env, ctl, a.seed, i, faults.as_deref_mut(), status)
                        .with_context(|| format!("{label}, episode {i}"))?;
                bar.inc(1);
                Ok(r.ret)
            })
            .collect()
    };
    let mut device = closed_loop::FirmwareController {
        firmware: Firmware::<f32>::boot(&bytes, usize::MAX)
            .map_err(|e| anyhow::anyhow!("{}: {e}", a.blob.display()))?,
    };
    let mut faults = closed_loop::Faults::new(rates, a.seed);
    let device_returns = run("device (f32)", &mut device, Some(&mut faults), &mut status)?;
    let mut ignored = BTreeMap::new();
    let (reference_label, reference_returns) = match &device_agent {
        Some((model, policy)) => {
            let core = agent_core(model, policy)?;
            let filter = PscmState::new(model, policy.input.recent_observations() > 0)?;
            let mut ctl = closed_loop::ReferenceController {
                filter,
                agent: core,
            };
            let dir = a
                .model
                .as_ref()
                .map(|m| m.display().to_string())
                .unwrap_or_default();
            (
                format!("agent {dir}"),
                run("reference (f64)", &mut ctl, None, &mut ignored)?,
            )
        }
        None => {
            let mut ctl = closed_loop::FirmwareController {
                firmware: Firmware::<f64>::boot(&bytes, usize::MAX)
                    .map_err(|e| anyhow::anyhow!("{}: {e}", a.blob.display()))?,
            };
            (
                "blob in f64".to_string(),
                run("reference (blob in f64)", &mut ctl, None, &mut ignored)?,
            )
        }
    };
    let mut random = closed_loop::RandomController::new(&spec.act_low, &spec.act_high, a.seed);
    let random_returns = run("random policy", &mut random, None, &mut ignored)?;
    bar.finish_and_clear();
    let weights = format!("{:?}", header.weights).to_lowercase();
    let report = closed_loop::report(
        &a.env.env,
        a.seed,
        &weights,
        &reference_label,
        [device_returns, reference_returns, random_returns],
        status,
    );
    let ticks: u64 = report.ticks_by_status.values().sum();
    let faults = ticks - report.ticks_by_status.get("ok").copied().unwrap_or(0);
    let faulted = pscm_firmware_sim::sim::fault_verdict(faults, ticks, a.max_fault_share);
    if a.json {
        outln!("{}", serde_json::to_string(&report)?)?;
    } else {
        outln!(
            "{} ({weights} weights) on {}, {} episodes from seed {}:",
            a.blob.display(),
            report.env,
            report.episodes,
            report.seed
        )?;
        let reference_row = format!("reference ({reference_label})");
        let w = reference_row.chars().count().max(14) + 2;
        outln!("{:<w$}{:>14}", "controller", "mean return")?;
        outln!("{:<w$}{:>14.2}", "device (f32)", report.return_mean)?;
        outln!(
            "{:<w$}{:>14.2}",
            reference_row,
            report.reference_return_mean
        )?;
        outln!("{:<w$}{:>14.2}", "random policy", report.random_return_mean)?;
        outln!(
            "ratio (device − random)/(reference − random): {}",
            report.ratio.map_or(
                "undefined (the reference does no better than random)".into(),
                |r| format!("{r:.4}")
            )
        )?;
        outln!(
            "device ticks by status: {} (faulted: {:.1} %)",
            report
                .ticks_by_status
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", "),
            100.0 * report.fault_share
        )?;
    }
    // Faults first: a ratio over ticks the device skipped measures the held action, not
    // the controller.
    match faulted {
        Ok(line) => eprintln!("{line}"),
        Err(line) => bail!("{line}; the device's returns are those of skipped ticks"),
    }
    if let Some(min) = a.min_ratio {
        match report.ratio {
            Some(r) if r >= min => {}
            Some(r) => bail!("ratio {r:.4} is below --min-ratio {min}"),
            None => bail!(
                "the ratio is undefined (the reference does no better than random), --min-ratio {min} cannot hold"
            ),
        }
    }
    Ok(())
}
