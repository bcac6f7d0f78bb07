//! `pscm-train env-bench`: steps per second of environments, and for `gym:` ones the same
//! environment stepped inside Python, so the adapter's overhead per step shows.

use super::{AdapterArgs, ProgressArgs, outln};
use anyhow::{Context, Result};
use clap::Args;
use pscm_train::control::{self, Env, gym::GymEnv, speed};
use serde::Serialize;

/// Measure steps per second of environments (and the Gymnasium adapter's overhead).
#[derive(Args)]
pub struct EnvBenchArgs {
    /// Environments to time (comma-separated).
    #[arg(long, value_delimiter = ',', default_values_t = ["pendulum".to_string(), "cartpole".to_string()])]
    envs: Vec<String>,
    /// Steps per environment.
    #[arg(long, default_value_t = 200_000)]
    steps: u64,
    /// Seed of the random actions and start states.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[command(flatten)]
    adapter: AdapterArgs,
    /// Print exactly one JSON object on stdout instead of the table.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// One environment's timing.
#[derive(Serialize)]
struct Row {
    env: String,
    steps: u64,
    seconds: f64,
    steps_per_second: f64,
    /// The same environment stepped inside Python (gym: only).
    python_steps_per_second: Option<f64>,
    /// Extra microseconds per step through the adapter (gym: only).
    overhead_us_per_step: Option<f64>,
}

/// Runs `env-bench`.
pub fn run(a: EnvBenchArgs) -> Result<()> {
    if a.steps == 0 {
        anyhow::bail!("--steps must be at least 1");
    }
    let options = a.adapter.options()?;
    let bar = a.progress.spinner();
    let mut rows = Vec::new();
    for name in &a.envs {
        bar.set_message(format!("{name}: {} steps", a.steps));
        let (mut env, python_seconds) = match name.strip_prefix("gym:") {
            Some(id) if !id.is_empty() => {
                let mut gym = GymEnv::open(id, &options)?;
                let inside = gym.adapter().bench_inside(a.steps, a.seed)?;
                (Env::new(Box::new(gym), None)?, Some(inside))
            }
            _ => (control::open(name, None, &options)?, None),
        };
        let seconds = speed::time_steps(&mut env, a.steps, a.seed)
            .with_context(|| format!("timing {name}"))?;
        let per_step = |s: f64| s / a.steps as f64;
        rows.push(Row {
            env: name.clone(),
            steps: a.steps,
            seconds,
            steps_per_second: 1.0 / per_step(seconds),
            python_steps_per_second: python_seconds.map(|s| 1.0 / per_step(s)),
            overhead_us_per_step: python_seconds.map(|s| 1e6 * (per_step(seconds) - per_step(s))),
        });
    }
    bar.finish_and_clear();
    if a.json {
        outln!(
            "{}",
            serde_json::json!({ "seed": a.seed, "environments": rows })
        )?;
        return Ok(());
    }
    outln!(
        "{:<24} {:>10} {:>9} {:>12} {:>14} {:>14}",
        "env",
        "steps",
        "seconds",
        "steps/s",
        "in Python/s",
        "overhead µs"
    )?;
    for r in &rows {
        let opt = |v: Option<f64>, p: usize| v.map_or("-".into(), |v| format!("{v:.p$}"));
        outln!(
            "{:<24} {:>10} {:>9.3} {:>12.0} {:>14} {:>14}",
            r.env,
            r.steps,
            r.seconds,
            r.steps_per_second,
            opt(r.python_steps_per_second, 0),
            opt(r.overhead_us_per_step, 1)
        )?;
    }
    Ok(())
}
