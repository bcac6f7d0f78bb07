//! The GRU baseline policy: a GRU cell over the normalised per-step input x̃_t (latest
//! observation, previous action), then the same Gaussian head as RPSP's policy on its
//! hidden state:
//!
//! `r = σ(W_r x̃ + U_r h + b_r)`, `z = σ(W_z x̃ + U_z h + b_z)`,
//! `n = tanh(W_n x̃ + b_n + r ⊙ (U_n h + b_hn))`, `h' = (1 − z) ⊙ n + z ⊙ h`, `μ_t = head(h')`.
//!
//! θ = [W (3H×n_in: r, z, n), U (3H×H), b (3H), b_hn (H), head θ (its ℓ last)]. The means of
//! a batch run along each episode from h = 0; `jvp` (forward mode through time) and `vjp`
//! (back-propagation through time) are written by hand and checked against finite
//! differences.

use super::distributions::Differentiable;
use super::policy::MlpPolicy;
use super::rollout::Actor;
use serde::{Deserialize, Serialize};
use std::ops::Range;

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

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

/// One step's intermediates.
struct Tape {
    x: Vec<f64>,
    h: Vec<f64>,
    r: Vec<f64>,
    z: Vec<f64>,
    n: Vec<f64>,
    /// U_n h + b_hn.
    g: Vec<f64>,
    h_new: Vec<f64>,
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
        3 * hidden * n_in + 3 * hidden * hidden + 4 * hidden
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

    fn offsets(&self) -> [usize; 4] {
        let (h, n) = (self.hidden, self.n_in);
        [0, 3 * h * n, 3 * h * (n + h), 3 * h * (n + h) + 3 * h]
    }

    /// One cell step with parameters `cell` from h on the raw input x.
    fn step(&self, cell: &[f64], x_raw: &[f64], h: &[f64]) -> Tape {
        let (hn, ni) = (self.hidden, self.n_in);
        let [ow, ou, ob, obh] = self.offsets();
        let x: Vec<f64> = (0..ni)
            .map(|i| (x_raw[i] - self.in_mean[i]) / self.in_scale[i])
            .collect();
        let pre = |gate: usize, j: usize, with_u: bool| {
            let row = ow + (gate * hn + j) * ni;
            let mut s =
                cell[ob + gate * hn + j] + (0..ni).map(|i| cell[row + i] * x[i]).sum::<f64>();
            if with_u {
                let urow = ou + (gate * hn + j) * hn;
                s += (0..hn).map(|k| cell[urow + k] * h[k]).sum::<f64>();
            }
            s
        };
        let r: Vec<f64> = (0..hn).map(|j| sigmoid(pre(0, j, true))).collect();
        let z: Vec<f64> = (0..hn).map(|j| sigmoid(pre(1, j, true))).collect();
        let g: Vec<f64> = (0..hn)
            .map(|j| {
                let urow = ou + (2 * hn + j) * hn;
                cell[obh + j] + (0..hn).map(|k| cell[urow + k] * h[k]).sum::<f64>()
            })
            .collect();
        let n: Vec<f64> = (0..hn)
            .map(|j| (pre(2, j, false) + r[j] * g[j]).tanh())
            .collect();
        let h_new = (0..hn).map(|j| (1.0 - z[j]) * n[j] + z[j] * h[j]).collect();
        Tape {
            x,
            h: h.to_vec(),
            r,
            z,
            n,
            g,
            h_new,
        }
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
                    .mean_with(head, &tape.h_new, &mut out[t * d..(t + 1) * d]);
                h = tape.h_new;
            }
        }
    }

    fn jvp(&self, inputs: &[f64], episodes: &[Range<usize>], v: &[f64], out: &mut [f64]) {
        let (hn, ni) = (self.hidden, self.n_in);
        let [ow, ou, ob, obh] = self.offsets();
        let d = self.head.n_out;
        let v_head = &v[self.cell.len()..];
        let c = &self.cell;
        for e in episodes {
            let (mut h, mut hd) = (vec![0.0; hn], vec![0.0; hn]);
            for t in e.clone() {
                let tp = self.step(c, &inputs[t * ni..(t + 1) * ni], &h);
                // ȧ = V_W x̃ + V_U h + U ḣ + v_b for the r and z gates.
                let gate_dot = |gate: usize, j: usize, with_u: bool| {
                    let row = ow + (gate * hn + j) * ni;
                    let mut s =
                        v[ob + gate * hn + j] + (0..ni).map(|i| v[row + i] * tp.x[i]).sum::<f64>();
                    if with_u {
                        let urow = ou + (gate * hn + j) * hn;
                        s += (0..hn)
                            .map(|k| v[urow + k] * tp.h[k] + c[urow + k] * hd[k])
                            .sum::<f64>();
                    }
                    s
                };
                let mut hd_new = vec![0.0; hn];
                for j in 0..hn {
                    let rd = tp.r[j] * (1.0 - tp.r[j]) * gate_dot(0, j, true);
                    let zd = tp.z[j] * (1.0 - tp.z[j]) * gate_dot(1, j, true);
                    let urow = ou + (2 * hn + j) * hn;
                    let gd = v[obh + j]
                        + (0..hn)
                            .map(|k| v[urow + k] * tp.h[k] + c[urow + k] * hd[k])
                            .sum::<f64>();
                    let and = gate_dot(2, j, false) + rd * tp.g[j] + tp.r[j] * gd;
                    let nd = (1.0 - tp.n[j] * tp.n[j]) * and;
                    hd_new[j] = (1.0 - tp.z[j]) * nd + zd * (tp.h[j] - tp.n[j]) + tp.z[j] * hd[j];
                }
                self.head.mean_jvp_with_input(
                    &tp.h_new,
                    Some(&hd_new),
                    v_head,
                    &mut out[t * d..(t + 1) * d],
                );
                h = tp.h_new;
                hd = hd_new;
            }
        }
    }

    fn vjp(&self, inputs: &[f64], episodes: &[Range<usize>], u: &[f64], grad: &mut [f64]) {
        let (hn, ni) = (self.hidden, self.n_in);
        let [ow, ou, ob, obh] = self.offsets();
        let d = self.head.n_out;
        let nc = self.cell.len();
        let c = &self.cell;
        for e in episodes {
            let mut tapes = Vec::with_capacity(e.len());
            let mut h = vec![0.0; hn];
            for t in e.clone() {
                let tp = self.step(c, &inputs[t * ni..(t + 1) * ni], &h);
                h.clone_from(&tp.h_new);
                tapes.push(tp);
            }
            let mut carry = vec![0.0; hn];
            for (tp, t) in tapes.iter().zip(e.clone()).rev() {
                let mut gh = carry.clone();
                let (gc, ghead) = grad.split_at_mut(nc);
                self.head.mean_vjp_with_input(
                    &tp.h_new,
                    &u[t * d..(t + 1) * d],
                    ghead,
                    Some(&mut gh),
                );
                let mut g_prev = vec![0.0; hn];
                for j in 0..hn {
                    let (r, z, n) = (tp.r[j], tp.z[j], tp.n[j]);
                    let g_n = gh[j] * (1.0 - z);
                    let g_z = gh[j] * (tp.h[j] - n);
                    g_prev[j] += gh[j] * z;
                    let g_an = g_n * (1.0 - n * n);
                    let g_r = g_an * tp.g[j];
                    let g_g = g_an * r;
                    let g_az = g_z * z * (1.0 - z);
                    let g_ar = g_r * r * (1.0 - r);
                    // n gate: W_n, b_n from g_an; U_n, b_hn from g_g.
                    for (gate, ga) in [(0, g_ar), (1, g_az), (2, g_an)] {
                        gc[ob + gate * hn + j] += ga;
                        let row = ow + (gate * hn + j) * ni;
                        for i in 0..ni {
                            gc[row + i] += ga * tp.x[i];
                        }
                    }
                    gc[obh + j] += g_g;
                    for (gate, ga) in [(0, g_ar), (1, g_az), (2, g_g)] {
                        let urow = ou + (gate * hn + j) * hn;
                        for k in 0..hn {
                            gc[urow + k] += ga * tp.h[k];
                            g_prev[k] += ga * c[urow + k];
                        }
                    }
                }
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
        self.head.mean(&tape.h_new, mean);
        self.h = tape.h_new;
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
