//! RPSP and its baselines under one training loop (docs/algorithm.md §9).
//!
//! Each iteration samples a batch with the current policy, fits the value baseline, takes
//! one TRPO step on the policy and — RPSP only — Adam steps on the PSCM's W_ex, W_oo and q_0
//! on the k-step prediction loss of the new batch by back-propagation through time (the
//! refinement's gradient, `refine::loss_and_grad`), optionally plus a weight on the
//! policy-gradient loss through the filter ([`pscm_objective`](super::pscm_update::pscm_objective)). The next batch is filtered
//! by the updated PSCM. The policy gradient uses the very states the policy acted on
//! (recorded while sampling), not states re-filtered after the update.
//!
//! Methods: `rpsp` (PSCM state, PSCM updated), `rpsp-frozen` (PSCM fixed after its
//! initialisation), `fm1`, `fm2`, `fm5` (the last 1, 2, 5 observations), `gru` (a recurrent
//! policy over observations and previous actions, trained through time).

use super::advantage::{LinearBaseline, gae, returns_to_go};
use super::env::Env;
use super::explore::{self, CollectConfig, CollectError, Collected, Exploration};
use super::gru_policy::GruPolicy;
use super::observe::{FilterFeatures, Observer, PscmState, Recent, Window};
use super::policy::MlpPolicy;
use super::pscm_update::{PolicyLoss, UpdateBatch, update_pscm};
use super::rollout::{self, Actor, Batch, RolloutError};
use super::settings::{ControlConfig, Method, PolicyInput};
use super::trpo::{self};
use crate::data::Trajectory;
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use crate::fit::two_stage::{self, LearnError};
use crate::optim::{Optimizer, Stepper};
use crate::refine::{self, Params};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::time::Instant;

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
