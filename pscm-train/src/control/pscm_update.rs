//! RPSP's update of the PSCM (docs/algorithm.md §9): Adam steps on W_ex, W_oo and q_0 of the
//! k-step prediction loss of the new batch by back-propagation through time (the
//! refinement's gradient), plus a weight on the policy-gradient loss through the filter
//! ([`PolicyLoss`]); the batch's sequences reuse the features the filter took while acting.

use super::observe::FilterFeatures;
use super::policy::MlpPolicy;
use super::rollout::Batch;
use crate::data::Trajectory;
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use crate::optim::{Stepper, clip_scale, global_norm};
use crate::refine::{self, Params, Sequence};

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
/// W_oo and q_0 (W_h's is zero: the update moves the filter, as docs/algorithm.md §9 says).
/// L_pred is the k-step prediction loss (docs/algorithm.md §7); L_pg ([`PolicyLoss`]) reaches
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
pub(super) fn update_pscm(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Env;
    use crate::control::distributions;
    use crate::control::explore::{self, CollectConfig, Exploration};
    use crate::control::observe::{Observer, PscmState};
    use crate::control::pendulum::Pendulum;
    use crate::control::rollout;
    use crate::fit::config::Config;
    use crate::fit::two_stage;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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

    /// The policy term of the PSCM update's gradient, w·∂L_pg, against central finite
    /// differences, where L_pg is evaluated by re-filtering the batch with the perturbed PSCM (the core's
    /// filter, as the policy acts) and scoring the recorded actions under the policy.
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
