//! A trained agent as files, and as the device runs it.
//!
//! `control --out DIR` writes each agent as a model directory: the PSCM as `train` writes it
//! (`model.json`, `config.json`; RPSP methods only) and `policy.json` ([`AgentFile`]: the
//! method, the environment, what the policy reads, its action bounds and the trained policy).
//! [`DevicePolicy`] is the policy laid out as the core evaluates it (`pscm_core::policy`:
//! matrices `input × output`, the input scaling as an inverse), which `export` writes into the
//! blob and the f64 reference acts with through the same core code.

use super::policy::{LEAK, MlpPolicy, shown};
use super::rpsp::TrainedPolicy;
use super::settings::PolicyInput;
use crate::fit::model::{Model, ModelError};
use pscm_core::policy::{InputLayout, PolicyRef};
use pscm_core::{ModelRef, Tensor};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Name of the policy file in an agent directory.
pub const POLICY_FILE: &str = "policy.json";

/// `policy.json`: everything about an agent but its PSCM.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct AgentFile {
    /// Training method (`rpsp`, `fm2`, …).
    pub method: String,
    /// Environment it was trained in (`--env`).
    pub env: String,
    /// Indices of the environment's observation it sees (`--observe`).
    pub observe: Vec<usize>,
    /// The sensor noise's σ it was trained under (`--obs-noise`; 0, and absent in files
    /// written before the flag: none).
    #[serde(default)]
    pub obs_noise: f64,
    /// What an RPSP policy reads besides the state.
    pub policy_input: PolicyInput,
    /// Seed of the run.
    pub seed: u64,
    /// Lower action bounds (`null` where unbounded).
    pub act_low: Vec<Option<f64>>,
    /// Upper action bounds (`null` where unbounded).
    pub act_high: Vec<Option<f64>>,
    /// The trained policy.
    pub policy: TrainedPolicy,
}

/// The largest finite action bound a policy file may give (`null` is an unbounded side).
pub const MAX_ACTION_BOUND: f64 = 1e6;

impl AgentFile {
    /// The action dimension the policy writes.
    pub fn act_dim(&self) -> usize {
        match &self.policy {
            TrainedPolicy::Mlp(p) => p.n_out,
            TrainedPolicy::Gru(p) => p.head.n_out,
        }
    }

    /// Checks every vector against the shape the file declares and every bound against its
    /// range: the policy's (see `MlpPolicy::check_shape`), and `act_low`/`act_high` of one
    /// entry per action, `null` or finite within ±[`MAX_ACTION_BOUND`], low below high.
    pub fn check(&self) -> Result<(), String> {
        let max = pscm_core::blob::MAX_ENVIRONMENT_NAME;
        if self.env.is_empty() || self.env.len() > max {
            return Err(format!(
                "env is {} bytes long, expected 1 to {max} (the name `--env` takes, which the blob records)",
                self.env.len()
            ));
        }
        if let Some(i) = self.observe.iter().find(|&&i| i > u16::MAX as usize) {
            return Err(format!(
                "observe holds index {i}, expected indices below 65536"
            ));
        }
        match &self.policy {
            TrainedPolicy::Mlp(p) => p.check_shape("policy.Mlp")?,
            TrainedPolicy::Gru(p) => p.check_shape("policy.Gru")?,
        }
        let d_a = self.act_dim();
        for (name, bounds) in [("act_low", &self.act_low), ("act_high", &self.act_high)] {
            if bounds.len() != d_a {
                return Err(format!(
                    "{name} has {} entries, expected {d_a} (one per action the policy writes)",
                    bounds.len()
                ));
            }
            for (i, b) in bounds.iter().enumerate() {
                if let Some(b) = b {
                    if !(b.is_finite() && b.abs() <= MAX_ACTION_BOUND) {
                        return Err(format!(
                            "{name}[{i}] is {}, outside the range [-{MAX_ACTION_BOUND:e}, {MAX_ACTION_BOUND:e}] a bound may take (null for an unbounded side)",
                            shown(*b)
                        ));
                    }
                }
            }
        }
        for i in 0..d_a {
            if let (Some(lo), Some(hi)) = (self.act_low[i], self.act_high[i]) {
                if lo >= hi {
                    return Err(format!(
                        "act_low[{i}] = {lo} is not below act_high[{i}] = {hi}"
                    ));
                }
            }
        }
        Ok(())
    }
}

/// Why an agent directory cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum AgentError {
    /// The policy file cannot be read.
    #[error("{path}: cannot read")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The policy file is not an agent's.
    #[error(
        "{path}: not an agent's policy file ({message}); `pscm-train control --out DIR` writes them"
    )]
    Format {
        /// The file.
        path: String,
        /// What serde said.
        message: String,
    },
    /// A field of the policy file has the wrong length or an out-of-range value.
    #[error("{path}: {message}")]
    Field {
        /// The file.
        path: String,
        /// Which field, what was expected and what was found.
        message: String,
    },
    /// The PSCM does not load.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The agent is not one the device runs.
    #[error("{dir}: {reason}")]
    NotForTheDevice {
        /// The agent directory.
        dir: String,
        /// Why.
        reason: String,
    },
}

/// The environment an agent was trained on, as its blob names it (format 3): what
/// `control --out` recorded in `policy.json`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AgentEnvironment<'a> {
    /// The name `--env` takes (`pendulum`, `gym:Swimmer-v5`).
    pub name: &'a str,
    /// The observed indices of its full observation (`--observe`).
    pub observe: &'a [usize],
}

/// A loaded agent directory.
#[derive(Clone, Debug)]
pub struct Agent {
    /// The directory.
    pub dir: PathBuf,
    /// `policy.json`.
    pub file: AgentFile,
    /// The PSCM (`model.json`), for RPSP agents.
    pub model: Option<Model>,
}

impl Agent {
    /// True when `dir` holds a `policy.json` (an agent rather than a forecasting model).
    pub fn is_agent_dir(dir: &Path) -> bool {
        dir.join(POLICY_FILE).is_file()
    }

    /// Reads `dir/policy.json` and, when present, `dir/model.json`.
    pub fn load(dir: &Path) -> Result<Agent, AgentError> {
        let path = dir.join(POLICY_FILE);
        let p = path.display().to_string();
        let text = std::fs::read_to_string(&path).map_err(|source| AgentError::Io {
            path: p.clone(),
            source,
        })?;
        let file: AgentFile = serde_json::from_str(&text).map_err(|e| AgentError::Format {
            path: p.clone(),
            message: e.to_string(),
        })?;
        file.check()
            .map_err(|message| AgentError::Field { path: p, message })?;
        let model_path = dir.join("model.json");
        let model = if model_path.is_file() {
            Some(Model::load(&model_path)?)
        } else {
            None
        };
        Ok(Agent {
            dir: dir.to_path_buf(),
            file,
            model,
        })
    }

    /// Where the agent was trained, as its blob names it.
    pub fn environment(&self) -> AgentEnvironment<'_> {
        AgentEnvironment {
            name: &self.file.env,
            observe: &self.file.observe,
        }
    }

    fn refuse(&self, reason: String) -> AgentError {
        AgentError::NotForTheDevice {
            dir: self.dir.display().to_string(),
            reason,
        }
    }

    /// The PSCM and the policy as the device runs them: only RPSP agents (a PSCM and a
    /// feed-forward policy over its state) go on the device.
    pub fn for_device(&self) -> Result<(&Model, DevicePolicy), AgentError> {
        let method = &self.file.method;
        let Some(model) = &self.model else {
            return Err(self.refuse(format!(
                "the `{method}` agent has no PSCM (no model.json); the device runs RPSP agents, a PSCM with a policy over its state (`control --methods rpsp` or `rpsp-frozen`)"
            )));
        };
        let TrainedPolicy::Mlp(mlp) = &self.file.policy else {
            return Err(self.refuse(format!(
                "the `{method}` agent's policy is recurrent; the device runs the feed-forward RPSP policy"
            )));
        };
        let input = match self.file.policy_input {
            PolicyInput::State => InputLayout::State,
            PolicyInput::StateObs => InputLayout::StateAndLastTwoObservations,
        };
        let d = model.dims;
        let n_in = d.p + input.recent_observations() * d.d_o;
        let d_a = d.d_a;
        if self.file.observe.len() != d.d_o {
            return Err(self.refuse(format!(
                "policy.json observes {} indices ({:?}), the PSCM takes d_o = {}",
                self.file.observe.len(),
                self.file.observe,
                d.d_o
            )));
        }
        let bounds_ok = self.file.act_low.len() == d_a && self.file.act_high.len() == d_a;
        if mlp.n_in != n_in || mlp.n_out != d_a || !bounds_ok {
            return Err(self.refuse(format!(
                "the policy reads {} inputs and writes {} actions ({} and {} bounds), the PSCM (p = {}, d_o = {}, d_a = {d_a}) with `{:?}` input needs {n_in} and {d_a}",
                mlp.n_in,
                mlp.n_out,
                self.file.act_low.len(),
                self.file.act_high.len(),
                d.p,
                d.d_o,
                self.file.policy_input
            )));
        }
        Ok((
            model,
            DevicePolicy::from_mlp(mlp, input, &self.file.act_low, &self.file.act_high),
        ))
    }
}

/// A bound as the device stores it: an unbounded side becomes ±`f32::MAX` (finite, so the
/// blob's floats stay checkable, and no f32 action reaches it).
fn device_bound(b: Option<f64>, sign: f64) -> f64 {
    match b {
        Some(x) if x.is_finite() => x,
        _ => sign * f32::MAX as f64,
    }
}

/// The policy in the core's layout (`pscm_core::policy`), f64.
#[derive(Clone, Debug, PartialEq)]
pub struct DevicePolicy {
    /// What x_t holds.
    pub input: InputLayout,
    /// Leaky-ReLU slope.
    pub leak: f64,
    /// Hidden units.
    pub hidden: usize,
    /// m (`n_in`).
    pub in_offset: Vec<f64>,
    /// s⁻¹ (`n_in`).
    pub in_inv_scale: Vec<f64>,
    /// W₁ as `n_in × hidden` (the host's transpose).
    pub w1: Vec<f64>,
    /// b₁.
    pub b1: Vec<f64>,
    /// W₂ as `hidden × d_a`.
    pub w2: Vec<f64>,
    /// b₂.
    pub b2: Vec<f64>,
    /// ℓ.
    pub log_std: Vec<f64>,
    /// a_lo.
    pub act_low: Vec<f64>,
    /// a_hi.
    pub act_high: Vec<f64>,
}

impl DevicePolicy {
    /// The host policy's parameters transposed into the core's layout (θ holds W₁ as
    /// `hidden × n_in` and W₂ as `d_a × hidden`, see [`MlpPolicy`]).
    pub fn from_mlp(
        mlp: &MlpPolicy,
        input: InputLayout,
        low: &[Option<f64>],
        high: &[Option<f64>],
    ) -> DevicePolicy {
        let (n_in, h, d_a) = (mlp.n_in, mlp.hidden, mlp.n_out);
        let t = &mlp.theta;
        let (b1, w2, b2) = (h * n_in, h * n_in + h, h * n_in + h + d_a * h);
        let transpose = |w: &[f64], rows: usize, cols: usize| -> Vec<f64> {
            (0..cols * rows)
                .map(|i| w[(i % rows) * cols + i / rows])
                .collect()
        };
        DevicePolicy {
            input,
            leak: LEAK,
            hidden: h,
            in_offset: mlp.in_mean.clone(),
            in_inv_scale: mlp.in_scale.iter().map(|s| 1.0 / s).collect(),
            w1: transpose(&t[..h * n_in], h, n_in),
            b1: t[b1..b1 + h].to_vec(),
            w2: transpose(&t[w2..w2 + d_a * h], d_a, h),
            b2: t[b2..b2 + d_a].to_vec(),
            log_std: mlp.log_std().to_vec(),
            act_low: low.iter().map(|&b| device_bound(b, -1.0)).collect(),
            act_high: high.iter().map(|&b| device_bound(b, 1.0)).collect(),
        }
    }

    /// The core's view over this memory.
    pub fn as_core(&self) -> PolicyRef<'_> {
        let h = self.hidden;
        PolicyRef {
            input: self.input,
            leak: self.leak,
            in_offset: Tensor::vector(&self.in_offset),
            in_inv_scale: Tensor::vector(&self.in_inv_scale),
            w1: Tensor::f64(&self.w1, self.in_offset.len(), h),
            b1: Tensor::vector(&self.b1),
            w2: Tensor::f64(&self.w2, h, self.b2.len()),
            b2: Tensor::vector(&self.b2),
            log_std: Tensor::vector(&self.log_std),
            act_low: Tensor::vector(&self.act_low),
            act_high: Tensor::vector(&self.act_high),
        }
    }
}

/// The f64 reference agent as the core runs it: `model`'s PSCM with `policy` attached.
pub fn agent_core<'a>(
    model: &'a Model,
    policy: &'a DevicePolicy,
) -> Result<ModelRef<'a>, pscm_core::Error> {
    let mut parts = *model.as_core()?.parts();
    parts.policy = Some(policy.as_core());
    ModelRef::new(parts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::StandardNormal;

    /// A small PSCM (synthetic system, p = 4, d_o = d_a = 1) to hang policies on.
    fn small_model() -> Model {
        let ds = crate::data::synth::generate(&crate::data::synth::SynthConfig {
            trajectories: 3,
            steps: 40,
            seed: 1,
            ..Default::default()
        });
        let cfg = crate::fit::config::Config {
            num_freqs: 16,
            p: 4,
            past: 4,
            horizon: 3,
            ..crate::fit::config::Config::default()
        };
        let refs: Vec<_> = ds.trajectories.iter().collect();
        crate::fit::two_stage::fit(&refs, 1, 1, &cfg, &|_| {}).unwrap()
    }

    fn random_mlp(n_in: usize, hidden: usize, d_a: usize, rng: &mut ChaCha8Rng) -> MlpPolicy {
        let mut mlp = MlpPolicy::new(
            n_in,
            hidden,
            d_a,
            (0..n_in).map(|i| 0.1 * i as f64).collect(),
            (0..n_in).map(|i| 0.5 + i as f64).collect(),
            || 0.0,
        );
        for th in &mut mlp.theta {
            *th = rng.sample::<f64, _>(StandardNormal);
        }
        mlp
    }

    /// The core's `act` on the transposed policy is the host policy's mean, clipped, for
    /// both input layouts.
    #[test]
    fn the_core_acts_as_the_host_policy_does() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let model = small_model();
        for input in [InputLayout::State, InputLayout::StateAndLastTwoObservations] {
            let n_in = 4 + input.recent_observations();
            let mlp = random_mlp(n_in, 5, 1, &mut rng);
            let dev = DevicePolicy::from_mlp(&mlp, input, &[Some(-1.0)], &[Some(1.0)]);
            let core = agent_core(&model, &dev).unwrap();
            let mut state = pscm_core::HostState::initial(&core).unwrap();
            let (mut clipped, mut inside) = (0, 0);
            for _ in 0..100 {
                let x: Vec<f64> = (0..n_in)
                    .map(|_| 3.0 * rng.sample::<f64, _>(StandardNormal))
                    .collect();
                state.set(&x[..4]).unwrap();
                let (mut want, mut got) = ([0.0], [0.0]);
                mlp.mean(&x, &mut want);
                if want[0].abs() > 1.0 {
                    clipped += 1;
                } else {
                    inside += 1;
                }
                pscm_core::act(&core, &state, &x[4..], &mut got).unwrap();
                assert!(
                    (got[0] - want[0].clamp(-1.0, 1.0)).abs() < 1e-12,
                    "{got:?} {want:?}"
                );
            }
            assert!(
                clipped > 0 && inside > 0,
                "{clipped} clipped, {inside} inside"
            );
        }
    }

    #[test]
    fn unbounded_actions_are_stored_as_the_largest_f32() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mlp = random_mlp(4, 3, 2, &mut rng);
        let dev = DevicePolicy::from_mlp(
            &mlp,
            InputLayout::State,
            &[None, Some(-2.0)],
            &[Some(f64::INFINITY), Some(2.0)],
        );
        assert_eq!(dev.act_low, vec![-(f32::MAX as f64), -2.0]);
        assert_eq!(dev.act_high, vec![f32::MAX as f64, 2.0]);
        // W₁[i = 1, j = 2] of the core is θ[j·n_in + i] of the host.
        assert_eq!(dev.w1[3 + 2], mlp.theta[2 * 4 + 1], "W₁ is transposed");
    }
}
