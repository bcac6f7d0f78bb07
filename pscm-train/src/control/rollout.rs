//! Sampling a batch: episodes of a stochastic policy through an [`Env`] until the batch holds
//! exactly `samples` steps (the last episode is cut there), recording what the policy
//! gradient, the value baseline and the PSCM update need.

use super::env::{Env, EnvError};
use super::explore::episode_seed;
use super::observe::Observer;
use crate::data::Trajectory;
use rand::Rng;
use rand_distr::StandardNormal;
use std::ops::Range;

/// A policy while it acts: per episode, then per step from the observer's input.
pub trait Actor {
    /// A new episode starts (a recurrent policy clears its memory).
    fn begin(&mut self);
    /// The mean action for input x_t (a recurrent policy advances its memory with x_t).
    fn act_mean(&mut self, x: &[f64], mean: &mut [f64]);
    /// The log-std ℓ.
    fn log_std(&self) -> &[f64];
}

/// One batch of experience.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// Policy inputs x_t, `N×input_dim`.
    pub inputs: Vec<f64>,
    /// Length of one input row.
    pub input_dim: usize,
    /// Value states s_t, `N×value_dim`.
    pub values: Vec<f64>,
    /// Length of one value state.
    pub value_dim: usize,
    /// t/T of each sample (T the episode length, or the batch size without one).
    pub tau: Vec<f64>,
    /// Sampled actions (before clipping; the log-probabilities are theirs), `N×d_a`.
    pub actions: Vec<f64>,
    /// Rewards.
    pub rewards: Vec<f64>,
    /// Sample ranges of the episodes, in order.
    pub episodes: Vec<Range<usize>>,
    /// Undiscounted returns of the episodes that ended (terminated or reached the episode
    /// length) inside the batch; the cut last one is not among them.
    pub finished_returns: Vec<f64>,
    /// The episodes as trajectories (applied actions, observations), for the PSCM update.
    pub trajectories: Vec<Trajectory>,
}

/// Why a batch could not be sampled.
#[derive(Debug, thiserror::Error)]
pub enum RolloutError {
    /// The environment failed.
    #[error(transparent)]
    Env(#[from] EnvError),
    /// The filter failed (a singular solve, a non-finite state).
    #[error("the PSCM filter failed")]
    Filter(#[from] pscm_core::Error),
}

/// Samples `samples` steps: a_t = μ(x_t) + e^ℓ ⊙ z_t, z_t ~ N(0, I) from `rng`; episode
/// starts are drawn with [`episode_seed`]`(seed, first_episode + i)`.
pub fn sample(
    env: &mut Env,
    observer: &mut dyn Observer,
    actor: &mut dyn Actor,
    samples: usize,
    rng: &mut impl Rng,
    seed: u64,
    first_episode: u64,
) -> Result<Batch, RolloutError> {
    let spec = env.spec().clone();
    let (d_o, d_a) = (spec.obs_dim, spec.act_dim);
    let horizon = spec.max_steps.unwrap_or(samples).max(1) as f64;
    let mut b = Batch {
        input_dim: observer.input_dim(),
        value_dim: observer.value_dim(),
        ..Batch::default()
    };
    let (mut x, mut s) = (vec![0.0; b.input_dim], vec![0.0; b.value_dim]);
    let (mut obs, mut mean, mut action) = (vec![0.0; d_o], vec![0.0; d_a], vec![0.0; d_a]);
    let mut episode = first_episode;
    while b.rewards.len() < samples {
        env.reset(episode_seed(seed, episode), &mut obs)?;
        episode += 1;
        observer.begin(&obs)?;
        actor.begin();
        let start = b.rewards.len();
        let mut traj = Trajectory {
            id: episode - 1,
            obs: Vec::new(),
            act: Vec::new(),
            first_line: 0,
        };
        let mut ret = 0.0;
        let mut t = 0usize;
        loop {
            observer.input(&mut x);
            observer.value_state(&mut s);
            actor.act_mean(&x, &mut mean);
            for j in 0..d_a {
                action[j] =
                    mean[j] + actor.log_std()[j].exp() * rng.sample::<f64, _>(StandardNormal);
            }
            let tr = env.step(&action, &mut obs)?;
            observer.update(env.applied_action(), &obs)?;
            b.inputs.extend_from_slice(&x);
            b.values.extend_from_slice(&s);
            b.tau.push(t as f64 / horizon);
            b.actions.extend_from_slice(&action);
            b.rewards.push(tr.reward);
            traj.act.extend_from_slice(env.applied_action());
            traj.obs.extend_from_slice(&obs);
            ret += tr.reward;
            t += 1;
            if tr.done() {
                b.finished_returns.push(ret);
                break;
            }
            if b.rewards.len() == samples {
                break;
            }
        }
        b.episodes.push(start..b.rewards.len());
        b.trajectories.push(traj);
    }
    Ok(b)
}
