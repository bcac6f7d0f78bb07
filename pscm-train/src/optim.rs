//! The optimiser shared by the refinement (docs/algorithm.md §7) and the GRU baseline: Adam (or
//! SGD) with decoupled weight decay over parameter blocks, global gradient-norm clipping, and
//! the step schedule of validation early stopping — after `patience` epochs without a new
//! best the best weights come back and the step is halved, and after `max_halvings` halvings
//! training stops.

use serde::{Deserialize, Serialize};

/// Adam's β1.
pub const BETA1: f64 = 0.9;
/// Adam's β2.
pub const BETA2: f64 = 0.999;
/// Adam's ε.
pub const EPSILON: f64 = 1e-8;

/// The update rule.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Optimizer {
    /// Adam (Kingma and Ba), β1 = 0.9, β2 = 0.999, ε = 1e-8.
    Adam,
    /// Plain stochastic gradient descent.
    Sgd,
}

/// ‖g‖₂ over every block of a gradient.
pub fn global_norm<'a>(blocks: impl IntoIterator<Item = &'a [f64]>) -> f64 {
    blocks
        .into_iter()
        .flat_map(|b| b.iter())
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt()
}

/// The factor that brings a gradient of norm `norm` within `clip_norm` (1 when it is within,
/// or when `clip_norm` is 0: no clipping).
pub fn clip_scale(norm: f64, clip_norm: f64) -> f64 {
    if clip_norm > 0.0 && norm > clip_norm {
        clip_norm / norm
    } else {
        1.0
    }
}

/// The optimiser's state: Adam's moment estimates and step count, over parameter blocks laid
/// end to end.
#[derive(Clone, Debug)]
pub struct Stepper {
    rule: Optimizer,
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl Stepper {
    /// A fresh optimiser for `n` parameters.
    pub fn new(rule: Optimizer, n: usize) -> Self {
        Stepper {
            rule,
            m: vec![0.0; n],
            v: vec![0.0; n],
            t: 0,
        }
    }

    /// Forgets the moments (after the best weights are restored).
    pub fn reset(&mut self) {
        self.m.iter_mut().for_each(|x| *x = 0.0);
        self.v.iter_mut().for_each(|x| *x = 0.0);
        self.t = 0;
    }

    /// One step: for each block b, `w ← w − decay_b·w` (decoupled weight decay, `decay_b`
    /// already multiplied by the step), then with `g = scale·grad`
    /// Adam: `m ← β1 m + (1−β1) g`, `v ← β2 v + (1−β2) g²`,
    /// `w ← w − lr·(m/(1−β1ᵗ)) / (√(v/(1−β2ᵗ)) + ε)`; SGD: `w ← w − lr·g`.
    pub fn step(
        &mut self,
        blocks: &mut [&mut [f64]],
        grads: &[&[f64]],
        lr: f64,
        scale: f64,
        decay: &[f64],
    ) {
        self.t += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.t), 1.0 - BETA2.powi(self.t));
        let mut at = 0;
        for (b, (w, g)) in blocks.iter_mut().zip(grads).enumerate() {
            let d = decay.get(b).copied().unwrap_or(0.0);
            let (m, v) = (&mut self.m[at..at + w.len()], &mut self.v[at..at + w.len()]);
            for i in 0..w.len() {
                w[i] -= d * w[i];
                let gi = g[i] * scale;
                match self.rule {
                    Optimizer::Sgd => w[i] -= lr * gi,
                    Optimizer::Adam => {
                        m[i] = BETA1 * m[i] + (1.0 - BETA1) * gi;
                        v[i] = BETA2 * v[i] + (1.0 - BETA2) * gi * gi;
                        w[i] -= lr * (m[i] / c1) / ((v[i] / c2).sqrt() + EPSILON);
                    }
                }
            }
            at += w.len();
        }
    }
}

/// What the schedule says after an epoch without a new best.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    /// Keep going at the same step.
    Continue,
    /// Restore the best weights and go on at the halved step ([`Schedule::lr`]).
    Halve,
    /// Restore the best weights and stop: the step was halved `max_halvings` times already.
    Stop,
}

/// The step size and the early-stopping counters.
#[derive(Clone, Debug)]
pub struct Schedule {
    /// The current step size.
    pub lr: f64,
    patience: usize,
    max_halvings: usize,
    stale: usize,
    /// Halvings so far.
    pub halvings: usize,
}

impl Schedule {
    /// Starts at step `lr`; halves after `patience` epochs without a new best (at least 1).
    pub fn new(lr: f64, patience: usize, max_halvings: usize) -> Self {
        Schedule {
            lr,
            patience: patience.max(1),
            max_halvings,
            stale: 0,
            halvings: 0,
        }
    }

    /// An epoch reached a new best.
    pub fn improved(&mut self) {
        self.stale = 0;
    }

    /// An epoch did not: the `patience`-th in a row (or a `diverged` one, at once) halves the
    /// step, and a halving beyond `max_halvings` stops.
    pub fn stale(&mut self, diverged: bool) -> Verdict {
        if !diverged && self.stale + 1 < self.patience {
            self.stale += 1;
            return Verdict::Continue;
        }
        self.stale = 0;
        self.halvings += 1;
        if self.halvings > self.max_halvings {
            return Verdict::Stop;
        }
        self.lr *= 0.5;
        Verdict::Halve
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_first_step_moves_each_weight_by_the_step_against_its_gradient_sign() {
        let mut w = vec![1.0, -2.0, 0.5];
        let g = [0.3, -4.0, 0.0];
        let mut opt = Stepper::new(Optimizer::Adam, 3);
        let (a, b) = w.split_at_mut(2);
        opt.step(&mut [a, b], &[&g[..2], &g[2..]], 0.1, 1.0, &[0.0]);
        // m̂ = g, v̂ = g²: the update is lr·g/(|g| + ε) ≈ lr·sign(g).
        assert!(
            (w[0] - 0.9).abs() < 1e-6 && (w[1] + 1.9).abs() < 1e-6,
            "{w:?}"
        );
        let mut w = [2.0];
        let mut sgd = Stepper::new(Optimizer::Sgd, 1);
        sgd.step(&mut [&mut w[..]], &[&[1.0]], 0.5, 0.5, &[0.1]);
        // decay: 2 − 0.1·2 = 1.8; then 1.8 − 0.5·(0.5·1) = 1.55.
        assert!((w[0] - 1.55).abs() < 1e-15);
        assert_eq!(clip_scale(20.0, 10.0), 0.5);
        assert_eq!(clip_scale(5.0, 10.0), 1.0);
        assert_eq!(clip_scale(5.0, 0.0), 1.0);
        assert_eq!(global_norm([&[3.0][..], &[4.0][..]]), 5.0);
    }

    #[test]
    fn the_schedule_halves_after_patience_and_stops_after_max_halvings() {
        let mut s = Schedule::new(1.0, 3, 1);
        assert_eq!(s.stale(false), Verdict::Continue);
        assert_eq!(s.stale(false), Verdict::Continue);
        assert_eq!(s.stale(false), Verdict::Halve);
        assert_eq!(s.lr, 0.5);
        s.improved();
        assert_eq!(s.stale(false), Verdict::Continue);
        assert_eq!(s.stale(true), Verdict::Stop);
    }
}
