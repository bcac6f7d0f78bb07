//! Trust-region policy optimisation (Schulman et al. 2015) of a Gaussian policy with a
//! state-independent log-std ℓ, as docs/algorithm.md §9 uses it:
//!
//! maximise `L(θ) = (1/N) Σ_i exp(log π_θ(a_i|x_i) − log π_old(a_i|x_i)) Â_i`
//! subject to `KL̄(θ) = (1/N) Σ_i KL(π_old(·|x_i) ‖ π_θ(·|x_i)) ≤ δ`.
//!
//! The step solves `(F + c·I) s = ∇L` by conjugate gradients, F the Fisher matrix at θ_old
//! (for a Gaussian, `F = (1/N) Σ_i J_iᵀ diag(e^{−2ℓ}) J_i` on the mean's parameters, J_i = ∂μ_i/∂θ,
//! and `2·I` on ℓ — the Hessian of KL̄ at θ_old), scales it to `½ sᵀFs = δ`, and backtracks
//! until the surrogate improves and KL̄ ≤ δ.

use super::distributions::{Differentiable, kl, log_prob};

/// Settings of a TRPO step.
#[derive(Clone, Debug, PartialEq)]
pub struct TrpoConfig {
    /// KL bound δ.
    pub max_kl: f64,
    /// Conjugate-gradient iterations.
    pub cg_iters: usize,
    /// Damping c added to the Fisher matrix.
    pub damping: f64,
    /// Line-search halvings (factor `backtrack_ratio`) at most.
    pub backtracks: usize,
    /// Shrink factor of the line search.
    pub backtrack_ratio: f64,
}

impl Default for TrpoConfig {
    fn default() -> Self {
        TrpoConfig {
            max_kl: 0.01,
            cg_iters: 10,
            damping: 0.1,
            backtracks: 15,
            backtrack_ratio: 0.8,
        }
    }
}

/// What a step did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepReport {
    /// KL̄ between the old and the new policy (0 when rejected).
    pub kl: f64,
    /// L(θ_new) − L(θ_old).
    pub improvement: f64,
    /// Line-search shrinks taken.
    pub backtracks: usize,
    /// A step was taken.
    pub accepted: bool,
}

/// The batch quantities at θ_old.
struct Old {
    theta: Vec<f64>,
    means: Vec<f64>,
    log_std: Vec<f64>,
    log_prob: Vec<f64>,
}

fn old<P: Differentiable + ?Sized>(policy: &P, actions: &[f64]) -> Old {
    let d = policy.act_dim();
    let theta = policy.params().to_vec();
    let mut means = vec![0.0; policy.samples() * d];
    policy.batch_means(&theta, &mut means);
    let log_std = theta[policy.log_std_range()].to_vec();
    let log_prob = (0..policy.samples())
        .map(|i| {
            log_prob(
                &actions[i * d..(i + 1) * d],
                &means[i * d..(i + 1) * d],
                &log_std,
            )
        })
        .collect();
    Old {
        theta,
        means,
        log_std,
        log_prob,
    }
}

/// L(θ) − L(θ_old)'s first term, L(θ) = (1/N) Σ_i r_i Â_i, and KL̄(θ_old ‖ θ).
fn surrogate_and_kl<P: Differentiable + ?Sized>(
    policy: &P,
    o: &Old,
    theta: &[f64],
    actions: &[f64],
    adv: &[f64],
) -> (f64, f64) {
    let d = policy.act_dim();
    let n = policy.samples();
    let mut means = vec![0.0; n * d];
    policy.batch_means(theta, &mut means);
    let log_std = &theta[policy.log_std_range()];
    let (mut sur, mut kl_sum) = (0.0, 0.0);
    for i in 0..n {
        let (a, m) = (&actions[i * d..(i + 1) * d], &means[i * d..(i + 1) * d]);
        sur += (log_prob(a, m, log_std) - o.log_prob[i]).exp() * adv[i];
        kl_sum += kl(&o.means[i * d..(i + 1) * d], &o.log_std, m, log_std);
    }
    (sur / n as f64, kl_sum / n as f64)
}

/// ∇L at θ_old: Jᵀu with u_i = Â_i (a_i − μ_i) e^{−2ℓ} / N on the mean, and
/// Σ_i Â_i ((a_i − μ_i)² e^{−2ℓ} − 1) / N on ℓ.
pub fn surrogate_gradient<P: Differentiable + ?Sized>(
    policy: &P,
    actions: &[f64],
    adv: &[f64],
) -> Vec<f64> {
    let o = old(policy, actions);
    gradient(policy, &o, actions, adv)
}

fn gradient<P: Differentiable + ?Sized>(
    policy: &P,
    o: &Old,
    actions: &[f64],
    adv: &[f64],
) -> Vec<f64> {
    let d = policy.act_dim();
    let n = policy.samples();
    let inv_var: Vec<f64> = o.log_std.iter().map(|l| (-2.0 * l).exp()).collect();
    let mut u = vec![0.0; n * d];
    let mut g = vec![0.0; o.theta.len()];
    let ls = policy.log_std_range();
    for i in 0..n {
        for j in 0..d {
            let diff = actions[i * d + j] - o.means[i * d + j];
            u[i * d + j] = adv[i] * diff * inv_var[j] / n as f64;
            g[ls.start + j] += adv[i] * (diff * diff * inv_var[j] - 1.0) / n as f64;
        }
    }
    policy.batch_vjp(&u, &mut g);
    g
}

/// F·v at θ_old (without damping).
pub fn fisher_vector<P: Differentiable + ?Sized>(policy: &P, v: &[f64]) -> Vec<f64> {
    let d = policy.act_dim();
    let n = policy.samples();
    let ls = policy.log_std_range();
    let inv_var: Vec<f64> = policy.params()[ls.clone()]
        .iter()
        .map(|l| (-2.0 * l).exp())
        .collect();
    let mut jv = vec![0.0; n * d];
    policy.batch_jvp(v, &mut jv);
    for i in 0..n {
        for j in 0..d {
            jv[i * d + j] *= inv_var[j] / n as f64;
        }
    }
    let mut out = vec![0.0; v.len()];
    policy.batch_vjp(&jv, &mut out);
    for j in ls {
        out[j] += 2.0 * v[j];
    }
    out
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// Conjugate gradients on `A x = b` for `iters` iterations from x = 0.
pub fn conjugate_gradient(a: impl Fn(&[f64]) -> Vec<f64>, b: &[f64], iters: usize) -> Vec<f64> {
    let mut x = vec![0.0; b.len()];
    let mut r = b.to_vec();
    let mut p = b.to_vec();
    let mut rr = dot(&r, &r);
    for _ in 0..iters {
        if rr < 1e-20 {
            break;
        }
        let ap = a(&p);
        let alpha = rr / dot(&p, &ap).max(1e-300);
        for i in 0..x.len() {
            x[i] += alpha * p[i];
            r[i] -= alpha * ap[i];
        }
        let rr_new = dot(&r, &r);
        let beta = rr_new / rr;
        for i in 0..p.len() {
            p[i] = r[i] + beta * p[i];
        }
        rr = rr_new;
    }
    x
}

/// One TRPO step on `policy` from a batch of sampled `actions` (`N×act_dim`) and advantages
/// `adv`; the policy keeps θ_old when no shrink of the step passes the line search.
pub fn step<P: Differentiable + ?Sized>(
    policy: &mut P,
    actions: &[f64],
    adv: &[f64],
    cfg: &TrpoConfig,
) -> StepReport {
    let rejected = StepReport {
        kl: 0.0,
        improvement: 0.0,
        backtracks: cfg.backtracks,
        accepted: false,
    };
    let o = old(policy, actions);
    let g = gradient(policy, &o, actions, adv);
    if !g.iter().all(|x| x.is_finite()) || dot(&g, &g) == 0.0 {
        return rejected;
    }
    let fvp = |v: &[f64]| {
        let mut f = fisher_vector(policy, v);
        for (f, v) in f.iter_mut().zip(v) {
            *f += cfg.damping * v;
        }
        f
    };
    let x = conjugate_gradient(fvp, &g, cfg.cg_iters);
    let shs = 0.5 * dot(&x, &fisher_vector(policy, &x));
    if !(shs.is_finite() && shs > 0.0) {
        return rejected;
    }
    let beta = (cfg.max_kl / shs).sqrt();
    let (base, _) = surrogate_and_kl(policy, &o, &o.theta, actions, adv);
    let mut frac = 1.0;
    let mut theta = o.theta.clone();
    for k in 0..=cfg.backtracks {
        for i in 0..theta.len() {
            theta[i] = o.theta[i] + frac * beta * x[i];
        }
        let (sur, kl) = surrogate_and_kl(policy, &o, &theta, actions, adv);
        if sur.is_finite() && kl.is_finite() && sur > base && kl <= cfg.max_kl {
            policy.set_params(&theta);
            return StepReport {
                kl,
                improvement: sur - base,
                backtracks: k,
                accepted: true,
            };
        }
        frac *= cfg.backtrack_ratio;
    }
    rejected
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::policy::MlpPolicy;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A policy and the inputs of a batch.
    struct Fixed {
        policy: MlpPolicy,
        inputs: Vec<f64>,
    }

    impl Fixed {
        fn over(&mut self) -> crate::control::policy::OverInputs<'_> {
            self.policy.over_inputs(&self.inputs)
        }
    }

    fn problem(seed: u64) -> (Fixed, Vec<f64>, Vec<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut policy = MlpPolicy::new(3, 5, 2, vec![0.0; 3], vec![1.0; 3], || 1.0);
        for t in &mut policy.theta {
            *t = rng.random_range(-0.5..0.5);
        }
        let n = 40;
        let inputs: Vec<f64> = (0..n * 3).map(|_| rng.random_range(-2.0..2.0)).collect();
        let actions: Vec<f64> = (0..n * 2).map(|_| rng.random_range(-2.0..2.0)).collect();
        let adv: Vec<f64> = (0..n).map(|_| rng.random_range(-1.0..1.0)).collect();
        (Fixed { policy, inputs }, actions, adv)
    }

    #[test]
    fn the_surrogate_gradient_matches_finite_differences() {
        let (mut f, actions, adv) = problem(1);
        let p = f.over();
        let o = old(&p, &actions);
        let g = surrogate_gradient(&p, &actions, &adv);
        let eps = 1e-6;
        for i in 0..g.len() {
            let (mut plus, mut minus) = (o.theta.clone(), o.theta.clone());
            plus[i] += eps;
            minus[i] -= eps;
            let fd = (surrogate_and_kl(&p, &o, &plus, &actions, &adv).0
                - surrogate_and_kl(&p, &o, &minus, &actions, &adv).0)
                / (2.0 * eps);
            assert!(
                (fd - g[i]).abs() < 1e-7 * (1.0 + fd.abs()),
                "θ_{i}: {fd} vs {}",
                g[i]
            );
        }
    }

    #[test]
    fn the_fisher_product_is_the_curvature_of_the_kl() {
        // KL̄(θ_old ‖ θ_old + εv) = ½ ε² vᵀFv + O(ε³).
        let (mut f, actions, _) = problem(2);
        let p = f.over();
        let o = old(&p, &actions);
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..3 {
            let v: Vec<f64> = (0..o.theta.len())
                .map(|_| rng.random_range(-1.0..1.0))
                .collect();
            let vfv = dot(&v, &fisher_vector(&p, &v));
            let eps = 1e-4;
            let theta: Vec<f64> = o.theta.iter().zip(&v).map(|(t, v)| t + eps * v).collect();
            let kl = surrogate_and_kl(&p, &o, &theta, &actions, &vec![0.0; 40]).1;
            let want = 0.5 * eps * eps * vfv;
            assert!((kl - want).abs() < 1e-3 * want, "{kl} vs {want}");
        }
    }

    #[test]
    fn conjugate_gradients_solve_a_small_system() {
        let a = [[4.0, 1.0, 0.0], [1.0, 3.0, 0.5], [0.0, 0.5, 2.0]];
        let mul = |v: &[f64]| (0..3).map(|i| dot(&a[i], v)).collect::<Vec<f64>>();
        let x = conjugate_gradient(mul, &[1.0, 2.0, 3.0], 10);
        let ax = mul(&x);
        for (got, want) in ax.iter().zip([1.0, 2.0, 3.0]) {
            assert!((got - want).abs() < 1e-10);
        }
    }

    #[test]
    fn a_step_improves_the_surrogate_within_the_trust_region() {
        let (mut f, actions, adv) = problem(3);
        let mut p = f.over();
        let o = old(&p, &actions);
        let cfg = TrpoConfig::default();
        let r = step(&mut p, &actions, &adv, &cfg);
        assert!(r.accepted);
        assert!(
            r.improvement > 0.0 && r.kl <= cfg.max_kl && r.kl > 0.1 * cfg.max_kl,
            "{r:?}"
        );
        let theta = p.params().to_vec();
        let (sur, kl) = surrogate_and_kl(&p, &o, &theta, &actions, &adv);
        let (base, _) = surrogate_and_kl(&p, &o, &o.theta, &actions, &adv);
        assert!((sur - base - r.improvement).abs() < 1e-12 && (kl - r.kl).abs() < 1e-12);
        // Zero advantages give no direction: the policy stays.
        let (mut f, actions, _) = problem(3);
        let before = f.policy.theta.clone();
        assert!(!step(&mut f.over(), &actions, &[0.0; 40], &cfg).accepted);
        assert_eq!(f.policy.theta, before);
    }
}
