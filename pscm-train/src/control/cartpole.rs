//! `cartpole`: the constants, Euler integration, termination thresholds and reward of
//! Gymnasium's `CartPole-v1`, with a continuous force F = 10·clip(a, −1, 1) in place of its
//! two discrete pushes, 500-step episodes, observing (x, θ) only: both velocities are hidden.

use super::env::{EnvError, Environment, Spec, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Gravity g (m/s²).
pub const GRAVITY: f64 = 9.8;
/// Cart mass m_c (kg).
pub const MASS_CART: f64 = 1.0;
/// Pole mass m_p (kg).
pub const MASS_POLE: f64 = 0.1;
/// Half the pole's length l (m).
pub const HALF_LENGTH: f64 = 0.5;
/// Force at |a| = 1 (N).
pub const FORCE_MAG: f64 = 10.0;
/// Time step τ (s).
pub const TAU: f64 = 0.02;
/// The episode terminates when |θ| exceeds 12° (in radians).
pub const THETA_THRESHOLD: f64 = 12.0 * 2.0 * std::f64::consts::PI / 360.0;
/// The episode terminates when |x| exceeds 2.4 m.
pub const X_THRESHOLD: f64 = 2.4;
/// Episode length.
pub const EPISODE_STEPS: usize = 500;

/// The cart and pole; θ = 0 is upright. Full observation (x, ẋ, θ, θ̇), as Gymnasium's.
#[derive(Clone, Debug)]
pub struct CartPole {
    spec: Spec,
    state: [f64; 4],
}

impl Default for CartPole {
    fn default() -> Self {
        CartPole {
            spec: Spec {
                name: "cartpole".into(),
                obs_dim: 4,
                act_dim: 1,
                act_low: vec![-1.0],
                act_high: vec![1.0],
                max_steps: Some(EPISODE_STEPS),
            },
            state: [0.0; 4],
        }
    }
}

impl CartPole {
    /// The state (x, ẋ, θ, θ̇).
    pub fn state(&self) -> [f64; 4] {
        self.state
    }

    /// Puts the cart and pole in state (x, ẋ, θ, θ̇) (for replays against a reference).
    pub fn set_state(&mut self, state: [f64; 4]) {
        self.state = state;
    }
}

impl Environment for CartPole {
    fn spec(&self) -> &Spec {
        &self.spec
    }

    fn default_observe(&self) -> Vec<usize> {
        vec![0, 2]
    }

    /// Each of x, ẋ, θ, θ̇ ~ U(−0.05, 0.05).
    fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for s in &mut self.state {
            *s = rng.random_range(-0.05..0.05);
        }
        obs.copy_from_slice(&self.state);
        Ok(())
    }

    /// With F = 10a, M = m_c + m_p:
    /// temp = (F + m_p l θ̇² sin θ)/M,
    /// θ̈ = (g sin θ − cos θ · temp) / (l (4/3 − m_p cos²θ / M)),
    /// ẍ = temp − m_p l θ̈ cos θ / M,
    /// then Euler: x += τẋ, ẋ += τẍ, θ += τθ̇, θ̇ += τθ̈. Reward 1 per step (the terminating
    /// one included); terminated when |x| > 2.4 or |θ| > 12°.
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError> {
        let force = FORCE_MAG * action[0];
        let [x, x_dot, theta, theta_dot] = self.state;
        let total_mass = MASS_POLE + MASS_CART;
        let polemass_length = MASS_POLE * HALF_LENGTH;
        let (sin, cos) = theta.sin_cos();
        let temp = (force + polemass_length * theta_dot * theta_dot * sin) / total_mass;
        let theta_acc = (GRAVITY * sin - cos * temp)
            / (HALF_LENGTH * (4.0 / 3.0 - MASS_POLE * cos * cos / total_mass));
        let x_acc = temp - polemass_length * theta_acc * cos / total_mass;
        self.state = [
            x + TAU * x_dot,
            x_dot + TAU * x_acc,
            theta + TAU * theta_dot,
            theta_dot + TAU * theta_acc,
        ];
        obs.copy_from_slice(&self.state);
        let [x, _, theta, _] = self.state;
        Ok(Transition {
            reward: 1.0,
            terminated: !(-X_THRESHOLD..=X_THRESHOLD).contains(&x)
                || !(-THETA_THRESHOLD..=THETA_THRESHOLD).contains(&theta),
            truncated: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::env::Env;

    /// The fixed replay of `tests/reference/classic_control.py`: a_t = 1.5 sin(0.9 t) − 0.02
    /// (clipped by the bounds), from (0.01, −0.02, 0.03, 0.04).
    fn replay_action(t: usize) -> f64 {
        1.5 * (0.9 * t as f64).sin() - 0.02
    }

    #[test]
    fn a_replay_matches_the_published_equations_and_terminates_on_the_same_step() {
        let mut cp = CartPole::default();
        cp.set_state([0.01, -0.02, 0.03, 0.04]);
        let mut state = [0.0; 4];
        let mut steps = 0;
        for t in 0..200 {
            steps += 1;
            let a = replay_action(t).clamp(-1.0, 1.0);
            if cp.step(&[a], &mut state).unwrap().terminated {
                break;
            }
        }
        // Printed by `python3 pscm-train/tests/reference/classic_control.py` (stdlib math).
        let expected = [
            0.1298399880659871,
            0.2766184074182083,
            -0.209449287903054,
            -0.9673968756276484,
        ];
        assert_eq!(steps, 33);
        for (got, want) in state.iter().zip(expected) {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
    }

    #[test]
    fn the_checked_view_clips_observes_x_theta_and_rewards_every_step() {
        let mut env = Env::new(Box::new(CartPole::default()), None).unwrap();
        assert_eq!(env.spec().obs_dim, 2);
        let mut o = [0.0; 2];
        env.reset(3, &mut o).unwrap();
        let mut total = 0.0;
        loop {
            let t = env.step(&[25.0], &mut o).unwrap();
            assert_eq!(env.applied_action(), &[1.0]);
            total += t.reward;
            if t.done() {
                assert!(t.terminated);
                break;
            }
        }
        assert_eq!(total, env.steps() as f64);
        assert!(o[0].abs() > X_THRESHOLD || o[1].abs() > THETA_THRESHOLD);
    }
}
