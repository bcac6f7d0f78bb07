//! How fast an environment steps: uniform random actions through the checked [`Env`] view,
//! episodes restarted as they end, timed with the wall clock (a benchmark, not a test).

use super::env::{Env, EnvError};
use super::explore::episode_seed;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Seconds `steps` steps of uniform random actions take through `env` (Gaussian with σ = 1
/// on unbounded actions), resets included.
pub fn time_steps(env: &mut Env, steps: u64, seed: u64) -> Result<f64, EnvError> {
    let spec = env.spec().clone();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut obs = vec![0.0; spec.obs_dim];
    let mut action = vec![0.0; spec.act_dim];
    let mut episode = 0;
    let start = Instant::now();
    env.reset(episode_seed(seed, episode), &mut obs)?;
    for _ in 0..steps {
        for (i, a) in action.iter_mut().enumerate() {
            let (lo, hi) = (spec.act_low[i], spec.act_high[i]);
            *a = if lo.is_finite() && hi.is_finite() {
                rng.random_range(lo..=hi)
            } else {
                rng.random_range(-3.0..=3.0)
            };
        }
        if env.step(&action, &mut obs)?.done() {
            episode += 1;
            env.reset(episode_seed(seed, episode), &mut obs)?;
        }
    }
    Ok(start.elapsed().as_secs_f64())
}
