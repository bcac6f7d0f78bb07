//! RPSP and its baselines under one training loop (ALGORITHM.md §9).
//!
//! Each iteration samples a batch with the current policy, fits the value baseline, takes
//! one TRPO step on the policy and — RPSP only — Adam steps on the PSCM's W_ex, W_oo and q_0
//! on the k-step prediction loss of the new batch by back-propagation through time (the
//! refinement's gradient, `refine::loss_and_grad`), optionally plus a weight on the
//! policy-gradient loss through the filter ([`pscm_objective`]). The next batch is filtered
//! by the updated PSCM. The policy gradient uses the very states the policy acted on
//! (recorded while sampling), not states re-filtered after the update.
//!
//! Methods: `rpsp` (PSCM state, PSCM updated), `rpsp-frozen` (PSCM fixed after its
//! initialisation), `fm1`, `fm2`, `fm5` (the last 1, 2, 5 observations), `gru` (a recurrent
//! policy over observations and previous actions, trained through time).

use super::advantage::{Discount, LinearBaseline, gae, returns_to_go};
use super::env::Env;
use super::explore::{self, CollectConfig, CollectError, Collected, Exploration};
use super::gru_policy::GruPolicy;
use super::observe::{FilterFeatures, Observer, PscmState, Recent, Window};
use super::policy::MlpPolicy;
use super::rollout::{self, Actor, Batch, RolloutError};
use super::trpo::{self, TrpoConfig};
use crate::data::Trajectory;
use crate::fit::config::Config;
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use crate::fit::two_stage::{self, LearnError};
use crate::optim::{Optimizer, Stepper, clip_scale, global_norm};
use crate::refine::{self, Params, Sequence};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::time::Instant;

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

/// One iteration's figures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct IterationStats {
    /// Mean undiscounted return of the episodes that ended in this iteration's batch
    /// (`None` when none did).
    pub mean_return: Option<f64>,
    /// Episodes that ended.
    pub episodes: usize,
    /// KL̄ of the TRPO step (0 when rejected).
    pub kl: f64,
    /// The PSCM's prediction loss on the batch before its update (RPSP only).
    pub prediction_loss: Option<f64>,
}

/// The trained policy, as it acts.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub enum TrainedPolicy {
    /// Feed-forward over the observer's input.
    Mlp(MlpPolicy),
    /// Recurrent.
    Gru(GruPolicy),
}

/// A trained agent and its learning curve.
#[derive(Clone, Debug)]
pub struct Trained {
    /// The method.
    pub method: Method,
    /// Per iteration.
    pub curve: Vec<IterationStats>,
    /// Wall-clock seconds of the run (exploration and initialisation included).
    pub seconds: f64,
    /// Seconds of the iterations alone.
    pub iteration_seconds: f64,
    /// The same, split by what an iteration does (summed over the iterations).
    pub phases: PhaseSeconds,
    /// The policy.
    pub policy: TrainedPolicy,
    /// The PSCM (RPSP methods).
    pub model: Option<Model>,
    /// RPSP's policy input.
    pub policy_input: PolicyInput,
}

/// Where an iteration's time goes: the three things it does, one after the other.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct PhaseSeconds {
    /// Sampling the batch: the environment, the observer (RPSP: the filter) and the policy
    /// acting.
    pub sampling: f64,
    /// The value baseline, the advantages and the TRPO step.
    pub policy_update: f64,
    /// RPSP's PSCM update (preparing the batch and the Adam steps); 0 for the other methods.
    pub pscm_update: f64,
}

/// Why a run failed.
#[derive(Debug, thiserror::Error)]
pub enum ControlError {
    /// Settings out of range.
    #[error("{0}")]
    Config(String),
    /// Exploration failed.
    #[error("exploration")]
    Explore(#[from] CollectError),
    /// The PSCM could not be fitted.
    #[error("fitting the PSCM on the exploration data")]
    Learn(#[from] LearnError),
    /// Sampling failed.
    #[error("iteration {iteration}")]
    Rollout {
        /// Iteration.
        iteration: usize,
        /// The cause.
        source: RolloutError,
    },
    /// The PSCM's filter or update failed.
    #[error("the PSCM")]
    Pscm(#[from] pscm_core::Error),
    /// The PSCM update's gradient overflowed; the model is left as it was.
    #[error(
        "iteration {iteration}: the PSCM update's gradient is not finite (--pscm-policy-weight \
         {weight:?}, --pscm-learning-rate {learning_rate:?}): lower --pscm-policy-weight"
    )]
    UpdateOverflow {
        /// Iteration.
        iteration: usize,
        /// The policy-gradient weight w.
        weight: f64,
        /// The Adam step.
        learning_rate: f64,
    },
}

impl Actor for MlpPolicy {
    fn begin(&mut self) {}
    fn act_mean(&mut self, x: &[f64], mean: &mut [f64]) {
        self.mean(x, mean);
    }
    fn log_std(&self) -> &[f64] {
        MlpPolicy::log_std(self)
    }
}

/// The observer of a method (the PSCM's borrows the model).
fn observer<'a>(
    method: Method,
    model: Option<&'a Model>,
    input: PolicyInput,
    d_o: usize,
    d_a: usize,
) -> Result<Box<dyn Observer + 'a>, pscm_core::Error> {
    Ok(match (method, model) {
        (Method::Fm(n), _) => Box::new(Window::new(d_o, n)),
        (Method::Gru, _) => Box::new(Recent::new(d_o, d_a)),
        (_, Some(m)) => Box::new(PscmState::new(m, input == PolicyInput::StateObs)?),
        (_, None) => unreachable!("RPSP methods fit their model before observing"),
    })
}

/// The observation range an agent's model ends with: `obs_min`/`obs_max` (in the units the
/// filter takes) and `level_range` for a model of increments, widened over every batch. An
/// agent's range is so the range of everything its filter took in training — exploration
/// and every batch — which is what the device's plausibility check and the forecast clamp
/// must accept: a policy that balances the cart-pole for 500 steps drives it far outside the
/// few steps of random exploration. It is set after the last iteration, so training itself
/// is unchanged bit for bit.
struct ObservedRange {
    d_o: usize,
    increments: bool,
    fed: (Vec<f64>, Vec<f64>),
    level: Option<(Vec<f64>, Vec<f64>)>,
}

impl ObservedRange {
    fn of(m: &Model) -> ObservedRange {
        ObservedRange {
            d_o: m.dims.d_o,
            increments: m.config.increments,
            fed: (m.obs_min.clone(), m.obs_max.clone()),
            level: m.level_range.clone(),
        }
    }

    fn widen(&mut self, trajectories: &[Trajectory]) {
        let d_o = self.d_o;
        let widen = |(lo, hi): &mut (Vec<f64>, Vec<f64>), obs: &[f64]| {
            for row in obs.chunks_exact(d_o) {
                for c in 0..d_o {
                    lo[c] = lo[c].min(row[c]);
                    hi[c] = hi[c].max(row[c]);
                }
            }
        };
        for t in trajectories {
            widen(&mut self.fed, &t.filter_input(d_o, self.increments).obs);
            if let Some(level) = &mut self.level {
                widen(level, &t.obs);
            }
        }
    }

    fn set(self, m: &mut Model) {
        (m.obs_min, m.obs_max) = self.fed;
        m.level_range = self.level;
    }
}

/// Per-coordinate mean and spread of the observer's inputs over `trajectories` (each
/// started from its first observation): the policy's fixed input normalisation.
fn input_statistics(
    observer: &mut dyn Observer,
    trajectories: &[Trajectory],
    d_o: usize,
    d_a: usize,
) -> Result<(Vec<f64>, Vec<f64>), pscm_core::Error> {
    let n = observer.input_dim();
    let (mut sum, mut sq, mut count) = (vec![0.0; n], vec![0.0; n], 0.0f64);
    let mut x = vec![0.0; n];
    for t in trajectories {
        let len = t.len(d_o);
        if len == 0 {
            continue;
        }
        observer.begin(&t.obs[..d_o])?;
        for i in 0..len {
            observer.input(&mut x);
            for j in 0..n {
                sum[j] += x[j];
                sq[j] += x[j] * x[j];
            }
            count += 1.0;
            observer.update(
                &t.act[i * d_a..(i + 1) * d_a],
                &t.obs[i * d_o..(i + 1) * d_o],
            )?;
        }
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / count.max(1.0)).collect();
    let scale = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| {
            let var = s / count.max(1.0) - m * m;
            if var > 1e-12 { var.sqrt() } else { 1.0 }
        })
        .collect();
    Ok((mean, scale))
}

/// What the PSCM update minimises besides the prediction loss: the policy-gradient loss
/// of a batch, `L_pg = −(1/N)·Σ_t A_t·log π(a_t | x_t)`, whose inputs x_t begin with the
/// filter's q_t (the policy and the advantages A_t held fixed).
pub struct PolicyLoss<'a> {
    /// The policy (after this iteration's TRPO step; its log π is taken without the
    /// importance ratio π_new/π_old, which the KL bound keeps near 1).
    pub policy: &'a MlpPolicy,
    /// The batch it was sampled in (its inputs are the acting states).
    pub batch: &'a Batch,
    /// A_t, one per sample.
    pub advantages: &'a [f64],
    /// Its weight w.
    pub weight: f64,
}

impl PolicyLoss<'_> {
    /// `w·∂L_pg/∂q_t` per episode, `len·p` each:
    /// `−(w/N)·A_t·∂ log π(a_t | x_t)/∂x_t` restricted to the q_t part of x_t.
    fn state_adjoint(&self, p: usize) -> Vec<Vec<f64>> {
        let b = self.batch;
        let (n_in, d_a) = (b.input_dim, self.policy.n_out);
        let scale = -self.weight / b.rewards.len().max(1) as f64;
        let mut gx = vec![0.0; n_in];
        b.episodes
            .iter()
            .map(|range| {
                let mut out = vec![0.0; range.len() * p];
                for (t, r) in range.clone().enumerate() {
                    gx.iter_mut().for_each(|g| *g = 0.0);
                    self.policy.log_prob_input_vjp(
                        &b.inputs[r * n_in..(r + 1) * n_in],
                        &b.actions[r * d_a..(r + 1) * d_a],
                        scale * self.advantages[r],
                        &mut gx,
                    );
                    out[t * p..(t + 1) * p].copy_from_slice(&gx[..p]);
                }
                out
            })
            .collect()
    }
}

/// What every Adam step of one iteration's PSCM update reads, prepared once: the batch's
/// featurised sequences (the feature maps are not updated) and, with a policy loss, its
/// ∂(w·L_pg)/∂q_t (from the recorded acting inputs, so also fixed within the iteration).
pub struct UpdateBatch {
    seqs: Vec<Sequence>,
    adjoint: Option<Vec<Vec<f64>>>,
}

impl UpdateBatch {
    /// Featurises `trajectories` with `model`'s maps — reusing `filtered`, the features
    /// `model`'s filter took along them while acting (one entry per trajectory), where given —
    /// and takes `policy_loss`'s adjoint.
    pub fn new(
        model: &Model,
        trajectories: &[Trajectory],
        filtered: Option<Vec<FilterFeatures>>,
        policy_loss: Option<&PolicyLoss<'_>>,
    ) -> UpdateBatch {
        let d_o = model.dims.d_o;
        let mut filtered = filtered
            .filter(|f| f.len() == trajectories.len())
            .map(Vec::into_iter);
        UpdateBatch {
            seqs: trajectories
                .iter()
                .map(|t| {
                    let fed = t.filter_input(d_o, model.config.increments);
                    match filtered.as_mut().and_then(Iterator::next) {
                        Some(f) => Sequence::with_features(model, &fed, f.phi_a, f.phi_o),
                        None => Sequence::new(model, &fed),
                    }
                })
                .collect(),
            adjoint: policy_loss.map(|l| l.state_adjoint(model.dims.p)),
        }
    }
}

/// The PSCM update's objective on `batch`, `L_pred + w·L_pg`, and its gradient in W_ex,
/// W_oo and q_0 (W_h's is zero: the update moves the filter, as ALGORITHM.md §9 says).
/// L_pred is the k-step prediction loss (ALGORITHM.md §7); L_pg ([`PolicyLoss`]) reaches
/// the parameters through the states q_t, by the same back-propagation through time.
/// Returns (L_pred, gradient).
pub fn pscm_objective(
    model: &Model,
    batch: &UpdateBatch,
    rcfg: &RefineConfig,
) -> Result<(f64, Params), pscm_core::Error> {
    let refs: Vec<&Sequence> = batch.seqs.iter().collect();
    let params = Params::of(model);
    let mut grad = params.zeros_like();
    let views: Option<Vec<&[f64]>> = batch
        .adjoint
        .as_ref()
        .map(|a| a.iter().map(|v| v.as_slice()).collect());
    let loss = refine::loss_and_grad_with_state_adjoint(
        model,
        &params,
        &refs,
        rcfg,
        Some(&mut grad),
        views.as_deref(),
    )?;
    grad.w_h.iter_mut().for_each(|g| *g = 0.0);
    Ok((loss, grad))
}

/// One Adam step of the PSCM's W_ex, W_oo and q_0 on [`pscm_objective`]; returns the
/// prediction loss before the step, or `None` (the model untouched) when the gradient is
/// not finite — a policy weight so large that w·∂L_pg overflows.
fn update_pscm(
    model: &mut Model,
    batch: &UpdateBatch,
    stepper: &mut Stepper,
    learning_rate: f64,
    rcfg: &RefineConfig,
) -> Result<Option<f64>, pscm_core::Error> {
    let (loss, grad) = pscm_objective(model, batch, rcfg)?;
    let norm = global_norm(grad.blocks().iter().map(|b| b.as_slice()));
    if !norm.is_finite() {
        return Ok(None);
    }
    let mut params = Params::of(model);
    let scale = clip_scale(norm, rcfg.clip_norm);
    let grads: Vec<&[f64]> = grad.blocks().iter().map(|b| b.as_slice()).collect();
    let mut blocks = params.blocks_mut();
    let mut views: Vec<&mut [f64]> = blocks.iter_mut().map(|b| b.as_mut_slice()).collect();
    stepper.step(&mut views, &grads, learning_rate, scale, &[]);
    params.store(model);
    Ok(Some(loss))
}

/// The exploration of one seed: the trajectories every method of that seed starts from (they
/// fit RPSP's PSCM and every method's input normalisation), and the seconds they took.
#[derive(Clone, Debug)]
pub struct Explored {
    /// The trajectories.
    pub collected: Collected,
    /// Wall-clock seconds of the exploration.
    pub seconds: f64,
}

impl Explored {
    /// How many exploration trajectories are too short for one window of the PSCM's fit
    /// (L + k + 1 steps); an error in words when every one is.
    pub fn check_windows(&self, cfg: &ControlConfig) -> Result<usize, ControlError> {
        let needed = cfg.pscm.min_train_len();
        let d = &self.collected.dataset;
        let lens: Vec<usize> = d.trajectories.iter().map(|t| t.len(d.d_o)).collect();
        let short = lens.iter().filter(|&&n| n < needed).count();
        if short == lens.len() {
            return Err(ControlError::Config(format!(
                "every one of the {} exploration trajectories of seed {} in {} is shorter than \
                 the L + k + 1 = {needed} steps of one window of the PSCM's fit (--past {}, \
                 --horizon {}; the longest has {} steps): lower --past or --horizon",
                lens.len(),
                cfg.seed,
                d.source,
                cfg.pscm.past,
                cfg.pscm.horizon,
                lens.iter().max().copied().unwrap_or(0)
            )));
        }
        Ok(short)
    }
}

/// Explores `env` with the seed and settings of `cfg` (Gaussian actions, episodes of the
/// environment's length or 1,000 steps).
pub fn explore(env: &mut Env, cfg: &ControlConfig) -> Result<Explored, ControlError> {
    cfg.check().map_err(ControlError::Config)?;
    let start = Instant::now();
    let collected = explore::collect(
        env,
        &CollectConfig {
            trajectories: cfg.explore_trajectories,
            steps: env.spec().max_steps.unwrap_or(1000),
            policy: Exploration::Gaussian,
            action_std: cfg.explore_std,
            seed: cfg.seed,
        },
        |_, _| {},
    )?;
    Ok(Explored {
        collected,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Trains `method` in `env`; `progress(iteration, stats)` after each iteration.
pub fn train(
    env: &mut Env,
    method: Method,
    cfg: &ControlConfig,
    progress: &mut dyn FnMut(usize, &IterationStats),
) -> Result<Trained, ControlError> {
    let explored = explore(env, cfg)?;
    train_explored(env, method, cfg, &explored, progress)
}

/// Trains `method` in `env` from `explored`, the exploration of `cfg`'s seed ([`explore()`]):
/// what [`train`] does after exploring, so that the methods of one seed share one.
pub fn train_explored(
    env: &mut Env,
    method: Method,
    cfg: &ControlConfig,
    explored: &Explored,
    progress: &mut dyn FnMut(usize, &IterationStats),
) -> Result<Trained, ControlError> {
    cfg.check().map_err(ControlError::Config)?;
    let start = Instant::now();
    let spec = env.spec().clone();
    let (d_o, d_a) = (spec.obs_dim, spec.act_dim);
    let trajectories = &explored.collected.dataset.trajectories;
    let mut model = if method.uses_pscm() {
        let refs: Vec<&Trajectory> = trajectories.iter().collect();
        let mut m = two_stage::fit(&refs, d_o, d_a, &cfg.pscm, &|_| {})?;
        if let Some(r) = &cfg.pscm.refine {
            refine::refine(&mut m, &refs, &[], r, &|_, _, _| {
                std::ops::ControlFlow::Continue(())
            })?;
        }
        Some(m)
    } else {
        None
    };
    let (in_mean, in_scale) = {
        let mut obs = observer(method, model.as_ref(), cfg.policy_input, d_o, d_a)?;
        input_statistics(&mut *obs, trajectories, d_o, d_a)?
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ 0x5EED_0FC0_470C);
    let mut draw = || StandardNormal.sample(&mut rng);
    let mut policy = match method {
        Method::Gru => TrainedPolicy::Gru(GruPolicy::new(
            d_o + d_a,
            cfg.gru_hidden,
            cfg.hidden,
            d_a,
            in_mean,
            in_scale,
            &mut draw,
        )),
        _ => TrainedPolicy::Mlp(MlpPolicy::new(
            in_mean.len(),
            cfg.hidden,
            d_a,
            in_mean,
            in_scale,
            &mut draw,
        )),
    };
    let rcfg = RefineConfig::default();
    let n_pscm: usize = model
        .as_ref()
        .map_or(0, |m| Params::of(m).blocks().iter().map(|b| b.len()).sum());
    let mut stepper = Stepper::new(Optimizer::Adam, n_pscm);
    let mut baseline = LinearBaseline::default();
    let mut act_rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    act_rng.set_stream(1);
    // Training episodes start after the exploration's in the seed sequence.
    let mut episode = cfg.explore_trajectories as u64;
    let mut curve = Vec::with_capacity(cfg.iterations);
    let mut range = model.as_ref().map(ObservedRange::of);
    let mut phases = PhaseSeconds::default();
    let iterations_start = Instant::now();
    for iteration in 0..cfg.iterations {
        let sampling_start = Instant::now();
        // RPSP's filter keeps the features it takes, for the PSCM update.
        let (batch, filtered): (Batch, Option<Vec<FilterFeatures>>) = {
            let mut recording = match (method, &model) {
                (Method::Rpsp, Some(m)) if cfg.pscm_steps > 0 => {
                    Some(PscmState::new(m, cfg.policy_input == PolicyInput::StateObs)?.recording())
                }
                _ => None,
            };
            let mut other: Box<dyn Observer>;
            let obs: &mut dyn Observer = match &mut recording {
                Some(r) => r,
                None => {
                    other = observer(method, model.as_ref(), cfg.policy_input, d_o, d_a)?;
                    &mut *other
                }
            };
            let actor: &mut dyn Actor = match &mut policy {
                TrainedPolicy::Mlp(p) => p,
                TrainedPolicy::Gru(p) => p,
            };
            let batch = rollout::sample(
                env,
                obs,
                actor,
                cfg.samples,
                &mut act_rng,
                cfg.seed,
                episode,
            )
            .map_err(|source| ControlError::Rollout { iteration, source })?;
            (batch, recording.map(|mut r| r.take_recorded()))
        };
        episode += batch.episodes.len() as u64;
        let policy_start = Instant::now();
        phases.sampling += (policy_start - sampling_start).as_secs_f64();
        let values = baseline.predict(&batch.values, batch.value_dim, &batch.tau);
        let adv = gae(&batch.rewards, &values, &batch.episodes, cfg.discount);
        let targets = returns_to_go(&batch.rewards, &batch.episodes, cfg.discount.gamma);
        baseline.fit(&batch.values, batch.value_dim, &batch.tau, &targets);
        let report = match &mut policy {
            TrainedPolicy::Mlp(p) => {
                let mut over = p.over_inputs(&batch.inputs);
                trpo::step(&mut over, &batch.actions, &adv, &cfg.trpo)
            }
            TrainedPolicy::Gru(p) => {
                let mut over = p.over_batch(&batch.inputs, &batch.episodes);
                trpo::step(&mut over, &batch.actions, &adv, &cfg.trpo)
            }
        };
        let pscm_start = Instant::now();
        phases.policy_update += (pscm_start - policy_start).as_secs_f64();
        let prediction_loss = match (&mut model, method, &policy) {
            (Some(m), Method::Rpsp, TrainedPolicy::Mlp(pi)) if cfg.pscm_steps > 0 => {
                let policy_loss = (cfg.pscm_policy_weight > 0.0).then_some(PolicyLoss {
                    policy: pi,
                    batch: &batch,
                    advantages: &adv,
                    weight: cfg.pscm_policy_weight,
                });
                let prepared =
                    UpdateBatch::new(m, &batch.trajectories, filtered, policy_loss.as_ref());
                let mut loss = None;
                for _ in 0..cfg.pscm_steps {
                    let l = update_pscm(m, &prepared, &mut stepper, cfg.pscm_learning_rate, &rcfg)?
                        .ok_or(ControlError::UpdateOverflow {
                            iteration,
                            weight: cfg.pscm_policy_weight,
                            learning_rate: cfg.pscm_learning_rate,
                        })?;
                    loss.get_or_insert(l);
                }
                loss
            }
            _ => None,
        };
        if prediction_loss.is_some() {
            phases.pscm_update += pscm_start.elapsed().as_secs_f64();
        }
        if let Some(r) = &mut range {
            r.widen(&batch.trajectories);
        }
        let n = batch.finished_returns.len();
        let stats = IterationStats {
            mean_return: (n > 0).then(|| batch.finished_returns.iter().sum::<f64>() / n as f64),
            episodes: n,
            kl: report.kl,
            prediction_loss,
        };
        progress(iteration, &stats);
        curve.push(stats);
    }
    if let (Some(m), Some(r)) = (&mut model, range) {
        r.set(m);
    }
    Ok(Trained {
        method,
        curve,
        seconds: explored.seconds + start.elapsed().as_secs_f64(),
        iteration_seconds: iterations_start.elapsed().as_secs_f64(),
        phases,
        policy,
        model,
        policy_input: cfg.policy_input,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::distributions;
    use crate::control::pendulum::Pendulum;
    use rand::Rng;

    /// The policy term of the PSCM update's gradient, w·∂L_pg, against central finite
    /// differences, where L_pg is evaluated by re-filtering the batch with the perturbed PSCM (the core's
    /// filter, as the policy acts) and scoring the recorded actions under the policy.
    /// A pendulum and a small PSCM of it (of increments or not) from a short exploration.
    fn small_pendulum_model(increments: bool) -> (Env, Model) {
        let mut env = Env::new(Box::new(Pendulum::default()), None).unwrap();
        let (d_o, d_a) = (env.spec().obs_dim, env.spec().act_dim);
        let explored = explore::collect(
            &mut env,
            &CollectConfig {
                trajectories: 6,
                steps: 40,
                policy: Exploration::Gaussian,
                action_std: 1.0,
                seed: 3,
            },
            |_, _| {},
        )
        .unwrap();
        let refs: Vec<&Trajectory> = explored.dataset.trajectories.iter().collect();
        let pscm = Config {
            num_freqs: 20,
            p: 3,
            past: 3,
            horizon: 2,
            seed: 3,
            increments,
            ..Config::default()
        };
        let model = two_stage::fit(&refs, d_o, d_a, &pscm, &|_| {}).unwrap();
        (env, model)
    }

    /// The PSCM update reuses the features its filter took while acting: the sequences it
    /// builds from them are the ones it would featurise afresh, to the bit, for a model of
    /// observations and one of increments, across episodes and the batch's cut last one.
    #[test]
    fn the_update_reuses_the_acting_filter_s_features_bit_for_bit() {
        for increments in [false, true] {
            let (mut env, model) = small_pendulum_model(increments);
            let mut rng = ChaCha8Rng::seed_from_u64(4);
            let mut obs = PscmState::new(&model, false).unwrap().recording();
            let n_in = obs.input_dim();
            let mut policy = MlpPolicy::new(n_in, 4, 1, vec![0.0; n_in], vec![1.0; n_in], || 0.1);
            let batch =
                rollout::sample(&mut env, &mut obs, &mut policy, 450, &mut rng, 3, 100).unwrap();
            let recorded = obs.take_recorded();
            assert_eq!(recorded.len(), batch.trajectories.len());
            assert!(batch.trajectories.len() >= 2, "the batch spans episodes");
            assert!(obs.take_recorded().is_empty(), "taken once");
            let reused = UpdateBatch::new(&model, &batch.trajectories, Some(recorded), None);
            let fresh = UpdateBatch::new(&model, &batch.trajectories, None, None);
            let bits = |u: &UpdateBatch| -> Vec<Vec<u64>> {
                u.seqs
                    .iter()
                    .map(|s| {
                        let (a, o) = s.filter_features();
                        a.iter().chain(o).map(|x| x.to_bits()).collect()
                    })
                    .collect()
            };
            assert_eq!(bits(&reused), bits(&fresh), "increments: {increments}");
            assert_eq!(reused.seqs, fresh.seqs);
        }
    }

    #[test]
    fn the_policy_term_of_the_pscm_gradient_matches_finite_differences() {
        let (mut env, model) = small_pendulum_model(false);
        let (d_o, d_a) = (env.spec().obs_dim, env.spec().act_dim);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let mut obs = PscmState::new(&model, true).unwrap();
        let n_in = obs.input_dim();
        let mut policy = MlpPolicy::new(n_in, 5, d_a, vec![0.0; n_in], vec![1.0; n_in], || 0.0);
        for t in &mut policy.theta {
            *t = rng.random_range(-0.5..0.5);
        }
        let batch =
            rollout::sample(&mut env, &mut obs, &mut policy, 450, &mut rng, 3, 100).unwrap();
        assert!(batch.episodes.len() >= 2, "the batch spans episodes");
        let adv: Vec<f64> = (0..450).map(|_| rng.random_range(-1.0..1.0)).collect();
        let weight = 0.7;
        let loss = PolicyLoss {
            policy: &policy,
            batch: &batch,
            advantages: &adv,
            weight,
        };
        let rcfg = RefineConfig {
            burn_in: 1,
            ..RefineConfig::default()
        };
        let prepared = |l| UpdateBatch::new(&model, &batch.trajectories, None, l);
        let (_, with) = pscm_objective(&model, &prepared(Some(&loss)), &rcfg).unwrap();
        let (_, without) = pscm_objective(&model, &prepared(None), &rcfg).unwrap();
        assert!(with.w_h.iter().all(|&g| g == 0.0));
        // The policy term's share: w·∂L_pg/∂(W_ex, W_oo, q_0). (L_pred's gradient is
        // checked in `refine`.) L_pg = −(1/N)·Σ A_t·log π(a_t | x_t(model)).
        let objective = |m: &Model| -> f64 {
            let mut o = PscmState::new(m, true).unwrap();
            let (mut x, mut mean) = (vec![0.0; n_in], vec![0.0; d_a]);
            let mut pg = 0.0;
            for (range, traj) in batch.episodes.iter().zip(&batch.trajectories) {
                // The episode's reset observation: the policy input's o_t part at t = 0.
                let r0 = range.start;
                o.begin(&batch.inputs[r0 * n_in + m.dims.p..r0 * n_in + m.dims.p + d_o])
                    .unwrap();
                for (t, r) in range.clone().enumerate() {
                    o.input(&mut x);
                    policy.mean(&x, &mut mean);
                    let a = &batch.actions[r * d_a..(r + 1) * d_a];
                    pg -= adv[r] * distributions::log_prob(a, &mean, policy.log_std());
                    o.update(
                        &traj.act[t * d_a..(t + 1) * d_a],
                        &traj.obs[t * d_o..(t + 1) * d_o],
                    )
                    .unwrap();
                }
            }
            weight * pg / batch.rewards.len() as f64
        };
        let p0 = Params::of(&model);
        for (b, name) in [(0, "W_ex"), (1, "W_oo"), (3, "q0")] {
            let (mut diff2, mut norm2) = (0.0, 0.0);
            for i in 0..p0.blocks()[b].len() {
                let h = 1e-5 * p0.blocks()[b][i].abs().max(1e-2);
                let at = |delta: f64| {
                    let mut p = p0.clone();
                    p.blocks_mut()[b][i] += delta;
                    let mut m = model.clone();
                    p.store(&mut m);
                    objective(&m)
                };
                let fd = (at(h) - at(-h)) / (2.0 * h);
                let g = with.blocks()[b][i] - without.blocks()[b][i];
                diff2 += (fd - g).powi(2);
                norm2 += fd * fd;
            }
            let rel = (diff2 / norm2).sqrt();
            assert!(rel < 1e-5, "{name}: relative error {rel:e}");
        }
    }
}
