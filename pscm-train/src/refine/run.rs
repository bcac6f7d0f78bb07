//! A refinement run: epochs of mini-batch gradient steps on the training sequences, early
//! stopping on validation, resumable epoch by epoch (so `tune`'s rungs continue each other),
//! and the learning curve it leaves.

use super::adjoint::loss_and_grad;
use super::tape::{DECAYED, Params, Sequence};
use crate::data::Trajectory;
use crate::fit::config::RefineConfig;
use crate::fit::model::Model;
use crate::optim::{Schedule, Stepper, Verdict, clip_scale, global_norm};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::ops::ControlFlow;

/// One row of the learning curve.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Epoch (0 = before refinement).
    pub iteration: usize,
    /// Training loss (mean squared error per window, summed over horizons, raw units).
    pub train_loss: f64,
    /// Validation loss (same), if validation trajectories were given.
    pub val_loss: Option<f64>,
    /// Step size in force.
    pub learning_rate: f64,
}

/// What a refinement did.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineReport {
    /// One point per epoch.
    pub curve: Vec<CurvePoint>,
    /// Epoch whose weights were kept.
    pub best_iteration: usize,
    /// Wall time of the refinement.
    pub seconds: f64,
}

/// Refines `model` in place by BPTT on `train`, early-stopping on `val` (on the training loss
/// when `val` is empty). `progress(iteration, train_loss, val_loss)` after every epoch; when it
/// answers `Break` (a deadline), the refinement ends there with the best weights so far.
pub fn refine(
    model: &mut Model,
    train: &[&Trajectory],
    val: &[&Trajectory],
    cfg: &RefineConfig,
    progress: &dyn Fn(usize, f64, Option<f64>) -> ControlFlow<()>,
) -> Result<RefineReport, pscm_core::Error> {
    let mut run = RefineRun::new(model, train, val, cfg)?;
    run.run_to(cfg.iterations, progress);
    run.params_best().store(model);
    Ok(run.report())
}

/// A refinement in progress, resumable epoch by epoch: [`RefineRun::run_to`] `n` and then `m`
/// epochs is, bit for bit, one run of `m` (nothing in an epoch depends on the epoch budget),
/// so `tune`'s longer rungs continue its shorter ones.
pub struct RefineRun {
    model: Model,
    cfg: RefineConfig,
    train: Vec<Sequence>,
    val: Vec<Sequence>,
    params: Params,
    best: Params,
    best_score: f64,
    best_iteration: usize,
    schedule: Schedule,
    stepper: Stepper,
    rng: ChaCha8Rng,
    order: Vec<usize>,
    curve: Vec<CurvePoint>,
    /// The schedule ended the refinement (too many halvings without improvement).
    stopped: bool,
    seconds: f64,
}

impl RefineRun {
    /// Featurises the trajectories and scores the starting weights (epoch 0).
    pub fn new(
        model: &Model,
        train: &[&Trajectory],
        val: &[&Trajectory],
        cfg: &RefineConfig,
    ) -> Result<RefineRun, pscm_core::Error> {
        if model.config.state_norm_clamp.is_some() {
            // The exact gradient below follows the filter without the core's state-norm clamp.
            return Err(pscm_core::Error::InvalidParameter {
                name: "state_norm_clamp (refinement does not model the clamp of the state norm)",
            });
        }
        let start = std::time::Instant::now();
        // A model of increments is refined on increments (its targets are Δō).
        let d_o = model.dims.d_o;
        // Each trajectory's features on a worker, in trajectory order.
        let view = |ts: &[&Trajectory]| {
            crate::parallel::map(crate::parallel::jobs(), ts, |_, t| {
                Sequence::new(model, &t.filter_input(d_o, model.config.increments))
            })
        };
        let params = Params::of_scope(model, cfg.scope);
        let n_params: usize = params.blocks().iter().map(|b| b.len()).sum();
        let mut run = RefineRun {
            model: model.clone(),
            cfg: cfg.clone(),
            train: view(train),
            val: view(val),
            best: params.clone(),
            params,
            best_score: f64::INFINITY,
            best_iteration: 0,
            schedule: Schedule::new(cfg.learning_rate, cfg.patience, cfg.max_halvings),
            stepper: Stepper::new(cfg.optimizer, n_params),
            rng: ChaCha8Rng::seed_from_u64(cfg.seed),
            order: (0..train.len()).collect(),
            curve: Vec::new(),
            stopped: false,
            seconds: 0.0,
        };
        let (tr0, va0) = run.eval()?;
        run.curve.push(CurvePoint {
            iteration: 0,
            train_loss: tr0,
            val_loss: va0,
            learning_rate: cfg.learning_rate,
        });
        run.best_score = va0.unwrap_or(tr0);
        run.seconds = start.elapsed().as_secs_f64();
        Ok(run)
    }

    /// Training and validation loss of the current weights.
    fn eval(&self) -> Result<(f64, Option<f64>), pscm_core::Error> {
        fn refs(s: &[Sequence]) -> Vec<&Sequence> {
            s.iter().collect()
        }
        let tr = loss_and_grad(
            &self.model,
            &self.params,
            &refs(&self.train),
            &self.cfg,
            None,
        )?;
        let va = if self.val.is_empty() {
            None
        } else {
            Some(loss_and_grad(
                &self.model,
                &self.params,
                &refs(&self.val),
                &self.cfg,
                None,
            )?)
        };
        Ok((tr, va))
    }

    /// Runs epochs until `epochs` have run in all, the schedule stops, or `progress` answers
    /// `Break`.
    pub fn run_to(
        &mut self,
        epochs: usize,
        progress: &dyn Fn(usize, f64, Option<f64>) -> ControlFlow<()>,
    ) {
        let start = std::time::Instant::now();
        let cfg = self.cfg.clone();
        let batch = if cfg.batch == 0 {
            self.order.len()
        } else {
            cfg.batch.min(self.order.len())
        };
        while !self.stopped && self.epochs_run() < epochs {
            let iteration = self.epochs_run() + 1;
            self.order.shuffle(&mut self.rng);
            for chunk in self.order.chunks(batch.max(1)) {
                let seqs: Vec<&Sequence> = chunk.iter().map(|&i| &self.train[i]).collect();
                let mut g = self.params.zeros_like();
                if loss_and_grad(&self.model, &self.params, &seqs, &cfg, Some(&mut g)).is_err() {
                    // A step that diverges is rejected like a bad epoch below.
                    continue;
                }
                if !cfg.learn_q0 {
                    g.q0.iter_mut().for_each(|x| *x = 0.0);
                }
                let clip = clip_scale(global_norm(g.blocks().map(|b| &b[..])), cfg.clip_norm);
                // Decay the weight matrices, not q_0, λ or the frequencies.
                let decay = self.schedule.lr * cfg.weight_decay;
                let decays = DECAYED.map(|on| if on { decay } else { 0.0 });
                let grads = g.blocks().map(|b| &b[..]);
                let mut blocks = self.params.blocks_mut().map(|b| &mut b[..]);
                self.stepper
                    .step(&mut blocks, &grads, self.schedule.lr, clip, &decays);
            }
            let (tr, va) = match self.eval() {
                Ok(x) => x,
                // A diverged filter scores infinitely badly: the best weights come back below.
                Err(_) => (
                    f64::INFINITY,
                    (!self.val.is_empty()).then_some(f64::INFINITY),
                ),
            };
            self.curve.push(CurvePoint {
                iteration,
                train_loss: tr,
                val_loss: va,
                learning_rate: self.schedule.lr,
            });
            let flow = progress(iteration, tr, va);
            let s = va.unwrap_or(tr);
            if s.is_finite() && s < self.best_score {
                (self.best, self.best_score, self.best_iteration) =
                    (self.params.clone(), s, iteration);
                self.schedule.improved();
            } else {
                let verdict = self.schedule.stale(!s.is_finite());
                if verdict != Verdict::Continue {
                    // Worse than the best for too long: restore the best weights (and halve
                    // the step).
                    self.params = self.best.clone();
                    self.stepper.reset();
                }
                self.stopped = verdict == Verdict::Stop;
            }
            if flow.is_break() {
                break;
            }
        }
        self.seconds += start.elapsed().as_secs_f64();
    }

    /// Epochs run so far.
    pub fn epochs_run(&self) -> usize {
        self.curve.len() - 1
    }

    /// The schedule ended the refinement: more epochs would change nothing.
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    fn params_best(&self) -> &Params {
        &self.best
    }

    /// The model with the best weights so far, its `config.refine` the settings with
    /// `iterations` = the epochs run (what `train` needs to give this model again).
    pub fn model(&self) -> Model {
        let mut m = self.model.clone();
        self.best.store(&mut m);
        m.config.refine = Some(RefineConfig {
            iterations: self.epochs_run(),
            ..self.cfg.clone()
        });
        m
    }

    /// The learning curve, the epoch kept and the seconds spent.
    pub fn report(&self) -> RefineReport {
        RefineReport {
            curve: self.curve.clone(),
            best_iteration: self.best_iteration,
            seconds: self.seconds,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::refine::fixture::small;

    /// The refinement lowers the validation loss and returns the best weights it saw.
    #[test]
    fn refine_keeps_the_best_validation_weights() {
        let (mut m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 15,
            learning_rate: 3e-3,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let before = m.clone();
        let rep = refine(&mut m, &train, &val, &cfg, &|_, _, _| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let best = rep
            .curve
            .iter()
            .filter_map(|c| c.val_loss)
            .fold(f64::INFINITY, f64::min);
        let val_seqs: Vec<Sequence> = val.iter().map(|t| Sequence::new(&m, t)).collect();
        let refs: Vec<&Sequence> = val_seqs.iter().collect();
        let now = loss_and_grad(&m, &Params::of(&m), &refs, &cfg, None).unwrap();
        assert!(
            (now - best).abs() <= 1e-12 * best,
            "kept weights score {now}, best seen {best}"
        );
        assert!(
            best < rep.curve[0].val_loss.unwrap(),
            "no improvement: {:?}",
            rep.curve
        );
        // Only the refined blocks change; W_h is not re-fitted and the projections stay.
        assert_ne!(m.w_h, before.w_h);
        assert_eq!(m.u_st, before.u_st);
        assert_eq!(m.obs_map, before.obs_map);
    }

    /// A `Break` from the progress callback (tune's deadline) ends the refinement after that
    /// epoch; up to there it is the uninterrupted refinement, epoch for epoch.
    #[test]
    fn a_break_ends_the_refinement_after_that_epoch() {
        let (m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 15,
            learning_rate: 3e-3,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let (mut full, mut cut) = (m.clone(), m);
        let all = refine(&mut full, &train, &val, &cfg, &|_, _, _| {
            ControlFlow::Continue(())
        })
        .unwrap();
        let stop_at = |i: usize, _: f64, _: Option<f64>| {
            if i == 4 {
                ControlFlow::Break(())
            } else {
                ControlFlow::Continue(())
            }
        };
        let part = refine(&mut cut, &train, &val, &cfg, &stop_at).unwrap();
        assert_eq!(part.curve.len(), 5);
        assert_eq!(part.curve[..], all.curve[..5]);
    }

    /// 5 epochs, then on to 12, is one run of 12, bit for bit (`tune`'s rungs rely on it).
    #[test]
    fn a_resumed_refinement_is_the_uninterrupted_one() {
        let (m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let cfg = RefineConfig {
            iterations: 12,
            learning_rate: 3e-3,
            batch: 1,
            burn_in: 2,
            ..RefineConfig::default()
        };
        let go = |_: usize, _: f64, _: Option<f64>| ControlFlow::Continue(());
        let mut resumed = RefineRun::new(&m, &train, &val, &cfg).unwrap();
        resumed.run_to(5, &go);
        assert_eq!(resumed.epochs_run(), 5);
        resumed.run_to(12, &go);
        let mut whole = m.clone();
        let rep = refine(&mut whole, &train, &val, &cfg, &go).unwrap();
        assert_eq!(resumed.report().curve, rep.curve);
        let mut model = resumed.model();
        assert_eq!(model.config.refine.as_ref().unwrap().iterations, 12);
        model.config.refine = whole.config.refine.clone();
        assert_eq!(model, whole);
    }

    /// A refinement of the whole filter, every trajectory in one batch, has the same bits on
    /// 1 thread as on 3 (its learning curve and its weights).
    #[test]
    fn a_refinement_has_the_same_bits_on_one_thread_and_on_three() {
        use crate::fit::config::RefineScope;
        let (m, trajs) = small(8);
        let train: Vec<&Trajectory> = trajs.iter().collect();
        let cfg = RefineConfig {
            iterations: 4,
            learning_rate: 3e-3,
            batch: 0,
            burn_in: 2,
            scope: RefineScope::All,
            ..RefineConfig::default()
        };
        let on = |jobs| {
            crate::parallel::with_jobs(jobs, || {
                let mut r = m.clone();
                let rep = refine(&mut r, &train, &[], &cfg, &|_, _, _| {
                    ControlFlow::Continue(())
                })
                .unwrap();
                (rep.curve, serde_json::to_string(&r).unwrap())
            })
        };
        let (one, three) = (on(1), on(3));
        assert_eq!(one.0.len(), 5, "the start and 4 epochs");
        assert_eq!(one, three);
    }

    /// The scopes `filter` and `all` lower the validation loss and move the projections and
    /// λ (`all` the frequencies too, which `model.json` then keeps); `filter` leaves the
    /// frequencies the seed's. What is refined survives `model.json`, bit for bit.
    #[test]
    fn a_refinement_of_the_whole_filter_moves_what_its_scope_names() {
        use crate::fit::config::RefineScope;
        let (m, trajs) = small(5);
        let (train, val): (Vec<&Trajectory>, Vec<&Trajectory>) =
            (trajs[..2].iter().collect(), trajs[2..].iter().collect());
        let dir = tempfile::tempdir().unwrap();
        for scope in [RefineScope::Filter, RefineScope::All] {
            let cfg = RefineConfig {
                iterations: 8,
                learning_rate: 3e-3,
                burn_in: 2,
                scope,
                ..RefineConfig::default()
            };
            let mut r = m.clone();
            let rep = refine(&mut r, &train, &val, &cfg, &|_, _, _| {
                ControlFlow::Continue(())
            })
            .unwrap();
            let best = rep
                .curve
                .iter()
                .filter_map(|c| c.val_loss)
                .fold(f64::INFINITY, f64::min);
            assert!(
                best < rep.curve[0].val_loss.unwrap(),
                "{scope:?}: {:?}",
                rep.curve
            );
            assert!(rep.best_iteration > 0);
            for (a, b) in [
                (&r.u_xa, &m.u_xa),
                (&r.u_oo, &m.u_oo),
                (&r.u_xo, &m.u_xo),
                (&r.u_st, &m.u_st),
                (&r.obs_map.proj, &m.obs_map.proj),
                (&r.act_map.proj, &m.act_map.proj),
                (&r.fut_act_map.proj, &m.fut_act_map.proj),
            ] {
                assert_ne!(a, b, "{scope:?}");
            }
            assert!(
                r.refined_lambda_filter
                    .is_some_and(|l| l != m.config.lambda_filter)
            );
            let moved = r.obs_map.freqs != m.obs_map.freqs;
            assert_eq!(moved, scope == RefineScope::All);
            assert_eq!(r.has_trained_freqs(), scope == RefineScope::All);
            let path = dir.path().join(format!("{scope:?}.json"));
            std::fs::write(&path, r.to_json()).unwrap();
            let back = Model::load(&path).unwrap();
            assert_eq!(back, r, "{scope:?}: model.json keeps what was refined");
        }
    }

    #[test]
    fn truncated_bptt_and_frozen_q0() {
        let (m, trajs) = small(4);
        let seqs: Vec<Sequence> = trajs.iter().map(|t| Sequence::new(&m, t)).collect();
        let refs: Vec<&Sequence> = seqs.iter().collect();
        let p = Params::of(&m);
        let full = RefineConfig {
            burn_in: 2,
            ..RefineConfig::default()
        };
        let cut = RefineConfig {
            bptt: 5,
            ..full.clone()
        };
        let (mut g_full, mut g_cut) = (p.zeros_like(), p.zeros_like());
        let l1 = loss_and_grad(&m, &p, &refs, &full, Some(&mut g_full)).unwrap();
        let l2 = loss_and_grad(&m, &p, &refs, &cut, Some(&mut g_cut)).unwrap();
        assert_eq!(l1, l2, "truncation changes the gradient, not the loss");
        assert_ne!(g_full.w_ex, g_cut.w_ex);
        // Gradient into q0 must stop at the first window boundary.
        assert!(
            g_cut.q0.iter().map(|x| x.abs()).sum::<f64>()
                < g_full.q0.iter().map(|x| x.abs()).sum::<f64>()
        );
    }
}
