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

use super::selection_sets;
use crate::data::Trajectory;
use crate::eval::protocol::{EvalError, Forecaster};
use crate::fit::config::BURN_IN;
use crate::fit::windows::Standardizer;
use crate::gru::{CellTape as Tape, GruCell, axpy, dot};
use crate::optim::{Optimizer, Schedule, Stepper, Verdict, clip_scale, global_norm};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Training settings of the GRU baseline.
#[derive(Clone, Debug)]
pub struct GruConfig {
    /// Hidden sizes tried; the one with the best validation loss is kept.
    pub hidden: Vec<usize>,
    /// Epochs at most (one pass over the training trajectories each).
    pub max_epochs: usize,
    /// Initial Adam step size.
    pub learning_rate: f64,
    /// Trajectories per gradient step.
    pub batch: usize,
    /// Epochs without a better validation loss before the step is halved (best weights
    /// restored).
    pub patience: usize,
    /// Stop after this many halvings.
    pub max_halvings: usize,
    /// Global gradient-norm clip.
    pub clip_norm: f64,
    /// What the readout forecasts: the observation, its change from the fed observation
    /// (`ô = x_o + V h' + v`), or whichever of the two scores better on validation.
    pub readout: Readout,
    /// Horizon of the training loss: 1 trains on one-step predictions from the observed
    /// history (teacher forcing), k (or 0) on the protocol's k-step rollouts. Validation (early
    /// stopping, the hidden size) always scores the k-step protocol MSE.
    pub train_horizon: usize,
    /// Seed of the initial weights and of the batch order.
    pub seed: u64,
}

impl Default for GruConfig {
    /// 64 units, the observation forecast directly, a teacher-forced one-step training loss,
    /// Adam at 3e-3 with patience 400 over at most 6,000 epochs. On synth (train 0-9, val 10-14,
    /// test 15-24) this scores 0.00004 / 0.0035 at h = 1 / 10, against 0.0030 / 0.0406 for the
    /// earlier default (8, 16 or 32 units, the change from the fed observation, the k-step
    /// rollout loss, 400 epochs at 1e-2, patience 20).
    fn default() -> Self {
        GruConfig {
            hidden: vec![64],
            max_epochs: 6000,
            learning_rate: 3e-3,
            batch: 2,
            patience: 400,
            max_halvings: 4,
            clip_norm: 1.0,
            readout: Readout::Choose,
            train_horizon: 1,
            seed: 0,
        }
    }
}

/// The readout form of the GRU baseline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Readout {
    /// `ô = V h' + v`: the observation itself.
    Observation,
    /// `ô = x_o + V h' + v`: the change from the observation fed to the cell.
    Change,
    /// Both trained; the one of lower k-step validation MSE kept (synth, seed 0: the
    /// observation, h = 10 0.0035 against 0.0418; swimmer: the change, 0.87 against 2.08).
    Choose,
}

impl Readout {
    /// The `residual` flags to train.
    fn forms(self) -> &'static [bool] {
        match self {
            Readout::Observation => &[false],
            Readout::Change => &[true],
            Readout::Choose => &[false, true],
        }
    }
}

impl GruConfig {
    /// Checks every setting; the error names the first one out of range, in words.
    pub fn check(&self) -> Result<(), String> {
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!(
                "--gru-hidden {:?}: every hidden size must be at least 1",
                self.hidden
            ));
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return Err(format!(
                "--gru-learning-rate {}: must be a positive finite number",
                self.learning_rate
            ));
        }
        if !(self.clip_norm >= 0.0 && self.clip_norm.is_finite()) {
            return Err(format!(
                "GRU clip norm {}: must be finite and ≥ 0",
                self.clip_norm
            ));
        }
        if self.max_epochs == 0 || self.batch == 0 {
            return Err("--gru-epochs and --gru-batch must be at least 1".into());
        }
        Ok(())
    }
}

/// Architecture of one GRU: hidden h, input i = d_o + d_a, output o = d_o, and whether the
/// readout adds the observation the cell was fed (`ô = x_o + V h' + v`, predicting the change).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Shape {
    h: usize,
    i: usize,
    o: usize,
    residual: bool,
}

impl Shape {
    /// The cell: input i, hidden h.
    fn cell(self) -> GruCell {
        GruCell {
            n_in: self.i,
            hidden: self.h,
        }
    }

    /// Parameters: the cell's (W, U, b, b_hn in [`GruCell`]'s layout), then V (o×h), v (o).
    fn len(self) -> usize {
        self.cell().len() + self.o * self.h + self.o
    }
}

/// The parameter blocks of a flat parameter (or gradient) vector: the cell's, and the
/// readout's V (row-major) and v.
struct Blocks<T> {
    cell: T,
    v: T,
    bv: T,
}

fn blocks(p: &[f64], s: Shape) -> Blocks<&[f64]> {
    let (cell, rest) = p.split_at(s.cell().len());
    let (v, bv) = rest.split_at(s.o * s.h);
    Blocks { cell, v, bv }
}

fn blocks_mut(p: &mut [f64], s: Shape) -> Blocks<&mut [f64]> {
    let (cell, rest) = p.split_at_mut(s.cell().len());
    let (v, bv) = rest.split_at_mut(s.o * s.h);
    Blocks { cell, v, bv }
}

/// One cell step from `h` on input `x`, with its tape.
fn cell(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64]) -> Tape {
    s.cell().forward_tape(p.cell, x, h)
}

/// One cell step from `h` on input `x` into `out`, keeping nothing for a backward pass (the
/// bits of [`cell`]).
fn cell_forward(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64], out: &mut [f64]) {
    s.cell().forward(p.cell, x, h, out);
}

/// [`readout`] from the cell input `x` and output `h` into `pred`.
fn readout_into(p: &Blocks<&[f64]>, s: Shape, x: &[f64], h: &[f64], pred: &mut [f64]) {
    for c in 0..s.o {
        let base = if s.residual { x[c] } else { 0.0 };
        pred[c] = base + p.bv[c] + dot(&p.v[c * s.h..(c + 1) * s.h], h);
    }
}

/// Every window's forecasts without tapes: `visit(i, j, ô)` for the windows i of
/// [`windows`] and horizons j < k, the same values (bits) as [`rollout`] gives.
fn forecast_windows(
    p: &Blocks<&[f64]>,
    s: Shape,
    seq: &Sequence,
    k: usize,
    burn_in: usize,
    visit: &mut dyn FnMut(usize, usize, &[f64]),
) {
    let (d_o, d_a) = (s.o, s.i - s.o);
    // The filter chain: x_t and h_{t+1} of every step.
    let mut xs = vec![0.0; seq.len * s.i];
    let mut hs = vec![0.0; (seq.len + 1) * s.h];
    for t in 0..seq.len {
        let x = &mut xs[t * s.i..(t + 1) * s.i];
        if t > 0 {
            x[..d_o].copy_from_slice(&seq.o[(t - 1) * d_o..t * d_o]);
        }
        x[d_o..].copy_from_slice(&seq.a[t * d_a..(t + 1) * d_a]);
        let (before, after) = hs.split_at_mut((t + 1) * s.h);
        cell_forward(p, s, x, &before[t * s.h..], &mut after[..s.h]);
    }
    let (mut x, mut pred) = (vec![0.0; s.i], vec![0.0; d_o]);
    let (mut h, mut h_next) = (vec![0.0; s.h], vec![0.0; s.h]);
    for i in windows(seq.len, k, burn_in) {
        h.copy_from_slice(&hs[(i + 1) * s.h..(i + 2) * s.h]);
        readout_into(p, s, &xs[i * s.i..(i + 1) * s.i], &h, &mut pred);
        visit(i, 0, &pred);
        for j in 1..k {
            x[..d_o].copy_from_slice(&pred);
            x[d_o..].copy_from_slice(&seq.a[(i + j) * d_a..(i + j + 1) * d_a]);
            cell_forward(p, s, &x, &h, &mut h_next);
            std::mem::swap(&mut h, &mut h_next);
            readout_into(p, s, &x, &h, &mut pred);
            visit(i, j, &pred);
        }
    }
}

/// Back-propagates `dout` (∂L/∂h') through one cell: accumulates the parameter gradient in
/// `g`, returns (∂L/∂h, ∂L/∂x) (∂L/∂x empty unless `want_dx`).
fn cell_backward(
    p: &Blocks<&[f64]>,
    g: &mut Blocks<&mut [f64]>,
    s: Shape,
    t: &Tape,
    dout: &[f64],
    want_dx: bool,
) -> (Vec<f64>, Vec<f64>) {
    let mut dh = vec![0.0; s.h];
    let mut dx = vec![0.0; if want_dx { s.i } else { 0 }];
    let g_x = want_dx.then_some(&mut dx[..]);
    s.cell().backward(p.cell, t, dout, g.cell, &mut dh, g_x);
    (dh, dx)
}

/// `ô = V h' + v`, plus the fed observation `x_o` in residual mode; `t` is the tape of the
/// cell that produced h'.
fn readout(p: &Blocks<&[f64]>, s: Shape, t: &Tape) -> Vec<f64> {
    (0..s.o)
        .map(|c| {
            let base = if s.residual { t.x[c] } else { 0.0 };
            base + p.bv[c] + dot(&p.v[c * s.h..(c + 1) * s.h], &t.out)
        })
        .collect()
}

/// A trajectory in standardised units with the loss weight of each coordinate.
struct Sequence {
    o: Vec<f64>,
    a: Vec<f64>,
    len: usize,
}

/// The main (filtering) chain over a sequence: tapes of every step.
fn filter_chain(p: &Blocks<&[f64]>, s: Shape, seq: &Sequence) -> Vec<Tape> {
    let d_o = s.o;
    let d_a = s.i - s.o;
    let mut tapes: Vec<Tape> = Vec::with_capacity(seq.len);
    let mut x = vec![0.0; s.i];
    for t in 0..seq.len {
        if t > 0 {
            x[..d_o].copy_from_slice(&seq.o[(t - 1) * d_o..t * d_o]);
        }
        x[d_o..].copy_from_slice(&seq.a[t * d_a..(t + 1) * d_a]);
        let h = tapes
            .last()
            .map(|t| t.out.clone())
            .unwrap_or(vec![0.0; s.h]);
        tapes.push(cell(p, s, &x, &h));
    }
    tapes
}

/// The rollout of the window at i: forecasts of horizons 1..k and the tapes of horizons 2..k.
fn rollout(
    p: &Blocks<&[f64]>,
    s: Shape,
    seq: &Sequence,
    chain: &[Tape],
    i: usize,
    k: usize,
) -> (Vec<Vec<f64>>, Vec<Tape>) {
    let d_a = s.i - s.o;
    let mut preds = vec![readout(p, s, &chain[i])];
    let mut tapes: Vec<Tape> = Vec::with_capacity(k.saturating_sub(1));
    for j in 1..k {
        let mut x = preds[j - 1].clone();
        x.extend_from_slice(&seq.a[(i + j) * d_a..(i + j + 1) * d_a]);
        let h = tapes
            .last()
            .map(|t| &t.out)
            .unwrap_or(&chain[i].out)
            .clone();
        let t = cell(p, s, &x, &h);
        preds.push(readout(p, s, &t));
        tapes.push(t);
    }
    (preds, tapes)
}

/// Windows of a sequence that carry loss.
fn windows(len: usize, k: usize, burn_in: usize) -> std::ops::RangeInclusive<usize> {
    burn_in..=len.saturating_sub(k)
}

/// Sum of the weighted squared errors of one sequence and its gradient (added to `grad`).
/// `weight[c]` is the raw-unit scale² of coordinate c divided by the loss's normaliser.
fn sequence_loss_grad(
    params: &[f64],
    s: Shape,
    seq: &Sequence,
    k: usize,
    burn_in: usize,
    weight: &[f64],
    grad: Option<&mut [f64]>,
) -> f64 {
    let p = blocks(params, s);
    let d_o = s.o;
    let mut loss = 0.0;
    let Some(grad) = grad else {
        forecast_windows(&p, s, seq, k, burn_in, &mut |i, j, pred| {
            for c in 0..d_o {
                loss += weight[c] * (pred[c] - seq.o[(i + j) * d_o + c]).powi(2);
            }
        });
        return loss;
    };
    let chain = filter_chain(&p, s, seq);
    let mut g = blocks_mut(grad, s);
    // ∂L/∂h_{t+1} of the filter chain, collected from the rollouts.
    let mut dchain = vec![vec![0.0; s.h]; seq.len];
    for i in windows(seq.len, k, burn_in) {
        let (preds, tapes) = rollout(&p, s, seq, &chain, i, k);
        // ∂L/∂ô_j: the error term, plus what feeding ô_j into step j+1 contributes.
        let mut dpred: Vec<Vec<f64>> = preds
            .iter()
            .enumerate()
            .map(|(j, pred)| {
                (0..d_o)
                    .map(|c| {
                        let e = pred[c] - seq.o[(i + j) * d_o + c];
                        loss += weight[c] * (e * e); // as the forward-only loss rounds it
                        2.0 * weight[c] * e
                    })
                    .collect()
            })
            .collect();
        let mut dh = vec![0.0; s.h];
        for j in (0..k).rev() {
            let h = if j == 0 {
                &chain[i].out
            } else {
                &tapes[j - 1].out
            };
            // ô_j = V h + v
            for c in 0..d_o {
                axpy(&mut g.v[c * s.h..(c + 1) * s.h], dpred[j][c], h);
                g.bv[c] += dpred[j][c];
                axpy(&mut dh, dpred[j][c], &p.v[c * s.h..(c + 1) * s.h]);
            }
            if j > 0 {
                let (dprev, dx) = cell_backward(&p, &mut g, s, &tapes[j - 1], &dh, true);
                axpy(&mut dpred[j - 1], 1.0, &dx[..d_o]);
                if s.residual {
                    // ô_j = ô_{j−1} + …: the skip path.
                    let skip = dpred[j].clone();
                    axpy(&mut dpred[j - 1], 1.0, &skip);
                }
                dh = dprev;
            }
        }
        axpy(&mut dchain[i], 1.0, &dh);
    }
    // The filter chain, backwards: h_{t+1} = cell(h_t, x_t).
    let mut carry = vec![0.0; s.h];
    for t in (0..seq.len).rev() {
        axpy(&mut carry, 1.0, &dchain[t]);
        let (dprev, _) = cell_backward(&p, &mut g, s, &chain[t], &carry, false);
        carry = dprev;
    }
    loss
}

/// Loss (and gradient when `grad` is given) over several sequences, each in its own thread
/// slot; per-sequence results are summed in sequence order, so the bits do not depend on
/// the number of threads.
fn batch_loss_grad(
    params: &[f64],
    s: Shape,
    seqs: &[&Sequence],
    k: usize,
    burn_in: usize,
    weight: &[f64],
    want_grad: bool,
) -> (f64, Vec<f64>) {
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
        .clamp(1, seqs.len().max(1));
    let per = seqs.len().div_ceil(threads).max(1);
    let results: Vec<(f64, Vec<f64>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = seqs
            .chunks(per)
            .map(|chunk| {
                scope.spawn(move || {
                    chunk
                        .iter()
                        .map(|seq| {
                            let mut g = vec![0.0; if want_grad { s.len() } else { 0 }];
                            let l = sequence_loss_grad(
                                params,
                                s,
                                seq,
                                k,
                                burn_in,
                                weight,
                                want_grad.then_some(&mut g[..]),
                            );
                            (l, g)
                        })
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_default())
            .collect()
    });
    let mut grad = vec![0.0; if want_grad { s.len() } else { 0 }];
    let mut loss = 0.0;
    for (l, g) in results {
        loss += l;
        axpy(&mut grad, 1.0, &g);
    }
    (loss, grad)
}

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

/// The loss weights of coordinates: scale² / (windows · k), so that the sum over a set is its
/// mean squared error in raw units, per horizon.
fn loss_weights(
    std: &Standardizer,
    lens: impl Iterator<Item = usize>,
    k: usize,
    burn_in: usize,
) -> Vec<f64> {
    let windows: usize = lens.map(|len| windows(len, k, burn_in).count()).sum();
    let norm = (windows.max(1) * k) as f64;
    std.obs_scale.iter().map(|s| s * s / norm).collect()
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

    fn random_sequence(rng: &mut ChaCha8Rng, len: usize, d_o: usize, d_a: usize) -> Sequence {
        Sequence {
            o: (0..len * d_o)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            a: (0..len * d_a)
                .map(|_| rng.random_range(-1.0..1.0))
                .collect(),
            len,
        }
    }

    /// The hand-written reverse mode against central finite differences, per parameter block.
    #[test]
    fn gradient_matches_finite_differences() {
        for residual in [false, true] {
            gradient_check(Shape {
                h: 5,
                i: 3,
                o: 2,
                residual,
            });
        }
    }

    /// The forward-only forecasts (validation, evaluation) are the taped rollout's, bit for
    /// bit, and the loss without a gradient is the loss with one.
    #[test]
    fn forward_only_forecasts_are_the_rollout_bits() {
        for residual in [false, true] {
            let s = Shape {
                h: 5,
                i: 3,
                o: 2,
                residual,
            };
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let seq = random_sequence(&mut rng, 16, 2, 1);
            let params: Vec<f64> = (0..s.len()).map(|_| rng.random_range(-0.8..0.8)).collect();
            let p = blocks(&params, s);
            let chain = filter_chain(&p, s, &seq);
            let (k, burn_in) = (4, 3);
            let mut n = 0;
            forecast_windows(&p, s, &seq, k, burn_in, &mut |i, j, pred| {
                let (preds, _) = rollout(&p, s, &seq, &chain, i, k);
                assert_eq!(pred, &preds[j][..], "window {i}, horizon {j}");
                n += 1;
            });
            assert_eq!(n, windows(16, k, burn_in).count() * k);
            let weight = [0.7, 1.3];
            let mut grad = vec![0.0; s.len()];
            let with = sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, Some(&mut grad));
            let without = sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, None);
            assert_eq!(with.to_bits(), without.to_bits());
        }
    }

    fn gradient_check(s: Shape) {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let seq = random_sequence(&mut rng, 14, 2, 1);
        let params: Vec<f64> = (0..s.len()).map(|_| rng.random_range(-0.8..0.8)).collect();
        let (k, burn_in, weight) = (4, 2, [0.7, 1.3]);
        let mut grad = vec![0.0; s.len()];
        sequence_loss_grad(&params, s, &seq, k, burn_in, &weight, Some(&mut grad));
        let eps = 1e-6;
        let numeric: Vec<f64> = (0..s.len())
            .map(|j| {
                let mut p = params.clone();
                p[j] += eps;
                let up = sequence_loss_grad(&p, s, &seq, k, burn_in, &weight, None);
                p[j] -= 2.0 * eps;
                let down = sequence_loss_grad(&p, s, &seq, k, burn_in, &weight, None);
                (up - down) / (2.0 * eps)
            })
            .collect();
        let names = ["cell", "V", "v"];
        let a = blocks(&grad, s);
        let n = blocks(&numeric, s);
        for (name, (ga, gn)) in names
            .iter()
            .zip([(a.cell, n.cell), (a.v, n.v), (a.bv, n.bv)])
        {
            let diff = ga.iter().zip(gn).map(|(x, y)| (x - y).powi(2)).sum::<f64>();
            let norm = gn.iter().map(|y| y * y).sum::<f64>();
            let rel = (diff / norm.max(1e-30)).sqrt();
            assert!(
                rel < 1e-6,
                "block {name} (residual {}): relative error {rel:.2e}",
                s.residual
            );
        }
    }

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
