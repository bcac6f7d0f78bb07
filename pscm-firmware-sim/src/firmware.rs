//! The simulated controller firmware: built on `pscm-core` only. It boots from a blob in a
//! simulated flash region within a RAM budget, and each tick reads a sample, checks it, runs
//! one `step` and, when asked, a k-step forecast for the planned actions.
//!
//! Fault policy (the PSCM filter has no predict-only update: kernel Bayes rule needs o_t):
//! a tick whose observation is missing, non-finite, out of range or stuck, or whose action is
//! non-finite, is reported and skipped — the state is held unchanged and the loop continues.
//! A corrupted blob makes `boot` fail, so the firmware refuses to start.

use pscm_core::{Error, ModelRef, Real, State, blob, forecast, step};

/// State capacity of the simulated firmware (largest p and feature dimension).
pub const STATE_CAPACITY: usize = pscm_core::filter::HOST_STATE_CAPACITY;
/// Scratch capacity of the simulated firmware.
pub const SCRATCH_CAPACITY: usize = pscm_core::filter::HOST_SCRATCH_CAPACITY;
/// Identical observations in a row that make a sensor "stuck".
pub const STUCK_TICKS: usize = 5;

/// Why a tick was skipped.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fault {
    /// No observation arrived this tick.
    Dropped,
    /// The observation is NaN or ±inf at this coordinate.
    NonFinite(usize),
    /// The observation leaves the plausible range (training range widened by half) here.
    OutOfRange(usize),
    /// The observation has not changed for [`STUCK_TICKS`] ticks.
    Stuck,
    /// The action is NaN or ±inf.
    BadAction,
    /// The core refused the step (the state is unchanged).
    Core(Error),
}

/// Why the firmware did not start.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BootError {
    /// The blob is larger than the flash region.
    Flash {
        /// Blob bytes.
        needed: usize,
        /// Flash bytes.
        available: usize,
    },
    /// The model needs more RAM than the budget.
    Ram {
        /// Bytes the state and scratch need.
        needed: usize,
        /// The budget.
        available: usize,
    },
    /// The blob does not load.
    Blob(Error),
}

impl std::fmt::Display for BootError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BootError::Flash { needed, available } => write!(
                f,
                "blob of {needed} bytes does not fit {available} bytes of flash"
            ),
            BootError::Ram { needed, available } => write!(
                f,
                "model needs {needed} bytes of RAM, the budget is {available}"
            ),
            BootError::Blob(e) => write!(f, "blob refused: {e}"),
        }
    }
}

/// A flash region of fixed size with the blob programmed at its start.
pub struct Flash {
    bytes: Vec<u8>,
    blob_len: usize,
}

impl Flash {
    /// Programs `blob` into a region of `capacity` bytes (the rest erased, 0xFF).
    pub fn program(capacity: usize, blob: &[u8]) -> Result<Flash, BootError> {
        if blob.len() > capacity {
            return Err(BootError::Flash {
                needed: blob.len(),
                available: capacity,
            });
        }
        let mut bytes = vec![0xFF; capacity];
        bytes[..blob.len()].copy_from_slice(blob);
        Ok(Flash {
            bytes,
            blob_len: blob.len(),
        })
    }

    /// The programmed blob, read in place.
    pub fn blob(&self) -> &[u8] {
        &self.bytes[..self.blob_len]
    }

    /// The whole region (for corrupting it in tests).
    pub fn bytes_mut(&mut self) -> &mut [u8] {
        &mut self.bytes
    }
}

/// RAM a model needs on the device in precision `S`: state vector capacity plus step scratch.
pub fn ram_needed<S>(model: &ModelRef<'_>) -> usize {
    let d = model.dims();
    std::mem::size_of::<S>() * (d.max_vector() + d.step_scratch()) + std::mem::size_of::<usize>()
}

/// The controller firmware in precision `S` (`f32` on a device, [`crate::counted::Counted`]
/// to count operations).
pub struct Firmware<'a, S: Real> {
    model: ModelRef<'a>,
    state: Box<State<S, STATE_CAPACITY, SCRATCH_CAPACITY>>,
    lo: Vec<f32>,
    hi: Vec<f32>,
    last_obs: Vec<f32>,
    /// The last observation the filter took (models of increments feed `o_t − level`).
    level: Option<Vec<f32>>,
    same: usize,
    /// Ticks run.
    pub ticks: u64,
}

impl<'a, S: Real> Firmware<'a, S> {
    /// Loads the blob from flash and checks the RAM budget; refuses to start on any error.
    pub fn boot(flash: &'a [u8], ram_budget: usize) -> Result<Self, BootError> {
        let model = blob::load(flash).map_err(BootError::Blob)?;
        let needed = ram_needed::<S>(&model);
        if needed > ram_budget {
            return Err(BootError::Ram {
                needed,
                available: ram_budget,
            });
        }
        let state = Box::new(State::initial(&model).map_err(BootError::Blob)?);
        let p = model.parts();
        let d = model.dims();
        let (mut lo, mut hi) = (vec![0.0f32; d.d_o], vec![0.0f32; d.d_o]);
        for i in 0..d.d_o {
            let (a, b) = (p.obs_min.get::<f32>(i), p.obs_max.get::<f32>(i));
            let margin = 0.5 * (b - a).abs().max(1e-6);
            (lo[i], hi[i]) = (a - margin, b + margin);
        }
        Ok(Firmware {
            model,
            state,
            lo,
            hi,
            last_obs: vec![f32::NAN; d.d_o],
            level: None,
            same: 0,
            ticks: 0,
        })
    }

    /// The model the firmware runs.
    pub fn model(&self) -> &ModelRef<'a> {
        &self.model
    }

    /// The current state q.
    pub fn state(&self) -> &[S] {
        self.state.as_slice()
    }

    /// One control tick: checks the sample and updates the state, or reports the fault and
    /// holds the state.
    pub fn tick(&mut self, action: &[f32], obs: Option<&[f32]>) -> Result<(), Fault> {
        self.ticks += 1;
        if action.iter().any(|a| !a.is_finite()) {
            return Err(Fault::BadAction);
        }
        let Some(obs) = obs else {
            return Err(Fault::Dropped);
        };
        if let Some(i) = obs.iter().position(|o| !o.is_finite()) {
            return Err(Fault::NonFinite(i));
        }
        // What the filter takes: the observation, or for a model of increments its change
        // since the last observation taken (0 at the first); the range check applies to it.
        let input: Vec<f32> = match (&self.level, self.model.parts().increments) {
            (Some(level), true) => obs.iter().zip(level).map(|(o, l)| o - l).collect(),
            (None, true) => vec![0.0; obs.len()],
            (_, false) => obs.to_vec(),
        };
        if let Some(i) = (0..input.len().min(self.lo.len()))
            .find(|&i| input[i] < self.lo[i] || input[i] > self.hi[i])
        {
            return Err(Fault::OutOfRange(i));
        }
        let unchanged = obs.len() == self.last_obs.len()
            && obs
                .iter()
                .zip(&self.last_obs)
                .all(|(a, b)| a.to_bits() == b.to_bits());
        self.same = if unchanged { self.same + 1 } else { 0 };
        self.last_obs.clear();
        self.last_obs.extend_from_slice(obs);
        if self.same + 1 >= STUCK_TICKS {
            return Err(Fault::Stuck);
        }
        let a: Vec<S> = action.iter().map(|&x| S::from_f32(x)).collect();
        let o: Vec<S> = input.iter().map(|&x| S::from_f32(x)).collect();
        step(&self.model, &mut self.state, &a, &o).map_err(Fault::Core)?;
        self.level = Some(obs.to_vec());
        Ok(())
    }

    /// The k-step forecast for the planned actions (`k·d_a`), into `out` (`k·d_o`). A model
    /// of increments sums its forecasts onto the last observation taken (and needs one).
    pub fn forecast(&self, plan: &[f32], out: &mut [f32]) -> Result<(), Error> {
        let plan: Vec<S> = plan.iter().map(|&x| S::from_f32(x)).collect();
        let mut o = vec![S::ZERO; out.len()];
        forecast(&self.model, &self.state, &plan, &mut o)?;
        if self.model.parts().increments {
            let level = self.level.as_ref().ok_or(Error::InvalidParameter {
                name: "level (a model of increments forecasts after its first observation)",
            })?;
            let level: Vec<S> = level.iter().map(|&x| S::from_f32(x)).collect();
            pscm_core::increments::integrate(&level, &mut o);
        }
        for (y, v) in out.iter_mut().zip(&o) {
            *y = v.to_f64() as f32;
        }
        Ok(())
    }
}
