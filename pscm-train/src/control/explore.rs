//! Exploration (docs/algorithm.md §9): i.i.d. random actions, clipped to the bounds, and the
//! collection of the trajectories a PSCM is first fitted on, as a [`Dataset`] in the CSV
//! format every forecasting command reads (row t = the applied action a_t and the
//! observation o_t after it).

use super::env::{Env, EnvError};
use crate::data::{Dataset, Trajectory};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// How exploratory actions are drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Exploration {
    /// a = m + σ·z, z ~ N(0, I), m the middle of the bounds (0 where a bound is infinite);
    /// σ = 1 is the RPSP policy's initial spread (log-std 0).
    Gaussian,
    /// a ~ U(low, high) (bounds must be finite).
    Uniform,
}

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectConfig {
    /// Episodes, one trajectory each.
    pub trajectories: usize,
    /// Steps per trajectory at most (an episode that ends sooner gives a shorter one).
    pub steps: usize,
    /// The action distribution.
    pub policy: Exploration,
    /// σ of [`Exploration::Gaussian`], in action units.
    pub action_std: f64,
    /// Seed of the start states and the actions.
    pub seed: u64,
}

/// Collected trajectories and what the episodes did.
#[derive(Clone, Debug)]
pub struct Collected {
    /// The trajectories, ids 0..N−1.
    pub dataset: Dataset,
    /// Sum of rewards of each trajectory.
    pub returns: Vec<f64>,
    /// Trajectories that ended in a terminal state before `steps`.
    pub terminated: usize,
    /// Trajectories cut by the environment's episode length before `steps`.
    pub truncated: usize,
}

/// The start-state seed of episode `i`: SplitMix64 of (seed, i), so that episodes differ and
/// episode i is the same whatever the number collected.
pub fn episode_seed(seed: u64, i: u64) -> u64 {
    let mut z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(i.wrapping_add(1).wrapping_mul(0xBF58_476D_1CE4_E5B9));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    // Below 2^63: every seed a Python or NumPy reset takes.
    (z ^ (z >> 31)) >> 1
}

/// Why a collection could not run.
#[derive(Debug, thiserror::Error)]
pub enum CollectError {
    /// Settings out of range.
    #[error("{0}")]
    Config(String),
    /// The environment failed (episode `episode`, step `step`).
    #[error("episode {episode}, step {step}")]
    Env {
        /// Episode index.
        episode: usize,
        /// Step within it.
        step: usize,
        /// The cause.
        source: EnvError,
    },
}

impl CollectConfig {
    /// Checks the settings against `env`.
    pub fn check(&self, env: &Env) -> Result<(), CollectError> {
        let bad = |m: String| Err(CollectError::Config(m));
        if self.trajectories == 0 || self.steps == 0 {
            return bad("--trajectories and --steps must be at least 1".into());
        }
        if !(self.action_std.is_finite() && self.action_std > 0.0) {
            return bad(format!(
                "--action-std must be a positive number, found {}",
                self.action_std
            ));
        }
        let spec = env.spec();
        if self.policy == Exploration::Uniform {
            let unbounded = (0..spec.act_dim)
                .find(|&i| !(spec.act_low[i].is_finite() && spec.act_high[i].is_finite()));
            if let Some(i) = unbounded {
                return bad(format!(
                    "{}: action {i} is unbounded ({} to {}); --policy uniform needs finite bounds, use --policy gaussian",
                    spec.name, spec.act_low[i], spec.act_high[i]
                ));
            }
        }
        Ok(())
    }
}

/// Runs `cfg.trajectories` episodes of random actions through `env`; `progress` is called
/// after each episode with the episodes and the steps done so far.
pub fn collect(
    env: &mut Env,
    cfg: &CollectConfig,
    mut progress: impl FnMut(u64, u64),
) -> Result<Collected, CollectError> {
    cfg.check(env)?;
    let spec = env.spec().clone();
    let (d_o, d_a) = (spec.obs_dim, spec.act_dim);
    let middle: Vec<f64> = (0..d_a)
        .map(|i| {
            let (lo, hi) = (spec.act_low[i], spec.act_high[i]);
            if lo.is_finite() && hi.is_finite() {
                0.5 * (lo + hi)
            } else {
                0.0
            }
        })
        .collect();
    // Reserve for what episodes can hold, not for what was asked (which may be huge).
    let reserve_steps = cfg
        .steps
        .min(spec.max_steps.unwrap_or(cfg.steps))
        .min(100_000);
    let mut trajectories = Vec::with_capacity(cfg.trajectories.min(100_000));
    let mut returns = Vec::with_capacity(cfg.trajectories.min(100_000));
    let (mut terminated, mut truncated) = (0, 0);
    let mut done_steps = 0u64;
    let mut first_line = 2;
    let mut obs = vec![0.0; d_o];
    let mut action = vec![0.0; d_a];
    for episode in 0..cfg.trajectories {
        let fail = |step, source| CollectError::Env {
            episode,
            step,
            source,
        };
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
        rng.set_stream(episode as u64);
        env.reset(episode_seed(cfg.seed, episode as u64), &mut obs)
            .map_err(|e| fail(0, e))?;
        let mut t = Trajectory {
            id: episode as u64,
            obs: Vec::with_capacity(reserve_steps * d_o),
            act: Vec::with_capacity(reserve_steps * d_a),
            first_line,
        };
        let mut ret = 0.0;
        for step in 0..cfg.steps {
            for (i, a) in action.iter_mut().enumerate() {
                *a = match cfg.policy {
                    Exploration::Gaussian => {
                        middle[i] + cfg.action_std * rng.sample::<f64, _>(StandardNormal)
                    }
                    Exploration::Uniform => rng.random_range(spec.act_low[i]..=spec.act_high[i]),
                };
            }
            let tr = env.step(&action, &mut obs).map_err(|e| fail(step, e))?;
            t.act.extend_from_slice(env.applied_action());
            t.obs.extend_from_slice(&obs);
            ret += tr.reward;
            done_steps += 1;
            if tr.done() {
                if step + 1 < cfg.steps {
                    if tr.terminated {
                        terminated += 1;
                    } else {
                        truncated += 1;
                    }
                }
                break;
            }
        }
        first_line += t.len(d_o) as u64;
        trajectories.push(t);
        returns.push(ret);
        progress(episode as u64 + 1, done_steps);
    }
    Ok(Collected {
        dataset: Dataset {
            source: spec.name.clone(),
            d_o,
            d_a,
            trajectories,
            shards: Vec::new(),
        },
        returns,
        terminated,
        truncated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::{adapter::AdapterOptions, open};

    fn config(policy: Exploration, trajectories: usize, steps: usize) -> CollectConfig {
        CollectConfig {
            trajectories,
            steps,
            policy,
            action_std: 1.0,
            seed: 3,
        }
    }

    fn pendulum() -> Env {
        open("pendulum", None, &AdapterOptions::default()).unwrap()
    }

    #[test]
    fn the_same_seed_gives_the_same_bits_and_episodes_do_not_depend_on_their_number() {
        let a = collect(
            &mut pendulum(),
            &config(Exploration::Gaussian, 4, 50),
            |_, _| {},
        )
        .unwrap();
        let b = collect(
            &mut pendulum(),
            &config(Exploration::Gaussian, 4, 50),
            |_, _| {},
        )
        .unwrap();
        assert_eq!(a.dataset.to_csv(), b.dataset.to_csv());
        let two = collect(
            &mut pendulum(),
            &config(Exploration::Gaussian, 2, 50),
            |_, _| {},
        )
        .unwrap();
        assert_eq!(two.dataset.trajectories[..], a.dataset.trajectories[..2]);
        assert_ne!(a.dataset.trajectories[0].obs, a.dataset.trajectories[1].obs);
        let other = CollectConfig {
            seed: 4,
            ..config(Exploration::Gaussian, 4, 50)
        };
        let c = collect(&mut pendulum(), &other, |_, _| {}).unwrap();
        assert_ne!(c.dataset.to_csv(), a.dataset.to_csv());
    }

    #[test]
    fn recorded_actions_are_the_applied_ones_and_the_csv_reads_back() {
        let cfg = CollectConfig {
            action_std: 5.0,
            ..config(Exploration::Gaussian, 3, 40)
        };
        let c = collect(&mut pendulum(), &cfg, |_, _| {}).unwrap();
        let acts: Vec<f64> = c
            .dataset
            .trajectories
            .iter()
            .flat_map(|t| t.act.clone())
            .collect();
        assert!(acts.iter().all(|a| a.abs() <= 2.0));
        assert!(
            acts.iter().filter(|a| a.abs() == 2.0).count() > 10,
            "σ = 5 clips often"
        );
        let csv = c.dataset.to_csv();
        let back = Dataset::parse(std::path::Path::new("p.csv"), csv.as_bytes()).unwrap();
        assert_eq!(back.trajectories, c.dataset.trajectories);
    }

    #[test]
    fn uniform_actions_cover_the_bounds_and_episodes_end_where_the_environment_ends_them() {
        let mut cp = open("cartpole", None, &AdapterOptions::default()).unwrap();
        let c = collect(&mut cp, &config(Exploration::Uniform, 20, 1000), |_, _| {}).unwrap();
        let lens: Vec<usize> = c.dataset.trajectories.iter().map(|t| t.len(2)).collect();
        // Random pushes topple the pole long before 500 steps.
        assert!(lens.iter().all(|&n| n < 500), "{lens:?}");
        assert_eq!(c.terminated, 20);
        for (t, r) in c.dataset.trajectories.iter().zip(&c.returns) {
            assert_eq!(*r, t.len(2) as f64);
        }
        let mut p = pendulum();
        let c = collect(&mut p, &config(Exploration::Uniform, 2, 300), |_, _| {}).unwrap();
        assert_eq!(c.truncated, 2);
        assert!(c.dataset.trajectories.iter().all(|t| t.len(2) == 200));
        let acts = &c.dataset.trajectories[0].act;
        assert!(acts.iter().any(|&a| a > 1.8) && acts.iter().any(|&a| a < -1.8));
    }

    #[test]
    fn bad_settings_are_refused_in_words() {
        let cfg = CollectConfig {
            action_std: f64::NAN,
            ..config(Exploration::Gaussian, 1, 1)
        };
        let e = collect(&mut pendulum(), &cfg, |_, _| {}).unwrap_err();
        assert!(
            e.to_string()
                .contains("--action-std must be a positive number"),
            "{e}"
        );
        let e = collect(
            &mut pendulum(),
            &config(Exploration::Gaussian, 0, 5),
            |_, _| {},
        )
        .unwrap_err();
        assert!(e.to_string().contains("at least 1"), "{e}");
    }

    #[test]
    fn episode_seeds_differ_and_fit_in_63_bits() {
        let seeds: std::collections::BTreeSet<u64> = (0..1000)
            .flat_map(|s| (0..50).map(move |i| episode_seed(s, i)))
            .collect();
        assert_eq!(seeds.len(), 50_000);
        assert!(seeds.iter().all(|&s| s < 1 << 63));
    }
}
