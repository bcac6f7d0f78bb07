//! The paper's evaluation protocol (docs/algorithm.md §8).
//!
//! Each model runs over each test trajectory from its start. At every i ≥ burn-in with
//! i+k−1 < T it forecasts o_i..o_{i+k−1} from what it has seen up to o_{i−1} and the planned
//! actions a_i..a_{i+k−1}; each predicted coordinate is clamped to the training range, the
//! squared error is summed over observation dimensions. MSE at horizon h is the mean over
//! windows, then the mean over test trajectories.

use crate::data::{Trajectory, observation_range};
use crate::fit::config::BURN_IN;
use crate::fit::model::Model;
use pscm_core::filter::{HOST_HISTORY_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_STATE_CAPACITY};
use pscm_core::{HostState, ModelRef, Real, State, forecast, step};

/// Something that forecasts k steps along a trajectory.
pub trait Forecaster {
    /// Calls `visit(i, forecast)` for every i ≥ `burn_in` with i + k ≤ T, where `forecast`
    /// holds ô_i..ô_{i+k−1} (time-major, `k·d_o`) made before seeing o_i.
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError>;
}

/// A model failed during evaluation.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The core refused a step.
    #[error("trajectory {id}, step {step}: {source}")]
    Core {
        /// Trajectory id.
        id: u64,
        /// Step index.
        step: usize,
        /// The core's error.
        source: pscm_core::Error,
    },
    /// A device refused a sample (the firmware's fault policy).
    #[error("trajectory {id}, step {step}: the device refused the sample: {why}")]
    Refused {
        /// Trajectory id.
        id: u64,
        /// Step index.
        step: usize,
        /// The device's reason, in words.
        why: String,
    },
    /// A trajectory's dimensions differ from the model's.
    #[error(
        "trajectory {id}: {found_o} observation and {found_a} action values do not make whole steps of the model's d_o = {d_o}, d_a = {d_a} (or the counts disagree)"
    )]
    Dimensions {
        /// Trajectory id.
        id: u64,
        /// The model's observation dimension.
        d_o: usize,
        /// The model's action dimension.
        d_a: usize,
        /// Observation values in the trajectory.
        found_o: usize,
        /// Action values in the trajectory.
        found_a: usize,
    },
    /// A forecaster gave a forecast of the wrong length.
    #[error(
        "trajectory {id}: a forecast has {found} values, the protocol expects k·d_o = {expected}"
    )]
    ForecastLength {
        /// Trajectory id.
        id: u64,
        /// k·d_o.
        expected: usize,
        /// What the forecaster gave.
        found: usize,
    },
    /// A test trajectory is too short to give one window.
    #[error("trajectory {id} has {len} steps; evaluation needs at least burn-in + k = {needed}")]
    TooShort {
        /// Trajectory id.
        id: u64,
        /// Its length.
        len: usize,
        /// Minimum.
        needed: usize,
    },
}

/// The clamp range and shape of forecasts.
#[derive(Clone, Debug)]
pub struct Protocol {
    /// Observation dimension.
    pub d_o: usize,
    /// Horizon k.
    pub k: usize,
    /// Burn-in.
    pub burn_in: usize,
    /// Training minimum per coordinate.
    pub obs_min: Vec<f64>,
    /// Training maximum per coordinate.
    pub obs_max: Vec<f64>,
}

impl Protocol {
    /// The protocol for a training set: clamp range from its observations.
    pub fn from_training(train: &[&Trajectory], d_o: usize, k: usize) -> Self {
        let (obs_min, obs_max) = observation_range(train, d_o);
        Protocol {
            d_o,
            k,
            burn_in: BURN_IN,
            obs_min,
            obs_max,
        }
    }

    /// The protocol a trained PSCM is scored by: its horizon, and the clamp range of the
    /// observations it was trained on (for a model of increments, the observations' range,
    /// not the increments'). Every command that scores a saved model builds it here, so
    /// `eval`, `train --val`, `export --check-data` and `conform` agree with `bench`.
    pub fn for_model(model: &Model) -> Self {
        let (lo, hi) = model.observation_range();
        Protocol {
            d_o: model.dims.d_o,
            k: model.dims.k,
            burn_in: BURN_IN,
            obs_min: lo.to_vec(),
            obs_max: hi.to_vec(),
        }
    }

    /// MSE at horizons 1..k of `model` over `test`.
    pub fn mse(&self, model: &dyn Forecaster, test: &[&Trajectory]) -> Result<Vec<f64>, EvalError> {
        let (d_o, k) = (self.d_o, self.k);
        let mut total = vec![0.0; k];
        for traj in test {
            let len = traj.len(d_o);
            if len < self.burn_in + k {
                return Err(EvalError::TooShort {
                    id: traj.id,
                    len,
                    needed: self.burn_in + k,
                });
            }
            let mut sum = vec![0.0; k];
            let mut windows = 0usize;
            let mut bad_length = None;
            model.forecasts(traj, self.burn_in, &mut |i, f| {
                if f.len() != k * d_o {
                    bad_length.get_or_insert(f.len());
                    return;
                }
                windows += 1;
                for h in 0..k {
                    for c in 0..d_o {
                        let pred = f[h * d_o + c].clamp(self.obs_min[c], self.obs_max[c]);
                        let e = pred - traj.obs[(i + h) * d_o + c];
                        sum[h] += e * e;
                    }
                }
            })?;
            if let Some(found) = bad_length {
                return Err(EvalError::ForecastLength {
                    id: traj.id,
                    expected: k * d_o,
                    found,
                });
            }
            for h in 0..k {
                total[h] += sum[h] / windows.max(1) as f64;
            }
        }
        Ok(total.iter().map(|s| s / test.len().max(1) as f64).collect())
    }

    /// MSE of `model` over `test`, averaged over horizons 1..k: the one number settings and
    /// restarts are chosen by.
    pub fn mean_mse(&self, model: &dyn Forecaster, test: &[&Trajectory]) -> Result<f64, EvalError> {
        let mse = self.mse(model, test)?;
        Ok(mse.iter().sum::<f64>() / self.k.max(1) as f64)
    }
}

/// Variance of the test observations, summed over coordinates (the scale of the MSE).
pub fn test_variance(test: &[&Trajectory], d_o: usize) -> f64 {
    (0..d_o).map(|c| coordinate_variance(test, d_o, c)).sum()
}

/// Variance of observation coordinate `c` over the trajectories.
pub fn coordinate_variance(test: &[&Trajectory], d_o: usize, c: usize) -> f64 {
    let xs: Vec<f64> = test
        .iter()
        .flat_map(|t| t.obs.iter().skip(c).step_by(d_o).copied())
        .collect();
    let n = xs.len().max(1) as f64;
    let mean = xs.iter().sum::<f64>() / n;
    xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n
}

/// Filters `traj` with the core in precision `S` from q_0 and visits every forecast of the
/// protocol (in f64): the one loop behind the reference and the device-path forecasters.
/// A model of increments is fed Δo_t and its forecasts are summed onto o_{i−1}.
fn core_forecasts<S: Real, const P: usize, const W: usize, const H: usize>(
    core: &ModelRef<'_>,
    traj: &Trajectory,
    burn_in: usize,
    visit: &mut dyn FnMut(usize, &[f64]),
) -> Result<(), EvalError> {
    let core_err = |step: usize| {
        move |source| EvalError::Core {
            id: traj.id,
            step,
            source,
        }
    };
    let d = core.dims();
    let increments = core.parts().increments;
    let len = traj.len(d.d_o);
    if traj.obs.len() != len * d.d_o || traj.act.len() != len * d.d_a {
        return Err(EvalError::Dimensions {
            id: traj.id,
            d_o: d.d_o,
            d_a: d.d_a,
            found_o: traj.obs.len(),
            found_a: traj.act.len(),
        });
    }
    // Boxed: the host capacities make the state about 100 KB.
    let mut state: Box<State<S, P, W, H>> = Box::new(State::initial(core).map_err(core_err(0))?);
    let cast = |x: &[f64]| x.iter().map(|&v| S::from_f64(v)).collect::<Vec<S>>();
    let (raw, act) = (cast(&traj.obs), cast(&traj.act));
    let fed = increments.then(|| cast(&traj.increments(d.d_o).obs));
    let obs = fed.as_deref().unwrap_or(&raw);
    let mut out = vec![S::ZERO; d.k * d.d_o];
    let mut out64 = vec![0.0f64; d.k * d.d_o];
    for i in 0..len {
        // A forecast of increments needs a level o_{i−1}: none at i = 0.
        if i >= burn_in && i + d.k <= len && !(increments && i == 0) {
            forecast(core, &*state, &act[i * d.d_a..(i + d.k) * d.d_a], &mut out)
                .map_err(core_err(i))?;
            if increments {
                let last = &raw[(i - 1) * d.d_o..i * d.d_o];
                pscm_core::increments::integrate(last, &mut out);
            }
            out64
                .iter_mut()
                .zip(&out)
                .for_each(|(a, b)| *a = b.to_f64());
            visit(i, &out64);
        }
        step(
            core,
            &mut *state,
            &act[i * d.d_a..(i + 1) * d.d_a],
            &obs[i * d.d_o..(i + 1) * d.d_o],
        )
        .map_err(core_err(i))?;
    }
    Ok(())
}

/// The PSCM, filtered and forecast by the core in f64.
impl Forecaster for Model {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let core = self.as_core().map_err(|source| EvalError::Core {
            id: traj.id,
            step: 0,
            source,
        })?;
        core_forecasts::<f64, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_HISTORY_CAPACITY>(
            &core, traj, burn_in, visit,
        )
    }
}

/// The f32 device path: a model read from its blob (zero copy) and run by the core in f32,
/// exactly as on a device.
pub struct DeviceModel {
    /// The blob bytes.
    pub blob: Vec<u8>,
}

/// The state a device-path evaluation uses (capacities of the host reference, in f32).
type DeviceState = pscm_core::State<
    f32,
    { pscm_core::filter::HOST_STATE_CAPACITY },
    { pscm_core::filter::HOST_SCRATCH_CAPACITY },
    { pscm_core::filter::HOST_HISTORY_CAPACITY },
>;

impl Forecaster for DeviceModel {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let core = pscm_core::blob::load(&self.blob).map_err(|source| EvalError::Core {
            id: traj.id,
            step: 0,
            source,
        })?;
        core_forecasts::<f32, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_HISTORY_CAPACITY>(
            &core, traj, burn_in, visit,
        )
    }
}

/// Below this reference norm [`relative_error`] is absolute: a state that has collapsed to
/// ~0 (seen: ‖q‖ = 6e-60 in f64 against an f32 underflow to 0) is not a precision failure.
pub const RELATIVE_ERROR_FLOOR: f64 = 1e-6;

/// ‖device − reference‖ / max(‖reference‖, [`RELATIVE_ERROR_FLOOR`]) (Euclidean), the device
/// vector in any precision.
pub fn relative_error<S: Real>(reference: &[f64], device: &[S]) -> f64 {
    let norm = reference
        .iter()
        .map(|x| x * x)
        .sum::<f64>()
        .sqrt()
        .max(RELATIVE_ERROR_FLOOR);
    let diff = reference
        .iter()
        .zip(device)
        .map(|(x, y)| (x - y.to_f64()).powi(2))
        .sum::<f64>()
        .sqrt();
    diff / norm.max(f64::MIN_POSITIVE)
}

/// Max and mean over every step of `trajs` of ‖q_device − q_ref‖/‖q_ref‖, the two filters
/// run side by side from q_0.
pub fn state_error(
    reference: &Model,
    device: &DeviceModel,
    trajs: &[&Trajectory],
) -> Result<(f64, f64), EvalError> {
    let err = |id: u64, step: usize| move |source| EvalError::Core { id, step, source };
    let r = reference.as_core().map_err(err(0, 0))?;
    let dv = pscm_core::blob::load(&device.blob).map_err(err(0, 0))?;
    let d = r.dims();
    let (mut worst, mut sum, mut n) = (0.0f64, 0.0f64, 0usize);
    for t in trajs {
        let fed = t.filter_input(d.d_o, r.parts().increments);
        let t = &*fed;
        let mut sr: Box<HostState> = Box::new(HostState::initial(&r).map_err(err(t.id, 0))?);
        let mut sd: Box<DeviceState> = Box::new(DeviceState::initial(&dv).map_err(err(t.id, 0))?);
        for i in 0..t.len(d.d_o) {
            let (a, o) = (
                &t.act[i * d.d_a..(i + 1) * d.d_a],
                &t.obs[i * d.d_o..(i + 1) * d.d_o],
            );
            step(&r, &mut *sr, a, o).map_err(err(t.id, i))?;
            let (a32, o32): (Vec<f32>, Vec<f32>) = (
                a.iter().map(|&x| x as f32).collect(),
                o.iter().map(|&x| x as f32).collect(),
            );
            step(&dv, &mut *sd, &a32, &o32).map_err(err(t.id, i))?;
            let rel = relative_error(sr.as_slice(), sd.as_slice());
            worst = worst.max(rel);
            sum += rel;
            n += 1;
        }
    }
    Ok((worst, sum / n.max(1) as f64))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::baselines::LastObs;

    fn ramp(id: u64, len: usize) -> Trajectory {
        Trajectory {
            id,
            obs: (0..len).map(|t| t as f64).collect(),
            act: vec![0.0; len],
            first_line: 2,
        }
    }

    /// On o_t = t, last-obs predicts o_{i−1} for o_{i+h−1}: error h, squared h².
    #[test]
    fn last_obs_on_a_ramp_scores_h_squared() {
        let t = ramp(0, 40);
        let p = Protocol {
            d_o: 1,
            k: 4,
            burn_in: 10,
            obs_min: vec![-1e9],
            obs_max: vec![1e9],
        };
        let mse = p.mse(&LastObs { d_o: 1, k: 4 }, &[&t]).unwrap();
        assert_eq!(mse, vec![1.0, 4.0, 9.0, 16.0]);
    }

    #[test]
    fn relative_error_is_norm_of_difference_over_norm_of_reference() {
        assert!((relative_error(&[3.0, 4.0], &[3.0f32, 4.5]) - 0.1).abs() < 1e-12);
        assert_eq!(relative_error(&[1.0, 2.0], &[1.0f64, 2.0]), 0.0);
        // A collapsed reference state: the difference is absolute, not relative to ~0.
        assert_eq!(relative_error(&[6e-60, 0.0], &[0.0f32, 0.0]), 6e-54);
    }

    /// Forecasts are clamped to the training range before scoring.
    #[test]
    fn clamp_applies_before_scoring() {
        let t = ramp(0, 30);
        let p = Protocol {
            d_o: 1,
            k: 1,
            burn_in: 10,
            obs_min: vec![0.0],
            obs_max: vec![5.0],
        };
        // Windows i = 10..29 predict o_{i−1} = i−1, clamped to 5; truth i.
        let mse = p.mse(&LastObs { d_o: 1, k: 1 }, &[&t]).unwrap();
        let want = (10..30).map(|i| (i as f64 - 5.0).powi(2)).sum::<f64>() / 20.0;
        assert!((mse[0] - want).abs() < 1e-12);
    }

    /// MSE is the mean over windows per trajectory, then the mean over trajectories.
    #[test]
    fn trajectories_weigh_equally() {
        let short = ramp(0, 12);
        let long = Trajectory {
            id: 1,
            obs: vec![0.0; 100],
            act: vec![0.0; 100],
            first_line: 20,
        };
        let p = Protocol {
            d_o: 1,
            k: 2,
            burn_in: 10,
            obs_min: vec![-1e9],
            obs_max: vec![1e9],
        };
        let mse = p.mse(&LastObs { d_o: 1, k: 2 }, &[&short, &long]).unwrap();
        assert_eq!(mse, vec![0.5, 2.0]);
        assert!(matches!(
            p.mse(&LastObs { d_o: 1, k: 2 }, &[&ramp(3, 11)]),
            Err(EvalError::TooShort { id: 3, .. })
        ));
        assert!((test_variance(&[&ramp(0, 3)], 1) - 2.0 / 3.0).abs() < 1e-12);
    }
}
