//! Gymnasium environments (the MuJoCo benchmarks among them) as [`Environment`]s, each
//! served by its own [`Adapter`] process.

use super::adapter::{Adapter, AdapterError, AdapterOptions, Reply, Request};
use super::env::{EnvError, Environment, Spec, Transition};

/// The positions-only observation indices of the MuJoCo benchmarks (docs/algorithm.md §9); `None`
/// for other environments, which observe everything unless `--observe` says otherwise.
pub fn positions_only(name: &str) -> Option<std::ops::Range<usize>> {
    match name {
        "Swimmer-v5" => Some(0..3),
        "Hopper-v5" => Some(0..5),
        "Walker2d-v5" => Some(0..8),
        "InvertedPendulum-v5" => Some(0..2),
        _ => None,
    }
}

/// A Gymnasium environment served by an [`Adapter`].
pub struct GymEnv {
    adapter: Adapter,
    spec: Spec,
    gym_name: String,
}

impl GymEnv {
    /// Starts an adapter and makes the environment `name` (a Gymnasium id, `Swimmer-v5`).
    pub fn open(name: &str, options: &AdapterOptions) -> Result<GymEnv, AdapterError> {
        let mut adapter = Adapter::start(options)?;
        let label = format!("gym:{name}");
        let r = adapter.request(&Request::Make { env: name }, options.timeout, &label)?;
        let (Some(obs_dim), Some(act_dim), Some(low), Some(high)) =
            (r.obs_dim, r.act_dim, r.act_low, r.act_high)
        else {
            return Err(adapter.protocol("the make reply lacks a dimension or a bound"));
        };
        if low.len() != act_dim || high.len() != act_dim || obs_dim == 0 || act_dim == 0 {
            return Err(adapter.protocol(format!(
                "the make reply's dimensions disagree (obs_dim {obs_dim}, act_dim {act_dim}, \
                 {} lower and {} upper bounds)",
                low.len(),
                high.len()
            )));
        }
        let spec = Spec {
            name: label,
            obs_dim,
            act_dim,
            act_low: low.iter().map(|v| v.unwrap_or(f64::NEG_INFINITY)).collect(),
            act_high: high.iter().map(|v| v.unwrap_or(f64::INFINITY)).collect(),
            max_steps: r.max_episode_steps,
        };
        Ok(GymEnv {
            adapter,
            spec,
            gym_name: name.into(),
        })
    }

    /// The adapter serving this environment.
    pub fn adapter(&mut self) -> &mut Adapter {
        &mut self.adapter
    }

    fn observation(&mut self, r: Reply, op: &str, obs: &mut [f64]) -> Result<(), AdapterError> {
        match r.obs {
            Some(o) if o.len() == obs.len() => {
                obs.copy_from_slice(&o);
                Ok(())
            }
            Some(o) => Err(self.adapter.protocol(format!(
                "the {op} reply has {} observations, the environment declared {}",
                o.len(),
                obs.len()
            ))),
            None => Err(self
                .adapter
                .protocol(format!("the {op} reply has no `obs`"))),
        }
    }
}

impl Environment for GymEnv {
    fn spec(&self) -> &Spec {
        &self.spec
    }

    fn default_observe(&self) -> Vec<usize> {
        positions_only(&self.gym_name)
            .filter(|r| r.end <= self.spec.obs_dim)
            .unwrap_or(0..self.spec.obs_dim)
            .collect()
    }

    fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError> {
        let timeout = self.adapter.timeout;
        let r = self
            .adapter
            .request(&Request::Reset { seed }, timeout, &self.spec.name)?;
        Ok(self.observation(r, "reset", obs)?)
    }

    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError> {
        let timeout = self.adapter.timeout;
        let r = self
            .adapter
            .request(&Request::Step { action }, timeout, &self.spec.name)?;
        let (Some(reward), Some(terminated), Some(truncated)) =
            (r.reward, r.terminated, r.truncated)
        else {
            return Err(self
                .adapter
                .protocol("the step reply lacks `reward`, `terminated` or `truncated`")
                .into());
        };
        self.observation(r, "step", obs)?;
        Ok(Transition {
            reward,
            terminated,
            truncated,
        })
    }
}
