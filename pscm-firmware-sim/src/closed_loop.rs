//! Closed-loop control with the firmware: per tick the device reads o_t, runs `step`, then
//! `act`, and its action a_{t+1} drives the environment. Next to it, on the same episodes
//! (the same start states), the f64 reference agent and a uniformly random policy, whose mean
//! return is the zero of the score
//!
//! `ratio = (R_device − R_random) / (R_reference − R_random)`
//!
//! (returns can be negative, as on `pendulum`, so a plain quotient would mislead).
//!
//! Fault injection is that of `run` and applies to the device only: a tick whose observation
//! (or action read-back) is faulty is skipped — the state holds and the last action repeats.

use crate::firmware::{Fault, Firmware};
use pscm_core::{ModelRef, Real};
use pscm_train::control::Env;
use pscm_train::control::explore::episode_seed;
use pscm_train::control::observe::{Observer, PscmState};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use std::collections::BTreeMap;

/// The status of a tick that was skipped because the policy could not act.
pub const ACT_FAULT: &str = "act";

/// Something that closes the loop: told the first observation, then each applied action and
/// the observation after it, it writes the next action.
pub trait Controller {
    /// A new episode with first observation `o0`; writes a_0.
    fn begin(&mut self, o0: &[f64], action: &mut [f64]) -> Result<(), String>;
    /// The applied action a_t and the observation o_{t+1} (`None`: none arrived); writes
    /// a_{t+1}, or returns the kind of fault and leaves `action` as it was (it repeats).
    fn tick(
        &mut self,
        applied: &[f64],
        obs: Option<&[f64]>,
        action: &mut [f64],
    ) -> Result<(), &'static str>;
}

/// The firmware as a controller, in precision `S` (`f32`: the device; `f64`: the blob's
/// parameters in f64 arithmetic, reading the same f32 samples).
pub struct FirmwareController<'a, S: Real> {
    /// The firmware.
    pub firmware: Firmware<'a, S>,
}

impl<S: Real> FirmwareController<'_, S> {
    fn act_into(&self, action: &mut [f64]) -> Result<(), &'static str> {
        let mut a = vec![0.0f32; action.len()];
        self.firmware.act(&mut a).map_err(|_| ACT_FAULT)?;
        action.iter_mut().zip(&a).for_each(|(y, &x)| *y = x as f64);
        Ok(())
    }
}

fn f32s(x: &[f64]) -> Vec<f32> {
    x.iter().map(|&v| v as f32).collect()
}

impl<S: Real> Controller for FirmwareController<'_, S> {
    fn begin(&mut self, o0: &[f64], action: &mut [f64]) -> Result<(), String> {
        self.firmware
            .begin_episode(&f32s(o0))
            .map_err(|e| e.to_string())?;
        self.act_into(action)
            .map_err(|_| "the policy cannot act on q_0".to_string())
    }

    fn tick(
        &mut self,
        applied: &[f64],
        obs: Option<&[f64]>,
        action: &mut [f64],
    ) -> Result<(), &'static str> {
        let o = obs.map(f32s);
        self.firmware
            .tick(&f32s(applied), o.as_deref())
            .map_err(|f: Fault| f.kind())?;
        self.act_into(action)
    }
}

/// The f64 reference agent: the trained PSCM filtering in f64 ([`PscmState`], the core's
/// `step`) and the core's `act` on the trained policy.
pub struct ReferenceController<'a> {
    /// The filter.
    pub filter: PscmState<'a>,
    /// The PSCM with the policy attached (`pscm_train::control::agent::agent_core`).
    pub agent: ModelRef<'a>,
}

impl ReferenceController<'_> {
    fn act_into(&self, action: &mut [f64]) -> Result<(), pscm_core::Error> {
        let n_recent = pscm_core::policy::recent_len(&self.agent);
        pscm_core::act(
            &self.agent,
            self.filter.state(),
            &self.filter.recent()[..n_recent],
            action,
        )
    }
}

impl Controller for ReferenceController<'_> {
    fn begin(&mut self, o0: &[f64], action: &mut [f64]) -> Result<(), String> {
        self.filter.begin(o0).map_err(|e| e.to_string())?;
        self.act_into(action).map_err(|e| e.to_string())
    }

    fn tick(
        &mut self,
        applied: &[f64],
        obs: Option<&[f64]>,
        action: &mut [f64],
    ) -> Result<(), &'static str> {
        let obs = obs.ok_or("dropped")?;
        self.filter.update(applied, obs).map_err(|_| "core")?;
        self.act_into(action).map_err(|_| ACT_FAULT)
    }
}

/// Uniform random actions in the bounds (N(0, 1) on an unbounded side), from a generator
/// seeded per episode.
pub struct RandomController {
    low: Vec<f64>,
    high: Vec<f64>,
    seed: u64,
    episode: u64,
    rng: ChaCha8Rng,
}

impl RandomController {
    /// For an environment with these bounds; episode i draws from a stream of `seed` and i.
    pub fn new(low: &[f64], high: &[f64], seed: u64) -> RandomController {
        RandomController {
            low: low.to_vec(),
            high: high.to_vec(),
            seed,
            episode: 0,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    fn draw(&mut self, action: &mut [f64]) {
        for (j, a) in action.iter_mut().enumerate() {
            let (lo, hi) = (self.low[j], self.high[j]);
            *a = if lo.is_finite() && hi.is_finite() {
                self.rng.random_range(lo..=hi)
            } else {
                self.rng.sample(rand_distr::StandardNormal)
            };
        }
    }
}

impl Controller for RandomController {
    fn begin(&mut self, _o0: &[f64], action: &mut [f64]) -> Result<(), String> {
        self.rng = ChaCha8Rng::seed_from_u64(episode_seed(self.seed ^ 0x5EED_0FAC, self.episode));
        self.episode += 1;
        self.draw(action);
        Ok(())
    }

    fn tick(
        &mut self,
        _: &[f64],
        _: Option<&[f64]>,
        action: &mut [f64],
    ) -> Result<(), &'static str> {
        self.draw(action);
        Ok(())
    }
}

/// Per-tick fault probabilities (`run`'s kinds: nan, drop, stuck, range, action) and their
/// generator.
pub struct Faults {
    /// `(kind, probability)`.
    pub rates: Vec<(String, f64)>,
    /// The draws.
    pub rng: ChaCha8Rng,
    stuck: Option<Vec<f64>>,
}

impl Faults {
    /// Faults at these rates, drawn from `seed`.
    pub fn new(rates: Vec<(String, f64)>, seed: u64) -> Faults {
        Faults {
            rates,
            rng: ChaCha8Rng::seed_from_u64(seed),
            stuck: None,
        }
    }

    /// Corrupts what the controller reads this tick: the observation (NaN, out of range,
    /// stuck at an earlier value, or missing) or the action read-back (∞).
    fn apply(&mut self, applied: &mut [f64], obs: &mut [f64]) -> bool {
        let mut present = true;
        for (kind, p) in &self.rates {
            if self.rng.random::<f64>() < *p {
                match kind.as_str() {
                    "nan" => obs[0] = f64::NAN,
                    "drop" => present = false,
                    "range" => obs[0] = 1e6,
                    "action" => applied[0] = f64::INFINITY,
                    "stuck" => self.stuck = Some(obs.to_vec()),
                    _ => {}
                }
            }
        }
        if let Some(s) = &self.stuck {
            obs.copy_from_slice(s);
            if self.rng.random::<f64>() < 0.2 {
                self.stuck = None;
            }
        }
        present
    }
}

/// One episode's outcome.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Episode {
    /// Undiscounted return.
    pub ret: f64,
    /// Ticks (environment steps).
    pub ticks: u64,
}

/// Runs episode `i` of `seed` (start state `episode_seed(seed, i)`, as training draws them)
/// with `ctl` closing the loop; counts tick statuses into `status`.
pub fn episode(
    env: &mut Env,
    ctl: &mut dyn Controller,
    seed: u64,
    i: u64,
    mut faults: Option<&mut Faults>,
    status: &mut BTreeMap<String, u64>,
) -> anyhow::Result<Episode> {
    let spec = env.spec().clone();
    let (mut obs, mut action) = (vec![0.0; spec.obs_dim], vec![0.0; spec.act_dim]);
    env.reset(episode_seed(seed, i), &mut obs)?;
    ctl.begin(&obs, &mut action)
        .map_err(|e| anyhow::anyhow!("episode {i}: the controller cannot start: {e}"))?;
    if let Some(f) = faults.as_deref_mut() {
        f.stuck = None;
    }
    let (mut ret, mut ticks) = (0.0, 0u64);
    loop {
        let tr = env.step(&action, &mut obs)?;
        ret += tr.reward;
        ticks += 1;
        if tr.done() {
            break;
        }
        let mut applied = env.applied_action().to_vec();
        let mut seen = obs.clone();
        let present = match faults.as_deref_mut() {
            Some(f) => f.apply(&mut applied, &mut seen),
            None => true,
        };
        let kind = match ctl.tick(&applied, present.then_some(&seen[..]), &mut action) {
            Ok(()) => "ok",
            Err(kind) => kind,
        };
        *status.entry(kind.to_string()).or_default() += 1;
    }
    Ok(Episode { ret, ticks })
}

/// What `pscm-firmware-sim control` reports.
#[derive(Clone, Debug, Serialize)]
pub struct ControlReport {
    /// The environment.
    pub env: String,
    /// Episodes per controller.
    pub episodes: usize,
    /// Seed of the episodes' start states.
    pub seed: u64,
    /// The blob's weight type.
    pub weights: String,
    /// What the reference is: `agent DIR` (the trained f64 agent) or `blob in f64`.
    pub reference: String,
    /// Mean return of the device.
    pub return_mean: f64,
    /// Mean return of the f64 reference agent.
    pub reference_return_mean: f64,
    /// Mean return of the uniformly random policy.
    pub random_return_mean: f64,
    /// `(device − random) / (reference − random)`; `None` when the reference does no better
    /// than random (the score has no scale then).
    pub ratio: Option<f64>,
    /// Returns of the device per episode.
    pub returns: Vec<f64>,
    /// Returns of the reference per episode.
    pub reference_returns: Vec<f64>,
    /// Returns of the random policy per episode.
    pub random_returns: Vec<f64>,
    /// Device ticks by status (`ok`, or the fault kind that skipped the tick).
    pub ticks_by_status: BTreeMap<String, u64>,
    /// The share of the device's ticks that were skipped (not `ok`), in [0, 1].
    pub fault_share: f64,
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len().max(1) as f64
}

/// The score `(device − random) / (reference − random)`, `None` without a scale.
pub fn ratio(device: f64, reference: f64, random: f64) -> Option<f64> {
    let scale = reference - random;
    (scale > 1e-9 * (reference.abs() + random.abs()).max(1e-12)).then(|| (device - random) / scale)
}

/// The three controllers' returns put together.
pub fn report(
    env: &str,
    seed: u64,
    weights: &str,
    reference: &str,
    returns: [Vec<f64>; 3],
    ticks_by_status: BTreeMap<String, u64>,
) -> ControlReport {
    let [device, reference_returns, random] = returns;
    let (d, r, z) = (mean(&device), mean(&reference_returns), mean(&random));
    let ticks: u64 = ticks_by_status.values().sum();
    let faults = ticks - ticks_by_status.get("ok").copied().unwrap_or(0);
    ControlReport {
        fault_share: faults as f64 / ticks.max(1) as f64,
        env: env.to_string(),
        episodes: device.len(),
        seed,
        weights: weights.to_string(),
        reference: reference.to_string(),
        return_mean: d,
        reference_return_mean: r,
        random_return_mean: z,
        ratio: ratio(d, r, z),
        returns: device,
        reference_returns,
        random_returns: random,
        ticks_by_status,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ratio_is_zero_at_random_and_one_at_the_reference() {
        assert_eq!(ratio(-200.0, -200.0, -1200.0), Some(1.0));
        assert_eq!(ratio(-1200.0, -200.0, -1200.0), Some(0.0));
        assert_eq!(ratio(-700.0, -200.0, -1200.0), Some(0.5));
        assert_eq!(
            ratio(10.0, 20.0, 20.0),
            None,
            "no scale when the reference is random"
        );
        assert_eq!(ratio(10.0, 15.0, 20.0), None, "nor when it is worse");
    }
}
