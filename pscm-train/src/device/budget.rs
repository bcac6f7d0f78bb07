//! [`budget`]: the counted operations of one step, one forecast and one `act` of a blob, its
//! flash and RAM; [`Budget::on`]: their µs and fit on one profile at one control rate.

use super::counted::{Counted, OpCounts, counts};
use super::profiles::Profile;
use pscm_core::blob::WeightType;
use pscm_core::filter::{HOST_HISTORY_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_STATE_CAPACITY};
use pscm_core::{Error, State, Storage, blob};
use serde::Serialize;

/// Operations of one step, one forecast and one `act`, counted on the device path.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Budget {
    /// Blob bytes.
    pub flash: usize,
    /// RAM bytes: the smallest f32 `State<f32, P, W>` that holds the model (`P` = largest
    /// feature/state dimension, `W` = step scratch, plus the length field), as `export`
    /// prints it.
    pub ram: usize,
    /// Operations of one filter step (featurisation included).
    pub step: OpCounts,
    /// Operations of one k-step forecast (featurisation included; summed back onto the level
    /// for a model of increments).
    pub forecast: OpCounts,
    /// Operations of one `act` (the policy's action after the step), for an agent's blob.
    pub act: Option<OpCounts>,
    /// Frequencies regenerated per step (0 when stored).
    pub normals_step: u64,
    /// Frequencies regenerated per forecast.
    pub normals_forecast: u64,
    /// The blob's weight type, which prices its multiplications (`f32`, `i16`, `q15`, `i8`).
    #[serde(serialize_with = "weight_name")]
    pub weights: WeightType,
}

fn weight_name<S: serde::Serializer>(w: &WeightType, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(match w {
        WeightType::F32 => "f32",
        WeightType::I16 => "i16",
        WeightType::Q15 => "q15",
        WeightType::I8 => "i8",
    })
}

fn regenerated(t: &pscm_core::Tensor<'_>) -> u64 {
    if matches!(t.storage, Storage::Normal { .. }) {
        t.len() as u64
    } else {
        0
    }
}

/// RAM of a loaded model in precision `S`: `size_of::<S>()·(P + W + H) + size_of::<usize>()`
/// (H the linear path's history, 0 without one).
pub fn ram_needed<S>(model: &pscm_core::ModelRef<'_>) -> usize {
    let d = model.dims();
    let history = pscm_core::linear::model_history_len(model);
    std::mem::size_of::<S>() * (d.max_vector() + model.step_scratch() + history)
        + std::mem::size_of::<usize>()
}

/// Counts one step (from q_0, the observation at the training mean — a model of increments
/// takes 0, its first increment), one forecast of zero actions and, for an agent, one `act`,
/// with [`Counted`] arithmetic through `pscm_core`; the counts do not depend on the values.
pub fn budget(blob_bytes: &[u8]) -> Result<Budget, Error> {
    let weights = blob::parse_header(blob_bytes)?.weights;
    let model = blob::load(blob_bytes)?;
    let d = model.dims();
    let p = *model.parts();
    let mut state: Box<
        State<Counted, HOST_STATE_CAPACITY, HOST_SCRATCH_CAPACITY, HOST_HISTORY_CAPACITY>,
    > = Box::new(State::initial(&model)?);
    let input: Vec<Counted> = (0..d.d_o)
        .map(|i| match p.increments {
            true => Counted(0.0),
            false => Counted(p.obs_mean.get::<f32>(i)),
        })
        .collect();
    let level: Vec<Counted> = (0..d.d_o)
        .map(|i| Counted(p.obs_mean.get::<f32>(i)))
        .collect();
    let zeros = |n: usize| vec![Counted(0.0); n];
    let before = counts();
    pscm_core::step(&model, &mut state, &zeros(d.d_a), &input)?;
    let step = counts().since(&before);
    let before = counts();
    let mut out = zeros(d.k * d.d_o);
    pscm_core::forecast(&model, &state, &zeros(d.k * d.d_a), &mut out)?;
    if p.increments {
        pscm_core::increments::integrate(&level, &mut out);
    }
    let forecast = counts().since(&before);
    let act = match p.policy {
        None => None,
        Some(_) => {
            let recent = zeros(pscm_core::policy::recent_len(&model));
            let before = counts();
            pscm_core::act(&model, &state, &recent, &mut zeros(d.d_a))?;
            Some(counts().since(&before))
        }
    };
    Ok(Budget {
        flash: blob_bytes.len(),
        ram: ram_needed::<f32>(&model),
        step,
        forecast,
        act,
        normals_step: regenerated(&p.obs_map.freqs) + regenerated(&p.act_map.freqs),
        // A recursive path's map runs once per step of the horizon.
        normals_forecast: regenerated(&p.fut_act_map.freqs)
            + p.linear
                .as_ref()
                .and_then(|l| l.recursive.as_ref())
                .map_or(0, |m| regenerated(&m.freqs) * d.k as u64),
        weights,
    })
}

/// A budget on one profile at one control rate.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Fit {
    /// Profile name.
    pub profile: String,
    /// Estimated µs per step.
    pub step_us: f64,
    /// Estimated µs per forecast.
    pub forecast_us: f64,
    /// Estimated µs per `act` (agents' blobs).
    pub act_us: Option<f64>,
    /// CPU share of one step, plus one `act` for an agent (and one forecast, if
    /// `with_forecast`), per tick at the rate.
    pub cpu_share: f64,
    /// The blob fits the flash.
    pub flash_fits: bool,
    /// State and scratch fit the RAM.
    pub ram_fits: bool,
}

impl Fit {
    /// Flash, RAM and time per tick (CPU share ≤ 1) all fit.
    pub fn fits(&self) -> bool {
        self.flash_fits && self.ram_fits && self.cpu_share <= 1.0
    }
}

impl Budget {
    /// The estimate on `profile` at `rate_hz` ticks per second.
    pub fn on(&self, profile: &Profile, rate_hz: f64, with_forecast: bool) -> Fit {
        let w = self.weights;
        let step_us = profile.micros(&self.step, self.normals_step, w);
        let forecast_us = profile.micros(&self.forecast, self.normals_forecast, w);
        let act_us = self.act.as_ref().map(|a| profile.micros(a, 0, w));
        let per_tick =
            step_us + act_us.unwrap_or(0.0) + if with_forecast { forecast_us } else { 0.0 };
        Fit {
            profile: profile.name.clone(),
            step_us,
            forecast_us,
            act_us,
            cpu_share: per_tick * rate_hz / 1e6,
            flash_fits: self.flash <= profile.flash_bytes,
            ram_fits: self.ram <= profile.ram_bytes,
        }
    }
}
