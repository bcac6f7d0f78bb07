//! The reactive Gaussian policy of RPSP (docs/algorithm.md §9): one hidden layer of leaky-ReLU
//! units over a normalised input, a linear output initialised to zero as the mean, and a
//! state-independent diagonal log-std initialised to 0,
//!
//! `z = (x − m) ⊘ s`, `h = lrelu(W₁z + b₁)` (slope 0.01), `μ = W₂h + b₂`, `a ~ N(μ, diag(e^{2ℓ}))`.
//!
//! The input normalisation (m, s) is fixed when the policy is made (from the exploration
//! data), so it is part of the function the device runs, not a training statistic.
//! Derivatives are written by hand: `mean_jvp` (forward mode, J·v) and `mean_vjp` (reverse,
//! Jᵀ·u), both checked against finite differences.

use super::distributions::Differentiable;
use serde::{Deserialize, Serialize};

/// Slope of the leaky ReLU for negative inputs.
pub const LEAK: f64 = 0.01;

/// Hidden units (docs/algorithm.md §9).
pub const DEFAULT_HIDDEN: usize = 16;

/// The log-std ℓ a policy file may hold: σ = e^ℓ stays a normal f32 and e^{−2ℓ} (in
/// log π) finite in f32 on the device.
pub const LOG_STD_RANGE: (f64, f64) = (-20.0, 20.0);

/// A number as an error message shows it: plain where that is short, else `1e38`.
pub fn shown(x: f64) -> String {
    if x != 0.0 && x.is_finite() && !(1e-4..1e6).contains(&x.abs()) {
        format!("{x:e}")
    } else {
        format!("{x}")
    }
}

/// Checks that `v`, the file's field `field`, has `len` finite elements.
pub fn check_vector(field: &str, v: &[f64], len: usize) -> Result<(), String> {
    if v.len() != len {
        let how = if v.len() < len { "short" } else { "long" };
        return Err(format!(
            "{field} has {} elements, expected {len} (too {how})",
            v.len()
        ));
    }
    match v.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(format!(
            "{field}[{i}] is {}, expected a finite number",
            shown(v[i])
        )),
        None => Ok(()),
    }
}

/// The leaky ReLU and its derivative.
fn lrelu(x: f64) -> (f64, f64) {
    if x > 0.0 { (x, 1.0) } else { (LEAK * x, LEAK) }
}

/// A feed-forward Gaussian policy. Parameters θ are laid out
/// `[W₁ (hidden×n_in, row-major), b₁, W₂ (n_out×hidden), b₂, ℓ (n_out)]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MlpPolicy {
    /// Input dimension.
    pub n_in: usize,
    /// Hidden units.
    pub hidden: usize,
    /// Action dimension.
    pub n_out: usize,
    /// Input offset m.
    pub in_mean: Vec<f64>,
    /// Input scale s (positive).
    pub in_scale: Vec<f64>,
    /// θ, see the type's layout.
    pub theta: Vec<f64>,
}

/// What one forward pass keeps for the derivatives.
struct Pass {
    z: Vec<f64>,
    /// lrelu′ at the pre-activation.
    slope: Vec<f64>,
    h: Vec<f64>,
}

impl MlpPolicy {
    /// A policy with W₁ drawn ~ N(0, 1/n_in)·`draw` (Glorot-like), b₁ = 0, W₂ = 0, b₂ = 0,
    /// ℓ = 0 — the mean starts at 0 and the spread at 1 (docs/algorithm.md §9).
    pub fn new(
        n_in: usize,
        hidden: usize,
        n_out: usize,
        in_mean: Vec<f64>,
        in_scale: Vec<f64>,
        mut draw: impl FnMut() -> f64,
    ) -> MlpPolicy {
        let mut theta = vec![0.0; Self::theta_len(n_in, hidden, n_out)];
        let std = (1.0 / n_in.max(1) as f64).sqrt();
        for w in &mut theta[..hidden * n_in] {
            *w = std * draw();
        }
        MlpPolicy {
            n_in,
            hidden,
            n_out,
            in_mean,
            in_scale,
            theta,
        }
    }

    /// Length of θ for these dimensions: `H·n_in + H + n_out·H + 2·n_out`.
    pub fn theta_len(n_in: usize, hidden: usize, n_out: usize) -> usize {
        hidden * n_in + hidden + n_out * hidden + 2 * n_out
    }

    /// Checks a policy read from a file against its declared shape: `in_mean`, `in_scale`
    /// and `theta` of the lengths `n_in`, `hidden` and `n_out` give, every number finite,
    /// every scale positive and ℓ inside [`LOG_STD_RANGE`]. `field` prefixes the names in
    /// the error (`policy.Mlp`, `policy.Gru.head`).
    pub fn check_shape(&self, field: &str) -> Result<(), String> {
        if self.n_in == 0 || self.hidden == 0 || self.n_out == 0 {
            return Err(format!(
                "{field}: n_in, hidden and n_out must be at least 1, found {}, {} and {}",
                self.n_in, self.hidden, self.n_out
            ));
        }
        let want = Self::theta_len(self.n_in, self.hidden, self.n_out);
        check_vector(&format!("{field}.in_mean"), &self.in_mean, self.n_in)?;
        check_vector(&format!("{field}.in_scale"), &self.in_scale, self.n_in)?;
        if let Some(i) = self.in_scale.iter().position(|&s| s <= 0.0) {
            return Err(format!(
                "{field}.in_scale[{i}] is {}, expected a positive scale",
                shown(self.in_scale[i])
            ));
        }
        check_vector(&format!("{field}.theta"), &self.theta, want).map_err(|e| {
            format!(
                "{e} (H·n_in + H + n_out·H + 2·n_out with n_in = {}, H = {}, n_out = {})",
                self.n_in, self.hidden, self.n_out
            )
        })?;
        let (lo, hi) = LOG_STD_RANGE;
        for (j, &l) in self.log_std().iter().enumerate() {
            if !(lo..=hi).contains(&l) {
                return Err(format!(
                    "{field}.theta: the log-std ℓ[{j}] is {}, outside the range [{lo}, {hi}] a policy may take (σ = e^ℓ from 2e-9 to 5e8)",
                    shown(l)
                ));
            }
        }
        Ok(())
    }

    /// Offsets of W₁, b₁, W₂, b₂, ℓ in θ.
    fn offsets(&self) -> [usize; 5] {
        let w1 = 0;
        let b1 = w1 + self.hidden * self.n_in;
        let w2 = b1 + self.hidden;
        let b2 = w2 + self.n_out * self.hidden;
        let ls = b2 + self.n_out;
        [w1, b1, w2, b2, ls]
    }

    /// Where the log-std ℓ sits in θ.
    pub fn log_std_range(&self) -> std::ops::Range<usize> {
        let ls = self.offsets()[4];
        ls..ls + self.n_out
    }

    /// ℓ.
    pub fn log_std(&self) -> &[f64] {
        &self.theta[self.log_std_range()]
    }

    fn forward(&self, theta: &[f64], x: &[f64], mean: &mut [f64]) -> Pass {
        let [w1, b1, w2, b2, _] = self.offsets();
        let z: Vec<f64> = (0..self.n_in)
            .map(|i| (x[i] - self.in_mean[i]) / self.in_scale[i])
            .collect();
        let mut slope = vec![0.0; self.hidden];
        let mut h = vec![0.0; self.hidden];
        for j in 0..self.hidden {
            let row = &theta[w1 + j * self.n_in..w1 + (j + 1) * self.n_in];
            let pre = theta[b1 + j] + row.iter().zip(&z).map(|(w, z)| w * z).sum::<f64>();
            (h[j], slope[j]) = lrelu(pre);
        }
        for (o, m) in mean.iter_mut().enumerate() {
            let row = &theta[w2 + o * self.hidden..w2 + (o + 1) * self.hidden];
            *m = theta[b2 + o] + row.iter().zip(&h).map(|(w, h)| w * h).sum::<f64>();
        }
        Pass { z, slope, h }
    }

    /// This policy over a batch of recorded inputs, for TRPO.
    pub fn over_inputs<'a>(&'a mut self, inputs: &'a [f64]) -> OverInputs<'a> {
        OverInputs {
            policy: self,
            inputs,
        }
    }

    /// μ(x) with the policy's own θ.
    pub fn mean(&self, x: &[f64], mean: &mut [f64]) {
        self.forward(&self.theta, x, mean);
    }

    /// μ(x) with parameters `theta` (same layout) in place of the policy's.
    pub fn mean_with(&self, theta: &[f64], x: &[f64], mean: &mut [f64]) {
        self.forward(theta, x, mean);
    }

    /// J·v: the change of μ(x) along the parameter direction `v` (forward mode; v's ℓ part
    /// does not move μ).
    pub fn mean_jvp(&self, x: &[f64], v: &[f64], out: &mut [f64]) {
        self.mean_jvp_with_input(x, None, v, out);
    }

    /// J·v with the input moving too: `x_dot` is the tangent of x (for a policy head on a
    /// recurrent state). `v` covers this policy's θ only.
    pub fn mean_jvp_with_input(
        &self,
        x: &[f64],
        x_dot: Option<&[f64]>,
        v: &[f64],
        out: &mut [f64],
    ) {
        let [w1, b1, w2, b2, _] = self.offsets();
        let mut mean = vec![0.0; self.n_out];
        let pass = self.forward(&self.theta, x, &mut mean);
        let z_dot: Vec<f64> = match x_dot {
            Some(xd) => (0..self.n_in).map(|i| xd[i] / self.in_scale[i]).collect(),
            None => vec![0.0; self.n_in],
        };
        // dh_j = lrelu′·(dW₁_j·z + W₁_j·dz + db₁_j)
        let dh: Vec<f64> = (0..self.hidden)
            .map(|j| {
                let vrow = &v[w1 + j * self.n_in..w1 + (j + 1) * self.n_in];
                let row = &self.theta[w1 + j * self.n_in..w1 + (j + 1) * self.n_in];
                let moved: f64 = (0..self.n_in)
                    .map(|i| vrow[i] * pass.z[i] + row[i] * z_dot[i])
                    .sum();
                pass.slope[j] * (v[b1 + j] + moved)
            })
            .collect();
        // dμ_o = dW₂_o·h + W₂_o·dh + db₂_o
        for (o, out) in out.iter_mut().enumerate() {
            let (vw, w) = (
                &v[w2 + o * self.hidden..w2 + (o + 1) * self.hidden],
                &self.theta[w2 + o * self.hidden..w2 + (o + 1) * self.hidden],
            );
            *out = v[b2 + o]
                + (0..self.hidden)
                    .map(|j| vw[j] * pass.h[j] + w[j] * dh[j])
                    .sum::<f64>();
        }
    }

    /// grad += Jᵀ·u: the parameter gradient of u·μ(x) (reverse mode; ℓ untouched).
    pub fn mean_vjp(&self, x: &[f64], u: &[f64], grad: &mut [f64]) {
        self.mean_vjp_with_input(x, u, grad, None);
    }

    /// grad += Jᵀ·u, and `grad_x` += ∂(u·μ)/∂x when given.
    pub fn mean_vjp_with_input(
        &self,
        x: &[f64],
        u: &[f64],
        grad: &mut [f64],
        grad_x: Option<&mut [f64]>,
    ) {
        let [w1, b1, w2, b2, _] = self.offsets();
        let mut mean = vec![0.0; self.n_out];
        let pass = self.forward(&self.theta, x, &mut mean);
        let mut g_pre = vec![0.0; self.hidden];
        for (o, &u_o) in u.iter().enumerate() {
            grad[b2 + o] += u_o;
            for j in 0..self.hidden {
                grad[w2 + o * self.hidden + j] += u_o * pass.h[j];
                g_pre[j] += u_o * self.theta[w2 + o * self.hidden + j];
            }
        }
        for g in g_pre.iter_mut().zip(&pass.slope) {
            *g.0 *= g.1;
        }
        for j in 0..self.hidden {
            grad[b1 + j] += g_pre[j];
            for i in 0..self.n_in {
                grad[w1 + j * self.n_in + i] += g_pre[j] * pass.z[i];
            }
        }
        if let Some(gx) = grad_x {
            for i in 0..self.n_in {
                let s: f64 = (0..self.hidden)
                    .map(|j| g_pre[j] * self.theta[w1 + j * self.n_in + i])
                    .sum();
                gx[i] += s / self.in_scale[i];
            }
        }
    }

    /// `grad_x += w·∂ log π(a | x)/∂x`: with ∂ log π/∂μ = (a − μ) ⊙ e^{−2ℓ}, back through
    /// the mean (ℓ does not depend on x). The derivative RPSP's PSCM update takes through
    /// the filter for the policy-gradient loss.
    pub fn log_prob_input_vjp(&self, x: &[f64], a: &[f64], w: f64, grad_x: &mut [f64]) {
        let mut mean = vec![0.0; self.n_out];
        self.mean(x, &mut mean);
        let u: Vec<f64> = (0..self.n_out)
            .map(|j| w * (a[j] - mean[j]) * (-2.0 * self.log_std()[j]).exp())
            .collect();
        let mut unused = vec![0.0; self.theta.len()];
        self.mean_vjp_with_input(x, &u, &mut unused, Some(grad_x));
    }
}

/// A feed-forward policy over a batch of recorded inputs (row-major `N×n_in`), for TRPO.
pub struct OverInputs<'a> {
    policy: &'a mut MlpPolicy,
    inputs: &'a [f64],
}

impl Differentiable for OverInputs<'_> {
    fn params(&self) -> &[f64] {
        &self.policy.theta
    }
    fn set_params(&mut self, theta: &[f64]) {
        self.policy.theta.copy_from_slice(theta);
    }
    fn log_std_range(&self) -> std::ops::Range<usize> {
        self.policy.log_std_range()
    }
    fn act_dim(&self) -> usize {
        self.policy.n_out
    }
    fn samples(&self) -> usize {
        self.inputs.len() / self.policy.n_in
    }
    fn batch_means(&self, theta: &[f64], out: &mut [f64]) {
        let (n_in, d) = (self.policy.n_in, self.policy.n_out);
        for (x, m) in self.inputs.chunks_exact(n_in).zip(out.chunks_exact_mut(d)) {
            self.policy.mean_with(theta, x, m);
        }
    }
    fn batch_jvp(&self, v: &[f64], out: &mut [f64]) {
        let (n_in, d) = (self.policy.n_in, self.policy.n_out);
        for (x, m) in self.inputs.chunks_exact(n_in).zip(out.chunks_exact_mut(d)) {
            self.policy.mean_jvp(x, v, m);
        }
    }
    fn batch_vjp(&self, u: &[f64], grad: &mut [f64]) {
        let (n_in, d) = (self.policy.n_in, self.policy.n_out);
        for (x, u) in self.inputs.chunks_exact(n_in).zip(u.chunks_exact(d)) {
            self.policy.mean_vjp(x, u, grad);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::distributions::log_prob;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_policy(seed: u64) -> (MlpPolicy, ChaCha8Rng) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut p = MlpPolicy::new(
            4,
            6,
            2,
            vec![0.1, -0.2, 0.3, 0.0],
            vec![1.5, 0.5, 2.0, 1.0],
            || 1.0,
        );
        for t in &mut p.theta {
            *t = rng.random_range(-1.0..1.0);
        }
        (p, rng)
    }

    #[test]
    fn a_new_policy_has_mean_zero_and_unit_spread() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let p = MlpPolicy::new(3, 16, 2, vec![0.0; 3], vec![1.0; 3], || {
            rng.random_range(-1.0..1.0)
        });
        let mut m = [1.0; 2];
        p.mean(&[0.3, -2.0, 5.0], &mut m);
        assert_eq!(m, [0.0, 0.0]);
        assert_eq!(p.log_std(), &[0.0, 0.0]);
        assert_eq!(p.theta.len(), 16 * 3 + 16 + 2 * 16 + 2 + 2);
    }

    #[test]
    fn jvp_and_vjp_match_finite_differences() {
        let (p, mut rng) = random_policy(2);
        let x: Vec<f64> = (0..4).map(|_| rng.random_range(-2.0..2.0)).collect();
        let v: Vec<f64> = (0..p.theta.len())
            .map(|_| rng.random_range(-1.0..1.0))
            .collect();
        let eps = 1e-6;
        let (mut plus, mut minus) = (p.theta.clone(), p.theta.clone());
        for i in 0..v.len() {
            plus[i] += eps * v[i];
            minus[i] -= eps * v[i];
        }
        let (mut mp, mut mm, mut jv) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        p.mean_with(&plus, &x, &mut mp);
        p.mean_with(&minus, &x, &mut mm);
        p.mean_jvp(&x, &v, &mut jv);
        for o in 0..2 {
            let fd = (mp[o] - mm[o]) / (2.0 * eps);
            assert!(
                (fd - jv[o]).abs() < 1e-7 * (1.0 + fd.abs()),
                "{fd} vs {}",
                jv[o]
            );
        }
        // uᵀ(J v) = (Jᵀu)ᵀ v: the two modes agree.
        let u = [0.7, -1.3];
        let mut g = vec![0.0; p.theta.len()];
        p.mean_vjp(&x, &u, &mut g);
        let lhs: f64 = u.iter().zip(&jv).map(|(a, b)| a * b).sum();
        let rhs: f64 = g.iter().zip(&v).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() < 1e-10, "{lhs} vs {rhs}");
        assert!(g[p.log_std_range()].iter().all(|&x| x == 0.0));
    }

    #[test]
    fn the_input_gradient_of_the_log_probability_matches_finite_differences() {
        let (p, mut rng) = random_policy(5);
        let x: Vec<f64> = (0..4).map(|_| rng.random_range(-2.0..2.0)).collect();
        let a = [0.4, -0.9];
        let lp = |x: &[f64]| {
            let mut m = [0.0; 2];
            p.mean(x, &mut m);
            log_prob(&a, &m, p.log_std())
        };
        let mut g = vec![0.0; 4];
        p.log_prob_input_vjp(&x, &a, 2.0, &mut g);
        for i in 0..4 {
            let h = 1e-6;
            let (mut plus, mut minus) = (x.clone(), x.clone());
            plus[i] += h;
            minus[i] -= h;
            let fd = 2.0 * (lp(&plus) - lp(&minus)) / (2.0 * h);
            assert!(
                (fd - g[i]).abs() < 1e-7 * (1.0 + fd.abs()),
                "input {i}: {fd} vs {}",
                g[i]
            );
        }
    }
}
