//! The diagonal Gaussian every policy acts through, `a ~ N(μ(x; θ), diag(e^{2ℓ}))` with a
//! state-independent log-std ℓ, and what TRPO needs of a policy: its log-density, the KL
//! divergence between two such Gaussians, and [`Differentiable`] — the means and their
//! Jacobian products over a batch. The policies ([`super::policy`], [`super::gru_policy`])
//! implement it; [`super::trpo`] optimises through it (as stable-baselines3 keeps its
//! distributions apart from both).

/// What TRPO needs of a policy over a batch of samples.
pub trait Differentiable {
    /// θ.
    fn params(&self) -> &[f64];
    /// Replaces θ.
    fn set_params(&mut self, theta: &[f64]);
    /// Where ℓ sits in θ.
    fn log_std_range(&self) -> std::ops::Range<usize>;
    /// Action dimension.
    fn act_dim(&self) -> usize;
    /// The means μ_i of every sample (`N×act_dim`) under parameters `theta`.
    fn batch_means(&self, theta: &[f64], out: &mut [f64]);
    /// J·v for every sample (`N×act_dim`) at the policy's θ.
    fn batch_jvp(&self, v: &[f64], out: &mut [f64]);
    /// grad += Σ_i J_iᵀ u_i at the policy's θ (`u` is `N×act_dim`).
    fn batch_vjp(&self, u: &[f64], grad: &mut [f64]);
    /// Number of samples N.
    fn samples(&self) -> usize;
}

/// log N(a; μ, diag(e^{2ℓ})) = −Σ_j [ (a_j − μ_j)² e^{−2ℓ_j}/2 + ℓ_j + ½ log 2π ].
pub fn log_prob(a: &[f64], mean: &[f64], log_std: &[f64]) -> f64 {
    a.iter()
        .zip(mean)
        .zip(log_std)
        .map(|((a, m), l)| {
            let d = (a - m) * (-l).exp();
            -(0.5 * d * d + l + 0.5 * (2.0 * std::f64::consts::PI).ln())
        })
        .sum()
}

/// KL(N(μ₀, e^{2ℓ₀}) ‖ N(μ₁, e^{2ℓ₁})) = Σ_j [ ℓ₁ − ℓ₀ + (e^{2ℓ₀} + (μ₀ − μ₁)²)/(2e^{2ℓ₁}) − ½ ].
pub fn kl(mean0: &[f64], log_std0: &[f64], mean1: &[f64], log_std1: &[f64]) -> f64 {
    (0..mean0.len())
        .map(|j| {
            let (l0, l1) = (log_std0[j], log_std1[j]);
            let d = mean0[j] - mean1[j];
            l1 - l0 + ((2.0 * l0).exp() + d * d) / (2.0 * (2.0 * l1).exp()) - 0.5
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_prob_and_kl_are_the_gaussian_formulas() {
        // One dimension, σ = e^{0.5}: log N(1; 0, e) = −(1/(2e) + 0.5 + ½ log 2π).
        let lp = log_prob(&[1.0], &[0.0], &[0.5]);
        let want = -(0.5 / std::f64::consts::E + 0.5 + 0.5 * (2.0 * std::f64::consts::PI).ln());
        assert!((lp - want).abs() < 1e-14);
        assert_eq!(
            kl(&[0.3, -1.0], &[0.2, 0.1], &[0.3, -1.0], &[0.2, 0.1]),
            0.0
        );
        // KL(N(0,1) ‖ N(1,1)) = 1/2.
        assert!((kl(&[0.0], &[0.0], &[1.0], &[0.0]) - 0.5).abs() < 1e-15);
        assert!(kl(&[0.0], &[0.0], &[0.0], &[0.4]) > 0.0);
    }
}
