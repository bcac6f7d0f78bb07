//! A GRU forecaster (Cho et al. 2014) trained by back-propagation through time on the
//! one-step loss from the observed history (teacher forcing; or on the k-step rollout loss),
//! with Adam, gradient-norm clipping and early stopping on the k-step validation MSE; hidden
//! size chosen on validation.
//!
//! The cell is [`crate::gru::GruCell`] (the GRU policy's too), on the standardised input
//! `x = [ô or o of the previous step ; a_t]`; readout `ô = x_o + V h' + v` (x_o the observation fed to the cell: the GRU predicts the change;
//! `residual: false` drops x_o).
//!
//! Filtering runs the cell on the observed `x_t = [o_{t−1} ; a_t]` (o_{−1} = 0) from h_0 = 0;
//! `ô_t = V h_{t+1} + v` is the horizon-1 forecast. The window at i continues from h_{i+1}
//! with its own forecasts fed back, `x = [ô_{i+j−1} ; a_{i+j}]`, for horizons 2..k. The loss is
//! the protocol's: squared error in raw units summed over coordinates, mean over windows
//! (i ≥ burn-in) and horizons; its gradient flows through every rollout into the filter.
//!
//! - [`config`]: the settings ([`GruConfig`], [`Readout`]);
//! - `network.rs`: the network, its rollouts and the loss with its gradient;
//! - this file: training (hidden sizes and readouts chosen on validation) and forecasting.

pub mod config;
mod network;

pub use config::{GruConfig, Readout};

use super::selection_sets;
use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster};
use crate::fit::config::BURN_IN;
use crate::fit::windows::Standardizer;
use crate::optim::{Optimizer, Schedule, Stepper, Verdict, clip_scale, global_norm};
use network::{Sequence, Shape, batch_loss_grad, blocks, forecast_windows, loss_weights};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A trained GRU forecaster.
#[derive(Clone, Debug)]
pub struct Gru {
    std: Standardizer,
    k: usize,
    shape: Shape,
    params: Vec<f64>,
    /// Validation loss (protocol MSE summed over horizons / k) of the kept weights.
    pub val_loss: f64,
    /// Epochs run at the chosen size.
    pub epochs: usize,
}

impl Gru {
    /// The hidden size.
    pub fn hidden(&self) -> usize {
        self.shape.h
    }

    /// The readout form kept: [`Readout::Change`] or [`Readout::Observation`].
    pub fn readout(&self) -> Readout {
        if self.shape.residual {
            Readout::Change
        } else {
            Readout::Observation
        }
    }

    fn sequences(std: &Standardizer, trajs: &[&Trajectory], d_o: usize) -> Vec<Sequence> {
        trajs
            .iter()
            .map(|t| {
                let (o, a) = std.apply(t);
                Sequence {
                    o,
                    a,
                    len: t.len(d_o),
                }
            })
            .collect()
    }

    /// Trains one hidden size on `train`, early-stopped on `val`; returns the best weights.
    fn train_size(
        std: &Standardizer,
        train: &[Sequence],
        val: &[Sequence],
        shape: Shape,
        k: usize,
        cfg: &GruConfig,
    ) -> (Vec<f64>, f64, usize) {
        let burn_in = BURN_IN;
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed ^ (shape.h as u64) << 40);
        let bound = 1.0 / (shape.h as f64).sqrt();
        let mut params: Vec<f64> = (0..shape.len())
            .map(|_| rng.random_range(-bound..bound))
            .collect();
        // Early stopping and the choice of hidden size score the protocol's k-step MSE on
        // validation, whatever the training horizon (the one-step validation loss was tried
        // for early stopping: it stops at weights 2.5× worse at h = 10 on synth).
        let val_w = loss_weights(std, val.iter().map(|s| s.len), k, burn_in);
        let val_refs: Vec<&Sequence> = val.iter().collect();
        let val_loss = |p: &[f64]| {
            let (l, _) = batch_loss_grad(p, shape, &val_refs, k, burn_in, &val_w, false);
            if l.is_finite() { l } else { f64::INFINITY }
        };
        let mut stepper = Stepper::new(Optimizer::Adam, params.len());
        let mut schedule = Schedule::new(cfg.learning_rate, cfg.patience, cfg.max_halvings);
        let mut best = (val_loss(&params), params.clone());
        let mut epochs = 0usize;
        let mut order: Vec<usize> = (0..train.len()).collect();
        let kt = match cfg.train_horizon {
            0 => k,
            h => h.min(k),
        };
        for _ in 0..cfg.max_epochs {
            epochs += 1;
            order.shuffle(&mut rng);
            for batch in order.chunks(cfg.batch.max(1)) {
                let seqs: Vec<&Sequence> = batch.iter().map(|&j| &train[j]).collect();
                let w = loss_weights(std, seqs.iter().map(|s| s.len), kt, burn_in);
                let (_, g) = batch_loss_grad(&params, shape, &seqs, kt, burn_in, &w, true);
                let norm = global_norm([&g[..]]);
                if !norm.is_finite() {
                    continue;
                }
                let clip = clip_scale(norm, cfg.clip_norm);
                stepper.step(&mut [&mut params[..]], &[&g[..]], schedule.lr, clip, &[0.0]);
            }
            let l = val_loss(&params);
            if l < best.0 * (1.0 - 1e-4) {
                best = (l, params.clone());
                schedule.improved();
                continue;
            }
            match schedule.stale(false) {
                Verdict::Continue => {}
                Verdict::Halve => params = best.1.clone(),
                Verdict::Stop => break,
            }
        }
        (best.1, best.0, epochs)
    }

    /// Trains every hidden size and readout form of `cfg` and keeps the best on validation (the last fifth of
    /// training when there is no validation set).
    pub fn fit(
        train: &[&Trajectory],
        val: &[&Trajectory],
        d_o: usize,
        d_a: usize,
        k: usize,
        cfg: &GruConfig,
    ) -> Gru {
        let (fit_set, val_set) =
            selection_sets(train, val).unwrap_or((train.to_vec(), train.to_vec()));
        let std = Standardizer::fit(&fit_set, d_o, d_a, true);
        let tr = Self::sequences(&std, &fit_set, d_o);
        let va = Self::sequences(&std, &val_set, d_o);
        let mut best: Option<Gru> = None;
        for &residual in cfg.readout.forms() {
            for &h in &cfg.hidden {
                let shape = Shape {
                    h: h.max(1),
                    i: d_o + d_a,
                    o: d_o,
                    residual,
                };
                let (params, val_loss, epochs) = Self::train_size(&std, &tr, &va, shape, k, cfg);
                if best.as_ref().is_none_or(|b| val_loss < b.val_loss) {
                    best = Some(Gru {
                        std: std.clone(),
                        k,
                        shape,
                        params,
                        val_loss,
                        epochs,
                    });
                }
            }
        }
        // No hidden size given: a zero network (forecasts the fed observation or the mean).
        best.unwrap_or_else(|| {
            let shape = Shape {
                h: 1,
                i: d_o + d_a,
                o: d_o,
                residual: cfg.readout.forms()[0],
            };
            Gru {
                std: std.clone(),
                k,
                shape,
                params: vec![0.0; shape.len()],
                val_loss: f64::INFINITY,
                epochs: 0,
            }
        })
    }
}

impl Forecaster for Gru {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let s = self.shape;
        let (o, a) = self.std.apply(traj);
        let seq = Sequence {
            o,
            a,
            len: traj.len(s.o),
        };
        let p = blocks(&self.params, s);
        let mut out = vec![0.0; self.k * s.o];
        forecast_windows(&p, s, &seq, self.k, burn_in, &mut |i, j, pred| {
            out[j * s.o..(j + 1) * s.o].copy_from_slice(pred);
            if j + 1 == self.k {
                self.std.obs_to_raw(&mut out);
                visit(i, &out);
            }
        });
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::protocol::Protocol;

    /// Loss with weights scale²/(windows·k) equals the protocol MSE averaged over horizons
    /// (no clamping needed here: forecasts stay inside the range), so training minimises
    /// what is reported.
    #[test]
    fn loss_is_the_protocol_mse() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let trajs: Vec<Trajectory> = (0..2)
            .map(|id| Trajectory {
                id,
                obs: (0..40).map(|t| (t as f64 * 0.3).sin() * 3.0).collect(),
                act: (0..40).map(|_| rng.random_range(-1.0..1.0)).collect(),
                first_line: 0,
            })
            .collect();
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let cfg = GruConfig {
            hidden: vec![4],
            max_epochs: 0,
            ..GruConfig::default()
        };
        let g = Gru::fit(&refs[..1], &refs[1..], 1, 1, 3, &cfg);
        let seqs = Gru::sequences(&g.std, &refs[..1], 1);
        let w = loss_weights(&g.std, seqs.iter().map(|s| s.len), 3, BURN_IN);
        let seq_refs: Vec<&Sequence> = seqs.iter().collect();
        let (loss, _) = batch_loss_grad(&g.params, g.shape, &seq_refs, 3, BURN_IN, &w, false);
        let mut p = Protocol::from_training(&refs[..1], 1, 3);
        p.obs_min = vec![-1e9];
        p.obs_max = vec![1e9];
        let mse = p.mse(&g, &refs[..1]).unwrap();
        let mean = mse.iter().sum::<f64>() / 3.0;
        assert!(
            (loss - mean).abs() < 1e-12 * mean.max(1.0),
            "{loss} vs {mean}"
        );
    }

    /// Training lowers the validation loss well below that of the untrained network on a
    /// small driven oscillator.
    #[test]
    fn training_learns_a_driven_oscillator() {
        let trajs = crate::eval::baselines::driven(13, 5, 60, 1.0, |_, act| {
            let (mut p, mut v) = (0.0f64, 0.0f64);
            act.iter()
                .map(|a| {
                    (p, v) = (p + 0.2 * v, 0.9 * v - 0.3 * p + 0.4 * a);
                    p
                })
                .collect()
        });
        let refs: Vec<&Trajectory> = trajs.iter().collect();
        let untrained = GruConfig {
            hidden: vec![8],
            max_epochs: 0,
            ..GruConfig::default()
        };
        let before = Gru::fit(&refs[..4], &refs[4..], 1, 1, 3, &untrained);
        // Teacher-forced one-step loss (the default) and the k-step rollout loss.
        for train_horizon in [1, 0] {
            let trained = GruConfig {
                max_epochs: 200,
                train_horizon,
                ..untrained.clone()
            };
            let after = Gru::fit(&refs[..4], &refs[4..], 1, 1, 3, &trained);
            assert!(
                after.val_loss < 0.2 * before.val_loss,
                "training horizon {train_horizon}: {} → {}",
                before.val_loss,
                after.val_loss
            );
        }
    }
}
