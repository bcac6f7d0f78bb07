//! What a policy sees of the history: an [`Observer`] turns the episode so far into the
//! policy's input row x_t and the value baseline's state s_t.
//!
//! - [`Window`]: the last n observations, newest first (the finite-memory baselines fm1, fm2,
//!   fm5), padded with the reset observation at the start;
//! - [`PscmState`]: the PSCM's predictive state q_t, filtered by the core in f64 from every
//!   applied action and observation (RPSP), optionally with the last 2 observations;
//! - [`Recent`]: the latest observation and the previous action, the per-step input of a
//!   recurrent policy.

use crate::fit::model::Model;
use pscm_core::filter::check_input;
use pscm_core::{HostState, ModelRef};

/// Turns the history of an episode into policy inputs.
pub trait Observer {
    /// Length of x_t.
    fn input_dim(&self) -> usize;
    /// Length of the value state s_t.
    fn value_dim(&self) -> usize;
    /// A new episode; `o` is the observation at reset.
    fn begin(&mut self, o: &[f64]) -> Result<(), pscm_core::Error>;
    /// x_t.
    fn input(&self, out: &mut [f64]);
    /// s_t.
    fn value_state(&self, out: &mut [f64]);
    /// The applied action a_t and the observation o_t after it.
    fn update(&mut self, a: &[f64], o: &[f64]) -> Result<(), pscm_core::Error>;
}

/// The last `n` observations, newest first.
#[derive(Clone, Debug)]
pub struct Window {
    d_o: usize,
    n: usize,
    buf: Vec<f64>,
}

impl Window {
    /// A window of `n` observations of dimension `d_o`.
    pub fn new(d_o: usize, n: usize) -> Window {
        Window {
            d_o,
            n,
            buf: vec![0.0; d_o * n],
        }
    }
}

impl Observer for Window {
    fn input_dim(&self) -> usize {
        self.d_o * self.n
    }
    fn value_dim(&self) -> usize {
        self.d_o * self.n
    }
    fn begin(&mut self, o: &[f64]) -> Result<(), pscm_core::Error> {
        for chunk in self.buf.chunks_exact_mut(self.d_o) {
            chunk.copy_from_slice(o);
        }
        Ok(())
    }
    fn input(&self, out: &mut [f64]) {
        out.copy_from_slice(&self.buf);
    }
    fn value_state(&self, out: &mut [f64]) {
        out.copy_from_slice(&self.buf);
    }
    fn update(&mut self, _a: &[f64], o: &[f64]) -> Result<(), pscm_core::Error> {
        self.buf.copy_within(0..self.d_o * (self.n - 1), self.d_o);
        self.buf[..self.d_o].copy_from_slice(o);
        Ok(())
    }
}

/// The latest observation and the previous action (zero at the start).
#[derive(Clone, Debug)]
pub struct Recent {
    row: Vec<f64>,
    d_o: usize,
}

impl Recent {
    /// For observations of dimension `d_o` and actions of dimension `d_a`.
    pub fn new(d_o: usize, d_a: usize) -> Recent {
        Recent {
            row: vec![0.0; d_o + d_a],
            d_o,
        }
    }
}

impl Observer for Recent {
    fn input_dim(&self) -> usize {
        self.row.len()
    }
    fn value_dim(&self) -> usize {
        self.row.len()
    }
    fn begin(&mut self, o: &[f64]) -> Result<(), pscm_core::Error> {
        self.row.iter_mut().for_each(|x| *x = 0.0);
        self.row[..self.d_o].copy_from_slice(o);
        Ok(())
    }
    fn input(&self, out: &mut [f64]) {
        out.copy_from_slice(&self.row);
    }
    fn value_state(&self, out: &mut [f64]) {
        out.copy_from_slice(&self.row);
    }
    fn update(&mut self, a: &[f64], o: &[f64]) -> Result<(), pscm_core::Error> {
        self.row[..self.d_o].copy_from_slice(o);
        self.row[self.d_o..].copy_from_slice(a);
        Ok(())
    }
}

/// The PSCM's predictive state, `q_{t+1} = f(q_t, a_t, o_t)` by `pscm_core::step` in f64
/// (docs/algorithm.md §5), from q_0 at each episode start. A model of increments is fed
/// `o_t − o_{t−1}` (0 at the first step, as [`crate::data::Trajectory::increments`]).
///
/// It computes the features φ_a(a_t), φ_o(o_t) itself and updates by
/// `pscm_core::step_features` (the same bits as `step`), so that a [`PscmState::recording`]
/// filter can keep them for the PSCM update, which would otherwise compute them again.
pub struct PscmState<'a> {
    core: ModelRef<'a>,
    state: Box<HostState>,
    initial: Box<HostState>,
    with_obs: bool,
    /// o_t, o_{t−1} (raw).
    last: Vec<f64>,
    delta: Vec<f64>,
    first: bool,
    /// φ_a(a_t), φ_o(o_t) of the current step.
    phi_a: Vec<f64>,
    phi_o: Vec<f64>,
    /// The features of every step, one entry per episode begun (when recording).
    recorded: Option<Vec<FilterFeatures>>,
}

/// The features one episode's filter took: φ_a(a_t) (`T×p_a`) and φ_o(o_t) (`T×p_o`, of
/// the increments for a model of increments), row t for the update by (a_t, o_t).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FilterFeatures {
    /// φ_a(a_t), row-major.
    pub phi_a: Vec<f64>,
    /// φ_o(o_t), row-major.
    pub phi_o: Vec<f64>,
}

impl<'a> PscmState<'a> {
    /// The filter of `model`; `with_obs` appends the last 2 observations to x_t.
    pub fn new(model: &'a Model, with_obs: bool) -> Result<PscmState<'a>, pscm_core::Error> {
        let core = model.as_core()?;
        let initial = Box::new(HostState::initial(&core)?);
        let d_o = core.dims().d_o;
        Ok(PscmState {
            state: initial.clone(),
            initial,
            core,
            with_obs,
            last: vec![0.0; 2 * d_o],
            delta: vec![0.0; d_o],
            first: true,
            phi_a: vec![0.0; core.dims().p_a],
            phi_o: vec![0.0; core.dims().p_o],
            recorded: None,
        })
    }

    /// The same filter, keeping the features of every step it takes ([`Self::take_recorded`]).
    pub fn recording(mut self) -> Self {
        self.recorded = Some(Vec::new());
        self
    }

    /// The features recorded since the last call, one entry per episode begun, in order
    /// (empty when not recording).
    pub fn take_recorded(&mut self) -> Vec<FilterFeatures> {
        self.recorded
            .as_mut()
            .map(std::mem::take)
            .unwrap_or_default()
    }

    fn d_o(&self) -> usize {
        self.core.dims().d_o
    }

    /// q_t.
    pub fn q(&self) -> &[f64] {
        self.state.as_slice()
    }

    /// The filter state holding q_t (for the core's `act`).
    pub fn state(&self) -> &HostState {
        &self.state
    }

    /// `[o_t, o_{t−1}]`, raw, newest first (both o_0 after `begin`).
    pub fn recent(&self) -> &[f64] {
        &self.last
    }
}

impl Observer for PscmState<'_> {
    fn input_dim(&self) -> usize {
        self.core.dims().p + if self.with_obs { 2 * self.d_o() } else { 0 }
    }
    fn value_dim(&self) -> usize {
        self.core.dims().p + self.d_o()
    }
    fn begin(&mut self, o: &[f64]) -> Result<(), pscm_core::Error> {
        *self.state = *self.initial;
        let d_o = self.d_o();
        self.last[..d_o].copy_from_slice(o);
        self.last[d_o..].copy_from_slice(o);
        self.first = true;
        if let Some(r) = &mut self.recorded {
            r.push(FilterFeatures::default());
        }
        Ok(())
    }
    fn input(&self, out: &mut [f64]) {
        let p = self.core.dims().p;
        out[..p].copy_from_slice(self.q());
        if self.with_obs {
            out[p..].copy_from_slice(&self.last);
        }
    }
    fn value_state(&self, out: &mut [f64]) {
        let p = self.core.dims().p;
        out[..p].copy_from_slice(self.q());
        out[p..].copy_from_slice(&self.last[..self.d_o()]);
    }
    fn update(&mut self, a: &[f64], o: &[f64]) -> Result<(), pscm_core::Error> {
        let d = self.core.dims();
        let d_o = d.d_o;
        check_input("action", a, d.d_a)?;
        check_input("observation", o, d_o)?;
        let fed = if self.core.parts().increments {
            if self.first {
                self.delta.iter_mut().for_each(|x| *x = 0.0);
            } else {
                for c in 0..d_o {
                    self.delta[c] = o[c] - self.last[c];
                }
            }
            &self.delta[..]
        } else {
            o
        };
        // φa = φ_a(a_t), φo = φ_o(o_t), then the update: `pscm_core::step`, in two parts.
        let parts = self.core.parts();
        parts.act_map.apply(a, &mut self.phi_a);
        parts.obs_map.apply(fed, &mut self.phi_o);
        pscm_core::step_features(&self.core, &mut *self.state, &self.phi_a, &self.phi_o)?;
        if let Some(episode) = self.recorded.as_mut().and_then(|r| r.last_mut()) {
            episode.phi_a.extend_from_slice(&self.phi_a);
            episode.phi_o.extend_from_slice(&self.phi_o);
        }
        self.first = false;
        self.last.copy_within(0..d_o, d_o);
        self.last[..d_o].copy_from_slice(o);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_window_holds_the_last_observations_newest_first() {
        let mut w = Window::new(2, 3);
        w.begin(&[1.0, 2.0]).unwrap();
        let mut x = [0.0; 6];
        w.input(&mut x);
        assert_eq!(x, [1.0, 2.0, 1.0, 2.0, 1.0, 2.0]);
        w.update(&[0.0], &[3.0, 4.0]).unwrap();
        w.update(&[0.0], &[5.0, 6.0]).unwrap();
        w.input(&mut x);
        assert_eq!(x, [5.0, 6.0, 3.0, 4.0, 1.0, 2.0]);
        let mut one = Window::new(2, 1);
        one.begin(&[1.0, 2.0]).unwrap();
        one.update(&[0.0], &[7.0, 8.0]).unwrap();
        let mut x = [0.0; 2];
        one.input(&mut x);
        assert_eq!(x, [7.0, 8.0]);
    }

    #[test]
    fn recent_is_the_observation_and_the_previous_action() {
        let mut r = Recent::new(1, 2);
        r.begin(&[0.5]).unwrap();
        let mut x = [9.0; 3];
        r.input(&mut x);
        assert_eq!(x, [0.5, 0.0, 0.0]);
        r.update(&[1.0, -1.0], &[0.7]).unwrap();
        r.input(&mut x);
        assert_eq!(x, [0.7, 1.0, -1.0]);
    }
}
