//! The environment interface: what a controlled system offers ([`Environment`]) and the
//! checked view every caller uses ([`Env`]), which clips actions to the bounds, refuses
//! non-finite ones, enforces the episode length and picks the observed indices.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use thiserror::Error;

/// What an environment is: dimensions, bounds and the episode length.
#[derive(Clone, Debug, PartialEq)]
pub struct Spec {
    /// The name it is selected by (`pendulum`, `gym:Swimmer-v5`).
    pub name: String,
    /// Observation dimension d_o.
    pub obs_dim: usize,
    /// Action dimension d_a.
    pub act_dim: usize,
    /// Lower action bounds (−∞ where unbounded).
    pub act_low: Vec<f64>,
    /// Upper action bounds (+∞ where unbounded).
    pub act_high: Vec<f64>,
    /// Steps after which an episode is truncated (`None`: no limit).
    pub max_steps: Option<usize>,
}

/// What one step returns besides the observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Reward r_t for the action just applied.
    pub reward: f64,
    /// The episode reached a terminal state (a fall, a limit).
    pub terminated: bool,
    /// The episode was cut at its length limit.
    pub truncated: bool,
}

impl Transition {
    /// The episode is over (terminated or truncated): reset before the next step.
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Why an environment refused or failed.
#[derive(Debug, Error)]
pub enum EnvError {
    /// An action of the wrong length.
    #[error("{env}: the action has {found} components, the environment takes {expected}")]
    ActionLength {
        /// Environment name.
        env: String,
        /// d_a.
        expected: usize,
        /// Given length.
        found: usize,
    },
    /// A NaN or infinite action component.
    #[error("{env}: action component {index} is {value}, expected a finite number")]
    NonFiniteAction {
        /// Environment name.
        env: String,
        /// Component index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// `step` before the first `reset`.
    #[error("{0}: step before reset")]
    NotReset(String),
    /// `step` after the episode ended.
    #[error("{0}: the episode is over (terminated or truncated): reset before stepping")]
    EpisodeOver(String),
    /// An observation index outside the environment's observation.
    #[error(
        "{env}: --observe index {index} is out of range: the environment observes {obs_dim} values (indices 0-{last})",
        last = obs_dim.saturating_sub(1)
    )]
    ObserveIndex {
        /// Environment name.
        env: String,
        /// The index asked for.
        index: usize,
        /// The full observation dimension.
        obs_dim: usize,
    },
    /// The environment produced a NaN or infinite observation or reward.
    #[error("{env}: the environment returned a non-finite {what}")]
    NonFiniteOutput {
        /// Environment name.
        env: String,
        /// `observation` or `reward`.
        what: &'static str,
    },
    /// A sensor-noise σ that is negative, not finite or too large.
    #[error(
        "--obs-noise {0:?}: the sensor noise's standard deviation must be a number from 0 to 1e6"
    )]
    ObsNoise(f64),
    /// An environment name that is neither built in nor `gym:NAME`.
    #[error(
        "unknown environment `{0}`: expected pendulum, cartpole or gym:NAME (e.g. gym:Swimmer-v5)"
    )]
    Unknown(String),
    /// The Gymnasium adapter failed (its own message says how).
    #[error(transparent)]
    Adapter(#[from] crate::control::adapter::AdapterError),
}

/// A controlled system: full observation, actions already checked and inside the bounds.
/// Implementations need not count steps or guard episode boundaries; [`Env`] does both.
pub trait Environment {
    /// Dimensions and bounds of the full observation and the action.
    fn spec(&self) -> &Spec;
    /// The observation indices observed unless `--observe` says otherwise (positions only).
    fn default_observe(&self) -> Vec<usize>;
    /// Starts an episode from the start distribution drawn with `seed`; writes o_0 (the
    /// observation before the first action; not part of a trajectory's rows).
    fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError>;
    /// Applies `action` (finite, inside the bounds) and writes the observation after it.
    fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError>;
}

/// Where an [`Env`] is in its episode.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Fresh,
    Running,
    Over,
}

/// An [`Environment`] seen through the checks: actions clipped to the bounds and refused when
/// not finite, episodes truncated at the spec's length, steps outside an episode refused, and
/// only the chosen observation indices returned. Every caller (collection, control, the
/// firmware loop) goes through this.
pub struct Env {
    inner: Box<dyn Environment>,
    observe: Vec<usize>,
    spec: Spec,
    full: Vec<f64>,
    applied: Vec<f64>,
    steps: usize,
    phase: Phase,
    noise: Option<SensorNoise>,
}

/// Gaussian sensor noise on what the caller sees: σ in the observation's units, drawn from a
/// generator seeded by the episode's seed (so an episode's noise depends on its seed alone).
struct SensorNoise {
    sigma: f64,
    rng: ChaCha8Rng,
}

/// Mixed into an episode's seed for its sensor noise, so that the noise is not the draw of the
/// environment's own start state.
const NOISE_STREAM: u64 = 0x6f62_735f_6e6f_6973;

/// The largest `--obs-noise` σ taken: far beyond any sensor, still far from overflow (the
/// error message names it).
pub const MAX_OBS_NOISE: f64 = 1e6;

/// A sensor-noise σ [`Env::with_obs_noise`] takes: finite, from 0 to [`MAX_OBS_NOISE`].
pub fn check_obs_noise(sigma: f64) -> Result<(), EnvError> {
    match sigma.is_finite() && (0.0..=MAX_OBS_NOISE).contains(&sigma) {
        true => Ok(()),
        false => Err(EnvError::ObsNoise(sigma)),
    }
}

impl Env {
    /// Wraps `inner`, observing `observe` (indices into its full observation, in that order)
    /// or, when `None`, the environment's positions-only default.
    pub fn new(inner: Box<dyn Environment>, observe: Option<&[usize]>) -> Result<Env, EnvError> {
        let full_spec = inner.spec().clone();
        let observe = observe.map_or_else(|| inner.default_observe(), <[usize]>::to_vec);
        if let Some(&index) = observe.iter().find(|&&i| i >= full_spec.obs_dim) {
            return Err(EnvError::ObserveIndex {
                env: full_spec.name,
                index,
                obs_dim: full_spec.obs_dim,
            });
        }
        let spec = Spec {
            obs_dim: observe.len(),
            ..full_spec.clone()
        };
        Ok(Env {
            inner,
            observe,
            full: vec![0.0; full_spec.obs_dim],
            applied: vec![0.0; full_spec.act_dim],
            spec,
            steps: 0,
            phase: Phase::Fresh,
            noise: None,
        })
    }

    /// Adds Gaussian noise of standard deviation `sigma` (the observation's units) to every
    /// observed coordinate of every observation it returns, o_t + σ·ε_t with ε_t ~ N(0, I):
    /// sensor noise on what the filter and the policy see, not on the dynamics or the reward.
    /// `sigma` = 0 is no noise; a negative, non-finite or larger than [`MAX_OBS_NOISE`] σ is
    /// an error.
    pub fn with_obs_noise(mut self, sigma: f64) -> Result<Env, EnvError> {
        check_obs_noise(sigma)?;
        self.noise = (sigma > 0.0).then(|| SensorNoise {
            sigma,
            rng: ChaCha8Rng::seed_from_u64(NOISE_STREAM),
        });
        Ok(self)
    }

    /// The sensor noise's σ (0 without noise).
    pub fn obs_noise(&self) -> f64 {
        self.noise.as_ref().map_or(0.0, |n| n.sigma)
    }

    /// The observed spec: `obs_dim` is the number of observed indices.
    pub fn spec(&self) -> &Spec {
        &self.spec
    }

    /// The observed indices of the full observation.
    pub fn observed(&self) -> &[usize] {
        &self.observe
    }

    /// Steps taken in the current episode.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The action last applied: the one given to [`Env::step`], clipped to the bounds.
    pub fn applied_action(&self) -> &[f64] {
        &self.applied
    }

    /// Starts an episode (see [`Environment::reset`]); writes the observed part of o_0.
    pub fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError> {
        self.phase = Phase::Fresh;
        self.inner.reset(seed, &mut self.full)?;
        self.check_output(None)?;
        self.steps = 0;
        self.phase = Phase::Running;
        if let Some(n) = &mut self.noise {
            n.rng = ChaCha8Rng::seed_from_u64(seed ^ NOISE_STREAM);
        }
        self.select(obs);
        Ok(())
    }

    /// Applies `action` clipped to the bounds, a_i ← min(max(a_i, low_i), high_i), and writes
    /// the observed part of the observation after it. A wrong length, a non-finite component,
    /// or a step outside an episode is refused before the environment moves.
    pub fn step(&mut self, action: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError> {
        match self.phase {
            Phase::Fresh => return Err(EnvError::NotReset(self.spec.name.clone())),
            Phase::Over => return Err(EnvError::EpisodeOver(self.spec.name.clone())),
            Phase::Running => {}
        }
        if action.len() != self.spec.act_dim {
            return Err(EnvError::ActionLength {
                env: self.spec.name.clone(),
                expected: self.spec.act_dim,
                found: action.len(),
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, a)| !a.is_finite()) {
            return Err(EnvError::NonFiniteAction {
                env: self.spec.name.clone(),
                index,
                value,
            });
        }
        for (i, (out, &a)) in self.applied.iter_mut().zip(action).enumerate() {
            *out = a.clamp(self.spec.act_low[i], self.spec.act_high[i]);
        }
        // A failure inside the environment (a dead adapter) ends the episode.
        self.phase = Phase::Over;
        let mut t = self.inner.step(&self.applied, &mut self.full)?;
        self.check_output(Some(t.reward))?;
        self.steps += 1;
        if self.spec.max_steps.is_some_and(|m| self.steps >= m) {
            t.truncated = true;
        }
        if !t.done() {
            self.phase = Phase::Running;
        }
        self.select(obs);
        Ok(t)
    }

    fn check_output(&self, reward: Option<f64>) -> Result<(), EnvError> {
        let what = if self.full.iter().any(|v| !v.is_finite()) {
            "observation"
        } else if reward.is_some_and(|r| !r.is_finite()) {
            "reward"
        } else {
            return Ok(());
        };
        Err(EnvError::NonFiniteOutput {
            env: self.spec.name.clone(),
            what,
        })
    }

    fn select(&mut self, obs: &mut [f64]) {
        for (o, &i) in obs.iter_mut().zip(&self.observe) {
            *o = self.full[i];
        }
        if let Some(n) = &mut self.noise {
            for o in obs.iter_mut() {
                let e: f64 = n.rng.sample(StandardNormal);
                *o += n.sigma * e;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// x_{t+1} = x_t + a_t, observed as (x, 2x); reward −x²; terminates beyond |x| > 10.
    struct Integrator {
        spec: Spec,
        x: f64,
    }

    impl Environment for Integrator {
        fn spec(&self) -> &Spec {
            &self.spec
        }
        fn default_observe(&self) -> Vec<usize> {
            vec![0]
        }
        fn reset(&mut self, seed: u64, obs: &mut [f64]) -> Result<(), EnvError> {
            self.x = seed as f64;
            obs.copy_from_slice(&[self.x, 2.0 * self.x]);
            Ok(())
        }
        fn step(&mut self, a: &[f64], obs: &mut [f64]) -> Result<Transition, EnvError> {
            self.x += a[0];
            obs.copy_from_slice(&[self.x, 2.0 * self.x]);
            Ok(Transition {
                reward: -self.x * self.x,
                terminated: self.x.abs() > 10.0,
                truncated: false,
            })
        }
    }

    fn integrator(max_steps: Option<usize>, observe: Option<&[usize]>) -> Env {
        let spec = Spec {
            name: "integrator".into(),
            obs_dim: 2,
            act_dim: 1,
            act_low: vec![-1.0],
            act_high: vec![2.0],
            max_steps,
        };
        Env::new(Box::new(Integrator { spec, x: 0.0 }), observe).unwrap()
    }

    /// `--obs-noise`: the observations carry N(0, σ²) noise, the dynamics and rewards do not;
    /// an episode's noise depends on its seed alone; σ = 0 is the plain environment.
    #[test]
    fn sensor_noise_moves_the_observations_only() {
        let run = |sigma: f64, seed: u64| {
            let mut env = integrator(Some(2000), Some(&[0, 1]))
                .with_obs_noise(sigma)
                .unwrap();
            let mut o = [0.0; 2];
            env.reset(seed, &mut o).unwrap();
            let (mut obs, mut rewards) = (vec![o], vec![]);
            for t in 0..2000 {
                let a = if t % 2 == 0 { 0.5 } else { -0.5 };
                rewards.push(env.step(&[a], &mut o).unwrap().reward);
                obs.push(o);
            }
            (obs, rewards, env.obs_noise())
        };
        let (plain, plain_r, s0) = run(0.0, 3);
        let (noisy, noisy_r, s1) = run(0.1, 3);
        assert_eq!((s0, s1), (0.0, 0.1));
        assert_eq!(plain_r, noisy_r, "the rewards are the dynamics'");
        // The noise: independent N(0, 0.01) on both coordinates (2001 draws each).
        for c in 0..2 {
            let e: Vec<f64> = plain.iter().zip(&noisy).map(|(p, n)| n[c] - p[c]).collect();
            let n = e.len() as f64;
            let mean = e.iter().sum::<f64>() / n;
            let sd = (e.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            assert!(
                mean.abs() < 4.0 * 0.1 / n.sqrt(),
                "coordinate {c}: mean {mean}"
            );
            assert!((sd - 0.1).abs() < 0.01, "coordinate {c}: sd {sd}");
        }
        let (again, _, _) = run(0.1, 3);
        assert_eq!(again, noisy, "the same seed, the same noise");
        let (other, _, _) = run(0.1, 4);
        assert_ne!(
            other[5][0] - 4.0,
            noisy[5][0] - 3.0,
            "another seed, other noise"
        );
        for bad in [-0.1, f64::NAN, f64::INFINITY, 2e6] {
            let e = integrator(None, None).with_obs_noise(bad).err().unwrap();
            assert!(e.to_string().contains("--obs-noise"), "{e}");
        }
    }

    #[test]
    fn actions_are_clipped_and_non_finite_ones_refused_without_moving() {
        let mut env = integrator(None, Some(&[1, 0]));
        let mut o = [0.0; 2];
        env.reset(0, &mut o).unwrap();
        env.step(&[5.0], &mut o).unwrap();
        assert_eq!(env.applied_action(), &[2.0]);
        assert_eq!(o, [4.0, 2.0]);
        env.step(&[-7.0], &mut o).unwrap();
        assert_eq!(o, [2.0, 1.0]);
        let e = env.step(&[f64::NAN], &mut o).unwrap_err();
        assert!(e.to_string().contains("component 0 is NaN"), "{e}");
        let e = env.step(&[1.0, 1.0], &mut o).unwrap_err();
        assert!(e.to_string().contains("2 components"), "{e}");
        // Neither refusal moved the environment or ended the episode.
        env.step(&[0.0], &mut o).unwrap();
        assert_eq!(o, [2.0, 1.0]);
    }

    #[test]
    fn episodes_end_at_the_limit_or_a_terminal_state_and_refuse_more_steps() {
        let mut env = integrator(Some(3), None);
        let mut o = [0.0];
        assert!(matches!(
            env.step(&[0.0], &mut o),
            Err(EnvError::NotReset(_))
        ));
        env.reset(0, &mut o).unwrap();
        assert!(!env.step(&[1.0], &mut o).unwrap().done());
        assert!(!env.step(&[1.0], &mut o).unwrap().done());
        let t = env.step(&[1.0], &mut o).unwrap();
        assert!(t.truncated && !t.terminated);
        assert!(matches!(
            env.step(&[0.0], &mut o),
            Err(EnvError::EpisodeOver(_))
        ));
        env.reset(9, &mut o).unwrap();
        let t = env.step(&[2.0], &mut o).unwrap();
        assert!(t.terminated && !t.truncated);
        assert_eq!(env.steps(), 1);
    }

    #[test]
    fn an_observe_index_out_of_range_names_the_range() {
        let spec = Spec {
            name: "integrator".into(),
            obs_dim: 2,
            act_dim: 1,
            act_low: vec![-1.0],
            act_high: vec![1.0],
            max_steps: None,
        };
        let e = Env::new(Box::new(Integrator { spec, x: 0.0 }), Some(&[0, 2]))
            .err()
            .unwrap();
        assert_eq!(
            e.to_string(),
            "integrator: --observe index 2 is out of range: the environment observes 2 values (indices 0-1)"
        );
    }
}
