//! What `control` trains and how: the [`Method`]s (RPSP, its frozen variant, the
//! finite-memory and GRU baselines), what RPSP's policy reads ([`PolicyInput`]), and every
//! setting of a run ([`ControlConfig`]), checked once before any work.

use super::advantage::Discount;
use super::trpo::TrpoConfig;
use crate::fit::config::Config;
use serde::{Deserialize, Serialize};

/// A training method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Method {
    /// Reactive policy over the PSCM state; PSCM updated each iteration.
    Rpsp,
    /// The same with the PSCM fixed after initialisation.
    RpspFrozen,
    /// Finite memory: the last n observations.
    Fm(usize),
    /// A GRU policy.
    Gru,
}

impl Method {
    /// Every method `control` knows, by name.
    pub const ALL: [&'static str; 6] = ["rpsp", "rpsp-frozen", "fm1", "fm2", "fm5", "gru"];

    /// The method called `name`.
    pub fn parse(name: &str) -> Option<Method> {
        Some(match name {
            "rpsp" => Method::Rpsp,
            "rpsp-frozen" => Method::RpspFrozen,
            "fm1" => Method::Fm(1),
            "fm2" => Method::Fm(2),
            "fm5" => Method::Fm(5),
            "gru" => Method::Gru,
            _ => return None,
        })
    }

    /// Its name.
    pub fn name(self) -> String {
        match self {
            Method::Rpsp => "rpsp".into(),
            Method::RpspFrozen => "rpsp-frozen".into(),
            Method::Fm(n) => format!("fm{n}"),
            Method::Gru => "gru".into(),
        }
    }

    /// True for the methods whose policy reads a PSCM's state (they fit one).
    pub fn uses_pscm(self) -> bool {
        matches!(self, Method::Rpsp | Method::RpspFrozen)
    }
}

/// What the RPSP policy reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PolicyInput {
    /// q_t only.
    State,
    /// q_t and the last 2 observations.
    StateObs,
}

/// Settings of a control run.
#[derive(Clone, Debug)]
pub struct ControlConfig {
    /// TRPO iterations.
    pub iterations: usize,
    /// Environment steps per iteration.
    pub samples: usize,
    /// Seed of everything (exploration, features, policy, actions, starts).
    pub seed: u64,
    /// Exploration trajectories that initialise the PSCM and the input normalisation.
    pub explore_trajectories: usize,
    /// σ of the exploration's Gaussian actions.
    pub explore_std: f64,
    /// Two-stage regression settings of the PSCM (its `refine` refines it after the fit).
    pub pscm: Config,
    /// RPSP's policy input.
    pub policy_input: PolicyInput,
    /// Hidden units of the policy.
    pub hidden: usize,
    /// Hidden units of the GRU policy's cell.
    pub gru_hidden: usize,
    /// TRPO settings.
    pub trpo: TrpoConfig,
    /// γ and λ.
    pub discount: Discount,
    /// Adam step of the PSCM update.
    pub pscm_learning_rate: f64,
    /// Adam steps of the PSCM per iteration.
    pub pscm_steps: usize,
    /// Weight w of the policy-gradient loss in the PSCM update's objective
    /// L_pred + w·L_pg (0: the prediction loss alone).
    pub pscm_policy_weight: f64,
}

impl ControlConfig {
    /// Checks the settings.
    pub fn check(&self) -> Result<(), String> {
        if self.iterations == 0 || self.samples == 0 {
            return Err("--iterations and --samples must be at least 1".into());
        }
        if !(self.explore_std.is_finite() && self.explore_std > 0.0) {
            return Err(format!(
                "--explore-std must be a positive number, found {}",
                self.explore_std
            ));
        }
        if self.explore_trajectories == 0 {
            return Err("--explore must be at least 1".into());
        }
        if self.hidden == 0 || self.gru_hidden == 0 {
            return Err("--hidden and --gru-hidden must be at least 1".into());
        }
        let t = &self.trpo;
        if !(t.max_kl.is_finite() && t.max_kl > 0.0) {
            return Err(format!(
                "--max-kl must be a positive number, found {}",
                t.max_kl
            ));
        }
        let d = self.discount;
        if !((0.0..=1.0).contains(&d.gamma) && (0.0..=1.0).contains(&d.lambda)) {
            return Err(format!(
                "--gamma and --gae-lambda must lie in [0, 1], found {} and {}",
                d.gamma, d.lambda
            ));
        }
        if !(self.pscm_learning_rate.is_finite() && self.pscm_learning_rate >= 0.0) {
            return Err(format!(
                "--pscm-learning-rate must be a number ≥ 0, found {}",
                self.pscm_learning_rate
            ));
        }
        if !(self.pscm_policy_weight.is_finite() && self.pscm_policy_weight >= 0.0) {
            return Err(format!(
                "--pscm-policy-weight must be a number ≥ 0, found {}",
                self.pscm_policy_weight
            ));
        }
        self.pscm.check().map_err(|e| e.to_string())
    }
}
