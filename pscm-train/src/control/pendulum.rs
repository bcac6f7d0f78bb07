//! `pendulum`: Gymnasium's `Pendulum-v1` (constants, dynamics, reward, start distribution,
//! 200-step episodes), observing (cos θ, sin θ) only: the angular velocity is hidden, so a
//! policy needs a filter to swing up.

use super::env::{EnvError, Environment, Spec, Transition};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// Gravity g (m/s²), as `Pendulum-v1`'s default.
pub const G: f64 = 10.0;
/// Mass m (kg).
pub const M: f64 = 1.0;
/// Length l (m).
pub const L: f64 = 1.0;
/// Time step dt (s).
pub const DT: f64 = 0.05;
/// Bound on the angular velocity |θ̇| (rad/s).
pub const MAX_SPEED: f64 = 8.0;
/// Bound on the torque |u| (N·m): the action bounds.
pub const MAX_TORQUE: f64 = 2.0;
/// Episode length.
pub const EPISODE_STEPS: usize = 200;

/// The pendulum; θ = 0 is upright. Full observation (cos θ, sin θ, θ̇), as Gymnasium's.
#[derive(Clone, Debug)]
pub struct Pendulum {
    spec: Spec,
    theta: f64,
    theta_dot: f64,
}

impl Default for Pendulum {
    fn default() -> Self {
        Pendulum {
            spec: Spec {
                name: "pendulum".into(),
                obs_dim: 3,
                act_dim: 1,
                act_low: vec![-MAX_TORQUE],
                act_high: vec![MAX_TORQUE],
                max_steps: Some(EPISODE_STEPS),
            },
            theta: 0.0,
            theta_dot: 0.0,
        }
    }
}

impl Pendulum {
    /// The state (θ, θ̇).
    pub fn state(&self) -> [f64; 2] {
        [self.theta, self.theta_dot]
    }

    /// Puts the pendulum in state (θ, θ̇) (for replays against a reference).
    pub fn set_state(&mut self, state: [f64; 2]) {
        [self.theta, self.theta_dot] = state;
    }

    fn observe(&self, obs: &mut [f64]) {
        obs.copy_from_slice(&[self.theta.cos(), self.theta.sin(), self.theta_dot]);
    }
}

/// θ wrapped to [−π, π): ((θ + π) mod 2π) − π, the floored modulo of Gymnasium's.
fn angle_normalize(theta: f64) -> f64 {
    (theta + PI).rem_euclid(2.0 * PI) - PI
}

impl Environment for Pendulum {
    fn spec(&self) -> &Spec {
        &self.spec
    }

    fn default_observe(&self) -> Vec<usize> {
        vec![0, 1]
    }

    /// θ ~ U(−π, π), θ̇ ~ U(−1, 1).
    fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        self.theta = rng.random_range(-PI..PI);
        self.theta_dot = rng.random_range(-1.0..1.0);
        self.observe(obs);
        Ok(())
    }

    /// r = −(angle_normalize(θ)² + 0.1 θ̇² + 0.001 u²) on the state before the step;
    /// θ̇' = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt, ±8), θ' = θ + θ̇' dt.
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError> {
        let u = action[0];
        let (th, thdot) = (self.theta, self.theta_dot);
        let cost = angle_normalize(th).powi(2) + 0.1 * thdot * thdot + 0.001 * (u * u);
        let new_thdot = (thdot + (3.0 * G / (2.0 * L) * th.sin() + 3.0 / (M * L * L) * u) * DT)
            .clamp(-MAX_SPEED, MAX_SPEED);
        self.theta = th + new_thdot * DT;
        self.theta_dot = new_thdot;
        self.observe(obs);
        Ok(Transition {
            reward: -cost,
            terminated: false,
            truncated: false,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::env::Env;

    /// The fixed replay of `tests/reference/classic_control.py`: u_t = 2.5 sin(0.3 t) (so the
    /// torque bound clips), from (θ, θ̇) = (2.0, −0.5).
    fn replay_action(t: usize) -> f64 {
        2.5 * (0.3 * t as f64).sin()
    }

    #[test]
    fn a_replay_matches_the_published_equations() {
        let mut p = Pendulum::default();
        let mut env_obs = [0.0; 3];
        p.set_state([2.0, -0.5]);
        let mut ret = 0.0;
        for t in 0..100 {
            let u = replay_action(t).clamp(-MAX_TORQUE, MAX_TORQUE);
            ret += p.step(&[u], &mut env_obs).unwrap().reward;
        }
        // Printed by `python3 pscm-train/tests/reference/classic_control.py` (stdlib math).
        let expected = [2.8605819984452765, -4.257538170342554];
        let expected_return = -672.1561926278524;
        for (got, want) in p.state().iter().zip(expected) {
            assert!((got - want).abs() < 1e-9, "{got} vs {want}");
        }
        assert!(
            (ret - expected_return).abs() < 1e-9,
            "{ret} vs {expected_return}"
        );
    }

    #[test]
    fn episodes_are_200_steps_observe_cos_sin_and_repeat_with_the_seed() {
        let mut env = Env::new(Box::new(Pendulum::default()), None).unwrap();
        assert_eq!(env.spec().obs_dim, 2);
        let run = |env: &mut Env| {
            let mut o = [0.0; 2];
            env.reset(7, &mut o).unwrap();
            let mut trace = vec![o];
            for t in 0.. {
                let tr = env.step(&[3.0 * (t as f64 * 0.1).cos()], &mut o).unwrap();
                trace.push(o);
                assert!((o[0] * o[0] + o[1] * o[1] - 1.0).abs() < 1e-12);
                if tr.done() {
                    assert!(tr.truncated && !tr.terminated);
                    assert_eq!(t + 1, EPISODE_STEPS);
                    break;
                }
            }
            trace
        };
        let a = run(&mut env);
        assert_eq!(a, run(&mut env));
        let mut o = [0.0; 2];
        env.reset(8, &mut o).unwrap();
        assert_ne!(o, a[0]);
    }

    #[test]
    fn the_start_distribution_covers_its_box() {
        let mut p = Pendulum::default();
        let mut o = [0.0; 3];
        let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
        for seed in 0..2000 {
            p.reset(seed, &mut o).unwrap();
            for (i, s) in p.state().into_iter().enumerate() {
                lo[i] = lo[i].min(s);
                hi[i] = hi[i].max(s);
            }
        }
        assert!(lo[0] >= -PI && lo[0] < -3.0 && hi[0] < PI && hi[0] > 3.0);
        assert!(lo[1] >= -1.0 && lo[1] < -0.99 && hi[1] < 1.0 && hi[1] > 0.99);
    }
}
