//! Advantages for the policy gradient: a linear value baseline on (q_t, o_t, t/T) fitted to
//! the discounted returns of each batch, and generalised advantage estimation,
//!
//! `δ_t = r_t + γ V(s_{t+1}) − V(s_t)`, `Â_t = Σ_{l≥0} (γλ)^l δ_{t+l}`
//!
//! within each episode (V = 0 past its end; the time feature lets V fall to 0 there), then
//! centred and scaled to unit spread over the batch.

use pscm_core::linalg::{cholesky_in_place, cholesky_solve_in_place};

/// Discount γ and GAE λ.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Discount {
    /// γ.
    pub gamma: f64,
    /// λ.
    pub lambda: f64,
}

impl Default for Discount {
    fn default() -> Self {
        Discount {
            gamma: 0.99,
            lambda: 0.97,
        }
    }
}

/// V(s) = wᵀφ(s) with φ(s) = [s, s², τ, τ², τ³, 1], s = (q_t, o_t) and τ = t/T.
#[derive(Clone, Debug, Default)]
pub struct LinearBaseline {
    weights: Option<Vec<f64>>,
}

/// φ(s, τ) appended to `out`.
fn features(s: &[f64], tau: f64, out: &mut Vec<f64>) {
    out.extend_from_slice(s);
    out.extend(s.iter().map(|x| x * x));
    out.extend([tau, tau * tau, tau * tau * tau, 1.0]);
}

impl LinearBaseline {
    /// V for each sample (`states` is `N×n`, `tau` N values); 0 before the first fit.
    pub fn predict(&self, states: &[f64], n: usize, tau: &[f64]) -> Vec<f64> {
        let Some(w) = &self.weights else {
            return vec![0.0; tau.len()];
        };
        let mut phi = Vec::with_capacity(w.len());
        tau.iter()
            .enumerate()
            .map(|(i, &t)| {
                phi.clear();
                features(&states[i * n..(i + 1) * n], t, &mut phi);
                phi.iter().zip(w).map(|(a, b)| a * b).sum()
            })
            .collect()
    }

    /// Ridge fit of w to `targets`: (ΦᵀΦ + ρI) w = Φᵀy, ρ raised tenfold from 1e-5 until
    /// the system factors.
    pub fn fit(&mut self, states: &[f64], n: usize, tau: &[f64], targets: &[f64]) {
        let m = 2 * n + 4;
        let mut gram = vec![0.0; m * m];
        let mut rhs = vec![0.0; m];
        let mut phi = Vec::with_capacity(m);
        for (i, &t) in tau.iter().enumerate() {
            phi.clear();
            features(&states[i * n..(i + 1) * n], t, &mut phi);
            for a in 0..m {
                rhs[a] += phi[a] * targets[i];
                for b in 0..=a {
                    gram[a * m + b] += phi[a] * phi[b];
                }
            }
        }
        for a in 0..m {
            for b in 0..a {
                gram[b * m + a] = gram[a * m + b];
            }
        }
        let mut reg = 1e-5;
        for _ in 0..10 {
            let mut g = gram.clone();
            for a in 0..m {
                g[a * m + a] += reg;
            }
            let mut w = rhs.clone();
            if cholesky_in_place(&mut g, m).is_ok()
                && cholesky_solve_in_place(&g, m, &mut w).is_ok()
                && w.iter().all(|x| x.is_finite())
            {
                self.weights = Some(w);
                return;
            }
            reg *= 10.0;
        }
    }
}

/// Discounted returns-to-go of each episode: R_t = r_t + γ R_{t+1}.
pub fn returns_to_go(rewards: &[f64], episodes: &[std::ops::Range<usize>], gamma: f64) -> Vec<f64> {
    let mut out = vec![0.0; rewards.len()];
    for e in episodes {
        let mut acc = 0.0;
        for t in e.clone().rev() {
            acc = rewards[t] + gamma * acc;
            out[t] = acc;
        }
    }
    out
}

/// GAE(λ) advantages from rewards and values, per episode, normalised to mean 0 and
/// standard deviation 1 over the batch.
pub fn gae(
    rewards: &[f64],
    values: &[f64],
    episodes: &[std::ops::Range<usize>],
    d: Discount,
) -> Vec<f64> {
    let mut adv = vec![0.0; rewards.len()];
    for e in episodes {
        let mut acc = 0.0;
        for t in e.clone().rev() {
            let next = if t + 1 < e.end { values[t + 1] } else { 0.0 };
            let delta = rewards[t] + d.gamma * next - values[t];
            acc = delta + d.gamma * d.lambda * acc;
            adv[t] = acc;
        }
    }
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().sum::<f64>() / n;
    let std = (adv.iter().map(|a| (a - mean).powi(2)).sum::<f64>() / n).sqrt();
    let scale = if std > 1e-8 { 1.0 / std } else { 1.0 };
    adv.iter_mut().for_each(|a| *a = (*a - mean) * scale);
    adv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn returns_and_gae_follow_their_recursions() {
        let r = [1.0, 2.0, 3.0, 10.0, 20.0];
        let eps = [0..3, 3..5];
        let g = returns_to_go(&r, &eps, 0.5);
        assert_eq!(
            g,
            vec![1.0 + 0.5 * (2.0 + 0.5 * 3.0), 2.0 + 1.5, 3.0, 20.0, 20.0]
        );
        // λ = 1, V = 0: GAE is the discounted return, normalised.
        let a = gae(
            &r,
            &[0.0; 5],
            &eps,
            Discount {
                gamma: 0.5,
                lambda: 1.0,
            },
        );
        let mean = g.iter().sum::<f64>() / 5.0;
        let std = (g.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0).sqrt();
        for (a, g) in a.iter().zip(&g) {
            assert!((a - (g - mean) / std).abs() < 1e-12);
        }
        // λ = 0: one-step TD errors.
        let v = [0.5, 0.25, 1.0, 2.0, 4.0];
        let d = Discount {
            gamma: 0.9,
            lambda: 0.0,
        };
        let whole = std::iter::once(0..5).collect::<Vec<_>>();
        let a = gae(&r, &v, &whole, d);
        let delta: Vec<f64> = (0..5)
            .map(|t| r[t] + if t < 4 { 0.9 * v[t + 1] } else { 0.0 } - v[t])
            .collect();
        let mean = delta.iter().sum::<f64>() / 5.0;
        let std = (delta.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / 5.0).sqrt();
        for (a, d) in a.iter().zip(&delta) {
            assert!((a - (d - mean) / std).abs() < 1e-12);
        }
    }

    #[test]
    fn the_baseline_fits_a_function_of_its_features() {
        // y = 3s₀ − s₁² + 2τ − 1 is in the span of φ: the fit recovers it.
        let n = 200;
        let (mut s, mut tau, mut y) = (vec![], vec![], vec![]);
        for i in 0..n {
            let (a, b, t) = (
                (i as f64 * 0.37).sin(),
                (i as f64 * 0.11).cos(),
                i as f64 / n as f64,
            );
            s.extend([a, b]);
            tau.push(t);
            y.push(3.0 * a - b * b + 2.0 * t - 1.0);
        }
        let mut v = LinearBaseline::default();
        assert_eq!(v.predict(&s, 2, &tau), vec![0.0; n]);
        v.fit(&s, 2, &tau, &y);
        for (p, y) in v.predict(&s, 2, &tau).iter().zip(&y) {
            assert!((p - y).abs() < 1e-3, "{p} vs {y}");
        }
    }
}
