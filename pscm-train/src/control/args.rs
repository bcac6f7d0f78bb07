//! The command-line flags that choose an environment, shared by every command that opens one
//! (`pscm-train collect`, `control`, `env-bench`; `pscm-firmware-sim control`).

use super::Env;
use super::adapter::AdapterOptions;
use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// How `gym:` environments are served: the Python interpreter and the reply timeout.
#[derive(Args, Clone, Debug)]
pub struct AdapterArgs {
    /// Python interpreter for `gym:` environments, with the packages of
    /// pscm-train/adapter/requirements.txt (default: $PSCM_PYTHON, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Seconds to wait for one reply of the Gymnasium adapter before stopping it.
    #[arg(long, default_value_t = 30.0, allow_negative_numbers = true)]
    pub adapter_timeout: f64,
}

impl AdapterArgs {
    /// The checked adapter options.
    pub fn options(&self) -> Result<AdapterOptions> {
        let t = self.adapter_timeout;
        if !(t.is_finite() && t > 0.0 && t <= 86_400.0) {
            anyhow::bail!("--adapter-timeout must be between 0 and 86400 seconds, found {t}");
        }
        Ok(AdapterOptions {
            python: self.python.clone(),
            timeout: std::time::Duration::from_secs_f64(t),
        })
    }
}

/// The environment of a command.
#[derive(Args, Clone, Debug)]
pub struct EnvArgs {
    /// Environment: `pendulum`, `cartpole`, or `gym:ID` for a Gymnasium environment (e.g.
    /// `gym:Swimmer-v5`, served by the Python adapter).
    #[arg(long)]
    pub env: String,
    /// Indices of the environment's full observation to observe, e.g. `0,2` (default:
    /// positions only — pendulum cos θ, sin θ; cartpole x, θ; the angles or positions of
    /// Swimmer-v5, Hopper-v5, Walker2d-v5 and InvertedPendulum-v5; everything otherwise).
    #[arg(long, value_delimiter = ',')]
    pub observe: Option<Vec<usize>>,
    /// Sensor noise: Gaussian noise of this standard deviation (the observation's units) on
    /// every observed value the filter and the policy see; the dynamics and the rewards are
    /// the environment's own (default 0: none).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub obs_noise: f64,
    /// How `gym:` environments are served.
    #[command(flatten)]
    pub adapter: AdapterArgs,
}

impl EnvArgs {
    /// Opens the environment (starting the adapter for `gym:` ones).
    pub fn open(&self) -> Result<Env> {
        // Before an adapter starts.
        super::env::check_obs_noise(self.obs_noise)?;
        if let Some(observe) = &self.observe {
            let mut seen = std::collections::BTreeSet::new();
            if let Some(i) = observe.iter().find(|&&i| !seen.insert(i)) {
                anyhow::bail!("--observe lists index {i} twice");
            }
        }
        let env = super::open(&self.env, self.observe.as_deref(), &self.adapter.options()?)?
            .with_obs_noise(self.obs_noise)?;
        if self.observe.is_none() {
            if let Some(id) = self.env.strip_prefix("gym:") {
                if super::gym::positions_only(id).is_none() {
                    eprintln!(
                        "note: {} has no positions-only default; observing all {} values (choose with --observe)",
                        self.env,
                        env.spec().obs_dim
                    );
                }
            }
        }
        Ok(env)
    }
}
