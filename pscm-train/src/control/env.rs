//! The environment interface: what a controlled system offers ([`Environment`]) and the
//! checked view every caller uses ([`Env`]), which clips actions to the bounds, refuses
//! non-finite ones, enforces the episode length and picks the observed indices.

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
        })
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

    fn select(&self, obs: &mut [f64]) {
        for (o, &i) in obs.iter_mut().zip(&self.observe) {
            *o = self.full[i];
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
