//! Runs of the firmware: operation budgets, conformance against the f64 reference, forecast
//! streams, and long soaks on the synthetic system generated live.

use crate::firmware::{BootError, Firmware};
use pscm_core::{HostState, blob};
use pscm_train::data::Trajectory;
use pscm_train::data::synth::SynthConfig;
use pscm_train::eval::protocol::{EvalError, Forecaster, Protocol, relative_error};
use pscm_train::fit::config::BURN_IN;
use pscm_train::fit::model::Model;
use serde::Serialize;

pub use pscm_train::device::{Budget, Fit};

/// The operation budget of a blob (`pscm_train::device::budget`, the figures `tune` checks),
/// after the firmware has booted it: a blob the firmware refuses (its buffers, a bad blob) has
/// no budget.
pub fn budget(blob_bytes: &[u8]) -> Result<Budget, BootError> {
    Firmware::<'_, f32>::boot(blob_bytes, usize::MAX)?;
    pscm_train::device::budget(blob_bytes).map_err(BootError::Blob)
}

/// Named tolerances of the conformance check, per weight type: relative change of the k-step
/// MSE at every horizon, and the mean over steps of the relative state error
/// ‖q_dev − q_ref‖/‖q_ref‖ (the max is reported too; it spikes where the filter's solve is
/// ill-conditioned, so it is not a pass criterion).
pub fn tolerances(weights: blob::WeightType) -> (f64, f64) {
    match weights {
        blob::WeightType::F32 => (1e-3, 1e-4),
        blob::WeightType::I16 => (1e-2, 1e-2),
        blob::WeightType::Q15 => (2e-2, 2e-2),
        blob::WeightType::I8 => (5e-2, 1e-1),
    }
}

/// The conformance report of a device blob against the f64 reference model.
#[derive(Clone, Debug, Serialize)]
pub struct Conformance {
    /// Weight type of the blob.
    pub weights: String,
    /// MSE per horizon of the f64 reference.
    pub mse_reference: Vec<f64>,
    /// MSE per horizon of the device path.
    pub mse_device: Vec<f64>,
    /// Relative change per horizon.
    pub mse_relative_change: Vec<f64>,
    /// Max relative state error over every step.
    pub state_error_max: f64,
    /// Mean relative state error.
    pub state_error_mean: f64,
    /// Max relative forecast difference ‖f_dev − f_ref‖/‖f_ref‖ over every window.
    pub forecast_error_max: f64,
    /// Tolerance on the MSE change.
    pub mse_tolerance: f64,
    /// Tolerance on the mean state error.
    pub state_tolerance: f64,
    /// Every check within tolerance.
    pub pass: bool,
    /// Steps compared.
    pub steps: usize,
}

/// The firmware as a forecaster of the evaluation protocol: it boots from the blob for each
/// trajectory, ticks through it and forecasts at every window, exactly as on a device. A
/// refused tick is an error (conformance runs on clean data).
pub struct FirmwareForecaster<'a> {
    /// The blob bytes.
    pub blob: &'a [u8],
}

impl Forecaster for FirmwareForecaster<'_> {
    fn forecasts(
        &self,
        traj: &Trajectory,
        burn_in: usize,
        visit: &mut dyn FnMut(usize, &[f64]),
    ) -> Result<(), EvalError> {
        let refused = |step: usize, why: String| EvalError::Refused {
            id: traj.id,
            step,
            why,
        };
        let mut fw: Firmware<'_, f32> =
            Firmware::boot(self.blob, usize::MAX).map_err(|e| refused(0, e.to_string()))?;
        let d = fw.model().dims();
        let (k, d_o, d_a) = (d.k, d.d_o, d.d_a);
        let len = traj.len(d_o);
        let (mut out, mut out64) = (vec![0.0f32; k * d_o], vec![0.0f64; k * d_o]);
        let f32s = |x: &[f64]| x.iter().map(|&v| v as f32).collect::<Vec<f32>>();
        let (obs, act) = (f32s(&traj.obs), f32s(&traj.act));
        for i in 0..len {
            if i >= burn_in && i + k <= len {
                fw.forecast(&act[i * d_a..(i + k) * d_a], &mut out)
                    .map_err(|e| refused(i, e.to_string()))?;
                out64.iter_mut().zip(&out).for_each(|(a, &b)| *a = b as f64);
                visit(i, &out64);
            }
            fw.tick(
                &act[i * d_a..(i + 1) * d_a],
                Some(&obs[i * d_o..(i + 1) * d_o]),
            )
            .map_err(|f| refused(i, f.to_string()))?;
        }
        Ok(())
    }
}

/// Runs the firmware (f32, from the blob) and the f64 reference side by side over `trajs`:
/// the k-step MSE of both by the evaluation protocol of the reference model
/// ([`Protocol::for_model`], the one `eval` uses), and the relative state and forecast
/// differences step by step.
pub fn conform(
    blob_bytes: &[u8],
    reference: &Model,
    trajs: &[&Trajectory],
) -> Result<Conformance, String> {
    let header = blob::parse_header(blob_bytes).map_err(|e| e.to_string())?;
    let device = blob::load(blob_bytes).map_err(|e| format!("the blob does not load: {e}"))?;
    let core = reference.as_core().map_err(|e| e.to_string())?;
    let d = core.dims();
    if device.dims() != d {
        return Err(format!(
            "the blob and the model differ: blob {}, model {}",
            describe(&device.dims()),
            describe(&d)
        ));
    }
    let (k, d_o, d_a) = (d.k, d.d_o, d.d_a);
    let protocol = Protocol::for_model(reference);
    let mse_reference = protocol.mse(reference, trajs).map_err(|e| e.to_string())?;
    let mse_device = protocol
        .mse(&FirmwareForecaster { blob: blob_bytes }, trajs)
        .map_err(|e| e.to_string())?;
    let (mut worst, mut sum, mut steps, mut f_worst) = (0.0f64, 0.0f64, 0usize, 0.0f64);
    for t in trajs {
        let mut fw: Firmware<'_, f32> =
            Firmware::boot(blob_bytes, usize::MAX).map_err(|e| e.to_string())?;
        let mut sr: Box<HostState> =
            Box::new(HostState::initial(&core).map_err(|e| e.to_string())?);
        let fed = t.filter_input(d_o, core.increments());
        let (mut out_ref, mut out_dev) = (vec![0.0f64; k * d_o], vec![0.0f32; k * d_o]);
        for i in 0..t.len(d_o) {
            if i >= BURN_IN && i + k <= t.len(d_o) {
                let plan = &t.act[i * d_a..(i + k) * d_a];
                pscm_core::forecast(&core, &*sr, plan, &mut out_ref).map_err(|e| e.to_string())?;
                if core.increments() {
                    pscm_core::increments::integrate(&t.obs[(i - 1) * d_o..i * d_o], &mut out_ref);
                }
                let plan32: Vec<f32> = plan.iter().map(|&x| x as f32).collect();
                fw.forecast(&plan32, &mut out_dev)
                    .map_err(|e| e.to_string())?;
                let dev: Vec<f64> = out_dev.iter().map(|&x| x as f64).collect();
                f_worst = f_worst.max(relative_error(&out_ref, &dev));
            }
            let a = &t.act[i * d_a..(i + 1) * d_a];
            let o = &t.obs[i * d_o..(i + 1) * d_o];
            pscm_core::step(&core, &mut *sr, a, &fed.obs[i * d_o..(i + 1) * d_o])
                .map_err(|e| e.to_string())?;
            let (a32, o32): (Vec<f32>, Vec<f32>) = (
                a.iter().map(|&x| x as f32).collect(),
                o.iter().map(|&x| x as f32).collect(),
            );
            fw.tick(&a32, Some(&o32)).map_err(|f| {
                format!(
                    "trajectory {}, step {i}: the firmware refused the sample: {f}",
                    t.id
                )
            })?;
            let rel = relative_error(sr.as_slice(), fw.state());
            worst = worst.max(rel);
            sum += rel;
            steps += 1;
        }
    }
    let mse_relative_change: Vec<f64> = mse_reference
        .iter()
        .zip(&mse_device)
        .map(|(r, d)| (d - r) / r)
        .collect();
    let (mse_tolerance, state_tolerance) = tolerances(header.weights);
    let state_error_mean = sum / steps.max(1) as f64;
    let pass = mse_relative_change.iter().all(|c| c.abs() <= mse_tolerance)
        && state_error_mean <= state_tolerance;
    Ok(Conformance {
        weights: format!("{:?}", header.weights),
        mse_reference,
        mse_device,
        mse_relative_change,
        state_error_max: worst,
        state_error_mean,
        forecast_error_max: f_worst,
        mse_tolerance,
        state_tolerance,
        pass,
        steps,
    })
}

/// `d_o=…, d_a=…, k=…, p=…` of a model's dimensions.
fn describe(d: &pscm_core::Dims) -> String {
    format!(
        "d_o={}, d_a={}, k={}, p={}, p_o={}, p_a={}, p_fa={}",
        d.d_o, d.d_a, d.k, d.p, d.p_o, d.p_a, d.p_fa
    )
}

/// |x1| above which the synthetic system has left the attractor its data come from. Besides
/// the small attractor (|x1| < 2.4 over 10^6 steps of U(−0.5, 0.5) actions) the system has a
/// second, large limit cycle (|x1| ≈ 4.9, |x2| ≈ 240) that no generated trajectory visits
/// (they are 100 steps long); a long live run falls into it (seed 0: at tick 340,677, the same
/// tick at 10, 100 and 1000 RK4 sub-steps, so it is the system's, not the integrator's) and
/// never leaves.
pub const SYNTH_ESCAPE: f64 = 3.0;

/// What a soak run saw.
#[derive(Clone, Debug, Serialize)]
pub struct Soak {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks the firmware refused (faults), should be 0 on clean data.
    pub faults: u64,
    /// The faults by kind.
    pub fault_kinds: std::collections::BTreeMap<String, u64>,
    /// Times the live system was restarted after leaving its attractor ([`SYNTH_ESCAPE`]).
    pub plant_restarts: u64,
    /// Largest ‖q‖ of the device state.
    pub max_state_norm: f64,
    /// Relative distance of the device state from the f64 reference at the end.
    pub final_drift: f64,
    /// Largest relative distance along the run.
    pub max_drift: f64,
    /// Mean relative distance along the run.
    pub mean_drift: f64,
    /// Ticks whose relative distance exceeded 1e-3.
    pub ticks_above_1e_3: u64,
    /// Any non-finite state value seen.
    pub non_finite: bool,
}

/// The synthetic system's start state as the generator draws it: 50 warm-up steps from rest.
fn synth_start(rng: &mut impl rand::Rng) -> [f64; 2] {
    let mut x = [0.0, 0.0];
    for _ in 0..SynthConfig::default().warmup {
        x = pscm_train::data::synth::advance(x, rng.random_range(-0.5..0.5), 10);
    }
    x
}

/// Drives the firmware with the synthetic system generated live (actions U(−0.5, 0.5)),
/// next to the f64 reference, for `ticks` ticks. The model must have d_o = d_a = 1. When the
/// system leaves the attractor its data come from (|x1| > [`SYNTH_ESCAPE`]) it is restarted
/// as the generator starts a trajectory; the firmware and the reference run on unchanged.
/// `progress(ticks done)` is called every 10,000 ticks.
pub fn soak(
    blob_bytes: &[u8],
    reference: &Model,
    ticks: u64,
    seed: u64,
    progress: &dyn Fn(u64),
) -> Result<Soak, String> {
    use rand::{Rng, SeedableRng};
    let core = reference.as_core().map_err(|e| e.to_string())?;
    if (core.dims().d_o, core.dims().d_a) != (1, 1) {
        return Err("soak drives the synthetic system: the model must have d_o = d_a = 1".into());
    }
    let mut fw: Firmware<'_, f32> =
        Firmware::boot(blob_bytes, usize::MAX).map_err(|e| e.to_string())?;
    let mut sr: Box<HostState> = Box::new(HostState::initial(&core).map_err(|e| e.to_string())?);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut x = [0.0, 0.0];
    // The reference's last observation taken (models of increments feed its change).
    let mut level: Option<f64> = None;
    let mut report = Soak {
        ticks,
        faults: 0,
        fault_kinds: Default::default(),
        plant_restarts: 0,
        max_state_norm: 0.0,
        final_drift: 0.0,
        max_drift: 0.0,
        mean_drift: 0.0,
        ticks_above_1e_3: 0,
        non_finite: false,
    };
    for tick in 0..ticks {
        if tick % 10_000 == 0 {
            progress(tick);
        }
        let u: f64 = rng.random_range(-0.5..0.5);
        x = pscm_train::data::synth::advance(x, u, 10);
        if x[0].abs() > SYNTH_ESCAPE {
            x = synth_start(&mut rng);
            report.plant_restarts += 1;
        }
        match fw.tick(&[u as f32], Some(&[x[0] as f32])) {
            // The reference takes the same update; on a refused tick both hold their state.
            Ok(()) => {
                let input = match (level, core.increments()) {
                    (Some(l), true) => x[0] - l,
                    (None, true) => 0.0,
                    (_, false) => x[0],
                };
                pscm_core::step(&core, &mut *sr, &[u], &[input]).map_err(|e| e.to_string())?;
                level = Some(x[0]);
            }
            Err(f) => {
                report.faults += 1;
                *report.fault_kinds.entry(f.kind().to_string()).or_default() += 1;
            }
        }
        let q = fw.state();
        report.non_finite |= q.iter().any(|v| !v.is_finite());
        let norm = q.iter().map(|&v| (v as f64).powi(2)).sum::<f64>().sqrt();
        report.max_state_norm = report.max_state_norm.max(norm);
        let drift = relative_error(sr.as_slice(), q);
        report.max_drift = report.max_drift.max(drift);
        report.mean_drift += drift / ticks as f64;
        report.ticks_above_1e_3 += u64::from(drift > 1e-3);
        report.final_drift = drift;
    }
    Ok(report)
}

/// The exit rule of `run` and `soak`: the run fails when more than `max_share` of its ticks
/// faulted, or when every tick did. `Err` carries the summary line.
pub fn fault_verdict(faults: u64, ticks: u64, max_share: f64) -> Result<String, String> {
    let share = faults as f64 / ticks.max(1) as f64;
    let line = format!(
        "{faults} of {ticks} ticks faulted ({:.3} %; allowed {:.3} %)",
        100.0 * share,
        100.0 * max_share
    );
    if (ticks > 0 && faults == ticks) || share > max_share {
        Err(format!("FAIL: {line}"))
    } else {
        Ok(format!("PASS: {line}"))
    }
}
