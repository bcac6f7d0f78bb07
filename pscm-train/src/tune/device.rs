//! The device a tuned model must fit: a profile, a control rate and a weight type. A model
//! fits when its blob fits the flash, its state the RAM, and its step (with `act` for an
//! agent, and a forecast if asked) the tick — the figures `export` and `budget` print.

use crate::device::export::to_blob;
use crate::device::profiles::Profile;
use crate::device::{Fit, budget};
use crate::fit::model::Model;
use pscm_core::blob::WeightType;

/// A device constraint of `tune`.
#[derive(Clone, Debug)]
pub struct DeviceTarget {
    /// The MCU profile.
    pub profile: Profile,
    /// Ticks per second.
    pub rate_hz: f64,
    /// Weight type of the blob.
    pub weights: WeightType,
    /// Count one forecast per tick as well.
    pub with_forecast: bool,
}

/// What a model needs on the target.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceFigures {
    /// Blob bytes.
    pub flash: usize,
    /// RAM bytes of the f32 state.
    pub ram: usize,
    /// Estimated µs per step.
    pub step_us: f64,
    /// The profile's verdict.
    pub fit: Fit,
}

impl DeviceFigures {
    /// Why the model does not fit, in words; `None` when it fits.
    pub fn misfit(&self, target: &DeviceTarget) -> Option<String> {
        let p = &target.profile;
        let mut why = Vec::new();
        if !self.fit.flash_fits {
            why.push(format!("blob {} B > flash {} B", self.flash, p.flash_bytes));
        }
        if !self.fit.ram_fits {
            why.push(format!("state {} B > RAM {} B", self.ram, p.ram_bytes));
        }
        if self.fit.cpu_share > 1.0 {
            why.push(format!(
                "{:.0} µs per tick > {:.0} µs at {} Hz",
                self.fit.cpu_share * 1e6 / target.rate_hz,
                1e6 / target.rate_hz,
                target.rate_hz
            ));
        }
        (!why.is_empty()).then(|| why.join(", "))
    }
}

impl DeviceTarget {
    /// The model's figures on the target (its blob in the target's weight type).
    pub fn figures(&self, model: &Model) -> Result<DeviceFigures, pscm_core::Error> {
        let blob = to_blob(model, self.weights, false)?;
        let b = budget(&blob)?;
        let fit = b.on(&self.profile, self.rate_hz, self.with_forecast);
        Ok(DeviceFigures {
            flash: b.flash,
            ram: b.ram,
            step_us: fit.step_us,
            fit,
        })
    }
}
