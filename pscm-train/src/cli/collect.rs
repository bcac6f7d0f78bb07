//! `pscm-train collect`: run exploration episodes in an environment and write them as
//! trajectory CSV, the input of every forecasting command.

use super::{EnvArgs, ProgressArgs};
use anyhow::{Context, Result};
use clap::Args;
use pscm_train::control::explore::{self, CollectConfig, Exploration};
use pscm_train::output::{check_out_file, write_atomic};
use std::path::PathBuf;

/// Run exploration episodes in an environment and write them as trajectory CSV.
#[derive(Args)]
pub struct CollectArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Episodes to run, one trajectory each.
    #[arg(long, default_value_t = 50)]
    trajectories: usize,
    /// Steps per trajectory at most (default: the environment's episode length); an episode
    /// that terminates sooner gives a shorter trajectory.
    #[arg(long)]
    steps: Option<usize>,
    /// Action distribution: Gaussian around the middle of the bounds, or uniform over them
    /// (both clipped to the bounds).
    #[arg(long, value_enum, default_value_t = Exploration::Gaussian)]
    policy: Exploration,
    /// Standard deviation of the Gaussian actions, in action units (1 = the RPSP policy's
    /// initial spread).
    #[arg(long, default_value_t = 1.0, allow_negative_numbers = true)]
    action_std: f64,
    /// Seed of the start states and the actions.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output CSV (header `traj,obs_0..,act_0..`; row t = action a_t, then the observation
    /// after it).
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    progress: ProgressArgs,
}

/// Runs `collect`.
pub fn run(a: CollectArgs) -> Result<()> {
    check_out_file(&a.out)?;
    let mut env = a.env.open()?;
    let steps = match (a.steps, env.spec().max_steps) {
        (Some(s), _) => s,
        (None, Some(m)) => m,
        (None, None) => anyhow::bail!(
            "{} has no episode length of its own: give --steps",
            env.spec().name
        ),
    };
    let cfg = CollectConfig {
        trajectories: a.trajectories,
        steps,
        policy: a.policy,
        action_std: a.action_std,
        seed: a.seed,
    };
    let bar = a.progress.bar(a.trajectories as u64);
    bar.set_message(format!("episodes of {}", env.spec().name));
    let collected = explore::collect(&mut env, &cfg, |episodes, steps| {
        bar.set_position(episodes);
        bar.set_message(format!("{steps} steps"));
    })
    .with_context(|| format!("collecting from {}", env.spec().name))?;
    bar.finish_and_clear();
    let ds = &collected.dataset;
    write_atomic(&a.out, ds.to_csv().as_bytes())?;
    let lens: Vec<usize> = ds.trajectories.iter().map(|t| t.len(ds.d_o)).collect();
    let rows: usize = lens.iter().sum();
    let n = collected.returns.len() as f64;
    let mean_return = collected.returns.iter().sum::<f64>() / n;
    eprintln!(
        "wrote {} trajectories ({rows} rows, {} to {} steps) of {} observing {:?} to {}",
        ds.trajectories.len(),
        lens.iter().min().unwrap_or(&0),
        lens.iter().max().unwrap_or(&0),
        env.spec().name,
        env.observed(),
        a.out.display()
    );
    eprintln!(
        "episodes: {} ended by a terminal state and {} by the episode length before {steps} steps; mean return {mean_return:.4}",
        collected.terminated, collected.truncated
    );
    Ok(())
}
