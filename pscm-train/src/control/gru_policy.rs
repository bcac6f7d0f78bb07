//! The GRU baseline policy: a GRU cell over the normalised per-step input x̃_t (latest
//! observation, previous action), then the same Gaussian head as RPSP's policy on its
//! hidden state:
//!
//! `r = σ(W_r x̃ + U_r h + b_r)`, `z = σ(W_z x̃ + U_z h + b_z)`,
//! `n = tanh(W_n x̃ + b_n + r ⊙ (U_n h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`, `μ_t = head(h')`.
//!
//! θ = [the cell's parameters in [`GruCell`]'s layout, W (3H×n_in: r, z, n), U (3H×H),
//! b (3H), b_hn (H); then the head's θ (its ℓ last)]. The cell is [`crate::gru`]'s, the GRU
//! forecaster's too. The means of a batch run along each episode from h = 0; `jvp` (forward
//! mode through time) and `vjp` (back-propagation through time) chain the cell's derivatives
//! with the head's, and are checked against finite differences.

use super::distributions::Differentiable;
use super::policy::MlpPolicy;
use super::rollout::Actor;
use crate::gru::{CellTape, GruCell};
use serde::{Deserialize, Serialize};
use std::ops::Range;

/// A recurrent Gaussian policy.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(from = "GruRecord")]
pub struct GruPolicy {
    /// Input dimension.
    pub n_in: usize,
    /// Cell size H.
    pub hidden: usize,
    /// Input offset.
    pub in_mean: Vec<f64>,
    /// Input scale.
    pub in_scale: Vec<f64>,
    /// The cell's parameters (the head's follow in [`GruPolicy::params`]).
    pub cell: Vec<f64>,
    /// The head over h.
    pub head: MlpPolicy,
    /// The memory while acting.
    #[serde(skip)]
    h: Vec<f64>,
    /// θ laid end to end (cell, then head), kept in step with `cell` and `head.theta`.
    #[serde(skip)]
    flat: Vec<f64>,
}

/// The stored fields of a [`GruPolicy`]; loading rebuilds the rest.
#[derive(Deserialize)]
struct GruRecord {
    n_in: usize,
    hidden: usize,
    in_mean: Vec<f64>,
    in_scale: Vec<f64>,
    cell: Vec<f64>,
    head: MlpPolicy,
}

impl From<GruRecord> for GruPolicy {
    fn from(r: GruRecord) -> GruPolicy {
        let mut p = GruPolicy {
            n_in: r.n_in,
            hidden: r.hidden,
            in_mean: r.in_mean,
            in_scale: r.in_scale,
            cell: r.cell,
            head: r.head,
            h: Vec::new(),
            flat: Vec::new(),
        };
        p.sync_flat();
        p
    }
}

impl GruPolicy {
    /// A policy with W, U ~ N(0, 1/fan-in) by `draw`, zero biases, and a fresh head
    /// (zero output layer, ℓ = 0).
    pub fn new(
        n_in: usize,
        hidden: usize,
        head_hidden: usize,
        n_out: usize,
        in_mean: Vec<f64>,
        in_scale: Vec<f64>,
        draw: &mut impl FnMut() -> f64,
    ) -> GruPolicy {
        let mut cell = vec![0.0; Self::cell_len(n_in, hidden)];
        let (sw, su) = ((1.0 / n_in as f64).sqrt(), (1.0 / hidden as f64).sqrt());
        for w in &mut cell[..3 * hidden * n_in] {
            *w = sw * draw();
        }
        for u in &mut cell[3 * hidden * n_in..3 * hidden * (n_in + hidden)] {
            *u = su * draw();
        }
        let head = MlpPolicy::new(
            hidden,
            head_hidden,
            n_out,
            vec![0.0; hidden],
            vec![1.0; hidden],
            &mut *draw,
        );
        let mut p = GruPolicy {
            n_in,
            hidden,
            in_mean,
            in_scale,
            cell,
            head,
            h: vec![0.0; hidden],
            flat: Vec::new(),
        };
        p.sync_flat();
        p
    }

    /// Length of the cell's parameters: W (3H × n_in), U (3H × H), b (3H) and b_hn (H).
    pub fn cell_len(n_in: usize, hidden: usize) -> usize {
        GruCell { n_in, hidden }.len()
    }

    /// Checks a policy read from a file against its declared shape (the cell's vectors, and
    /// the head over h as [`MlpPolicy::check_shape`] does); `field` prefixes the names.
    pub fn check_shape(&self, field: &str) -> Result<(), String> {
        use super::policy::check_vector;
        if self.n_in == 0 || self.hidden == 0 {
            return Err(format!(
                "{field}: n_in and hidden must be at least 1, found {} and {}",
                self.n_in, self.hidden
            ));
        }
        check_vector(&format!("{field}.in_mean"), &self.in_mean, self.n_in)?;
        check_vector(&format!("{field}.in_scale"), &self.in_scale, self.n_in)?;
        if let Some(i) = self.in_scale.iter().position(|&s| s <= 0.0) {
            return Err(format!(
                "{field}.in_scale[{i}] is {}, expected a positive scale",
                super::policy::shown(self.in_scale[i])
            ));
        }
        check_vector(
            &format!("{field}.cell"),
            &self.cell,
            Self::cell_len(self.n_in, self.hidden),
        )
        .map_err(|e| {
            format!(
                "{e} (3H·n_in + 3H² + 4H with n_in = {}, H = {})",
                self.n_in, self.hidden
            )
        })?;
        if self.head.n_in != self.hidden {
            return Err(format!(
                "{field}.head.n_in is {}, expected the cell size {}",
                self.head.n_in, self.hidden
            ));
        }
        self.head.check_shape(&format!("{field}.head"))
    }

    fn sync_flat(&mut self) {
        self.flat.clear();
        self.flat.extend_from_slice(&self.cell);
        self.flat.extend_from_slice(&self.head.theta);
        self.h.resize(self.hidden, 0.0);
    }

    /// θ (cell, then head).
    pub fn params(&self) -> &[f64] {
        &self.flat
    }

    /// Replaces θ.
    pub fn set_params(&mut self, theta: &[f64]) {
        let n = self.cell.len();
        self.cell.copy_from_slice(&theta[..n]);
        self.head.theta.copy_from_slice(&theta[n..]);
        self.sync_flat();
    }

    /// Where ℓ sits in θ.
    pub fn log_std_range(&self) -> Range<usize> {
        let r = self.head.log_std_range();
        r.start + self.cell.len()..r.end + self.cell.len()
    }

    /// The cell's sizes.
    fn shape(&self) -> GruCell {
        GruCell {
            n_in: self.n_in,
            hidden: self.hidden,
        }
    }

    /// One cell step with parameters `cell` from h on the raw input x (normalised here).
    fn step(&self, cell: &[f64], x_raw: &[f64], h: &[f64]) -> CellTape {
        let x: Vec<f64> = (0..self.n_in)
            .map(|i| (x_raw[i] - self.in_mean[i]) / self.in_scale[i])
            .collect();
        self.shape().forward_tape(cell, &x, h)
    }

    /// μ for every step of the episodes of `inputs` under θ = `theta`.
    fn means(&self, theta: &[f64], inputs: &[f64], episodes: &[Range<usize>], out: &mut [f64]) {
        let nc = self.cell.len();
        let d = self.head.n_out;
        let (cell, head) = theta.split_at(nc);
        for e in episodes {
            let mut h = vec![0.0; self.hidden];
            for t in e.clone() {
                let tape = self.step(cell, &inputs[t * self.n_in..(t + 1) * self.n_in], &h);
                self.head
                    .mean_with(head, &tape.out, &mut out[t * d..(t + 1) * d]);
                h = tape.out;
            }
        }
    }

    fn jvp(&self, inputs: &[f64], episodes: &[Range<usize>], v: &[f64], out: &mut [f64]) {
        let (hn, ni) = (self.hidden, self.n_in);
        let d = self.head.n_out;
        let (v_cell, v_head) = v.split_at(self.cell.len());
        for e in episodes {
            let (mut h, mut hd) = (vec![0.0; hn], vec![0.0; hn]);
            for t in e.clone() {
                let tp = self.step(&self.cell, &inputs[t * ni..(t + 1) * ni], &h);
                let mut hd_new = vec![0.0; hn];
                self.shape().jvp(&self.cell, &tp, v_cell, &hd, &mut hd_new);
                self.head.mean_jvp_with_input(
                    &tp.out,
                    Some(&hd_new),
                    v_head,
                    &mut out[t * d..(t + 1) * d],
                );
                h = tp.out;
                hd = hd_new;
            }
        }
    }

    fn vjp(&self, inputs: &[f64], episodes: &[Range<usize>], u: &[f64], grad: &mut [f64]) {
        let (hn, ni) = (self.hidden, self.n_in);
        let d = self.head.n_out;
        let nc = self.cell.len();
        for e in episodes {
            let mut tapes = Vec::with_capacity(e.len());
            let mut h = vec![0.0; hn];
            for t in e.clone() {
                let tp = self.step(&self.cell, &inputs[t * ni..(t + 1) * ni], &h);
                h.clone_from(&tp.out);
                tapes.push(tp);
            }
            let mut carry = vec![0.0; hn];
            for (tp, t) in tapes.iter().zip(e.clone()).rev() {
                let mut gh = carry.clone();
                let (gc, ghead) = grad.split_at_mut(nc);
                self.head.mean_vjp_with_input(
                    &tp.out,
                    &u[t * d..(t + 1) * d],
                    ghead,
                    Some(&mut gh),
                );
                let mut g_prev = vec![0.0; hn];
                self.shape()
                    .backward(&self.cell, tp, &gh, gc, &mut g_prev, None);
                carry = g_prev;
            }
        }
    }

    /// This policy over a recorded batch, for TRPO.
    pub fn over_batch<'a>(
        &'a mut self,
        inputs: &'a [f64],
        episodes: &'a [Range<usize>],
    ) -> OverBatch<'a> {
        OverBatch {
            policy: self,
            inputs,
            episodes,
        }
    }
}

impl Actor for GruPolicy {
    fn begin(&mut self) {
        self.h.iter_mut().for_each(|x| *x = 0.0);
    }
    fn act_mean(&mut self, x: &[f64], mean: &mut [f64]) {
        let tape = self.step(&self.cell, x, &self.h);
        self.head.mean(&tape.out, mean);
        self.h = tape.out;
    }
    fn log_std(&self) -> &[f64] {
        self.head.log_std()
    }
}

/// A [`GruPolicy`] over a batch of episodes.
pub struct OverBatch<'a> {
    policy: &'a mut GruPolicy,
    inputs: &'a [f64],
    episodes: &'a [Range<usize>],
}

impl Differentiable for OverBatch<'_> {
    fn params(&self) -> &[f64] {
        self.policy.params()
    }
    fn set_params(&mut self, theta: &[f64]) {
        self.policy.set_params(theta);
    }
    fn log_std_range(&self) -> Range<usize> {
        self.policy.log_std_range()
    }
    fn act_dim(&self) -> usize {
        self.policy.head.n_out
    }
    fn samples(&self) -> usize {
        self.inputs.len() / self.policy.n_in
    }
    fn batch_means(&self, theta: &[f64], out: &mut [f64]) {
        self.policy.means(theta, self.inputs, self.episodes, out);
    }
    fn batch_jvp(&self, v: &[f64], out: &mut [f64]) {
        self.policy.jvp(self.inputs, self.episodes, v, out);
    }
    fn batch_vjp(&self, u: &[f64], grad: &mut [f64]) {
        self.policy.vjp(self.inputs, self.episodes, u, grad);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn jvp_and_bptt_match_finite_differences_and_each_other() {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut draw = || rng.random_range(-1.0..1.0);
        let mut p = GruPolicy::new(
            3,
            4,
            5,
            2,
            vec![0.1, 0.0, -0.2],
            vec![1.0, 2.0, 0.5],
            &mut draw,
        );
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let theta: Vec<f64> = (0..p.params().len())
            .map(|_| rng.random_range(-0.8..0.8))
            .collect();
        p.set_params(&theta);
        let inputs: Vec<f64> = (0..9 * 3).map(|_| rng.random_range(-2.0..2.0)).collect();
        let episodes = [0..5, 5..9];
        let v: Vec<f64> = (0..theta.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let b = p.over_batch(&inputs, &episodes);
        let (mut jv, mut mp, mut mm) = (vec![0.0; 18], vec![0.0; 18], vec![0.0; 18]);
        b.batch_jvp(&v, &mut jv);
        let eps = 1e-6;
        let plus: Vec<f64> = theta.iter().zip(&v).map(|(t, v)| t + eps * v).collect();
        let minus: Vec<f64> = theta.iter().zip(&v).map(|(t, v)| t - eps * v).collect();
        b.batch_means(&plus, &mut mp);
        b.batch_means(&minus, &mut mm);
        for i in 0..18 {
            let fd = (mp[i] - mm[i]) / (2.0 * eps);
            assert!(
                (fd - jv[i]).abs() < 1e-7 * (1.0 + fd.abs()),
                "{i}: {fd} vs {}",
                jv[i]
            );
        }
        let u: Vec<f64> = (0..18).map(|_| rng.random_range(-1.0..1.0)).collect();
        let mut g = vec![0.0; theta.len()];
        b.batch_vjp(&u, &mut g);
        let lhs: f64 = u.iter().zip(&jv).map(|(a, b)| a * b).sum();
        let rhs: f64 = g.iter().zip(&v).map(|(a, b)| a * b).sum();
        assert!(
            (lhs - rhs).abs() < 1e-9 * (1.0 + lhs.abs()),
            "{lhs} vs {rhs}"
        );
    }

    #[test]
    fn acting_step_by_step_gives_the_batch_means() {
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let mut draw = || rng.random_range(-1.0..1.0);
        let mut p = GruPolicy::new(2, 3, 4, 1, vec![0.0; 2], vec![1.0; 2], &mut draw);
        let theta: Vec<f64> = p.params().iter().map(|t| t + 0.3).collect();
        p.set_params(&theta);
        let inputs = [0.5, -1.0, 0.2, 0.3, -0.7, 1.1];
        let mut batch = [0.0; 3];
        let whole = std::iter::once(0..3).collect::<Vec<_>>();
        p.over_batch(&inputs, &whole)
            .batch_means(&theta, &mut batch);
        // A stored and reloaded policy acts the same, to the bit.
        let mut back: GruPolicy =
            serde_json::from_str(&serde_json::to_string(&p).unwrap()).unwrap();
        assert_eq!(back.params(), p.params());
        for q in [&mut p, &mut back] {
            q.begin();
            for t in 0..3 {
                let mut m = [0.0];
                q.act_mean(&inputs[t * 2..t * 2 + 2], &mut m);
                assert_eq!(m[0], batch[t]);
            }
        }
    }
}
